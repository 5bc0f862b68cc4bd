"""``MeshSDF(cancel=...)``: stopping a grid build, which otherwise it does not change."""

import multiprocessing

import numpy as np
import pytest

from gpis_addon.geometry.mesh_sdf import BuildCancelled, MeshSDF, torus

RESOLUTION = 96


@pytest.fixture(scope="module")
def mesh():
    return torus(major_radius=1.0, minor_radius=0.35, n_u=96, n_v=48)


@pytest.fixture(scope="module")
def reference(mesh):
    return MeshSDF(*mesh, resolution=RESOLUTION)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_cancel_that_never_stops_changes_nothing(mesh, reference, workers):
    calls = []
    sdf = MeshSDF(*mesh, resolution=RESOLUTION, workers=workers,
                  cancel=lambda: calls.append(1) and False)
    assert np.array_equal(sdf._grid, reference._grid)
    # asked several times: between chunks (one process) or parts (workers)
    assert len(calls) >= 4


@pytest.mark.parametrize("workers", [1, 2])
def test_cancel_stops_the_build(mesh, workers):
    calls = []

    def cancel_at_third():
        calls.append(1)
        return len(calls) >= 3

    with pytest.raises(BuildCancelled):
        MeshSDF(*mesh, resolution=RESOLUTION, workers=workers, cancel=cancel_at_third)
    assert len(calls) == 3
    assert not multiprocessing.active_children()


def test_cancel_must_be_callable(mesh):
    with pytest.raises(ValueError, match="cancel"):
        MeshSDF(*mesh, resolution=32, cancel=True)
