"""Signed distance grids kept between renders of the same mesh.

A ``MeshSDF`` depends only on the mesh's vertices and triangles, the grid's
resolution, the truncation band and the sign rule, not on how many
processes built it. Building one takes seconds (the example's 18.6k
triangles at resolution 128: about 2.4 s on two processes), and many renders
ask for grids already built: a render after a change of camera, lights,
samples or method, the frames of an animation whose GPIS meshes do not
move, a render after *Estimate Cost*. ``SDFCache.get`` returns the grid built
from exactly the same inputs if it holds one (inputs compared by a SHA-256 of
their float64 and int64 bytes and shapes, so a vertex moved by one ulp
builds a new grid), and builds and keeps it otherwise.

It keeps at most ``max_bytes`` of grids (the arrays a ``MeshSDF`` holds),
dropping the least recently used first; a grid larger than that on its own
is built and not kept. A build that fails or is stopped keeps nothing.
"""

import collections
import hashlib
import threading

import numpy as np

from .mesh_checks import checked_mesh
from .mesh_sdf import DEFAULT_RESOLUTION, MeshSDF

DEFAULT_MAX_BYTES = 256 * 2**20


def _key(vertices, triangles, resolution, sign, band):
    digest = hashlib.sha256()
    # The arrays as the build reads them (float64 and int64, checked: a bad
    # mesh raises here as it would in the build).
    for array in checked_mesh(vertices, triangles):
        digest.update(repr(array.shape).encode())
        digest.update(array.tobytes())
    digest.update(repr((resolution, sign, None if band is None else float(band))).encode())
    return digest.hexdigest()


def grid_bytes(sdf):
    """Bytes of the arrays a ``MeshSDF`` holds."""
    return sum(v.nbytes for v in vars(sdf).values() if isinstance(v, np.ndarray))


class SDFCache:
    """Least recently used ``MeshSDF`` grids, at most ``max_bytes`` of them.

    ``hits`` and ``builds`` count the grids returned from the cache and built.
    Safe to use from several threads (two threads asking at once for a grid
    not yet kept may both build it).
    """

    def __init__(self, max_bytes=DEFAULT_MAX_BYTES):
        self.max_bytes = int(max_bytes)
        self._grids = collections.OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.builds = 0

    def get(self, vertices, triangles, resolution=DEFAULT_RESOLUTION, sign="auto", band=None, **build):
        """The ``MeshSDF(vertices, triangles, resolution=..., sign=..., band=..., **build)``
        grid, from the cache when it holds one built from the same inputs.

        ``build`` (``workers``, ``progress``, ``executor``) only says how a grid
        is built; a grid from the cache calls no ``progress``."""
        key = _key(vertices, triangles, resolution, sign, band)
        with self._lock:
            sdf = self._grids.get(key)
            if sdf is not None:
                self._grids.move_to_end(key)
                self.hits += 1
                return sdf
        sdf = MeshSDF(vertices, triangles, resolution=resolution, sign=sign, band=band, **build)
        size = grid_bytes(sdf)
        with self._lock:
            self.builds += 1
            if size <= self.max_bytes:
                self._grids[key] = sdf
                self._grids.move_to_end(key)
                while sum(grid_bytes(g) for g in self._grids.values()) > self.max_bytes:
                    self._grids.popitem(last=False)
        return sdf

    def clear(self):
        """Drop every grid (the next ``get`` of each builds it again) and zero the counts."""
        with self._lock:
            self._grids.clear()
            self.hits = self.builds = 0

    def __len__(self):
        return len(self._grids)
