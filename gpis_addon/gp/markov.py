"""Exact state-space sampling of Matern 3/2 and 5/2 along rays (method note section 11).

On the line ``o + t d`` a stationary kernel ``k(x, y) = sigma^2 phi(r)`` is
the 1-D kernel ``k_d(tau) = sigma^2 phi(|tau| sqrt(a))``, ``a = d^T A d``
(``gpis_addon.gp.kernels``). For Matern nu = p - 1/2 (p = 2: nu = 3/2,
p = 3: nu = 5/2) that process is Gauss-Markov in the state
``(g, g', ..., g^(p-1))``, so the values drawn on a ray (the ``f(t_i)`` of
eq. (1)) can be drawn one step at a time, exactly, in O(1) per sample.

**Scaled state.** With ``lambda = sqrt(2 nu) sqrt(a)`` and
``s_i = g^(i) / (sigma lambda^i)`` the correlation along the ray is
``kappa(x) = e^{-x} p_0(x)`` in ``x = lambda |tau|``, with
``p_0 = 1 + x`` (3/2) or ``1 + x + x^2 / 3`` (5/2), and

    Cov(s_i(t + D), s_j(t)) = K_ij(x) = (-1)^j kappa^(i+j)(x),   x = lambda D,
    kappa^(n)(x) = e^{-x} p_n(x),   p_{n+1} = p_n' - p_n.

The stationary covariance is ``P = K(0)`` (for 5/2 ``[[1, 0, -1/3],
[0, 1/3, 0], [-1/3, 0, 1]]``, the method note's ``P`` in scaled units), the
transition ``A(x) = expm(F D) = K(x) P^{-1}`` (``e^{-x}`` times a polynomial
matrix) and the process noise ``Q(x) = P - A P A^T = P - e^{-2x} Pi(x)``.
All coefficients are exact rationals computed here once.

**Short steps.** ``Q`` vanishes like ``x^(2p-1)`` in its smallest direction,
so ``P - e^{-2x} Pi(x)`` loses every digit when ``x`` is small. Below
``SERIES_BELOW`` each entry is summed from its Taylor series (exact rational
coefficients, the cancelling low orders removed), so every entry keeps full
relative precision down to ``x = 0``. The Cholesky factor of ``Q`` is then
as accurate as its entries (Cholesky is insensitive to diagonal scaling).

**Nugget discipline.** A pivot below ``PIVOT_FLOOR`` times its diagonal entry
is a direction the step determines to working precision: its factor column
is set to zero (no noise is added in it), the counterpart of the Cholesky
sampler's determined points; such pivots are counted. No nugget is added
elsewhere: the law is exact, not regularised.

**Bridges.** A probe at ``t`` between two known states ``s_a`` (at ``a``) and
``s_b`` (at ``b``) is drawn from ``s_t | s_a, s_b``; by the Markov property
this is the law given every value drawn on the ray outside ``[a, b]`` too.
With ``A1, Q1`` the step ``a -> t`` and ``A2, Q2`` the step ``t -> b``, in
information form (no subtraction of covariances):

    J    = Q1^{-1} + A2^T Q2^{-1} A2
    mean = A1 s_a + J^{-1} A2^T Q2^{-1} (s_b - A2 A1 s_a),   Cov = J^{-1},

formed from the factors ``Q1 = L1 L1^T``, ``Q2 = L2 L2^T``: with ``W_i =
L_i^{-1}`` and ``V = W_2 A2``, ``Q1^{-1} = W_1^T W_1``, ``A2^T Q2^{-1} A2 =
V^T V`` and ``A2^T Q2^{-1} = V^T W_2``. Each term belongs to one leg, so a
leg on the step table's grid takes its terms from the table.

**Step table.** A march step may be shortened at will (a shorter step only
lowers the chance of stepping over a crossing), so the marcher rounds its
steps down to the grid of the numbers ``x_k = 2^e (1 + j / 2^TABLE_BITS)``
(``j < 2^TABLE_BITS``) in ``[TABLE_LOW, TABLE_HIGH)``: the float64 values
whose significand ends after ``TABLE_BITS`` bits. Rounding down to it is
clearing the other bits, and the grid index is the float's bit pattern
shifted right (``StepTable.below``), with no logarithm. ``A(x_k)`` and the
Cholesky factor of ``Q(x_k)`` are computed once (``StepTable``). A step then
costs one gather instead of the polynomials and a factorization per ray,
and the draws stay exact; steps are less than ``2^-TABLE_BITS`` (1.6%)
shorter, so a march takes under 1% more forward steps. A refinement probe
splits its bracket into two legs that are both on the grid
(``StepTable.split``), so a bridge gathers its terms too. Steps off the
grid (the last one to ``t_max``, and the legs of a bracket it opened) are
computed as before.

Arrays put the state components first and the rays last: states are
``(p, R)``, matrices ``(p, p, R)``.
"""

