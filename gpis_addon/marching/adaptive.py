"""Adaptive ray marching of a GPIS (method note sections 4-5).

Per ray, with the bounds of eq. (1)-(2) (``gpis_addon.gp.bounds``):

1. **Culling and mean pre-march.** Rays are clipped to the mean's band
   (``gpis_addon.geometry.culling``); then, while ``|mu(t)| - Q_eta sigma`` allows a
   long-range step of at least the floor, step ``D = (|mu| - Q_eta sigma) /
   Lambda_mu`` without drawing any GP sample: on that stretch ``f`` keeps the
   sign of ``mu`` with probability >= 1 - eta (long-range bound). A ray that
   reaches ``t_max`` this way is culled: a miss with zero samples.
2. **Sampled march.** Draw ``f(t_i)`` with the online sampler, conditioned on
   everything drawn on the ray, and step by ``max(D_long, D_local, floor)``
   clipped to ``t_max``. The floor ``floor_fraction * min(l_d, Q_eta sigma /
   Lambda_mu)`` (``l_d`` the lengthscale along the ray) stops the march from
   stalling where ``f`` approaches zero without crossing. It is small against
   the lengthscale (the GP hardly turns within it) and against the band (the
   mean moves by at most a tenth of the band within it, so a floor step
   cannot jump over the mean's own surface when sigma is small). Inside a
   floor step two crossings can be missed: the floor's error. With the
   default fraction 0.1, first-hit laws match a dense reference at spacing
   l/50 in every regime of ``tests/test_march_law.py``; 0.02 costs 25-35%
   more samples with no measurable change there.
3. **Refinement.** On a sign change between ``t_i`` and ``t_{i+1}``, probe
   the bracket with further conditioned samples at the Illinois
   (regula-falsi) point, kept 1% away from the ends, until the probe's
   ``|f|`` is below ``|slope| * tol`` (the root is within ~tol of it) or the
   bracket is shorter than ``tol = refine_fraction * l_d``; the hit is the
   linear interpolation inside the final bracket. If ``f`` has several crossings in the bracket one of
   them is found, not necessarily the first: the same floor error as above.

All rays of a batch advance together; finished rays are dropped from the
working set every iteration. ``max_samples`` caps the GP samples of a ray:
a ray that reaches it stops as a miss and is counted in ``truncated``.
"""

import numpy as np

from ..gp import bounds
from ..geometry.culling import clip_to_band
from ..gp.sampler import OnlineSampler


class RayState:
    """Per-ray outputs of a march over one batch of rays."""

    def __init__(self, n):
        self.t = np.full(n, np.inf)
        self.n_samples = np.zeros(n, dtype=np.int64)
        self.culled = np.zeros(n, dtype=bool)
        self.truncated = np.zeros(n, dtype=bool)
        self.pruned = np.zeros(n, dtype=bool)
        self.slope = np.zeros(n)
        self.side = np.zeros(n)
        self.determined = 0


def pre_march(mean, origins, directions, t, t_max, band, floor, lipschitz, max_iterations=512):
    """Advance ``t`` along the mean alone while the long-range bound allows steps >= floor.

    ``band`` is ``Q_eta sigma`` per ray. Returns the new ``t`` and the mask of
    rays that stay outside the band up to ``t_max`` (culled).
    """
    t = t.copy()
    active = np.flatnonzero(t < t_max)
    culled = np.zeros(t.shape, dtype=bool)
    for _ in range(max_iterations):
        if active.size == 0:
            break
        x = origins[active] + t[active, None] * directions[active]
        step = (np.abs(mean.value(x)) - band[active]) / lipschitz
        moving = step >= floor[active]
        if not np.any(moving):
            break
        stepped = active[moving]
        t[stepped] += step[moving]
        past = t[stepped] >= t_max[stepped]
        culled[stepped[past]] = True
        keep = np.ones(active.size, dtype=bool)
        keep[np.flatnonzero(moving)[past]] = False
        keep &= moving
        active = active[keep]
    return t, culled


