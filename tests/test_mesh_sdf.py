"""Tests of the mesh-derived GPIS mean (gpis_addon.geometry.mesh_sdf).

Exact distances are checked against analytic shapes: exactly where the mesh
is the shape (boxes, the notched cube), and within proved bounds where the
mesh approximates it (inscribed UV sphere, parametric torus). The grid mean is
checked against its stated properties: Lipschitz constant, gradient, sign,
interpolation error bound, band box, behaviour outside the grid.
"""

import time

import numpy as np
import pytest

from gpis_addon.geometry.means import BoxSDF
from gpis_addon.geometry.mesh_checks import mean_thickness
from gpis_addon.geometry.mesh_sdf import MeshSDF
from gpis_addon.geometry.narrow_band import grid_layout
from meshes import notched_cube, open_hemisphere, torus, uv_sphere
from tests.processes import StopRequest, assert_no_worker_left

FLOAT_TOL = 1e-12


def box_mesh(half):
    """12-triangle box ``[-half, half]``, faces oriented outwards."""
    corners = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=float) * 2 - 1
    quads = []
    for axis in range(3):
        for side in (-1, 1):
            face = [i for i in range(8) if corners[i, axis] == side]
            a, b, c, d = face
            quads.append([a, b, d, c])
    tris = []
    for a, b, d, c in quads:
        for tri in ((a, b, d), (a, d, c)):
            p = corners[list(tri)]
            if np.dot(np.cross(p[1] - p[0], p[2] - p[0]), p.mean(0)) < 0:
                tri = tri[::-1]
            tris.append(tri)
    return corners * half, np.array(tris)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def solid_angle_winding(vertices, triangles, x):
    """Reference generalized winding number: direct van Oosterom sum."""
    a = vertices[triangles[:, 0]][None] - x[:, None]
    b = vertices[triangles[:, 1]][None] - x[:, None]
    c = vertices[triangles[:, 2]][None] - x[:, None]
    la, lb, lc = (np.linalg.norm(q, axis=2) for q in (a, b, c))
    det = np.einsum("pti,pti->pt", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("pti,pti->pt", a, b) * lc
           + np.einsum("pti,pti->pt", b, c) * la + np.einsum("pti,pti->pt", c, a) * lb)
    return (2 * np.arctan2(det, den)).sum(1) / (4 * np.pi)


def circumradii(vertices, triangles):
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    la, lb, lc = (np.linalg.norm(p - q, axis=1) for p, q in ((b, c), (c, a), (a, b)))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return la * lb * lc / (4 * area)


def near_surface_points(sdf, n, spread, rng):
    """Points of the mesh surface pushed off by up to ``spread``."""
    p = sdf.vertices[sdf.triangles]
    tri = rng.integers(len(p), size=n)
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    s = p[tri, 0] + r1[:, None] * (p[tri, 1] - p[tri, 0]) + r2[:, None] * (p[tri, 2] - p[tri, 0])
    return s + rng.uniform(-spread, spread, size=(n, 3))


# --------------------------------------------------------------------------
# Fixtures: a few meshes built once

SPHERE_R = 1.0


@pytest.fixture(scope="module")
def sphere():
    v, t = uv_sphere(SPHERE_R, 128, 64)
    return MeshSDF(v, t, resolution=64)


@pytest.fixture(scope="module")
def notch():
    v, t = notched_cube(2.0, subdivisions=2)
    return MeshSDF(v, t, resolution=48)


@pytest.fixture(scope="module")
def hemisphere():
    v, t = open_hemisphere(1.0, 48, 12)
    return MeshSDF(v, t, resolution=48)


TORUS = dict(major_radius=1.0, minor_radius=0.35, n_u=96, n_v=48)


@pytest.fixture(scope="module")
def torus_sdf():
    v, t = torus(**TORUS)
    return MeshSDF(v, t, resolution=64)


def sphere_hausdorff(sdf):
    """``B(r - H) subset P subset B(r)`` for the inscribed convex polyhedron P:
    every face plane is at distance ``sqrt(r^2 - R_t^2)`` (``R_t`` the
    circumradius) from the centre."""
    rt = circumradii(sdf.vertices, sdf.triangles)
    return SPHERE_R - np.sqrt(SPHERE_R ** 2 - rt.max() ** 2) + FLOAT_TOL


# --------------------------------------------------------------------------
# Exact signed distance


def test_box_exact_value_matches_analytic_box_in_any_pose():
    rng = np.random.default_rng(0)
    half = np.array([0.7, 0.4, 1.1])
    v, t = box_mesh(half)
    rot, centre = random_rotation(rng), np.array([0.3, -1.2, 2.0])
    sdf = MeshSDF(v @ rot.T + centre, t, resolution=32)
    assert sdf.is_closed and sdf.sign_rule == "pseudonormal"
    local = np.concatenate([rng.uniform(-2.5, 2.5, size=(3000, 3)),
                            rng.uniform(-1, 1, size=(2000, 3)) * half * 1.02])
    x = local @ rot.T + centre
    expected = BoxSDF(np.zeros(3), half).value(local)
    assert np.max(np.abs(sdf.exact_value(x) - expected)) < 1e-12
    assert np.max(np.abs(sdf.unsigned_distance(x) - np.abs(expected))) < 1e-12


