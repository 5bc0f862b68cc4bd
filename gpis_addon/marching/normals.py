"""Normals of the realization at a hit (method note section 6).

At a hit ``x* = o + t* d`` the gradient ``grad g(x*)`` is jointly Gaussian
with the values ``g(x_j)`` drawn on the ray, ``x_j = o + t_j d``:

    Cov(grad g(x*), g(x_j)) = sigma^2 phi'(r_j)/r_j A (x* - x_j)
                            = gamma_j A d,   gamma_j = sigma^2 (phi'(r)/r)(r_j) (t* - t_j)
    Cov(grad g(x*))         = Sigma_0 = sigma^2 c_0 A     (c_0 = -phi''(0))

With the ray's Cholesky factor ``L`` and whitened residuals ``w``, the
cross-covariances ``C`` (one 3-vector per conditioning slot; memory slots
off the ray and derivative observations included, see
``slot_cross_covariance``) and ``P = L^{-1} C``, the conditional law is

    E[grad g | ray]   = P^T w
    Cov[grad g | ray] = Sigma_0 - P^T P.

The normal is ``n = grad f / |grad f|`` with ``grad f = grad mu + grad g``.
The bracket tells the sign of the along-ray slope: ``sign(grad f . d)``
must equal ``sign(f(t_hi) - f(t_lo))``. A sample violating it is
*inconsistent*: its along-ray component is replaced by the bracket's slope
(the secant, within the refinement tolerance of the true derivative) and
the ray is counted.
"""

import numpy as np

from ..gp.sampler import rays_last, solve_lower
from ..vectors import norms


def slot_cross_covariance(kernel, directions, t_hit, slots, n):
    """``Cov(grad g(x*), observation_j)`` for every slot (R, C, 3), zero in the padding.

    Value slot at ``x_j``: ``sigma^2 (phi'/r) A delta``; derivative slot
    ``u_j . grad g(x_j)``: ``-sigma^2 [d2phi_q A delta (delta^T A u_j) +
    (phi'/r) A u_j]``, with ``delta = x* - x_j = (t* - t_j) d - e_j``.
    """
    A = kernel.precision
    lag = t_hit[:, None] - slots["t"]
    delta = lag[..., None] * directions[:, None, :]
    if "e" in slots:
        delta = delta - slots["e"]
    a_delta = delta @ A.T
    r = np.sqrt(np.maximum(np.einsum("rci,rci->rc", delta, a_delta), 0.0))
    first = kernel.variance * kernel.dphi_over_r(r)
    cross = first[..., None] * a_delta
    if "deriv" in slots and np.any(slots["deriv"]):
        rows, cols = np.nonzero(slots["deriv"])
        u = slots["u"][rows, cols]
        ad = a_delta[rows, cols]
        second = kernel.variance * kernel.d2phi_q(r[rows, cols])
        cross[rows, cols] = -(second * np.einsum("ri,ri->r", ad, u))[:, None] * ad - first[rows, cols, None] * (u @ A.T)
    cross[np.arange(slots["t"].shape[1])[None, :] >= n[:, None]] = 0.0
    return cross


def _slot_sum(values):
    """``values`` (C, ..., R) summed over the slots, one slot after the other."""
    total = values[0].copy()
    for j in range(1, values.shape[0]):
        total += values[j]
    return total


def split_prior_gradient(kernel, directions, z):
    """The part of ``grad g(x*)`` that no value on the ray informs.

    With ``b = A d``, ``a = d^T A d`` and ``v = R z`` (``R R^T = A``, ``z``
    (R, 3) standard normals), ``xi = v - b (d . v) / a`` and ``zeta = (d .
    v) / sqrt(a)`` are independent, ``xi ~ N(0, A - b b^T / a)`` and ``zeta
    ~ N(0, 1)``. Every value and derivative on the ray has a cross-covariance
    with ``grad g(x*)`` parallel to ``b``, so

        grad g(x*) = (b / a) g'(t*) + sigma sqrt(c_0) xi    (c_0 = -phi''(0))

    with ``xi`` independent of the ray: only the along-ray derivative ``g'``
    needs conditioning. Returns ``(b, a, sigma sqrt(c_0) xi, zeta)``.
    """
    b = directions @ kernel.precision.T
    a = np.einsum("ri,ri->r", directions, b)
    v = z @ (kernel.rotation @ np.diag(1.0 / kernel.lengthscale)).T
    along = np.einsum("ri,ri->r", directions, v)
    xi = v - b * (along / a)[:, None]
    return b, a, kernel.sigma * np.sqrt(kernel.curvature) * xi, along / np.sqrt(a)


