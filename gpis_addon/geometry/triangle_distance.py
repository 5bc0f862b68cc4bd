"""Exact distance from points to a triangle mesh: the nearest triangle.

Every triangle is covered by sample points (centroids of a uniform
subdivision) such that each point of the triangle lies within ``eps`` of one
of its own samples. With ``d_K`` the distance from ``x`` to its K-th nearest
sample (k-d tree, built on first use), any triangle with no sample among the
K nearest is at distance ``>= d_K - eps``; so if the best candidate distance
``d`` satisfies ``d <= d_K - eps`` it is the global minimum. Otherwise every
triangle with a sample within ``d + eps`` of ``x`` is examined, which is
again exhaustive (and slower far from the mesh). The point-triangle distance
is the Voronoi-region method (Ericson, Real-Time Collision Detection, 5.1.5),
vectorised.

Flat triangles. With ``A`` the angle at ``a``, the Gram determinant is
``g = |ab|^2 |ac|^2 - (ab . ac)^2 = |ab x ac|^2 = |ab|^2 |ac|^2 sin^2 A``;
it is taken from the cross product, since the difference cancels to 0 for a
sliver. The face region's barycentrics are ratios of differences of
products over ``g``, whose rounding errors move the closest point by about
``eps |ap| / sin^2 A``. A triangle with ``sin^2 A <= FLAT`` (a sliver or
needle that mesh clean-up kept: its area is not zero to rounding) is
therefore treated as its three edges: every point of it lies within
``L sin A <= L sqrt(FLAT)`` of them (``L`` its longest edge), so its
distance is found to within that, and exactly when it is collinear.
``FLAT = 1e-10`` balances the two errors at about ``1e-5 L``.

The pseudonormals of the sign rule live here too (``closest_features``): the
face normal ``n_t`` for a closest point inside a face, the sum of the two
face normals at an edge, and ``sum_t alpha_t n_t`` (``alpha_t`` the angle of
triangle ``t`` at the vertex) at a vertex (Baerentzen and Aanaes, 2005).

``TriangleDistance`` is a part of ``MeshSDF``: it needs ``vertices`` and
``triangles`` (the cleaned mesh) and ``spacing`` (the grid's ``h``, which sets
the sample spacing ``eps = h / 2``).
"""

from itertools import chain

import numpy as np
from scipy.spatial import cKDTree

from .. import validation
from .mesh_checks import directed_edges

_K_STAGES = (16, 64)
CHUNK = 1 << 13
_WORKERS = 2
_MAX_SAMPLES = 4_000_000
FLAT = 1e-10


def _closest_on_triangles(ap, ab, ac, aa, bb, cc, gram, inv_gram, inv_aa, inv_cc, inv_bc2, flat):
    """Closest point of each triangle ``a + v ab + w ac`` to ``p = a + ap``.

    Voronoi-region method with ``d1 = ab.ap``, ``d2 = ac.ap``; the other
    dot products follow from ``aa = |ab|^2, bb = ab.ac, cc = |ac|^2``.
    Flat triangles (``flat`` nonzero; module docstring) take the closest of
    their three edges. Returns ``(v, w, region)``, region 0 face, 1/2/3
    vertex a/b/c, 4/5/6 edge ab/bc/ca.
    """
    d1 = (ab * ap).sum(0)
    d2 = (ac * ap).sum(0)
    d3 = d1 - aa
    d4 = d2 - bb
    d5 = d1 - bb
    d6 = d2 - cc
    vc = aa * d2 - bb * d1
    vb = cc * d1 - bb * d2
    va = gram - vb - vc
    v = vb * inv_gram
    w = vc * inv_gram
    region = np.zeros(d1.shape, dtype=np.int8)

    m = (va <= 0) & (d4 >= d3) & (d5 >= d6)
    t = (d4 - d3) * inv_bc2
    v, w, region = np.where(m, 1.0 - t, v), np.where(m, t, w), np.where(m, 5, region)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    v, w, region = np.where(m, 0.0, v), np.where(m, d2 * inv_cc, w), np.where(m, 6, region)
    m = (d6 >= 0) & (d5 <= d6)
    v, w, region = np.where(m, 0.0, v), np.where(m, 1.0, w), np.where(m, 3, region)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    v, w, region = np.where(m, d1 * inv_aa, v), np.where(m, 0.0, w), np.where(m, 4, region)
    m = (d3 >= 0) & (d4 <= d3)
    v, w, region = np.where(m, 1.0, v), np.where(m, 0.0, w), np.where(m, 2, region)
    m = (d1 <= 0) & (d2 <= 0)
    v, w, region = np.where(m, 0.0, v), np.where(m, 0.0, w), np.where(m, 1, region)
    k = np.flatnonzero(flat)
    if k.size:
        v[k], w[k], region[k] = _closest_on_edges(ap[:, k], ab[:, k], ac[:, k], d1[k], d2[k],
                                                  inv_aa[k], inv_cc[k], inv_bc2[k])
    return v, w, region