def notched_cube_sdf(x):
    """[-1, 1]^3 minus [0, 1]^3: outside, the distance to the union of the 7
    unit voxels; inside, minus the distance to the complement, which is the
    union of the outside of the big cube and the notch."""
    big = BoxSDF(np.zeros(3), np.ones(3)).value(x)
    hole = BoxSDF(np.full(3, 0.5), np.full(3, 0.5)).value(x)
    voxels = [np.array(c) - 0.5 for c in np.ndindex(2, 2, 2) if c != (1, 1, 1)]
    outside = np.min([BoxSDF(c, np.full(3, 0.5)).value(x) for c in voxels], axis=0)
    inside = (big < 0) & (hole > 0)
    return np.where(inside, np.maximum(big, -hole), outside)


def test_notched_cube_exact_value_matches_analytic(notch):
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-1.6, 1.6, size=(4000, 3)),
                        near_surface_points(notch, 2000, 0.05, rng)])
    assert np.max(np.abs(notch.exact_value(x) - notched_cube_sdf(x))) < 1e-12


def test_sphere_exact_value_is_sandwiched_by_inscribed_bound(sphere):
    rng = np.random.default_rng(2)
    H = sphere_hausdorff(sphere)
    x = np.concatenate([rng.uniform(-1.6, 1.6, size=(3000, 3)),
                        near_surface_points(sphere, 2000, 0.03, rng)])
    gap = sphere.exact_value(x) - (np.linalg.norm(x, axis=1) - SPHERE_R)
    # B(r - H) subset P subset B(r) and signed distance is monotone in the set.
    assert gap.min() >= -FLOAT_TOL
    assert gap.max() <= H
    assert gap.max() > 0.5 * H  # the bound is attained up to a factor near face centres


def torus_distance(x):
    R, r = TORUS["major_radius"], TORUS["minor_radius"]
    return np.hypot(np.hypot(x[:, 0], x[:, 1]) - R, x[:, 2]) - r


def torus_hausdorff():
    """Mesh vertices are X(u_i, v_j); each triangle is the linear interpolant
    of X on a right parameter triangle of legs du, dv, whose smallest
    enclosing disc has radius sqrt(du^2 + dv^2) / 2. Linear interpolation on
    a triangle errs by at most R^2 M / 2 with M >= |D^2 X[w, w]| over unit w;
    for the torus M = R + 2 r. Mesh and torus are within that distance of
    each other through the map X(p) <-> IX(p)."""
    R, r = TORUS["major_radius"], TORUS["minor_radius"]
    du, dv = 2 * np.pi / TORUS["n_u"], 2 * np.pi / TORUS["n_v"]
    return (du ** 2 + dv ** 2) * (R + 2 * r) / 8


def test_torus_exact_value_within_parametric_hausdorff_bound(torus_sdf):
    rng = np.random.default_rng(3)
    H = torus_hausdorff()
    x = np.concatenate([rng.uniform([-1.6, -1.6, -0.6], [1.6, 1.6, 0.6], size=(4000, 3)),
                        near_surface_points(torus_sdf, 2000, 0.05, rng)])
    exact, analytic = torus_sdf.exact_value(x), torus_distance(x)
    clear = np.abs(analytic) > H
    assert clear.sum() > 4000
    assert np.all(np.sign(exact[clear]) == np.sign(analytic[clear]))
    assert np.max(np.abs(exact[clear] - analytic[clear])) <= H
    # Within the shell both are small: |s_mesh| <= d + H <= 2 H.
    assert np.max(np.abs(exact[~clear] - analytic[~clear])) <= 3 * H


def test_exact_search_agrees_with_brute_force_over_all_triangles(torus_sdf):
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform(-3, 3, size=(150, 3)), near_surface_points(torus_sdf, 150, 0.3, rng)])
    p = torus_sdf.vertices[torus_sdf.triangles]
    # Dense reference: min over all triangles with the mesh's own kernel
    # applied pair by pair (checks the search, not the kernel).
    n = len(p)
    pts = np.repeat(x, n, axis=0)
    tri = np.tile(np.arange(n), len(x))
    brute = np.sqrt(torus_sdf._pair_sqdist(pts, tri).reshape(len(x), n).min(1))
    assert np.max(np.abs(torus_sdf.unsigned_distance(x) - brute)) == 0.0


# --------------------------------------------------------------------------
# Signs


def test_sign_on_closed_meshes_at_random_points(sphere, notch, torus_sdf):
    rng = np.random.default_rng(5)
    cases = [
        (sphere, lambda x: np.linalg.norm(x, axis=1) - SPHERE_R, sphere_hausdorff(sphere), 1.5),
        (notch, notched_cube_sdf, FLOAT_TOL, 1.5),
        (torus_sdf, torus_distance, torus_hausdorff(), 1.5),
    ]
    for sdf, analytic, tol, extent in cases:
        x = rng.uniform(-extent, extent, size=(6000, 3))
        a = analytic(x)
        clear = np.abs(a) > tol
        assert np.all(np.sign(sdf.exact_value(x[clear])) == np.sign(a[clear]))
        # The interpolant differs from the exact distance by at most sqrt(3) h
        # (1-Lipschitz values at the cell corners).
        firm = np.abs(a) > tol + np.sqrt(3) * sdf.spacing
        assert np.all(np.sign(sdf.value(x[firm])) == np.sign(a[firm]))


