"""Input checks and clean-up of a triangle mesh, and its closed-manifold test.

``checked_mesh`` turns user input into ``(V, 3)`` float64 vertices and
``(T, 3)`` int64 indices or raises ``ValueError`` naming the argument.
``cleaned_mesh`` merges vertices with identical coordinates and drops
triangles whose area is zero to rounding: ``|ab x ac| <= 64 eps L^2`` with
``L`` the longest edge (the cross product of two edges of length ``<= L``
carries a rounding error of a few ``eps L^2``).

``is_closed_manifold`` holds when every directed edge ``v -> w`` has exactly
one twin ``w -> v`` (each edge shared by two triangles traversing it in
opposite directions: a consistently oriented surface without boundary) and
the corners around every vertex form a single fan (no two sheets pinched at
a vertex). It is the condition under which the pseudonormal sign rule of
Baerentzen and Aanaes holds (``mesh_sdf``). Self-intersections are not
detected.

``mean_thickness`` is ``2 V / S`` (volume over half the area): a slab's
thickness, two thirds of a sphere's radius. A grid of spacing ``h`` samples
the distance to a part thinner than about ``h`` on nodes that are all
outside it, and its interpolant loses that part.
"""

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..validation import ArgumentError

_ZERO_AREA = 64.0 * np.finfo(float).eps


def checked_mesh(vertices, triangles):
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ArgumentError(f"vertices must have shape (V, 3), got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise ArgumentError(f"vertices must be real numbers, got dtype {v.dtype}")
    v = v.astype(np.float64)
    if np.isnan(v).any():
        raise ArgumentError("vertices contains NaN")
    if np.isinf(v).any():
        raise ArgumentError("vertices contains infinite values")
    t = np.asarray(triangles)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ArgumentError(f"triangles must have shape (T, 3), got {t.shape}")
    if t.dtype == bool or not np.issubdtype(t.dtype, np.integer):
        raise ArgumentError(f"triangles must be integer vertex indices, got dtype {t.dtype}")
    t = t.astype(np.int64)
    bad = (t < 0) | (t >= len(v))
    if bad.any():
        index = int(t[bad][0])
        raise ArgumentError(f"triangles index {index} out of range for {len(v)} vertices")
    return v, t


def cleaned_mesh(v, t):
    """Merge coincident vertices; drop triangles of zero area (to rounding)."""
    unique, inverse = np.unique(v + 0.0, axis=0, return_inverse=True)
    t = inverse.reshape(-1)[t]
    a, b, c = unique[t[:, 0]], unique[t[:, 1]], unique[t[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.maximum.reduce([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)])
    keep = area2 > _ZERO_AREA * longest2
    if not keep.any():
        raise ArgumentError("triangles: mesh has no triangle with non-zero area")
    return unique, t[keep]


def directed_edges(t):
    """Directed edges ``(t[:, k], t[:, k+1])`` as (3T, 2), row ``3 i + k``."""
    return np.stack([t, np.roll(t, -1, axis=1)], axis=2).reshape(-1, 2)


def is_closed_manifold(t, n_vertices):
    """Every edge has exactly one twin and every vertex fan is one disk."""
    edges = directed_edges(t)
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


def mean_thickness(vertices, triangles):
    """``2 |V| / S`` of a closed mesh: ``V`` the volume it encloses (the sum of the
    signed volumes ``a . (b x c) / 6`` of its triangles' tetrahedra with the
    origin, by the divergence theorem) and ``S`` its area. 0 for a mesh of
    zero area."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    a, b, c = (v[t[:, k]] for k in range(3))
    # Corners relative to one vertex: the volume of a mesh far from the origin
    # then does not cancel large terms.
    a, b, c = (x - v[t[0, 0]] for x in (a, b, c))
    cross = np.cross(b - a, c - a)
    area = 0.5 * float(np.linalg.norm(cross, axis=1).sum())
    volume = abs(float(np.einsum("ij,ij->", a, np.cross(b, c)))) / 6.0
    return 2.0 * volume / area if area > 0.0 else 0.0