def _closest_on_edges(ap, ab, ac, d1, d2, inv_aa, inv_cc, inv_bc2):
    """The closest point of the edges ab, bc, ca of each triangle to ``a + ap``,
    as ``(v, w, region)`` like ``_closest_on_triangles``: on edge ab the point
    ``a + s ab`` with ``s = clip(ab.ap / |ab|^2, 0, 1)``, and alike on the others;
    an end point of an edge is a vertex region."""
    bc = ac - ab
    s_ab = np.clip(d1 * inv_aa, 0.0, 1.0)
    s_ca = np.clip(d2 * inv_cc, 0.0, 1.0)
    s_bc = np.clip(((ap - ab) * bc).sum(0) * inv_bc2, 0.0, 1.0)
    vs = np.stack([s_ab, np.zeros_like(s_ca), 1.0 - s_bc])
    ws = np.stack([np.zeros_like(s_ab), s_ca, s_bc])
    r = ap[None] - vs[:, None] * ab[None] - ws[:, None] * ac[None]
    best = np.argmin((r * r).sum(1), axis=0)
    column = np.arange(best.size)
    s = np.stack([s_ab, s_ca, s_bc])[best, column]
    # edge ab: vertex a at s = 0, b at 1; ca: a at 0, c at 1; bc: b at 0, c at 1
    at_start = np.array([1, 1, 2])[best]
    at_end = np.array([2, 3, 3])[best]
    inside = np.array([4, 6, 5])[best]
    region = np.where(s <= 0.0, at_start, np.where(s >= 1.0, at_end, inside)).astype(np.int8)
    return vs[best, column], ws[best, column], region


