"""The narrow-band grid: node layout, band distances by a prism scatter, far signs.

Nodes are spaced ``h`` apart, ``resolution`` nodes along the longest axis of
the box ``AABB dilated by margin``, with ``margin = R + 2 h`` and
``R = min(B, L / 2)`` (``L`` the mesh's longest side): the grid reaches the
whole band when it is narrower than half the mesh, and at most half the
mesh beyond its box otherwise. Beyond the grid box the mean is bounded
analytically (``MeshSDF``), so a wider band costs no grid nodes.

Exact distances at the nodes within ``E = min(B, 6 h)`` of the mesh come
from a scatter over triangles: triangle ``t`` visits only the nodes of a prism
over it that provably contains every point whose nearest mesh point lies on
``t`` (``_normal_cone_angles``, ``_band_distances``), found column by column;
on smooth meshes each node is visited by O(1) triangles, and the pairs
bounded away from their node's minimum skip the distance kernel
(``_contenders``). Because ``E`` is at
most 6 grid spacings, the prisms never grow with ``B``: the scatter's work per
triangle is bounded by ``(size / h + 12)^2 x 13`` nodes whatever the band.
Band nodes hold exactly ``clamp(exact_value(node), -B, B)``.

The nodes beyond ``E`` (when ``E < B``) take the distance ``d~`` to the
nearest triangle of their nearest band node, found by an exact Euclidean
distance transform of the band mask (O(nodes)), then to the triangles their
six neighbours took when nearer. ``d <= d~ <= d + sqrt(3) h``: ``d~`` is a
distance to the mesh; and with ``p`` the nearest mesh point of ``x`` at
distance ``d > E``, the point ``q`` of the segment ``p x`` at distance
``E - sqrt(3) h / 2`` from ``p`` has a node within ``sqrt(3) h / 2``, which is
then within ``E`` of the mesh (a band node), so the nearest band node ``n``
of ``x`` has ``|x - n| <= d - E + sqrt(3) h`` and
``d~ <= |x - n| + d(n) <= d + sqrt(3) h``. Their values are
``clamp(+-d~, -B, B)``; with ``E = B`` (narrow bands) they are ``+-B``.

The sign of the nodes beyond ``E`` is constant on each 6-connected component
of such nodes (two neighbours ``h`` apart, both at distance ``> E >= 2 h``, are
not separated by the surface) and is the sign of the bordering band nodes
(``pseudonormal``); under the ``winding`` rule, whose sign may change away
from the surface, the winding number is evaluated at every node, the
crossing counts by one upward scan per grid column and the curtain term at
O(nodes x boundary edges).

``NarrowBandGrid`` is a part of ``MeshSDF``: it needs the cleaned mesh and
its per-triangle data (``TriangleDistance``), and for the winding rule the
vertical crossings and curtains (``WindingNumber``).
"""

import functools
from types import SimpleNamespace

import numpy as np
from scipy import ndimage

from ..workers import executor_slots, ordered_map, report, reporting_call
from .mesh_checks import directed_edges
from .winding import CURTAIN_PAIRS, expand_ranges

DEFAULT_RESOLUTION = 128
# Default truncation band, in grid spacings.
DEFAULT_BAND_CELLS = 6.0
# The band is never narrower than this many grid spacings (see the module
# docstring: the sign propagation needs B >= h).
MIN_BAND_CELLS = 2.0
# Margin beyond the band, in grid spacings.
MARGIN_CELLS = 2.0
MIN_RESOLUTION = 2 * int(DEFAULT_BAND_CELLS + MARGIN_CELLS) + 8
# The grid reaches at most this many mesh extents beyond the mesh's box, and
# exact distances come from the prism scatter at most this many spacings away
# from the mesh: the build costs no more for a wider band B (module docstring).
FAR_FIELD_EXTENTS = 0.5
EXACT_BAND_CELLS = DEFAULT_BAND_CELLS
_FAR_CHUNK = 1 << 16
# Prism columns per piece of the scatter: about a second of work, so that a
# stop (checked between pieces, also with worker processes) is prompt.
_PIECE_COLUMNS = 1 << 17
# Fractions of the build done after the scatter, the far distances and the signs.
_SCATTER_DONE, _FAR_DONE, _SIGNS_DONE = 0.7, 0.95, 0.98
# Nodes per slab of the sign and value steps, and band nodes per chunk of
# their signs: a fraction of a second each.
_SLAB_NODES, _BAND_CHUNK = 1 << 21, 1 << 18
_SCATTER_BUDGET = 1 << 18
_LIPSCHITZ_SLAB = 16


