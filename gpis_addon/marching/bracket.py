"""Sign-change brackets refined by the Illinois rule (step 3 of the adaptive march).

A ray that crosses zero between ``t_cur`` and ``t_next`` holds the bracket
``[lo_t, hi_t]`` with ``f(lo_t) = lo_f`` and ``f(hi_t) = hi_f`` of opposite
signs. Each probe is drawn at the regula-falsi point of the weights ``lo_g``,
``hi_g`` (the end values, except that an end which stays twice in a row has
its weight halved: the Illinois rule, which keeps the convergence
superlinear), kept 1% away from the ends. The probe replaces the end of its
own sign. These functions work on any object holding the arrays ``lo_t``,
``lo_f``, ``hi_t``, ``hi_f``, ``lo_g``, ``hi_g`` and ``last_side`` (``+1`` when
the low end moved last, ``-1`` the high end, 0 for a new bracket), such as a
``RayArrays`` working set; ``update`` and ``open_behind`` write into them.
"""

import numpy as np


def new_brackets(t, f):
    """Arrays of empty brackets at ``t`` with values ``f``, by name."""
    return dict(lo_t=t.copy(), lo_f=f.copy(), hi_t=t.copy(), hi_f=f.copy(), lo_g=f.copy(),
                hi_g=f.copy(), last_side=np.zeros(t.shape, dtype=np.int8))


def probe_fractions(b, rows):
    """Where the brackets of ``rows`` are probed next, as a fraction of each bracket from its low end."""
    lo_g = np.take(b.lo_g, rows)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.clip(lo_g / (lo_g - np.take(b.hi_g, rows)), 0.01, 0.99)


def probe_points(b):
    """Where each bracket is probed next, and its width ``hi_t - lo_t``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        width = b.hi_t - b.lo_t
        return b.lo_t + np.clip(b.lo_g / (b.lo_g - b.hi_g), 0.01, 0.99) * width, width


def converged(b, probed, f_next, width, tol):
    """Probes whose ``|f|`` is below ``|slope| * tol``: the root is within about ``tol``."""
    return probed & (np.abs(f_next) * width <= np.abs(b.hi_f - b.lo_f) * tol)


def update(b, crossed, probed, t_cur, f_cur, t_next, f_next):
    """Open the bracket ``[t_cur, t_next]`` on the ``crossed`` rows and move one end
    of the ``probed`` rows to their probe (both index arrays, disjoint), in
    place. Returns ``(move_lo, move_hi, lower)``: the probed rows whose low or
    high end moved, and which of the probed rows moved their low end."""
    f_probe = np.take(f_next, probed)
    lower = np.signbit(f_probe) == np.signbit(np.take(b.lo_f, probed))
    move_lo, move_hi = probed[lower], probed[~lower]
    # Illinois: the end that stays for the second time in a row has its weight halved.
    b.hi_g[move_lo[b.last_side[move_lo] == 1]] *= 0.5
    b.lo_g[move_hi[b.last_side[move_hi] == -1]] *= 0.5
    t_lo, f_lo = np.take(t_next, move_lo), f_probe[lower]
    b.lo_t[move_lo], b.lo_f[move_lo], b.lo_g[move_lo] = t_lo, f_lo, f_lo
    t_hi, f_hi = np.take(t_next, move_hi), f_probe[~lower]
    b.hi_t[move_hi], b.hi_f[move_hi], b.hi_g[move_hi] = t_hi, f_hi, f_hi
    b.last_side[move_lo], b.last_side[move_hi] = 1, -1
    f_before, f_after = np.take(f_cur, crossed), np.take(f_next, crossed)
    b.lo_t[crossed], b.lo_f[crossed], b.lo_g[crossed] = np.take(t_cur, crossed), f_before, f_before
    b.hi_t[crossed], b.hi_f[crossed], b.hi_g[crossed] = np.take(t_next, crossed), f_after, f_after
    b.last_side[crossed] = 0
    return move_lo, move_hi, lower


def open_behind(b, rows, t_before, f_before):
    """Brackets ``[t_before, hi_t]`` on ``rows`` (a mask) whose high end is the ray's first value."""
    b.lo_t[rows], b.lo_f[rows], b.lo_g[rows] = t_before[rows], f_before[rows], f_before[rows]


def hits(b, rows):
    """The crossing inside the final brackets of ``rows`` (linear interpolation) and
    the slope there: ``(t, slope)``."""
    lo_t, lo_f, hi_t, hi_f = b.lo_t[rows], b.lo_f[rows], b.hi_t[rows], b.hi_f[rows]
    span = hi_t - lo_t
    return lo_t + lo_f / (lo_f - hi_f) * span, (hi_f - lo_f) / span


def nearer_ends(b, rows):
    """The end of the final brackets of ``rows`` with the smaller ``|f|`` (by the
    secant, the nearer one to the crossing) and the bracket's slope: ``(t,
    slope, low)``, ``low`` where it is the low end."""
    lo_t, lo_f, hi_t, hi_f = b.lo_t[rows], b.lo_f[rows], b.hi_t[rows], b.hi_f[rows]
    low = np.abs(lo_f) <= np.abs(hi_f)
    return np.where(low, lo_t, hi_t), (hi_f - lo_f) / (hi_t - lo_t), low
