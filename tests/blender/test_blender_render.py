"""The render operator against the core, its images and its OpenEXR file.

The reference is ``render_passes`` called directly on values this test reads
from Blender itself (camera and render settings, the mesh's own vertices and
loop triangles, the GPIS settings), with the same seed: the operator must add
nothing but the reading and the baking.  A march is not continuous in its
inputs (a last-bit change can change a step count and with it which random
numbers a ray uses), so the reference computes the world-space vertices and
the kernel rotation with the same float64 formulas as the extension, and a
separate test checks those against mathutils and scipy.
"""

import importlib

import bpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import blender_scenes

OpenEXR = pytest.importorskip("OpenEXR")

PASSES = ("Alpha", "Depth", "Normal", "Position", "Samples")
RESOLUTION = (20, 14)
SAMPLES = 2
SEED = 7
SDF_RESOLUTION = 40


def core(extension, name):
    return importlib.import_module(f"{extension}.gpis_addon.{name}")


@pytest.fixture
def two_objects(empty_file, tmp_path):
    """A sphere and a rotated, anisotropic rational quadratic torus."""
    blender_scenes.add_camera(location=(0.5, -7.0, 1.5), target=(0.3, 0.0, 0.0),
                              resolution=RESOLUTION)
    sphere = blender_scenes.add_gpis_uv_sphere(location=(-0.9, 0.0, 0.0), radius=0.8,
                                               sigma=0.1, lengthscale=0.3)
    sphere.gpis.mean_scale = 1.5
    sphere.gpis.mean_offset = 0.05
    torus = blender_scenes.add_gpis_torus(location=(1.2, 0.5, 0.2), rotation=(0.7, 0.3, 0.2),
                                          scale=(1.0, 0.7, 1.2), sigma=0.08, lengthscale=0.25)
    torus.gpis.kernel = "RATIONAL_QUADRATIC"
    torus.gpis.rq_alpha = 1.5
    torus.gpis.anisotropic = True
    torus.gpis.lengthscales = (0.3, 0.2, 0.4)
    output = tmp_path / "frame.exr"
    blender_scenes.set_render(samples=SAMPLES, passes=PASSES, output_path=str(output), seed=SEED,
                              sdf_resolution=SDF_RESOLUTION)
    return (sphere, torus), output


def world_mesh(obj):
    """World-space vertices (float64) and loop triangles of a modifier-free mesh."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    co = np.array([tuple(v.co) for v in mesh.vertices], dtype=np.float32).astype(np.float64)
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    triangles = np.array([tuple(t.vertices) for t in mesh.loop_triangles], dtype=np.int64)
    return co @ matrix[:3, :3].T + matrix[:3, 3], triangles


def polar_rotation(obj):
    """The rotation factor of the object's 3x3 world matrix (scale removed)."""
    u, _, vt = np.linalg.svd(np.array(obj.matrix_world, dtype=np.float64)[:3, :3])
    return u @ vt


def test_reference_values_match_blenders_own_transforms(two_objects):
    (sphere, torus), output = two_objects
    for obj in (sphere, torus):
        vertices, _ = world_mesh(obj)
        expected = np.array([tuple(obj.matrix_world @ v.co) for v in obj.data.vertices])
        np.testing.assert_allclose(vertices, expected, atol=1e-5)
    np.testing.assert_allclose(
        polar_rotation(torus),
        Rotation.from_euler(torus.rotation_mode.lower(), tuple(torus.rotation_euler)).as_matrix(),
        atol=1e-6)


