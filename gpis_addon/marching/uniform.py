"""Uniform-grid baseline of the earlier GPIS renderers (method note section 2).

Per ray, the part of ``[t_min, t_max]`` inside the box that holds the band
``|mu| <= Q_eta sigma``, started one grid spacing early (so that the first
point lies outside the box, where f has the mean's sign, whatever the
offset), is cut into segments (one by default, or of length
``segment_length``). Each segment gets ``N`` points ``t_k = s + (k + u) h``
(``h`` = segment length / N, one offset ``u ~ U(0, 1)`` per ray), drawn
jointly from ``N(mu, K)`` with a dense Cholesky factor (O(N^3)), conditioned
on the last value of the previous segment. The hit is the first sign change,
refined by one secant step. Culling and clipping use the same band as
``adaptive`` (``gpis_addon.geometry.culling``), so both marchers see the same rays.

With ``band_clip=False`` it is the marcher of the published renderer (Seyb
et al. 2024): no culling and no clipping, segments of ``segment_length``
from ``t_min`` along the whole ray up to ``t_max``.

The dense factor is taken of ``K + nugget sigma^2 I`` (``nugget = 1e-10``): a
nugget that adds independent noise of standard deviation ``1e-5 sigma`` to
each value, without which fine grids are numerically singular. Should the
factorisation still fail, the batch falls back to a symmetric eigen-
decomposition with negative eigenvalues clipped to zero.
"""

import numpy as np

from ..gp import bounds
from ..geometry.culling import clip_to_band
from ..gp.sampler import OnlineSampler
from .adaptive import BatchResult
from ..validation import ArgumentError
from ..workers import Stopped

# Lengthscales between the points of a one-segment grid beyond which a kernel
# without a band is refused: the grid would step over most crossings.
MAX_UNBANDED_SPACING = 1.0


def joint_factor(cov, nugget, variance):
    """Lower factor ``F`` with ``F F^T = cov + nugget variance I`` (batched)."""
    n = cov.shape[-1]
    jittered = cov + (nugget * variance) * np.eye(n)
    try:
        return np.linalg.cholesky(jittered)
    except np.linalg.LinAlgError:
        vals, vecs = np.linalg.eigh(jittered)
        return vecs * np.sqrt(np.maximum(vals, 0.0))[..., None, :]


