"""Stationary covariance kernels of the GP part ``g ~ GP(0, k)``.

Every kernel has the form ``k(x, y) = sigma^2 phi(r)`` with the Mahalanobis
distance ``r^2 = (x - y)^T A (x - y)`` and the precision
``A = R diag(1 / l_i^2) R^T`` (``l`` one lengthscale or three, ``R`` an
optional rotation whose columns are the principal axes).

What the marcher and the gradient sampler need from a profile ``phi``:

- ``phi(r)``: the correlation;
- ``dphi_over_r(r) = phi'(r) / r``, finite at ``r = 0``: the gradient
  cross-covariance is ``Cov(grad g(x), g(y)) = sigma^2 phi'(r)/r A (x - y)``;
- ``d2phi_q(r)``: the second derivative of the profile in ``q = r^2 / 2``,
  ``(1/r) d/dr (phi'(r)/r)``, for gradient-gradient covariances
  ``Cov(grad g(x), grad g(y)) = -sigma^2 [d2phi_q A delta delta^T A + (phi'/r) A]``
  with ``delta = x - y``;
- ``curvature = -phi''(0)``: ``Cov(grad g(x)) = sigma^2 curvature A`` and,
  along a unit direction ``d``, ``M(d) = sigma^2 curvature d^T A d``
  (the method note's section 8 table).

Restricted to a ray ``o + t d`` the kernel is the 1D stationary kernel
``k_d(tau) = sigma^2 phi(|tau| sqrt(d^T A d))``.
"""

import abc

import numpy as np

from .. import validation
from ..immutable import Immutable

_SQRT3 = np.sqrt(3.0)
_SQRT5 = np.sqrt(5.0)


def _read_only(array):
    array.flags.writeable = False
    return array


class Kernel(Immutable):
    """Base class: ``sigma``, ``lengthscale`` (scalar or 3), optional ``rotation``.

    A kernel is immutable (make a new one to change a setting). Subclasses
    give the profile's ``phi``, ``dphi_over_r``, ``d2phi_q`` (module
    docstring) and the class attribute ``curvature = -phi''(0)``; a class
    without them cannot be instantiated.
    """

    name = "kernel"

    def __init__(self, sigma, lengthscale, rotation=None):
        self.sigma = validation.setting_positive("sigma", sigma)
        ls = np.array(lengthscale, dtype=np.float64)
        if ls.ndim == 0:
            ls = np.full(3, float(ls))
        if ls.shape != (3,):
            raise validation.ArgumentError(f"lengthscale must be a number or 3 numbers, got shape {ls.shape}")
        for value in ls:
            validation.setting_positive("lengthscale", value)
        self.lengthscale = _read_only(ls)
        if rotation is None:
            rot = np.eye(3)
        else:
            rot = np.array(rotation, dtype=np.float64)
            if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
                raise validation.ArgumentError("rotation must be a finite 3x3 matrix")
            if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-8):
                raise validation.ArgumentError("rotation must be orthonormal")
        self.rotation = _read_only(rot)
        self.precision = _read_only(rot @ np.diag(1.0 / ls**2) @ rot.T)

    @property
    def variance(self):
        return self.sigma**2

    @property
    def min_lengthscale(self):
        return float(self.lengthscale.min())

    @property
    @abc.abstractmethod
    def curvature(self):
        """``-phi''(0)`` (infinite for paths without derivative)."""

    @abc.abstractmethod
    def phi(self, r):
        """The correlation ``phi(r)``."""

    @abc.abstractmethod
    def dphi_over_r(self, r):
        """``phi'(r) / r``, finite at 0."""

    @abc.abstractmethod
    def d2phi_q(self, r):
        """``(1/r) d/dr (phi'(r)/r)``."""

    def lag_covariance(self, lag, a, sqrt_a):
        """``k_d(tau) = sigma^2 phi(|tau| sqrt(a))`` at lags ``tau = lag`` along
        rays of direction scales ``a`` (``sqrt_a`` its root), broadcast
        together; ``lag`` may be overwritten."""
        return self.variance * self.phi(np.abs(lag) * sqrt_a)

    def __call__(self, delta):
        """``k(delta)`` for displacements of shape (..., 3)."""
        delta = np.asarray(delta, dtype=np.float64)
        r2 = np.einsum("...i,ij,...j->...", delta, self.precision, delta)
        return self.variance * self.phi(np.sqrt(np.maximum(r2, 0.0)))

    def covariance_matrix(self, x, y):
        """Dense ``k(x_i, y_j)`` for points (P, 3) and (Q, 3)."""
        return self(np.asarray(x)[:, None, :] - np.asarray(y)[None, :, :])

    def direction_scale(self, directions):
        """``a = d^T A d`` per unit direction, so ``k_d(tau) = k(|tau| sqrt(a))``.

        Written out over the six entries of the symmetric ``A``: a third of
        the time of the three-operand einsum, which every batch of rays pays.
        """
        d = np.asarray(directions, dtype=np.float64)
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        p = self.precision
        return (p[0, 0] * x * x + p[1, 1] * y * y + p[2, 2] * z * z
                + 2.0 * (p[0, 1] * x * y + p[0, 2] * x * z + p[1, 2] * y * z))

    def derivative_bound(self, directions):
        """``M(d) = sup |d^2 k / ds dt| = sigma^2 curvature d^T A d``."""
        return self.derivative_bound_of(self.direction_scale(directions))

    def derivative_bound_of(self, a):
        """``M`` from the direction scales ``a = d^T A d`` (``derivative_bound``)."""
        return self.variance * self.curvature * a

    def gradient_covariance(self):
        """``Cov(grad g(x)) = sigma^2 curvature A`` (3x3)."""
        return self.variance * self.curvature * self.precision