from fractions import Fraction

import numpy as np

SERIES_BELOW = 0.1
SERIES_TERMS = 16
PIVOT_FLOOR = 1e-14
BRIDGE_MIN_STEP = 1e-8
TABLE_LOW, TABLE_HIGH, TABLE_BITS = 2.0**-20, 2.0**10, 6
_TABLE_SHIFT = 52 - TABLE_BITS


def _poly_derivative(c):
    return [k * c[k] for k in range(1, len(c))] or [Fraction(0)]


def _poly_add(a, b, sign=1):
    n = max(len(a), len(b))
    a = a + [Fraction(0)] * (n - len(a))
    b = b + [Fraction(0)] * (n - len(b))
    return [x + sign * y for x, y in zip(a, b)]


def _poly_mul(a, b):
    out = [Fraction(0)] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] += x * y
    return out


def _inverse(m):
    """Inverse of a small rational matrix by Gauss-Jordan elimination."""
    n = len(m)
    aug = [list(row) + [Fraction(int(i == j)) for j in range(n)] for i, row in enumerate(m)]
    for c in range(n):
        piv = next(r for r in range(c, n) if aug[r][c] != 0)
        aug[c], aug[piv] = aug[piv], aug[c]
        inv = 1 / aug[c][c]
        aug[c] = [v * inv for v in aug[c]]
        for r in range(n):
            if r != c and aug[r][c] != 0:
                f = aug[r][c]
                aug[r] = [v - f * w for v, w in zip(aug[r], aug[c])]
    return [row[n:] for row in aug]


def correlation_derivatives(order, n_max):
    """Exact coefficients of ``p_n`` (``kappa^(n) = e^{-x} p_n``), n = 0..n_max."""
    p0 = {2: [Fraction(1), Fraction(1)], 3: [Fraction(1), Fraction(1), Fraction(1, 3)]}[order]
    polys = [p0]
    for _ in range(n_max):
        polys.append(_poly_add(_poly_derivative(polys[-1]), polys[-1], -1))
    return polys