def test_winding_number_matches_direct_solid_angle_sum(hemisphere):
    rng = np.random.default_rng(6)
    x = np.concatenate([rng.uniform(-1.5, 1.5, size=(400, 3)), near_surface_points(hemisphere, 200, 0.05, rng)])
    x = x[hemisphere.unsigned_distance(x) > 1e-6]
    reference = solid_angle_winding(hemisphere.vertices, hemisphere.triangles, x)
    assert np.max(np.abs(hemisphere.winding_number(x) - reference)) < 1e-9


def test_winding_number_on_grid_lines_through_vertices_and_edges():
    """Axis-aligned box with query lines exactly through its edges and corners:
    the symbolic perturbation must count every crossing once."""
    v, t = box_mesh(np.ones(3))
    sdf = MeshSDF(v, t, resolution=32, sign="winding")
    g = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    x = np.array(np.meshgrid(g, g, [-2.0, -0.25, 0.3, 2.0], indexing="ij")).reshape(3, -1).T
    inside = np.all(np.abs(x) < 1, axis=1)
    on_surface = np.any(np.abs(x) == 1, axis=1) & np.all(np.abs(x) <= 1, axis=1)
    w = sdf.winding_number(x[~on_surface])
    assert np.array_equal(w, inside[~on_surface].astype(float))


def test_open_hemisphere_sign_follows_the_winding_rule(hemisphere):
    """The polyhedral hemisphere closed by its flat equatorial polygon is a
    convex body K; for x off the polygon the polygon's winding number lies in
    (-1/2, 1/2), so the mesh's is in (1/2, 3/2) inside K and in (-1/2, 1/2)
    outside: the winding rule reports K."""
    assert not hemisphere.is_closed and hemisphere.sign_rule == "winding"
    rng = np.random.default_rng(7)
    x = rng.uniform(-1.4, 1.4, size=(5000, 3))
    rt = circumradii(hemisphere.vertices, hemisphere.triangles).max()
    H = 1.0 - np.sqrt(1.0 - rt ** 2) + FLOAT_TOL
    radius = np.linalg.norm(x, axis=1)
    inside = (radius < 1.0 - H) & (x[:, 2] > 1e-9)
    outside = (radius > 1.0) | (x[:, 2] < -1e-9)
    w = hemisphere.winding_number(x)
    assert np.all(w[inside] > 0.5) and np.all(w[outside] < 0.5)
    s = hemisphere.exact_value(x)
    assert np.all(s[inside] < 0) and np.all(s[outside] > 0)
    h = np.sqrt(3) * hemisphere.spacing
    firm_in = (radius < 1.0 - H - h) & (x[:, 2] > h)
    firm_out = (radius > 1.0 + h) | (x[:, 2] < -h)
    value = hemisphere.value(x)
    assert np.all(value[firm_in] < 0) and np.all(value[firm_out] > 0)


def test_winding_rule_handles_self_intersecting_closed_mesh():
    """Two overlapping spheres in one mesh: closed (so auto uses the
    pseudonormal, which self-intersection breaks), but the winding number is
    2 in the overlap and the winding rule reports the union."""
    v1, t1 = uv_sphere(0.8, 48, 24, center=(-0.4, 0, 0))
    v2, t2 = uv_sphere(0.8, 48, 24, center=(0.4, 0, 0))
    v, t = np.concatenate([v1, v2]), np.concatenate([t1, t2 + len(v1)])
    sdf = MeshSDF(v, t, resolution=40, sign="winding")
    assert sdf.is_closed
    rng = np.random.default_rng(8)
    x = rng.uniform([-1.3, -0.9, -0.9], [1.3, 0.9, 0.9], size=(3000, 3))
    rt = circumradii(v, t).max()
    H = 0.8 - np.sqrt(0.8 ** 2 - rt ** 2) + FLOAT_TOL
    d1 = np.linalg.norm(x - (-0.4, 0, 0), axis=1) - 0.8
    d2 = np.linalg.norm(x - (0.4, 0, 0), axis=1) - 0.8
    union = np.minimum(d1, d2)
    inside, outside = union < -H, union > 0
    s = sdf.exact_value(x)
    assert np.all(s[inside] < 0) and np.all(s[outside] > 0)
    overlap = (d1 < -H) & (d2 < -H)
    assert np.all(np.round(sdf.winding_number(x[overlap])) == 2)


def test_winding_and_pseudonormal_grids_agree_on_a_closed_mesh():
    v, t = torus(1.0, 0.35, 40, 20)
    a = MeshSDF(v, t, resolution=32, sign="pseudonormal")
    b = MeshSDF(v, t, resolution=32, sign="winding")
    assert np.array_equal(a._grid, b._grid)


def test_worker_processes_give_the_same_grid(notch, hemisphere):
    """Split over workers, the band's node minima and nearest triangles (ties
    included: the notch's nodes are often equidistant to several faces) are
    those of one process."""
    for sdf in (notch, hemisphere):
        best, nearest = sdf._band_distances(1)
        for workers in (2, 3):
            part_best, part_nearest = sdf._band_distances(workers)
            assert np.array_equal(best, part_best) and np.array_equal(nearest, part_nearest)
    v, t = notched_cube(2.0, subdivisions=2)
    assert np.array_equal(MeshSDF(v, t, resolution=48, workers=2)._grid, notch._grid)