def test_extension_reads_the_reference_values(extension, two_objects):
    (sphere, torus), output = two_objects
    job = importlib.import_module(extension + ".operators.render_job").read_job(bpy.context)
    assert [o.name for o in job.objects] == ["Sphere", "Torus"]
    for read, obj in zip(job.objects, (sphere, torus)):
        vertices, triangles = world_mesh(obj)
        np.testing.assert_array_equal(read.vertices, vertices)
        np.testing.assert_array_equal(read.triangles, triangles)
        assert read.mean_scale == pytest.approx(obj.gpis.mean_scale)
        assert read.mean_offset == pytest.approx(obj.gpis.mean_offset)
        assert read.kernel.sigma == pytest.approx(obj.gpis.sigma)
    np.testing.assert_array_equal(job.objects[1].kernel.rotation, polar_rotation(torus))
    np.testing.assert_allclose(job.objects[1].kernel.lengthscale, (0.3, 0.2, 0.4), rtol=1e-6)
    assert job.objects[1].kernel.alpha == pytest.approx(1.5)
    np.testing.assert_allclose(job.objects[0].kernel.lengthscale, 0.3, rtol=1e-6)
    assert (job.camera.width, job.camera.height) == RESOLUTION
    np.testing.assert_allclose(job.camera.matrix_world,
                               np.array(bpy.context.scene.camera.matrix_world), atol=1e-6)
    assert job.options.as_kwargs() == dict(samples=SAMPLES, passes=PASSES, method="adaptive",
                                           eta=pytest.approx(1e-3), n_steps=32, n_max=None,
                                           seed=SEED, workers=bpy.context.scene.render.threads)
    bpy.context.scene.render.threads_mode = "FIXED"
    bpy.context.scene.render.threads = 3
    reread = importlib.import_module(extension + ".operators.render_job").read_job(bpy.context)
    assert reread.options.workers == 3
    assert job.output_path == str(output)
    assert job.sdf_resolution == SDF_RESOLUTION


def reference_passes(extension, objects, method="adaptive"):
    """``render_passes`` on values read here, independently of the extension's reader."""
    camera_mod, kernels, means, mesh_sdf, field, render = (
        core(extension, n) for n in ("render.camera", "gp.kernels", "geometry.means", "geometry.mesh_sdf", "field",
                                     "render.passes"))
    render_job = importlib.import_module(extension + ".operators.render_job")
    scene = bpy.context.scene
    cam = scene.camera
    camera = camera_mod.Camera(
        matrix_world=[list(row) for row in cam.matrix_world],
        **{k: getattr(cam.data, k) for k in ("type", "lens", "sensor_width", "sensor_height",
                                             "sensor_fit", "ortho_scale", "shift_x", "shift_y",
                                             "clip_start", "clip_end")},
        **{k: getattr(scene.render, k) for k in ("resolution_x", "resolution_y",
                                                 "resolution_percentage", "pixel_aspect_x",
                                                 "pixel_aspect_y")})
    fields = []
    for obj in objects:
        vertices, triangles = world_mesh(obj)
        g = obj.gpis
        if g.anisotropic:
            rotation = polar_rotation(obj)
            lengthscale = tuple(g.lengthscales)
        else:
            rotation, lengthscale = None, g.lengthscale
        if g.kernel == "RATIONAL_QUADRATIC":
            kernel = kernels.RationalQuadratic(g.sigma, lengthscale, g.rq_alpha, rotation=rotation)
        else:
            kernel = kernels.SquaredExponential(g.sigma, lengthscale, rotation=rotation)
        # The documented truncation: a * B = BAND_SIGMAS * sigma + |b|.
        band = (render_job.BAND_SIGMAS * g.sigma + abs(g.mean_offset)) / g.mean_scale
        sdf = mesh_sdf.MeshSDF(vertices, triangles, resolution=SDF_RESOLUTION, band=band)
        fields.append(field.GPIS(means.AffineMean(sdf, g.mean_scale, g.mean_offset), kernel))
    return render.render_passes(fields, camera, samples=SAMPLES, passes=PASSES, method=method,
                                eta=scene.gpis_render.eta, n_steps=scene.gpis_render.n_steps,
                                seed=SEED)