class MaternStateSpace:
    """Constants of the scaled state-space form of Matern ``nu = order - 1/2``."""

    def __init__(self, order):
        p = int(order)
        self.order = p
        self.nu = p - 0.5
        polys = correlation_derivatives(p, 2 * p - 2)
        # K_ij(x) = (-1)^j e^{-x} p_{i+j}(x), as polynomial coefficient lists.
        k_poly = [[[(-1) ** j * c for c in polys[i + j]] for j in range(p)] for i in range(p)]
        P = [[k_poly[i][j][0] for j in range(p)] for i in range(p)]
        Pinv = _inverse(P)
        a_poly = [[[Fraction(0)] for _ in range(p)] for _ in range(p)]
        for i in range(p):
            for j in range(p):
                for m in range(p):
                    a_poly[i][j] = _poly_add(a_poly[i][j], [c * Pinv[m][j] for c in k_poly[i][m]])
        # Pi(x) = K(x) P^{-1} K(x)^T (times e^{-2x}).
        pi_poly = [[[Fraction(0)] for _ in range(p)] for _ in range(p)]
        for i in range(p):
            for j in range(p):
                for m in range(p):
                    for n in range(p):
                        if Pinv[m][n] != 0:
                            term = _poly_mul(k_poly[i][m], k_poly[j][n])
                            pi_poly[i][j] = _poly_add(pi_poly[i][j], [c * Pinv[m][n] for c in term])
        # Taylor series of Q(x) = P - e^{-2x} Pi(x).
        exp2 = [Fraction((-2) ** n, _factorial(n)) for n in range(SERIES_TERMS + 1)]
        q_series = []
        for i in range(p):
            row = []
            for j in range(p):
                s = _poly_mul(exp2, pi_poly[i][j])[:SERIES_TERMS + 1]
                s = [-c for c in s]
                s[0] += P[i][j]
                assert s[0] == 0
                row.append(s)
            q_series.append(row)
        self.stationary = np.array([[float(v) for v in row] for row in P])
        self._rows, self._cols = np.tril_indices(p)
        self._a_coef = _coefficients(a_poly).reshape(p * p, -1)
        self._pi_low = _coefficients(pi_poly)[self._rows, self._cols]
        self._q_low = _coefficients(q_series)[self._rows, self._cols]
        self._p_low = self.stationary[self._rows, self._cols]
        self.stationary_chol = np.linalg.cholesky(self.stationary)
        # Start states given the first k components: s_U = G_k s_K + C_k z_U.
        self.start = {}
        for k in range(p + 1):
            pk, pu = self.stationary[:k, :k], self.stationary[k:, :k]
            g = pu @ np.linalg.inv(pk) if k else np.zeros((p - k, 0))
            cov = self.stationary[k:, k:] - g @ pu.T if k else self.stationary
            self.start[k] = (g, np.linalg.cholesky(cov) if k < p else np.zeros((0, 0)))

    def rate(self, a):
        """``lambda = sqrt(2 nu) sqrt(a)`` for direction scales ``a = d^T A d``."""
        return np.sqrt(2.0 * self.nu * np.asarray(a, dtype=np.float64))

    def transition(self, x):
        """``A(x) = expm(F D)`` in scaled units, ``(p, p, R)`` for steps ``x = lambda D >= 0``."""
        return self.step(x)[0]

    def noise(self, x):
        """``Q(x) = P - A P A^T``, ``(p, p, R)``, each entry to full relative precision."""
        low = self.step(x)[1]
        return np.array([[low[max(i, j)][min(i, j)] for j in range(self.order)] for i in range(self.order)])

    def step(self, x):
        """``(A(x), Q(x))``: ``A`` (p, p, R) and the lower triangle of ``Q`` as
        nested rows ``Q[i][j]`` (R,), ``j <= i`` (all that ``cholesky`` reads).

        Steps below ``SERIES_BELOW`` take ``Q`` from its series, the others
        from ``P - e^{-2x} Pi(x)``; each polynomial is evaluated by Horner's
        rule, entry by entry for every ray at once."""
        x = np.asarray(x, dtype=np.float64)
        p = self.order
        e = np.exp(-x)
        A = horner(self._a_coef, x)
        A *= e
        small = x < SERIES_BELOW
        if not small.any():
            low = self._regular_noise(x, e)
        elif small.all():
            low = horner(self._q_low, x)
        else:
            big = np.flatnonzero(~small)
            small = np.flatnonzero(small)
            low = np.empty((self._q_low.shape[0], x.shape[0]))
            low[:, big] = self._regular_noise(x[big], e[big])
            low[:, small] = horner(self._q_low, x[small])
        rows = [[] for _ in range(p)]
        for k, i in enumerate(self._rows):
            rows[i].append(low[k])
        return A.reshape(p, p, -1), rows

    def _regular_noise(self, x, e):
        """The lower triangle of ``Q = P - e^{-2x} Pi(x)`` (no cancellation for ``x >= SERIES_BELOW``)."""
        low = horner(self._pi_low, x)
        low *= e * e
        np.subtract(self._p_low[:, None], low, out=low)
        return low


