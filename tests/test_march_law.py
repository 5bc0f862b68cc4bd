"""First-hit distance laws of the marchers against a dense exact reference.

Each case fixes a mean, a kernel and a family of identical rays (same
origin offset and direction), so every ray's first hit is an independent
draw from one law. The reference samples ``f`` jointly at spacing l/50 (see
``gpis_addon.gp.reference``); the marchers are compared with a two-sample
Kolmogorov-Smirnov test at level ALPHA, at fixed seeds.
"""

import numpy as np
import pytest
from scipy import stats

from gpis_addon import GPIS, Matern52, PlaneSDF, RationalQuadratic, SphereSDF, SquaredExponential, march
from gpis_addon.gp import bounds
from gpis_addon.gp.reference import circulant_first_hits, dense_first_hits

ALPHA = 1e-3
N_RAYS = 3000
N_REF = 6000
MISS = 1e9

REGIMES = {
    # (sigma, lengthscale) for an object of size 1
    "surface": (0.01, 0.3),
    "medium": (0.15, 0.25),
    "volumetric": (0.1, 0.1),
}
KERNELS = {
    "se": lambda s, l: SquaredExponential(s, l),
    "matern52": lambda s, l: Matern52(s, l),
    "rq": lambda s, l: RationalQuadratic(s, l, alpha=1.5),
}


def band(kernel, eta=1e-12):
    alpha = bounds.C1 * np.sqrt(kernel.variance * kernel.curvature) / kernel.lengthscale[0]
    return float(bounds.q_eta(eta, alpha)) * kernel.sigma


def case(mean_name, kernel):
    """Mean, ray origin/direction, march interval and reference interval."""
    b = band(kernel)
    if mean_name == "plane":
        h0 = b + 0.05
        mean = PlaneSDF([0.0, 0.0, 1.0], 0.0)
        origin, direction = np.array([0.0, 0.0, h0]), np.array([0.0, 0.0, -1.0])
        interval = (0.0, 2.0 * h0)
        return mean, origin, direction, interval, interval, lambda t: h0 - t
    impact = 0.5
    mean = SphereSDF([0.0, 0.0, 0.0], 1.0)
    origin, direction = np.array([impact, 0.0, -3.0]), np.array([0.0, 0.0, 1.0])
    entry = 3.0 - np.sqrt(1.0 - impact**2)
    # Past the sphere's centre plane mu <= -0.5, more than 5 sigma inside for
    # every regime here: a first hit beyond t = 3 has negligible probability.
    interval = (0.0, 3.0)
    ref_interval = (entry - b - 0.05, 3.0)
    return mean, origin, direction, interval, ref_interval, (
        lambda t: np.sqrt(impact**2 + (t - 3.0) ** 2) - 1.0)


def reference(kernel, mean_name, seed=11):
    _, _, _, _, (ta, tb), mu = case(mean_name, kernel)
    l = kernel.lengthscale[0]
    return dense_first_hits(kernel, mu, ta, tb, l / 50.0, N_REF, seed)


def marched(kernel, mean_name, n_rays=N_RAYS, seed=5, **kw):
    mean, o, d, (t0, t1), _, _ = case(mean_name, kernel)
    field = GPIS(mean, kernel)
    res = march(field, np.tile(o, (n_rays, 1)), np.tile(d, (n_rays, 1)), t0, t1, seed=seed,
                normals=False, **kw)
    assert np.all(np.isfinite(res.t) | (res.t == np.inf))
    return res


def ks_pvalue(a, b):
    a = np.where(np.isfinite(a), a, MISS)
    b = np.where(np.isfinite(b), b, MISS)
    return stats.ks_2samp(a, b).pvalue


_REFS = {}


def cached_reference(kname, regime, mean_name):
    key = (kname, regime, mean_name)
    if key not in _REFS:
        _REFS[key] = reference(KERNELS[kname](*REGIMES[regime]), mean_name)
    return _REFS[key]


@pytest.mark.parametrize("eta", [1e-2, 1e-4])
@pytest.mark.parametrize("mean_name", ["plane", "sphere"])
@pytest.mark.parametrize("kname", list(KERNELS))
@pytest.mark.parametrize("regime", list(REGIMES))
def test_adaptive_matches_dense_reference(regime, kname, mean_name, eta):
    kernel = KERNELS[kname](*REGIMES[regime])
    ref = cached_reference(kname, regime, mean_name)
    res = marched(kernel, mean_name, method="adaptive", eta=eta)
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}; adaptive mean {np.mean(res.t[res.hit]):.4f} vs {np.mean(ref[np.isfinite(ref)]):.4f}"


