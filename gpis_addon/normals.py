"""Normals of the realization at a hit (method note section 6).

At a hit ``x* = o + t* d`` the gradient ``grad g(x*)`` is jointly Gaussian
with the values ``g(x_j)`` drawn on the ray, ``x_j = o + t_j d``:

    Cov(grad g(x*), g(x_j)) = sigma^2 phi'(r_j)/r_j A (x* - x_j)
                            = gamma_j A d,   gamma_j = sigma^2 (phi'(r)/r)(r_j) (t* - t_j)
    Cov(grad g(x*))         = Sigma_0 = sigma^2 c_0 A     (c_0 = -phi''(0))

With ``J = L^{-1}`` and the whitened residuals ``w`` of the ray, and
``p = J gamma``, the conditional law is

    E[grad g | ray]   = (p . w) A d
    Cov[grad g | ray] = Sigma_0 - |p|^2 (A d)(A d)^T,

a rank-one reduction along ``A d``. Writing ``B = Sigma_0^{1/2}`` and
``u = B^{-1} A d / |B^{-1} A d|``, the covariance is
``B (I - beta u u^T) B`` with ``beta = |p|^2 d^T A d / (sigma^2 c_0)`` in
[0, 1], whose square root is ``B (I - (1 - sqrt(1 - beta)) u u^T)``: the
sample needs no factorisation and stays finite when ``beta`` rounds to 1.

The normal is ``n = grad f / |grad f|`` with ``grad f = grad mu + grad g``.
The bracket tells the sign of the along-ray slope: ``sign(grad f . d)``
must equal ``sign(f(t_hi) - f(t_lo))``. A sample violating it is
*inconsistent*: its along-ray component is replaced by the bracket's slope
(the secant, within the refinement tolerance of the true derivative) and
the ray is counted.
"""

import numpy as np


def _sqrt_psd(matrix):
    vals, vecs = np.linalg.eigh(matrix)
    return (vecs * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T


def conditional_gradient_sample(kernel, directions, t_hit, t_points, jinv, w, n, z):
    """Sample ``grad g(x*)`` given the ray's conditioning sets (batched).

    ``t_points`` (R, C), ``jinv`` (R, C, C), ``w`` (R, C), ``n`` (R,) as
    stored by ``OnlineSampler``; ``z`` (R, 3) standard normals.
    """
    a = kernel.direction_scale(directions)
    lag = t_hit[:, None] - t_points
    r = np.abs(lag) * np.sqrt(a)[:, None]
    gamma = kernel.variance * kernel.dphi_over_r(r) * lag
    gamma[np.arange(t_points.shape[1])[None, :] >= n[:, None]] = 0.0
    p = np.einsum("rij,rj->ri", jinv, gamma)
    ad = directions @ kernel.precision.T
    mean = np.einsum("ri,ri->r", p, w)[:, None] * ad

    c0 = kernel.curvature
    b = kernel.sigma * np.sqrt(c0) * _sqrt_psd(kernel.precision)
    binv_ad = directions @ _sqrt_psd(kernel.precision).T / (kernel.sigma * np.sqrt(c0))
    u = binv_ad / np.linalg.norm(binv_ad, axis=1, keepdims=True)
    beta = np.clip(np.einsum("ri,ri->r", p, p) * a / (kernel.variance * c0), 0.0, 1.0)
    shrink = 1.0 - np.sqrt(1.0 - beta)
    white = z - (shrink * np.einsum("ri,ri->r", u, z))[:, None] * u
    return mean + white @ b.T


def consistent_normals(mean_gradient, gp_gradient, directions, slope):
    """Unit normals from ``grad f``, fixing samples whose along-ray slope has the wrong sign.

    Returns ``(normals, inconsistent)``.
    """
    grad = mean_gradient + gp_gradient
    along = np.einsum("ri,ri->r", grad, directions)
    inconsistent = ~(along * slope > 0.0)
    if np.any(inconsistent):
        fix = grad[inconsistent] + (slope[inconsistent] - along[inconsistent])[:, None] * directions[inconsistent]
        grad[inconsistent] = fix
    length = np.linalg.norm(grad, axis=1, keepdims=True)
    degenerate = ~(length[:, 0] > 0.0)
    length[degenerate] = 1.0
    normals = grad / length
    normals[degenerate] = np.where(slope[degenerate] > 0.0, 1.0, -1.0)[:, None] * directions[degenerate]
    return normals, inconsistent