def march_adaptive(field, origins, directions, t_min, t_max, eta, rng, n_max=None,
                   floor_fraction=0.1, refine_fraction=1e-3, max_samples=100000,
                   max_points=96, on_hit=None, memory=None):
    """March one batch of rays adaptively. Returns a ``RayState``.

    ``on_hit(indices, slots, chol, w, n, t_hit)`` receives the conditioning
    state of hit rays (for normals and memory), in groups, just before their
    rows leave the working set. ``memory`` (a ``RayMemory``) conditions each
    ray on observations before it starts.
    """
    kernel, mean = field.kernel, field.mean
    n = origins.shape[0]
    out = RayState(n)
    lip = float(mean.lipschitz)
    a = kernel.direction_scale(directions)
    sqrt_a = np.sqrt(a)
    sigma = kernel.sigma
    sqrt_m = np.sqrt(kernel.derivative_bound(directions))
    q = bounds.q_eta(eta, bounds.C1 * sqrt_m / lip)
    ceta = bounds.c_eta(eta)
    band = q * sigma
    floor = floor_fraction * np.minimum(1.0 / sqrt_a, band / lip)
    tol = refine_fraction / sqrt_a

    t_min, t_max, clipped = clip_to_band(mean, origins, directions, t_min, t_max, band)
    t_start, culled = pre_march(mean, origins, directions, t_min, t_max, band, floor, lip)
    out.culled = culled | clipped
    idx = np.flatnonzero(~out.culled)
    if idx.size == 0:
        return out

    o, d = origins[idx], directions[idx]
    sampler = OnlineSampler(kernel, directions[idx], n_max=n_max, max_points=max_points,
                            memory=memory is not None)
    if memory is not None:
        sampler.observe(origins[idx], memory.subset(idx))
    tmax = t_max[idx]
    fl, tl, bd, sm = floor[idx], tol[idx], band[idx], sqrt_m[idx]
    t_cur = t_start[idx]
    mu_cur = mean.value(o + t_cur[:, None] * d)
    f_cur = sampler.draw(t_cur, mu_cur, rng.standard_normal(idx.size))
    count = np.ones(idx.size, dtype=np.int64)
    refining = np.zeros(idx.size, dtype=bool)
    lo_t, lo_f = t_cur.copy(), f_cur.copy()
    hi_t, hi_f = t_cur.copy(), f_cur.copy()
    lo_g, hi_g = lo_f.copy(), hi_f.copy()
    last_side = np.zeros(idx.size, dtype=np.int8)

    alive = np.ones(idx.size, dtype=bool)
    # Hit rays keep their rows (untouched) until the next compaction, so their
    # conditioning states are handed to ``on_hit`` together, just before it.
    pending = []

    def report_hits(rows):
        if on_hit is not None:
            g = idx[rows]
            m = max(int(sampler.n[rows].max()), 1)
            on_hit(g, *sampler.state(rows, m), out.t[g])

    while idx.size:
        step = bounds.step_length(f_cur, mu_cur, sigma, sm, lip, bd / sigma, ceta)
        t_march = np.minimum(t_cur + np.maximum(step, fl), tmax)
        with np.errstate(invalid="ignore", divide="ignore"):
            width = hi_t - lo_t
            probe = lo_t + np.clip(lo_g / (lo_g - hi_g), 0.01, 0.99) * width
        t_next = np.where(refining, probe, t_march)
        mu_next = mean.value(o + t_next[:, None] * d)
        f_next = sampler.draw(t_next, mu_next, rng.standard_normal(idx.size), alive)
        count += alive

        crossed = alive & ~refining & (np.signbit(f_next) != np.signbit(f_cur))
        hi_t = np.where(crossed, t_next, hi_t)
        hi_f = np.where(crossed, f_next, hi_f)
        lo_t = np.where(crossed, t_cur, lo_t)
        lo_f = np.where(crossed, f_cur, lo_f)
        lo_g = np.where(crossed, lo_f, lo_g)
        hi_g = np.where(crossed, hi_f, hi_g)
        last_side = np.where(crossed, 0, last_side)
        probed = alive & refining
        converged = probed & (np.abs(f_next) * width <= np.abs(hi_f - lo_f) * tl)

        same_as_lo = np.signbit(f_next) == np.signbit(lo_f)
        move_lo = alive & refining & same_as_lo
        move_hi = alive & refining & ~same_as_lo
        lo_t = np.where(move_lo, t_next, lo_t)
        lo_f = np.where(move_lo, f_next, lo_f)
        hi_t = np.where(move_hi, t_next, hi_t)
        hi_f = np.where(move_hi, f_next, hi_f)
        hi_g = np.where(move_hi, f_next, np.where(move_lo & (last_side == 1), 0.5 * hi_g, hi_g))
        lo_g = np.where(move_lo, f_next, np.where(move_hi & (last_side == -1), 0.5 * lo_g, lo_g))
        last_side = np.where(move_lo, 1, np.where(move_hi, -1, last_side))
        refining |= crossed

        advanced = alive & ~refining
        t_cur = np.where(advanced, t_next, t_cur)
        f_cur = np.where(advanced, f_next, f_cur)
        mu_cur = np.where(advanced, mu_next, mu_cur)

        hit = alive & refining & (converged | (hi_t - lo_t <= tl))
        missed = advanced & (t_cur >= tmax)
        capped = alive & ~hit & ~missed & (count >= max_samples)
        done = hit | missed | capped
        if np.any(done):
            rows = np.flatnonzero(done)
            hit_rows = np.flatnonzero(hit)
            if hit_rows.size:
                frac = lo_f[hit_rows] / (lo_f[hit_rows] - hi_f[hit_rows])
                g = idx[hit_rows]
                out.t[g] = lo_t[hit_rows] + frac * (hi_t[hit_rows] - lo_t[hit_rows])
                out.slope[g] = (hi_f[hit_rows] - lo_f[hit_rows]) / (hi_t[hit_rows] - lo_t[hit_rows])
                out.side[g] = np.where(lo_f[hit_rows] > 0, 1.0, -1.0)
                pending.append(hit_rows)
            out.n_samples[idx[rows]] = count[rows]
            out.truncated[idx[capped]] = True
            out.pruned[idx[rows]] = sampler.pruned[rows]
            # Finished rays stay in the arrays until the next compaction: their
            # draws cost arithmetic but leave the sampler untouched (``alive``).
            alive &= ~done
            refining &= ~done
        n_dead = idx.size - np.count_nonzero(alive)
        if n_dead == 0 or 4 * n_dead < idx.size:
            continue
        if pending:
            report_hits(np.concatenate(pending))
            pending = []
        keep = alive
        idx = idx[keep]
        sampler.keep(keep)
        o, d, tmax = o[keep], d[keep], tmax[keep]
        fl, tl, bd, sm = fl[keep], tl[keep], bd[keep], sm[keep]
        t_cur, f_cur, mu_cur = t_cur[keep], f_cur[keep], mu_cur[keep]
        count, refining = count[keep], refining[keep]
        lo_t, lo_f, hi_t, hi_f = lo_t[keep], lo_f[keep], hi_t[keep], hi_f[keep]
        lo_g, hi_g, last_side = lo_g[keep], hi_g[keep], last_side[keep]
        alive = alive[keep]
    out.determined = sampler.determined
    return out
