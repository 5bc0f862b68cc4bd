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
with the nugget 0.57). If ``var < determined_tol * k(0)`` (default 1e-8) the
value is set to its conditional mean and *not* added to the conditioning
set: it is determined by the others to a standard deviation below
``sqrt(determined_tol) * sigma`` (1e-4 sigma).

**Pruning** (seed section 2, eq. (3)-(4), approximate; ``march``'s default
window). With ``n_max`` set, each value is conditioned on the last
``n_max`` to ``n_max + slack - 1`` points of its ray, so the cost per
sample is bounded whatever the ray's length. By default (``slack =
window_slack(n_max)``, 4 for the default window of 8) a ray's window grows
until its own draw count reaches a multiple of ``slack`` and is then cut
back to its last ``n_max`` points, refactored afresh
(``OnlineSampler._keep_last``): rays cut on the schedule of their own draws,
so that a ray's values do not depend on the other rays of its batch, and
most rays of a batch are cut together, in one pass over the whole batch.
A ray conditioned on memory observations (off the ray, or a derivative) is
cut only once they have left its last ``n_max`` points; until then a full
window (``n_max + slack`` points) evicts its oldest point. With
``slack=1`` (the exact set capped at ``max_points``) adding a point beyond
the limit evicts the oldest one:
writing ``L = [[a, 0], [x, L3]]``, the remaining points have the factor
``L3'`` with ``L3' L3'^T = L3 L3^T + x x^T`` (eq. (4)), a rank-1 Cholesky
update done by Givens rotations in O(n^2) (``OnlineSampler._evict_oldest``).

**Layout.** Rays are on the last axis: the factors of all rays are one
``(C, C, R)`` array, residuals and slots ``(C, R)``. Row ``j`` of every
factor is then one contiguous ``(j, R)`` block, and the forward substitution
is ``C`` reductions over such blocks (measured 3-6x faster than rays first at
n = 8..32). Past each ray's ``n`` points the factor is the identity and the
residuals and slots are zero, so a new value on the ray writes only its
``t`` and ``y``. With a window the capacity ``C`` is the full window
(``n_max + slack``) from the start; without one it starts at 8 and
doubles when a ray fills it. The working set is compacted in place
(``keep``), so neither copies whole factors on every draw.

