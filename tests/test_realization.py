"""Grid realizations by circulant embedding: law, geometry, reports, refusals.

The covariance tests are z-tests: for each lag ``L`` every realization ``r``
gives ``s_r = mean_p g(p) g(p + L)`` over the node pairs of the grid; the
``s_r`` are independent across realizations, so ``mean(s_r)`` has the
standard error ``std(s_r) / sqrt(R)`` estimated from the samples, and
``E[s_r] = k(h L)`` exactly when the law is right. The critical value is
Bonferroni's for a family-wise false alarm rate ``ALPHA`` over every z-test
of this file.
"""

import re

import numpy as np
import pytest
from scipy.stats import norm

from gpis_addon.field import GPIS
from gpis_addon.gp.kernels import Matern52, SquaredExponential
from gpis_addon.geometry.means import AffineMean, PlaneSDF, SphereSDF
from gpis_addon.realization.grid import (
    DEFAULT_RESOLUTION,
    NODES_PER_LENGTHSCALE,
    RealizationSampler,
    realization_mesh,
    sample_realization_grid,
    sample_realizations,
)


def rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


MIRRORED_LAGS = [((3, 1, -3), (-3, 1, -3)), ((2, 3, 2), (2, -3, 2)), ((3, -1, 3), (3, -1, -3))]
LAGS = [(0, 0, 0), (1, 0, 0), (0, 2, 0), (0, 0, 3), (2, 2, 2)] + [lag for pair in MIRRORED_LAGS for lag in pair]
COVARIANCE_CASES = 3
CLIPPED_TESTS = 1
ALPHA = 1e-3
Z_CRIT = norm.isf(ALPHA / (2 * (COVARIANCE_CASES * len(LAGS) + CLIPPED_TESTS)))
REALIZATIONS = 150
NODES = 24
ANISOTROPIC = Matern52(1.0, (0.45, 0.3, 0.25), rotation=rotation(4))


def lagged_products(g, lag):
    """``mean_p g[p] g[p + lag]`` per realization, for g of shape (R, n, n, n)."""
    a, b = [slice(None)], [slice(None)]
    for d, n in zip(lag, g.shape[1:]):
        a.append(slice(0, n - d) if d >= 0 else slice(-d, n))
        b.append(slice(d, n) if d >= 0 else slice(0, n + d))
    return (g[tuple(a)] * g[tuple(b)]).mean(axis=(1, 2, 3))


def perturbations(kernel, count, seed):
    """``g = f - mu`` on a NODES^3 grid with spacing min_lengthscale / 4 (plane mean z)."""
    h = kernel.min_lengthscale / NODES_PER_LENGTHSCALE
    side = (NODES - 3) * h
    field = GPIS(PlaneSDF((0.0, 0.0, 1.0), 0.0), kernel)
    grids = sample_realizations(field, count, seed=seed, spacing=h, bounds=((0, 0, 0), (side,) * 3))
    z = grids[0].node_positions(2)
    return np.array([grid.values - z[None, None, :] for grid in grids]), grids[0]


@pytest.mark.slow
@pytest.mark.parametrize(
    "kernel",
    [
        SquaredExponential(0.7, 0.4),
        Matern52(1.3, 0.4),
        ANISOTROPIC,
    ],
    ids=["squared_exponential", "matern52", "anisotropic_matern52"],
)
def test_covariance_at_lags_matches_the_kernel(kernel):
    g, grid = perturbations(kernel, REALIZATIONS, seed=11)
    assert g.shape[1:] == (NODES,) * 3
    assert grid.exact and grid.clipped_weight < 1e-12
    h = grid.spacing
    for lag in LAGS:
        s = lagged_products(g, lag)
        expected = float(kernel(h * np.asarray(lag, dtype=np.float64)))
        standard_error = s.std(ddof=1) / np.sqrt(len(s))
        assert standard_error < 0.03 * kernel.variance, "too few samples for a meaningful test"
        z = (s.mean() - expected) / standard_error
        assert abs(z) < Z_CRIT, f"lag {lag}: {s.mean():.4f} vs k = {expected:.4f} (z = {z:.2f})"


def test_anisotropic_lags_are_told_apart():
    """Mirroring a lag along any one axis changes the rotated kernel by far more than the
    standard error bound above, so the covariance test sees a wrong symmetry of the torus."""
    h = ANISOTROPIC.min_lengthscale / NODES_PER_LENGTHSCALE
    for lag, mirrored in MIRRORED_LAGS:
        a = float(ANISOTROPIC(h * np.asarray(lag, dtype=np.float64)))
        b = float(ANISOTROPIC(h * np.asarray(mirrored, dtype=np.float64)))
        assert abs(a - b) > 5 * 0.03


