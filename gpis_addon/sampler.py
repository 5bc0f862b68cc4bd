"""Online GP sampler along many rays at once (method note section 3).

For each ray we keep the conditioning points ``t_1..t_n`` drawn so far, the
*inverse* Cholesky factor ``J = L^{-1}`` of ``K = k_d(t_i - t_j)`` and the
whitened residuals ``w = J (f - mu)``. A new value at ``t`` is drawn as

    v    = J k(X, t)                       (batched mat-vec, O(n^2))
    mean = mu(t) + v . w,   var = k(0) - v . v
    f(t) = mean + sqrt(var) z,              z ~ N(0, 1)

and the factor grows by one row: with ``s = sqrt(var)`` the new factor
``[[L, 0], [v^T, s]]`` has inverse ``[[J, 0], [-(v^T J) / s, 1 / s]]``, and
``w <- [w, z]``. This is exact: the values have the joint law of a batch draw.
Keeping ``J`` instead of ``L`` turns the triangular solve into a mat-vec.

**Near-determined points.** If ``var < tau * k(0)`` (default ``tau = 1e-10``)
the value is, to working precision, a function of the points already drawn:
it is set to its conditional mean and *not* added to the conditioning set,
so the factor never sees a nearly singular pivot. The approximation changes
each such value by a Gaussian of standard deviation below
``sqrt(tau) * sigma`` (1e-5 sigma by default).

**Pruning** (seed section 2, eq. (3)-(4), approximate). With ``n_max`` set,
adding a point beyond ``n_max`` evicts the oldest one. Writing
``L = [[a, 0], [l, L3]]``, the remaining points have factor ``L' = L3 C`` with
``C C^T = I + p p^T``, ``p = L3^{-1} l`` (the rank-1 update of eq. (4)). The
Cholesky factor of ``I + p p^T`` is explicit: with ``s_0 = 1``,
``s_i = 1 + sum_{k<=i} p_k^2``,

    C_ii = sqrt(s_i / s_{i-1}),   C_ij = p_i p_j / sqrt(s_{j-1} s_j)  (i > j)

and ``C x = b`` is solved by ``x_i = (b_i - p_i T_i / s_{i-1}) / C_ii`` with the
running sum ``T_i = sum_{j<i} p_j b_j``. Hence ``J' = C^{-1} L3^{-1}`` and
``w' = C^{-1} (p w_1 + w_3)`` cost O(n^2) and a few array operations, where
``L3^{-1}`` is the trailing block of ``J`` and ``p = -J[1:, 0] / J[0, 0]``.
"""

import numpy as np