def test_an_executor_gets_a_part_of_the_scatter_for_each_of_its_slots(notch):
    """The scatter is split into at least as many parts as the executor runs at once
    (not as ``workers``, which an executor does not use), with the same minima."""
    from concurrent.futures import ThreadPoolExecutor

    class Counting(ThreadPoolExecutor):
        submitted = 0

        def submit(self, *args, **kwargs):
            Counting.submitted += 1
            return super().submit(*args, **kwargs)

    best, nearest = notch._band_distances(1)
    with Counting(max_workers=3) as pool:
        part_best, part_nearest = notch._band_distances(1, executor=pool)
    assert Counting.submitted >= 3
    assert np.array_equal(best, part_best) and np.array_equal(nearest, part_nearest)


def test_worker_processes_give_the_same_far_distances(monkeypatch):
    """Beyond the exact band the nodes' distances go in chunks to the workers;
    the grid is that of one process, bit for bit, also in chunks of a few nodes."""
    import gpis_addon.geometry.narrow_band as narrow_band

    v, t = notched_cube(2.0, subdivisions=2)
    one = MeshSDF(v, t, resolution=48, band=1.5)
    assert one.exact_band < one.band
    monkeypatch.setattr(narrow_band, "_FAR_CHUNK", 4096)
    fractions = []
    two = MeshSDF(v, t, resolution=48, band=1.5, workers=2, progress=fractions.append)
    assert two._grid.tobytes() == one._grid.tobytes()
    far = [f for f in fractions if narrow_band._SCATTER_DONE < f < narrow_band._FAR_DONE]
    assert len(far) >= 4 and far == sorted(far)
    assert_no_worker_left()


def _slivers_over_a_sphere():
    """A sphere with a fan of slivers beside it: some flat to the distance
    kernel (``sin^2 A`` about 4e-12), some just above its threshold."""
    v, t = uv_sphere(1.0, 24, 12)
    fan = [[1.3, 0.0, 0.0], [1.9, 0.0, 0.1], [1.6, 1e-6, 0.05], [1.6, 3e-5, 0.05],
           [1.3, 0.4, 0.0], [1.9, 0.4 + 2e-6, 0.0]]
    n = len(v)
    extra = [[n, n + 1, n + 2], [n, n + 1, n + 3], [n + 4, n + 5, n + 1], [n, n + 4, n + 5]]
    return np.concatenate([v, fan]), np.concatenate([t, extra])


# A needle kept by mesh clean-up (sin A about 3e-14): its computed normal is
# off by about 1e-2 rad, so its far vertices sit 4.5e-4 of its length off its
# computed plane.
NEEDLE = np.array([[0.14279623797655483, -1.2375755685905072, -0.43744443041798986],
                   [0.4338306891733128, -0.3829529264260759, -0.867466624864379],
                   [0.2883134635749659, -0.8102642475083004, -0.6524555276411802]])


@pytest.mark.parametrize("mesh", ["torus", "notch", "hemisphere", "shifted", "slivers", "needle"])
def test_the_scatter_drops_only_pairs_that_cannot_hold_a_minimum(monkeypatch, mesh):
    """The scatter skips pairs bounded away from their node's minimum; the
    band's squared distances and nearest triangles are those of every pair,
    bit for bit."""
    from gpis_addon.geometry.narrow_band import NarrowBandGrid

    v, t = {
        "torus": lambda: torus(1.0, 0.35, 40, 20),
        "notch": lambda: notched_cube(2.0, subdivisions=2),
        "hemisphere": lambda: open_hemisphere(1.0, 24, 8),
        "shifted": lambda: (torus(1.0, 0.35, 32, 16)[0] + (1e4, -3e3, 500.0), torus(1.0, 0.35, 32, 16)[1]),
        "slivers": _slivers_over_a_sphere,
        "needle": lambda: (NEEDLE, np.array([[0, 1, 2]])),
    }[mesh]()
    sdf = MeshSDF(v, t, resolution=40)
    pruned_best, pruned_nearest = sdf._band_distances(workers=1)
    monkeypatch.setattr(NarrowBandGrid, "_contenders",
                        staticmethod(lambda tri, x, node, *rest: (tri, x, node)))
    best, nearest = sdf._band_distances(workers=1)
    assert np.isfinite(best).sum() > (100 if mesh == "needle" else 1000)
    assert np.array_equal(pruned_best, best) and np.array_equal(pruned_nearest, nearest)


# --------------------------------------------------------------------------
# The grid mean


def test_band_nodes_hold_the_exact_truncated_distance(torus_sdf, notch, hemisphere):
    """The prism scatter of the grid and the k-d search of exact_value are
    independent searches; they must agree at every node, including on sharp
    (notch), open (hemisphere) and far-from-origin meshes."""
    v, t = torus(1.0, 0.35, 32, 16)
    shifted = MeshSDF(v + (1e4, -3e3, 500.0), t, resolution=32)
    rng = np.random.default_rng(9)
    for sdf in (torus_sdf, notch, hemisphere, shifted):
        flat = rng.choice(sdf._grid.size, 4000, replace=False)
        nodes = sdf._node_points(flat)
        expected = np.clip(sdf.exact_value(nodes), -sdf.band, sdf.band)
        assert np.array_equal(sdf._grid.ravel()[flat], expected)


