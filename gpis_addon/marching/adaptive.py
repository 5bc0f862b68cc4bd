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
   clipped to ``t_max``. Where the mean bounds its own slope along the ray
   (``Mean.local_slope``), ``D_local`` is also taken with that slope in
   place of ``Lambda_mu``, within its reach (``local_step``): a ray nearly
   parallel to a surface-like GPIS then steps several times further. The
   floor ``floor_fraction * min(l_d, Q_eta sigma / Lambda_mu)`` (``l_d``
   the lengthscale along the ray) stops the march from
   stalling where ``f`` approaches zero without crossing. It is small against
   the lengthscale (the GP hardly turns within it) and against the band (the
   mean moves by at most a tenth of the band within it, so a floor step
   cannot jump over the mean's own surface when sigma is small). It is
   never below ``FLOOR_ULPS`` units in the last place of ``t``
   (``floor_at``): with sigma below about 1e-16 of the distances a smaller
   step would not move the ray at all, and the march would stall until
   ``max_samples``. Inside a floor step two crossings can be missed: the
   floor's error. With the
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
working set once a quarter of them are done, all arrays at once
(``RayArrays.take``). ``max_samples`` caps the GP samples of a ray:
a ray that reaches it stops as a miss and is counted in ``truncated``.
"""

import numpy as np

from ..gp import bounds
from ..geometry.culling import clip_to_band
from ..gp.sampler import OnlineSampler
from ..workers import Stopped
from . import bracket
from .streams import VALUES




# Each sample is conditioned on the last DEFAULT_N_MAX points of its ray
# (eq. (3)-(4)): the cheapest count measured whose first-hit laws match the
# dense exact reference on long chords, grazing rays and volumetric cases
# for the squared exponential, Matern 5/2 and rational quadratic kernels,
# also at 20000 rays (tests/test_march_law.py; figures in the README).
DEFAULT_N_MAX = 8
# The step floor in units in the last place of t (module docstring, step 2).
FLOOR_ULPS = 8.0


class BatchResult:
    """Per-ray outputs of a march over one batch of rays (both marchers)."""

    def __init__(self, n):
        self.t = np.full(n, np.inf)
        self.n_samples = np.zeros(n, dtype=np.int64)
        self.culled = np.zeros(n, dtype=bool)
        self.truncated = np.zeros(n, dtype=bool)
        self.pruned = np.zeros(n, dtype=bool)
        self.slope = np.zeros(n)
        self.determined = 0


class RayArrays:
    """Named per-ray arrays of a working set, all indexed by ray along their first axis.

    ``take(keep)`` keeps the rays selected by ``keep`` (a mask or an index) in
    every array at once.
    """

    def __init__(self, **arrays):
        self.__dict__.update(arrays)

    def take(self, keep):
        # An index and ``np.take``: a boolean mask gathers each array 6 times
        # slower, fancy indexing of an (R, 3) array too.
        rows = np.flatnonzero(keep) if np.asarray(keep).dtype == bool else keep
        for name, values in vars(self).items():
            setattr(self, name, np.take(values, rows, axis=0))


def floor_at(floor, t):
    """The step floor at positions ``t``: ``floor``, or at least ``FLOOR_ULPS`` ulps of ``t``
    (``eps |t|`` is between one and two ulps, and much cheaper than ``np.spacing``)."""
    return np.maximum(floor, (FLOOR_ULPS * np.finfo(np.float64).eps) * np.abs(t))


def floors_over(floor, tol, t_min, t_max):
    """The step floor and the refinement tolerance (per ray) raised once to
    ``FLOOR_ULPS`` ulps of the largest ``|t|`` of each ray's interval, and
    whether some interval is unbounded (then ``floor_at`` is applied again at
    every step, at the ray's ``t``). Returns ``(floor, tol, unbounded)``."""
    bounded = np.isfinite(t_max)
    reach = np.maximum(np.abs(t_min), np.where(bounded, np.abs(t_max), 0.0))
    return floor_at(floor, reach), floor_at(tol, reach), not bool(np.all(bounded))


def track_slopes(mean, w, x, advanced=None):
    """Keep the mean's local slope and its reach (``Mean.local_slope``) at the rays'
    current points in ``w.slope_cur`` and ``w.reach_cur``: all rays at ``x``, or
    with ``advanced`` only the rays that moved there."""
    slope, reach = mean.local_slope(x, w.d)
    reach = np.broadcast_to(reach, slope.shape)
    if advanced is None:
        w.slope_cur, w.reach_cur = slope, reach.copy()
    else:
        w.slope_cur = np.where(advanced, slope, w.slope_cur)
        w.reach_cur = np.where(advanced, reach, w.reach_cur)


def start_slopes(mean, w, x, gp_rate):
    """Whether ``mean`` bounds its own slope (``Mean.has_local_slope``); if so its
    slopes at the first points ``x`` are kept in ``w`` (``track_slopes``), with
    ``w.gp_rate = gp_rate`` (``C_eta sqrt(M)``) for ``local_step``."""
    if not mean.has_local_slope:
        return False
    track_slopes(mean, w, x)
    w.gp_rate = gp_rate
    return True


def march_step(w, step, local, unbounded):
    """The step of every ray of the working set ``w`` from its bound ``step`` of
    eq. (1)-(2): at least the local step with the mean's own slope (``local``,
    ``local_step``) and at least the floor. Where some interval is ``unbounded``
    the floor and the refinement tolerance are first raised to ``FLOOR_ULPS``
    ulps of each ray's current ``t`` (``floors_over``)."""
    if unbounded:
        w.floor, w.tol = floor_at(w.floor, w.t_cur), floor_at(w.tol, w.hi_t)
    if local:
        step = np.maximum(step, local_step(w.f_cur, w.slope_cur, w.gp_rate, w.reach_cur))
    return np.maximum(step, w.floor)


def local_step(f, slope, gp_rate, reach):
    """The local step of eq. (1) with the mean's local slope: ``min(|f| / (slope +
    C_eta sqrt(M)), reach)``, ``gp_rate = C_eta sqrt(M)``. The local bound needs
    only ``mu(t + s) >= mu(t) - slope s`` on the step, which ``Mean.local_slope``
    gives within ``reach``; on a ray nearly parallel to the surface ``slope`` is
    far below ``Lambda_mu``."""
    return np.minimum(np.abs(f) / (slope + gp_rate), reach)


def pre_march(mean, origins, directions, t, t_max, band, floor, lipschitz, max_iterations=512):
    """Advance ``t`` along the mean alone while the long-range bound allows steps >= floor.

    ``band`` is ``Q_eta sigma`` per ray. Returns the new ``t``, where each
    ray's last step started (``t_before``: the old ``t`` for rays that did not
    move), the mean there (``mu_before``, outside the band: it has the sign
    ``f`` keeps over the step; 0 for rays that did not move) and the mask of
    rays that stay outside the band up to ``t_max`` (culled).
    """
    t = t.copy()
    t_before = t.copy()
    mu_before = np.zeros(t.shape)
    culled = np.zeros(t.shape, dtype=bool)
    # The marching rays' own arrays; a ray that stops is written back at once
    # and stays (not alive) until a quarter of them have stopped.
    index = np.flatnonzero(t < t_max)
    o, d, t_a, t_end, band_a, floor_a = (np.take(a, index, axis=0)
                                         for a in (origins, directions, t, t_max, band, floor))
    t_b, mu_b = t_a.copy(), np.zeros(index.size)
    alive = np.ones(index.size, dtype=bool)
    for _ in range(max_iterations):
        if not alive.any():
            break
        mu = mean.value(o + t_a[:, None] * d)
        step = (np.abs(mu) - band_a) / lipschitz
        moving = alive & (step >= floor_at(floor_a, t_a))
        t_b = np.where(moving, t_a, t_b)
        mu_b = np.where(moving, mu, mu_b)
        t_a = np.where(moving, t_a + step, t_a)
        past = moving & (t_a >= t_end)
        stopped = np.flatnonzero(alive & ~(moving & ~past))
        if stopped.size:
            rows = index[stopped]
            t[rows], t_before[rows], mu_before[rows] = t_a[stopped], t_b[stopped], mu_b[stopped]
            culled[rows] = past[stopped]
            alive[stopped] = False
        if 4 * (alive.size - np.count_nonzero(alive)) >= alive.size:
            keep = np.flatnonzero(alive)
            index, o, d, t_a, t_end, band_a, floor_a, t_b, mu_b = (
                np.take(a, keep, axis=0) for a in (index, o, d, t_a, t_end, band_a, floor_a, t_b, mu_b))
            alive = alive[keep]
    rows = index[alive]
    t[rows], t_before[rows], mu_before[rows] = t_a[alive], t_b[alive], mu_b[alive]
    return t, t_before, mu_before, culled


def step_constants(field, directions, eta, floor_fraction, refine_fraction):
    """Per-ray constants of the step rule of eq. (1)-(2): ``(Lambda_mu, a = d^T A d,
    sqrt(a), sigma, sqrt(M), C_eta, band Q_eta sigma, step floor, refinement tolerance)``."""
    kernel, mean = field.kernel, field.mean
    lip = float(mean.lipschitz)
    a = kernel.direction_scale(directions)
    sqrt_a = np.sqrt(a)
    sqrt_m = np.sqrt(kernel.derivative_bound_of(a))
    band = bounds.q_eta(eta, bounds.C1 * sqrt_m / lip) * kernel.sigma
    floor = floor_fraction * np.minimum(1.0 / sqrt_a, band / lip)
    return (lip, a, sqrt_a, kernel.sigma, sqrt_m, bounds.c_eta(eta), band, floor,
            refine_fraction / sqrt_a)


def band_start(mean, origins, directions, t_min, t_max, band, floor, lip):
    """Where each ray's march starts: its interval clipped to the band's box, then
    pre-marched on the mean alone. Returns ``(t_min, t_max, t_start, t_before,
    mu_before, culled)``: ``t_before`` where the last pre-march step started
    and ``mu_before`` the mean there (see ``crossed_before_start``), ``culled``
    for rays that cannot meet the band. A ray clipped to the box but not
    pre-marched has ``t_before`` its own ``t_min``: outside the box ``f``
    keeps the mean's sign too, and with a vanishing sigma the box's entry may
    round onto the mean's surface."""
    t_ray = np.broadcast_to(np.asarray(t_min, dtype=np.float64), (origins.shape[0],))
    t_min, t_max, clipped = clip_to_band(mean, origins, directions, t_min, t_max, band)
    t_start, t_before, mu_before, culled = pre_march(mean, origins, directions, t_min, t_max, band,
                                                     floor, lip)
    unmoved = np.flatnonzero(~(culled | clipped) & (t_before == t_start) & (t_min > t_ray))
    if unmoved.size:
        t_before[unmoved] = t_ray[unmoved]
        mu_before[unmoved] = mean.value(origins[unmoved] + t_ray[unmoved, None] * directions[unmoved])
    return t_min, t_max, t_start, t_before, mu_before, culled | clipped


def crossed_before_start(t_before, t_start, f_start, mu_before):
    """Rays whose first value already has the sign opposite to the mean's where
    the last pre-march step began (``mu_before``).

    The pre-march stepped to ``t_start`` because ``f`` keeps the sign of
    ``mu_before`` on the way with probability >= 1 - eta (eq. (1)); when the
    first draw ``f(t_start)`` has the other sign, the ray's first crossing
    lies behind it. (The mean at ``t_start`` itself will not do: with a
    vanishing sigma the step lands on the mean's surface, and rounding may
    put it just inside.) Those rays (with ``t_before < t_start``) draw
    ``f(t_before)`` too and, when it has the sign of ``mu_before``, refine
    the bracket ``[t_before, t_start]`` like any other; without that step
    they would march on from the far side and miss the surface.
    """
    return (t_before < t_start) & (np.signbit(f_start) != np.signbit(mu_before))


def left_band(mean, w, advanced):
    """The ``advanced`` rays of ``w`` without a far end (``t_max = inf``) that have
    left the band for good: the mean's range on the rest of the ray,
    ``[t_cur, inf)``, lies outside the band ``|mu| <= Q_eta sigma`` on the side
    of ``f``'s sign. As for a ray culled before its march (``clip_to_band``),
    ``f`` keeps that sign there (eq. (1)). This ends a ray that starts inside
    a plane and heads further in, which the plane's band interval (the band
    and the inside below it) does not bound."""
    gone = np.zeros(advanced.shape, dtype=bool)
    rows = np.flatnonzero(advanced & np.isinf(w.t_max))
    if rows.size:
        lo, hi = mean.segment_range(w.o[rows], w.d[rows], w.t_cur[rows], w.t_max[rows])
        band, f = w.band[rows], w.f_cur[rows]
        gone[rows] = ((lo > band) & (f > 0.0)) | ((hi < -band) & (f < 0.0))
    return gone


def settle(w, advanced, t_next, f_next, mu_next, converged, max_samples, mean=None):
    """Move the ``advanced`` rays of the working set ``w`` to ``t_next`` and sort out
    which rays are done. Returns ``(hit, capped, done)``: rays whose bracket
    converged (or is shorter than ``tol``), rays that reached ``max_samples``,
    and every finished ray (those, and rays past ``t_max``, or with ``mean``
    given (some interval is unbounded) rays that have ``left_band``)."""
    w.t_cur = np.where(advanced, t_next, w.t_cur)
    w.f_cur = np.where(advanced, f_next, w.f_cur)
    w.mu_cur = np.where(advanced, mu_next, w.mu_cur)
    # ``tol`` is at least a few ulps of t (``floors_over``): a narrower bracket
    # cannot be probed inside any more.
    hit = w.refining & w.alive & (converged | (w.hi_t - w.lo_t <= w.tol))
    missed = advanced & (w.t_cur >= w.t_max)
    if mean is not None:
        missed |= left_band(mean, w, advanced)
    capped = w.alive & ~hit & ~missed & (w.count >= max_samples)
    return hit, capped, hit | missed | capped


def retire(out, w, rows, capped, done):
    """Record the sample counts of the finished ``rows`` (and which were ``capped``) in
    the ``BatchResult`` ``out``; their rows stay in ``w``, no longer alive."""
    out.n_samples[w.index[rows]] = w.count[rows]
    out.truncated[w.index[np.flatnonzero(capped)]] = True
    w.alive &= ~done
    w.refining &= ~done


# Finished rows a compaction waits for at least (unless every row is done).
# A finished row costs about 0.3 us per step and a compaction (with the
# normals of the hits it hands over) about 0.3 ms, so on small working sets
# the numpy calls of a compaction cost more than the rows they remove.
MIN_COMPACTION = 128


def compaction_due(w):
    """Whether the working set ``w`` is compacted now: when a quarter of it, and at
    least ``MIN_COMPACTION`` rows, have finished, or all of it."""
    n_dead = w.index.size - np.count_nonzero(w.alive)
    return n_dead > 0 and ((4 * n_dead >= w.index.size and n_dead >= MIN_COMPACTION)
                           or n_dead == w.index.size)


def march_adaptive(field, origins, directions, t_min, t_max, eta, streams, n_max=None,
                   floor_fraction=0.1, refine_fraction=1e-3, max_samples=100000,
                   max_points=96, on_hit=None, memory=None, should_stop=None):
    """March one batch of rays adaptively. Returns a ``BatchResult``.

    ``streams`` (a ``RayStreams`` of the batch's rays) gives each ray's
    ``k``-th value the normal of its ``k``-th draw.

    ``on_hit(indices, slots, chol, w, n, t_hit)`` receives the conditioning
    state of hit rays (for normals and memory), in groups, just before their
    rows leave the working set. ``memory`` (a ``RayMemory``) conditions each
    ray on observations before it starts. ``n_max=None`` conditions on
    every point up to ``max_points`` (exact until then). ``should_stop()`` is asked before
    every step of the batch; True raises ``gpis_addon.workers.Stopped``.
    """
    kernel, mean = field.kernel, field.mean
    n = origins.shape[0]
    out = BatchResult(n)
    lip, a, sqrt_a, sigma, sqrt_m, ceta, band, floor, tol = step_constants(
        field, directions, eta, floor_fraction, refine_fraction)

    t_min, t_max, t_start, t_before, mu_before, out.culled = band_start(
        mean, origins, directions, t_min, t_max, band, floor, lip)
    idx = np.flatnonzero(~out.culled)
    if idx.size == 0:
        return out

    o, d = np.take(origins, idx, axis=0), np.take(directions, idx, axis=0)
    sampler = OnlineSampler(kernel, d, n_max=n_max, max_points=max_points, memory=memory is not None)
    if memory is not None:
        sampler.observe(o, memory.subset(idx))
    t_cur = t_start[idx]
    x_cur = o + t_cur[:, None] * d
    mu_cur = mean.value(x_cur)
    f_cur = sampler.draw(t_cur, mu_cur, streams.normal(idx, 0, VALUES))
    # Per-ray constants of the step bound (``D_long = (|mu| - Q sigma) / Lambda``,
    # ``D_local = |f| / (Lambda + C_eta sqrt(M))``) are computed once here.
    ray_floor, ray_tol, unbounded = floors_over(floor[idx], tol[idx], t_min[idx], t_max[idx])
    gp_rate = ceta * sqrt_m[idx]
    rays = RayArrays(
        index=idx, o=o, d=d, t_max=t_max[idx], floor=ray_floor, tol=ray_tol, band=band[idx],
        local_rate=lip + gp_rate,
        t_cur=t_cur, f_cur=f_cur, mu_cur=mu_cur,
        count=np.ones(idx.size, dtype=np.int64), refining=np.zeros(idx.size, dtype=bool),
        alive=np.ones(idx.size, dtype=bool), **bracket.new_brackets(t_cur, f_cur))
    local = start_slopes(mean, rays, x_cur, gp_rate)
    behind = crossed_before_start(t_before[idx], t_cur, f_cur, mu_before[idx])
    if np.any(behind):
        t_back = np.where(behind, t_before[idx], t_cur)
        mu_back = mean.value(o + t_back[:, None] * d)
        f_back = sampler.draw(t_back, mu_back, streams.normal(idx, 1, VALUES), behind)
        rays.count += behind
        rays.refining = behind & (np.signbit(f_back) == np.signbit(mu_before[idx]))
        bracket.open_behind(rays, rays.refining, t_back, f_back)
    # Hit rays keep their rows (untouched) until the next compaction, so their
    # conditioning states are handed to ``on_hit`` together, just before it.
    pending = []

    def report_hits(rows):
        if on_hit is not None:
            g = rays.index[rows]
            m = max(int(sampler.n[rows].max()), 1)
            on_hit(g, *sampler.state(rows, m), out.t[g])

    while rays.index.size:
        if should_stop is not None and should_stop():
            raise Stopped("march stopped on request")
        w = rays
        step = bounds.step_length(w.f_cur, w.mu_cur, w.band, lip, w.local_rate)
        t_march = np.minimum(w.t_cur + march_step(w, step, local, unbounded), w.t_max)
        probe, width = bracket.probe_points(w)
        t_next = np.where(w.refining, probe, t_march)
        x_next = w.o + t_next[:, None] * w.d
        mu_next = mean.value(x_next)
        f_next = sampler.draw(t_next, mu_next, streams.normal(w.index, w.count, VALUES), w.alive)
        w.count += w.alive

        marching = w.alive & ~w.refining
        crossed = marching & (np.signbit(f_next) != np.signbit(w.f_cur))
        probed = w.alive & w.refining
        converged = bracket.converged(w, probed, f_next, width, w.tol)
        bracket.update(w, np.flatnonzero(crossed), np.flatnonzero(probed), w.t_cur, w.f_cur, t_next, f_next)
        w.refining |= crossed

        advanced = marching & ~crossed
        hit, capped, done = settle(w, advanced, t_next, f_next, mu_next, converged, max_samples,
                                  mean if unbounded else None)
        if local:
            track_slopes(mean, w, x_next, advanced)
        if np.any(done):
            rows = np.flatnonzero(done)
            hit_rows = np.flatnonzero(hit)
            if hit_rows.size:
                g = w.index[hit_rows]
                out.t[g], out.slope[g] = bracket.hits(w, hit_rows)
                pending.append(hit_rows)
            out.pruned[w.index[rows]] = sampler.pruned[rows]
            # Finished rays stay in the arrays until the next compaction: their
            # draws cost arithmetic but leave the sampler untouched (``alive``).
            retire(out, w, rows, capped, done)
        if not compaction_due(w):
            continue
        if pending:
            report_hits(np.concatenate(pending))
            pending = []
        keep = np.flatnonzero(w.alive)
        sampler.keep(keep)
        rays.take(keep)
    out.determined = sampler.determined
    return out