def fine_steps(kernel, mean_name):
    """Uniform N giving spacing <= l/20 on the band interval the baseline marches."""
    mean, o, d, (t0, t1), _, _ = case(mean_name, kernel)
    b = band(kernel, 1e-3)
    if mean.band_box(b) is None:
        enter, leave = mean.band_interval(o[None], d[None], b)
        span = min(t1, leave[0]) - max(t0, enter[0])
    else:
        span = min(t1, 3.0 + 1.0 + b) - max(t0, 3.0 - 1.0 - b)
    return int(np.ceil(span / (kernel.lengthscale[0] / 20.0)))


@pytest.mark.slow
@pytest.mark.parametrize("mean_name", ["plane", "sphere"])
@pytest.mark.parametrize("kname", list(KERNELS))
@pytest.mark.parametrize("regime", list(REGIMES))
def test_fine_uniform_matches_dense_reference(regime, kname, mean_name):
    kernel = KERNELS[kname](*REGIMES[regime])
    ref = cached_reference(kname, regime, mean_name)
    n = fine_steps(kernel, mean_name)
    # The dense factor costs O(N^3) per ray: fewer rays where N is large.
    n_rays = 1500 if n <= 150 else 800
    res = marched(kernel, mean_name, n_rays=n_rays, method="uniform", n_steps=n)
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e} with N = {n}"


def test_coarse_uniform_baseline_is_biased_on_fine_fuzz():
    """N = 32 (the baseline's default) over a band 30 lengthscales deep."""
    kernel = SquaredExponential(0.05, 0.02)
    ref = reference(kernel, "plane")
    res = marched(kernel, "plane", method="uniform", n_steps=32)
    p = ks_pvalue(res.t, ref)
    assert p < ALPHA
    # Coarse grids miss thin excursions across zero: their hits come late.
    assert np.mean(res.t[res.hit]) > np.mean(ref[np.isfinite(ref)])
    adaptive = marched(kernel, "plane", method="adaptive", eta=1e-3)
    assert ks_pvalue(adaptive.t, ref) > ALPHA


@pytest.mark.parametrize("kname", ["se", "matern52"])
def test_adaptive_on_long_grazing_rays_matches_dense_reference(kname):
    """Rays passing 0.1 outside a unit sphere through a volumetric band: many
    conditioned values on one ray, the stiffest case for the sampler."""
    kernel = KERNELS[kname](0.1, 0.1)
    impact = 1.1
    mu = lambda t: np.sqrt(impact**2 + (t - 3.0) ** 2) - 1.0
    ref = dense_first_hits(kernel, mu, 1.0, 5.0, kernel.lengthscale[0] / 50.0, N_REF, seed=3)
    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), kernel)
    o = np.tile([impact, 0.0, -3.0], (N_RAYS, 1))
    d = np.tile([0.0, 0.0, 1.0], (N_RAYS, 1))
    res = march(field, o, d, 0.0, 6.0, seed=1, normals=False)
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}: hit probability {res.hit.mean():.3f} vs {np.isfinite(ref).mean():.3f}"


def long_chord(kname):
    """Grazing rays (slope 1/10) into a plane's volumetric layer, lengthscale 1/45 of its
    depth (|mu| <= Q_eta sigma at eta = 1e-3): the first hit comes 100-250 lengthscales
    inside the band, after ~250 samples."""
    kernel = KERNELS[kname](0.1, 0.02)
    slope, h0 = 0.1, 0.5
    d = np.array([np.sqrt(1.0 - slope**2), 0.0, -slope])
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), kernel)
    return field, np.array([0.0, 0.0, h0]), d, (0.0, 9.0), lambda t: h0 - slope * t


_LONG = {}


def long_chord_pvalue(kname, **kw):
    field, o, d, (t0, t1), mu = long_chord(kname)
    if kname not in _LONG:
        _LONG[kname] = circulant_first_hits(field.kernel, mu, t0, t1, field.kernel.lengthscale[0] / 50.0,
                                            N_REF, seed=3)
    res = march(field, np.tile(o, (N_RAYS, 1)), np.tile(d, (N_RAYS, 1)), t0, t1, seed=1, normals=False, **kw)
    return ks_pvalue(res.t, _LONG[kname]), res


