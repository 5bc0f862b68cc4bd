"""The online sampler against analytic moments and exact factor algebra."""

import numpy as np
import pytest

from gpis_addon import Matern52, RationalQuadratic, SquaredExponential
from gpis_addon.gp.sampler import OnlineSampler, window_slack
from gpis_addon.marching.memory import RayMemory

N_DRAWS = 100_000


def along_z(n):
    """Unit directions: for an isotropic kernel sqrt(d^T A d) = 1 / lengthscale."""
    return np.tile([0.0, 0.0, 1.0], (n, 1))


def gram(kernel, t, sqrt_a, nugget=0.0):
    """``K`` of the values at ``t``, plus the sampler's nugget on the diagonal if given."""
    K = kernel.variance * kernel.phi(np.abs(t[:, None] - t[None, :]) * sqrt_a)
    return K + nugget * kernel.variance * np.eye(t.size)


@pytest.mark.parametrize("kernel", [SquaredExponential(0.7, 0.4), Matern52(1.3, 0.25),
                                    RationalQuadratic(0.5, 0.3, alpha=0.8)])
def test_joint_law_equals_batch_sampling(kernel):
    """Online draws at fixed points, in a shuffled order, have mean mu and covariance K."""
    t = np.array([0.3, 0.0, 0.9, 0.45, 0.2, 1.4])
    mu = np.array([0.5, -0.2, 0.1, 0.0, 1.0, -1.0])
    sqrt_a = 1.0 / kernel.lengthscale[0]
    rng = np.random.default_rng(42)
    s = OnlineSampler(kernel, along_z(N_DRAWS), capacity=2)
    f = np.stack([s.draw(np.full(N_DRAWS, ti), np.full(N_DRAWS, mi), rng.standard_normal(N_DRAWS))
                  for ti, mi in zip(t, mu)], axis=1)
    assert s.determined == 0
    K = gram(kernel, t, sqrt_a)
    d = np.sqrt(np.diag(K))
    # Sample mean: standard error sqrt(K_ii / n); sample covariance: standard
    # error sqrt((K_ii K_jj + K_ij^2) / n). Five standard errors per entry.
    assert np.all(np.abs(f.mean(axis=0) - mu) < 5 * d / np.sqrt(N_DRAWS))
    emp = np.cov(f, rowvar=False)
    se = np.sqrt((np.outer(d**2, d**2) + K**2) / N_DRAWS)
    assert np.all(np.abs(emp - K) < 5 * se)


def test_factor_and_whitened_residuals_are_exact():
    kernel = SquaredExponential(1.0, 0.5)
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.2, 0.6, (50, 10)), axis=1)
    rng.permuted(t, axis=1, out=t)
    s = OnlineSampler(kernel, along_z(50), capacity=2)
    vals = np.stack([s.draw(t[:, i], np.zeros(50), rng.standard_normal(50)) for i in range(10)], axis=1)
    for r in range(50):
        n = s.n[r]
        tr = s.t[r, :n]
        L = s.chol[r, :n, :n]
        assert np.allclose(L @ L.T, gram(kernel, tr, 2.0, s.nugget), atol=1e-12)
        kept = np.isin(t[r], tr)
        assert np.allclose(L @ s.w[r, :n], vals[r, kept], atol=1e-10)


def test_near_determined_points_are_not_added():
    kernel = SquaredExponential(1.0, 1.0)
    s = OnlineSampler(kernel, along_z(4))
    rng = np.random.default_rng(0)
    s.draw(np.zeros(4), np.zeros(4), rng.standard_normal(4))
    f0 = s.draw(np.full(4, 1e-7), np.zeros(4), rng.standard_normal(4))
    assert np.all(s.n == 1) and s.determined == 4
    mean, var, _ = s.conditional(np.full(4, 1e-7), np.zeros(4))
    assert np.allclose(f0, mean) and np.all(var < s.determined_tol * kernel.variance)