def test_interpolant_on_sphere_within_curvature_bound(sphere):
    """For cells whose corners have ``|d_S| < B`` (no truncation),
    ``|I[d_P] - d_S| <= |I[d_P - d_S]| + |I[d_S] - d_S| <= H + 3 h^2 / (8 rho)``:
    trilinear interpolation is a convex combination, and for a C^2 function
    its error is at most ``sum_i h^2 max|d_ii| / 8`` with ``|d_ii| <= 1 / rho``
    for the sphere's distance at radius ``rho``."""
    rng = np.random.default_rng(10)
    h, B = sphere.spacing, sphere.band
    H = sphere_hausdorff(sphere)
    direction = rng.normal(size=(20000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    margin = B - np.sqrt(3) * h - H
    x = direction * (SPHERE_R + rng.uniform(-margin, margin, size=(20000, 1)))
    rho_min = SPHERE_R - B
    bound = H + 3 * h ** 2 / (8 * rho_min) + FLOAT_TOL
    error = np.abs(sphere.value(x) - (np.linalg.norm(x, axis=1) - SPHERE_R))
    assert error.max() <= bound
    assert error.max() > 0.1 * bound
    # Against the exact polyhedral distance, one more H: |d_S - d_P| <= H.
    assert sphere.measure_error(5000, seed=0) <= bound + H


def test_measure_error_reports_the_band_sample_maximum(torus_sdf):
    err = torus_sdf.measure_error(3000, seed=11)
    assert torus_sdf.interpolation_error == err
    x = torus_sdf.sample_band(3000, seed=11)
    reach = torus_sdf.band - np.sqrt(3) * torus_sdf.spacing
    assert np.all(torus_sdf.unsigned_distance(x) <= reach * (1 + 1e-12))
    assert err == np.max(np.abs(torus_sdf.value(x) - torus_sdf.exact_value(x)))
    # 1-Lipschitz node values: never worse than the cell diagonal.
    assert 0 < err <= np.sqrt(3) * torus_sdf.spacing


def corner_gradient_norms(sdf):
    """|grad I| at points just inside each of the 8 corners of every cell."""
    nx, ny, nz = sdf.shape
    i, j, k = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1), indexing="ij")
    base = np.stack([i, j, k], -1).reshape(-1, 3).astype(float)
    norms = []
    for corner in np.ndindex(2, 2, 2):
        f = np.where(np.array(corner) == 1, 1 - 1e-9, 1e-9)
        x = sdf.origin + (base + f) * sdf.spacing
        norms.append(np.linalg.norm(sdf.gradient(x), axis=1))
    return np.max(norms)


def test_lipschitz_bounds_difference_quotients_and_is_attained(sphere, notch, hemisphere):
    rng = np.random.default_rng(12)
    for sdf in (sphere, notch, hemisphere):
        lo, hi = sdf.box
        pad = 0.5 * (hi - lo)
        x = rng.uniform(lo - pad, hi + pad, size=(20000, 3))
        step = rng.normal(size=x.shape)
        step /= np.linalg.norm(step, axis=1, keepdims=True)
        length = sdf.spacing * 10 ** rng.uniform(-3, 1.5, size=(len(x), 1))
        y = x + step * length
        ratio = np.abs(sdf.value(x) - sdf.value(y)) / length[:, 0]
        slack = 1e-9 + 1e-13 * (sdf.band + np.abs(x).max()) / length[:, 0]
        assert np.all(ratio <= sdf.lipschitz * (1 + slack))
        assert sdf.lipschitz == max(sdf.grid_lipschitz, 1.0)
        assert corner_gradient_norms(sdf) == pytest.approx(sdf.grid_lipschitz, rel=1e-7)


def test_lipschitz_of_sphere_is_close_to_one(sphere):
    """Each corner finite difference of the clamped polyhedral distance is no
    larger than that of d_P, which is within ``H / h`` of that of
    ``d_S = |x| - r``, which is within ``h / rho`` of the radial unit vector's
    component: ``L <= 1 + sqrt(3) (h / rho + H / h)``. Below: two points on
    the z axis ``B`` apart differ by ``B`` in ``d_S`` and by at most
    ``2 (H + 3 h^2 / 8 rho)`` less in the interpolant."""
    h, B = sphere.spacing, sphere.band
    H = sphere_hausdorff(sphere)
    rho = SPHERE_R - B - h - H
    upper = 1 + np.sqrt(3) * (h / rho + H / h)
    err = H + 3 * h ** 2 / (8 * rho)
    lower = (B - 2 * err) / B
    assert lower <= sphere.grid_lipschitz <= upper
    assert upper < 1.2


def test_gradient_matches_finite_differences(torus_sdf, hemisphere):
    rng = np.random.default_rng(13)
    for sdf in (torus_sdf, hemisphere):
        cells = rng.integers(0, np.array(sdf.shape) - 1, size=(3000, 3))
        inside = sdf.origin + (cells + rng.uniform(0.05, 0.95, size=cells.shape)) * sdf.spacing
        lo, hi = sdf.box
        out_dir = rng.normal(size=(1000, 3))
        outside = np.clip(rng.uniform(lo, hi, size=(1000, 3)), lo, hi) + 0.2 * out_dir
        outside = outside[np.any((outside < lo - 0.05) | (outside > hi + 0.05), axis=1)]
        x = np.concatenate([inside, outside])
        eps = 1e-6 * sdf.spacing
        fd = np.stack([(sdf.value(x + eps * e) - sdf.value(x - eps * e)) / (2 * eps) for e in np.eye(3)], 1)
        assert np.max(np.abs(sdf.gradient(x) - fd)) < 1e-6 * sdf.lipschitz


