"""Online GP sampler along many rays at once (method note section 3).

For each ray we keep the conditioning points ``t_1..t_n`` drawn so far, the
Cholesky factor ``L`` of ``K = k_d(t_i - t_j)`` and the whitened residuals
``w = L^{-1} (f - mu)``. A new value at ``t`` is drawn as

    v    = L^{-1} k(X, t)                  (batched forward substitution, O(n^2))
    mean = mu(t) + v . w,   var = k(0) - v . v
    f(t) = mean + sqrt(var) z,              z ~ N(0, 1)

and the factor grows by one row ``[v^T, sqrt(var)]``, ``w <- [w, z]``. This is
exact: the values have the joint law of a batch draw. The triangular solve
is backward stable; keeping ``L^{-1}`` instead (a mat-vec per sample) squares
the condition number and, on long grazing rays with many close points,
measurably biased the first-hit law.

**Nugget and near-determined points.** Every value carries an independent
Gaussian nugget of variance ``nugget * sigma^2`` (default 1e-10, a standard
deviation of 1e-5 sigma): the factor is that of ``K + nugget sigma^2 I``,
whose condition number stays below ``n / nugget``. Without it the smooth
kernels (squared exponential above all) make ``K`` so ill-conditioned along
densely sampled rays that rounding inflated the conditional variances and
measurably biased the first-hit law of long grazing rays (a fixed sequence
of 167 points on a grazing ray: P(f < 0 somewhere) 0.83 against 0.58 exact;
with the nugget 0.57). If ``var < tau * k(0)`` (default ``tau = 1e-8``) the
value is set to its conditional mean and *not* added to the conditioning
set: it is determined by the others to a standard deviation below
``sqrt(tau) * sigma`` (1e-4 sigma).

**Pruning** (seed section 2, eq. (3)-(4), approximate). With ``n_max`` set,
adding a point beyond ``n_max`` evicts the oldest one. Writing
``L = [[a, 0], [x, L3]]``, the remaining points have the factor ``L3'`` with
``L3' L3'^T = L3 L3^T + x x^T`` (eq. (4)): a rank-1 Cholesky update, done by
Givens rotations in O(n^2) (see ``OnlineSampler._evict_oldest``).

**Memory** (method note section 7). Rays that leave a hit start conditioned
on observations of the realization they leave (``gpis_addon.marching.memory``): values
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


def solve_lower(chol, b, m):
    """``x = L^{-1} b`` for the leading ``m`` rows, by forward substitution (batched).

    ``chol`` (R, C, C) lower triangular, ``b`` (R, >=m) or (R, >=m, k); the
    result has ``b``'s shape and is zero past row ``m``.
    """
    x = np.zeros(b.shape)
    for j in range(m):
        acc = b[:, j] - (np.einsum("ri,ri...->r...", chol[:, j, :j], x[:, :j]) if j else 0.0)
        x[:, j] = acc / (chol[:, j, j] if b.ndim == 2 else chol[:, j, j, None])
    return x


MEMORY_FIELDS = ("b", "c", "p", "q", "deriv", "e", "u")


class OnlineSampler:
    """Conditioning state of ``R`` independent GPs along rays.

    ``kernel`` is a ``gpis_addon.gp.kernels.Kernel``; ``directions`` (R, 3)
    the unit ray directions. ``max_points`` bounds the conditioning set when
    ``n_max`` is None: a ray that would exceed it is pruned from then on and
    counted in ``pruned`` (an approximation, reported). Per slot the sampler
    keeps ``t`` (position along the ray) and ``y`` (the residual value
    ``f - mu``, or the derivative residual for a derivative slot); with
    ``memory=True`` also the off-ray geometry of observations (see module
    docstring).
    """

    def __init__(self, kernel, directions, n_max=None, max_points=96, tau=1e-8, capacity=8,
                 memory=False, nugget=1e-10):
        self.kernel = kernel
        self.phi = kernel.phi
        self.variance = float(kernel.variance)
        self.directions = np.asarray(directions, dtype=np.float64)
        self.a = kernel.direction_scale(self.directions)
        self.sqrt_a = np.sqrt(self.a)
        self.tau = float(tau)
        self.nugget = float(nugget)
        self.limit = int(n_max) if n_max is not None else int(max_points)
        self.memory = bool(memory)
        r = self.sqrt_a.shape[0]
        cap = min(max(int(capacity), 2), self.limit + 1)
        fields = SLOT_FIELDS + (MEMORY_FIELDS if self.memory else ())
        self.slots = {name: np.zeros((r, cap, 3) if name in ("e", "u") else (r, cap),
                                     dtype=bool if name == "deriv" else np.float64)
                      for name in fields}
        self.chol = np.broadcast_to(np.eye(cap), (r, cap, cap)).copy()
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

    def _resize(self, new_cap, rows=slice(None)):
        """Keep ``rows`` (an index, default all) and make the capacity ``new_cap``.

        The factor is padded with the identity past each row's points, so a
        smaller capacity (still above every row's count) is a slice, and a
        larger one adds identity rows.
        """
        cap = self.capacity
        keep = min(cap, new_cap)
        for name, old in self.slots.items():
            new = old[rows, :keep]
            if new_cap > cap:
                new = np.concatenate([new, np.zeros((new.shape[0], new_cap - cap) + old.shape[2:],
                                                    dtype=old.dtype)], axis=1)
            self.slots[name] = new
        chol = self.chol[rows, :keep, :keep]
        w = self.w[rows, :keep]
        if new_cap > cap:
            grown = np.zeros((chol.shape[0], new_cap, new_cap))
            grown[:, :cap, :cap] = chol
            pad = np.arange(cap, new_cap)
            grown[:, pad, pad] = 1.0
            chol = grown
            w = np.concatenate([w, np.zeros((w.shape[0], new_cap - cap))], axis=1)
        self.chol, self.w = chol, w

    def keep(self, mask):
        """Drop the rays where ``mask`` is False (finished rays); shrink the capacity if it can."""
        self.n = self.n[mask]
        self.pruned = self.pruned[mask]
        self.sqrt_a = self.sqrt_a[mask]
        self.a = self.a[mask]
        self.directions = self.directions[mask]
        need = int(self.n.max(initial=0)) + 1
        cap = self.capacity
        self._resize(max(8, need) if 2 * need <= cap and cap > 8 else cap, mask)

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
        """Conditional mean, variance and ``v = L^{-1} k`` of the values at ``t_new``.

        Only the leading ``m = max(n)`` rows are solved: past them the
        covariances are zero and ``v`` vanishes.
        """
        m = int(self.n.max(initial=0))
        k = np.zeros(self.w.shape)
        if m:
            k[:, :m] = self.covariance_to(t_new, m)
        v = solve_lower(self.chol, k, m)
        mean = mu_new + np.einsum("ri,ri->r", v[:, :m], self.w[:, :m])
        var = self.variance * (1.0 + self.nugget) - np.einsum("ri,ri->r", v[:, :m], v[:, :m])
        return mean, var, v

    def _append(self, add, v, s, z, fields):
        """Grow the factor by the row ``[v^T, s]`` on the rows ``add`` (see module docstring)."""
        rows = np.flatnonzero(add)
        if rows.size == 0:
            return
        idx = self.n[rows]
        new_row = v[rows].copy()
        new_row[np.arange(rows.size), idx] = s[rows]
        self.chol[rows, idx, :] = new_row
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
        """Condition every ray on its memory observations (``gpis_addon.marching.memory.RayMemory``).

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
            prior = (1.0 + self.nugget) * np.where(
                is_deriv, self.variance * kern.curvature * np.einsum("ri,ij,rj->r", u, A, u), self.variance)
            self._ensure_room()
            kv = self._covariance_of_observation(x, is_deriv, u, origins, present)
            v = solve_lower(self.chol, kv, int(self.n.max(initial=0)))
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
        k = self.variance * kern.phi(r)
        if np.any(is_deriv):
            # Cov(u . grad g(x), g(x_j)) = sigma^2 phi'(r)/r u^T A (x - x_j).
            uad = np.einsum("ri,ij,rcj->rc", u, A, -delta)
            k = np.where(is_deriv[:, None], self.variance * kern.dphi_over_r(r) * uad, k)
        if np.any(sl["deriv"][present]):
            raise ValueError("a ray's memory may hold at most one derivative observation, and it comes last")
        k[np.arange(self.capacity)[None, :] >= self.n[:, None]] = 0.0
        return k

    def _evict_oldest(self, rows):
        """Remove the first conditioning point of ``rows`` by a rank-1 update (eq. (3)-(4)).

        With ``L = [[a, 0], [x, L3]]`` and ``w = [w_1, w_3]``, the kept points
        have the factor ``L3'`` with ``L3' L3'^T = L3 L3^T + x x^T``. Givens
        rotations ``G_k`` of column ``k`` of ``L3`` against ``x`` (the
        classical ``cholupdate``, method note section 11) give ``[L3, x] Q =
        [L3', 0]`` with ``Q`` orthogonal; since ``y_3 = L3 w_3 + x w_1``, the
        new residuals are the leading part of ``Q^T [w_3; w_1]``: the same
        rotations applied to ``(w_3k, w_1)``. O(n^2) per evicted point.
        """
        chol = self.chol[rows]
        cap = self.capacity
        x = chol[:, 1:, 0].copy()
        l3 = chol[:, 1:, 1:]
        w = self.w[rows]
        w1 = w[:, 0].copy()
        w3 = w[:, 1:]
        for k in range(cap - 1):
            lkk = l3[:, k, k]
            xk = x[:, k]
            r = np.hypot(lkk, xk)
            c, s = lkk / r, xk / r
            col = l3[:, k + 1:, k].copy()
            l3[:, k + 1:, k] = c[:, None] * col + s[:, None] * x[:, k + 1:]
            x[:, k + 1:] = c[:, None] * x[:, k + 1:] - s[:, None] * col
            l3[:, k, k] = r
            w3k = w3[:, k].copy()
            w3[:, k] = c * w3k + s * w1
            w1 = c * w1 - s * w3k
        new_chol = np.broadcast_to(np.eye(cap), (rows.size, cap, cap)).copy()
        new_chol[:, :-1, :-1] = l3
        new_w = np.zeros_like(w)
        new_w[:, :-1] = w3
        self.chol[rows] = new_chol
        self.w[rows] = new_w
        for name, values in self.slots.items():
            shifted = values[rows]
            shifted[:, :-1] = shifted[:, 1:]
            shifted[:, -1] = 0
            values[rows] = shifted
        self.n[rows] -= 1
        self.pruned[rows] = True
