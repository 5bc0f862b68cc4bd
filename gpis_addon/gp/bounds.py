"""Probabilistic bounds on a 1D GP along a ray (the seed's eq. (1)-(2)).

Along a ray ``f(t) = mu(t) + g(t)`` with ``sigma^2 = sup k(t, t)``,
``M = sup |d^2 k / ds dt|`` and ``Lambda_mu`` the Lipschitz constant of ``mu``.
Assuming ``f(t_i) > 0`` (use ``-f`` otherwise), each of

    inf_[t_i, t_i + D] f >= mu(t_i) - Lambda_mu D - Q_eta sigma      (long range)
    inf_[t_i, t_i + D] f >= f(t_i) - (Lambda_mu + C_eta sqrt(M)) D    (local)

holds with probability at least ``1 - eta``, with

    C_1   = sum_{n>=1} 2^-(n+1) sqrt(2 log 2^n)  ~ 0.793135
    C_eta = C_1 + sqrt(-2 log eta)
    Q_eta = min_{0 < kappa < sqrt(2 pi) / eta}
            kappa (C_1 sqrt(M) / Lambda_mu + 1) + sqrt(2) erfcinv(kappa eta sqrt(2 / pi)).
"""

import functools

import numpy as np
from scipy.special import erfcinv

from .. import validation


def _c1(terms=400):
    n = np.arange(1, terms + 1, dtype=np.float64)
    return float(np.sum(2.0 ** -(n + 1) * np.sqrt(2.0 * n * np.log(2.0))))


C1 = _c1()


def c_eta(eta):
    """``C_eta = C_1 + sqrt(-2 log eta)`` of eq. (2)."""
    eta = validation.open_unit_interval("eta", eta)
    return C1 + np.sqrt(-2.0 * np.log(eta))


def q_eta(eta, alpha, iterations=100):
    """``Q_eta`` of eq. (2) for ``alpha = C_1 sqrt(M) / Lambda_mu`` (array-valued).

    Minimises ``h(kappa) = kappa (alpha + 1) + sqrt2 erfcinv(kappa c)`` with
    ``c = eta sqrt(2/pi)`` over ``0 < kappa c <= 1``. The seed states the range
    ``kappa c < 2``, but its step-function comparison of Section 1.3 needs the
    Gaussian tail to decrease, i.e. ``u >= alpha delta``, which
    ``erfcinv(kappa c) >= 0`` guarantees; past ``kappa c = 1`` the objective
    falls to minus infinity and the bound is void. On ``(0, 1/c]`` erfcinv is
    convex, so ``h`` is convex with ``h'(1/c) = alpha + 1 - eta > 0``: a
    golden-section search on ``log kappa`` finds the interior minimum.
    Vectorised over ``alpha``.
    """
    eta = validation.open_unit_interval("eta", eta)
    alpha = np.asarray(alpha, dtype=np.float64)
    if np.any(~np.isfinite(alpha)) or np.any(alpha < 0):
        raise validation.ArgumentError("alpha must be finite and non-negative")
    if alpha.ndim and alpha.size > 1:
        if np.all(alpha == alpha.flat[0]):
            # An isotropic kernel gives every ray the same value.
            return np.full(alpha.shape, q_eta(eta, alpha.flat[0], iterations))
        unique, inverse = np.unique(alpha, return_inverse=True)
        if unique.size < alpha.size:
            return q_eta(eta, unique, iterations)[inverse].reshape(alpha.shape)
    if alpha.size <= _CACHED_BELOW:
        # A march asks for the same few values again and again (one per kernel and
        # direction scale): those are kept.
        values = [_q_eta_of(eta, float(x), iterations) for x in alpha.ravel()]
        return np.float64(values[0]) if alpha.ndim == 0 else np.reshape(values, alpha.shape)
    return _golden_section(eta, alpha, iterations)


_CACHED_BELOW = 8


@functools.lru_cache(maxsize=1024)
def _q_eta_of(eta, alpha, iterations):
    return float(_golden_section(eta, np.array([alpha]), iterations)[0])


def _golden_section(eta, alpha, iterations):
    c = eta * np.sqrt(2.0 / np.pi)

    def h(log_kappa):
        kappa = np.exp(log_kappa)
        return kappa * (alpha + 1.0) + np.sqrt(2.0) * erfcinv(np.minimum(kappa * c, 1.0))

    g = (np.sqrt(5.0) - 1.0) / 2.0
    a = np.full(alpha.shape, -40.0)
    b = np.full(alpha.shape, -np.log(c))
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = h(x1), h(x2)
    for _ in range(iterations):
        left = f1 < f2
        a = np.where(left, a, x1)
        b = np.where(left, x2, b)
        new = np.where(left, b - g * (b - a), a + g * (b - a))
        f_new = h(new)
        x1, x2, f1, f2 = (
            np.where(left, new, x2),
            np.where(left, x1, new),
            np.where(left, f_new, f2),
            np.where(left, f1, f_new),
        )
    return h(0.5 * (a + b))


def step_length(f_i, mu_i, band, lipschitz, local_rate):
    """The larger of the long-range and local safe steps of eq. (1).

    With ``s = sign(f_i)``, ``band = Q_eta sigma`` and ``local_rate =
    Lambda_mu + C_eta sqrt(M)``: ``D_long = (s mu_i - Q_eta sigma) /
    Lambda_mu`` and ``D_local = |f_i| / (Lambda_mu + C_eta sqrt(M))``;
    negative values mean that bound gives no step. Arrays broadcast.
    """
    signed_mu = np.where(f_i >= 0.0, mu_i, -mu_i)
    signed_mu -= band
    signed_mu /= lipschitz
    return np.maximum(signed_mu, np.abs(f_i) / local_rate)
