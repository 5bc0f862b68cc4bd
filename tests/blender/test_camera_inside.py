"""A camera inside a GPIS object sees its inner surface, as Cycles does.

A ray starting inside (``f < 0`` at the clip start) hits where ``f`` first
crosses to ``f > 0``.  Cycles renders a camera inside a closed mesh the same
way (every pixel sees the inside of the mesh), and its Normal pass turns the
normal of such a back-facing hit to face the camera (measured below); the
GPIS Normal pass turns ``grad f / |grad f|``, which points out of the
object, likewise.  With a vanishing sigma both renders must agree pixel for
pixel (``compare_with_cycles``).
"""

import bpy
import numpy as np
import pytest

import blender_scenes
from test_blender_cycles import RESOLUTION, compare_with_cycles, cycles_reference, read_exr

OpenEXR = pytest.importorskip("OpenEXR")


def _inside_scene():
    blender_scenes.add_camera(location=(0.4, -0.6, 0.3), target=(0.0, 1.0, 0.2),
                              resolution=RESOLUTION)
    sphere = blender_scenes.add_gpis_uv_sphere(radius=3.0, segments=12, rings=6, sigma=1e-6)
    return sphere


def test_cycles_normal_pass_faces_a_camera_inside(empty_file, tmp_path):
    """The convention itself, measured on Cycles: a back-facing hit's normal is turned."""
    sphere = _inside_scene()
    sphere.data.shade_flat()
    scene = bpy.context.scene
    depth, normal = cycles_reference(scene, tmp_path / "cycles.exr")
    assert np.all(depth < 1e9)           # every pixel sees the inside
    camera = np.array(scene.camera.matrix_world)
    forward = -camera[:3, 2]
    # From inside, the outward face normals point along the view direction;
    # Cycles reports them turned towards the camera.
    assert np.all(normal.reshape(-1, 3) @ forward < 0.0)


@pytest.mark.parametrize("method", ["ADAPTIVE", "UNIFORM"])
def test_camera_inside_sphere_matches_cycles(extension, empty_file, tmp_path, method):
    sphere = _inside_scene()
    # The uniform grid t0 + (k + u) h, k < N, never samples the last (1 - u) h
    # of a ray's band interval; at sigma 1e-6 the band box ends about one SDF
    # cell beyond the surface, so with N = 32 a few rays in a thousand (inside
    # or outside alike) step past their crossing.  N = 256 makes the gap
    # smaller than a cell for every ray here.
    bpy.context.scene.gpis_render.n_steps = 256
    compare_with_cycles(extension, sphere, tmp_path, method=method)
    alpha = read_exr(tmp_path / "gpis.exr")["ViewLayer.Alpha.A"]
    assert np.all(alpha == 1.0)
