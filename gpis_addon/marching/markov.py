"""Adaptive marching with exact state-space draws for Matern 3/2 and 5/2 (method note section 11).

The march is that of ``gpis_addon.marching.adaptive``: the same band
clipping and mean pre-march, the same step ``max(D_long, D_local, floor)``
from the bounds of eq. (1)-(2), the same Illinois refinement and the same
stopping rules, except that march steps are rounded down to the grid of
exact precomputed steps of ``gpis_addon.gp.markov.StepTable`` (shorter steps
only make a miss less likely) and that a refinement probe of a bracket
opened by a grid step moves from the Illinois point by at most 1/128 of the
bracket, so that both its legs lie on that grid (``StepTable.split``; other
brackets round the probe down to the grid). Any probe inside the bracket
chosen from the values drawn so far keeps the law exact. Only the draws
differ. Along the ray the GP part is Gauss-Markov in the state ``(g, g')``
(3/2) or ``(g, g', g'')`` (5/2) (``gpis_addon.gp.markov``), so

- a march step from ``t_i`` to ``t_{i+1}`` draws the next state from
  ``N(A s_i, Q)``: exact given everything drawn before on the ray, O(1) per
  sample, with no conditioning window and nothing pruned;
- a refinement probe inside a bracket ``[t_lo, t_hi]`` is a Gaussian bridge
  between the two bracketing states, which by the Markov property is its law
  given every value drawn on the ray;
- the hit is the end of the final bracket with the smaller ``|f|``
  (``bracket.nearer_ends``): within the refinement tolerance of the crossing
  as the interpolated point of the other marchers is, and its state was
  drawn, so the along-ray derivative ``g'`` for the normal
  (``gpis_addon.marching.march``) is the state's own, exact given the ray
  with no further draw.

A ray may start from a known state: ``StartState`` holds the value (renewal
memory) and the along-ray slope (renewal+) observed at a point of the ray
before ``t_min``; the other state components are drawn from their
conditional law, then the first sample is a forward step.
"""

import numpy as np

from ..gp import bounds, markov
from . import bracket
from .adaptive import (BatchResult, RayArrays, band_start, compaction_due, crossed_before_start, floors_over,
                       march_step, retire, settle, start_slopes, step_constants, track_slopes)
from .memory import MAX_POINTS
from ..workers import Stopped
from .streams import BACKWARD, BRIDGES, START, START_KNOWN, VALUES
from ..validation import ArgumentError

ON_RAY_TOLERANCE = 1e-9
# Below one marching row in FEW_MARCHING, only the marching rows step forward.
FEW_MARCHING = 2


class StartState:
    """Known state components at ``t0`` (R,) per ray: ``known`` (2, R) holds
    ``g`` and ``g'`` along the ray, ``k`` (R,) how many of them are known
    (0: stationary start at the first sample)."""

    def __init__(self, t0, known, k):
        self.t0 = np.asarray(t0, dtype=np.float64)
        self.known = np.asarray(known, dtype=np.float64)
        self.k = np.asarray(k, dtype=np.int64)

    def subset(self, index):
        return StartState(self.t0[index], self.known[:, index], self.k[index])


def _on_ray_start(kernel, origins, directions, t_min, memory):
    """Per ray: whether its memory is renewal or renewal+ on the ray itself
    (``ok``), with the start ``t0`` and the known ``(g, g')`` there."""
    n = origins.shape[0]
    t0 = np.array(t_min, dtype=np.float64, copy=True)
    known = np.zeros((2, n))
    count = memory.count
    ok = count <= 2
    if memory.size == 0:
        return ok, t0, known
    scale = np.sqrt(np.linalg.eigvalsh(kernel.precision).max())
    has = count >= 1
    rel = memory.points[:, 0] - origins
    tp = np.einsum("ri,ri->r", rel, directions)
    off = np.linalg.norm(rel - tp[:, None] * directions, axis=1) * scale
    ok &= ~has | ((off <= ON_RAY_TOLERANCE) & ~memory.is_derivative[:, 0]
                  & (tp <= t_min + ON_RAY_TOLERANCE / scale))
    two = count == 2
    if memory.size < 2:
        ok &= ~two
    elif np.any(two):
        same = np.linalg.norm(memory.points[:, 1] - memory.points[:, 0], axis=1) * scale <= ON_RAY_TOLERANCE
        cos = np.einsum("ri,ri->r", memory.directions[:, 1], directions)
        ok &= ~two | (memory.is_derivative[:, 1] & same & (np.abs(cos) >= 1.0 - 1e-12))
        known[1] = np.where(two, memory.values[:, 1] * np.sign(cos), 0.0)
    t0 = np.where(has, np.minimum(tp, t_min), t0)
    known[0] = np.where(has, memory.values[:, 0], 0.0)
    return ok, t0, known


