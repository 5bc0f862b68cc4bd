"""Exact first-hit reference: dense joint sampling of f on a fine grid.

All rays of a reference share one direction scale and one grid of ``t``
values, so one symmetric eigen-decomposition ``K = V diag(lambda) V^T``
serves every draw: ``f = mu + V sqrt(max(lambda, 0)) z`` is exact to working
precision (negative rounding eigenvalues are clipped). The first hit is the
first sign change on the grid, linearly interpolated.

Long chords (tens of thousands of grid points) use the circulant embedding
instead (``circulant_first_hits``): the stationary covariance on a regular
grid is the leading block of a circulant matrix ``C = F diag(lambda) F^*``
of size ``M >= 2n``; when every ``lambda >= 0`` (checked, ``M`` doubled until
it holds to rounding) the real and imaginary parts of
``F (sqrt(lambda / M) (z_1 + i z_2))`` are two independent exact draws of
``N(0, C)``, whose first ``n`` entries have covariance ``K``. O(M log M) per
pair of draws.
"""

import numpy as np

from ..validation import ArgumentError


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


def _first_hits(t, f):
    """First sign change of each column of ``f`` on the grid ``t``, interpolated (inf if none)."""
    sign = np.signbit(f)
    change = sign[1:] != sign[:-1]
    k = np.argmax(change, axis=0)
    cols = np.arange(f.shape[1])
    fa, fb = f[k, cols], f[k + 1, cols]
    return np.where(change.any(axis=0), t[k] + fa / (fa - fb) * (t[k + 1] - t[k]), np.inf)


def circulant_first_hits(kernel, mean_along, t_min, t_max, spacing, n_draws, seed, a=None, batch=20):
    """As ``dense_first_hits``, drawn by circulant embedding (see module docstring)."""
    if a is None:
        a = 1.0 / kernel.lengthscale[0] ** 2
    n = int(np.ceil((t_max - t_min) / spacing)) + 1
    t = np.linspace(t_min, t_max, n)
    h = t[1] - t[0]
    size = 1 << int(np.ceil(np.log2(2 * n)))
    for _ in range(6):
        lag = np.minimum(np.arange(size), size - np.arange(size)) * h
        lam = np.fft.fft(kernel.variance * kernel.phi(lag * np.sqrt(a))).real
        if lam.min() >= -1e-10 * lam.max():
            break
        size *= 2
    else:
        raise ArgumentError("the circulant embedding is not positive semi-definite")
    scale = np.sqrt(np.maximum(lam, 0.0) / size)
    mu = mean_along(t)
    rng = np.random.default_rng(seed)
    hits = []
    done = 0
    while done < n_draws:
        m = min(batch, (n_draws - done + 1) // 2)
        z = rng.standard_normal((m, size)) + 1j * rng.standard_normal((m, size))
        g = np.fft.fft(scale * z, axis=1)[:, :n]
        f = (mu + np.concatenate([g.real, g.imag])).T[:, :n_draws - done]
        hits.append(_first_hits(t, f))
        done += f.shape[1]
    return np.concatenate(hits)