def _factorial(n):
    out = 1
    for k in range(2, n + 1):
        out *= k
    return out


def _coefficients(polys):
    """Nested ``[i][j]`` coefficient lists as a float array ``(p, p, degree + 1)``."""
    p = len(polys)
    deg = max(len(polys[i][j]) for i in range(p) for j in range(p))
    out = np.zeros((p, p, deg))
    for i in range(p):
        for j in range(p):
            out[i, j, :len(polys[i][j])] = [float(c) for c in polys[i][j]]
    return out


class StepTable:
    """Per-step matrices of ``model`` on the grid of the module docstring,
    ``x_k`` the float64 whose bit pattern is ``(B + k) << (52 - TABLE_BITS)``,
    ``B`` that of ``TABLE_LOW``: for forward steps ``A(x_k)`` and ``L =
    chol Q(x_k)``, for the legs of bridges the terms of ``first_leg_terms`` and
    ``second_leg_terms``.
    Each group is one ``(m p^2, count)`` array, gathered in one call."""

    def __init__(self, model):
        p = self.order = model.order
        self._base = _bits(TABLE_LOW) >> _TABLE_SHIFT
        count = int((_bits(TABLE_HIGH) >> _TABLE_SHIFT) - self._base)
        self.x = ((self._base + np.arange(count, dtype=np.int64)) << _TABLE_SHIFT).view(np.float64)
        transition, noise = model.step(self.x)
        factor, self.clamped = cholesky(noise)
        precision = first_leg_terms(factor)
        gain, gram = second_leg_terms(transition, factor)
        self._forward = np.concatenate([transition, factor]).reshape(2 * p * p, count)
        self._first = np.concatenate([transition, precision]).reshape(2 * p * p, count)
        self._second = np.concatenate([transition, gain, gram]).reshape(3 * p * p, count)

    def below(self, x):
        """Per step ``x`` (R,) the index of the largest grid point ``<= x``, or
        -1 where ``x`` lies outside ``[TABLE_LOW, TABLE_HIGH)`` (or is NaN).

        Positive floats are ordered as their bit patterns, so shifting out
        the significand's low bits rounds down to the grid; a negative ``x``
        has a negative pattern, a NaN or an infinity one above the grid."""
        k = np.asarray(x, dtype=np.float64).view(np.int64) >> _TABLE_SHIFT
        k -= self._base
        k[k.view(np.uint64) >= np.uint64(self.x.size)] = -1
        return k

    def index(self, x):
        """The grid index of each ``x`` that is a grid point, else -1."""
        k = self.below(x)
        k[np.take(self.x, k) != x] = -1
        return k

    def split(self, span, fraction):
        """Split brackets of ``span`` (R, in ``x``) near ``fraction`` (R, in
        (0, 1)) into two legs: ``(x1, k1, x2, k2)``, ``x1 + x2 = span`` and
        ``k`` each leg's grid index (-1 off the grid).

        A span on the grid is ``M 2^q`` with ``2^TABLE_BITS <= M <
        2^(TABLE_BITS + 1)``; ``x1 = j 2^q`` with ``j`` the integer nearest
        ``fraction M`` in ``[1, M - 1]`` and ``x2 = (M - j) 2^q`` have at most
        ``TABLE_BITS + 1`` significant bits, so both are grid points (when
        ``2^q >= TABLE_LOW``) and both legs come from the table. Other spans
        (a bracket opened by a step off the grid) take ``x1`` rounded down to
        the grid and ``x2 = span - x1``, as computed."""
        span = np.asarray(span, dtype=np.float64)
        on = self.index(span) >= 0
        quantum = ((span.view(np.int64) >> 52) << 52).view(np.float64) * 2.0 ** -TABLE_BITS
        on &= quantum >= TABLE_LOW
        x1 = fraction * span
        k1 = self.below(x1)
        x1 = np.where(k1 >= 0, np.take(self.x, k1), x1)
        if np.any(on):
            rows = np.flatnonzero(on)
            q, m = quantum[rows], span[rows] / quantum[rows]
            x1[rows] = np.clip(np.rint(fraction[rows] * m), 1.0, m - 1.0) * q
        x2 = span - x1
        return x1, self.index(x1), x2, self.index(x2)

    def factors(self, k):
        """``(A, L, clamped)`` at grid indices ``k >= 0``: ``(p, p, R)`` twice and (R,)."""
        return self._gather(self._forward, k)

    def first_legs(self, k):
        """``(A, Q^{-1}, clamped)`` at grid indices ``k >= 0``: a bridge's leg to its probe."""
        return self._gather(self._first, k)

    def second_legs(self, k):
        """``(A, A^T Q^{-1}, A^T Q^{-1} A, clamped)`` at grid indices ``k >= 0``: a leg from the probe."""
        return self._gather(self._second, k)

    def _gather(self, group, k):
        p = self.order
        rows = np.take(group, k, axis=1).reshape(-1, p, p, k.shape[0])
        return tuple(rows) + (np.take(self.clamped, k),)


