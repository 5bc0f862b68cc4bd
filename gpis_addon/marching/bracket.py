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
``RayArrays`` working set.
"""

import numpy as np


def new_brackets(t, f):
    """Arrays of empty brackets at ``t`` with values ``f``, by name."""
    return dict(lo_t=t.copy(), lo_f=f.copy(), hi_t=t.copy(), hi_f=f.copy(), lo_g=f.copy(),
                hi_g=f.copy(), last_side=np.zeros(t.shape, dtype=np.int8))


def probe_points(b):
    """Where each bracket is probed next, and its width ``hi_t - lo_t``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        width = b.hi_t - b.lo_t
        return b.lo_t + np.clip(b.lo_g / (b.lo_g - b.hi_g), 0.01, 0.99) * width, width


def converged(b, probed, f_next, width, tol):
    """Probes whose ``|f|`` is below ``|slope| * tol``: the root is within about ``tol``."""
    return probed & (np.abs(f_next) * width <= np.abs(b.hi_f - b.lo_f) * tol)


def update(b, crossed, probed, t_cur, f_cur, t_next, f_next):
    """Open the bracket ``[t_cur, t_next]`` on ``crossed`` rows and move one end of the
    ``probed`` rows to their probe. Returns ``(move_lo, move_hi)``: the probed rows
    whose low or high end moved."""
    move_lo = probed & (np.signbit(f_next) == np.signbit(b.lo_f))
    move_hi = probed & ~move_lo
    new_hi = crossed | move_hi
    b.hi_g = np.where(new_hi, f_next, np.where(move_lo & (b.last_side == 1), 0.5 * b.hi_g, b.hi_g))
    b.lo_g = np.where(crossed, f_cur, np.where(move_lo, f_next,
                                               np.where(move_hi & (b.last_side == -1), 0.5 * b.lo_g, b.lo_g)))
    b.lo_t = np.where(crossed, t_cur, np.where(move_lo, t_next, b.lo_t))
    b.lo_f = np.where(crossed, f_cur, np.where(move_lo, f_next, b.lo_f))
    b.hi_t = np.where(new_hi, t_next, b.hi_t)
    b.hi_f = np.where(new_hi, f_next, b.hi_f)
    b.last_side = np.where(move_lo, 1, np.where(move_hi, -1, np.where(crossed, 0, b.last_side)))
    return move_lo, move_hi


def open_behind(b, rows, t_before, f_before):
    """Brackets ``[t_before, hi_t]`` on ``rows`` (a mask) whose high end is the ray's first value."""
    b.lo_t = np.where(rows, t_before, b.lo_t)
    b.lo_f = np.where(rows, f_before, b.lo_f)
    b.lo_g = np.where(rows, f_before, b.lo_g)


def hits(b, rows):
    """The crossing inside the final brackets of ``rows`` (linear interpolation) and
    the slope there: ``(t, slope, fraction of the bracket below t)``."""
    lo_t, lo_f, hi_t, hi_f = b.lo_t[rows], b.lo_f[rows], b.hi_t[rows], b.hi_f[rows]
    frac = lo_f / (lo_f - hi_f)
    span = hi_t - lo_t
    return lo_t + frac * span, (hi_f - lo_f) / span, frac
