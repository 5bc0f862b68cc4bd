"""Distances to meshes with slivers: triangles of non-zero area to rounding
that mesh clean-up keeps, whose angle at a vertex is so small (or so close to
pi) that the Gram determinant ``|ab|^2 |ac|^2 - (ab . ac)^2`` cancels to zero.

The reference is a brute-force distance in exact rational arithmetic over
every triangle: the plane distance when the point projects inside, the
nearest of the three edges otherwise. The tolerance is the bound the module
states for flat triangles, ``L sin A`` (``L`` the longest edge, ``A`` the
angle at the first vertex), plus round-off of the well-shaped ones.
Warnings are errors here: the setup used to divide by the zero determinant.
"""

from fractions import Fraction

import numpy as np
import pytest

from gpis_addon.geometry import triangle_distance
from gpis_addon.geometry.mesh_sdf import MeshSDF

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

TETRAHEDRON = np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], dtype=float)
FACES = np.array([(0, 2, 1), (0, 1, 3), (1, 2, 3), (0, 3, 2)])


def split_bottom(offset):
    """The tetrahedron with its bottom face split at ``m = (0.5, offset, 0)``,
    next to the edge from vertex 0 to 1: the sliver ``(0, m, 1)`` has an angle
    near pi at ``m``; the solid is the same up to ``offset``."""
    vertices = np.vstack([TETRAHEDRON, [(0.5, offset, 0.0)]])
    faces = np.array([(0, 2, 4), (4, 2, 1), (0, 4, 1), (0, 1, 3), (1, 2, 3), (0, 3, 2)])
    return vertices, faces


def fan_with_needle(offset):
    """An open fan whose last triangle is a needle: its vertex 0 sees the
    opposite edge under an angle of about ``offset``."""
    vertices = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0.2), (1, offset, 0.0)], dtype=float)
    faces = np.array([(0, 1, 2), (0, 2, 3), (0, 4, 1)])
    return vertices, faces


def _sub(p, q):
    return [p[i] - q[i] for i in range(3)]


def _dot(p, q):
    return sum(p[i] * q[i] for i in range(3))


def _cross(p, q):
    return [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]]


def exact_squared_distance(point, corners):
    """Squared distance from ``point`` to a triangle, exactly (Fractions)."""
    n = _cross(_sub(corners[1], corners[0]), _sub(corners[2], corners[0]))
    nn = _dot(n, n)
    if nn > 0 and all(_dot(_cross(_sub(corners[(k + 1) % 3], corners[k]), _sub(point, corners[k])), n) >= 0
                      for k in range(3)):
        ap = _sub(point, corners[0])
        return _dot(ap, n) ** 2 / nn
    best = None
    for k in range(3):
        a, b = corners[k], corners[(k + 1) % 3]
        ab, ap = _sub(b, a), _sub(point, a)
        s = min(max(_dot(ap, ab) / _dot(ab, ab), Fraction(0)), Fraction(1))
        r = [ap[i] - s * ab[i] for i in range(3)]
        d2 = _dot(r, r)
        best = d2 if best is None else min(best, d2)
    return best


def brute_force_distance(points, vertices, faces):
    exact = [[Fraction(float(c)) for c in v] for v in vertices]
    out = []
    for p in points:
        q = [Fraction(float(c)) for c in p]
        out.append(min(exact_squared_distance(q, [exact[i] for i in face]) for face in faces))
    return np.sqrt(np.array([float(d) for d in out]))


def flat_bound(vertices, faces):
    """``max L sin A`` over the flat triangles (``sin^2 A <= FLAT``), else 0."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    ab, ac = b - a, c - a
    aa, cc = (ab * ab).sum(1), (ac * ac).sum(1)
    sin2 = (np.cross(ab, ac) ** 2).sum(1) / (aa * cc)
    longest = np.sqrt(np.maximum.reduce([aa, cc, ((c - b) ** 2).sum(1)]))
    flat = sin2 <= triangle_distance.FLAT
    return float(np.max(longest[flat] * np.sqrt(sin2[flat]), initial=0.0)), int(flat.sum())


def probe_points(seed, near):
    rng = np.random.default_rng(seed)
    spread = rng.uniform(-0.4, 1.4, size=(120, 3))
    close = np.asarray(near) + rng.normal(scale=1e-3, size=(60, 3))
    return np.vstack([spread, close])


@pytest.mark.parametrize("offset", [1e-9, 1e-13])
@pytest.mark.parametrize("mesh", [split_bottom, fan_with_needle])
def test_slivers_give_the_brute_force_distance(mesh, offset):
    vertices, faces = mesh(offset)
    sdf = MeshSDF(vertices, faces, resolution=24)
    bound, n_flat = flat_bound(sdf.vertices, sdf.triangles)
    assert n_flat >= 1, "the case has a flat triangle that clean-up kept"
    points = probe_points(1, vertices[-1])
    error = np.abs(sdf.unsigned_distance(points) - brute_force_distance(points, sdf.vertices,
                                                                       sdf.triangles))
    print(f"{mesh.__name__} {offset:g}: largest error {error.max():.2e}, bound {bound:.2e}")
    assert np.all(np.isfinite(error))
    assert error.max() <= bound + 1e-14


@pytest.mark.parametrize("offset", [1e-9, 1e-13])
def test_a_split_face_with_a_sliver_keeps_the_solid_and_its_grid(offset):
    """The split tetrahedron is the same solid as the plain one up to the
    sliver's height: signed distances and the SDF grid agree to that."""
    plain = MeshSDF(TETRAHEDRON, FACES, resolution=24)
    split = MeshSDF(*split_bottom(offset), resolution=24)
    assert split.is_closed and split.sign_rule == plain.sign_rule == "pseudonormal"
    points = probe_points(2, (0.5, 0.0, 0.0))
    assert np.max(np.abs(split.exact_value(points) - plain.exact_value(points))) <= offset + 1e-14
    assert np.all(np.isfinite(split._grid))
    assert np.max(np.abs(split._grid - plain._grid)) <= offset + 1e-14
