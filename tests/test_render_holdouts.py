"""``render_passes(holdouts=...)``: fields that only hide the others.

A holdout sphere B stands between the camera and sphere A. With one sample
per pixel, every pixel has one ray, and both renders march the same rays
with the same random streams (they are keyed by sample, object and tile), so
a pixel whose ray met B first without holdouts (its depth is nearer than
any hit on A can be, 6 sigma in front of A's mean surface) must be a miss with B as a holdout, and every other pixel
must be the same, bit for bit.
"""

import numpy as np
import pytest

from gpis_addon.field import GPIS
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render.camera import Camera
from gpis_addon.render.integrator import Shading
from gpis_addon.render.lights import SunLight
from gpis_addon.render.materials import Material
from gpis_addon.render.passes import BACKGROUND_DEPTH, render_passes

PASSES = ("Alpha", "Depth", "Normal", "Position", "Samples")
CAMERA_Z = 5.0
A_SIGMA = 0.02
# Nearer than any hit on A (unit sphere at the origin, |g| < 6 sigma): B's.
B_DEPTHS = CAMERA_Z - 1.0 - 6 * A_SIGMA - 0.05


def camera():
    m = np.eye(4)
    m[2, 3] = CAMERA_Z
    return Camera(matrix_world=m, resolution_x=40, resolution_y=30, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0)


def fields():
    a = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(A_SIGMA, 0.3))
    b = GPIS(SphereSDF((0.5, 0.2, 2.0), 0.45), SquaredExponential(1e-4, 0.3))
    return [a, b]


def test_a_holdout_hides_what_is_behind_it_and_changes_nothing_else():
    kw = dict(samples=1, seed=3, passes=PASSES)
    plain = render_passes(fields(), camera(), **kw)
    held = render_passes(fields(), camera(), holdouts=(1,), **kw)
    depth = plain.passes["Depth"][..., 0]
    hidden = (plain.passes["Alpha"][..., 0] == 1.0) & (depth < B_DEPTHS)
    assert hidden.sum() >= 20 and (~hidden & (plain.passes["Alpha"][..., 0] == 1.0)).sum() >= 20
    assert np.all(held.passes["Alpha"][hidden] == 0.0)
    assert np.all(held.passes["Depth"][hidden] == np.float32(BACKGROUND_DEPTH))
    assert not held.passes["Normal"][hidden].any() and not held.passes["Position"][hidden].any()
    for name in PASSES:
        np.testing.assert_array_equal(held.passes[name][~hidden], plain.passes[name][~hidden],
                                      err_msg=name)
    # the holdout's marches are still counted
    np.testing.assert_array_equal(held.passes["Samples"], plain.passes["Samples"])
    assert held.stats["hits"] == plain.stats["hits"] - hidden.sum()


def test_a_holdout_is_black_in_the_combined_pass():
    shading = Shading(materials=[Material((0.8, 0.8, 0.8)), Material((0.9, 0.9, 0.9))],
                      lights=[SunLight((0.0, 0.0, 1.0), 3.0)], max_bounces=1)
    kw = dict(samples=1, seed=3, passes=("Alpha", "Depth", "Combined"), shading=shading)
    plain = render_passes(fields(), camera(), **kw)
    held = render_passes(fields(), camera(), holdouts=[1], **kw)
    hidden = (plain.passes["Alpha"][..., 0] == 1.0) & (
        plain.passes["Depth"][..., 0] < B_DEPTHS)
    assert hidden.sum() >= 20 and plain.passes["Combined"][hidden][:, :3].min() > 0.0
    assert not held.passes["Combined"][hidden].any()
    assert held.passes["Combined"][~hidden][:, :3].max() > 0.0


@pytest.mark.parametrize("holdouts", [(2,), (-1,), ("0",), 1, (True,)])
def test_invalid_holdouts_are_refused(holdouts):
    with pytest.raises(ValueError, match="holdouts"):
        render_passes(fields(), camera(), samples=1, holdouts=holdouts)
