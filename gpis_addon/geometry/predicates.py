"""Exact 2D orientation predicate with a symbolic perturbation.

``orient_sign(a, b, p)`` is the sign of ``cross(b - a, p - a)`` in xy. The
floating-point determinant ``det = l - r`` (``l = (b_x - a_x)(p_y - a_y)``,
``r = (b_y - a_y)(p_x - a_x)``) is trusted where
``|det| > (3 + 16 eps) eps |l| + |r|`` (Shewchuk's certified bound for this
expression, ``eps`` the unit round-off); elsewhere the determinant is
evaluated in exact rational arithmetic. An exact zero is resolved by moving
``p`` to ``p + (e, e^2)`` with ``e -> 0+``: the determinant becomes
``det + e (a_y - b_y) + e^2 (b_x - a_x)``, so its sign is ``sign(a_y - b_y)``,
then ``sign(b_x - a_x)``; it stays 0 only when ``a`` and ``b`` coincide in xy.
Applied to every edge of a triangle this decides consistently whether a
vertical line crosses it, also through a vertex or along an edge.
"""

from fractions import Fraction

import numpy as np

# Shewchuk's certified error bound for the 2D orientation determinant.
CCW_ERRBOUND = (3.0 + 16.0 * np.finfo(float).eps / 2) * np.finfo(float).eps / 2


def orient_sign(ax, ay, bx, by, px, py):
    """Exact sign of ``cross(b - a, p - a)`` with ``p`` moved to ``p + (e, e^2)``.

    Floating point where Shewchuk's bound certifies the sign, exact rational
    arithmetic elsewhere; the perturbation resolves exact zeros to
    ``sign(a_y - b_y)``, then ``sign(b_x - a_x)``; it stays 0 only when
    ``a`` and ``b`` coincide in xy.
    """
    left = (bx - ax) * (py - ay)
    right = (by - ay) * (px - ax)
    det = left - right
    s = np.sign(det)
    unsure = np.flatnonzero(np.abs(det) <= CCW_ERRBOUND * (np.abs(left) + np.abs(right)))
    if unsure.size:
        s[unsure] = [
            _exact_orient(*args)
            for args in zip(ax[unsure], ay[unsure], bx[unsure], by[unsure], px[unsure], py[unsure])
        ]
        zero = unsure[s[unsure] == 0]
        s[zero] = np.sign(ay[zero] - by[zero])
        still = zero[s[zero] == 0]
        s[still] = np.sign(bx[still] - ax[still])
    return s


def _exact_orient(ax, ay, bx, by, px, py):
    ax, ay, bx, by, px, py = map(Fraction, (ax, ay, bx, by, px, py))
    det = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    return (det > 0) - (det < 0)

