"""``render_passes(on_sample=...)``: the passes handed out after each finished sample.

Sample ``k`` of a pixel uses random streams keyed by ``k`` alone, so the
passes after ``s`` finished samples of a longer render must equal, bit for
bit, a render of ``s`` samples with the same seed.
"""

import numpy as np
import pytest

from gpis_addon.field import GPIS
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render.camera import Camera
from gpis_addon.render.passes import RAYS_PER_TILE, render_passes

PASSES = ("Alpha", "Depth", "Normal", "Position", "Samples")


def camera(width=120, height=80):
    m = np.eye(4)
    m[2, 3] = 5.0
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0)


def fields():
    return [GPIS(SphereSDF((0.2, 0.1, 0.0), 1.0), SquaredExponential(0.05, 0.3))]


def test_partial_passes_equal_shorter_renders():
    cam = camera()
    assert cam.width * cam.height > RAYS_PER_TILE  # two tiles per sample
    seen = []

    def on_sample(done, counts, passes):
        seen.append((done, counts, passes()))

    full = render_passes(fields(), cam, samples=3, seed=4, passes=PASSES, on_sample=on_sample,
                         max_rays_per_batch=RAYS_PER_TILE)
    assert [done for done, _, _ in seen] == [1, 2, 3]
    for done, counts, partial in seen:
        shorter = render_passes(fields(), cam, samples=done, seed=4, passes=PASSES)
        for name in PASSES:
            np.testing.assert_array_equal(partial[name], shorter.passes[name], err_msg=name)
        for key in ("rays", "hits", "gp_samples"):
            assert counts[key] == shorter.stats[key], key
    for name in PASSES:
        np.testing.assert_array_equal(seen[-1][2][name], full.passes[name], err_msg=name)
    # the samples differ: the hand-outs are not one image repeated
    assert not np.array_equal(seen[0][2]["Alpha"], seen[1][2]["Alpha"])


def test_cancel_hands_out_only_finished_samples():
    seen = []
    calls = []

    def cancel_in_second_sample(fraction):
        calls.append(fraction)
        return len(calls) < 3

    part = render_passes(fields(), camera(), samples=3, seed=4, passes=PASSES,
                         progress=cancel_in_second_sample, max_rays_per_batch=RAYS_PER_TILE,
                         on_sample=lambda done, counts, passes: seen.append(done))
    assert part.cancelled and part.samples_done == 1 and seen == [1]


def test_on_sample_must_be_callable():
    with pytest.raises(ValueError, match="on_sample"):
        render_passes(fields(), camera(16, 12), samples=1, on_sample="yes")