def _bits(value):
    """The bit pattern of a float64 as an int64."""
    return int(np.array(value, dtype=np.float64).view(np.int64))


MODELS = {"matern32": MaternStateSpace(2), "matern52": MaternStateSpace(3)}


def horner(coef, x):
    """``sum_k coef[:, k] x^k`` (m, R) for constant coefficients ``coef`` (m, K)
    and ``x`` (R,), by Horner's rule in place. Elementwise, so that a ray's
    result does not depend on how many rays share the call."""
    out = np.empty((coef.shape[0], x.shape[0]))
    out[:] = coef[:, -1:]
    for k in range(coef.shape[1] - 2, -1, -1):
        out *= x
        out += coef[:, k:k + 1]
    return out


def combine(coef, v):
    """``coef @ v`` for a small constant ``(m, K)`` matrix and ``v`` (K, R), summed
    term by term: unlike BLAS, whose blocking depends on ``R``, a ray's result
    then does not depend on how many rays share the call."""
    if coef.shape[1] == 0:
        return np.zeros((coef.shape[0],) + v.shape[1:])
    out = coef[:, :1] * v[0]
    for k in range(1, coef.shape[1]):
        out += coef[:, k:k + 1] * v[k]
    return out


def model_for(kernel):
    """The state-space constants of ``kernel``, or None when it has no exact Markov form here."""
    return MODELS.get(getattr(kernel, "name", None))


def cholesky(m):
    """Lower Cholesky factors of PSD matrices ``m`` (p, p, R), of which only the
    lower triangle ``m[i][j]``, ``j <= i``, is read (nested rows will do);
    returns ``(L, clamped)``, ``L`` (p, p, R).

    A pivot ``d_j <= PIVOT_FLOOR * m_jj`` (rounding, or a step of zero
    length) gets a zero column; ``clamped`` (R,) marks the matrices with one.
    """
    p = len(m)
    L = np.empty((p, p) + m[0][0].shape)
    for i in range(p - 1):
        L[i, i + 1:] = 0.0
    bad = None
    for j in range(p):
        d = m[j][j].copy()
        for k in range(j):
            d -= L[j, k] * L[j, k]
        ok = d > PIVOT_FLOOR * m[j][j]
        bad = ~ok if bad is None else bad | ~ok
        d[~ok] = 0.0
        np.sqrt(d, out=L[j, j])
        if j + 1 < p:
            inv = np.divide(1.0, L[j, j], out=d, where=ok)
            for i in range(j + 1, p):
                acc = m[i][j].copy()
                for k in range(j):
                    acc -= L[i, k] * L[j, k]
                np.multiply(acc, inv, out=L[i, j])
    return L, bad


def lower_matvec(L, v):
    """``L @ v`` per ray for lower-triangular ``(p, p, R)``."""
    p = L.shape[0]
    out = np.empty_like(v)
    for i in range(p):
        acc = L[i, 0] * v[0]
        for k in range(1, i + 1):
            acc += L[i, k] * v[k]
        out[i] = acc
    return out


