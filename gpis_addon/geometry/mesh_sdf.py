"""Signed distance to a triangle mesh, sampled on a grid, as a GPIS mean.

``MeshSDF(vertices, triangles)`` turns a world-space triangle mesh into a
mean ``mu`` with ``mu < 0`` inside. Two functions are involved:

* the **exact signed distance** ``s(x) = sign(x) * d(x)``, where ``d`` is the
  Euclidean distance to the union of the triangles (``exact_value``);
* the **mean itself**: the trilinear interpolant ``I`` of the truncated
  distance ``clamp(s, -B, B)`` sampled on a regular grid covering the mesh's
  bounding box plus a margin (``value``, ``gradient``). The renderer evaluates
  the mean on the order of 1e8 times per image, so it must be a table lookup.

Everything the marcher relies on is stated for ``I``, not for ``s``: its
Lipschitz constant ``lipschitz`` is the exact one of the interpolant, and
``band_box`` contains every point where ``|I| <= width``. How far ``I`` is from
``s`` is measured, not assumed: ``measure_error`` samples points in the band
and records ``max |I - s|`` as ``interpolation_error``. For a smooth surface
of curvature radius ``rho`` it is about ``3 h^2 / (8 rho)`` (trilinear
interpolation of a C^2 function errs by at most ``sum_i h^2 max|f_ii| / 8``)
plus the kinks of the polyhedral distance at the mesh's edges.

Cost: ``value`` is 8 table look-ups and 7 linear interpolations per point
(~80 ns per point here); building takes about a second for 1e4 triangles on
a 128^3 grid (benchmark below).

Sign rules
----------
``pseudonormal``: on a closed, consistently oriented 2-manifold the sign of
``(x - c) . n_c`` is the sign of ``s`` (Baerentzen and Aanaes, 2005), where
``c`` is the closest point and ``n_c`` the angle-weighted pseudonormal of the
feature containing ``c``: the face normal, the sum of the two face normals of
an edge, or ``sum_t alpha_t n_t`` over the triangles at a vertex (``alpha_t``
is the triangle's angle at that vertex).

``winding``: the generalized winding number
``w(x) = (1 / 4 pi) sum_t Omega_t(x)`` (``Omega_t`` the signed solid angle of
triangle ``t`` seen from ``x``); ``x`` is inside where ``w(x) > 1/2``. It is
integer off the surface of a closed mesh (also when it self-intersects) and
degrades gracefully on open meshes. On an open mesh the set ``w = 1/2`` is a
sheet spanning each hole; ``s`` changes sign across it although ``d > 0``
there, so the mean jumps from ``+d`` to ``-d`` across one grid cell and its
Lipschitz constant grows accordingly (the value stays exact for the marcher,
it just makes the steps short near the sheet).

``auto`` picks ``pseudonormal`` when ``is_closed`` holds and ``winding``
otherwise. ``is_closed`` means: every edge is shared by exactly two triangles
that traverse it in opposite directions, and the triangles around every
vertex form a single fan. Self-intersections are not detected; pass
``sign="winding"`` for a closed mesh that intersects itself.

Mesh clean-up: vertices with identical coordinates are merged, and triangles
whose area is zero to rounding (``|ab x ac| <= 64 eps L^2``, ``L`` the longest
edge) are dropped.

Winding number without an O(T) sum per point
--------------------------------------------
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

Exact distance search (arbitrary points)
----------------------------------------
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

Grid construction
-----------------
Nodes are spaced ``h`` apart, ``resolution`` nodes along the longest axis of
the box ``AABB dilated by margin``, with ``margin = B + 2 h`` (so the whole
band lies inside the grid and every boundary node is at distance ``> B``).
Exact distances at the nodes within ``B`` of the mesh come from a scatter
over triangles: triangle ``t`` visits only the nodes of a prism over it that
provably contains every point whose nearest mesh point lies on ``t``
(``_normal_cone_angles``, ``_band_distances``), found column by column; on
smooth meshes each node is visited by O(1) triangles. The nodes it does not
reach are at distance ``> B`` and take the value ``+-B``. Their sign is
constant on each 6-connected component of such nodes (two neighbours ``h``
apart, both at distance ``> B >= 2 h``, are not separated by the surface) and
is the sign of the bordering band nodes (``pseudonormal``); under the
``winding`` rule, whose sign may change away from the surface, the winding
number is evaluated at every node, the crossing counts by one upward scan
per grid column and the curtain term at O(nodes x boundary edges).
Band nodes hold exactly ``clamp(exact_value(node), -B, B)``.
"""

import functools
import time
from fractions import Fraction
from itertools import chain
from types import SimpleNamespace

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .. import validation
from .means import Mean
from ..workers import effective_workers, executor_slots, ordered_map

SIGN_RULES = ("auto", "pseudonormal", "winding")

DEFAULT_RESOLUTION = 128
# Default truncation band, in grid spacings.
DEFAULT_BAND_CELLS = 6.0
# The band is never narrower than this many grid spacings (see the module
# docstring: the sign propagation needs B >= h).
MIN_BAND_CELLS = 2.0
# Margin beyond the band, in grid spacings.
MARGIN_CELLS = 2.0
MIN_RESOLUTION = 2 * int(DEFAULT_BAND_CELLS + MARGIN_CELLS) + 8

