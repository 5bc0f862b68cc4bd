"""The render cost estimate against measured renders, its scaling, and the refusal."""

import numpy as np
import pytest

from gpis_addon.field import GPIS
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render.camera import Camera
from gpis_addon.render.cost import check_render_cost, estimate_render_cost
from gpis_addon.render.passes import render_passes


def camera(width=48, height=48):
    m = np.eye(4)
    m[2, 3] = 5.0
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0)


def sphere(sigma, lengthscale):
    return GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(sigma, lengthscale))


@pytest.mark.parametrize("sigma, lengthscale", [(0.05, 0.3), (0.05, 0.03), (0.5, 0.3), (0.2, 0.08)])
def test_estimate_is_within_a_factor_of_the_samples_drawn(sigma, lengthscale):
    """The model replaces |f| by max(|mu|, sigma) and stops at mu = 0; on a
    sphere it over-counts by at most a factor 4 and never under-counts by more
    than 2 (the samples drawn over 2304 rays vary by a few percent)."""
    cam = camera()
    drawn = render_passes([sphere(sigma, lengthscale)], cam, samples=1).stats["gp_samples"]
    estimate = estimate_render_cost([sphere(sigma, lengthscale)], cam, 1).gp_samples
    print(f"sigma {sigma}, lengthscale {lengthscale}: drawn {drawn}, estimated {estimate:.0f}")
    assert drawn / 2 <= estimate <= 4 * drawn


def test_estimate_scales_with_samples_pixels_and_workers():
    field = [sphere(0.05, 0.1)]
    one = estimate_render_cost(field, camera(), 1)
    four = estimate_render_cost(field, camera(), 4, workers=2)
    assert four.gp_samples == pytest.approx(4 * one.gp_samples, rel=1e-12)
    assert four.seconds == pytest.approx(2 * one.seconds, rel=1e-12)
    assert estimate_render_cost([], camera(), 4).gp_samples == 0.0


def test_a_tiny_lengthscale_is_refused_naming_the_lengthscale():
    with pytest.raises(ValueError, match="^lengthscale: .* GP samples"):
        check_render_cost([sphere(0.05, 1e-6)], camera(512, 512), 16)
    cost = estimate_render_cost([sphere(0.05, 1e-6)], camera(512, 512), 16)
    assert cost.limiting == "lengthscale" and cost.seconds > 3600


def test_a_huge_sigma_is_refused_naming_sigma():
    with pytest.raises(ValueError, match="^sigma: .* GP samples"):
        check_render_cost([sphere(1e3, 0.3)], camera(512, 512), 16)


def test_the_uniform_cost_per_sample_grows_as_n_squared_past_the_constant():
    """Up to about N = 580 a uniform sample costs SECONDS_PER_SAMPLE; beyond,
    its segment's Cholesky factor makes it grow as N^2 (the constant measured
    at N = 1024 and 2048), so doubling N there costs 8 times the seconds."""
    from gpis_addon.render.cost import SECONDS_PER_SAMPLE, UNIFORM_SECONDS_PER_SAMPLE_PER_N2

    def uniform(n):
        return estimate_render_cost([sphere(0.05, 0.3)], camera(), 1, method="uniform", n_steps=n)

    assert uniform(64).seconds == pytest.approx(2 * uniform(32).seconds, rel=1e-12)
    assert uniform(32).limiting == "lengthscale" and uniform(4096).limiting == "n_steps"
    assert uniform(4096).seconds == pytest.approx(8 * uniform(2048).seconds, rel=1e-12)
    per_sample = uniform(2048).seconds / uniform(2048).gp_samples
    assert per_sample == pytest.approx(UNIFORM_SECONDS_PER_SAMPLE_PER_N2 * 2048 ** 2, rel=1e-12)
    assert per_sample > 10 * SECONDS_PER_SAMPLE
    with pytest.raises(ValueError, match="^n_steps: .*lower N"):
        check_render_cost([sphere(0.05, 0.3)], camera(512, 512), 16, method="uniform", n_steps=4096)


def test_an_ordinary_render_passes_the_check():
    cost = check_render_cost([sphere(0.05, 0.3)], camera(512, 512), 16)
    assert 0 < cost.seconds < 3600 and "GP samples" in cost.describe()


@pytest.mark.parametrize("kwargs, match", [
    (dict(samples=0), "^samples"), (dict(method="dense"), "^method"), (dict(eta=1.0), "^eta"),
    (dict(workers=0), "^workers"), (dict(camera=None), "^camera"),
])
def test_bad_arguments_are_refused_by_name(kwargs, match):
    args = dict(fields=[sphere(0.05, 0.3)], camera=camera(), samples=1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        estimate_render_cost(**args)