def matvec(m, v):
    """``(p, p, R) @ (p, R)`` per ray."""
    p = m.shape[0]
    out = m[:, 0] * v[0]
    for j in range(1, p):
        out += m[:, j] * v[j]
    return out


def solve_lower(L, b):
    """``L^{-1} b`` for lower-triangular ``(p, p, R)`` and ``b`` (p, R), or
    (p, k, R) for ``k`` right-hand sides at once."""
    x = np.empty_like(b)
    for i in range(L.shape[0]):
        acc = b[i].copy()
        for k in range(i):
            acc -= L[i, k] * x[k]
        x[i] = acc / L[i, i]
    return x


def solve_upper_t(L, b):
    """``L^{-T} b`` for lower-triangular ``(p, p, R)`` and ``b`` (p, R)."""
    p = L.shape[0]
    x = np.empty_like(b)
    for i in range(p - 1, -1, -1):
        acc = b[i].copy()
        for k in range(i + 1, p):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return x


def lower_inverse(L):
    """``L^{-1}`` of lower-triangular ``(p, p, R)`` factors with a non-zero diagonal."""
    p = L.shape[0]
    inv_l = np.zeros_like(L)
    for j in range(p):
        inv_l[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, p):
            acc = L[i, j] * inv_l[j, j]
            for k in range(j + 1, i):
                acc = acc + L[i, k] * inv_l[k, j]
            inv_l[i, j] = -acc / L[i, i]
    return inv_l


def stationary_draw(model, z):
    """``s ~ N(0, P)`` from standard normals ``z`` (p, R)."""
    return combine(model.stationary_chol, z)


def start_draw(model, known, z):
    """A state whose first ``k = known.shape[0]`` components are ``known`` (k, R).

    The others are drawn from their stationary conditional law given them
    (``z`` (p - k, R) standard normals): renewal memory fixes ``s_0``,
    renewal+ also ``s_1``.
    """
    k = known.shape[0]
    g, c = model.start[k]
    return np.concatenate([known, combine(g, known) + combine(c, z)], axis=0)


def forward_draw(model, s, x, z):
    """``s(t + D) ~ N(A(x) s(t), Q(x))``, ``x = lambda D`` (R,), ``z`` (p, R).

    Returns ``(state, clamped)``, ``clamped`` (R,) as in ``cholesky``.
    """
    A, Q = model.step(x)
    L, clamped = cholesky(Q)
    out = matvec(A, s)
    out += lower_matvec(L, z)
    return out, clamped


def table_draw(model, table, s, k, x, z):
    """``forward_draw`` of steps given by grid indices ``k`` of ``table``,
    and by ``x`` where ``k`` is -1."""
    A, L, clamped = table.factors(np.maximum(k, 0))
    off = np.flatnonzero(k < 0)
    if off.size:
        a_off, q_off = model.step(x[off])
        A[:, :, off] = a_off
        L[:, :, off], clamped[off] = cholesky(q_off)
    out = matvec(A, s)
    out += lower_matvec(L, z)
    return out, clamped


def first_leg_terms(L):
    """``Q^{-1} = W^T W`` (``W = L^{-1}``) for steps ``Q = L L^T`` (p, p, R) to a
    bridge's probe, whose lower triangle the bridge adds to ``J`` (mirrored
    into the upper triangle)."""
    p = L.shape[0]
    w = lower_inverse(L)
    precision = np.empty_like(L)
    for i in range(p):
        for j in range(i + 1):
            acc = w[i, i] * w[i, j]
            for k in range(i + 1, p):
                acc += w[k, i] * w[k, j]
            precision[i, j] = acc
            precision[j, i] = acc
    return precision