def test_values_finite_and_positive_far_outside_the_grid(sphere, hemisphere):
    rng = np.random.default_rng(14)
    for sdf in (sphere, hemisphere):
        direction = rng.normal(size=(200, 3))
        far = np.concatenate([direction * 10.0 ** rng.uniform(0, 300, size=(200, 1)),
                              [[1e300, -1e300, 1e300], [0.0, 0.0, -1e308]]])
        v, g = sdf.value(far), sdf.gradient(far)
        assert np.all(np.isfinite(v)) and np.all(np.isfinite(g))
        assert np.all(v > 0)
        lo, hi = sdf.box
        o = far - np.clip(far, lo, hi)
        beyond = np.hypot(np.hypot(o[:, 0], o[:, 1]), o[:, 2])
        big = beyond > 1
        assert np.allclose(v[big], sdf._boundary_min + beyond[big], rtol=1e-12)
        assert np.all(np.isfinite(sdf.exact_value(far[np.abs(far).max(1) < 1e150])))


def test_band_box_contains_every_point_with_small_mean(torus_sdf, hemisphere):
    rng = np.random.default_rng(15)
    for sdf in (torus_sdf, hemisphere):
        lo, hi = sdf.box
        pad = 0.3 * (hi - lo)
        x = rng.uniform(lo - pad, hi + pad, size=(100000, 3))
        v = sdf.value(x)
        for width in (0.0, 0.3 * sdf.band, sdf.band, 1.5 * sdf.band + 0.1):
            box_lo, box_hi = sdf.band_box(width)
            near = np.abs(v) <= width
            assert np.all((x[near] >= box_lo) & (x[near] <= box_hi))
        tight_lo, tight_hi = sdf.band_box(0.3 * sdf.band)
        grow = 0.3 * sdf.band + np.sqrt(3) * sdf.spacing
        assert np.all(tight_lo >= sdf.lo - grow - 1e-12) and np.all(tight_hi <= sdf.hi + grow + 1e-12)


def test_kept_band_boxes_are_those_computed_afresh_and_cannot_be_changed(hemisphere):
    widths = [0.01 * k * hemisphere.band for k in range(20)] + [0.0, 0.05 * hemisphere.band]
    for width in widths:
        lo, hi = hemisphere.band_box(width)
        fresh = hemisphere._band_box(width)
        assert np.array_equal(lo, fresh[0]) and np.array_equal(hi, fresh[1])
        lo[:] = np.nan
        assert np.array_equal(hemisphere.band_box(width)[0], fresh[0])


# --------------------------------------------------------------------------
# Mesh topology and clean-up


def test_is_closed_detects_open_flipped_and_pinched_meshes(sphere, hemisphere):
    assert sphere.is_closed and not hemisphere.is_closed
    v, t = uv_sphere(1.0, 16, 8)
    flipped = t.copy()
    flipped[3] = flipped[3, ::-1]
    assert not MeshSDF(v, flipped, resolution=24).is_closed
    with pytest.raises(ValueError, match="^sign"):
        MeshSDF(v, flipped, resolution=24, sign="pseudonormal")
    tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    tet_t = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert MeshSDF(tet_v, tet_t, resolution=24).is_closed
    # Two tetrahedra sharing only a vertex: every edge is fine, the vertex is not.
    pinched_v = np.concatenate([tet_v, -tet_v[1:]])
    mirror = np.where(tet_t == 0, 0, tet_t + 3)[:, ::-1]
    assert not MeshSDF(pinched_v, np.concatenate([tet_t, mirror]), resolution=24).is_closed


def test_degenerate_triangles_are_dropped_and_duplicate_vertices_merged():
    v, t = uv_sphere(1.0, 24, 12)
    reference = MeshSDF(v, t, resolution=24)
    # Split every triangle onto its own vertices, add zero-area triangles.
    soup_v = v[t].reshape(-1, 3)
    soup_t = np.arange(len(soup_v)).reshape(-1, 3)
    extra_v = np.concatenate([soup_v, [[0.1, 0.2, 0.3], [0.2, 0.4, 0.6], [0.3, 0.6, 0.9]]])
    extra_t = np.concatenate([soup_t, [[0, 0, 1], [len(soup_v), len(soup_v) + 1, len(soup_v) + 2]]])
    cleaned = MeshSDF(extra_v, extra_t, resolution=24)
    assert cleaned.is_closed and len(cleaned.triangles) == len(t)
    assert np.array_equal(cleaned._grid, reference._grid)


# --------------------------------------------------------------------------
# Argument checks