@pytest.mark.parametrize("slack", [1, None])
@pytest.mark.parametrize("n_max", [2, 5, 16])
def test_pruning_keeps_the_exact_factor_of_the_retained_points(n_max, slack):
    """Eq. (3)-(4): after evictions the factor and residuals are those of the
    retained points, the last n_max to n_max + slack - 1 of each ray (slack 1:
    one Givens eviction per point; default: the window refactored when full)."""
    kernel = Matern52(0.8, 0.6)
    rng = np.random.default_rng(7)
    R, n = 40, 3 * n_max + 3
    t = np.cumsum(rng.uniform(0.05, 0.3, (R, n)), axis=1)
    mu = rng.normal(size=(R, n))
    s = OnlineSampler(kernel, along_z(R), n_max=n_max, slack=slack)
    vals = np.stack([s.draw(t[:, i], mu[:, i], rng.standard_normal(R)) for i in range(n)], axis=1)
    top = n_max + (window_slack(n_max) if slack is None else slack) - 1
    assert np.all((s.n >= n_max) & (s.n <= top)) and np.all(s.pruned)
    if slack == 1:
        assert np.all(s.n == n_max)
    for r in range(R):
        k = s.n[r]
        tr = s.t[r, :k]
        assert np.array_equal(tr, t[r, -k:])
        L = np.linalg.cholesky(gram(kernel, tr, 1 / 0.6, s.nugget))
        assert np.allclose(s.chol[r, :k, :k], L, atol=1e-10)
        assert np.allclose(s.w[r, :k], np.linalg.solve(L, vals[r, -k:] - mu[r, -k:]), atol=1e-8)
        assert np.array_equal(s.chol[r, k:, k:], np.eye(s.capacity - k)) and not np.any(s.w[r, k:])


def se_covariance(sigma, l, items):
    """Exact covariance of values ``g(x)`` and slopes ``u . grad g(x)`` (``u`` None for a
    value) under the squared exponential: ``sigma^2 e^{-r^2/2}``, ``r = |x - y| / l``,
    its derivative ``-sigma^2 e^{-r^2/2} u.(x - y) / l^2`` and the slope variance
    ``sigma^2 / l^2`` (at most one slope per ray, so never two slopes apart)."""
    K = np.empty((len(items), len(items)))
    for i, (x, u) in enumerate(items):
        for j, (y, v) in enumerate(items):
            e = np.exp(-np.sum((x - y) ** 2) / (2 * l * l))
            if u is None and v is None:
                K[i, j] = sigma**2 * e
            elif u is not None and v is not None:
                K[i, j] = sigma**2 / l**2
            else:
                w, a, b = (u, x, y) if u is not None else (v, y, x)
                K[i, j] = -sigma**2 * e * (w @ (a - b)) / l**2
    return K