class TriangleDistance:
    """Nearest triangle and exact distance of arbitrary points (module docstring)."""

    def _prepare_triangles(self):
        v, t = self.vertices, self.triangles
        a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        ab, ac, bc = b - a, c - a, c - b
        aa, bb, cc = (ab * ab).sum(1), (ab * ac).sum(1), (ac * ac).sum(1)
        normal = np.cross(ab, ac)
        gram = (normal * normal).sum(1)
        flat = gram <= FLAT * aa * cc
        inv_gram = np.divide(1.0, gram, out=np.zeros_like(gram), where=~flat)
        # Per-triangle data for the distance kernel, one row per triangle.
        self._tri_cols = np.ascontiguousarray(np.column_stack([
            a, ab, ac, aa, bb, cc, gram, inv_gram, 1.0 / aa, 1.0 / cc, 1.0 / (bc * bc).sum(1), flat,
        ]).T)
        self._normals = normal / np.linalg.norm(normal, axis=1, keepdims=True)
        self._corners = np.stack([a, b, c], axis=1)
        used = v[np.unique(t)]
        self.lo, self.hi = used.min(0), used.max(0)

    def _prepare_pseudonormals(self):
        v, t, n = self.vertices, self.triangles, self._normals
        p = self._corners
        angles = np.empty(t.shape)
        for k in range(3):
            e1, e2 = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
            angles[:, k] = np.arctan2(np.linalg.norm(np.cross(e1, e2), axis=1), (e1 * e2).sum(1))
        vn = np.zeros((len(v), 3))
        for j in range(3):
            vn[:, j] = np.bincount(t.ravel(), weights=(angles * n[:, j:j + 1]).ravel(), minlength=len(v))
        self._vertex_normals = vn
        edges = directed_edges(t)
        keys = np.sort(edges, axis=1)
        keys = keys[:, 0] * len(v) + keys[:, 1]
        _, edge_id = np.unique(keys, return_inverse=True)
        self._tri_edges = edge_id.reshape(-1, 3)
        n_edges = edge_id.max() + 1
        face_of_edge = np.repeat(np.arange(len(t)), 3)
        self._edge_normals = np.stack([
            np.bincount(edge_id, weights=n[face_of_edge, j], minlength=n_edges) for j in range(3)
        ], axis=1)


    def _search_tree(self):
        if self._tree is None:
            self._prepare_samples(0.5 * self.spacing)
        return self._tree

    def _prepare_samples(self, eps):
        """Sample points covering every triangle within ``eps``.

        A triangle of circumscribed radius ``r`` (about its centroid) is split
        into ``n^2`` similar triangles, ``n = ceil(r / eps)``, whose centroids
        are within ``r / n <= eps`` of all their points.
        """
        p = self._corners
        centroid = p.mean(axis=1)
        radius = np.linalg.norm(p - centroid[:, None], axis=2).max(1)
        while np.sum(np.ceil(radius / eps) ** 2) > _MAX_SAMPLES:
            eps *= 1.25
        n_sub = np.ceil(radius / eps).astype(np.int64)
        pts, owners = [], []
        for n in np.unique(n_sub):
            idx = np.flatnonzero(n_sub == n)
            i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
            up = (i + j <= n - 1)
            down = (i + j <= n - 2)
            bary = np.concatenate([
                np.stack([i[up] + 1 / 3, j[up] + 1 / 3], -1),
                np.stack([i[down] + 2 / 3, j[down] + 2 / 3], -1),
            ]) / n
            a, b, c = p[idx, 0], p[idx, 1], p[idx, 2]
            s = a[:, None] + bary[None, :, :1] * (b - a)[:, None] + bary[None, :, 1:] * (c - a)[:, None]
            pts.append(s.reshape(-1, 3))
            owners.append(np.repeat(idx, len(bary)))
        self._sample_eps = float((radius / n_sub).max())
        self._sample_owner = np.concatenate(owners)
        self._tree = cKDTree(np.concatenate(pts))


    def _pair_sqdist(self, points, tri):
        """Squared distances between ``points[i]`` (P, 3) and triangle ``tri[i]``."""
        out = np.empty(len(tri))
        for s in range(0, len(tri), CHUNK):
            d = self._tri_cols[:, tri[s:s + CHUNK]]
            ap = points[s:s + CHUNK].T - d[0:3]
            ab, ac = d[3:6], d[6:9]
            v, w, _ = _closest_on_triangles(ap, ab, ac, *d[9:18])
            r = ap - v * ab - w * ac
            out[s:s + CHUNK] = (r * r).sum(0)
        return out

    def _nearest_triangles(self, x):
        """Exact nearest triangle and squared distance for points (P, 3).

        Candidates are the owners of the K nearest samples; a point whose
        best distance ``d`` exceeds ``d_K - eps`` is retried with a larger K,
        then with every sample within ``d + eps`` (module docstring).
        """
        best_d2 = np.empty(len(x))
        best_t = np.empty(len(x), dtype=np.int64)
        todo = np.arange(len(x))
        upper = None
        for k in _K_STAGES:
            if todo.size == 0:
                break
            k = min(k, self._search_tree().n)
            d2, tri, unsure = self._nearest_among_k(x[todo], k)
            best_d2[todo], best_t[todo] = d2, tri
            upper = np.sqrt(d2[unsure])
            todo = todo[unsure]
        if todo.size:
            best_d2[todo], best_t[todo] = self._nearest_by_ball(x[todo], upper)
        return best_d2, best_t

    def _nearest_among_k(self, x, k):
        d2_all = np.empty(len(x))
        t_all = np.empty(len(x), dtype=np.int64)
        unsure = np.zeros(len(x), dtype=bool)
        step = max(1, CHUNK // k)
        for s in range(0, len(x), step):
            xs = x[s:s + step]
            dist, idx = self._tree.query(xs, k=k, workers=_WORKERS)
            dist, idx = dist.reshape(len(xs), k), idx.reshape(len(xs), k)
            cand = np.sort(self._sample_owner[idx], axis=1)
            fresh = np.ones(cand.shape, dtype=bool)
            fresh[:, 1:] = cand[:, 1:] != cand[:, :-1]
            rows = np.nonzero(fresh)[0]
            d2 = np.full(cand.shape, np.inf)
            d2[fresh] = self._pair_sqdist(xs[rows], cand[fresh])
            j = np.argmin(d2, axis=1)
            r = np.arange(len(xs))
            d2_all[s:s + step], t_all[s:s + step] = d2[r, j], cand[r, j]
            if k < self._tree.n:
                unsure[s:s + step] = np.sqrt(d2[r, j]) > dist[:, -1] - self._sample_eps
        return d2_all, t_all, unsure

    def _nearest_by_ball(self, x, upper):
        """Exhaustive search over triangles with a sample within upper + eps."""
        radius = (upper + self._sample_eps) * (1 + 1e-12) + 1e-300
        lists = self._tree.query_ball_point(x, radius, workers=_WORKERS)
        counts = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
        samples = np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=counts.sum())
        point = np.repeat(np.arange(len(x)), counts)
        key = np.unique(point * len(self.triangles) + self._sample_owner[samples])
        point, tri = key // len(self.triangles), key % len(self.triangles)
        d2 = self._pair_sqdist(x[point], tri)
        order = np.lexsort((d2, point))
        first = order[np.r_[True, point[order][1:] != point[order][:-1]]]
        return d2[first], tri[first]

    def _closest_features(self, x, tri):
        """Closest points on the given triangles and their pseudonormals."""
        d = self._tri_cols[:, tri]
        ap = x.T - d[0:3]
        v, w, region = _closest_on_triangles(ap, d[3:6], d[6:9], *d[9:18])
        closest = d[0:3] + v * d[3:6] + w * d[6:9]
        t = self.triangles[tri]
        te = self._tri_edges[tri]
        normal = self._normals[tri]
        for code, k in ((1, 0), (2, 1), (3, 2)):
            m = region == code
            normal[m] = self._vertex_normals[t[m, k]]
        for code, k in ((4, 0), (5, 1), (6, 2)):
            m = region == code
            normal[m] = self._edge_normals[te[m, k]]
        return closest.T, normal

    def unsigned_distance(self, x):
        """Exact distance from each point (P, 3) to the union of the triangles."""
        x = validation.points3("x", x)
        return np.sqrt(self._nearest_triangles(x)[0])