@pytest.mark.parametrize("vertices, triangles, kwargs, match", [
    (np.zeros((4, 2)), [[0, 1, 2]], {}, "^vertices must have shape"),
    ([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]], [[0, 1, 2]], {}, "^vertices contains NaN"),
    ([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]], [[0, 1, 2]], {}, "^vertices contains infinite"),
    ([["a", "b", "c"]], [[0, 0, 0]], {}, "^vertices must be real"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1]], {}, "^triangles must have shape"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 17]], {}, "^triangles index 17 out of range"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, -1, 2]], {}, "^triangles index -1 out of range"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0.0, 1.0, 2.0]], {}, "^triangles must be integer"),
    ([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2], [0, 0, 1]], {}, "^triangles: mesh has no triangle with non-zero area"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.zeros((0, 3), dtype=int), {}, "^triangles: mesh has no triangle"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], {"resolution": 8}, "^resolution"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], {"resolution": 64.0}, "^resolution"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], {"band": -1.0}, "^band"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], {"band": np.nan}, "^band"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], {"sign": "parity"}, "^sign"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], {"sign": "pseudonormal"}, "^sign"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], {"workers": 0}, "^workers"),
])
def test_bad_arguments_raise_value_error_naming_them(vertices, triangles, kwargs, match):
    with pytest.raises(ValueError, match=match):
        MeshSDF(vertices, triangles, **kwargs)


def test_query_and_band_arguments_are_checked(hemisphere):
    with pytest.raises(ValueError, match="^x"):
        hemisphere.exact_value(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="^x"):
        hemisphere.winding_number([[0, 0, np.nan]])
    with pytest.raises(ValueError, match="^width"):
        hemisphere.band_box(-1.0)
    with pytest.raises(ValueError, match="^n_points"):
        hemisphere.measure_error(0)


def test_band_argument_sets_truncation_and_margin():
    v, t = uv_sphere(1.0, 32, 16)
    sdf = MeshSDF(v, t, resolution=40, band=0.5)
    assert sdf.band == 0.5
    assert np.all(sdf.box[0] <= sdf.lo - 0.5) and np.all(sdf.box[1] >= sdf.hi + 0.5)
    assert np.abs(sdf._grid).max() == 0.5
    tiny = MeshSDF(v, t, resolution=40, band=1e-6)
    assert tiny.band == pytest.approx(2 * tiny.spacing)


# --------------------------------------------------------------------------
# Wide bands: the grid and the exact band stop growing with B


def test_wide_band_grid_does_not_depend_on_the_band():
    """For ``B >= L / 2`` the layout, the exact band and every node value are
    the same for any wider ``B`` (the nodes are nearer than ``B``): the build
    does the same work for B = 10 as for B = 1e300."""
    v, t = uv_sphere(1.0, 32, 16)
    a = MeshSDF(v, t, resolution=32, band=10.0)
    b = MeshSDF(v, t, resolution=32, band=1e300)
    assert a.reach == b.reach == 1.0 and a.exact_band == b.exact_band == 6 * a.spacing
    assert a.shape == b.shape and np.array_equal(a._grid, b._grid)
    grow = a.reach + 2 * a.spacing + 1e-12
    assert np.all(a.box[0] >= a.lo - grow - a.spacing) and np.all(a.box[1] <= a.hi + grow + a.spacing)
    # Beyond the grid the far field is within the spread of the boundary
    # values (plus a few h) of the distance, however far the point.
    faces = np.concatenate([a._grid[[0, -1]].ravel(), a._grid[:, [0, -1]].ravel(),
                            a._grid[:, :, [0, -1]].ravel()])
    x = np.array([[0.0, 0.0, 50.0], [1e6, 0.0, 0.0], [-30.0, 40.0, 7.0]])
    error = np.abs(a.value(x) - a.exact_value(x))
    assert np.all(error <= faces.max() - faces.min() + 3 * a.spacing)


@pytest.mark.parametrize("mesh, sign", [("torus", "pseudonormal"), ("hemisphere", "winding")])
def test_wide_band_nodes_beyond_the_exact_band_are_within_sqrt3_h(mesh, sign):
    """Nodes within ``E`` hold the exact truncated distance; beyond it the
    sign is exact and ``d <= |value| <= d + sqrt(3) h`` (before clamping at B)."""
    v, t = torus(1.0, 0.35, 40, 20) if mesh == "torus" else open_hemisphere(1.0, 24, 8)
    sdf = MeshSDF(v, t, resolution=40, band=1.0)
    assert sdf.sign_rule == sign and sdf.exact_band < sdf.band
    rng = np.random.default_rng(12)
    flat = rng.choice(sdf._grid.size, 3000, replace=False)
    exact = sdf.exact_value(sdf._node_points(flat))
    grid = sdf._grid.ravel()[flat]
    near = np.abs(exact) <= sdf.exact_band
    assert near.sum() > 100 and (~near).sum() > 1000
    B = sdf.band
    assert np.array_equal(grid[near], np.clip(exact[near], -B, B))
    far_exact, far_grid = exact[~near], grid[~near]
    assert np.all(np.sign(far_grid) == np.sign(far_exact))
    d, value = np.abs(far_exact), np.abs(far_grid)
    assert np.all(value >= np.minimum(d, B) * (1 - 1e-12))
    assert np.all(value <= np.minimum(d + np.sqrt(3) * sdf.spacing, B) * (1 + 1e-12))


# --------------------------------------------------------------------------
# Progress and stop