def markov_startable(kernel, origins, directions, t_min, memory):
    """Rays whose memory the state-space sampler can start from: none; or a value
    ``g(x0)`` at a point ``x0 = o + t0 d`` of the ray with ``t0 <= t_min``,
    optionally followed by the derivative along ``+-d`` at the same point.
    Anything else (``global`` memory, points off the ray, other derivative
    directions) needs the Cholesky sampler."""
    return _on_ray_start(kernel, origins, directions, t_min, memory)[0]


def start_from_memory(kernel, origins, directions, t_min, memory):
    """``StartState`` of rays whose memory is all ``markov_startable``, else None."""
    ok, t0, known = _on_ray_start(kernel, origins, directions, t_min, memory)
    if not np.all(ok):
        return None
    return StartState(t0, known, memory.count.copy())


def _initial_state(model, sigma, lam, start, t_cur, streams, idx):
    """States at ``t_cur``: stationary, or a forward step from each ray's ``StartState``."""
    p = model.order
    z = streams.normal(idx, 0, START, p)
    if start is None:
        return markov.stationary_draw(model, z), 0
    s0 = np.empty((p, t_cur.shape[0]))
    scaled = start.known / np.array([sigma, 1.0])[:, None]
    scaled[1] /= sigma * lam
    for k in np.unique(start.k):
        rows = np.flatnonzero(start.k == k)
        s0[:, rows] = markov.start_draw(model, scaled[:k, rows], streams.normal(idx[rows], 0, START_KNOWN, p - k))
    with_memory = start.k > 0
    x = np.where(with_memory, lam * np.maximum(t_cur - start.t0, 0.0), 0.0)
    stepped, clamped = markov.forward_draw(model, s0, x, z)
    return (np.where(with_memory, stepped, markov.stationary_draw(model, z)),
            int(np.count_nonzero(clamped & with_memory)))


