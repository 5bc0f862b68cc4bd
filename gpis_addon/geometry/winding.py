"""Generalized winding number of a triangle soup without an O(T) sum per point.

The generalized winding number is ``w(x) = (1 / 4 pi) sum_t Omega_t(x)``
(``Omega_t`` the signed solid angle of triangle ``t`` seen from ``x``); ``x``
is inside where ``w(x) > 1/2``. It is integer off the surface of a closed
mesh (also when it self-intersects) and degrades gracefully on open meshes.

Hang a vertical curtain below every boundary edge ``a -> b`` of the mesh (the
strip ``{b, a, a - t z, b - t z : t >= 0}``): mesh plus curtains is a closed
surface (closed at ``z = -inf``, where its cap subtends no solid angle), so
its winding number is the signed count of its crossings by the upward ray
from ``x``, which never meets a vertical curtain. Hence

    w(x) = sum_{triangles crossed above x} sign(n_z)
           - (1 / 4 pi) sum_{boundary edges a->b} Omega(b - x, a - x, -z),

the second sum being the solid angles of the curtains (spherical triangles
with the vertex ``-z`` at infinity). Boundary edges are counted with their net
multiplicity, so the identity holds for any triangle soup. Whether the
vertical line through ``x`` crosses a triangle is decided with exact
orientation predicates (floating point with a certified error bound, exact
rational arithmetic when uncertain) and a symbolic perturbation of the line
to ``(x + e, y + e^2)``, so lines through vertices or edges are counted
consistently; the curtain solid angles use the same predicate for the side
of their plane. The result is exact up to the rounding of the crossing
heights and solid angles; it agrees with the direct sum to ~1e-12.

``WindingNumber`` is a part of ``MeshSDF``: it needs ``vertices``,
``triangles``, ``lo``/``hi`` (the mesh's bounding box) and ``_corners``
(``TriangleDistance``).
"""

import numpy as np

from .. import validation
from .mesh_checks import directed_edges
from .predicates import CCW_ERRBOUND, orient_sign
from ..workers import report
from .triangle_distance import CHUNK

# Fraction of a mesh SDF build done when the grid's curtain term starts.
_FAR_DONE = 0.95
# Point-edge pairs per chunk of the curtain term.
CURTAIN_PAIRS = 1 << 15


def _curtain_solid_angles(a, b, x):
    """Solid angle of the curtain below edge ``a -> b`` seen from ``x``.

    The curtain is the spherical triangle ``(b - x, a - x, -z)``; by van
    Oosterom and Strackee, ``tan(Omega / 2) = det / den`` with
    ``det = cross2(a - x, b - x)`` (the orientation of ``a, b, x`` in xy) and
    ``den = |A||B| + A.B - B_z |A| - A_z |B|``. Shapes: a, b (3, E), x (3, P);
    returns (P, E).
    """
    ax, ay, az = (a[k][None, :] - x[k][:, None] for k in range(3))
    bx, by, bz = (b[k][None, :] - x[k][:, None] for k in range(3))
    na = np.sqrt(ax * ax + ay * ay + az * az)
    nb = np.sqrt(bx * bx + by * by + bz * bz)
    det = ax * by - ay * bx
    den = na * nb + ax * bx + ay * by + az * bz - bz * na - az * nb
    # Where den < 0 the angle is near +-2 pi and the sign of det decides it.
    doubt = np.flatnonzero((den < 0) & (np.abs(det) <= 8 * CCW_ERRBOUND * na * nb))
    if doubt.size:
        p_i, e_i = np.unravel_index(doubt, det.shape)
        s = orient_sign(a[0, e_i], a[1, e_i], b[0, e_i], b[1, e_i], x[0, p_i], x[1, p_i])
        det.flat[doubt] = s * np.maximum(np.abs(det.flat[doubt]), 1e-300)
    return 2.0 * np.arctan2(det, den)