class SquaredExponential(Kernel):
    """``phi(r) = exp(-r^2 / 2)``; ``M = sigma^2 / l^2``."""

    name = "squared_exponential"
    curvature = 1.0

    def phi(self, r):
        return np.exp(-0.5 * r * r)

    def lag_covariance(self, lag, a, sqrt_a):
        """``sigma^2 exp(-a tau^2 / 2)``, in place on ``lag``: no root or absolute value."""
        np.multiply(lag, lag, out=lag)
        lag *= -0.5 * a
        np.exp(lag, out=lag)
        lag *= self.variance
        return lag

    def dphi_over_r(self, r):
        return -np.exp(-0.5 * r * r)

    def d2phi_q(self, r):
        return np.exp(-0.5 * r * r)


class Matern52(Kernel):
    """``phi(r) = (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r)``; ``M = 5 sigma^2 / (3 l^2)``."""

    name = "matern52"
    curvature = 5.0 / 3.0

    def phi(self, r):
        return (1.0 + _SQRT5 * r + (5.0 / 3.0) * r * r) * np.exp(-_SQRT5 * r)

    def dphi_over_r(self, r):
        return -(5.0 / 3.0) * (1.0 + _SQRT5 * r) * np.exp(-_SQRT5 * r)

    def d2phi_q(self, r):
        return (25.0 / 3.0) * np.exp(-_SQRT5 * r)


class Matern32(Kernel):
    """``phi(r) = (1 + sqrt3 r) exp(-sqrt3 r)``; ``M = 3 sigma^2 / l^2``.

    Once mean-square differentiable: gradients exist, second derivatives of
    the paths do not.
    """

    name = "matern32"
    curvature = 3.0

    def phi(self, r):
        return (1.0 + _SQRT3 * r) * np.exp(-_SQRT3 * r)

    def dphi_over_r(self, r):
        return -3.0 * np.exp(-_SQRT3 * r)

    def d2phi_q(self, r):
        """Singular like 1/r at 0; multiplied by ``A delta delta^T A`` it vanishes there."""
        with np.errstate(divide="ignore"):
            return np.where(r > 0, 3.0 * _SQRT3 * np.exp(-_SQRT3 * r) / np.where(r > 0, r, 1.0), 0.0)


class RationalQuadratic(Kernel):
    """``phi(r) = (1 + r^2 / (2 alpha))^(-alpha)``; ``M = sigma^2 / l^2``."""

    name = "rational_quadratic"
    curvature = 1.0

    def __init__(self, sigma, lengthscale, alpha=1.0, rotation=None):
        super().__init__(sigma, lengthscale, rotation)
        self.alpha = validation.setting_positive("alpha", alpha)

    def phi(self, r):
        return (1.0 + r * r / (2.0 * self.alpha)) ** (-self.alpha)

    def dphi_over_r(self, r):
        return -((1.0 + r * r / (2.0 * self.alpha)) ** (-self.alpha - 1.0))

    def d2phi_q(self, r):
        a = self.alpha
        return (a + 1.0) / a * (1.0 + r * r / (2.0 * a)) ** (-a - 2.0)


class Exponential(Kernel):
    """Matern 1/2: ``phi(r) = exp(-r)``. Paths are not differentiable:
    ``M = infinity``, so the adaptive marcher refuses it (use ``uniform``)."""

    name = "exponential"
    curvature = np.inf

    def phi(self, r):
        return np.exp(-r)

    def dphi_over_r(self, r):
        raise validation.ArgumentError("the exponential kernel has no gradient: its paths are not differentiable")

    def d2phi_q(self, r):
        raise validation.ArgumentError("the exponential kernel has no gradient: its paths are not differentiable")