def conditional_gradient_sample(kernel, directions, t_hit, slots, chol, w, n, z):
    """Sample ``grad g(x*)`` given each ray's conditioning slots (batched).

    ``slots`` as kept by ``OnlineSampler`` (at least ``t``), ``chol`` (the factor ``L``,
    (R, C, C)), ``w`` (R, C), ``n`` (R,); ``z`` (R, 3) standard normals.
    With ``P = L^{-1} C``: mean ``P^T w``, covariance ``Sigma_0 - P^T P``.

    When every slot is a value on the ray itself, ``C_j = gamma_j b`` (``b =
    A d``) and only the along-ray derivative is conditioned
    (``split_prior_gradient``): with ``p = L^{-1} gamma``, ``g'(t*) | ray ~
    N(a p . w, sigma^2 c_0 a - a^2 |p|^2)``, one triangular solve and no
    matrix decomposition. Otherwise the covariance is drawn as ``mean + V
    sqrt(max(lambda, 0)) z`` from its eigen-decomposition. Either way a
    covariance that rounds to singular still gives a finite sample.
    """
    # Sums over the slots run in slot order (``_slot_sum``), so the result
    # does not depend on how far the rays' slots are padded with zeros.
    if "e" not in slots:
        b, a, transverse, zeta = split_prior_gradient(kernel, directions, z)
        lag = t_hit[:, None] - slots["t"]
        r = np.abs(lag) * np.sqrt(a)[:, None]
        gamma = kernel.variance * kernel.dphi_over_r(r) * lag
        gamma[np.arange(lag.shape[1])[None, :] >= n[:, None]] = 0.0
        pg = solve_lower(rays_last(chol), np.ascontiguousarray(gamma.T), gamma.shape[1])
        w_last = np.ascontiguousarray(w.T)
        var = kernel.variance * kernel.curvature * a - a * a * _slot_sum(pg * pg)
        slope = a * _slot_sum(pg * w_last) + np.sqrt(np.maximum(var, 0.0)) * zeta
        return b * (slope / a)[:, None] + transverse
    cross = slot_cross_covariance(kernel, directions, t_hit, slots, n)
    p = solve_lower(rays_last(chol), np.moveaxis(cross, 0, 2), cross.shape[1])
    w_last = np.ascontiguousarray(w.T)
    mean = _slot_sum(p * w_last[:, None]).T
    reduction = np.moveaxis(_slot_sum(p[:, :, None] * p[:, None, :]), 2, 0)
    cov = kernel.gradient_covariance()[None] - reduction
    vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    return mean + np.einsum("rkl,rl->rk", vecs, np.sqrt(np.maximum(vals, 0.0)) * z)


def consistent_normals(mean_gradient, gp_gradient, directions, slope):
    """Unit normals from ``grad f``, fixing samples whose along-ray slope has the wrong sign.

    Returns ``(normals, inconsistent, grad_f)`` with ``grad_f`` after the fix.
    """
    grad = mean_gradient + gp_gradient
    along = np.einsum("ri,ri->r", grad, directions)
    inconsistent = ~(along * slope > 0.0)
    if np.any(inconsistent):
        fix = grad[inconsistent] + (slope[inconsistent] - along[inconsistent])[:, None] * directions[inconsistent]
        grad[inconsistent] = fix
    length = norms(grad)[:, None]
    degenerate = ~(length[:, 0] > 0.0)
    length[degenerate] = 1.0
    normals = grad / length
    normals[degenerate] = np.where(slope[degenerate] > 0.0, 1.0, -1.0)[:, None] * directions[degenerate]
    return normals, inconsistent, grad