def test_clipped_eigenvalues_are_reported_with_their_variance_inflation():
    """A lengthscale far beyond a small torus: negative eigenvalues, clipped and reported."""
    kernel = SquaredExponential(1.0, 4.0)
    field = GPIS(PlaneSDF((0.0, 0.0, 1.0), 0.0), kernel)
    sampler = RealizationSampler(field, spacing=0.25, bounds=((0, 0, 0), (2.5, 2.5, 2.5)), max_bytes=2.5e6)
    rng = np.random.default_rng(5)
    grids = [sampler.draw(rng) for _ in range(2000)]
    grid = grids[0]
    assert not grid.exact
    assert 0.05 < grid.clipped_weight < 0.5
    z_nodes = grid.node_positions(2)
    s = np.array([np.mean((gr.values - z_nodes[None, None, :]) ** 2) for gr in grids])
    expected = kernel.variance * grid.variance_inflation
    standard_error = s.std(ddof=1) / np.sqrt(len(s))
    assert (grid.variance_inflation - 1.0) * kernel.variance > 4 * standard_error
    z = (s.mean() - expected) / standard_error
    assert abs(z) < Z_CRIT, f"variance {s.mean():.4f} vs reported {expected:.4f} (z = {z:.2f})"


def test_small_sigma_zero_crossings_lie_on_the_mean_sphere():
    center, radius = np.array([0.3, -0.2, 0.1]), 1.0
    field = GPIS(SphereSDF(center, radius), SquaredExponential(1e-9, 0.5))
    grid = sample_realization_grid(field, resolution=32, seed=2)
    h = grid.spacing[0]
    axes = [grid.node_positions(a) for a in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    nodes = np.stack([x, y, z], axis=-1)
    mu = np.linalg.norm(nodes - center, axis=-1) - radius
    clear = np.abs(mu) > 1e-6
    assert np.array_equal(np.sign(grid.values[clear]), np.sign(mu[clear]))
    for face in (grid.values[0], grid.values[-1], grid.values[:, 0], grid.values[:, -1],
                 grid.values[:, :, 0], grid.values[:, :, -1]):
        assert np.all(face > 0.0), "the grid must enclose the surface"
    crossings = 0
    for a in range(3):
        v0 = np.moveaxis(grid.values, a, 0)[:-1]
        v1 = np.moveaxis(grid.values, a, 0)[1:]
        p0 = np.moveaxis(nodes, a, 0)[:-1]
        p1 = np.moveaxis(nodes, a, 0)[1:]
        cross = (v0 < 0) != (v1 < 0)
        t = v0[cross] / (v0[cross] - v1[cross])
        points = p0[cross] + t[:, None] * (p1[cross] - p0[cross])
        assert np.all(np.abs(np.linalg.norm(points - center, axis=1) - radius) <= h)
        crossings += len(points)
    assert crossings > 1000


def test_mesh_of_a_small_sigma_sphere_is_closed_outward_and_on_the_sphere():
    pytest.importorskip("skimage")
    center, radius = np.array([0.0, 0.5, -0.25]), 0.8
    field = GPIS(SphereSDF(center, radius), Matern52(1e-9, 0.4))
    grid = sample_realization_grid(field, resolution=24, seed=0)
    vertices, faces = realization_mesh(grid)
    assert len(faces) > 500
    assert np.all(np.abs(np.linalg.norm(vertices - center, axis=1) - radius) <= grid.spacing[0])
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    assert np.all(np.linalg.norm(cross, axis=1) > 0.0)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert np.all(uses == 2), "every edge is shared by exactly two faces"
    volume = np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0
    assert abs(volume - 4.0 / 3.0 * np.pi * radius**3) < 0.02 * volume


def test_mesh_is_empty_without_a_sign_change():
    pytest.importorskip("skimage")
    field = GPIS(PlaneSDF((0.0, 0.0, 1.0), -10.0), SquaredExponential(1e-3, 0.5))
    grid = sample_realization_grid(field, resolution=8, bounds=((0, 0, 0), (1, 1, 1)), seed=0)
    vertices, faces = realization_mesh(grid)
    assert vertices.shape == (0, 3) and faces.shape == (0, 3)


def test_grid_spacing_follows_resolution_and_lengthscale():
    sphere = SphereSDF((0.0, 0.0, 0.0), 1.0)
    coarse_kernel = SquaredExponential(0.01, 1.0)
    sampler = RealizationSampler(GPIS(sphere, coarse_kernel), resolution=20)
    lo, hi = sphere.band_box(sampler.band_width)
    assert sampler.spacing[0] == pytest.approx((hi - lo).max() / 20)
    assert np.all(sampler.origin <= lo - sampler.spacing[0] * (1 - 1e-9))
    assert np.all(sampler.origin + sampler.spacing * (np.array(sampler.shape) - 1) >= hi + sampler.spacing[0] * (1 - 1e-9))
    assert sampler.band_width == pytest.approx(norm.isf(1e-6) * 0.01)

    fine_kernel = SquaredExponential(0.01, (0.2, 0.1, 0.3))
    sampler = RealizationSampler(GPIS(sphere, fine_kernel), resolution=20)
    assert sampler.spacing[0] == pytest.approx(0.1 / NODES_PER_LENGTHSCALE)

    default = RealizationSampler(GPIS(sphere, coarse_kernel))
    lo, hi = sphere.band_box(default.band_width)
    assert default.spacing[0] == pytest.approx((hi - lo).max() / DEFAULT_RESOLUTION)


def test_seeds_are_reproducible_and_distinct():
    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), Matern52(0.1, 0.5))
    a = sample_realization_grid(field, resolution=12, seed=7)
    b = sample_realization_grid(field, resolution=12, seed=7)
    c = sample_realization_grid(field, resolution=12, seed=8)
    several = sample_realizations(field, 3, resolution=12, seed=7)
    assert np.array_equal(a.values, b.values)
    assert np.array_equal(a.values, several[0].values)
    assert not np.array_equal(a.values, c.values)
    assert not np.array_equal(several[0].values, several[1].values)
    assert np.all(np.isfinite(a.values))


