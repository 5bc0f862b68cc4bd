"""Band culling and the mean pre-march against per-ray references."""

import warnings

import numpy as np
import pytest

from gpis_addon.field import GPIS
from gpis_addon.geometry.culling import ray_box_interval
from gpis_addon.geometry.means import AffineMean, PlaneSDF, SphereSDF
from gpis_addon.gp import bounds
from gpis_addon.gp.kernels import Matern52, SquaredExponential
from gpis_addon.marching.adaptive import floor_at, pre_march
from gpis_addon.marching.march import march


def _random_rays(rng, n, half_width):
    """``n`` origins uniform in the cube ``[-half_width, half_width]^3`` and unit directions."""
    o = rng.uniform(-half_width, half_width, (n, 3))
    d = rng.normal(size=(n, 3))
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def _box_reference(o, d, lo, hi):
    """Entry and exit of one ray, axis by axis (a parallel axis either holds the ray or not)."""
    enter, leave = -np.inf, np.inf
    for i in range(3):
        if d[i] == 0.0:
            if not lo[i] <= o[i] <= hi[i]:
                return np.inf, -np.inf
            continue
        a, b = sorted(((lo[i] - o[i]) / d[i], (hi[i] - o[i]) / d[i]))
        enter, leave = max(enter, a), min(leave, b)
    return enter, leave


def test_ray_box_interval_matches_the_slabs_one_ray_at_a_time():
    rng = np.random.default_rng(3)
    o, d = _random_rays(rng, 400, 3.0)
    # Rays parallel to one or two axes, inside and outside those slabs.
    d[::7, 0] = 0.0
    d[::11, 1:] = 0.0
    lo, hi = np.array([-1.0, -0.5, -2.0]), np.array([1.0, 1.5, 0.5])
    enter, leave = ray_box_interval(o, d, lo, hi)
    ref = np.array([_box_reference(oi, di, lo, hi) for oi, di in zip(o, d)])
    hit = ref[:, 0] <= ref[:, 1]
    assert hit.any() and (~hit).any() and (d == 0.0).any(axis=1)[hit].any()
    assert np.array_equal(enter <= leave, hit)
    assert np.allclose(enter[hit], ref[hit, 0], rtol=0, atol=1e-12)
    assert np.allclose(leave[hit], ref[hit, 1], rtol=0, atol=1e-12)


def test_sphere_segment_range_is_the_exact_range_of_the_mean():
    rng = np.random.default_rng(4)
    sphere = SphereSDF([0.2, -0.1, 0.3], 0.8)
    o, d = _random_rays(rng, 200, 2.0)
    t0, t1 = rng.uniform(0, 1, 200), rng.uniform(1, 4, 200)
    lo, hi = sphere.segment_range(o, d, t0, t1)
    s = np.linspace(0, 1, 4001)
    t = t0[:, None] + s * (t1 - t0)[:, None]
    mu = sphere.value(o[:, None] + t[..., None] * d[:, None])
    assert np.all(lo <= mu.min(axis=1) + 1e-12) and np.all(hi >= mu.max(axis=1) - 1e-12)
    # The dense minimum is within a grid spacing's reach of the exact one.
    assert np.all(mu.min(axis=1) - lo <= ((t1 - t0) / 4000) ** 2 + 1e-12)
    assert np.allclose(hi, mu.max(axis=1), rtol=0, atol=1e-12)


@pytest.mark.parametrize("kernel", [SquaredExponential(0.3, [0.5, 1.0, 2.0],
                                                       rotation=np.linalg.qr(np.arange(9.0).reshape(3, 3) + np.eye(3))[0]),
                                    Matern52(0.2, 0.4)])
