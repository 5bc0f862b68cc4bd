"""Procedural test meshes, outward-oriented: UV sphere, open hemisphere,
torus (or an open bent tube) and a notched cube."""

import numpy as np


def _uv_triangles(n_u, n_v, wrap_u, wrap_v):
    """Two triangles per cell of an (n_u, n_v) vertex grid, CCW in (u, v)."""
    i, j = np.meshgrid(np.arange(n_u if wrap_u else n_u - 1), np.arange(n_v if wrap_v else n_v - 1), indexing="ij")
    i1, j1 = (i + 1) % n_u, (j + 1) % n_v
    p00, p10, p11, p01 = i * n_v + j, i1 * n_v + j, i1 * n_v + j1, i * n_v + j1
    tris = np.concatenate([np.stack([p00, p10, p11], -1), np.stack([p00, p11, p01], -1)])
    return tris.reshape(-1, 3)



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