FIELD = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.1, 0.5))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"resolution": 0}, "resolution"),
        ({"resolution": 1}, "resolution"),
        ({"resolution": 2.5}, "resolution"),
        ({"resolution": True}, "resolution"),
        ({"spacing": -0.1}, "spacing"),
        ({"spacing": float("nan")}, "spacing"),
        ({"spacing": 0.5}, "spacing"),
        ({"spacing": 0.01, "resolution": 10}, "spacing"),
        ({"tolerance": 0.0}, "tolerance"),
        ({"tolerance": 1.0}, "tolerance"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"max_bytes": 0}, "max_bytes"),
        ({"bounds": ((0, 0, 0), (1, 1))}, "bounds"),
        ({"bounds": ((0, 0, 0), (1, -1, 1))}, "bounds"),
        ({"bounds": ((0, 0, 0), (1, np.nan, 1))}, "bounds"),
        ({"bounds": 3.0}, "bounds"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        sample_realization_grid(FIELD, **kwargs)


def test_bad_count_and_field():
    with pytest.raises(ValueError, match="^count"):
        sample_realizations(FIELD, 0)
    with pytest.raises(ValueError, match="^field"):
        sample_realization_grid(object())
    plane = GPIS(PlaneSDF((0.0, 0.0, 1.0), 0.0), SquaredExponential(0.1, 0.5))
    with pytest.raises(ValueError, match="^bounds"):
        sample_realization_grid(plane)


def test_memory_refusal_gives_the_needed_size():
    with pytest.raises(ValueError, match="^a 3003x3003x3003 grid .* more than the memory limit") as info:
        RealizationSampler(FIELD, resolution=3000)
    needed = float(re.search(r"needs ([0-9.]+) GiB", str(info.value)).group(1))
    sampler_limit = 4.0
    assert needed > sampler_limit
    n = 3000 + 3
    assert needed >= 32 * (2 * n - 1) ** 3 / 2**30 * 0.99
    assert str(info.value).endswith("; lower the resolution")
    small = RealizationSampler(FIELD, resolution=16)
    with pytest.raises(ValueError, match="more than the memory limit"):
        RealizationSampler(FIELD, resolution=16, max_bytes=small.estimated_bytes / 100)


def test_memory_refusal_of_a_grid_set_by_the_lengthscale_names_what_sizes_it():
    """With the spacing at its finest (a fourth of the lengthscale) any resolution
    gives the same grid: the refusal names the lengthscale and the band box
    (sigma and the mean's slope), not the resolution."""
    fine = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.5, 1e-3))
    messages = set()
    for resolution in (2, 64):
        with pytest.raises(ValueError, match="more than the memory limit") as info:
            RealizationSampler(fine, resolution=resolution)
        messages.add(str(info.value))
    (message,) = messages
    assert ("the spacing is 1/4 of the lengthscale, so a lower resolution does not help: lengthen "
            "the lengthscale, or shrink the band box (") in message
    assert "with a smaller sigma or a steeper mean" in message


