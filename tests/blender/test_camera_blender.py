"""The camera model against Blender's own projection (headless bpy).

Points along every checked pixel-centre ray must project back through
``bpy_extras.object_utils.world_to_camera_view`` onto the pixel centre's
normalised frame coordinates, and the camera depth it returns must equal
``Camera.planar_depth``. mathutils works in float32, hence the 1e-6 bounds.
"""


import itertools
import os

import sys


import numpy as np
import pytest

import bpy  # noqa: E402  (private user resources: tests/blender/conftest.py)
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
from mathutils import Euler, Matrix, Vector  # noqa: E402

from gpis_addon.render.camera import Camera  # noqa: E402

CAMERA_FIELDS = ("type", "lens", "sensor_width", "sensor_height", "sensor_fit", "ortho_scale",
                 "shift_x", "shift_y", "clip_start", "clip_end")
RENDER_FIELDS = ("resolution_x", "resolution_y", "resolution_percentage", "pixel_aspect_x",
                 "pixel_aspect_y")


def camera_from_blender(cam_object, scene):
    """Build a Camera from a Blender camera object and the scene's render settings."""
    values = {name: getattr(cam_object.data, name) for name in CAMERA_FIELDS}
    values.update({name: getattr(scene.render, name) for name in RENDER_FIELDS})
    return Camera(matrix_world=cam_object.matrix_world, **values)


# Resolutions divide exactly by the percentage: view_frame (behind
# world_to_camera_view) uses the aspect of the full resolution, renders use
# the truncated pixel counts.
GRID = list(itertools.product(
    ("PERSP", "ORTHO"),
    ("AUTO", "HORIZONTAL", "VERTICAL"),
    ((40, 30), (30, 40)),
    ((1.0, 1.0), (2.0, 1.0), (1.0, 1.5)),
    ((0.0, 0.0), (0.13, -0.21)),
    (100, 50),
))


@pytest.fixture
def scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def make_camera_object(scene, kind, fit, resolution, aspect, shift, percentage):
    data = bpy.data.cameras.new("GPISTestCamera")
    data.type = kind
    data.sensor_fit = fit
    data.lens = 42.0
    data.sensor_width = 30.0
    data.sensor_height = 20.0
    data.ortho_scale = 3.5
    data.shift_x, data.shift_y = shift
    data.clip_start = 0.3
    data.clip_end = 50.0
    obj = bpy.data.objects.new("GPISTestCamera", data)
    scene.collection.objects.link(obj)
    scene.camera = obj
    obj.location = (0.7, -1.1, 0.4)
    obj.rotation_euler = (1.1, -0.2, 0.6)
    obj.scale = (1.7, 0.6, 2.2)
    render = scene.render
    render.resolution_x, render.resolution_y = resolution
    render.pixel_aspect_x, render.pixel_aspect_y = aspect
    render.resolution_percentage = percentage
    bpy.context.view_layer.update()
    return obj