@pytest.mark.slow
@pytest.mark.parametrize("kname", list(KERNELS))
def test_default_window_on_long_chords_matches_dense_reference(kname):
    # The Cholesky sampler's window (Matern rays would otherwise take the
    # exact state-space path, which needs no window).
    p, res = long_chord_pvalue(kname, markov=False)
    assert res.sampler == "cholesky"
    assert res.n_pruned > 0  # the window is in use
    assert p > ALPHA, f"KS p-value {p:.2e}: mean hit {np.mean(res.t[res.hit]):.4f}"


@pytest.mark.slow
def test_too_small_window_is_detected():
    """Negative control: conditioning on the last two points only changes the law."""
    p, _ = long_chord_pvalue("se", n_max=2)
    assert p < ALPHA, f"KS p-value {p:.2e}"


@pytest.mark.parametrize("mean_name", ["plane", "sphere"])
def test_published_uniform_marches_the_whole_ray_and_matches_dense_reference(mean_name):
    """``band_clip=False`` (the published baseline): fixed segments from t_min to
    t_max, nothing culled, and at a fine spacing the same first-hit law."""
    kernel = KERNELS["se"](*REGIMES["volumetric"])
    ref = cached_reference("se", "volumetric", mean_name)
    l = kernel.lengthscale[0]
    n_steps, segment = 16, l
    _, _, _, (t0, t1), _, _ = case(mean_name, kernel)
    res = marched(kernel, mean_name, method="uniform", n_steps=n_steps, segment_length=segment,
                  band_clip=False)
    assert res.n_culled == 0
    misses = ~res.hit
    assert np.all(res.n_samples[misses] == n_steps * np.ceil((t1 - t0) / segment - 1e-12))
    clipped = marched(kernel, mean_name, method="uniform", n_steps=n_steps,
                      segment_length=segment)
    # The plane case's interval lies inside the band; the sphere's reaches beyond it.
    assert res.total_samples >= clipped.total_samples
    if mean_name == "sphere":
        assert res.total_samples > clipped.total_samples
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}"


class _PlaneWithoutLocalSlope(PlaneSDF):
    """The same plane, stepped with its global Lipschitz constant only."""

    has_local_slope = False


@pytest.mark.parametrize("kname", ["se", "matern52"])
def test_local_slope_on_grazing_surface_like_rays_keeps_the_law(kname):
    """A rough, surface-like prior on a plane seen at 1.4 degrees: the plane's
    exact slope along the ray (0.024) replaces its Lipschitz constant (1) in the
    local step. The first hits still match the dense reference, with at least
    1.5 times fewer samples."""
    kernel = KERNELS[kname](0.005, 0.05)
    slope = np.sin(np.radians(1.4))
    h0 = band(kernel) + 0.01
    t1 = 2.0 * h0 / slope
    d = np.array([np.cos(np.radians(1.4)), 0.0, -slope])
    mu = lambda t: h0 - slope * t
    ref = circulant_first_hits(kernel, mu, 0.0, t1, kernel.lengthscale[0] / 50.0, N_REF, seed=3)
    o, dirs = np.tile([0.0, 0.0, h0], (N_RAYS, 1)), np.tile(d, (N_RAYS, 1))
    runs = [march(GPIS(mean, kernel), o, dirs, 0.0, t1, seed=1, normals=False)
            for mean in (PlaneSDF([0.0, 0.0, 1.0], 0.0), _PlaneWithoutLocalSlope([0.0, 0.0, 1.0], 0.0))]
    local, global_ = runs
    p = ks_pvalue(local.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}: hit probability {local.hit.mean():.3f} vs {np.isfinite(ref).mean():.3f}"
    assert global_.total_samples > 1.5 * local.total_samples


def test_local_slopes_bound_the_mean_along_the_ray():
    """The plane's local slope is the exact rate of change of its mean along each
    direction, everywhere; an affine mean scales it; other means keep Lambda_mu."""
    from gpis_addon import AffineMean, BoxSDF
    rng = np.random.default_rng(4)
    x = rng.normal(size=(500, 3))
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s = rng.uniform(0.0, 50.0, 500)
    plane = PlaneSDF([1.0, -2.0, 0.5], 0.3)
    for mean, scale in ((plane, 1.0), (AffineMean(plane, 2.5, 0.1), 2.5)):
        slope, reach = mean.local_slope(x, d)
        rate = np.abs(mean.value(x + s[:, None] * d) - mean.value(x)) / s
        assert mean.has_local_slope and reach == np.inf
        np.testing.assert_allclose(slope, rate, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(slope, scale * np.abs(d @ plane.normal), rtol=1e-12)
    box = BoxSDF([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    slope, reach = box.local_slope(x, d)
    assert not box.has_local_slope and reach == np.inf and np.all(slope == box.lipschitz)