def test_memory_window_keeps_the_exact_factor_of_the_retained_slots():
    """Rays conditioned on off-ray values and a slope: while the observations are in
    the window a full window evicts its oldest slot (Givens), afterwards the window is
    cut on the draw schedule; after every draw the factor and residuals are those of
    the retained slots, the last n of what the ray was conditioned on."""
    sigma, l, n_max = 0.8, 0.5, 4
    kernel = SquaredExponential(sigma, l)
    rng = np.random.default_rng(3)
    R = 12
    d = along_z(R)
    o = rng.normal(scale=0.2, size=(R, 3))
    points = o[:, None] + rng.normal(scale=0.3, size=(R, 3, 3))
    u = rng.normal(size=(R, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    directions = np.zeros((R, 3, 3))
    directions[:, 2] = u
    count = np.where(np.arange(R) % 3 == 0, 1, 3)
    values = rng.normal(scale=0.5, size=(R, 3))
    mem = RayMemory(points, values, np.tile([False, False, True], (R, 1)), directions, count)
    s = OnlineSampler(kernel, d, n_max=n_max, memory=True)
    s.observe(o, mem)
    assert np.array_equal(s.observed, count)
    items = [[(points[r, k], u[r] if k == 2 else None) for k in range(count[r])] for r in range(R)]
    y = [list(values[r, :count[r]]) for r in range(R)]
    full_seen = False
    for i in range(3 * n_max + 2):
        t = np.full(R, 0.05 + 0.15 * i)
        mu = rng.normal(size=R)
        full_seen |= bool(np.any(s.n == s.top))
        f = s.draw(t, mu, rng.standard_normal(R))
        for r in range(R):
            items[r].append((o[r] + t[r] * d[r], None))
            y[r].append(f[r] - mu[r])
            k = s.n[r]
            K = se_covariance(sigma, l, items[r][-k:]) + s.nugget * np.diag(
                [sigma**2 / l**2 if u_ is not None else sigma**2 for _, u_ in items[r][-k:]])
            L = np.linalg.cholesky(K)
            assert np.allclose(s.chol[r, :k, :k], L, atol=1e-9), (i, r)
            assert np.allclose(s.w[r, :k], np.linalg.solve(L, y[r][-k:]), atol=1e-8), (i, r)
    assert full_seen and np.all(s.observed == 0) and np.all(s.n <= s.top - 1)


@pytest.mark.parametrize("slack", [1, None])
def test_pruned_conditionals_match_direct_conditioning_on_the_window(slack):
    kernel = SquaredExponential(1.0, 0.3)
    rng = np.random.default_rng(9)
    R = 20
    t = np.cumsum(rng.uniform(0.05, 0.2, (R, 12)), axis=1)
    s = OnlineSampler(kernel, along_z(R), n_max=4, slack=slack)
    vals = np.stack([s.draw(t[:, i], np.zeros(R), rng.standard_normal(R)) for i in range(12)], axis=1)
    t_new = t[:, -1] + 0.1
    mean, var, _ = s.conditional(t_new, np.zeros(R))
    for r in range(R):
        w = t[r, -s.n[r]:]
        K = gram(kernel, w, 1 / 0.3, s.nugget)
        k = kernel.variance * kernel.phi(np.abs(w - t_new[r]) / 0.3)
        assert np.isclose(mean[r], k @ np.linalg.solve(K, vals[r, -s.n[r]:]), atol=1e-9)
        assert np.isclose(var[r], kernel.variance * (1 + s.nugget) - k @ np.linalg.solve(K, k), atol=1e-9)


def test_dense_smooth_sequences_keep_their_law():
    """167 values at spacing l/5.6 along a ray grazing a sphere, squared exponential:
    the chance that f dips below zero somewhere matches a joint eigen-draw."""
    kernel = SquaredExponential(0.1, 0.1)
    t = np.arange(1.5, 4.5, 0.018)
    mu = np.sqrt(1.1**2 + (t - 3.0) ** 2) - 1.0
    n_draws = 4000
    cov = gram(kernel, t, 10.0)
    vals, vecs = np.linalg.eigh(cov)
    rng = np.random.default_rng(0)
    exact = mu[:, None] + (vecs * np.sqrt(np.maximum(vals, 0.0))) @ rng.standard_normal((t.size, n_draws))
    s = OnlineSampler(kernel, along_z(n_draws), max_points=200)
    online = np.stack([s.draw(np.full(n_draws, ti), np.full(n_draws, mi), rng.standard_normal(n_draws))
                       for ti, mi in zip(t, mu)])
    p1, p2 = (exact.min(axis=0) < 0).mean(), (online.min(axis=0) < 0).mean()
    se = np.sqrt(p1 * (1 - p1) * 2 / n_draws)
    assert abs(p1 - p2) < 5 * se, (p1, p2)


@pytest.mark.parametrize("kernel", [SquaredExponential(0.6, 0.3), Matern52(1.1, 0.2),
                                    RationalQuadratic(0.9, 0.25, alpha=0.7)])
def test_evictions_of_random_points_keep_the_cholesky_factor(kernel):
    """Points in random order, many evictions each: the updated factor is the Cholesky
    factor of the kept points' K + nugget, to rounding relative to sigma."""
    rng = np.random.default_rng(11)
    R, n, n_max = 30, 40, 7
    t = rng.uniform(0.0, 3.0, (R, n))
    mu = rng.normal(size=(R, n))
    s = OnlineSampler(kernel, along_z(R), n_max=n_max, determined_tol=0.0, slack=1)
    vals = np.stack([s.draw(t[:, i], mu[:, i], rng.standard_normal(R)) for i in range(n)], axis=1)
    sqrt_a = 1.0 / kernel.lengthscale[0]
    for r in range(R):
        tr = s.t[r, :n_max]
        assert np.array_equal(tr, t[r, -n_max:])
        L = np.linalg.cholesky(gram(kernel, tr, sqrt_a, s.nugget))
        assert np.allclose(s.chol[r, :n_max, :n_max], L, rtol=0, atol=1e-9 * kernel.sigma)
        assert np.allclose(s.chol[r, :n_max, :n_max] @ s.w[r, :n_max], vals[r, -n_max:] - mu[r, -n_max:],
                           rtol=0, atol=1e-9 * kernel.sigma)
