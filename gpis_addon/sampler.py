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

**Memory** (method note section 7). Rays that leave a hit start conditioned
on observations of the realization they leave (``gpis_addon.memory``): values
``g(x_k)`` and at most one directional derivative ``u . grad g(x_k)`` at
points off the ray. Writing each observation point as ``x_k = o + t_k d +
e_k`` (``e_k`` orthogonal to ``d``), its covariance with a value at
``o + t d`` needs only scalars per slot: with ``tau = t_k - t``,
``r^2 = a tau^2 + 2 tau (d^T A e_k) + e_k^T A e_k`` and

    Cov(g(x_k), g(x))            = sigma^2 phi(r)
    Cov(u . grad g(x_k), g(x))   = sigma^2 (phi'(r)/r) (tau u^T A d + u^T A e_k).
"""

import numpy as np

SLOT_FIELDS = ("t", "y")
MEMORY_FIELDS = ("b", "c", "p", "q", "deriv", "e", "u")


class OnlineSampler:
    """Conditioning state of ``R`` independent GPs along rays.

    ``kernel`` is a ``gpis_addon.kernels.Kernel``; ``directions`` (R, 3)
    the unit ray directions. ``max_points`` bounds the conditioning set when
    ``n_max`` is None: a ray that would exceed it is pruned from then on and
    counted in ``pruned`` (an approximation, reported). Per slot the sampler
    keeps ``t`` (position along the ray) and ``y`` (the residual value
    ``f - mu``, or the derivative residual for a derivative slot); with
    ``memory=True`` also the off-ray geometry of observations (see module
    docstring).
    """

    def __init__(self, kernel, directions, n_max=None, max_points=96, tau=1e-10, capacity=8,
                 memory=False):
        self.kernel = kernel
        self.phi = kernel.phi
        self.variance = float(kernel.variance)
        self.directions = np.asarray(directions, dtype=np.float64)
        self.a = kernel.direction_scale(self.directions)
        self.sqrt_a = np.sqrt(self.a)
        self.tau = float(tau)
        self.limit = int(n_max) if n_max is not None else int(max_points)
        self.memory = bool(memory)
        r = self.sqrt_a.shape[0]
        cap = min(max(int(capacity), 2), self.limit + 1)
        fields = SLOT_FIELDS + (MEMORY_FIELDS if self.memory else ())
        self.slots = {name: np.zeros((r, cap, 3) if name in ("e", "u") else (r, cap),
                                     dtype=bool if name == "deriv" else np.float64)
                      for name in fields}
        self.jinv = np.broadcast_to(np.eye(cap), (r, cap, cap)).copy()
        self.w = np.zeros((r, cap))
        self.n = np.zeros(r, dtype=np.int64)
        self.pruned = np.zeros(r, dtype=bool)
        self.determined = 0

    @property
    def t(self):
        return self.slots["t"]

    @property
    def capacity(self):
        return self.w.shape[1]

    def _resize(self, new_cap):
        r, cap = self.w.shape
        keep = min(cap, new_cap)
        for name, old in self.slots.items():
            new = np.zeros((r, new_cap) + old.shape[2:], dtype=old.dtype)
            new[:, :keep] = old[:, :keep]
            self.slots[name] = new
        j = np.broadcast_to(np.eye(new_cap), (r, new_cap, new_cap)).copy()
        j[:, :keep, :keep] = self.jinv[:, :keep, :keep]
        w = np.zeros((r, new_cap))
        w[:, :keep] = self.w[:, :keep]
        self.jinv, self.w = j, w

    def keep(self, mask):
        """Drop the rays where ``mask`` is False (finished rays); shrink the capacity if it can."""
        for name in self.slots:
            self.slots[name] = self.slots[name][mask]
        self.jinv = self.jinv[mask]
        self.w = self.w[mask]
        self.n = self.n[mask]
        self.pruned = self.pruned[mask]
        self.sqrt_a = self.sqrt_a[mask]
        self.a = self.a[mask]
        self.directions = self.directions[mask]
        need = int(self.n.max(initial=0)) + 1
        if 2 * need <= self.capacity and self.capacity > 8:
            self._resize(max(8, need))

    def covariance_to(self, t_new, m=None):
        """Covariances of the values at ``t_new`` with the first ``m`` slots (default all),
        zero in the padding (R, m)."""
        cap = self.capacity if m is None else m
        tau = self.slots["t"][:, :cap] - t_new[:, None]
        if not self.memory:
            k = self.variance * self.phi(np.abs(tau) * self.sqrt_a[:, None])
        else:
            sl = {name: values[:, :cap] for name, values in self.slots.items()}
            r = np.sqrt(np.maximum(self.a[:, None] * tau * tau + 2.0 * tau * sl["b"] + sl["c"], 0.0))
            k = self.variance * self.phi(r)
            if np.any(sl["deriv"]):
                rows, cols = np.nonzero(sl["deriv"])
                rr = r[rows, cols]
                k[rows, cols] = (self.variance * self.kernel.dphi_over_r(rr)
                                 * (tau[rows, cols] * sl["p"][rows, cols] + sl["q"][rows, cols]))
        k[np.arange(cap)[None, :] >= self.n[:, None]] = 0.0
        return k

    def conditional(self, t_new, mu_new):
        """Conditional mean, variance and ``v = J k`` of the values at ``t_new``.

        Only the leading ``m = max(n)`` block of ``J`` is touched: past it the
        covariances are zero and ``v`` vanishes.
        """
        m = int(self.n.max(initial=0))
        v = np.zeros(self.w.shape)
        if m:
            v[:, :m] = np.matmul(self.jinv[:, :m, :m], self.covariance_to(t_new, m)[..., None])[..., 0]
        mean = mu_new + np.einsum("ri,ri->r", v[:, :m], self.w[:, :m])
        var = self.variance - np.einsum("ri,ri->r", v[:, :m], v[:, :m])
        return mean, var, v

    def _append(self, add, v, s, z, fields):
        """Grow the factor by one row on the rows ``add`` (see module docstring)."""
        rows = np.flatnonzero(add)
        if rows.size == 0:
            return
        m = int(self.n.max(initial=0))
        u = np.zeros((rows.size, self.capacity))
        if m:
            u[:, :m] = np.matmul(v[:, None, :m], self.jinv[:, :m, :m])[rows, 0, :]
        new_row = -u / s[rows, None]
        idx = self.n[rows]
        new_row[np.arange(rows.size), idx] = 1.0 / s[rows]
        self.jinv[rows, idx, :] = new_row
        self.w[rows, idx] = z[rows]
        for name, values in fields.items():
            self.slots[name][rows, idx] = values[rows]
        self.n[rows] += 1
        over = rows[self.n[rows] > self.limit]
        if over.size:
            self._evict_oldest(over)

    def _ensure_room(self):
        if self.capacity <= self.limit and np.any(self.n >= self.capacity):
            self._resize(min(2 * self.capacity, self.limit + 1))

    def draw(self, t_new, mu_new, z, active=None):
        """Draw ``f(t_new)`` given standard normals ``z``; returns f (R,).

        Rows where ``active`` is False are computed but leave the state as is.
        """
        self._ensure_room()
        mean, var, v = self.conditional(t_new, mu_new)
        add = var > self.tau * self.variance
        if active is not None:
            self.determined += int(np.count_nonzero(~add & active))
            add &= active
        else:
            self.determined += int(np.count_nonzero(~add))
        s = np.sqrt(np.where(add, var, 1.0))
        f = np.where(add, mean + s * z, mean)
        fields = {"t": t_new, "y": f - mu_new}
        if self.memory:
            zero = np.zeros_like(t_new)
            zero3 = np.zeros(t_new.shape + (3,))
            fields.update(b=zero, c=zero, p=zero, q=zero, deriv=np.zeros(t_new.shape, dtype=bool),
                          e=zero3, u=zero3)
        self._append(add, v, s, z, fields)
        return f

    def observe(self, origins, memory):
        """Condition every ray on its memory observations (``gpis_addon.memory.RayMemory``).

        Observations are added in order; one that the previous ones determine
        (conditional variance below ``tau`` of its prior variance) is skipped
        like a determined sample.
        """
        if not self.memory:
            raise ValueError("the sampler was created without memory=True")
        kern, d = self.kernel, self.directions
        A = kern.precision
        ad = d @ A.T
        for k in range(memory.size):
            present = k < memory.count
            x = memory.points[:, k]
            rel = x - origins
            t_k = np.einsum("ri,ri->r", rel, d)
            e = rel - t_k[:, None] * d
            is_deriv = memory.is_derivative[:, k]
            u = memory.directions[:, k]
            b = np.einsum("ri,ri->r", ad, e)
            c = np.einsum("ri,ij,rj->r", e, A, e)
            p = np.einsum("ri,ri->r", u, ad)
            q = np.einsum("ri,ij,rj->r", u, A, e)
            prior = np.where(is_deriv, self.variance * kern.curvature * np.einsum("ri,ij,rj->r", u, A, u),
                             self.variance)
            self._ensure_room()
            kv = self._covariance_of_observation(x, is_deriv, u, origins, present)
            v = np.einsum("rij,rj->ri", self.jinv, kv)
            var = prior - np.einsum("ri,ri->r", v, v)
            add = present & (var > self.tau * prior)
            s = np.sqrt(np.where(add, var, 1.0))
            z = (memory.values[:, k] - np.einsum("ri,ri->r", v, self.w)) / s
            self._append(add, v, s, z, {"t": t_k, "y": memory.values[:, k], "b": b, "c": c, "p": p, "q": q,
                                        "deriv": is_deriv, "e": e, "u": u})

    def _covariance_of_observation(self, x, is_deriv, u, origins, present):
        """Covariance of a new observation at ``x`` (value, or ``u . grad g``) with the slots (R, C)."""
        kern = self.kernel
        A = kern.precision
        sl = self.slots
        # Slot positions in world space.
        pts = origins[:, None, :] + sl["t"][..., None] * self.directions[:, None, :] + sl["e"]
        delta = pts - x[:, None, :]
        r = np.sqrt(np.maximum(np.einsum("rci,ij,rcj->rc", delta, A, delta), 0.0))
        value_value = self.variance * kern.phi(r)
        k = value_value.copy()
        if np.any(is_deriv):
            # Cov(u . grad g(x), g(x_j)) = sigma^2 phi'(r)/r u^T A (x - x_j).
            uad = np.einsum("ri,ij,rcj->rc", u, A, -delta)
            k = np.where(is_deriv[:, None], self.variance * kern.dphi_over_r(r) * uad, k)
        if np.any(sl["deriv"][present]):
            raise ValueError("a ray's memory may hold at most one derivative observation, and it comes last")
        k[np.arange(self.capacity)[None, :] >= self.n[:, None]] = 0.0
        return k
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
        for name, values in self.slots.items():
            shifted = values[rows]
            shifted[:, :-1] = shifted[:, 1:]
            shifted[:, -1] = 0
            values[rows] = shifted
        self.n[rows] -= 1
        self.pruned[rows] = True