def expand_ranges(starts, counts):
    """Concatenation of ``arange(s, s + c)`` for each pair, and its owner."""
    counts = np.asarray(counts, dtype=np.int64)
    owner = np.repeat(np.arange(len(counts)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, np.repeat(starts, counts) + offsets


class WindingNumber:
    """Winding number at arbitrary points (module docstring)."""

    def _prepare_boundary(self):
        """Boundary 1-chain: net multiplicity of each undirected edge."""
        edges = directed_edges(self.triangles)
        forward = edges[:, 0] < edges[:, 1]
        lo_hi = np.where(forward[:, None], edges, edges[:, ::-1])
        key = lo_hi[:, 0] * len(self.vertices) + lo_hi[:, 1]
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        mult = np.bincount(inverse, weights=np.where(forward, 1.0, -1.0))
        keep = mult != 0
        pairs = lo_hi[first[keep]]
        self._boundary_mult = mult[keep]
        self._boundary_a = self.vertices[pairs[:, 0]].T.copy()
        self._boundary_b = self.vertices[pairs[:, 1]].T.copy()

    def winding_number(self, x):
        """Generalized winding number at each point (P, 3) (module docstring)."""
        x = validation.points3("x", x)
        hits = self._vertical_crossings(x[:, 0], x[:, 1], cell=None)
        line, z, s = hits
        up = z > x[line, 2]
        count = np.bincount(line[up], weights=s[up], minlength=len(x))
        return count - self._curtain_winding(x)

    def _curtain_winding(self, x, progress=None):
        """``(1 / 4 pi) sum_e m_e Omega_e(x)`` over the boundary edges;
        ``progress(fraction) -> False`` (checked per chunk) raises ``Stopped``."""
        out = np.zeros(len(x))
        n_e = self._boundary_mult.size
        if n_e == 0:
            return out
        step = max(1, CURTAIN_PAIRS // n_e)
        for s in range(0, len(x), step):
            report(progress, _FAR_DONE + (1.0 - _FAR_DONE) * s / len(x))
            omega = _curtain_solid_angles(self._boundary_a, self._boundary_b, x[s:s + step].T)
            out[s:s + step] = omega @ self._boundary_mult / (4 * np.pi)
        return out

    def _vertical_crossings(self, px, py, cell):
        """All crossings of the vertical lines ``(px, py)`` with the triangles.

        Returns ``(line, z, sign)``: line index, crossing height, and
        ``sign(n_z)`` of the crossed triangle. Lines are bucketed in square
        cells of side ``cell`` (default: the median triangle footprint);
        each triangle tests the lines of the cells under its xy bounding box.
        """
        p = self._corners
        tmin, tmax = p.min(axis=1), p.max(axis=1)
        none = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)
        over = np.flatnonzero((px >= self.lo[0]) & (px <= self.hi[0]) & (py >= self.lo[1]) & (py <= self.hi[1]))
        if over.size == 0:
            return none
        px, py = px[over], py[over]
        if cell is None:
            cell = float(np.median((tmax - tmin)[:, :2].max(1)))
            cell = max(cell, 1e-12 * float((self.hi - self.lo).max()))
        x0, y0 = px.min(), py.min()
        ncx = int(np.floor((px.max() - x0) / cell)) + 1
        ncy = int(np.floor((py.max() - y0) / cell)) + 1
        line_cell = (np.floor((px - x0) / cell).astype(np.int64) * ncy
                     + np.floor((py - y0) / cell).astype(np.int64))
        order = np.argsort(line_cell, kind="stable")
        per_cell = np.bincount(line_cell, minlength=ncx * ncy)
        cell_start = np.cumsum(per_cell) - per_cell
        ix0 = np.clip(np.floor((tmin[:, 0] - x0) / cell), 0, ncx).astype(np.int64)
        ix1 = np.clip(np.floor((tmax[:, 0] - x0) / cell), -1, ncx - 1).astype(np.int64)
        iy0 = np.clip(np.floor((tmin[:, 1] - y0) / cell), 0, ncy).astype(np.int64)
        iy1 = np.clip(np.floor((tmax[:, 1] - y0) / cell), -1, ncy - 1).astype(np.int64)
        nx, ny = np.maximum(ix1 - ix0 + 1, 0), np.maximum(iy1 - iy0 + 1, 0)
        tri, local = expand_ranges(np.zeros(len(nx), dtype=np.int64), nx * ny)
        cells = (ix0[tri] + local // ny[tri]) * ncy + iy0[tri] + local % ny[tri]
        owner, slot = expand_ranges(cell_start[cells], per_cell[cells])
        tri, line = tri[owner], order[slot]
        inside_box = ((px[line] >= tmin[tri, 0]) & (px[line] <= tmax[tri, 0])
                      & (py[line] >= tmin[tri, 1]) & (py[line] <= tmax[tri, 1]))
        tri, line = tri[inside_box], line[inside_box]
        lines, zs, signs = [], [], []
        for s in range(0, len(tri), 4 * CHUNK):
            t, ln = tri[s:s + 4 * CHUNK], line[s:s + 4 * CHUNK]
            q = p[t]
            x, y = px[ln], py[ln]
            s0 = orient_sign(q[:, 0, 0], q[:, 0, 1], q[:, 1, 0], q[:, 1, 1], x, y)
            s1 = orient_sign(q[:, 1, 0], q[:, 1, 1], q[:, 2, 0], q[:, 2, 1], x, y)
            s2 = orient_sign(q[:, 2, 0], q[:, 2, 1], q[:, 0, 0], q[:, 0, 1], x, y)
            hit = (s0 == s1) & (s1 == s2) & (s0 != 0)
            t, ln, q, sign = t[hit], ln[hit], q[hit], s0[hit]
            n = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
            rise = n[:, 0] * (px[ln] - q[:, 0, 0]) + n[:, 1] * (py[ln] - q[:, 0, 1])
            flat = n[:, 2] != 0
            z = q[:, 0, 2] - np.divide(rise, n[:, 2], out=np.zeros_like(rise), where=flat)
            z = np.where(flat, z, 0.5 * (tmin[t, 2] + tmax[t, 2]))
            lines.append(ln)
            zs.append(np.clip(z, tmin[t, 2], tmax[t, 2]))
            signs.append(sign)
        if not lines:
            return none
        return over[np.concatenate(lines)], np.concatenate(zs), np.concatenate(signs)