def second_leg_terms(A, L):
    """``(A^T Q^{-1}, A^T Q^{-1} A)`` for steps ``(A, L)``, ``Q = L L^T``, from a
    bridge's probe: the gain on ``s_b`` and the term added to ``J``, formed
    from ``W = L^{-1}`` and ``V = W A`` as ``V^T W`` and ``V^T V`` (the
    latter's lower triangle, mirrored)."""
    p = L.shape[0]
    w = lower_inverse(L)
    v = np.empty_like(A)
    for i in range(p):
        for j in range(p):
            acc = w[i, 0] * A[0, j]
            for k in range(1, i + 1):
                acc += w[i, k] * A[k, j]
            v[i, j] = acc
    gain, gram = np.empty_like(A), np.empty_like(A)
    for i in range(p):
        for j in range(p):
            acc = v[j, i] * w[j, j]
            for k in range(j + 1, p):
                acc += v[k, i] * w[k, j]
            gain[i, j] = acc
        for j in range(i + 1):
            acc = v[0, i] * v[0, j]
            for k in range(1, p):
                acc += v[k, i] * v[k, j]
            gram[i, j] = acc
            gram[j, i] = acc
    return gain, gram


def table_bridge_draw(model, table, s_a, s_b, k1, x1, k2, x2, z):
    """``s(t) | s(a), s(b)``, the legs ``x1 = lambda (t - a)`` and ``x2 = lambda
    (b - t)`` (R,) given by grid indices ``k1``, ``k2`` of ``table``, or where
    these are -1 by ``x1``, ``x2`` themselves.

    Information form of the module docstring; legs off the grid shorter than
    ``BRIDGE_MIN_STEP`` are lengthened to it so that ``Q1`` and ``Q2`` stay
    invertible (a shift of at most 1e-8 / lambda along the ray).
    Returns ``(state, clamped)``, ``clamped`` (R,) as in ``cholesky``.
    """
    a1, precision1, c1 = table.first_legs(np.maximum(k1, 0))
    a2, gain2, gram2, c2 = table.second_legs(np.maximum(k2, 0))
    off = np.flatnonzero(k1 < 0)
    if off.size:
        a1[:, :, off], precision1[:, :, off], c1[off] = _direct_first_legs(model, x1[off])
    off = np.flatnonzero(k2 < 0)
    if off.size:
        a2[:, :, off], gain2[:, :, off], gram2[:, :, off], c2[off] = _direct_second_legs(model, x2[off])
    state, cj = _bridge(a1, precision1, a2, gain2, gram2, s_a, s_b, z)
    return state, c1 | c2 | cj


def _direct_first_legs(model, x):
    """``(A, Q^{-1}, clamped)`` of steps ``x`` lengthened to ``BRIDGE_MIN_STEP``."""
    a, q = model.step(np.maximum(x, BRIDGE_MIN_STEP))
    factor, clamped = cholesky(q)
    return a, first_leg_terms(factor), clamped


def _direct_second_legs(model, x):
    """``(A, A^T Q^{-1}, A^T Q^{-1} A, clamped)`` of steps ``x`` lengthened to ``BRIDGE_MIN_STEP``."""
    a, q = model.step(np.maximum(x, BRIDGE_MIN_STEP))
    factor, clamped = cholesky(q)
    return (a,) + second_leg_terms(a, factor) + (clamped,)


def _bridge(a1, precision1, a2, gain2, gram2, s_a, s_b, z):
    """The bridge draw of the module docstring: ``J = Q1^{-1} + A2^T Q2^{-1} A2``
    and the mean ``A1 s_a + J^{-1} A2^T Q2^{-1} (s_b - A2 A1 s_a)``; returns
    ``(state, clamped)`` of the factor of ``J``."""
    p = a1.shape[0]
    lj, cj = cholesky([[precision1[r, c] + gram2[r, c] for c in range(r + 1)] for r in range(p)])
    m1 = matvec(a1, s_a)
    gain_in = matvec(gain2, s_b - matvec(a2, m1))
    return m1 + solve_upper_t(lj, solve_lower(lj, gain_in) + z), cj


TABLES = {name: StepTable(model) for name, model in MODELS.items()}
