"""Renders reuse the signed distance grids of earlier renders while the mesh and
the settings the grid depends on are unchanged (``render_job.SDF_GRIDS``)."""

import sys

import bpy
import pytest

import blender_scenes


@pytest.fixture
def grids(empty_file, extension):
    blender_scenes.add_camera(resolution=(12, 8))
    blender_scenes.add_gpis_uv_sphere()
    blender_scenes.set_render(samples=1, sdf_resolution=32)
    return sys.modules[f"{extension}.operators.render_job"].SDF_GRIDS


def _counts(grids):
    return grids.builds, grids.hits


def test_a_render_after_estimate_cost_reuses_its_grid(grids):
    bpy.ops.gpis.estimate_cost()
    assert _counts(grids) == (1, 0)
    bpy.ops.gpis.render_passes()
    assert _counts(grids) == (1, 1)
    # Settings the grid does not depend on.
    settings = bpy.context.scene.gpis_render
    settings.samples, settings.method = 2, "UNIFORM"
    bpy.context.scene.camera.location.x += 0.5
    bpy.ops.gpis.render_passes()
    assert _counts(grids) == (1, 2)


@pytest.mark.parametrize("change", ["vertex", "location", "sigma", "offset", "resolution"])
def test_a_change_of_the_mesh_or_of_the_grids_settings_builds_a_new_grid(grids, change):
    bpy.ops.gpis.render_passes()
    sphere = bpy.data.objects["Sphere"]
    if change == "vertex":
        sphere.data.vertices[5].co.z += 1e-3
    elif change == "location":
        sphere.location.x += 0.25
    elif change == "sigma":
        sphere.gpis.sigma *= 1.5  # the grid's truncation band follows sigma
    elif change == "offset":
        sphere.gpis.mean_offset = 0.01
    else:
        bpy.context.scene.gpis_render.sdf_resolution = 33
    bpy.ops.gpis.render_passes()
    assert _counts(grids) == (2, 0), change


def test_an_animation_of_the_camera_builds_the_grid_once(grids, tmp_path):
    scene = bpy.context.scene
    scene.render.engine = "GPIS"
    scene.render.threads_mode, scene.render.threads = "FIXED", 1
    camera = scene.camera
    for frame, x in ((1, -0.3), (2, 0.0), (3, 0.3)):
        camera.location.x = x
        camera.keyframe_insert("location", index=0, frame=frame)
    scene.frame_start, scene.frame_end = 1, 3
    scene.render.filepath = str(tmp_path / "frame_###")
    bpy.ops.render.render(animation=True)
    assert len(list(tmp_path.glob("frame_*"))) == 3
    assert _counts(grids) == (1, 2)