# Shewchuk's certified error bound for the 2D orientation determinant.
_CCW_ERRBOUND = (3.0 + 16.0 * np.finfo(float).eps / 2) * np.finfo(float).eps / 2
_ZERO_AREA = 64.0 * np.finfo(float).eps
_K_STAGES = (16, 64)
_CHUNK = 1 << 13
_WORKERS = 2
_MAX_SAMPLES = 4_000_000
_SCATTER_BUDGET = 1 << 18
_EVAL_CHUNK = 1 << 14
_LIPSCHITZ_SLAB = 16


# --------------------------------------------------------------------------
# Input checks and mesh clean-up


def _checked_mesh(vertices, triangles):
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise ValueError(f"vertices must be real numbers, got dtype {v.dtype}")
    v = v.astype(np.float64)
    if np.isnan(v).any():
        raise ValueError("vertices contains NaN")
    if np.isinf(v).any():
        raise ValueError("vertices contains infinite values")
    t = np.asarray(triangles)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"triangles must have shape (T, 3), got {t.shape}")
    if t.dtype == bool or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"triangles must be integer vertex indices, got dtype {t.dtype}")
    t = t.astype(np.int64)
    bad = (t < 0) | (t >= len(v))
    if bad.any():
        index = int(t[bad][0])
        raise ValueError(f"triangles index {index} out of range for {len(v)} vertices")
    return v, t


