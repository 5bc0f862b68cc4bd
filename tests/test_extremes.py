"""Stiff and extreme cases: no NaN, no stray inf, no failed factorization, no exception."""

import itertools

import numpy as np
import pytest

from gpis_addon import GPIS, AffineMean, Matern52, PlaneSDF, SphereSDF, SquaredExponential, march
from tests.test_march_law import ALPHA, ks_pvalue, marched, cached_reference, KERNELS, REGIMES


def ray_bundle(n=24, seed=0):
    """Rays at a unit sphere from outside, grazing rays and rays starting inside it."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    outside = -3.0 * d + rng.uniform(-0.5, 0.5, (n, 3))
    side = np.cross(d, [0.3, 0.4, 0.5])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    grazing = -3.0 * d + side * (1.0 - 1e-9)
    inside = rng.uniform(-0.3, 0.3, (n, 3))
    return np.concatenate([outside, grazing, inside]), np.concatenate([d, d, d])


def check(res, n):
    assert res.t.shape == (n,)
    assert not np.any(np.isnan(res.t))
    assert np.all(np.isfinite(res.t) | (res.t == np.inf))
    assert np.all(np.isfinite(res.position)) and np.all(np.isfinite(res.normal))
    h = res.hit
    assert np.allclose(np.linalg.norm(res.normal[h], axis=1), 1.0)
    assert np.all(res.n_samples >= 0)


GRID = list(itertools.product([1e-3, 1.0, 1e3], [1e-8, 1e-3, 1.0, 1e3], [1e-12, 1e-3, 0.5]))


@pytest.mark.parametrize("lengthscale,sigma,eta", GRID)
def test_sphere_grid(lengthscale, sigma, eta):
    o, d = ray_bundle()
    field = GPIS(SphereSDF([0, 0, 0], 1.0), SquaredExponential(sigma, lengthscale))
    res = march(field, o, d, 0.0, 10.0, eta=eta, seed=1, max_samples=3000)
    check(res, o.shape[0])
    if sigma <= 1e-3 and lengthscale >= 1.0:
        # A nearly deterministic surface: every non-grazing ray hits the sphere.
        assert np.all(res.hit[:24]) and np.all(res.hit[48:])


@pytest.mark.parametrize("method", ["adaptive", "uniform"])
@pytest.mark.parametrize("lengthscale", [1e-3, 1.0, 1e3])
def test_rays_a_million_lengthscales_long(method, lengthscale):
    t_max = 1e6 * lengthscale
    field = GPIS(PlaneSDF([0, 0, 1], 0.0), Matern52(0.1 * lengthscale, lengthscale))
    o = np.array([[0, 0, 0.5 * t_max], [0, 0, 2.0 * lengthscale], [0, 0, 0.3 * lengthscale]])
    d = np.array([[0, 0, -1.0], [1.0, 0, 0], [1.0, 0, 1e-6]])
    # The uniform ray along the plane needs 20000 segments of 32 points: a cap
    # below that refuses the segment length (tests/test_arguments.py).
    res = march(field, o, d, 0.0, t_max, method=method, seed=2,
                max_samples=2000 if method == "adaptive" else 10**6, segment_length=50 * lengthscale)
    check(res, 3)
    assert res.hit[0] and abs(res.t[0] - 0.5 * t_max) < 5 * 0.1 * lengthscale + 1e-6 * t_max
    # The parallel ray two lengthscales above the plane never reaches the band.
    assert res.culled[1] and res.n_samples[1] == 0


def test_large_mean_lipschitz_constant():
    mean = AffineMean(SphereSDF([0, 0, 0], 1.0), scale=1e4, offset=0.0)
    field = GPIS(mean, SquaredExponential(1.0, 0.1))
    o, d = ray_bundle()
    res = march(field, o, d, 0.0, 10.0, seed=3)
    check(res, o.shape[0])
    # sigma / scale = 1e-4: the surface is the sphere to within a few 1e-4.
    out = res.hit[:24]
    assert np.all(out) and np.all(np.abs(np.linalg.norm(res.position[:24], axis=1) - 1.0) < 1e-3)


def test_uniform_survives_singular_fine_grids():
    field = GPIS(SphereSDF([0, 0, 0], 1.0), SquaredExponential(1.0, 10.0))
    o, d = ray_bundle(8)
    res = march(field, o, d, 0.0, 10.0, method="uniform", n_steps=400, seed=4)
    check(res, o.shape[0])


@pytest.mark.parametrize("eta", [1e-12])
@pytest.mark.parametrize("regime", ["medium", "volumetric"])
def test_law_still_matches_at_extreme_eta(regime, eta):
    kernel = KERNELS["se"](*REGIMES[regime])
    res = marched(kernel, "plane", method="adaptive", eta=eta)
    assert ks_pvalue(res.t, cached_reference("se", regime, "plane")) > ALPHA


@pytest.mark.parametrize("kernel", [SquaredExponential(1e-8, 1.0), Matern52(1e-8, 1.0)])
def test_rays_whose_first_value_is_past_the_surface_still_hit(kernel):
    """Rays from inside a nearly deterministic sphere pre-march to the band's edge;
    at eta = 0.5 the band is only ~1 sigma wide, so in about 3% of the rays the first
    value already lies outside (measured: 119 of 4000 missed without the bracket
    behind the start). The bracket [t_before, t_start] brings the misses down to
    what the step bounds allow (measured 22-27 of 4000); 60 is 7 standard errors
    above that and 8 below the rate without it."""
    rng = np.random.default_rng(3)
    n = 4000
    o = rng.uniform(-0.3, 0.3, (n, 3))
    d = rng.normal(size=(n, 3))
    field = GPIS(SphereSDF([0, 0, 0], 1.0), kernel)
    res = march(field, o, d, 0.0, 10.0, eta=0.5, seed=4)
    assert np.count_nonzero(~res.hit) < 60
    assert np.all(np.abs(np.linalg.norm(res.position[res.hit], axis=1) - 1.0) < 1e-6)


def _sphere_rays(n=400, radius=0.8, seed=0):
    """Rays from (0, 0, -3) at a sphere of ``radius`` at the origin, with the exact
    distance to it (inf on a miss) and the length of their chord through it."""
    rng = np.random.default_rng(seed)
    o = np.tile([0.0, 0.0, -3.0], (n, 1))
    d = np.column_stack([rng.uniform(-0.35, 0.35, (n, 2)), np.ones(n)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    od = np.einsum("ri,ri->r", o, d)
    disc = od**2 - (9.0 - radius**2)
    root = np.sqrt(np.maximum(disc, 0.0))
    return o, d, np.where(disc > 0, -od - root, np.inf), 2.0 * root


@pytest.mark.parametrize("kernel", [SquaredExponential, Matern52])
@pytest.mark.parametrize("sigma", [1e-15, 1e-20, 1e-30])
def test_a_vanishing_sigma_gives_the_sharp_surface(kernel, sigma):
    """As sigma goes to 0 the realizations become the mean's surface. Below
    about 1e-16 of the distances the step floor was a fraction of an ulp of t,
    so rays stalled at the surface until max_samples and were counted misses."""
    o, d, exact, _ = _sphere_rays()
    res = march(GPIS(SphereSDF([0, 0, 0], 0.8), kernel(sigma, 0.1)), o, d, 0.0, 10.0, max_samples=2000)
    assert res.n_truncated == 0
    assert np.array_equal(res.hit, np.isfinite(exact))
    assert np.abs(res.t[res.hit] - exact[res.hit]).max() < 1e-12
    assert res.n_samples.max() < 100


@pytest.mark.parametrize("segment_length", [None, 0.3])
def test_uniform_does_not_skip_a_surface_just_inside_the_band_box(segment_length):
    """The uniform grid starts at a random offset; from the box of the band it
    used to start inside a near-deterministic sphere on rays near the box's
    faces (13% of these rays), which then hit its back or missed."""
    o, d, exact, chord = _sphere_rays()
    n_steps = 32
    res = march(GPIS(SphereSDF([0, 0, 0], 0.8), SquaredExponential(1e-6, 0.1)), o, d, 0.0, 10.0,
                method="uniform", n_steps=n_steps, segment_length=segment_length)
    spacing = (1.6 + 0.1) / (n_steps - 1) if segment_length is None else segment_length / n_steps
    resolved = chord > 2.0 * spacing
    assert resolved.sum() > 150
    assert np.all(res.hit[resolved])
    assert np.abs(res.t[resolved] - exact[resolved]).max() < spacing


@pytest.mark.parametrize("kernel", [SquaredExponential, Matern52])
def test_a_sharp_sphere_is_hit_in_front_where_the_band_box_meets_it(kernel):
    """With sigma 1e-30 the band's box touches the sphere: rays along the axis
    enter the box on the surface itself (t = 2 rounds to the entry), where half
    the first values fall inside. They used to march on from there and hit the
    back (t = 4); the start is now checked against the sign outside the box."""
    o, d = np.tile([0.0, 0.0, -3.0], (50, 1)), np.tile([0.0, 0.0, 1.0], (50, 1))
    res = march(GPIS(SphereSDF([0, 0, 0], 1.0), kernel(1e-30, 0.3)), o, d)
    assert res.n_hits == 50 and np.all(np.abs(res.t - 2.0) < 1e-12)