def test_build_reports_progress_up_to_one():
    v, t = torus(1.0, 0.35, 40, 20)
    seen = []
    sdf = MeshSDF(v, t, resolution=32, band=1.0, progress=lambda f: seen.append(f) or True)
    assert len(seen) >= 3 and seen[-1] == 1.0
    assert all(0 <= a <= b <= 1 for a, b in zip(seen, seen[1:]))
    assert np.array_equal(sdf._grid, MeshSDF(v, t, resolution=32, band=1.0)._grid)


@pytest.mark.parametrize("workers, sign", [(1, "pseudonormal"), (2, "pseudonormal"), (1, "winding")])
def test_a_stopped_build_raises_soon_after_the_request(workers, sign):
    """A stop requested one second into a long build (also with worker
    processes, and in the winding rule's curtain term) ends it within seconds."""
    from gpis_addon.geometry.mesh_sdf import Stopped

    v, t = torus(1.0, 0.35, 316, 158, u_span=2 * np.pi if sign == "pseudonormal" else 1.9 * np.pi)
    with pytest.raises(Stopped):
        with StopRequest(1.0) as stop:
            MeshSDF(v, t, resolution=128, band=3.0, workers=workers, progress=stop.keep_going)
    print(f"build stopped {stop.delay:.2f} s after the request")
    assert stop.delay < 10.0
    assert_no_worker_left()


def test_a_stop_during_the_distance_transform_does_not_wait_for_it(monkeypatch):
    """The distance transform of a wide band is one call of several seconds at
    high resolutions; a stop requested while it runs ends the build at once."""
    import threading
    import gpis_addon.geometry.narrow_band as narrow_band
    from gpis_addon.workers import Stopped

    started = threading.Event()
    real = narrow_band.ndimage.distance_transform_edt

    def slow_transform(*args, **kwargs):
        started.set()
        time.sleep(3.0)
        return real(*args, **kwargs)

    monkeypatch.setattr(narrow_band.ndimage, "distance_transform_edt", slow_transform)
    v, t = notched_cube(2.0, subdivisions=2)
    begin = time.perf_counter()
    with pytest.raises(Stopped):
        MeshSDF(v, t, resolution=32, band=1.5, progress=lambda fraction: not started.is_set())
    assert started.is_set() and time.perf_counter() - begin < 1.5


@pytest.mark.parametrize("sign, band", [("pseudonormal", 1.0), ("pseudonormal", None), ("winding", 1.0)])
def test_grid_built_in_small_slabs_equals_the_grid_built_in_one(monkeypatch, sign, band):
    """After the scatter, the far distances, signs, values and the Lipschitz
    constant go by slabs and chunks with a report before each; every step is
    elementwise, a minimum or an integer vote count, so slabs of a few nodes
    give the grid of a single slab bit for bit."""
    import gpis_addon.geometry.narrow_band as narrow_band

    v, t = torus(1.0, 0.35, 40, 20, u_span=2 * np.pi if sign == "pseudonormal" else 1.9 * np.pi)

    def build(size):
        for name in ("_SLAB_NODES", "_BAND_CHUNK", "_FAR_CHUNK", "_LIPSCHITZ_SLAB"):
            monkeypatch.setattr(narrow_band, name, size)
        fractions = []
        sdf = MeshSDF(v, t, resolution=40, sign=sign, band=band,
                      progress=lambda fraction: fractions.append(fraction))
        return sdf, fractions

    whole, few = build(1 << 40)
    sliced, many = build(97)
    assert sliced.sign_rule == sign and (sliced.exact_band < sliced.band) == (band is not None)
    assert whole._grid.tobytes() == sliced._grid.tobytes()
    assert whole.lipschitz == sliced.lipschitz
    after_scatter = [f for f in many if f >= narrow_band._SCATTER_DONE]
    assert len(after_scatter) > 100 + len([f for f in few if f >= narrow_band._SCATTER_DONE])
    assert many == sorted(many) and many[-1] == 1.0


def test_mean_thickness_is_twice_the_volume_over_the_area():
    """``2 V / S``: of a 100 x 100 x 0.1 box exactly 2000 / 20040, the same far
    from the origin and with the winding reversed; of a UV sphere of radius 2,
    within its polygon's shortfall of two thirds of the radius."""
    corners = np.array([(x, y, z) for x in (-50.0, 50.0) for y in (-50.0, 50.0) for z in (-0.05, 0.05)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([tri for q in quads for tri in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))])
    assert mean_thickness(corners, faces) == pytest.approx(2000.0 / 20040.0, rel=1e-12)
    # Coordinates of 3e6 carry rounding of 5e-10, 1e-8 of the 0.1 thickness.
    assert mean_thickness(corners + [1e6, -2e6, 3e6], faces) == pytest.approx(2000.0 / 20040.0, rel=1e-7)
    assert mean_thickness(corners, faces[:, ::-1]) == pytest.approx(2000.0 / 20040.0, rel=1e-12)
    v, t = uv_sphere(radius=2.0, n_u=64, n_v=32)
    assert 4.0 / 3.0 * 0.99 < mean_thickness(v, t) < 4.0 / 3.0


def test_grid_layout_is_the_grid_a_mesh_sdf_builds():
    v, t = torus()
    extent = float((v.max(axis=0) - v.min(axis=0)).max())
    for resolution, band in ((32, None), (48, 0.05), (40, 3.0)):
        sdf = MeshSDF(v, t, resolution=resolution, band=band)
        assert grid_layout(extent, resolution, band) == (sdf.spacing, sdf.band, sdf.reach)