def grid_layout(extent, resolution, band=None):
    """``(h, B, R)`` of the grid of a mesh whose bounding box's longest side is
    ``extent``: the spacing ``h``, the truncation band ``B`` (``band``, or
    ``DEFAULT_BAND_CELLS h`` when None, and never below ``MIN_BAND_CELLS h``) and
    the reach ``R`` beyond the mesh's box, so that ``resolution`` nodes span
    the longest side, the reach and ``MARGIN_CELLS`` more cells each side."""
    free = resolution - 1 - 2 * MARGIN_CELLS
    if band is None:
        h = extent / (free - 2 * DEFAULT_BAND_CELLS)
        band = reach = DEFAULT_BAND_CELLS * h
    else:
        reach = min(band, FAR_FIELD_EXTENTS * extent)
        h = (extent + 2 * reach) / free
        if band < MIN_BAND_CELLS * h:
            h = extent / (free - 2 * MIN_BAND_CELLS)
            band = reach = MIN_BAND_CELLS * h
    return h, float(band), float(reach)


def _rescaled(progress, lo, hi):
    """``progress`` with the fractions ``[_FAR_DONE, 1]`` of a phase mapped onto ``[lo, hi]``."""
    if progress is None:
        return None
    return lambda fraction: progress(lo + (fraction - _FAR_DONE) * (hi - lo) / (1.0 - _FAR_DONE))


