"""Signed distance grids kept between renders (``gpis_addon.geometry.sdf_cache``)."""

import numpy as np
import pytest

from gpis_addon.geometry.mesh_sdf import MIN_RESOLUTION, MeshSDF
from gpis_addon.geometry.sdf_cache import SDFCache, grid_bytes
from gpis_addon.validation import ArgumentError
from gpis_addon.workers import Stopped
from tests.meshes import torus, uv_sphere

RES = MIN_RESOLUTION


def test_the_same_inputs_give_the_grid_built_first():
    v, t = uv_sphere(n_u=16, n_v=8)
    cache = SDFCache()
    first = cache.get(v, t, resolution=RES, band=0.3)
    # Copies of the same values (triangles as int32), built differently: the same grid.
    again = cache.get(v.copy(), t.astype(np.int32), resolution=RES, band=0.3, workers=2, progress=lambda _: True)
    assert again is first and (cache.builds, cache.hits) == (1, 1)
    x = np.random.default_rng(0).uniform(-1.5, 1.5, (500, 3))
    assert np.array_equal(first.value(x), MeshSDF(v, t, resolution=RES, band=0.3).value(x))


def test_any_change_of_the_inputs_builds_a_new_grid():
    v, t = uv_sphere(n_u=16, n_v=8)
    cache = SDFCache()
    first = cache.get(v, t, resolution=RES, band=0.3)
    moved = v.copy()
    moved[3, 0] = np.nextafter(moved[3, 0], np.inf)
    flipped = t.copy()
    flipped[0] = flipped[0, ::-1]
    changes = [dict(vertices=moved), dict(triangles=flipped), dict(resolution=RES + 1), dict(band=0.31),
               dict(sign="winding")]
    for change in changes:
        args = dict(vertices=v, triangles=t, resolution=RES, band=0.3) | change
        assert cache.get(**args) is not first, change
    assert (cache.builds, cache.hits) == (1 + len(changes), 0)


def test_a_bad_mesh_is_refused_even_when_a_grid_of_its_rounded_values_is_kept():
    v, t = uv_sphere(n_u=16, n_v=8)
    cache = SDFCache()
    cache.get(v, t, resolution=RES)
    with pytest.raises(ArgumentError, match="integer vertex indices"):
        cache.get(v, t + 0.25, resolution=RES)


def test_the_least_recently_used_grid_is_dropped_first():
    meshes = [uv_sphere(n_u=16, n_v=8), uv_sphere(radius=0.8, n_u=16, n_v=8), torus(n_u=16, n_v=8)]
    size = grid_bytes(MeshSDF(*meshes[0], resolution=RES, band=0.3))
    cache = SDFCache(max_bytes=2.5 * size)
    a, b = (cache.get(*m, resolution=RES, band=0.3) for m in meshes[:2])
    assert cache.get(*meshes[0], resolution=RES, band=0.3) is a  # a is now the most recent
    cache.get(*meshes[2], resolution=RES, band=0.3)  # drops b
    assert len(cache) == 2 and cache.get(*meshes[0], resolution=RES, band=0.3) is a
    assert cache.get(*meshes[1], resolution=RES, band=0.3) is not b
    assert cache.builds == 4


def test_a_grid_larger_than_the_cache_is_built_and_not_kept():
    v, t = uv_sphere(n_u=16, n_v=8)
    cache = SDFCache(max_bytes=1000)
    assert cache.get(v, t, resolution=RES) is not cache.get(v, t, resolution=RES)
    assert len(cache) == 0 and cache.builds == 2


def test_a_stopped_build_keeps_nothing():
    v, t = torus(n_u=24, n_v=12)
    cache = SDFCache()
    with pytest.raises(Stopped):
        cache.get(v, t, resolution=RES, progress=lambda _: False)
    assert len(cache) == 0
    cache.get(v, t, resolution=RES)
    assert cache.builds == 1 and len(cache) == 1
    cache.clear()
    assert len(cache) == 0 and (cache.builds, cache.hits) == (0, 0)
