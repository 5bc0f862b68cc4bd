"""Rays that cannot reach a GPIS's band draw no GP sample.

The band is ``|mu| <= Q_eta sigma``: outside it ``f`` keeps the sign of
``mu`` on a whole step with probability >= 1 - eta (the long-range bound of
eq. (1)). Each ray is clipped to the mean's band box (outside that box
``|mu|`` exceeds the band and ``f`` stays positive), or for an unbounded
band to the mean's ``band_interval`` (a plane's band and the inside below
it), and culled when the box is missed or when the mean's exact range on
the clipped segment stays out of the band.
"""

import numpy as np


def ray_box_interval(origins, directions, lo, hi):
    """Entry and exit distances of rays through the box ``[lo, hi]`` (slab method).

    Axis by axis on the coordinate columns: numpy broadcasts over a short
    last axis slowly. A ray parallel to a slab is inside it everywhere or
    nowhere. ``lo`` and ``hi`` are (3,), or (R, 3) for a box per ray."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    enter = leave = None
    for i in range(3):
        o, d, lo_i, hi_i = origins[:, i], directions[:, i], lo[..., i], hi[..., i]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            a = (lo_i - o) * inv
            b = (hi_i - o) * inv
        near, far = np.minimum(a, b), np.maximum(a, b)
        parallel = d == 0.0
        if parallel.any():
            inside = ((o >= lo_i) & (o <= hi_i))[parallel]
            near[parallel] = np.where(inside, -np.inf, np.inf)
            far[parallel] = np.where(inside, np.inf, -np.inf)
        enter = near if enter is None else np.maximum(enter, near, out=enter)
        leave = far if leave is None else np.minimum(leave, far, out=leave)
    return enter, leave


def band_limits(mean, origins, directions, band):
    """``(enter, leave)`` per ray, outside which it cannot meet the band ``|mu| <= band``:
    the mean's band box, or its ``band_interval`` where the band is unbounded;
    None when the mean gives neither. An infinite band (paths without a
    derivative: no long-range bound) limits nothing."""
    width = float(np.max(band))
    if not np.isfinite(width):
        return None
    box = mean.band_box(width)
    if box is not None:
        return ray_box_interval(origins, directions, box[0], box[1])
    return mean.band_interval(origins, directions, band)


def clip_to_band(mean, origins, directions, t_min, t_max, band):
    """``(t0, t1, culled)``: the part of each ray that can meet the band ``|mu| <= band``."""
    t0, t1 = t_min.copy(), t_max.copy()
    limits = band_limits(mean, origins, directions, band)
    if limits is not None:
        t0 = np.maximum(t0, limits[0])
        t1 = np.minimum(t1, limits[1])
    culled = ~(t0 < t1)
    live = np.flatnonzero(~culled)
    if live.size:
        rng = mean.segment_range(np.take(origins, live, axis=0), np.take(directions, live, axis=0),
                                 t0[live], t1[live])
        if rng is not None:
            lo, hi = rng
            culled[live[(lo > band[live]) | (hi < -band[live])]] = True
    return t0, t1, culled