**Memory** (method note section 7). Rays that leave a hit start conditioned
on observations of the realization they leave (``gpis_addon.marching.memory``): values
``g(x_k)`` and at most one directional derivative ``u . grad g(x_k)`` at
points off the ray. Writing each observation point as ``x_k = o + t_k d +
e_k`` (``e_k`` orthogonal to ``d``), its covariance with a value at
``o + t d`` needs only scalars per slot: with the lag ``s = t_k - t``,
``r^2 = a s^2 + 2 s (d^T A e_k) + e_k^T A e_k`` and

    Cov(g(x_k), g(x))            = sigma^2 phi(r)
    Cov(u . grad g(x_k), g(x))   = sigma^2 (phi'(r)/r) (s u^T A d + u^T A e_k).
"""

import functools

import numpy as np

from ..validation import ArgumentError

SLOT_FIELDS = ("t", "y")
MEMORY_FIELDS = ("b", "c", "p", "q", "deriv", "e", "u")
VECTOR_FIELDS = ("e", "u")


def window_slack(n_max):
    """Points a window of ``n_max`` gathers before it is cut back to ``n_max``."""
    return max(int(n_max) // 2, 1)


def rays_einsum(spec, *operands, out=None):
    """``np.einsum(spec, *operands)`` over operands whose last axis is the rays
    (into ``out`` when given).

    With a single ray the summed slot axis becomes contiguous, and numpy then
    adds in another order (unrolled partial sums) than for several rays; the
    one ray is therefore computed as two, so that a ray's values do not depend
    on how many rays share its batch."""
    if operands[0].shape[-1] != 1:
        return np.einsum(spec, *operands, out=out)
    doubled = [np.concatenate([op, op], axis=-1) for op in operands]
    result = np.einsum(spec, *doubled)[..., :1]
    if out is None:
        return result
    out[...] = result
    return out


def solve_lower(chol, b, m):
    """``x = L^{-1} b`` for the leading ``m`` rows, by forward substitution (batched, rays last).

    ``chol`` (C, C, R) lower triangular, ``b`` (C', R) or (C', k, R) with
    ``C' >= m``; the result has ``b``'s shape and is zero past row ``m``.
    The rows are computed into preallocated arrays: on small batches the numpy
    calls' overhead, not their work, is the cost of a draw.
    """
    x = np.zeros(b.shape)
    if m == 0:
        return x
    spec = "ir,ikr->kr" if b.ndim == 3 else "ir,ir->r"
    np.divide(b[0], chol[0, 0], out=x[0])
    acc = np.empty(b.shape[1:])
    for j in range(1, m):
        rays_einsum(spec, chol[j, :j], x[:j], out=acc)
        np.subtract(b[j], acc, out=acc)
        np.divide(acc, chol[j, j], out=x[j])
    return x


@functools.lru_cache(maxsize=None)
def _lower_pairs(n):
    """Index pairs ``(i, j)``, ``i > j``, of an ``n x n`` matrix column after column,
    and where each column starts among them: ``(rows, cols, starts)``."""
    rows = np.concatenate([np.arange(j + 1, n) for j in range(n)])
    cols = np.concatenate([np.full(n - 1 - j, j) for j in range(n)])
    starts = np.concatenate([[0], np.cumsum(np.arange(n - 1, -1, -1))])
    return rows, cols, starts


@functools.lru_cache(maxsize=None)
def _identity_rows(first, n):
    """Rows ``first .. n - 1`` of the ``n x n`` identity (read only)."""
    rows = np.eye(n)[first:]
    rows.flags.writeable = False
    return rows


def rays_last(chol):
    """A rays-first factor ``(R, C, C)`` as the contiguous rays-last ``(C, C, R)`` of ``solve_lower``."""
    return np.ascontiguousarray(np.moveaxis(chol, 0, 2))


class OnlineSampler:
    """Conditioning state of ``R`` independent GPs along rays.

    ``kernel`` is a ``gpis_addon.gp.kernels.Kernel``; ``directions`` (R, 3)
    the unit ray directions. ``max_points`` bounds the conditioning set when
    ``n_max`` is None: a ray that would exceed it is pruned from then on and
    counted in ``pruned`` (an approximation, reported); ``slack`` is how far a
    window of ``n_max`` grows before it is cut back (module docstring,
    Pruning); ``capacity`` the initial slots per ray (default: the window,
    or 8 without one). Per slot the sampler
    keeps ``t`` (position along the ray) and ``y`` (the residual value
    ``f - mu``, or the derivative residual for a derivative slot); with
    ``memory=True`` also the off-ray geometry of observations (see module
    docstring). The state is kept rays last (``factor`` (C, C, R), ``whitened``
    (C, R), ``slots[name]`` (C, R) or (C, R, 3)); ``chol``, ``w`` and ``t``
    are rays-first views of it.
    """

    def __init__(self, kernel, directions, n_max=None, max_points=96, determined_tol=1e-8, capacity=None,
                 memory=False, nugget=1e-10, slack=None):
        self.kernel = kernel
        self.phi = kernel.phi
        self.variance = float(kernel.variance)
        self.directions = np.asarray(directions, dtype=np.float64)
        self.a = kernel.direction_scale(self.directions)
        self.sqrt_a = np.sqrt(self.a)
        self.determined_tol = float(determined_tol)
        self.nugget = float(nugget)
        self.limit = int(n_max) if n_max is not None else int(max_points)
        self.memory = bool(memory)
        if slack is None:
            slack = window_slack(n_max) if n_max is not None else 1
        self.slack = int(slack)
        self.top = self.limit + self.slack
        r = self.sqrt_a.shape[0]
        if capacity is None:
            capacity = self.top if n_max is not None else 8
        cap = min(max(int(capacity), 2), self.top)
        fields = SLOT_FIELDS + (MEMORY_FIELDS if self.memory else ())
        self.slots = {name: np.zeros((cap, r, 3) if name in VECTOR_FIELDS else (cap, r),
                                     dtype=bool if name == "deriv" else np.float64)
                      for name in fields}
        self.factor = np.zeros((cap, cap, r))
        self.factor[np.arange(cap), np.arange(cap)] = 1.0
        self.whitened = np.zeros((cap, r))
        self.n = np.zeros(r, dtype=np.int64)
        self.pruned = np.zeros(r, dtype=bool)
        self.drawn = np.zeros(r, dtype=np.int64)
        self.observed = np.zeros(r, dtype=np.int64)
        self.determined = 0

    @property
    def t(self):
        """Slot positions, rays first (R, C) (a view)."""
        return self.slots["t"].T

    @property
    def chol(self):
        """The factors, rays first (R, C, C) (a view)."""
        return np.moveaxis(self.factor, 2, 0)

    @property
    def w(self):
        """The whitened residuals, rays first (R, C) (a view)."""
        return self.whitened.T

    @property
    def capacity(self):
        return self.whitened.shape[0]

    @property
    def n_rays(self):
        return self.n.shape[0]

    def state(self, rows, m):
        """Slots, factor, residuals and counts of ``rows``, rays first, leading ``m`` slots (copies)."""
        slots = {name: np.moveaxis(np.take(values[:m], rows, axis=1), 0, 1) for name, values in self.slots.items()}
        chol = np.zeros((m, m, len(rows)))
        for j in range(m):
            np.take(self.factor[j, :j + 1], rows, axis=1, out=chol[j, :j + 1])
        return slots, np.moveaxis(chol, 2, 0), np.take(self.whitened[:m], rows, axis=1).T, self.n[rows]

    def _resize(self, new_cap):
        """Make the capacity ``new_cap``.

        Only the leading ``m x m`` block (``m`` the largest count) holds data;
        the rest of a factor is the identity. So the new arrays are allocated
        as zeros with a unit diagonal and only that block is copied: growth
        costs O(m^2) per ray, whatever the capacity was.
        """
        m = int(self.n.max(initial=0))
        r = self.n_rays
        for name, old in self.slots.items():
            new = np.zeros((new_cap, r) + old.shape[2:], dtype=old.dtype)
            new[:m] = old[:m]
            self.slots[name] = new
        factor = np.zeros((new_cap, new_cap, r))
        factor[np.arange(new_cap), np.arange(new_cap)] = 1.0
        factor[:m, :m] = self.factor[:m, :m]
        w = np.zeros((new_cap, r))
        w[:m] = self.whitened[:m]
        self.factor, self.whitened = factor, w

    def keep(self, mask):
        """Keep the rays selected by ``mask`` (a mask or an index), in place.

        The kept rays' leading ``m x m`` blocks (``m`` the largest count of
        all rays, so that every column is the identity past it) are gathered
        into the first columns, and the arrays become views of those columns:
        no new factor is allocated.
        """
        rows = np.flatnonzero(mask) if np.asarray(mask).dtype == bool else np.asarray(mask)
        m = int(self.n.max(initial=0))
        k = rows.size
        # ``np.take`` along the rays axis gathers about twice as fast as fancy indexing.
        for name, values in self.slots.items():
            values[:m, :k] = np.take(values[:m], rows, axis=1)
            self.slots[name] = values[:, :k]
        # Row by row and only on and below the diagonal (above it every factor is
        # zero): four times faster than one ``np.take`` of the (m, m, R) block.
        for j in range(m):
            self.factor[j, :j + 1, :k] = np.take(self.factor[j, :j + 1], rows, axis=1)
        self.factor = self.factor[:, :, :k]
        self.whitened[:m, :k] = np.take(self.whitened[:m], rows, axis=1)
        self.whitened = self.whitened[:, :k]
        for name in ("n", "pruned", "drawn", "observed", "sqrt_a", "a", "directions"):
            setattr(self, name, np.take(getattr(self, name), rows, axis=0))

    def covariance_to(self, t_new, m=None):
        """Covariances of the values at ``t_new`` with the first ``m`` slots (default all),
        zero in the padding (m, R)."""
        m = self.capacity if m is None else m
        lag = self.slots["t"][:m] - t_new
        if not self.memory:
            k = self.kernel.lag_covariance(lag, self.a, self.sqrt_a)
        else:
            sl = {name: values[:m] for name, values in self.slots.items()}
            r = np.sqrt(np.maximum(self.a * lag * lag + 2.0 * lag * sl["b"] + sl["c"], 0.0))
            k = self.variance * self.phi(r)
            if np.any(sl["deriv"]):
                cols, rows = np.nonzero(sl["deriv"])
                rr = r[cols, rows]
                k[cols, rows] = (self.variance * self.kernel.dphi_over_r(rr)
                                 * (lag[cols, rows] * sl["p"][cols, rows] + sl["q"][cols, rows]))
        np.multiply(k, np.arange(m)[:, None] < self.n, out=k)
        return k

    def conditional(self, t_new, mu_new):
        """Conditional mean, variance and ``v = L^{-1} k`` ((m, R), ``m = max(n)``) at ``t_new``.

        Past a ray's own count its covariances are zero, and so is ``v``.
        """
        m = int(self.n.max(initial=0))
        if not m:
            return mu_new.copy(), np.full(mu_new.shape, self.variance * (1.0 + self.nugget)), np.zeros((0,) + mu_new.shape)
        v = solve_lower(self.factor, self.covariance_to(t_new, m), m)
        mean = mu_new + rays_einsum("ir,ir->r", v, self.whitened[:m])
        var = self.variance * (1.0 + self.nugget) - rays_einsum("ir,ir->r", v, v)
        return mean, var, v

    def _append(self, add, v, s, z, fields):
        """Grow the factor by the row ``[v^T, s]`` on the rays ``add`` (see module docstring)."""
        rows = np.flatnonzero(add)
        if rows.size == 0:
            return
        idx = self.n[rows]
        m = v.shape[0]
        if np.all(idx == idx[0]):
            # Rays drawn together mostly hold the same count: then the new row
            # is one contiguous block of every array, written under the mask.
            i = int(idx[0])
            if m:
                np.copyto(self.factor[i, :m], v, where=add)
            np.copyto(self.factor[i, i], s, where=add)
            np.copyto(self.whitened[i], z, where=add)
            for name, values in fields.items():
                target = self.slots[name][i]
                np.copyto(target, values, where=add if target.ndim == 1 else add[:, None])
        else:
            if m:
                self.factor[idx, :m, rows] = v[:, rows].T
            self.factor[idx, idx, rows] = s[rows]
            self.whitened[idx, rows] = z[rows]
            for name, values in fields.items():
                self.slots[name][idx, rows] = values[rows]
        self.n[rows] += 1
        if self.slack == 1:
            over = rows[self.n[rows] > self.limit]
            if over.size:
                self._evict_oldest(over)

    def _ensure_room(self):
        if self.capacity < self.top and np.any(self.n >= self.capacity):
            self._resize(min(2 * self.capacity, self.top))

    def _evict_if_full(self, active=None):
        """Rays (of ``active``) whose window is full drop their oldest point (eq. (4)).

        Only rays with memory observations in their window get there: a cut
        (``_keep_last``) waits until the observations have left the window.
        """
        if self.slack > 1 and self.memory:
            full = self.n >= self.top
            if active is not None:
                full &= active
            if np.any(full):
                self._evict_oldest(np.flatnonzero(full))

    def draw(self, t_new, mu_new, z, active=None):
        """Draw ``f(t_new)`` given standard normals ``z``; returns f (R,).

        Rows where ``active`` is False are computed but leave the state as is.
        """
        self._ensure_room()
        self._evict_if_full(active)
        mean, var, v = self.conditional(t_new, mu_new)
        add = var > self.determined_tol * self.variance
        if active is not None:
            self.determined += int(np.count_nonzero(~add & active))
            add &= active
        else:
            self.determined += int(np.count_nonzero(~add))
        s = np.sqrt(np.where(add, var, 1.0))
        f = np.where(add, mean + s * z, mean)
        # A value on the ray has zero memory fields, and so has every slot past a ray's count.
        self._append(add, v, s, z, {"t": t_new, "y": f - mu_new})
        if self.slack > 1:
            self.drawn += 1 if active is None else active
            due = (self.drawn % self.slack == 0) & (self.n - self.limit >= np.maximum(self.observed, 1))
            if active is not None:
                due &= active
            if due.any():
                self._keep_last(np.flatnonzero(due), self.limit)
        return f

    def observe(self, origins, memory):
        """Condition every ray on its memory observations (``gpis_addon.marching.memory.RayMemory``).

        Observations are added in order; one that the previous ones determine
        (conditional variance below ``determined_tol`` of its prior variance) is skipped
        like a determined sample.
        """
        if not self.memory:
            raise ArgumentError("the sampler was created without memory=True")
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
            self._evict_if_full(present)
            m = int(self.n.max(initial=0))
            kv = self._covariance_of_observation(x, is_deriv, u, origins, present, m)
            v = solve_lower(self.factor, kv, m)
            var = prior - rays_einsum("ir,ir->r", v, v)
            add = present & (var > self.determined_tol * prior)
            s = np.sqrt(np.where(add, var, 1.0))
            z = (memory.values[:, k] - rays_einsum("ir,ir->r", v, self.whitened[:m])) / s
            self._append(add, v, s, z, {"t": t_k, "y": memory.values[:, k], "b": b, "c": c, "p": p, "q": q,
                                        "deriv": is_deriv, "e": e, "u": u})
        self.observed = self.n.copy()

    def _covariance_of_observation(self, x, is_deriv, u, origins, present, m):
        """Covariance of a new observation at ``x`` (value, or ``u . grad g``) with the first ``m`` slots (m, R)."""
        kern = self.kernel
        A = kern.precision
        sl = {name: values[:m] for name, values in self.slots.items()}
        # Slot positions in world space.
        pts = origins[None] + sl["t"][..., None] * self.directions[None] + sl["e"]
        delta = pts - x[None]
        r = np.sqrt(np.maximum(np.einsum("cri,ij,crj->cr", delta, A, delta), 0.0))
        k = self.variance * kern.phi(r)
        if np.any(is_deriv):
            # Cov(u . grad g(x), g(x_j)) = sigma^2 phi'(r)/r u^T A (x - x_j).
            uad = np.einsum("ri,ij,crj->cr", u, A, -delta)
            k = np.where(is_deriv, self.variance * kern.dphi_over_r(r) * uad, k)
        if np.any(sl["deriv"][:, present]):
            raise ArgumentError("a ray's memory may hold at most one derivative observation, and it comes last")
        k[np.arange(m)[:, None] >= self.n] = 0.0
        return k

    def _keep_last(self, rows, keep):
        """Condition ``rows`` (each holding more than ``keep`` points) on their last ``keep`` only.

        The kept points' factor is refactored afresh, ``L = chol(K + nugget
        sigma^2 I)`` over their ``t``, with the residuals ``w = L^{-1} y``: the
        state an uninterrupted draw on those points alone would have left.
        The conditional variance of each kept point given the earlier kept ones
        is at least what it was given all its predecessors, so the diagonal
        stays above ``determined_tol sigma^2``. The kept points are values on
