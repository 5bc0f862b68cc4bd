"""Every bad input is reported by name and leaves the file and the disk unchanged.

In background mode ``self.report({'ERROR'}, ...)`` makes ``bpy.ops`` raise
``RuntimeError("Error: ...")``; the scene is compared before and after.
"""

import math
import os

import bpy
import pytest

import blender_scenes


def _counts():
    return {name: len(getattr(bpy.data, name))
            for name in ("images", "objects", "meshes", "cameras", "materials", "textures")}


@pytest.fixture
def valid_scene(empty_file, tmp_path):
    """A scene that renders: camera, GPIS sphere, output path in tmp_path."""
    blender_scenes.add_camera(resolution=(8, 6))
    sphere = blender_scenes.add_gpis_uv_sphere()
    output = tmp_path / "out" / "frame.exr"
    blender_scenes.set_render(samples=1, output_path=str(output))
    return sphere, output


def _set_no_camera(sphere):
    bpy.context.scene.camera = None


def _set_no_gpis_object(sphere):
    sphere.gpis.enabled = False


def _set_only_hidden_gpis_object(sphere):
    sphere.hide_render = True


def _set_gpis_on_a_curve(sphere):
    curve = bpy.data.objects.new("Path", bpy.data.curves.new("Path", "CURVE"))
    bpy.context.scene.collection.objects.link(curve)
    curve.gpis.enabled = True


def _set_gpis_on_an_empty(sphere):
    empty = bpy.data.objects.new("Marker", None)
    bpy.context.scene.collection.objects.link(empty)
    empty.gpis.enabled = True


def _set_empty_mesh(sphere):
    mesh = bpy.data.meshes.new("Nothing")
    obj = bpy.data.objects.new("Nothing", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.gpis.enabled = True


def _set_points_only_mesh(sphere):
    mesh = bpy.data.meshes.new("Cloud")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [])
    obj = bpy.data.objects.new("Cloud", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.gpis.enabled = True


def _set_flat_mesh(sphere):
    mesh = bpy.data.meshes.new("Needle")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0)], [], [(0, 1, 2), (1, 2, 3)])
    obj = bpy.data.objects.new("Needle", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.gpis.enabled = True


def _set_zero_scale_camera(sphere):
    bpy.context.scene.camera.scale = (1.0, 0.0, 1.0)


def _set_object(name, value):
    def apply(sphere):
        setattr(sphere.gpis, name, value)
    return apply


def _set_anisotropic_nan(sphere):
    sphere.gpis.anisotropic = True
    sphere.gpis.lengthscales = (0.2, math.nan, 0.2)


def _set_rq_alpha_nan(sphere):
    sphere.gpis.kernel = "RATIONAL_QUADRATIC"
    sphere.gpis.rq_alpha = math.nan


def _set_render(name, value):
    def apply(sphere):
        setattr(bpy.context.scene.gpis_render, name, value)
    return apply


def _set_no_pass(sphere):
    blender_scenes.set_render(passes=(), output_path=bpy.context.scene.gpis_render.output_path)


def _set_huge_resolution(sphere):
    bpy.context.scene.render.resolution_x = 60000
    bpy.context.scene.render.resolution_y = 60000


def _set_panoramic_camera(sphere):
    bpy.context.scene.camera.data.type = "PANO"


def _set_camera_clip_inverted(sphere):
    bpy.context.scene.camera.data.clip_start = 10.0
    bpy.context.scene.camera.data.clip_end = 1.0


def _set_relative_output_unsaved(sphere):
    bpy.context.scene.gpis_render.output_path = "//frame.exr"


def _set_output_is_folder(sphere):
    bpy.context.scene.gpis_render.output_path = os.path.dirname(
        os.path.dirname(bpy.context.scene.gpis_render.output_path))


CASES = {
    "no camera": (_set_no_camera, r"no active camera"),
    "no GPIS object": (_set_no_gpis_object, r"no renderable object with GPIS"),
    "only hidden GPIS object": (_set_only_hidden_gpis_object, r"no renderable object with GPIS"),
    "curve": (_set_gpis_on_a_curve, r"'Path' is not a mesh"),
    "empty": (_set_gpis_on_an_empty, r"'Marker' is not a mesh"),
    "mesh without geometry": (_set_empty_mesh, r"'Nothing': the mesh has no faces"),
    "mesh without faces": (_set_points_only_mesh, r"'Cloud': the mesh has no faces"),
    "flat mesh": (_set_flat_mesh, r"'Needle': the mesh is degenerate"),
    "sigma NaN": (_set_object("sigma", math.nan), r"'Sphere': Sigma must be a positive"),
    "sigma zero": (_set_object("sigma", 0.0), r"'Sphere': Sigma must be a positive"),
    "lengthscale zero": (_set_object("lengthscale", 0.0),
                         r"'Sphere': Lengthscale must be a positive"),
    "lengthscale Y NaN": (_set_anisotropic_nan, r"'Sphere': Lengthscale Y must be a positive"),
    "alpha NaN": (_set_rq_alpha_nan, r"'Sphere': Alpha must be a positive"),
    "mean scale zero": (_set_object("mean_scale", 0.0),
                        r"'Sphere': Mean Scale must be a positive"),
    "mean offset NaN": (_set_object("mean_offset", math.nan),
                        r"'Sphere': Mean Offset must be finite"),
    "eta NaN": (_set_render("eta", math.nan), r"Eta must be finite"),
    "max conditioning one": (_set_render("n_max", 1), r"Max Conditioning must be 0"),
    "no pass": (_set_no_pass, r"no pass is selected"),
    "huge resolution": (_set_huge_resolution, r"60000 x 60000 pixels"),
    "panoramic camera": (_set_panoramic_camera, r"Camera 'Camera': panoramic cameras"),
    "camera of zero scale": (_set_zero_scale_camera, r"Camera 'Camera': matrix_world has a zero"),
    "inverted clip": (_set_camera_clip_inverted, r"Camera 'Camera': clip_end must be greater"),
    "relative output, unsaved file": (_set_relative_output_unsaved, r"not saved yet"),
    "output is a folder": (_set_output_is_folder, r"is a folder"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_reported_and_changes_nothing(valid_scene, case):
    sphere, output = valid_scene
    mutate, message = CASES[case]
    mutate(sphere)
    before = _counts()
    with pytest.raises(RuntimeError, match="^Error: .*" + message):
        bpy.ops.gpis.render_passes()
    assert _counts() == before
    assert not any(image.name.startswith("GPIS ") for image in bpy.data.images)
    assert not output.exists()
    assert not output.parent.exists()


@pytest.mark.parametrize("asked, kept", [(0.0, 1e-12), (1.0, 0.5)])
def test_eta_at_the_ends_of_its_range_is_clamped_to_a_value_that_renders(valid_scene, asked, kept):
    """Eta's limits are inside the open interval (0, 1) the render needs: setting
    it to 0 or 1 keeps the nearest limit, which renders (both used to be
    accepted by the property and refused by the render)."""
    sphere, output = valid_scene
    bpy.context.scene.gpis_render.eta = asked
    assert bpy.context.scene.gpis_render.eta == pytest.approx(kept, rel=1e-6)
    assert bpy.ops.gpis.render_passes() == {"FINISHED"}
    assert output.exists()


def test_the_valid_scene_renders(valid_scene):
    sphere, output = valid_scene
    bpy.ops.gpis.render_passes()
    assert output.exists()
    assert {"GPIS Alpha", "GPIS Depth", "GPIS Normal"} <= set(bpy.data.images.keys())
