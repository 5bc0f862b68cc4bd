"""Exact first-hit reference: dense joint sampling of f on a fine grid.

All rays of a reference share one direction scale and one grid of ``t``
values, so one symmetric eigen-decomposition ``K = V diag(lambda) V^T``
serves every draw: ``f = mu + V sqrt(max(lambda, 0)) z`` is exact to working
precision (negative rounding eigenvalues are clipped). The first hit is the
first sign change on the grid, linearly interpolated.
"""

import numpy as np


def dense_first_hits(kernel, mean_along, t_min, t_max, spacing, n_draws, seed, a=None, batch=2000):
    """First-hit distances (inf for a miss) of ``n_draws`` independent realizations.

    ``mean_along(t)`` gives ``mu`` on the grid; ``a = d^T A d`` of the rays
    (default: the isotropic kernel's ``1 / l^2``).
    """
    if a is None:
        a = 1.0 / kernel.lengthscale[0] ** 2
    n = int(np.ceil((t_max - t_min) / spacing)) + 1
    t = np.linspace(t_min, t_max, n)
    cov = kernel.variance * kernel.phi(np.abs(t[:, None] - t[None, :]) * np.sqrt(a))
    vals, vecs = np.linalg.eigh(cov)
    factor = vecs * np.sqrt(np.maximum(vals, 0.0))
    mu = mean_along(t)
    rng = np.random.default_rng(seed)
    hits = []
    for lo in range(0, n_draws, batch):
        m = min(batch, n_draws - lo)
        f = mu[:, None] + factor @ rng.standard_normal((n, m))
        sign = np.signbit(f)
        change = sign[1:] != sign[:-1]
        k = np.argmax(change, axis=0)
        any_change = change.any(axis=0)
        cols = np.arange(m)
        fa, fb = f[k, cols], f[k + 1, cols]
        th = t[k] + fa / (fa - fb) * (t[k + 1] - t[k])
        hits.append(np.where(any_change, th, np.inf))
    return np.concatenate(hits)