the ray: ``draw`` cuts a ray only once its memory observations are older
than them.
        Rays are cut on the schedule of their own draw counts, so most rays
        of a batch are cut together; then every ray is computed and the others
        masked out, since scattering into the rays axis costs more than the
        arithmetic.
        """
        whole = 4 * rows.size >= self.n_rays
        cols = slice(None) if whole else rows
        n = self.n[cols]
        m = int(n.max())
        r = n.shape[0]
        pick = np.maximum(n - keep, 0) + np.arange(keep)[:, None]
        t = np.take_along_axis(self.slots["t"][:m, cols], pick, axis=0)
        y = np.take_along_axis(self.slots["y"][:m, cols], pick, axis=0)
        # K below the diagonal, k(t_i - t_j) for i > j, column after column,
        # in one pass (column j holds rows j + 1 .. keep - 1).
        below, right, start = _lower_pairs(keep)
        k_low = t[below]
        k_low -= t[right]
        k_low = self.kernel.lag_covariance(k_low, self.a[cols], self.sqrt_a[cols])
        # Only the lower triangle is computed, read and copied: above the
        # diagonal every factor is zero.
        chol = np.empty((keep, keep, r))
        # The first column has no earlier columns to subtract.
        chol[0, 0] = np.sqrt(self.variance * (1.0 + self.nugget))
        chol[1:, 0] = k_low[:start[1]] / chol[0, 0]
        for j in range(1, keep):
            lj = chol[j, :j]
            chol[j, j] = np.sqrt(np.maximum(self.variance * (1.0 + self.nugget) - rays_einsum("ir,ir->r", lj, lj),
                                            self.nugget * self.variance))
            if j + 1 < keep:
                k_col = k_low[start[j]:start[j + 1]]
                chol[j + 1:, j] = (k_col - rays_einsum("air,ir->ar", chol[j + 1:, :j], lj)) / chol[j, j]
        w = solve_lower(chol, y, keep)
        # Past the kept points the factor is the identity and the residuals and slots are zero.
        rest = _identity_rows(keep, m)[..., None]
        new = (("whitened", w), ("t", t), ("y", y))
        # The kept points are values on the ray: their memory fields are zero.
        memory_fields = MEMORY_FIELDS if self.memory else ()
        if whole:
            cut = np.zeros(self.n_rays, dtype=bool)
            cut[rows] = True
            for j in range(keep):
                np.copyto(self.factor[j, :j + 1], chol[j, :j + 1], where=cut)
            np.copyto(self.factor[keep:m, :m], rest, where=cut)
            for name, values in new:
                target = self.whitened if name == "whitened" else self.slots[name]
                np.copyto(target[:keep], values, where=cut)
                np.copyto(target[keep:m], 0.0, where=cut)
            for name in memory_fields:
                values = self.slots[name][:m]
                np.copyto(values, np.zeros((), values.dtype), where=cut if values.ndim == 2 else cut[:, None])
        else:
            for j in range(keep):
                self.factor[j, :j + 1, rows] = chol[j, :j + 1].T
            self.factor[keep:m, :m, rows] = rest
            for name, values in new:
                target = self.whitened if name == "whitened" else self.slots[name]
                target[:keep, rows] = values
                target[keep:m, rows] = 0.0
            for name in memory_fields:
                self.slots[name][:m, rows] = 0
        self.n[rows] = keep
        self.observed[rows] = 0
        self.pruned[rows] = True

    def _evict_oldest(self, rows):
        """Remove the first conditioning point of ``rows`` by a rank-1 update (eq. (3)-(4)).

        With ``L = [[a, 0], [x, L3]]`` and ``w = [w_1, w_3]``, the kept points
        have the factor ``L3'`` with ``L3' L3'^T = L3 L3^T + x x^T``. Givens
        rotations ``G_k`` of column ``k`` of ``L3`` against ``x`` (the
        classical ``cholupdate``, method note section 11) give ``[L3, x] Q =
        [L3', 0]`` with ``Q`` orthogonal; since ``y_3 = L3 w_3 + x w_1``, the
        new residuals are the leading part of ``Q^T [w_3; w_1]``: the same
        rotations applied to ``(w_3k, w_1)``. O(n^2) per evicted point. Rays
        with fewer points than the largest count meet identity padding, where
        ``x_k = 0`` and the rotation is the identity; so do the rays that keep
        all their points.
        """
        m = int(self.n[rows].max())
        ev = np.zeros(self.n_rays, dtype=bool)
        ev[rows] = True
        factor, w = self.factor, self.whitened
        # On rays that keep their points x = 0, w_1 = 0: every rotation is
        # exactly the identity (r = L_kk, c = 1, s = 0), so all rays are
        # rotated together, without gathering the evicting ones.
        x = np.where(ev, factor[1:m, 0], 0.0)
        w1 = np.where(ev, w[0], 0.0)
        for k in range(m - 1):
            lkk = factor[k + 1, k + 1]
            xk = x[k]
            r = np.hypot(lkk, xk)
            c, s = lkk / r, xk / r
            col = factor[k + 2:m, k + 1].copy()
            factor[k + 2:m, k + 1] = c * col + s * x[k + 1:]
            x[k + 1:] = c * x[k + 1:] - s * col
            factor[k + 1, k + 1] = r
            w3k = w[k + 1].copy()
            w[k + 1] = c * w3k + s * w1
            w1 = c * w1 - s * w3k
        factor[:m - 1, :m - 1] = np.where(ev, factor[1:m, 1:m], factor[:m - 1, :m - 1])
        last = np.zeros(m)
        last[m - 1] = 1.0
        factor[m - 1, :m] = np.where(ev, last[:, None], factor[m - 1, :m])
        factor[:m - 1, m - 1] = np.where(ev, 0.0, factor[:m - 1, m - 1])
        w[:m - 1] = np.where(ev, w[1:m], w[:m - 1])
        w[m - 1] = np.where(ev, 0.0, w[m - 1])
        for values in self.slots.values():
            mask = ev if values.ndim == 2 else ev[:, None]
            values[:m - 1] = np.where(mask, values[1:m], values[:m - 1])
            values[m - 1] = np.where(mask, 0, values[m - 1])
        self.n[rows] -= 1
        self.observed[rows] = np.maximum(self.observed[rows] - 1, 0)
        self.pruned[rows] = True