class OnlineSampler:
    """Conditioning state of ``R`` independent 1D GPs ``k_d(tau) = var * phi(|tau| sqrt_a)``.

    ``phi`` is the kernel profile (``Kernel.phi``), ``sqrt_a`` the per-ray
    inverse lengthscale along the ray. ``max_points`` bounds the conditioning
    set when ``n_max`` is None: a ray that would exceed it is pruned from
    then on and counted in ``pruned`` (an approximation, reported).
    """

    def __init__(self, phi, variance, sqrt_a, n_max=None, max_points=96, tau=1e-10, capacity=8):
        self.phi = phi
        self.variance = float(variance)
        self.sqrt_a = np.asarray(sqrt_a, dtype=np.float64)
        self.tau = float(tau)
        self.limit = int(n_max) if n_max is not None else int(max_points)
        r = self.sqrt_a.shape[0]
        cap = min(max(int(capacity), 2), self.limit + 1)
        self.t = np.zeros((r, cap))
        self.jinv = np.broadcast_to(np.eye(cap), (r, cap, cap)).copy()
        self.w = np.zeros((r, cap))
        self.n = np.zeros(r, dtype=np.int64)
        self.pruned = np.zeros(r, dtype=bool)
        self.determined = 0

    @property
    def capacity(self):
        return self.t.shape[1]

    def _grow(self, new_cap):
        r, cap = self.t.shape
        t = np.zeros((r, new_cap))
        t[:, :cap] = self.t
        j = np.broadcast_to(np.eye(new_cap), (r, new_cap, new_cap)).copy()
        j[:, :cap, :cap] = self.jinv
        w = np.zeros((r, new_cap))
        w[:, :cap] = self.w
        self.t, self.jinv, self.w = t, j, w

    def keep(self, mask):
        """Drop the rays where ``mask`` is False (finished rays)."""
        self.t = self.t[mask]
        self.jinv = self.jinv[mask]
        self.w = self.w[mask]
        self.n = self.n[mask]
        self.pruned = self.pruned[mask]
        self.sqrt_a = self.sqrt_a[mask]

    def covariance_to(self, t_new):
        """``k_d(t_j - t_new)`` for the stored points, zero in the padding (R, C)."""
        cap = self.capacity
        k = self.variance * self.phi(np.abs(self.t - t_new[:, None]) * self.sqrt_a[:, None])
        k[np.arange(cap)[None, :] >= self.n[:, None]] = 0.0
        return k

    def conditional(self, t_new, mu_new):
        """Conditional mean, variance and ``v = J k`` of the values at ``t_new``."""
        v = np.einsum("rij,rj->ri", self.jinv, self.covariance_to(t_new))
        mean = mu_new + np.einsum("ri,ri->r", v, self.w)
        var = self.variance - np.einsum("ri,ri->r", v, v)
        return mean, var, v

    def draw(self, t_new, mu_new, z, active=None):
        """Draw ``f(t_new)`` given standard normals ``z``; returns f (R,).

        Rows where ``active`` is False are computed but leave the state as is.
        """
        if self.capacity <= self.limit and np.any(self.n >= self.capacity):
            self._grow(min(2 * self.capacity, self.limit + 1))
        mean, var, v = self.conditional(t_new, mu_new)
        add = var > self.tau * self.variance
        if active is not None:
            self.determined += int(np.count_nonzero(~add & active))
            add &= active
        else:
            self.determined += int(np.count_nonzero(~add))
        s = np.sqrt(np.where(add, var, 1.0))
        f = np.where(add, mean + s * z, mean)
        rows = np.flatnonzero(add)
        if rows.size == 0:
            return f
        u = np.einsum("ri,rij->rj", v[rows], self.jinv[rows])
        new_row = -u / s[rows, None]
        idx = self.n[rows]
        new_row[np.arange(rows.size), idx] = 1.0 / s[rows]
        self.jinv[rows, idx, :] = new_row
        self.w[rows, idx] = z[rows]
        self.t[rows, idx] = t_new[rows]
        self.n[rows] += 1
        over = rows[self.n[rows] > self.limit]
        if over.size:
            self._evict_oldest(over)
        return f

    def _evict_oldest(self, rows):
        """Remove the first conditioning point of ``rows`` (eq. (3)-(4))."""
        j = self.jinv[rows]
        p = -j[:, 1:, 0] / j[:, 0, 0][:, None]
        j3 = j[:, 1:, 1:]
        s = 1.0 + np.cumsum(p * p, axis=1)
        s_prev = np.concatenate([np.ones((rows.size, 1)), s[:, :-1]], axis=1)
        diag = np.sqrt(s / s_prev)

        def solve_c(b):
            pb = p[..., None] * b if b.ndim == 3 else p * b
            run = np.cumsum(pb, axis=1) - pb
            if b.ndim == 3:
                return (b - p[..., None] * run / s_prev[..., None]) / diag[..., None]
            return (b - p * run / s_prev) / diag

        cap = self.capacity
        new_j = np.broadcast_to(np.eye(cap), (rows.size, cap, cap)).copy()
        new_j[:, :-1, :-1] = solve_c(j3)
        w = self.w[rows]
        new_w = np.zeros_like(w)
        new_w[:, :-1] = solve_c(p * w[:, :1] + w[:, 1:])
        self.jinv[rows] = new_j
        self.w[rows] = new_w
        t = self.t[rows]
        t[:, :-1] = t[:, 1:]
        t[:, -1] = 0.0
        self.t[rows] = t
        self.n[rows] -= 1
        self.pruned[rows] = True