class NarrowBandGrid:
    """Layout of the grid and the sampled, truncated signed distance on it."""

    def _layout_grid(self, resolution, band):
        h, band, reach = grid_layout(float((self.hi - self.lo).max()), resolution, band)
        self.spacing, self.band, self.reach = h, band, reach
        self.exact_band = min(self.band, EXACT_BAND_CELLS * h)
        self.margin = self.reach + MARGIN_CELLS * h
        size = (self.hi - self.lo) + 2 * self.margin
        shape = np.ceil(size / h - 1e-9).astype(np.int64) + 1
        shape[np.argmax(size)] = resolution
        self.shape = tuple(int(s) for s in shape)
        self.origin = 0.5 * (self.lo + self.hi) - 0.5 * (shape - 1) * h
        self._axes = [self.origin[k] + h * np.arange(shape[k]) for k in range(3)]
        self.box = (self.origin.copy(), self.origin + (shape - 1) * h)

    def _grid_winding(self, progress=None):
        """Winding number at every grid node: one upward scan per column, then
        the curtain term by slabs of nodes; ``progress`` as in ``_curtain_winding``."""
        nx, ny, nz = self.shape
        gx, gy = np.meshgrid(self._axes[0], self._axes[1], indexing="ij")
        line, z, s = self._vertical_crossings(gx.ravel(), gy.ravel(), cell=self.spacing)
        # Nodes strictly below a crossing count it: bin at the highest such node.
        below = np.searchsorted(self._axes[2], z, side="left") - 1
        ok = below >= 0
        acc = np.bincount(line[ok] * nz + below[ok], weights=s[ok], minlength=nx * ny * nz)
        count = np.cumsum(acc.reshape(nx * ny, nz)[:, ::-1], axis=1)[:, ::-1].reshape(self.shape)
        if self._boundary_mult.size:
            # Slabs of whole curtain chunks: the chunks, and so the sums, are
            # those of one call over all nodes.
            n = count.size
            step = max(1, CURTAIN_PAIRS // self._boundary_mult.size)
            slab = step * max(1, _SLAB_NODES // step)
            curtain = np.empty(n)
            for a in range(0, n, slab):
                b = min(a + slab, n)
                part = _rescaled(progress, _FAR_DONE + (1.0 - _FAR_DONE) * a / n,
                                 _FAR_DONE + (1.0 - _FAR_DONE) * b / n)
                curtain[a:b] = self._curtain_winding(self._node_points(np.arange(a, b)), part)
            count = count - curtain.reshape(self.shape)
        return count

    # ---------------------------------------------------------------- grid

    def _node_points(self, flat_index):
        i, j, k = np.unravel_index(flat_index, self.shape)
        return np.column_stack([self._axes[0][i], self._axes[1][j], self._axes[2][k]])

    def _normal_cone_angles(self):
        r"""Per triangle, a bound ``theta_t`` on the angle (between lines)
        from ``n_t`` to ``x - p`` whenever ``p`` on ``t`` is the nearest mesh
        point of ``x``.

        * ``p`` inside ``t``: ``x - p`` is along ``n_t``.
        * ``p`` inside an edge shared with ``t'``: ``x - p`` lies in the
          intersection of the half-planes ``{m . u <= 0}`` (``u`` the inward
          in-plane normals of the edge in ``t`` and ``t'``) within the plane
          normal to the edge: the wedge between ``+-n_t`` and ``+-n_t'``.
          Bound: the angle between the lines of ``n_t`` and ``n_t'``; 90
          degrees on boundary and non-manifold edges.
        * ``p`` a vertex ``v``: ``m = x - v`` satisfies ``m . e <= 0`` for every
          edge direction ``e`` at ``v``. Write ``e_k = sin(b_k) N +
          cos(b_k) tau_k`` about the unit axis ``N`` (the pseudonormal) and
          ``m = cos(psi) N + sin(psi) tau``. If the tangential directions
          ``tau_k`` leave no angular gap wider than ``g < pi``, some ``k`` has
          ``tau . tau_k >= cos(g / 2)``, so ``0 >= cos(psi) sin(b_k) +
          sin(psi) cos(b_k) cos(g / 2)`` and
          ``tan(psi) <= max(0, -tan b_k) / cos(g / 2)``. The same with ``-N``
          bounds the lower side. Then ``theta_v + angle(N, n_t)`` bounds the
          angle to ``n_t`` (the angle between lines is a metric). Without
          such a gap bound (boundary vertices), 90 degrees.
        """
        v, t, n = self.vertices, self.triangles, self._normals
        half_pi = 0.5 * np.pi
        edge_id = self._tri_edges.ravel()
        face = np.repeat(np.arange(len(t)), 3)
        order = np.argsort(edge_id, kind="stable")
        uses = np.bincount(edge_id)
        start = np.cumsum(uses) - uses
        pair = uses[edge_id] == 2
        first = order[start[edge_id]]
        second = order[start[edge_id] + 1 - (uses[edge_id] < 2)]
        other = np.where(face[first] == face, face[second], face[first])
        cosine = np.abs((n[face] * n[other]).sum(1))
        edge_angle = np.where(pair, np.arccos(np.minimum(cosine, 1.0)), half_pi).reshape(-1, 3)

        axis = self._vertex_normals
        length = np.linalg.norm(axis, axis=1)
        good = length > 0
        axis = np.where(good[:, None], axis / np.where(good, length, 1.0)[:, None], (0.0, 0.0, 1.0))
        edges = np.unique(np.sort(directed_edges(t), axis=1), axis=0)
        owner = np.concatenate([edges[:, 0], edges[:, 1]])
        direction = np.concatenate([v[edges[:, 1]] - v[edges[:, 0]], v[edges[:, 0]] - v[edges[:, 1]]])
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        N = axis[owner]
        sin_b = np.clip((direction * N).sum(1), -1.0, 1.0)
        helper = np.where(np.abs(axis[:, :1]) < 0.9, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
        fx = np.cross(axis, helper)
        fx /= np.linalg.norm(fx, axis=1, keepdims=True)
        fy = np.cross(axis, fx)
        tangential = direction - sin_b[:, None] * N
        flat = np.linalg.norm(tangential, axis=1) > 1e-12
        phi = np.arctan2((tangential * fy[owner]).sum(1), (tangential * fx[owner]).sum(1))
        own, ph = owner[flat], phi[flat]
        order = np.lexsort((ph, own))
        own, ph = own[order], ph[order]
        n_v = len(v)
        count = np.bincount(own, minlength=n_v)
        gap = np.full(n_v, 2 * np.pi)
        if own.size:
            step = np.diff(ph)
            same = own[1:] == own[:-1]
            inner = np.zeros(n_v)
            np.maximum.at(inner, own[1:][same], step[same])
            lo = np.full(n_v, np.inf)
            hi = np.full(n_v, -np.inf)
            np.minimum.at(lo, own, ph)
            np.maximum.at(hi, own, ph)
            wrap = 2 * np.pi - (hi - lo)
            gap = np.where(count >= 2, np.maximum(inner, wrap), 2 * np.pi)
        below = np.zeros(n_v)
        above = np.zeros(n_v)
        np.maximum.at(below, owner, -sin_b)
        np.maximum.at(above, owner, sin_b)
        half_gap_cos = np.cos(0.5 * np.minimum(gap, np.pi))

        def cone(sin_beta):
            sb = np.clip(sin_beta, 0.0, 1.0 - 1e-15)
            tan_b = sb / np.sqrt(1.0 - sb * sb)
            return np.arctan(tan_b / np.maximum(half_gap_cos, 1e-300))

        theta_v = np.maximum(cone(below), cone(above))
        theta_v = np.where(good & (gap < np.pi), theta_v, half_pi)
        tilt = np.arccos(np.minimum(np.abs((axis[t] * n[:, None, :]).sum(2)), 1.0))
        vertex_angle = theta_v[t] + tilt
        theta = np.maximum(edge_angle.max(1), vertex_angle.max(1))
        return np.minimum(theta * (1 + 1e-9) + 1e-9, half_pi)

    def _band_distances(self, workers, progress=None, executor=None):
        """Exact squared distance and nearest triangle at every node within
        ``E = exact_band`` (written ``B`` below).

        Triangle ``t`` visits the nodes of the prism ``{|n_t . (x - a)| <= B,
        u_k . (x - v_k) <= delta_t}`` (``u_k`` the outward in-plane edge
        normals, ``delta_t = B sin(theta_t)``, ``_normal_cone_angles``) that
        are also within ``B + r_t`` of its centroid: if ``p`` on ``t`` is the
        nearest point of a node ``x`` at distance ``<= B``, then
        ``x - p = s m`` with ``|s| <= B`` and ``angle(m, n_t) <= theta_t``, so
        ``x`` is within ``B`` of ``t``'s plane and ``B sin(theta_t)`` beyond its
        edges. Every node within ``B`` of the mesh is thus visited by a
        triangle holding its nearest point; node minima are a scatter-min.
        Nodes left at ``inf`` or above ``B^2`` are at distance ``> B``.
        ``progress(fraction) -> False`` (checked between parts) raises ``Stopped``.
        """
        h, B = self.spacing, self.exact_band
        shape = np.asarray(self.shape)
        p = self._corners
        n = self._normals
        centre = p.mean(axis=1)
        radius = np.linalg.norm(p - centre[:, None], axis=2).max(1)
        reach = (radius + B) ** 2
        # Slack for rounding in the plane tests (relative to the coordinates).
        slack = 1e-9 * B + 64 * np.finfo(float).eps * (np.abs(self.box).max() + B)
        delta = B * np.sin(self._normal_cone_angles()) + slack
        edge = np.roll(p, -1, axis=1) - p
        out = np.cross(edge, n[:, None, :])
        out /= np.linalg.norm(out, axis=2, keepdims=True)
        cos_in = np.clip((out * np.roll(out, 1, axis=1)).sum(2), -1.0, 1.0)
        corner = p + (delta[:, None, None] * (out + np.roll(out, 1, axis=1))
                      / np.maximum(1.0 + cos_in, 1e-300)[:, :, None])
        prism_lo = corner.min(axis=1) - (B + slack) * np.abs(n)
        prism_hi = corner.max(axis=1) + (B + slack) * np.abs(n)
        box_lo = np.maximum(prism_lo, p.min(axis=1) - B)
        box_hi = np.minimum(prism_hi, p.max(axis=1) + B)
        lo = np.clip(np.ceil((box_lo - self.origin) / h), 0, shape - 1).astype(np.int64)
        hi = np.clip(np.floor((box_hi - self.origin) / h), -1, shape - 1).astype(np.int64)
        span = np.maximum(hi - lo + 1, 0)
        columns = span[:, 0] * span[:, 1] * (span[:, 2] > 0)
        offset = (out * p).sum(2) + delta[:, None]
        plane = (n * p[:, 0]).sum(1)
        # The vertices' heights along the computed normal: for a sliver they
        # spread, as its computed normal is off by about eps / sin A.
        heights = (n[:, None, :] * p).sum(2)
        ends = np.cumsum(columns)
        setup = SimpleNamespace(shape=shape, h=h, lo=lo, hi=hi, span=span, columns=columns,
                                ends=ends, box_lo=box_lo, box_hi=box_hi, n=n, plane=plane,
                                out=out, offset=offset, band=B + slack, centre=centre,
                                reach=reach, radius=radius, max_radius=radius.max(),
                                slack=slack, height_lo=heights.min(1), height_hi=heights.max(1))
        scatter = functools.partial(self._scatter_part, setup)
        # Triangles in contiguous parts of equal work, at least one per worker
        # (or executor slot); a node's nearest triangle is the last one
        # reaching its minimum, in any split. Each part returns only the nodes
        # it reached.
        slots = workers if executor is None else executor_slots(executor)
        n_parts = max(slots, -(-int(ends[-1]) // _PIECE_COLUMNS))
        parts = np.searchsorted(ends, ends[-1] * np.arange(1, n_parts) / n_parts, side="right")
        bounds = np.concatenate([[0], parts, [len(columns)]]).astype(int)
        best = np.full(int(shape.prod()), np.inf)
        nearest = np.full(best.size, -1, dtype=np.int32)
        report(progress, 0.0)
        results = ordered_map(scatter, zip(bounds[:-1], bounds[1:]), workers, executor=executor)
        try:
            for k, (nodes, part_best, part_nearest) in enumerate(results):
                later = part_best <= best[nodes]
                best[nodes[later]] = part_best[later]
                nearest[nodes[later]] = part_nearest[later]
                report(progress, _SCATTER_DONE * (k + 1) / n_parts)
        finally:
            results.close()
        return best, nearest

    def _scatter_part(self, setup, part):
        """Node minima (squared distance, nearest triangle) over the triangles
        ``part = (first, stop)`` (``setup``: the prisms of ``_band_distances``),
        as ``(nodes reached, their minima, their nearest triangles)``."""
        first, stop = part
        shape, h, lo, hi, span = setup.shape, setup.h, setup.lo, setup.hi, setup.span
        columns, ends, box_lo, box_hi = setup.columns, setup.ends, setup.box_lo, setup.box_hi
        n, plane, out, offset = setup.n, setup.plane, setup.out, setup.offset
        centre, reach = setup.centre, setup.reach
        best = np.full(int(shape.prod()), np.inf)
        nearest = np.full(best.size, -1, dtype=np.int32)
        while first < stop:
            done = ends[first - 1] if first else 0
            last = max(int(np.searchsorted(ends, done + _SCATTER_BUDGET // 8, side="right")),
                       first + 1)
            last = min(last, stop)
            tri, local = expand_ranges(np.zeros(last - first, dtype=np.int64), columns[first:last])
            tri += first
            i = lo[tri, 0] + local // span[tri, 1]
            j = lo[tri, 1] + local % span[tri, 1]
            x, y = self._axes[0][i], self._axes[1][j]
            z_lo, z_hi, empty = self._prism_column(tri, x, y, box_lo[tri, 2], box_hi[tri, 2],
                                                   n, plane, out, offset, setup.band)
            k0 = np.maximum(np.ceil((z_lo - self.origin[2]) / h), lo[tri, 2]).astype(np.int64)
            k1 = np.minimum(np.floor((z_hi - self.origin[2]) / h), hi[tri, 2]).astype(np.int64)
            height = np.where(empty, 0, np.maximum(k1 - k0 + 1, 0))
            col, k = expand_ranges(k0, height)
            tri, i, j = tri[col], i[col], j[col]
            x = np.column_stack([self._axes[0][i], self._axes[1][j], self._axes[2][k]])
            c = centre[tri]
            to_centre = (x[:, 0] - c[:, 0]) ** 2 + (x[:, 1] - c[:, 1]) ** 2 + (x[:, 2] - c[:, 2]) ** 2
            keep = to_centre <= reach[tri]
            tri, x, to_centre = tri[keep], x[keep], np.sqrt(to_centre[keep])
            node = ((i[keep] * shape[1]) + j[keep]) * shape[2] + k[keep]
            tri, x, node = self._contenders(tri, x, node, to_centre, best, setup)
            d2 = self._pair_sqdist(x, tri)
            np.minimum.at(best, node, d2)
            won = d2 <= best[node]
            nearest[node[won]] = tri[won]
            first = last
        reached = np.flatnonzero(best < np.inf)
        return reached, best[reached], nearest[reached]

    @staticmethod
    def _contenders(tri, x, node, to_centre, best, setup):
        """The pairs ``(tri, x, node)`` that may hold their node's minimum.

        A node is within ``U`` of the mesh, ``U`` the least of its distances
        to the centroids of its pairs' triangles and of its minimum so far
        (``best``, squared). Pair ``(t, x)`` is at least ``L = max(|x - c_t|
        - r_t, dist(n_t . x, [h_lo, h_hi]))`` from ``t`` (``r_t`` its radius
        about its centroid ``c_t``; ``h_lo``, ``h_hi`` the least and largest
        of ``n_t . p_k`` over its vertices, so ``n_t . q`` lies between them
        for every point ``q`` of the triangle, and ``|x - q| >= |n_t . (x -
        q)|`` for the unit vector ``n_t`` however inaccurate it is as the
        normal of a sliver), so a pair with ``L > U`` is farther than another
        and is dropped: the minima and their triangles are those of all pairs.
        The margin of the test, ``1e-4 (U + max r)`` beyond the plane tests'
        rounding slack, exceeds the error of a computed distance (at most
        about ``1e-5`` of the triangle's size, for slivers: see
        ``triangle_distance``), so no pair within rounding of the minimum is
        dropped.
        """
        nodes, local = np.unique(node, return_inverse=True)
        upper = np.sqrt(best[nodes])
        np.minimum.at(upper, local, to_centre)
        n = setup.n[tri]
        height = n[:, 0] * x[:, 0] + n[:, 1] * x[:, 1] + n[:, 2] * x[:, 2]
        off_plane = np.maximum(height - setup.height_hi[tri], setup.height_lo[tri] - height)
        lower = np.maximum(to_centre - setup.radius[tri], off_plane)
        margin = 1e-4 * (upper + setup.max_radius) + setup.slack
        near = lower <= (upper + margin)[local]
        return tri[near], x[near], node[near]

    @staticmethod
    def _prism_column(tri, x, y, z_lo, z_hi, n, plane, out, offset, B):
        """z-interval of the vertical line ``(x, y)`` inside triangle ``tri``'s
        prism: ``|n . q - plane| <= B`` and ``out_e . q <= offset_e``."""
        empty = np.zeros(len(tri), dtype=bool)
        nz = n[tri, 2]
        rest = plane[tri] - n[tri, 0] * x - n[tri, 1] * y
        vertical = nz == 0
        safe = np.where(vertical, 1.0, nz)
        centre, half = rest / safe, B / np.abs(safe)
        z_lo = np.where(vertical, z_lo, np.maximum(z_lo, centre - half))
        z_hi = np.where(vertical, z_hi, np.minimum(z_hi, centre + half))
        empty |= vertical & (np.abs(rest) > B)
        for e in range(3):
            o = out[tri, e]
            c = offset[tri, e] - o[:, 0] * x - o[:, 1] * y
            oz = o[:, 2]
            bound = c / np.where(oz == 0, 1.0, oz)
            z_hi = np.where(oz > 0, np.minimum(z_hi, bound), z_hi)
            z_lo = np.where(oz < 0, np.maximum(z_lo, bound), z_lo)
            empty |= (oz == 0) & (c < 0)
        return z_lo, z_hi, empty

    def _sample_grid(self, workers, progress=None, executor=None):
        """The node values; ``progress(fraction) -> False`` raises ``Stopped``.

        After the scatter and the far distances, the signs and the values are
        set slab by slab (``_SLAB_NODES`` nodes, a fraction of a second each),
        reporting between slabs; every step is elementwise or an integer vote
        count, so the values do not depend on the slabs.
        """
        B, E = self.band, self.exact_band
        best, nearest = self._band_distances(workers, progress, executor)
        band = best <= E * E
        far_distance = (self._far_distances(band, nearest, progress, workers, executor)
                        if E < B else None)
        values = np.empty(self.shape)
        flat = np.flatnonzero(band)
        if self.sign_rule == "winding":
            inside = self._grid_winding(_rescaled(progress, _FAR_DONE, _SIGNS_DONE)) > 0.5
            for rows in self._slabs(progress, _SIGNS_DONE):
                far = B if far_distance is None else far_distance[rows]
                values[rows] = np.clip(np.where(inside[rows], -far, far), -B, B)
            for part in self._chunks(flat.size, progress, _SIGNS_DONE):
                nodes = flat[part]
                d = np.sqrt(best[nodes])
                values.flat[nodes] = np.clip(np.where(inside.flat[nodes], -d, d), -B, B)
            return values
        for part in self._chunks(flat.size, progress, _FAR_DONE):
            nodes = flat[part]
            points = self._node_points(nodes)
            d = np.sqrt(best[nodes])
            closest, normal = self._closest_features(points, nearest[nodes])
            inside_band = ((points - closest) * normal).sum(1) < 0
            values.flat[nodes] = np.clip(np.where(inside_band, -d, d), -B, B)
        del flat, best
        cand = band.reshape(self.shape)
        labels, n_labels = ndimage.label(~cand)
        report(progress, _FAR_DONE)
        votes = np.zeros(n_labels + 1)
        for axis in range(3):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            lo, hi = tuple(lo), tuple(hi)
            for far, near in ((lo, hi), (hi, lo)):
                far_labels, near_band, near_values = labels[far], cand[near], values[near]
                for rows in self._slabs(progress, _FAR_DONE, far_labels.shape[0]):
                    m = (far_labels[rows] > 0) & near_band[rows]
                    votes += np.bincount(far_labels[rows][m], weights=np.sign(near_values[rows][m]),
                                         minlength=n_labels + 1)
        far_sign = np.where(votes < 0, -1.0, 1.0)
        for rows in self._slabs(progress, _SIGNS_DONE):
            outside_band = ~cand[rows]
            sign = far_sign[labels[rows][outside_band]]
            if far_distance is None:
                values[rows][outside_band] = B * sign
            else:
                values[rows][outside_band] = sign * np.minimum(far_distance[rows][outside_band], B)
        return values

    def _slabs(self, progress, fraction, rows=None):
        """Row ranges along the first axis of about ``_SLAB_NODES`` nodes, with
        ``report(progress, fraction)`` before each."""
        rows = self.shape[0] if rows is None else rows
        step = max(1, _SLAB_NODES // (self.shape[1] * self.shape[2]))
        for s in range(0, rows, step):
            report(progress, fraction)
            yield slice(s, min(s + step, rows))

    @staticmethod
    def _chunks(size, progress, fraction):
        """Ranges of ``_BAND_CHUNK`` items, with ``report(progress, fraction)`` before each."""
        for s in range(0, size, _BAND_CHUNK):
            report(progress, fraction)
            yield slice(s, s + _BAND_CHUNK)

    def _far_distances(self, band, nearest, progress=None, workers=1, executor=None):
        """Distances ``d~`` of the nodes beyond the exact band, on the grid's shape.

        A node ``x`` beyond ``E`` takes the distance to the nearest of a few
        candidate triangles: that of its nearest band node (exact Euclidean
        distance transform of the band mask), then those its six neighbours
        took (the node itself on the grid's faces). The first alone gives
        ``d(x) <= d~(x) <= d(x) + sqrt(3) h`` (module docstring); the
        neighbours' candidates can only lower ``d~`` towards ``d`` and smooth
        it from node to node. Band nodes hold 0 here; the caller overwrites
        them. The distance transform is one call (its last pass along the
        third axis needs the first two passes of every slice), with reports
        while it runs (``reporting_call``); the rest goes
        in slabs, with a report before each, and in chunks of nodes that
        ``workers`` processes (or ``executor``) compute side by side, with a
        report after each; a node's value does not depend on the chunks.
        """
        far = ~band.reshape(self.shape)
        out = np.zeros(self.shape)
        if not far.any():
            return out
        index = reporting_call(lambda: ndimage.distance_transform_edt(far, return_distances=False,
                                                                      return_indices=True),
                               progress, _SCATTER_DONE)
        triangle = np.empty(self.shape, dtype=nearest.dtype)
        for rows in self._slabs(progress, _SCATTER_DONE):
            triangle[rows] = nearest[np.ravel_multi_index(tuple(index[:, rows]), self.shape)]
        del index
        far_flat = np.flatnonzero(far)
        del far
        starts = range(0, far_flat.size, _FAR_CHUNK)
        report(progress, _SCATTER_DONE)
        chunk = functools.partial(self._far_chunk, triangle, far_flat)
        results = ordered_map(chunk, starts, workers, executor=executor)
        try:
            for k, (start, distances) in enumerate(zip(starts, results)):
                out.flat[far_flat[start:start + _FAR_CHUNK]] = distances
                report(progress, _SCATTER_DONE + (_FAR_DONE - _SCATTER_DONE) * (k + 1) / len(starts))
        finally:
            results.close()
        return out

    def _far_chunk(self, triangle, far_flat, start):
        """``d~`` (``_far_distances``) of the far nodes ``far_flat[start:start + _FAR_CHUNK]``,
        given the nearest band node's triangle of every node (``triangle``, the grid's shape)."""
        nodes = far_flat[start:start + _FAR_CHUNK]
        upper = np.asarray(self.shape) - 1
        ijk = np.stack(np.unravel_index(nodes, self.shape))
        points = np.column_stack([self._axes[k][ijk[k]] for k in range(3)])
        candidates = [triangle.flat[nodes]]
        for axis in range(3):
            for shift in (1, -1):
                near = ijk.copy()
                near[axis] = np.clip(near[axis] - shift, 0, upper[axis])
                candidates.append(triangle.flat[np.ravel_multi_index(tuple(near), self.shape)])
        # Each distinct candidate of a node once: neighbours mostly share a triangle.
        candidates = np.sort(np.stack(candidates), axis=0)
        distinct = np.ones(candidates.shape, dtype=bool)
        distinct[1:] = candidates[1:] != candidates[:-1]
        which, node = np.nonzero(distinct)
        best = np.full(len(nodes), np.inf)
        np.minimum.at(best, node, self._pair_sqdist(points[node], candidates[which, node]))
        return np.sqrt(best)

    def _grid_lipschitz(self, progress=None):
        r"""Exact Lipschitz constant of the trilinear interpolant.

        In a cell scaled to ``[0, 1]^3``, ``f_u = a(v, w)`` does not depend on
        ``u`` and is affine in ``v`` and in ``w``; likewise ``f_v``, ``f_w``.
        So along any axis, ``|grad f|^2`` is a sum of constants and squares
        of affine functions: convex. A function convex in each variable
        separately attains its maximum over the box at a vertex (maximise
        over ``u`` at fixed ``v, w``: an endpoint; then over ``v``, ``w``).
        At the corner ``(0, 0, 0)``, ``f_u = f(1, 0, 0) - f(0, 0, 0)``, the
        finite difference along the cell edge leaving that corner, and
        likewise at every corner. The interpolant is continuous and
        piecewise smooth, so its Lipschitz constant is the largest gradient
        norm over all cells: ``max_cells max_corners sqrt(Dx^2 + Dy^2 +
        Dz^2) / h`` with ``D`` the node differences along the three edges
        meeting at the corner. ``report(progress, fraction)`` before each slab.
        """
        g = self._grid
        best = 0.0
        for s in range(0, g.shape[0] - 1, _LIPSCHITZ_SLAB):
            report(progress, _SIGNS_DONE + (1.0 - _SIGNS_DONE) * s / (g.shape[0] - 1))
            slab = g[s:s + _LIPSCHITZ_SLAB + 1]
            dx2, dy2, dz2 = np.diff(slab, axis=0) ** 2, np.diff(slab, axis=1) ** 2, np.diff(slab, axis=2) ** 2
            nx, ny, nz = dx2.shape[0], dy2.shape[1], dz2.shape[2]
            for a, b, c in np.ndindex(2, 2, 2):
                corner = (dx2[:, b:b + ny, c:c + nz] + dy2[a:a + nx, :, c:c + nz]
                          + dz2[a:a + nx, b:b + ny, :])
                best = max(best, float(corner.max()))
        return float(np.sqrt(best)) / self.spacing