def march_uniform(field, origins, directions, t_min, t_max, n_steps, eta, rng,
                  segment_length=None, on_hit=None, memory=None, nugget=1e-10, band_clip=True,
                  max_samples=None, should_stop=None):
    """March one batch of rays on uniform grids. Returns a ``BatchResult``.

    ``should_stop()`` is asked before every segment's joint draw (the
    longest piece of work: at ``N = 1000`` a batch's factorization takes
    about a second); True raises ``gpis_addon.workers.Stopped``.

    A ``segment_length`` that would cut a ray into more than ``max_samples``
    GP samples (segments times ``n_steps``; None for no limit) is refused
    with ``ArgumentError`` before any is drawn.

    ``on_hit(indices, slots, chol, w, n, t_hit)`` receives the conditioning
    state of the segment each hit was found in. With ``memory`` (a
    ``RayMemory``) the first segment is conditioned on the observations: it
    is drawn point by point with the online sampler, which has the law of
    the joint conditional draw.
    """
    kernel, mean = field.kernel, field.mean
    n_rays = origins.shape[0]
    sigma = kernel.sigma
    sqrt_m = np.sqrt(kernel.derivative_bound(directions))
    if np.isfinite(kernel.curvature):
        band = bounds.q_eta(eta, bounds.C1 * sqrt_m / mean.lipschitz) * sigma
    else:
        # Non-differentiable paths have no long-range bound: no culling.
        band = np.full(n_rays, np.inf)
    if band_clip:
        t0, t1, culled = clip_to_band(mean, origins, directions, t_min, t_max, band)
        # The grid starts one spacing before the band's box (not before t_min):
        # its first point, at a random offset, then lies outside the box, where f
        # has the mean's sign, and a surface just inside the box is not skipped.
        ahead = (t1 - t0) / (n_steps - 1) if segment_length is None else float(segment_length) / n_steps
        t0 = np.where(culled, t0, np.maximum(np.broadcast_to(t_min, n_rays), t0 - ahead))
    else:
        if segment_length is None:
            raise ArgumentError("segment_length must be given when band_clip is False")
        t0, t1 = np.broadcast_to(t_min, n_rays), np.broadcast_to(t_max, n_rays)
        culled = np.zeros(n_rays, dtype=bool)
    if np.any(~culled & ~np.isfinite(t1)):
        raise ArgumentError("t_max must be finite for method='uniform' when the mean's band is unbounded")

    out = BatchResult(n_rays)
    out.culled = culled
    live = np.flatnonzero(~culled)
    if live.size == 0:
        return out
    span = t1[live] - t0[live]
    a = kernel.direction_scale(directions[live])
    sqrt_a = np.sqrt(a)
    if segment_length is None and not np.all(np.isfinite(band[live])):
        # No band: one segment spans the ray's whole interval (a camera's clip range).
        spacing = float(np.max(span / n_steps * sqrt_a))
        if spacing > MAX_UNBANDED_SPACING:
            raise ArgumentError(
                f"kernel {kernel.name} has no band (its paths have no derivative bound), so one "
                f"segment of {n_steps} points spans the whole ray: {spacing:.3g} lengthscales "
                "between points, which steps over its crossings; give segment_length (a few "
                "lengthscales) or a shorter t_max")
    seg_len = span if segment_length is None else np.minimum(span, float(segment_length))
    n_segments = np.ceil(span / seg_len - 1e-12).astype(np.int64)
    if max_samples is not None and n_segments.max() * n_steps > max_samples:
        most = int(n_segments.max())
        if segment_length is None:
            raise ArgumentError(f"n_steps {n_steps} is above max_samples = {int(max_samples)}")
        raise ArgumentError(
            f"segment_length {segment_length!r} cuts a ray into {most} segments of {n_steps} "
            f"points ({most * n_steps} GP samples, above max_samples = {int(max_samples)}): "
            "lengthen the segments or use fewer points")
    offset = rng.uniform(size=live.size)

    prev_t = np.zeros(live.size)
    prev_res = np.zeros(live.size)
    has_prev = False
    pending = np.ones(live.size, dtype=bool)
    for seg in range(int(n_segments.max())):
        rows = np.flatnonzero(pending & (seg < n_segments))
        if rows.size == 0:
            break
        if should_stop is not None and should_stop():
            raise Stopped("march stopped on request")
        g = live[rows]
        h = seg_len[rows] / n_steps
        start = t0[g] + seg * seg_len[rows]
        ts = start[:, None] + (np.arange(n_steps)[None, :] + offset[rows, None]) * h[:, None]
        ts = np.minimum(ts, t1[g][:, None])
        if has_prev:
            ts = np.concatenate([prev_t[rows, None], ts], axis=1)
        x = origins[g, None, :] + ts[..., None] * directions[g, None, :]
        mu = mean.value(x.reshape(-1, 3)).reshape(ts.shape)
        z = rng.standard_normal(ts.shape)
        if memory is not None and seg == 0:
            sampler = OnlineSampler(kernel, directions[g], max_points=n_steps + memory.size + 1,
                                    nugget=nugget, memory=True)
            sampler.observe(origins[g], memory.subset(g))
            f = np.stack([sampler.draw(ts[:, k], mu[:, k], z[:, k]) for k in range(n_steps)], axis=1)
            out.determined += sampler.determined

            def state(hit_rows):
                return sampler.state(hit_rows, sampler.capacity)
        else:
            lag = np.abs(ts[:, :, None] - ts[:, None, :]) * sqrt_a[rows, None, None]
            factor = joint_factor(kernel.variance * kernel.phi(lag), nugget, kernel.variance)
            if has_prev:
                z[:, 0] = prev_res[rows] / factor[:, 0, 0]
            f = mu + np.einsum("rij,rj->ri", factor, z)

            def state(hit_rows):
                slots = {"t": ts[hit_rows], "y": (f - mu)[hit_rows]}
                return (slots, factor[hit_rows], z[hit_rows],
                        np.full(hit_rows.size, ts.shape[1]))
        out.n_samples[g] += n_steps

        sign = np.signbit(f)
        change = sign[:, 1:] != sign[:, :-1]
        any_change = change.any(axis=1)
        k = np.argmax(change, axis=1)
        hit_rows = np.flatnonzero(any_change)
        if hit_rows.size:
            kk = k[hit_rows]
            ta, tb = ts[hit_rows, kk], ts[hit_rows, kk + 1]
            fa, fb = f[hit_rows, kk], f[hit_rows, kk + 1]
            t_hit = ta + fa / (fa - fb) * (tb - ta)
            gg = g[hit_rows]
            out.t[gg] = t_hit
            out.slope[gg] = (fb - fa) / (tb - ta)
            if on_hit is not None:
                on_hit(gg, *state(hit_rows), t_hit)
        pending[rows[any_change]] = False
        prev_t[rows] = ts[:, -1]
        prev_res[rows] = f[:, -1] - mu[:, -1]
        has_prev = True
    return out