def checked_pixels(width, height):
    corners = [(0, 0), (width - 1, 0), (0, height - 1), (width - 1, height - 1)]
    rng = np.random.default_rng(width * 1000 + height)
    inner = zip(rng.integers(0, width, 8), rng.integers(0, height, 8))
    return corners + [(width // 2, height // 2)] + [(int(i), int(j)) for i, j in inner]


@pytest.mark.parametrize("kind, fit, resolution, aspect, shift, percentage", GRID)
def test_pixel_centre_rays_project_onto_pixel_centres(scene, kind, fit, resolution, aspect,
                                                      shift, percentage):
    obj = make_camera_object(scene, kind, fit, resolution, aspect, shift, percentage)
    cam = camera_from_blender(obj, scene)
    W, H = cam.width, cam.height
    assert (W, H) == (resolution[0] * percentage // 100, resolution[1] * percentage // 100)
    pixels = checked_pixels(W, H)
    px = np.array([i + 0.5 for i, _ in pixels])
    py = np.array([j + 0.5 for _, j in pixels])
    origins, directions, t_min, t_max = cam.rays(px, py)
    for k in range(len(pixels)):
        for t in (t_min[k], 1.0, 3.0):
            point = origins[k] + t * directions[k]
            ndc = world_to_camera_view(scene, obj, Vector(point))
            assert ndc.x == pytest.approx(px[k] / W, abs=1e-6)
            assert ndc.y == pytest.approx(py[k] / H, abs=1e-6)
            assert ndc.z == pytest.approx(cam.planar_depth(point[None])[0], abs=1e-6)
        assert cam.planar_depth((origins[k] + t_min[k] * directions[k])[None])[0] == \
            pytest.approx(obj.data.clip_start, rel=1e-12)
        assert cam.planar_depth((origins[k] + t_max[k] * directions[k])[None])[0] == \
            pytest.approx(obj.data.clip_end, rel=1e-12)


def test_camera_matrix_is_normalised_like_blender(scene):
    obj = make_camera_object(scene, "PERSP", "AUTO", (40, 30), (1.0, 1.0), (0.0, 0.0), 100)
    cam = camera_from_blender(obj, scene)
    np.testing.assert_allclose(cam.matrix_world, np.array(obj.matrix_world.normalized()),
                               atol=1e-6)


CYCLES_CASES = [
    ("PERSP", "AUTO", (24, 18), (0.1, -0.05)),
    ("PERSP", "AUTO", (18, 24), (0.0, 0.12)),
    ("PERSP", "VERTICAL", (24, 18), (-0.08, 0.0)),
    ("ORTHO", "HORIZONTAL", (24, 18), (0.1, 0.07)),
]


def render_cycles_passes(scene, tmp_path):
    """One Cycles sample with a 0.01 px filter: the passes at (almost) pixel centres."""
    from gpis_addon.render.exr import read_multilayer_exr

    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.cycles.filter_width = 0.01
    scene.cycles.device = "CPU"
    layer = scene.view_layers[0]
    layer.use_pass_z = True
    layer.use_pass_position = True
    settings = scene.render.image_settings
    settings.media_type = "MULTI_LAYER_IMAGE"
    settings.color_depth = "32"
    scene.render.filepath = str(tmp_path / "cycles")
    bpy.ops.render.render(write_still=True)
    files = sorted(tmp_path.glob("cycles*.exr"))
    assert len(files) == 1
    return read_multilayer_exr(files[0], layer=layer.name)


@pytest.mark.parametrize("kind, fit, resolution, shift", CYCLES_CASES)
def test_cycles_hits_lie_on_the_pixel_centre_rays(scene, tmp_path, kind, fit, resolution, shift):
    obj = make_camera_object(scene, kind, fit, resolution, (1.0, 1.0), shift, 100)
    cam = camera_from_blender(obj, scene)
    # a large tilted plane 4 to 6 units in front of the camera fills the frame
    bpy.ops.mesh.primitive_plane_add(size=60.0)
    plane = bpy.context.active_object
    tilt = Euler((0.3, -0.2, 0.0)).to_matrix().to_4x4()
    plane.matrix_world = obj.matrix_world.normalized() @ Matrix.Translation((0, 0, -5)) @ tilt
    passes = render_cycles_passes(scene, tmp_path)
    H, W = cam.height, cam.width
    position = passes["Position"].reshape(-1, 3).astype(np.float64)
    depth = passes["Depth"].reshape(-1).astype(np.float64)
    assert np.all(depth < 1e9), "every pixel must see the plane"
    px, py = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    origins, directions, _, _ = cam.rays(px, py)
    rel = position - origins
    along = np.einsum("ij,ij->i", rel, directions)
    off_ray = np.linalg.norm(rel - along[:, None] * directions, axis=1)
    # size of a pixel on the view plane at the hit's depth
    x0, _ = cam.view_plane(0.0, 0.0)
    x1, _ = cam.view_plane(1.0, 0.0)
    pixel = abs(x1 - x0) * (depth if kind == "PERSP" else 1.0)
    # the 0.01 px filter moves Cycles' sample by at most 0.005 px per axis
    assert np.max(off_ray / pixel) < 0.01
    np.testing.assert_allclose(cam.planar_depth(position), depth, rtol=2e-6)
