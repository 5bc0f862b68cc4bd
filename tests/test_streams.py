"""Per-ray random streams: their normals, and marches that do not depend on batching."""

import numpy as np
import pytest
from scipy import stats

from gpis_addon import GPIS, Matern52, SphereSDF, SquaredExponential, march
from gpis_addon.marching.streams import GRADIENT, VALUES, RayStreams, ray_keys


def test_stream_normals_are_independent_standard_normals():
    """KS against N(0, 1) and correlations between draws, rays, streams and the
    two halves of a pair, at 200000 values: under independence a sample
    correlation's standard error is 1/sqrt(n) = 0.0022."""
    n = 200000
    s = RayStreams(ray_keys(12345, n))
    z0 = s.normal(slice(None), 0)
    z1 = s.normal(slice(None), 1)
    g = s.normal(slice(None), 0, GRADIENT, p=3)
    assert g.shape == (3, n)
    for z in (z0, z1, g.ravel()):
        assert stats.kstest(z, "norm").pvalue > 1e-3
    bound = 5.0 / np.sqrt(n)
    # g[0] and g[2] are the cosine and sine of one Box-Muller pair: their
    # squares are correlated unless they are independent.
    for a, b in ((z0, z1), (z0, g[0]), (g[0], g[1]), (g[0], g[2]), (g[0] ** 2, g[2] ** 2),
                 (z0[:-1], z0[1:])):
        assert abs(np.corrcoef(a, b)[0, 1]) < bound
    other = RayStreams(ray_keys(12346, n)).normal(slice(None), 0)
    assert abs(np.corrcoef(z0, other)[0, 1]) < bound


def test_a_ray_draws_the_same_normal_whatever_rows_share_the_call():
    keys = ray_keys(3, 100)
    s = RayStreams(keys)
    counters = np.arange(100) % 5
    full = s.normal(slice(None), counters, VALUES)
    rows = np.array([7, 3, 99])
    assert np.array_equal(s.normal(rows, counters[rows], VALUES), full[rows])
    assert np.array_equal(RayStreams(keys[rows]).normal(slice(None), counters[rows]), full[rows])


def test_a_scalar_draw_is_the_first_value_of_a_one_vector_draw_bit_for_bit():
    s = RayStreams(ray_keys(4, 1000))
    counters = np.arange(1000) % 7
    for stream in (VALUES, GRADIENT):
        scalar = s.normal(slice(None), counters, stream)
        assert np.array_equal(scalar, s.normal(slice(None), counters, stream, p=1)[0])
        assert np.array_equal(scalar, s.normal(slice(None), counters, stream, p=2)[0])


def _rays(n, seed=0):
    rng = np.random.default_rng(seed)
    o = np.tile([0.0, 0.0, -4.0], (n, 1)) + rng.normal(scale=0.01, size=(n, 3))
    d = np.column_stack([rng.uniform(-0.3, 0.3, (n, 2)), np.ones(n)])
    return o, d


@pytest.mark.parametrize("kernel", [SquaredExponential(0.05, 0.3), Matern52(0.05, 0.3)],
                         ids=["cholesky", "markov"])
def test_march_results_do_not_depend_on_batches_or_company(kernel):
    """The same keys give bit-identical hits, normals and sample counts whether
    the rays are marched all at once, in batches of 1000 or 7, or alone."""
    n = 3000
    o, d = _rays(n)
    field = GPIS(SphereSDF([0.2, 0.1, 0.0], 1.0), kernel)
    keys = ray_keys(7, n)
    whole = march(field, o, d, keys=keys)
    assert whole.hit.mean() > 0.2
    assert np.array_equal(whole.t, march(field, o, d, seed=7).t)
    runs = [march(field, o, d, keys=keys, batch_size=1000), march(field, o, d, keys=keys, batch_size=7)]
    part = slice(1000, 1400)
    alone = march(field, o[part], d[part], keys=keys[part])
    for name in ("t", "normal", "n_samples"):
        for other in runs:
            assert np.array_equal(getattr(whole, name), getattr(other, name)), name
        assert np.array_equal(getattr(whole, name)[part], getattr(alone, name)), name