def march_markov(field, origins, directions, t_min, t_max, eta, streams, floor_fraction=0.1,
                 refine_fraction=1e-3, max_samples=100000, on_hit=None, start=None,
                 keep_values=False, should_stop=None):
    """March one batch of Matern 3/2 or 5/2 rays with exact state-space draws. Returns a ``BatchResult``.

    Arguments as ``march_adaptive`` (``should_stop()`` is asked before every
    step; True raises ``gpis_addon.workers.Stopped``); ``start`` a
    ``StartState`` or None.
    ``on_hit(indices, along, slots, n)`` receives, once for the batch's hits,
    the GP's along-ray derivative ``g'`` at each hit (from the state drawn
    there) and, with ``keep_values``, the last ``MAX_POINTS`` drawn values as
    slots ``t``/``y`` (``y = f - mu``) with their count ``n``, and ``skip``
    marking the hit's own slot (the bracket end it is at), which memory
    leaves out: it records the hit as ``f = 0`` there.
    """
    kernel, mean = field.kernel, field.mean
    model = markov.model_for(kernel)
    if model is None:
        raise ArgumentError(f"kernel {kernel.name} has no state-space form; use march_adaptive")
    table = markov.TABLES[kernel.name]
    p = model.order
    n = origins.shape[0]
    out = BatchResult(n)
    lip, a, sqrt_a, sigma, sqrt_m, ceta, band, floor, tol = step_constants(
        field, directions, eta, floor_fraction, refine_fraction)
    rate = model.rate(a)

    t_min, t_max, t_start, t_before, mu_before, out.culled = band_start(
        mean, origins, directions, t_min, t_max, band, floor, lip)
    idx = np.flatnonzero(~out.culled)
    if idx.size == 0:
        return out

    o, d = origins[idx], directions[idx]
    t_cur = t_start[idx]
    x_cur = o + t_cur[:, None] * d
    mu_cur = mean.value(x_cur)
    s_cur, determined = _initial_state(model, sigma, rate[idx], None if start is None else start.subset(idx),
                                       t_cur, streams, idx)
    f_cur = mu_cur + sigma * s_cur[0]
    ray_floor, ray_tol, unbounded = floors_over(floor[idx], tol[idx], t_min[idx], t_max[idx])
    gp_rate = ceta * sqrt_m[idx]
    w = RayArrays(index=idx, o=o, d=d, t_max=t_max[idx], lam=rate[idx], floor=ray_floor, tol=ray_tol,
                  band=band[idx], local_rate=lip + gp_rate, t_cur=t_cur, f_cur=f_cur, mu_cur=mu_cur,
                  count=np.ones(idx.size, dtype=np.int64), refining=np.zeros(idx.size, dtype=bool),
                  alive=np.ones(idx.size, dtype=bool), span=np.zeros(idx.size),
                  **bracket.new_brackets(t_cur, f_cur))
    local = start_slopes(mean, w, x_cur, gp_rate)
    hits = []
    # The states (p, R) have the rays on their last axis, so they are kept beside ``w``.
    s_lo, s_hi = s_cur.copy(), s_cur.copy()
    if keep_values:
        w.ring_t = np.zeros((idx.size, MAX_POINTS))
        w.ring_y = np.zeros((idx.size, MAX_POINTS))
        w.ring_t[:, 0], w.ring_y[:, 0] = t_cur, f_cur - mu_cur
    behind = crossed_before_start(t_before[idx], t_cur, f_cur, mu_before[idx])
    if start is not None:
        behind &= start.subset(idx).k == 0
    if np.any(behind):
        # Stationary Gaussian processes are reversible: run backwards, the
        # state (g, g', g'') steps with the forward law and its odd
        # derivatives negated. Only the rays that need it are drawn.
        rows = np.flatnonzero(behind)
        t_back = t_cur.copy()
        t_back[rows] = t_before[idx[rows]]
        flip = np.array([1.0, -1.0, 1.0])[:p, None]
        s_back, c = markov.forward_draw(model, flip * s_cur[:, rows], w.lam[rows] * (t_cur[rows] - t_back[rows]),
                                        streams.normal(idx[rows], 0, BACKWARD, p))
        s_back *= flip
        determined += int(np.count_nonzero(c))
        mu_back = mu_cur.copy()
        mu_back[rows] = mean.value(o[rows] + t_back[rows, None] * d[rows])
        f_back = f_cur.copy()
        f_back[rows] = mu_back[rows] + sigma * s_back[0]
        w.count += behind
        w.refining = behind & (np.signbit(f_back) == np.signbit(mu_before[idx]))
        bracket.open_behind(w, w.refining, t_back, f_back)
        w.span[w.refining] = (w.lam * (t_cur - t_back))[w.refining]
        back_lo = w.refining[rows]
        s_lo[:, rows[back_lo]] = s_back[:, back_lo]
        if keep_values:
            w.ring_t[:, 1] = np.where(behind, t_back, 0.0)
            w.ring_y[:, 1] = np.where(behind, f_back - mu_back, 0.0)

    while w.index.size:
        if should_stop is not None and should_stop():
            raise Stopped("march stopped on request")
        step = march_step(w, bounds.step_length(w.f_cur, w.mu_cur, w.band, lip, w.local_rate), local, unbounded)
        # Steps rounded down to the table's grid; the last one, to t_max, is not.
        t_march = w.t_cur + step
        grid = table.below(w.lam * step)
        grid[t_march >= w.t_max] = -1
        on_grid = grid >= 0
        x_grid = np.take(table.x, grid)
        t_next = np.minimum(np.where(on_grid, w.t_cur + x_grid / w.lam, t_march), w.t_max)
        width = w.hi_t - w.lo_t
        br = np.flatnonzero(w.refining)
        if br.size:
            # Probes split each bracket into two legs on the table's grid (``StepTable.split``).
            x1, k1, x2, k2 = table.split(w.span[br], bracket.probe_fractions(w, br))
            t_next[br] = w.lo_t[br] + x1 / w.lam[br]
        x_next = w.o + t_next[:, None] * w.d
        mu_next = mean.value(x_next)
        # While most rows march, every row steps forward (rows that refine or
        # are done only waste arithmetic, which is cheaper than gathering the
        # others; they take the table's first step); once most
        # refine, only the marching rows are gathered and stepped. Refining
        # rows are then redrawn as bridges.
        marching = w.alive & ~w.refining
        stepping = np.flatnonzero(marching)
        if FEW_MARCHING * stepping.size >= w.index.size:
            x_step = w.lam * (t_next - w.t_cur)
            s_next, c = markov.table_draw(model, table, s_cur, np.where(marching, grid, 0), x_step,
                                          streams.normal(w.index, w.count, VALUES, p))
            determined += int(np.count_nonzero(c & marching))
        else:
            s_next = s_cur.copy()
            if stepping.size:
                s_next[:, stepping], c = markov.table_draw(
                    model, table, s_cur[:, stepping], grid[stepping],
                    w.lam[stepping] * (t_next[stepping] - w.t_cur[stepping]),
                    streams.normal(w.index[stepping], w.count[stepping], VALUES, p))
                determined += int(np.count_nonzero(c))
        if br.size:
            s_next[:, br], c = markov.table_bridge_draw(model, table, s_lo[:, br], s_hi[:, br], k1, x1, k2, x2,
                                                        streams.normal(w.index[br], w.count[br], BRIDGES, p))
            determined += int(np.count_nonzero(c))
        f_next = mu_next + sigma * s_next[0]
        if keep_values:
            col = w.count % MAX_POINTS
            rows = np.flatnonzero(w.alive)
            w.ring_t[rows, col[rows]] = t_next[rows]
            w.ring_y[rows, col[rows]] = f_next[rows] - mu_next[rows]
        w.count += w.alive

        crossed = w.alive & ~w.refining & (np.signbit(f_next) != np.signbit(w.f_cur))
        probed = w.alive & w.refining
        converged = bracket.converged(w, probed, f_next, width, w.tol)
        opened = np.flatnonzero(crossed)
        # A bracket's span in ``x``: the step that opened it, then the leg it keeps.
        w.span[opened] = np.where(grid[opened] >= 0, x_grid[opened],
                                  w.lam[opened] * (t_next[opened] - w.t_cur[opened]))
        move_lo, move_hi, lower = bracket.update(w, opened, br, w.t_cur, w.f_cur, t_next, f_next)
        if br.size:
            w.span[br] = np.where(lower, x2, x1)
        s_lo[:, opened], s_hi[:, opened] = s_cur[:, opened], s_next[:, opened]
        s_lo[:, move_lo], s_hi[:, move_hi] = s_next[:, move_lo], s_next[:, move_hi]
        w.refining |= crossed

        advanced = w.alive & ~w.refining
        s_cur = np.where(advanced, s_next, s_cur)
        hit, capped, done = settle(w, advanced, t_next, f_next, mu_next, converged, max_samples,
                                  mean if unbounded else None)
        if local:
            track_slopes(mean, w, x_next, advanced)
        if np.any(done):
            rows = np.flatnonzero(done)
            hit_rows = np.flatnonzero(hit)
            if hit_rows.size:
                g = w.index[hit_rows]
                out.t[g], out.slope[g], low = bracket.nearer_ends(w, hit_rows)
                if on_hit is not None:
                    s_end = np.where(low, s_lo[:, hit_rows], s_hi[:, hit_rows])
                    hit = {"index": g, "along": sigma * w.lam[hit_rows] * s_end[1]}
                    if keep_values:
                        ring_t = w.ring_t[hit_rows]
                        kept = np.minimum(w.count[hit_rows], MAX_POINTS)
                        # The hit's own value: memory records the hit as f = 0 there instead.
                        own = (ring_t == out.t[g][:, None]) & (np.arange(MAX_POINTS)[None, :] < kept[:, None])
                        hit.update(t=ring_t, y=w.ring_y[hit_rows], kept=kept, own=own)
                    hits.append(hit)
            retire(out, w, rows, capped, done)
        if not compaction_due(w):
            continue
        keep = np.flatnonzero(w.alive)
        s_cur, s_lo, s_hi = (np.take(s, keep, axis=1) for s in (s_cur, s_lo, s_hi))
        w.take(keep)
    if hits:
        # One call for the batch's hits: memory recorders store them together.
        hit = {key: np.concatenate([h[key] for h in hits]) for key in hits[0]}
        slots, kept = None, None
        if keep_values:
            slots, kept = {"t": hit["t"], "y": hit["y"], "skip": hit["own"]}, hit["kept"]
        on_hit(hit["index"], hit["along"], slots, kept)
    out.determined = determined
    return out