def test_a_mean_outside_the_band_on_its_whole_band_box_is_refused_before_the_torus():
    """``mu = sdf + 1.5`` is at least 0.5 on every node of its (conservative)
    band box, 50 sigma above the band: no realization can have a surface,
    and the refusal comes before the torus's spectrum is computed. Bounds
    given by the caller are drawn as asked (an empty mesh, below)."""
    field = GPIS(AffineMean(SphereSDF((0.0, 0.0, 0.0), 1.0), 1.0, 1.5), SquaredExponential(0.01, 0.3))
    sampler = RealizationSampler(field, resolution=16)
    with pytest.raises(ValueError, match=r"^the mean stays above the band .* \(its value nearest zero: 0.5\)"):
        sampler.prepare()
    assert not hasattr(sampler, "_sqrt_lam")


@pytest.mark.parametrize("resolution", [10**6, 5 * 10**8, 2**31 - 1, 10**19])
def test_a_resolution_whose_node_count_overflows_int64_is_refused(monkeypatch, resolution):
    """Node counts are exact integers: a grid of more than 2^63 nodes is refused
    with its true size (an int64 product wrapped around and let it through),
    before anything is allocated."""
    import gpis_addon.realization.grid as grid

    def allocates(*args):
        raise AssertionError("the memory check let the grid through")

    monkeypatch.setattr(grid, "_correlation_range", allocates)
    with pytest.raises(ValueError, match="more than the memory limit") as info:
        RealizationSampler(FIELD, resolution=resolution)
    needed = float(re.search(r"needs ([0-9.e+]+) GiB", str(info.value)).group(1))
    assert needed >= 32 * (2 * resolution) ** 3 / 2**30 * 0.99


@pytest.mark.parametrize("slab_nodes", [1 << 22, 1000])
def test_slab_by_slab_transforms_equal_the_whole_array_transforms(monkeypatch, slab_nodes):
    """The spectrum and a draw, computed axis by axis in slabs, equal scipy's
    3-D ``rfftn`` / ``irfftn`` of the same covariance and the same noise
    (``standard_normal(torus_shape)`` from the same seed) to round-off."""
    import scipy.fft

    from gpis_addon.realization import grid as grid_module

    monkeypatch.setattr(grid_module, "_FFT_SLAB_NODES", slab_nodes)
    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), Matern52(0.3, (0.45, 0.3, 0.25), rotation=rotation(2)))
    sampler = RealizationSampler(field, resolution=11)
    sampler.prepare()
    torus = sampler.torus_shape
    c = grid_module._wrapped_covariance(sampler.kernel, torus, sampler.spacing[0], lambda f: None)
    lam = scipy.fft.rfftn(c).real
    assert np.allclose(sampler._sqrt_lam ** 2, np.maximum(lam, 0.0), rtol=0, atol=1e-12 * lam.max())
    noise = np.random.default_rng(3).standard_normal(torus)
    g = scipy.fft.irfftn(scipy.fft.rfftn(noise) * sampler._sqrt_lam, s=torus)
    nx, ny, nz = sampler.shape
    expected = g[:nx, :ny, :nz] + sampler._mean_grid
    drawn = sampler.draw(np.random.default_rng(3)).values
    assert np.max(np.abs(drawn - expected)) <= 1e-12 * field.kernel.sigma


def test_a_draw_reports_progress_and_stops_between_slabs(monkeypatch):
    from gpis_addon.realization import grid as grid_module
    from gpis_addon.workers import Stopped

    monkeypatch.setattr(grid_module, "_FFT_SLAB_NODES", 1000)
    sampler = RealizationSampler(FIELD, resolution=12)
    sampler.prepare()
    fractions = []
    sampler.draw(np.random.default_rng(0), progress=lambda f: fractions.append(f))
    assert len(fractions) > 10 and fractions == sorted(fractions)
    assert fractions[0] == 0.0 and fractions[-1] < 1.0
    calls = []
    with pytest.raises(Stopped):
        sampler.draw(np.random.default_rng(0), progress=lambda f: calls.append(f) or len(calls) < 5)
    assert len(calls) == 5
    with pytest.raises(Stopped):
        sampler.draw(np.random.default_rng(0), should_stop=lambda: True)