def test_direction_scale_is_the_quadratic_form_of_the_precision(kernel):
    rng = np.random.default_rng(5)
    d = rng.normal(size=(100, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ref = np.array([di @ kernel.precision @ di for di in d])
    assert np.allclose(kernel.direction_scale(d), ref, rtol=1e-14, atol=0)
    assert np.allclose(kernel.derivative_bound(d), kernel.variance * kernel.curvature * ref, rtol=1e-14, atol=0)


def test_q_eta_of_equal_values_is_the_scalar_value():
    q = bounds.q_eta(1e-3, np.full(50, 0.7))
    assert q.shape == (50,) and np.all(q == bounds.q_eta(1e-3, 0.7))


def _pre_march_reference(mean, o, d, t, t_max, band, floor, lip, max_iterations):
    """One ray: step ``(|mu| - band) / lip`` while it is at least the floor."""
    t_before, mu_before, culled = t, 0.0, False
    if not t < t_max:
        return t, t_before, mu_before, culled
    for _ in range(max_iterations):
        mu = float(mean.value((o + t * d)[None])[0])
        step = (abs(mu) - band) / lip
        if not step >= floor_at(floor, t):
            break
        t_before, mu_before, t = t, mu, t + step
        if t >= t_max:
            culled = True
            break
    return t, t_before, mu_before, culled


@pytest.mark.parametrize("max_iterations", [3, 512])
def test_pre_march_matches_a_ray_by_ray_march(max_iterations):
    rng = np.random.default_rng(6)
    n = 300
    o, d = _random_rays(rng, n, 3.0)
    t = np.zeros(n)
    t[::13] = 9.0  # already past t_max: never marched
    t_max = np.full(n, 6.0)
    band = rng.uniform(0.01, 0.2, n)
    floor = np.full(n, 1e-3)
    for mean in (SphereSDF([0.0, 0.0, 0.0], 1.0), PlaneSDF([0.0, 0.3, 1.0], 0.2)):
        got = pre_march(mean, o, d, t, t_max, band, floor, 1.0, max_iterations)
        ref = [_pre_march_reference(mean, o[i], d[i], t[i], t_max[i], band[i], floor[i], 1.0, max_iterations)
               for i in range(n)]
        for k, name in enumerate(("t", "t_before", "mu_before", "culled")):
            want = np.array([r[k] for r in ref])
            assert np.allclose(got[k], want, rtol=1e-12, atol=1e-12), name
        culled = got[3]
        assert culled.any() and (~culled).any()


def test_plane_band_interval_is_where_the_mean_is_below_the_band_top():
    rng = np.random.default_rng(5)
    plane = PlaneSDF([0.3, -0.2, 1.0], 0.4)
    o, d = _random_rays(rng, 500, 2.0)
    width = rng.uniform(0.05, 0.5, 500)
    enter, leave = plane.band_interval(o, d, width)
    down = d @ plane.normal < 0.0
    # One end is the band's outer face, the other open: the inside is kept.
    assert np.all(np.isinf(leave[down])) and np.all(np.isinf(enter[~down]))
    face = np.where(down, enter, leave)
    assert np.allclose(plane.value(o + face[:, None] * d), width, rtol=1e-9)
    for shift, expect in ((-1.0, False), (1.0, True)):
        t = face + shift * np.where(down, 1e-3, -1e-3)
        assert np.all((plane.value(o + t[:, None] * d) <= width) == expect)
    # A ray parallel to the plane is inside everywhere or nowhere.
    flat = PlaneSDF([0.0, 0.0, 1.0], 0.0)
    o = np.array([[0.0, 0.0, 0.1], [1.0, 2.0, -3.0], [0.0, 0.0, 0.5]])
    enter, leave = flat.band_interval(o, np.tile([0.6, 0.8, 0.0], (3, 1)), np.array([0.2, 0.4, 0.2]))
    assert np.array_equal(enter, [-np.inf, -np.inf, np.inf]) and np.array_equal(leave, [np.inf, np.inf, -np.inf])


@pytest.mark.parametrize("kernel", [SquaredExponential(0.1, 0.1), Matern52(0.1, 0.1)], ids=lambda k: k.name)
@pytest.mark.parametrize("mean", [PlaneSDF([0, 0, 1]), AffineMean(PlaneSDF([0, 0, 1]), 2.0, 0.05)],
                         ids=["plane", "affine plane"])
def test_rays_leaving_a_plane_without_a_far_end_stop_at_the_band(kernel, mean):
    """With ``t_max = inf`` a ray that leaves a plane without crossing used to
    take ever longer steps until ``t`` overflowed and then ``max_samples``
    steps; now it stops as a miss where it leaves the band."""
    rng = np.random.default_rng(2)
    n = 200
    o = np.column_stack([rng.uniform(-1, 1, (n, 2)), np.full(n, 0.01)])
    d = np.tile([0.3, 0.0, np.sqrt(1 - 0.09)], (n, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = march(GPIS(mean, kernel), o, d, 0.0, np.inf, seed=1, max_samples=20000)
    assert 0 < result.n_hits < n
    assert result.n_truncated == 0
    assert result.n_samples.max() < 200
    assert np.all(np.isfinite(result.t[result.hit]))


@pytest.mark.parametrize("kernel", [SquaredExponential(0.1, 0.1), Matern52(0.1, 0.1)], ids=lambda k: k.name)
@pytest.mark.parametrize("mean", [PlaneSDF([0, 0, 1]), AffineMean(PlaneSDF([0, 0, 1]), 2.0, 0.05)],
                         ids=["plane", "affine plane"])
def test_rays_heading_into_a_plane_without_a_far_end_stop_below_the_band(kernel, mean):
    """A ray that starts inside a plane (``f < 0``) and heads further in has no
    end in the plane's band interval; with ``t_max = inf`` it used to march
    until ``t`` overflowed. It now ends once the rest of the ray lies below
    the band, with the hits (bit for bit) of the same rays ended far below it."""
    rng = np.random.default_rng(2)
    n = 500
    o = np.column_stack([rng.uniform(-1, 1, (n, 2)), np.full(n, -0.01)])
    d = np.tile([0.3, 0.0, -np.sqrt(1 - 0.09)], (n, 1))
    field = GPIS(mean, kernel)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = march(field, o, d, 0.0, np.inf, seed=1, max_samples=20000)
    far = march(field, o, d, 0.0, 5.0, seed=1)
    assert 0 < result.n_hits < n
    assert result.n_truncated == 0
    assert result.n_samples.max() < 200
    assert np.array_equal(result.hit, far.hit)
    assert np.array_equal(result.t[result.hit], far.t[far.hit])
