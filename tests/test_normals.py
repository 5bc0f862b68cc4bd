"""Sampled normals: the zero-variance limit and the conditional gradient moments."""

import numpy as np
import pytest

from gpis_addon import GPIS, Matern32, Matern52, SphereSDF, SquaredExponential, march
from gpis_addon.marching.normals import conditional_gradient_sample
from gpis_addon.gp.sampler import OnlineSampler
from gpis_addon.vectors import norms


def test_tiny_sigma_gives_the_mean_normal():
    field = GPIS(SphereSDF([0, 0, 0], 1.0), SquaredExponential(1e-9, 0.3))
    rng = np.random.default_rng(0)
    o = rng.normal(size=(500, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    target = rng.uniform(-0.5, 0.5, size=(500, 3))
    res = march(field, o, target - o, seed=1)
    assert res.n_hits == 500 and res.n_inconsistent == 0
    analytic = res.position / np.linalg.norm(res.position, axis=1, keepdims=True)
    assert np.max(np.abs(res.normal - analytic)) < 1e-6
    assert np.max(np.abs(np.linalg.norm(res.position, axis=1) - 1.0)) < 1e-7


def fd_cross_covariance(kernel, delta, h=1e-5):
    """d k(x, y) / dx at x - y = delta by central differences, (n, 3)."""
    e = np.eye(3) * h
    return np.stack([(kernel(delta + e[i]) - kernel(delta - e[i])) / (2 * h) for i in range(3)], axis=-1)


def fd_gradient_covariance(kernel, h=1e-4):
    """Cov(grad g) = -Hessian of k at 0 by central differences."""
    e = np.eye(3) * h
    H = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            H[i, j] = (kernel(e[i] + e[j]) - kernel(e[i] - e[j]) - kernel(-e[i] + e[j]) + kernel(-e[i] - e[j])) / (4 * h * h)
    return -H


ROT = np.linalg.qr(np.random.default_rng(5).normal(size=(3, 3)))[0]


@pytest.mark.parametrize("kernel", [
    SquaredExponential(0.4, 0.5),
    Matern52(0.7, [0.3, 0.6, 0.9], rotation=ROT),
    Matern32(0.5, 0.4),
])
def test_gradient_samples_have_the_conditional_moments(kernel):
    d = np.array([0.3, -0.5, 0.81])
    d /= np.linalg.norm(d)
    t = np.array([0.0, 0.17, 0.33, 0.52, 0.61])
    y = np.array([0.4, 0.25, 0.1, -0.05, -0.12])
    sqrt_a = np.sqrt(kernel.direction_scale(d))
    s = OnlineSampler(kernel, d[None])
    # Drawing with z chosen so that the residuals equal y reproduces a known ray.
    for ti, yi in zip(t, y):
        mean, var, _ = s.conditional(np.array([ti]), np.zeros(1))
        s.draw(np.array([ti]), np.zeros(1), (yi - mean) / np.sqrt(var))
    t_hit = 0.57
    n = 200_000
    rng = np.random.default_rng(2)
    bc = lambda a: np.broadcast_to(a, (n,) + a.shape[1:])
    samples = conditional_gradient_sample(kernel, bc(d[None]), np.full(n, t_hit), {"t": bc(s.t)}, bc(s.chol),
                                          bc(s.w), bc(s.n), rng.standard_normal((n, 3)))
    X = t[:, None] * d
    K = kernel.covariance_matrix(X, X)
    C = fd_cross_covariance(kernel, t_hit * d - X)  # (5, 3): Cov(g(x_j), grad g(x*))
    mean = C.T @ np.linalg.solve(K, y)
    cov = fd_gradient_covariance(kernel) - C.T @ np.linalg.solve(K, C)
    emp_mean = samples.mean(axis=0)
    emp_cov = np.cov(samples, rowvar=False)
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(emp_mean - mean) < 5 * sd / np.sqrt(n) + 1e-6)
    se = np.sqrt((np.outer(sd**2, sd**2) + cov**2) / n)
    assert np.all(np.abs(emp_cov - cov) < 5 * se + 1e-6 * np.abs(cov).max())


def test_inconsistent_normals_are_fixed_and_counted():
    """Rough Matern 3/2 near a silhouette: a few sampled gradients contradict the bracket."""
    field = GPIS(SphereSDF([0, 0, 0], 1.0), Matern32(0.08, 0.1))
    n = 4000
    rng = np.random.default_rng(0)
    o = np.tile([0.0, 0.0, -3.0], (n, 1))
    d = np.column_stack([rng.uniform(-0.35, 0.35, (n, 2)), np.ones(n)])
    res = march(field, o, d, seed=3)
    hit = res.hit
    assert np.all(np.isfinite(res.normal))
    assert np.allclose(np.linalg.norm(res.normal[hit], axis=1), 1.0)
    assert 0 < res.n_inconsistent == int(res.inconsistent.sum()) < n // 10
    # After the fix every normal agrees with the side the ray crossed from.
    along = np.einsum("ri,ri->r", res.normal[hit], d[hit])
    assert np.all(along[res.inconsistent[hit]] != 0.0)


def test_a_batch_where_every_ray_hits_gives_the_same_hits_as_one_with_misses():
    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), SquaredExponential(0.1, 0.3))
    n = 500
    o = np.tile([0.3, 0.0, -3.0], (n, 1))
    d = np.tile([0.0, 0.0, 1.0], (n, 1))
    every = march(field, o, d, 0.0, 6.0, seed=3)
    assert np.all(every.hit)
    # The same rays followed by rays that pass far from the sphere.
    some = march(field, np.vstack([o, o + [5.0, 0.0, 0.0]]), np.vstack([d, d]), 0.0, 6.0, seed=3)
    assert not np.any(some.hit[n:])
    for name in ("t", "position", "normal", "inconsistent"):
        assert np.array_equal(getattr(every, name), getattr(some, name)[:n]), name
        assert not np.any(getattr(some, name)[n:] if name != "t" else np.isfinite(some.t[n:])), name
    assert np.allclose(norms(every.normal), 1.0)


def test_norms_are_the_values_of_numpy_s_norm():
    rng = np.random.default_rng(8)
    v = rng.normal(size=(1000, 3)) * np.exp(rng.uniform(-30, 30, (1000, 1)))
    assert np.array_equal(norms(v), np.linalg.norm(v, axis=1))
    assert np.array_equal(norms(v.reshape(10, 100, 3)), np.linalg.norm(v.reshape(10, 100, 3), axis=-1))