def image_array(name):
    image = bpy.data.images[name]
    w, h = image.size
    pixels = np.empty(w * h * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    return pixels.reshape(h, w, 4)


def baked(name, channels):
    return image_array("GPIS " + name)[..., :channels]


CHANNELS = {"Alpha": 1, "Depth": 1, "Normal": 3, "Position": 3, "Samples": 1}


@pytest.mark.parametrize("method", ["ADAPTIVE", "UNIFORM"])
def test_operator_passes_equal_the_core_on_the_same_scene(extension, two_objects, method):
    objects, output = two_objects
    bpy.context.scene.gpis_render.method = method
    bpy.ops.gpis.render_passes()
    expected = reference_passes(extension, objects, method=method.lower())
    assert expected.samples_done == SAMPLES
    alpha = expected.passes["Alpha"]
    assert 0.05 < alpha.mean() < 0.95, "the scene must show both objects and background"
    for name in PASSES:
        got = baked(name, CHANNELS[name])
        assert got.shape == (RESOLUTION[1], RESOLUTION[0], CHANNELS[name])
        # The vertices differ in the last float32 bits (mathutils vs numpy).
        np.testing.assert_allclose(got, expected.passes[name], rtol=1e-5, atol=1e-4,
                                   err_msg=name)


def test_spawned_worker_processes_bake_the_same_images(extension, two_objects, monkeypatch):
    """Fresh worker interpreters (as on macOS and Windows) load the core under
    the extension's own module names, without Blender."""
    scene = bpy.context.scene
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 1
    bpy.ops.gpis.render_passes()
    one = {name: baked(name, CHANNELS[name]) for name in PASSES}
    spawned = []
    monkeypatch.setattr(core(extension, "workers"), "default_start_method",
                        lambda: spawned.append(1) or "spawn")
    scene.render.threads = 2
    # The grids are built again, by the spawned workers, not taken from the first render.
    importlib.import_module(f"{extension}.operators.render_job").SDF_GRIDS.clear()
    bpy.ops.gpis.render_passes()
    # Each SDF grid starts workers for its band (and again beyond it when the
    # band is wider than the exact one), and the render starts its own.
    assert len(spawned) >= 3, "the two SDF grids and the render start worker processes"
    for name in PASSES:
        np.testing.assert_array_equal(baked(name, CHANNELS[name]), one[name], err_msg=name)


def test_images_are_float_rgba_data_and_misses_have_background_depth(extension, two_objects):
    bpy.ops.gpis.render_passes()
    for name in PASSES:
        image = bpy.data.images["GPIS " + name]
        assert image.is_float
        assert tuple(image.size) == RESOLUTION
        assert image.colorspace_settings.is_data == (name != "Alpha"), name
        rgba = image_array(image.name)
        np.testing.assert_array_equal(rgba[..., 3], 1.0)
        if CHANNELS[name] == 1:
            np.testing.assert_array_equal(rgba[..., 1], rgba[..., 0])
            np.testing.assert_array_equal(rgba[..., 2], rgba[..., 0])
    alpha, depth = baked("Alpha", 1), baked("Depth", 1)
    background = core(extension, "render.passes").BACKGROUND_DEPTH
    assert np.any(alpha == 0)
    np.testing.assert_array_equal(depth[alpha == 0], np.float32(background))
    assert np.all(depth[alpha > 0] < 100.0)


def test_rerender_replaces_the_images(two_objects):
    bpy.ops.gpis.render_passes()
    first = baked("Depth", 1).copy()
    n_images = len(bpy.data.images)
    scene = bpy.context.scene
    scene.gpis_render.seed = SEED + 1
    bpy.ops.gpis.render_passes()
    assert len(bpy.data.images) == n_images
    assert not np.array_equal(baked("Depth", 1), first)
    scene.render.resolution_percentage = 50
    bpy.ops.gpis.render_passes()
    assert len(bpy.data.images) == n_images
    assert tuple(bpy.data.images["GPIS Depth"].size) == (RESOLUTION[0] // 2, RESOLUTION[1] // 2)


def test_exr_holds_the_baked_images_and_loads_as_multilayer(extension, two_objects):
    objects, output = two_objects
    bpy.ops.gpis.render_passes()
    with OpenEXR.File(str(output), separate_channels=True) as exr:
        channels = {name: np.array(c.pixels) for part in exr.parts
                    for name, c in part.channels.items()}
    with OpenEXR.File(str(output), header_only=True) as exr:
        header = dict(exr.parts[0].header)
    letters = {"Alpha": "A", "Depth": "Z", "Normal": "XYZ", "Position": "XYZ", "Samples": "X"}
    files = {"Samples": "GPISSamples"}
    assert set(channels) == {f"ViewLayer.{files.get(n, n)}.{c}" for n in PASSES for c in letters[n]}
    for name in PASSES:
        for c, letter in enumerate(letters[name]):
            stored = channels[f"ViewLayer.{files.get(name, name)}.{letter}"]
            # EXR rows run top to bottom, Image.pixels rows bottom to top.
            np.testing.assert_array_equal(stored[::-1], baked(name, 3)[..., c], err_msg=name)
    assert header["gpis/samples"] == SAMPLES
    assert header["gpis/seed"] == SEED
    assert header["gpis/method"] == "adaptive"
    assert header["gpis/objects"] == "Sphere, Torus"
    image = bpy.data.images.load(str(output))
    assert image.channels == 0  # reading a property loads the file; a multilayer image
    assert image.type == "MULTILAYER"  # has no single buffer, its passes are its layers
    tree = bpy.data.node_groups.new("Read EXR", "CompositorNodeTree")
    node = tree.nodes.new("CompositorNodeImage")
    node.image = image
    assert node.layer == "ViewLayer"
    assert {o.name for o in node.outputs} == {"Alpha", "Depth", "Normal", "Position", "GPISSamples"}


def test_no_output_path_writes_no_file(two_objects, tmp_path):
    objects, output = two_objects
    bpy.context.scene.gpis_render.output_path = ""
    bpy.ops.gpis.render_passes()
    assert "GPIS Alpha" in bpy.data.images
    assert list(tmp_path.iterdir()) == []


def test_objects_in_collections_that_do_not_render_are_skipped(extension, two_objects):
    """Blender leaves out an object whose collections are all excluded from the
    view layer or have Render visibility off (themselves or a parent); an
    object also linked to a shown collection renders."""
    (sphere, torus), _ = two_objects
    reading = importlib.import_module(extension + ".operators.scene_reading")
    scene = bpy.context.scene

    def names():
        return [o.name for o in reading.read_gpis_objects(scene, bpy.context.view_layer,
                                                          bpy.context.evaluated_depsgraph_get())]

    outer = bpy.data.collections.new("Outer")
    inner = bpy.data.collections.new("Inner")
    scene.collection.children.link(outer)
    outer.children.link(inner)
    inner.objects.link(torus)
    scene.collection.objects.unlink(torus)
    assert names() == ["Sphere", "Torus"]
    outer.hide_render = True
    assert names() == ["Sphere"]
    outer.hide_render = False
    inner.hide_render = True
    assert names() == ["Sphere"]
    inner.hide_render = False
    layer = bpy.context.view_layer.layer_collection.children["Outer"]
    layer.exclude = True
    assert names() == ["Sphere"]
    layer.exclude = False
    inner.hide_render = True
    shown = bpy.data.collections.new("Shown")
    scene.collection.children.link(shown)
    shown.objects.link(torus)
    assert names() == ["Sphere", "Torus"]


def test_modifiers_are_applied_and_hidden_objects_skipped(extension, two_objects):
    (sphere, torus), output = two_objects
    reading = importlib.import_module(extension + ".operators.scene_reading")
    subdivision = sphere.modifiers.new("Subdivision", "SUBSURF")
    subdivision.levels = 1
    torus.hide_render = True
    scene = bpy.context.scene
    objects = reading.read_gpis_objects(scene, bpy.context.view_layer,
                                        bpy.context.evaluated_depsgraph_get())
    assert [o.name for o in objects] == ["Sphere"]
    # The 32 x 16 UV sphere has 32 * 14 quads and 2 * 32 triangles; one
    # Catmull-Clark level splits a quad into 4 quads and a triangle into 3.
    assert len(objects[0].triangles) == 2 * (4 * 32 * 14 + 3 * 2 * 32)
    centre = np.array(sphere.matrix_world.translation)
    radii = np.linalg.norm(objects[0].vertices - centre, axis=1)
    assert radii.max() <= 0.8 + 1e-6
    assert radii.min() < 0.79  # Catmull-Clark pulls the face centres inwards


def test_depth_of_field_and_motion_blur_are_reported_as_ignored(extension, two_objects):
    """GPIS renders through a pinhole at one instant: a camera's Depth of Field
    and the scene's Motion Blur are named in warnings, by the operator and F12."""
    render_job = importlib.import_module(extension + ".operators.render_job")
    engine_job = importlib.import_module(extension + ".operators.engine_job")
    scene = bpy.context.scene

    def warnings():
        return (render_job.read_job(bpy.context, output=False).warnings,
                engine_job.read_engine_job(bpy.context.evaluated_depsgraph_get()).warnings)

    assert warnings() == ([], [])
    scene.camera.data.dof.use_dof = True
    scene.render.use_motion_blur = True
    for found in warnings():
        assert found == [f"Camera '{scene.camera.name}': Depth of Field is ignored; GPIS renders "
                         "through a pinhole, everything in focus",
                         "Motion Blur is ignored; GPIS renders each frame at one instant"]


def test_an_object_disabled_in_viewports_warns_that_its_modifiers_are_not_applied(extension,
                                                                               two_objects):
    """A viewport depsgraph does not evaluate an object disabled in viewports:
    the operator reads its mesh without modifiers, and says so, naming them;
    F12's render depsgraph applies them."""
    (sphere, _), _ = two_objects
    render_job = importlib.import_module(extension + ".operators.render_job")
    sample_mesh = importlib.import_module(extension + ".operators.sample_mesh")
    sphere.modifiers.new("Twice", "ARRAY")
    bpy.context.view_layer.update()
    job = render_job.read_job(bpy.context, output=False)
    applied = len(job.objects[0].triangles)
    assert job.warnings == []
    sphere.hide_viewport = True
    job = render_job.read_job(bpy.context, output=False)
    assert len(job.objects[0].triangles) == applied // 2
    expected = ("GPIS object 'Sphere' is disabled in viewports (itself or its collection), so "
                "Blender does not evaluate it there: its modifiers (Twice) are not applied here "
                "(F12 applies its render modifiers); enable it in viewports (the Outliner's "
                "screen icon, on the object or its collection) to use them")
    assert job.warnings == [expected]
    bpy.context.view_layer.objects.active = sphere
    assert sample_mesh.read_active_gpis_object(bpy.context).warnings == [expected]


def test_images_of_passes_not_rendered_again_are_removed_unless_in_use(extension, two_objects):
    """A render replaces the images of its passes and removes those an earlier
    render left for other passes, which would show it; an image a material
    uses is kept, and the report says it holds an earlier render."""
    render_job = importlib.import_module(extension + ".operators.render_job")
    operator = importlib.import_module(extension + ".operators.render_operator")
    settings = bpy.context.scene.gpis_render
    settings.output_path = ""

    def render(passes):
        for name in PASSES:
            setattr(settings, "pass_" + name.lower(), name in passes)
        job = render_job.read_job(bpy.context)
        return operator.store_result(job, job.run(), elapsed=1.0)

    render(("Alpha", "Depth", "Normal"))
    assert {"GPIS Alpha", "GPIS Depth", "GPIS Normal"} <= set(bpy.data.images.keys())
    level, message = render(("Alpha", "Depth"))
    assert "GPIS Normal" not in bpy.data.images and "earlier render" not in message
    material = bpy.data.materials.new("Uses Depth")
    node = material.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = bpy.data.images["GPIS Depth"]
    level, message = render(("Alpha",))
    assert "GPIS Depth" in bpy.data.images
    assert level == "WARNING" and message.endswith("; GPIS Depth still holds an earlier render "
                                                   "(in use, so not removed)")