def _cleaned_mesh(v, t):
    """Merge coincident vertices; drop triangles of zero area (to rounding)."""
    unique, inverse = np.unique(v + 0.0, axis=0, return_inverse=True)
    t = inverse.reshape(-1)[t]
    a, b, c = unique[t[:, 0]], unique[t[:, 1]], unique[t[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.maximum.reduce([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)])
    keep = area2 > _ZERO_AREA * longest2
    if not keep.any():
        raise ValueError("triangles: mesh has no triangle with non-zero area")
    return unique, t[keep]


def _directed_edges(t):
    """Directed edges ``(t[:, k], t[:, k+1])`` as (3T, 2), row ``3 i + k``."""
    return np.stack([t, np.roll(t, -1, axis=1)], axis=2).reshape(-1, 2)


def _is_closed_manifold(t, n_vertices):
    """Every edge has exactly one twin and every vertex fan is one disk."""
    edges = _directed_edges(t)
    keys = edges[:, 0] * n_vertices + edges[:, 1]
    order = np.argsort(keys)
    sorted_keys = keys[order]
    if np.any(sorted_keys[1:] == sorted_keys[:-1]):
        return False
    twin_keys = edges[:, 1] * n_vertices + edges[:, 0]
    pos = np.minimum(np.searchsorted(sorted_keys, twin_keys), len(keys) - 1)
    if np.any(sorted_keys[pos] != twin_keys):
        return False
    twin = order[pos]
    # Corner 3i+k sits at vertex t[i, k] and leaves along edge 3i+k; the twin
    # edge (w -> v) ends at the same vertex in the neighbouring triangle, whose
    # corner there is the twin's successor in that triangle.
    end_corner = 3 * (twin // 3) + (twin % 3 + 1) % 3
    n = len(keys)
    graph = coo_matrix((np.ones(n), (np.arange(n), end_corner)), shape=(n, n))
    n_fans, _ = connected_components(graph, directed=False)
    return n_fans == len(np.unique(t))


# --------------------------------------------------------------------------
# Geometric kernels (component-major arrays: shape (3, N))


def _closest_on_triangles(ap, ab, ac, aa, bb, cc, gram, inv_gram, inv_aa, inv_cc, inv_bc2):
    """Closest point of each triangle ``a + v ab + w ac`` to ``p = a + ap``.

    Voronoi-region method with ``d1 = ab.ap``, ``d2 = ac.ap``; the other
    dot products follow from ``aa = |ab|^2, bb = ab.ac, cc = |ac|^2``.
    Returns ``(v, w, region)``, region 0 face, 1/2/3 vertex a/b/c,
    4/5/6 edge ab/bc/ca.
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
    return v, w, region


def _orient_sign(ax, ay, bx, by, px, py):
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
    unsure = np.flatnonzero(np.abs(det) <= _CCW_ERRBOUND * (np.abs(left) + np.abs(right)))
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
    doubt = np.flatnonzero((den < 0) & (np.abs(det) <= 8 * _CCW_ERRBOUND * na * nb))
    if doubt.size:
        p_i, e_i = np.unravel_index(doubt, det.shape)
        s = _orient_sign(a[0, e_i], a[1, e_i], b[0, e_i], b[1, e_i], x[0, p_i], x[1, p_i])
        det.flat[doubt] = s * np.maximum(np.abs(det.flat[doubt]), 1e-300)
    return 2.0 * np.arctan2(det, den)


def _expand_ranges(starts, counts):
    """Concatenation of ``arange(s, s + c)`` for each pair, and its owner."""
    counts = np.asarray(counts, dtype=np.int64)
    owner = np.repeat(np.arange(len(counts)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, np.repeat(starts, counts) + offsets


def _uv_triangles(n_u, n_v, wrap_u, wrap_v):
    """Two triangles per cell of an (n_u, n_v) vertex grid, CCW in (u, v)."""
    i, j = np.meshgrid(np.arange(n_u if wrap_u else n_u - 1), np.arange(n_v if wrap_v else n_v - 1), indexing="ij")
    i1, j1 = (i + 1) % n_u, (j + 1) % n_v
    p00, p10, p11, p01 = i * n_v + j, i1 * n_v + j, i1 * n_v + j1, i * n_v + j1
    tris = np.concatenate([np.stack([p00, p10, p11], -1), np.stack([p00, p11, p01], -1)])
    return tris.reshape(-1, 3)


# --------------------------------------------------------------------------
# Procedural meshes (outward-oriented)


def uv_sphere(radius=1.0, n_u=32, n_v=16, center=(0.0, 0.0, 0.0)):
    """Closed UV sphere: ``n_u`` segments, ``n_v`` rings (vertices on the sphere)."""
    u = 2 * np.pi * np.arange(n_u) / n_u
    v = np.pi * np.arange(1, n_v) / n_v
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = np.stack([np.cos(uu) * np.sin(vv), np.sin(uu) * np.sin(vv), np.cos(vv)], -1).reshape(-1, 3)
    verts = np.concatenate([ring, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]]) * radius + center
    north, south, m = len(ring), len(ring) + 1, n_v - 1
    # (u, v) -> (x, y, z) reverses orientation (v grows southwards), so
    # the grid triangles are flipped to face outwards.
    body = _uv_triangles(n_u, m, True, False)[:, ::-1]
    i = np.arange(n_u)
    i1 = (i + 1) % n_u
    caps = np.concatenate([
        np.stack([np.full(n_u, north), i * m, i1 * m], -1),
        np.stack([np.full(n_u, south), i1 * m + m - 1, i * m + m - 1], -1),
    ])
    return verts, np.concatenate([body, caps])


def open_hemisphere(radius=1.0, n_u=32, n_v=8):
    """Upper half of a UV sphere (``z >= 0``), open along the equator."""
    u = 2 * np.pi * np.arange(n_u) / n_u
    v = 0.5 * np.pi * np.arange(1, n_v + 1) / n_v
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = np.stack([np.cos(uu) * np.sin(vv), np.sin(uu) * np.sin(vv), np.cos(vv)], -1).reshape(-1, 3)
    ring[:, 2] = np.where(np.arange(len(ring)) % n_v == n_v - 1, 0.0, ring[:, 2])
    verts = np.concatenate([ring, [[0.0, 0.0, 1.0]]]) * radius
    north, i = len(ring), np.arange(n_u)
    body = _uv_triangles(n_u, n_v, True, False)[:, ::-1]
    cap = np.stack([np.full(n_u, north), i * n_v, ((i + 1) % n_u) * n_v], -1)
    return verts, np.concatenate([body, cap])


def torus(major_radius=1.0, minor_radius=0.35, n_u=48, n_v=24, u_span=2 * np.pi):
    """Torus around the z axis; ``u_span < 2 pi`` leaves it open (a bent tube)."""
    closed = u_span >= 2 * np.pi
    n_cols = n_u if closed else n_u + 1
    u = u_span * np.arange(n_cols) / n_u
    v = 2 * np.pi * np.arange(n_v) / n_v
    uu, vv = np.meshgrid(u, v, indexing="ij")
    rho = major_radius + minor_radius * np.cos(vv)
    verts = np.stack([rho * np.cos(uu), rho * np.sin(uu), minor_radius * np.sin(vv)], -1).reshape(-1, 3)
    return verts, _uv_triangles(n_cols, n_v, closed, True)


def notched_cube(size=2.0, subdivisions=1, center=(0.0, 0.0, 0.0)):
    """Cube ``[-s/2, s/2]^3`` minus its ``+x +y +z`` octant (a concave notch).

    Built from the boundary faces of a 2x2x2 voxel block with one voxel
    removed; each face is split into ``subdivisions^2`` quads.
    """
    filled = np.ones((2, 2, 2), dtype=bool)
    filled[1, 1, 1] = False
    n = subdivisions
    grid = np.arange(n + 1)
    quads = []
    for axis in range(3):
        b, c = (axis + 1) % 3, (axis + 2) % 3
        for cell in np.argwhere(filled):
            for side in (0, 1):
                nb = cell.copy()
                nb[axis] += 1 if side else -1
                if 0 <= nb[axis] < 2 and filled[tuple(nb)]:
                    continue
                gb, gc = np.meshgrid(grid, grid, indexing="ij")
                pts = np.zeros(gb.shape + (3,), dtype=np.int64)
                pts[..., axis] = (cell[axis] + side) * n
                pts[..., b] = cell[b] * n + gb
                pts[..., c] = cell[c] * n + gc
                p00, p10, p11, p01 = pts[:-1, :-1], pts[1:, :-1], pts[1:, 1:], pts[:-1, 1:]
                quad = np.stack([p00, p10, p11, p01], -2).reshape(-1, 4, 3)
                quads.append(quad if side else quad[:, ::-1])
    quads = np.concatenate(quads)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).reshape(-1, 3)
    verts = tris.astype(np.float64) * (size / (2 * n)) - size / 2 + np.asarray(center, dtype=float)
    return verts, np.arange(len(verts)).reshape(-1, 3)


# --------------------------------------------------------------------------


class MeshSDF(Mean):
    """Trilinearly interpolated, truncated signed distance to a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float, world space.
    triangles : (T, 3) int, indices into ``vertices``; the winding
        ``(a, b, c)`` with normal ``(b - a) x (c - a)`` points outwards.
    resolution : grid nodes along the longest axis of the grid box.
    sign : ``"auto"``, ``"pseudonormal"`` or ``"winding"`` (module docstring).
    band : truncation half-width ``B``: the sampled values are
        ``clamp(s, -B, B)``. Default ``6 h``; never less than ``2 h``.
        Truncation replaces ``s`` by ``+-B`` only where ``|s| > B``, so it
        cannot create or remove zeros of the mean; as long as ``B`` exceeds
        the band the marcher samples (``Q_eta sigma`` plus its step margin),
        the truncated mean still certifies every long-range step there, so
        where ``f`` can cross zero is unchanged.
    workers : processes that compute the distances of the band nodes side by
        side (``gpis_addon.workers``); the grid does not depend on it.
    executor : a ``concurrent.futures.Executor`` or a Dask client that
        computes them instead, in ``max(workers, its slots)`` parts.

    Outside the grid box ``G`` (``x_G`` the closest point of ``G``):
    ``mu(x) = max(I(x_G), b + |x - x_G|)`` with ``b`` the smallest node value
    on the boundary of ``G`` (``b = B`` for closed meshes, whose boundary
    nodes are all at distance ``>= B + 2 h``). This is continuous (on the
    boundary ``I >= b``), positive when ``b > 0``, grows linearly far away,
    and is Lipschitz with ``max(L_I, 1)``: ``x -> x_G`` is 1-Lipschitz, the
    maximum of Lipschitz functions keeps the larger constant, and a segment
    crossing the boundary splits into pieces of each kind.

    Attributes
    ----------
    lipschitz : exact Lipschitz constant of the mean, ``max(L_I, 1)``.
    grid_lipschitz : ``L_I``, the Lipschitz constant of the interpolant.
    is_closed, sign_rule, band, spacing (``h``), origin, shape, margin.
    box : ``(lo, hi)`` corners of the grid box; lo, hi : the mesh's bounding box.
    vertices, triangles : the cleaned mesh (merged vertices, no zero-area
        triangles).
    interpolation_error : ``None`` until ``measure_error`` runs.
    build_seconds : wall time of the construction.
    """

    def __init__(self, vertices, triangles, resolution=DEFAULT_RESOLUTION, sign="auto", band=None,
                 workers=1, executor=None):
        started = time.perf_counter()
        resolution = validation.positive_int("resolution", resolution, minimum=MIN_RESOLUTION)
        workers = effective_workers(workers)
        if sign not in SIGN_RULES:
            raise ValueError(f"sign must be one of {SIGN_RULES}, got {sign!r}")
        band = None if band is None else validation.positive_scalar("band", band)
        v, t = _cleaned_mesh(*_checked_mesh(vertices, triangles))
        self.vertices, self.triangles = v, t
        self.is_closed = _is_closed_manifold(t, len(v))
        if sign == "pseudonormal" and not self.is_closed:
            raise ValueError("sign 'pseudonormal' needs a closed mesh (is_closed is False); use 'winding'")
        if sign == "auto":
            sign = "pseudonormal" if self.is_closed else "winding"
        self.sign_rule = sign
        self._prepare_triangles()
        self._prepare_pseudonormals()
        self._prepare_boundary()
        self._layout_grid(resolution, band)
        self._tree = None
        if executor is not None:
            workers = max(workers, executor_slots(executor))
        self._grid = self._sample_grid(workers, executor)
        self._flat = self._grid.reshape(-1)
        self.grid_lipschitz = self._grid_lipschitz()
        self.lipschitz = max(self.grid_lipschitz, 1.0)
        faces = np.concatenate([self._grid[[0, -1]].ravel(), self._grid[:, [0, -1]].ravel(),
                                self._grid[:, :, [0, -1]].ravel()])
        self._boundary_min = float(faces.min())
        self.interpolation_error = None
        self.build_seconds = time.perf_counter() - started

    # ---------------------------------------------------------------- setup

    def _prepare_triangles(self):
        v, t = self.vertices, self.triangles
        a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        ab, ac, bc = b - a, c - a, c - b
        aa, bb, cc = (ab * ab).sum(1), (ab * ac).sum(1), (ac * ac).sum(1)
        gram = aa * cc - bb * bb
        # Per-triangle data for the distance kernel, one row per triangle.
        self._tri_cols = np.ascontiguousarray(np.column_stack([
            a, ab, ac, aa, bb, cc, gram, 1.0 / gram, 1.0 / aa, 1.0 / cc, 1.0 / (bc * bc).sum(1),
        ]).T)
        normal = np.cross(ab, ac)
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
        edges = _directed_edges(t)
        keys = np.sort(edges, axis=1)
        keys = keys[:, 0] * len(v) + keys[:, 1]
        _, edge_id = np.unique(keys, return_inverse=True)
        self._tri_edges = edge_id.reshape(-1, 3)
        n_edges = edge_id.max() + 1
        face_of_edge = np.repeat(np.arange(len(t)), 3)
        self._edge_normals = np.stack([
            np.bincount(edge_id, weights=n[face_of_edge, j], minlength=n_edges) for j in range(3)
        ], axis=1)

    def _prepare_boundary(self):
        """Boundary 1-chain: net multiplicity of each undirected edge."""
        edges = _directed_edges(self.triangles)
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

    def _layout_grid(self, resolution, band):
        extent = float((self.hi - self.lo).max())
        free = resolution - 1 - 2 * MARGIN_CELLS
        if band is None:
            h = extent / (free - 2 * DEFAULT_BAND_CELLS)
            band = DEFAULT_BAND_CELLS * h
        else:
            h = (extent + 2 * band) / free
            if band < MIN_BAND_CELLS * h:
                h = extent / (free - 2 * MIN_BAND_CELLS)
                band = MIN_BAND_CELLS * h
        self.spacing, self.band = h, float(band)
        self.margin = self.band + MARGIN_CELLS * h
        size = (self.hi - self.lo) + 2 * self.margin
        shape = np.ceil(size / h - 1e-9).astype(np.int64) + 1
        shape[np.argmax(size)] = resolution
        self.shape = tuple(int(s) for s in shape)
        self.origin = 0.5 * (self.lo + self.hi) - 0.5 * (shape - 1) * h
        self._axes = [self.origin[k] + h * np.arange(shape[k]) for k in range(3)]
        self.box = (self.origin.copy(), self.origin + (shape - 1) * h)

    # --------------------------------------------------------- exact values

    def _pair_sqdist(self, points, tri):
        """Squared distances between ``points[i]`` (P, 3) and triangle ``tri[i]``."""
        out = np.empty(len(tri))
        for s in range(0, len(tri), _CHUNK):
            d = self._tri_cols[:, tri[s:s + _CHUNK]]
            ap = points[s:s + _CHUNK].T - d[0:3]
            ab, ac = d[3:6], d[6:9]
            v, w, _ = _closest_on_triangles(ap, ab, ac, *d[9:17])
            r = ap - v * ab - w * ac
            out[s:s + _CHUNK] = (r * r).sum(0)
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
        step = max(1, _CHUNK // k)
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
        v, w, region = _closest_on_triangles(ap, d[3:6], d[6:9], *d[9:17])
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

    def winding_number(self, x):
        """Generalized winding number at each point (P, 3) (module docstring)."""
        x = validation.points3("x", x)
        hits = self._vertical_crossings(x[:, 0], x[:, 1], cell=None)
        line, z, s = hits
        up = z > x[line, 2]
        count = np.bincount(line[up], weights=s[up], minlength=len(x))
        return count - self._curtain_winding(x)

    def exact_value(self, x):
        """Exact signed distance (P, 3) -> (P,), with the sign rule of the mesh."""
        x = validation.points3("x", x)
        d2, tri = self._nearest_triangles(x)
        d = np.sqrt(d2)
        if self.sign_rule == "pseudonormal":
            closest, normal = self._closest_features(x, tri)
            inside = ((x - closest) * normal).sum(1) < 0
        else:
            inside = self.winding_number(x) > 0.5
        return np.where(inside, -d, d)

    # ------------------------------------------------------ winding number

    def _curtain_winding(self, x):
        """``(1 / 4 pi) sum_e m_e Omega_e(x)`` over the boundary edges."""
        out = np.zeros(len(x))
        n_e = self._boundary_mult.size
        if n_e == 0:
            return out
        step = max(1, (1 << 15) // n_e)
        for s in range(0, len(x), step):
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
        tri, local = _expand_ranges(np.zeros(len(nx), dtype=np.int64), nx * ny)
        cells = (ix0[tri] + local // ny[tri]) * ncy + iy0[tri] + local % ny[tri]
        owner, slot = _expand_ranges(cell_start[cells], per_cell[cells])
        tri, line = tri[owner], order[slot]
        inside_box = ((px[line] >= tmin[tri, 0]) & (px[line] <= tmax[tri, 0])
                      & (py[line] >= tmin[tri, 1]) & (py[line] <= tmax[tri, 1]))
        tri, line = tri[inside_box], line[inside_box]
        lines, zs, signs = [], [], []
        for s in range(0, len(tri), 4 * _CHUNK):
            t, ln = tri[s:s + 4 * _CHUNK], line[s:s + 4 * _CHUNK]
            q = p[t]
            x, y = px[ln], py[ln]
            s0 = _orient_sign(q[:, 0, 0], q[:, 0, 1], q[:, 1, 0], q[:, 1, 1], x, y)
            s1 = _orient_sign(q[:, 1, 0], q[:, 1, 1], q[:, 2, 0], q[:, 2, 1], x, y)
            s2 = _orient_sign(q[:, 2, 0], q[:, 2, 1], q[:, 0, 0], q[:, 0, 1], x, y)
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

    def _grid_winding(self):
        """Winding number at every grid node: one upward scan per column."""
        nx, ny, nz = self.shape
        gx, gy = np.meshgrid(self._axes[0], self._axes[1], indexing="ij")
        line, z, s = self._vertical_crossings(gx.ravel(), gy.ravel(), cell=self.spacing)
        # Nodes strictly below a crossing count it: bin at the highest such node.
        below = np.searchsorted(self._axes[2], z, side="left") - 1
        ok = below >= 0
        acc = np.bincount(line[ok] * nz + below[ok], weights=s[ok], minlength=nx * ny * nz)
        count = np.cumsum(acc.reshape(nx * ny, nz)[:, ::-1], axis=1)[:, ::-1].reshape(self.shape)
        if self._boundary_mult.size:
            nodes = self._node_points(np.arange(count.size))
            count = count - self._curtain_winding(nodes).reshape(self.shape)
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
        edges = np.unique(np.sort(_directed_edges(t), axis=1), axis=0)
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

    def _band_distances(self, workers, executor=None):
        """Exact squared distance and nearest triangle at every node within B.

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
        """
        h, B = self.spacing, self.band
        shape = np.asarray(self.shape)
        p = self._corners
        n = self._normals
        centre = p.mean(axis=1)
        reach = (np.linalg.norm(p - centre[:, None], axis=2).max(1) + B) ** 2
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
        ends = np.cumsum(columns)
        setup = SimpleNamespace(shape=shape, h=h, lo=lo, hi=hi, span=span, columns=columns,
                                ends=ends, box_lo=box_lo, box_hi=box_hi, n=n, plane=plane,
                                out=out, offset=offset, band=B + slack, centre=centre,
                                reach=reach)
        scatter = functools.partial(self._scatter_part, setup)
        # Triangles in contiguous parts of equal work, one per worker; a node's
        # nearest triangle is the last one reaching its minimum, in any split.
        parts = np.searchsorted(ends, ends[-1] * np.arange(1, workers) / workers, side="right")
        bounds = np.concatenate([[0], parts, [len(columns)]]).astype(int)
        best = nearest = None
        for part_best, part_nearest in ordered_map(scatter, zip(bounds[:-1], bounds[1:]), workers,
                                                   executor=executor):
            if best is None:
                best, nearest = part_best, part_nearest
                continue
            later = part_best <= best
            best = np.where(later, part_best, best)
            nearest = np.where(later, part_nearest, nearest)
        return best, nearest

    def _scatter_part(self, setup, part):
        """Node minima (squared distance, nearest triangle) over the triangles
        ``part = (first, stop)`` (``setup``: the prisms of ``_band_distances``)."""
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
            tri, local = _expand_ranges(np.zeros(last - first, dtype=np.int64), columns[first:last])
            tri += first
            i = lo[tri, 0] + local // span[tri, 1]
            j = lo[tri, 1] + local % span[tri, 1]
            x, y = self._axes[0][i], self._axes[1][j]
            z_lo, z_hi, empty = self._prism_column(tri, x, y, box_lo[tri, 2], box_hi[tri, 2],
                                                   n, plane, out, offset, setup.band)
            k0 = np.maximum(np.ceil((z_lo - self.origin[2]) / h), lo[tri, 2]).astype(np.int64)
            k1 = np.minimum(np.floor((z_hi - self.origin[2]) / h), hi[tri, 2]).astype(np.int64)
            height = np.where(empty, 0, np.maximum(k1 - k0 + 1, 0))
            col, k = _expand_ranges(k0, height)
            tri, i, j = tri[col], i[col], j[col]
            x = np.column_stack([self._axes[0][i], self._axes[1][j], self._axes[2][k]])
            c = centre[tri]
            keep = ((x[:, 0] - c[:, 0]) ** 2 + (x[:, 1] - c[:, 1]) ** 2 + (x[:, 2] - c[:, 2]) ** 2) <= reach[tri]
            tri, x = tri[keep], x[keep]
            node = ((i[keep] * shape[1]) + j[keep]) * shape[2] + k[keep]
            d2 = self._pair_sqdist(x, tri)
            np.minimum.at(best, node, d2)
            won = d2 <= best[node]
            nearest[node[won]] = tri[won]
            first = last
        return best, nearest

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

    def _sample_grid(self, workers, executor=None):
        B = self.band
        best, nearest = self._band_distances(workers, executor)
        band = best <= B * B
        flat = np.flatnonzero(band)
        values = np.empty(self.shape)
        d = np.sqrt(best[flat])
        if self.sign_rule == "winding":
            inside = self._grid_winding() > 0.5
            values[...] = np.where(inside, -B, B)
            values.flat[flat] = np.clip(np.where(inside.flat[flat], -d, d), -B, B)
            return values
        nodes = self._node_points(flat)
        closest, normal = self._closest_features(nodes, nearest[flat])
        inside_band = ((nodes - closest) * normal).sum(1) < 0
        values.flat[flat] = np.clip(np.where(inside_band, -d, d), -B, B)
        cand = band.reshape(self.shape)
        labels, n_labels = ndimage.label(~cand)
        votes = np.zeros(n_labels + 1)
        sign = np.sign(values)
        for axis in range(3):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            lo, hi = tuple(lo), tuple(hi)
            for far, near in ((lo, hi), (hi, lo)):
                m = (labels[far] > 0) & cand[near]
                votes += np.bincount(labels[far][m], weights=sign[near][m], minlength=n_labels + 1)
        far_sign = np.where(votes < 0, -1.0, 1.0)
        values[~cand] = B * far_sign[labels[~cand]]
        return values

    def _grid_lipschitz(self):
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
        meeting at the corner.
        """
        g = self._grid
        best = 0.0
        for s in range(0, g.shape[0] - 1, _LIPSCHITZ_SLAB):
            slab = g[s:s + _LIPSCHITZ_SLAB + 1]
            dx2, dy2, dz2 = np.diff(slab, axis=0) ** 2, np.diff(slab, axis=1) ** 2, np.diff(slab, axis=2) ** 2
            nx, ny, nz = dx2.shape[0], dy2.shape[1], dz2.shape[2]
            for a, b, c in np.ndindex(2, 2, 2):
                corner = (dx2[:, b:b + ny, c:c + nz] + dy2[a:a + nx, :, c:c + nz]
                          + dz2[a:a + nx, b:b + ny, :])
                best = max(best, float(corner.max()))
        return float(np.sqrt(best)) / self.spacing

    # ------------------------------------------------------------ the mean

    def _locate(self, x):
        """Cell corner flat index, fractions, and the offset ``x - x_G``."""
        x = np.asarray(x, dtype=np.float64)
        q = np.clip(x, self.box[0], self.box[1])
        upper = np.asarray(self.shape) - 1
        t = np.clip((q - self.origin) / self.spacing, 0.0, upper)
        i = np.minimum(t.astype(np.int64), upper - 1)
        frac = t - i
        base = (i[:, 0] * self.shape[1] + i[:, 1]) * self.shape[2] + i[:, 2]
        return base, frac, x - q

    @staticmethod
    def _norm(o):
        """Euclidean norm of rows, without overflow for huge coordinates."""
        return np.hypot(np.hypot(o[:, 0], o[:, 1]), o[:, 2])

    def _corner_values(self, base):
        ny, nz = self.shape[1], self.shape[2]
        g = self._flat
        sy, sx = nz, ny * nz
        return [np.take(g, base + off) for off in (0, 1, sy, sy + 1, sx, sx + 1, sx + sy, sx + sy + 1)]

    def value(self, x):
        """The mean at points (P, 3): the trilinear interpolant inside the grid
        box, ``max(I(x_G), b + |x - x_G|)`` outside. Points must be finite."""
        x = np.asarray(x, dtype=np.float64)
        val = np.empty(len(x))
        for s in range(0, len(x), _EVAL_CHUNK):
            val[s:s + _EVAL_CHUNK] = self._value_chunk(x[s:s + _EVAL_CHUNK])
        return val

    def _value_chunk(self, x):
        (lo0, lo1, lo2), (hi0, hi1, hi2) = self.box
        n0, n1, n2 = self.shape
        inv_h = 1.0 / self.spacing
        x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
        q0, q1, q2 = np.clip(x0, lo0, hi0), np.clip(x1, lo1, hi1), np.clip(x2, lo2, hi2)
        t0, t1, t2 = (q0 - lo0) * inv_h, (q1 - lo1) * inv_h, (q2 - lo2) * inv_h
        i0 = np.minimum(t0.astype(np.int64), n0 - 2)
        i1 = np.minimum(t1.astype(np.int64), n1 - 2)
        i2 = np.minimum(t2.astype(np.int64), n2 - 2)
        u, v, w = t0 - i0, t1 - i1, t2 - i2
        base = (i0 * n1 + i1) * n2 + i2
        g, sy, sx = self._flat, n2, n1 * n2
        c000, c001 = g.take(base), g.take(base + 1)
        c010, c011 = g.take(base + sy), g.take(base + (sy + 1))
        c100, c101 = g.take(base + sx), g.take(base + (sx + 1))
        c110, c111 = g.take(base + (sx + sy)), g.take(base + (sx + sy + 1))
        c00 = c000 + w * (c001 - c000)
        c01 = c010 + w * (c011 - c010)
        c10 = c100 + w * (c101 - c100)
        c11 = c110 + w * (c111 - c110)
        c0 = c00 + v * (c01 - c00)
        val = c0 + u * (c10 + v * (c11 - c10) - c0)
        outside = np.flatnonzero((q0 != x0) | (q1 != x1) | (q2 != x2))
        if outside.size:
            o = x[outside] - np.column_stack([q0[outside], q1[outside], q2[outside]])
            val[outside] = np.maximum(val[outside], self._boundary_min + self._norm(o))
        return val

    def gradient(self, x):
        """Gradient of ``value`` (one-sided on cell faces and kinks)."""
        base, f, out = self._locate(x)
        c000, c001, c010, c011, c100, c101, c110, c111 = self._corner_values(base)
        u, v, w = f[:, 0], f[:, 1], f[:, 2]
        du = ((c100 - c000) * (1 - v) * (1 - w) + (c110 - c010) * v * (1 - w)
              + (c101 - c001) * (1 - v) * w + (c111 - c011) * v * w)
        dv = ((c010 - c000) * (1 - u) * (1 - w) + (c110 - c100) * u * (1 - w)
              + (c011 - c001) * (1 - u) * w + (c111 - c101) * u * w)
        dw = ((c001 - c000) * (1 - u) * (1 - v) + (c101 - c100) * u * (1 - v)
              + (c011 - c010) * (1 - u) * v + (c111 - c110) * u * v)
        grad = np.column_stack([du, dv, dw]) / self.spacing
        outside = np.flatnonzero(np.any(out != 0, axis=1))
        if outside.size:
            o = out[outside]
            dist = self._norm(o)
            g_in = np.where(o != 0, 0.0, grad[outside])
            inner = self.value(np.asarray(x, dtype=np.float64)[outside] - o)
            radial = self._boundary_min + dist > inner
            grad[outside] = np.where(radial[:, None], o / dist[:, None], g_in)
        return grad

    def band_box(self, width):
        """Box containing every point with ``|mu(x)| <= width``.

        Inside the grid box, the interpolant on a cell lies between the
        smallest and largest of its 8 node values, so ``|I| <= width`` only
        on cells having a node ``<= width`` and a node ``>= -width``: the box
        is the bounding box of those cells. Outside, ``mu >= b + dist`` with
        ``b`` the smallest boundary value, which adds the grid box dilated by
        ``width - b`` when ``width >= b``.
        """
        width = validation.finite_scalar("width", width)
        if width < 0:
            raise ValueError(f"width must be non-negative, got {width!r}")
        g = self._grid
        lo_node, hi_node = g <= width, g >= -width
        lo_cell = np.zeros(tuple(n - 1 for n in self.shape), dtype=bool)
        hi_cell = np.zeros_like(lo_cell)
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    sl = (slice(a, a + lo_cell.shape[0]), slice(b, b + lo_cell.shape[1]),
                          slice(c, c + lo_cell.shape[2]))
                    lo_cell |= lo_node[sl]
                    hi_cell |= hi_node[sl]
        cells = lo_cell & hi_cell
        boxes = []
        if cells.any():
            idx = [np.flatnonzero(cells.any(axis=tuple(j for j in range(3) if j != k))) for k in range(3)]
            lo = self.origin + self.spacing * np.array([i[0] for i in idx])
            hi = self.origin + self.spacing * np.array([i[-1] + 1 for i in idx])
            boxes.append((lo, hi))
        if width >= self._boundary_min:
            grow = width - self._boundary_min
            boxes.append((self.box[0] - grow, self.box[1] + grow))
        if not boxes:
            return self.lo.copy(), self.lo.copy()
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    # -------------------------------------------------------- measurement

    def sample_band(self, n_points, seed=0):
        """Random points within ``B - sqrt(3) h`` of the mesh: a uniform point of
        the surface plus a uniform offset in the ball of that radius. Every
        corner of their cells is within ``B``, so truncation is inactive there."""
        n_points = validation.positive_int("n_points", n_points)
        rng = np.random.default_rng(seed)
        p = self._corners
        area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        tri = rng.choice(len(area), size=n_points, p=area / area.sum())
        r1, r2 = rng.random(n_points), rng.random(n_points)
        flip = r1 + r2 > 1
        r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
        surface = p[tri, 0] + r1[:, None] * (p[tri, 1] - p[tri, 0]) + r2[:, None] * (p[tri, 2] - p[tri, 0])
        direction = rng.normal(size=(n_points, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        reach = self.band - np.sqrt(3) * self.spacing
        radius = reach * rng.random(n_points) ** (1 / 3)
        return surface + radius[:, None] * direction

    def measure_error(self, n_points=20000, seed=0):
        """Measure ``max |I(x) - s(x)|`` over ``sample_band(n_points, seed)``.

        Stores and returns it as ``interpolation_error``: the error of
        interpolating the exact distance, away from the truncation kink at
        ``|s| = B`` (where clamping alone costs up to ~0.2 h). On an open mesh
        the sample reaches the ``w = 1/2`` sheet at the holes' rims, where the
        mean jumps by design, and the figure reflects that jump.
        """
        x = self.sample_band(n_points, seed)
        self.interpolation_error = float(np.max(np.abs(self.value(x) - self.exact_value(x))))
        return self.interpolation_error


# --------------------------------------------------------------------------


def benchmark():
    """Print build time, evaluation cost, Lipschitz constant and error.

    ``python -c "from gpis_addon.geometry.mesh_sdf import benchmark; benchmark()"``
    (or run this file). Evaluation is timed on 1e6 uniform
    random points of the grid box (the cache-unfriendly case); the error is
    ``measure_error(20000)``.
    """
    cases = [
        ("UV sphere", uv_sphere(1.0, 100, 51)),
        ("UV sphere", uv_sphere(1.0, 316, 159)),
        ("torus", torus(1.0, 0.35, 100, 50)),
        ("torus", torus(1.0, 0.35, 316, 158)),
        ("open bent tube", torus(1.0, 0.35, 100, 50, u_span=1.5 * np.pi)),
    ]
    rng = np.random.default_rng(1)
    print(f"{'mesh':<16}{'triangles':>10}{'grid':>14}{'sign':>13}{'build s':>9}{'cpu s':>7}"
          f"{'ns/point':>10}{'Lipschitz':>11}{'max err':>10}{'err/h':>7}")
    for name, (v, t) in cases:
        cpu = time.process_time()
        sdf = MeshSDF(v, t)
        cpu = time.process_time() - cpu
        x = rng.uniform(sdf.box[0], sdf.box[1], size=(1_000_000, 3))
        sdf.value(x[:1000])
        started = time.perf_counter()
        sdf.value(x)
        ns = (time.perf_counter() - started) * 1e9 / len(x)
        err = sdf.measure_error(20000, seed=0)
        grid = "x".join(str(n) for n in sdf.shape)
        print(f"{name:<16}{len(sdf.triangles):>10}{grid:>14}{sdf.sign_rule:>13}{sdf.build_seconds:>9.2f}"
              f"{cpu:>7.2f}{ns:>10.0f}{sdf.lipschitz:>11.4f}{err:>10.2e}{err / sdf.spacing:>7.3f}")


if __name__ == "__main__":
    benchmark()
