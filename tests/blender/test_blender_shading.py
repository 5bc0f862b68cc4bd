"""The Combined pass against Cycles, and the scene's lights, world and materials as read.

With a vanishing sigma a GPIS is its mean, so under direct light its
Combined pass must be Cycles' Combined pass of the same surface with a
Diffuse BSDF of the same colour, the same lights and camera, a transparent
film and a one-pixel box filter (Cycles then averages uniformly jittered
samples over each pixel, as the GPIS render does). The surfaces are an
infinite plane (``PlaneSDF`` against a large plane mesh) under every light
type, and a sphere (``SphereSDF`` against a smooth 128 x 64 UV sphere,
whose shading normals are within 1e-4 of the sphere's) under a sun.
Pixels are compared within 5 standard errors of the difference: the GPIS
image's own CombinedError and, for Cycles, the spread of renders with
``CYCLES_SEEDS`` seeds; plus ``1e-4`` of the peak value for float32 and the
tessellation.
"""

import importlib
import math

import bpy
import numpy as np
import pytest

import blender_scenes

OpenEXR = pytest.importorskip("OpenEXR")

RESOLUTION = (16, 16)
CYCLES_SEEDS = 8
CYCLES_SAMPLES = 256
GPIS_SAMPLES = 256
SIGMA = 1e-6


def core(extension, name):
    return importlib.import_module(f"{extension}.gpis_addon.{name}")


def ops(extension, name):
    return importlib.import_module(f"{extension}.operators.{name}")


def read_exr(path):
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        return {name: np.array(c.pixels)[::-1] for part in exr.parts
                for name, c in part.channels.items()}


def diffuse_material(color):
    material = bpy.data.materials.new("Diffuse")
    tree = material.node_tree
    for node in list(tree.nodes):
        tree.nodes.remove(node)
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    bsdf = tree.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.0
    tree.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return material


def add_light(kind, location=(0.0, 0.0, 0.0), rotation=(0.0, 0.0, 0.0), **values):
    data = bpy.data.lights.new(kind, kind)
    for name, value in values.items():
        setattr(data, name, value)
    obj = bpy.data.objects.new(kind.title(), data)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = location
    obj.rotation_euler = rotation
    bpy.context.view_layer.update()
    return obj


def cycles_combined(scene, tmp_path):
    """Mean RGBA (H, W, 4) of CYCLES_SEEDS renders and the standard error of that mean."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = CYCLES_SAMPLES
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.max_bounces = 0
    scene.cycles.pixel_filter_type = "BOX"
    scene.render.filter_size = 1.0
    scene.render.film_transparent = True
    scene.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
    scene.render.image_settings.color_depth = "32"
    images = []
    for seed in range(CYCLES_SEEDS):
        scene.cycles.seed = seed
        scene.render.filepath = str(tmp_path / f"cycles{seed}.exr")
        bpy.ops.render.render(write_still=True)
        channels = read_exr(scene.render.filepath)
        images.append(np.stack([channels[f"ViewLayer.Combined.{c}"] for c in "RGBA"], axis=-1))
    images = np.array(images, dtype=np.float64)
    return images.mean(axis=0), images.std(axis=0, ddof=1) / math.sqrt(CYCLES_SEEDS)


def gpis_combined(extension, scene, field, color, ray_length=None):
    reading = ops(extension, "scene_reading")
    lighting = ops(extension, "scene_lighting")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    camera = reading.read_camera(scene, depsgraph)
    shading = core(extension, "render.integrator").Shading(
        materials=[core(extension, "render.materials").Material(color)],
        lights=lighting.read_lights(scene, bpy.context.view_layer, depsgraph),
        world=lighting.read_world(scene), max_bounces=0,
        ray_length=np.inf if ray_length is None else ray_length)
    res = core(extension, "render.passes").render_passes(
        [field], camera, samples=GPIS_SAMPLES, passes=("Combined", "CombinedError"), seed=1,
        shading=shading)
    return (res.passes["Combined"].astype(np.float64),
            res.passes["CombinedError"].astype(np.float64), res.stats)


def assert_matches_cycles(gpis, gpis_error, cycles, cycles_error):
    """Per pixel and on the image means.

    Coverage is binomial in both renders: the alpha difference has the
    two-sample variance ``p (1 - p) (1 / S_gpis + 1 / S_cycles)`` with the
    pooled coverage ``p``, and a silhouette pixel's colour carries that
    variance times its radiance squared on top of the estimated errors
    (which miss it where one render happened to cover the whole pixel).
    """
    n_gpis, n_cycles = GPIS_SAMPLES, CYCLES_SEEDS * CYCLES_SAMPLES
    p = (gpis[..., 3:] * n_gpis + cycles[..., 3:] * n_cycles) / (n_gpis + n_cycles)
    coverage = p * (1 - p) * (1 / n_gpis + 1 / n_cycles)
    radiance = np.maximum(gpis[..., :3], cycles[..., :3]) / np.maximum(p, 1e-12)
    variance = np.concatenate([gpis_error**2 + cycles_error[..., :3] ** 2 + coverage * radiance**2,
                               coverage], axis=-1)
    error = np.sqrt(variance)
    peak = cycles[..., :3].max()
    tolerance = 5.0 * error + 1e-4 * peak
    diff = np.abs(gpis - cycles)
    worst = np.unravel_index(np.argmax(diff - tolerance), diff.shape)
    assert np.all(diff <= tolerance), (worst, gpis[worst], cycles[worst], tolerance[worst])
    # The image means, where the per-pixel noise averages out.
    n = diff[..., 0].size
    mean_error = 5.0 * np.sqrt(np.sum(variance, axis=(0, 1))) / n + 1e-4 * peak
    mean_diff = np.abs(gpis.mean(axis=(0, 1)) - cycles.mean(axis=(0, 1)))
    assert np.all(mean_diff <= mean_error), (gpis.mean(axis=(0, 1)), cycles.mean(axis=(0, 1)),
                                             mean_error)
    assert peak > 0.0


@pytest.fixture
def plane_scene(empty_file):
    scene = bpy.context.scene
    camera = blender_scenes.add_camera(location=(0.0, 0.0, 10.0), target=(0.0, 0.0, 0.0),
                                       resolution=RESOLUTION, camera_type="ORTHO",
                                       ortho_scale=3.0)
    camera.rotation_euler = (0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    bpy.ops.mesh.primitive_plane_add(size=60.0)
    bpy.context.active_object.data.materials.append(diffuse_material((0.8, 0.6, 0.4)))
    return scene


LIGHTS = {
    "sun": dict(kind="SUN", rotation=(0.5, 0.2, 0.0), energy=2.0, angle=math.radians(10.0)),
    "point": dict(kind="POINT", location=(0.3, -0.2, 1.5), energy=60.0, shadow_soft_size=0.0),
    "point sphere": dict(kind="POINT", location=(0.3, -0.2, 1.5), energy=60.0,
                         shadow_soft_size=0.4, use_soft_falloff=False),
    "point soft falloff": dict(kind="POINT", location=(0.3, -0.2, 1.5), energy=60.0,
                               shadow_soft_size=0.4, use_soft_falloff=True),
    "spot": dict(kind="SPOT", location=(0.0, 0.0, 1.2), rotation=(0.3, 0.0, 0.0), energy=80.0,
                 shadow_soft_size=0.0, spot_size=math.radians(70.0), spot_blend=0.3),
    "area square": dict(kind="AREA", location=(0.2, 0.0, 1.5), rotation=(0.4, 0.0, 0.0),
                        energy=40.0, shape="SQUARE", size=1.0),
    "area rectangle": dict(kind="AREA", location=(0.0, 0.3, 1.5), energy=40.0,
                           shape="RECTANGLE", size=1.5, size_y=0.5),
    "area disk": dict(kind="AREA", location=(0.0, 0.0, 1.5), energy=40.0, shape="DISK", size=1.2),
    "area ellipse": dict(kind="AREA", location=(-0.2, 0.0, 1.5), rotation=(0.0, 0.3, 0.0),
                         energy=40.0, shape="ELLIPSE", size=1.4, size_y=0.6),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(LIGHTS))
def test_plane_under_each_light_matches_cycles(extension, plane_scene, tmp_path, name):
    values = dict(LIGHTS[name])
    add_light(values.pop("kind"), **values)
    field = core(extension, "field").GPIS(core(extension, "geometry.means").PlaneSDF([0, 0, 1], 0.0),
                                          core(extension, "gp.kernels").SquaredExponential(SIGMA, 0.3))
    gpis, gpis_error, stats = gpis_combined(extension, plane_scene, field, (0.8, 0.6, 0.4),
                                            ray_length=20.0)
    # A camera ray misses the plane only when the marcher steps over its
    # crossing, an event of probability at most eta = 1e-3 per step; the few
    # pixels concerned average one sample fewer.
    assert stats["rays"] - stats["hits"] <= 1e-3 * stats["rays"]
    alpha = gpis[..., 3:]
    gpis = np.concatenate([gpis[..., :3] / alpha, np.ones_like(alpha)], axis=-1)
    cycles, cycles_error = cycles_combined(plane_scene, tmp_path)
    assert_matches_cycles(gpis, gpis_error / alpha, cycles, cycles_error)


@pytest.mark.slow
def test_zero_variance_sphere_under_a_sun_matches_cycles(extension, empty_file, tmp_path):
    scene = bpy.context.scene
    blender_scenes.add_camera(location=(1.0, -5.0, 1.5), resolution=(20, 20))
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0, segments=128, ring_count=64)
    bpy.ops.object.shade_smooth()
    color = (0.8, 0.5, 0.2)
    bpy.context.active_object.data.materials.append(diffuse_material(color))
    add_light("SUN", rotation=(0.9, 0.0, 1.2), energy=3.0)
    field = core(extension, "field").GPIS(core(extension, "geometry.means").SphereSDF([0, 0, 0], 1.0),
                                          core(extension, "gp.kernels").SquaredExponential(SIGMA, 0.3))
    gpis, gpis_error, stats = gpis_combined(extension, scene, field, color)
    assert stats["shadow_rays"] > 0 and stats["bounce_rays"] == 0
    cycles, cycles_error = cycles_combined(scene, tmp_path)
    covered = cycles[..., 3] > 0.99
    assert covered.sum() > 50 and np.any(covered & (cycles[..., 0] < 0.02))   # terminator in view
    assert_matches_cycles(gpis, gpis_error, cycles, cycles_error)


def test_lights_are_read_as_cycles_renders_them(extension, empty_file):
    lighting = ops(extension, "scene_lighting")
    lights_module = core(extension, "render.lights")
    sun = add_light("SUN", rotation=(0.3, 0.0, 0.0), energy=2.0, angle=0.1, exposure=1.0,
                    color=(1.0, 0.5, 0.25))
    point = add_light("POINT", location=(1, 2, 3), energy=10.0, shadow_soft_size=0.5,
                      normalize=False, use_soft_falloff=False)
    spot = add_light("SPOT", location=(0, 0, 2), energy=20.0, spot_size=1.0, spot_blend=0.2,
                     use_temperature=True, temperature=3000.0)
    area = add_light("AREA", location=(0, 0, 3), energy=30.0, shape="ELLIPSE", size=2.0,
                     size_y=1.0)
    area.scale = (2.0, 1.0, 1.0)
    portal = add_light("AREA", energy=100.0)
    portal.data.cycles.is_portal = True
    hidden = add_light("POINT", energy=100.0)
    hidden.hide_render = True
    in_hidden_collection = add_light("SUN", energy=100.0)
    off = bpy.data.collections.new("Render Off")
    bpy.context.scene.collection.children.link(off)
    off.objects.link(in_hidden_collection)
    bpy.context.scene.collection.objects.unlink(in_hidden_collection)
    off.hide_render = True
    bpy.context.view_layer.update()
    read = lighting.read_lights(bpy.context.scene, bpy.context.view_layer,
                                bpy.context.evaluated_depsgraph_get())
    assert [type(x).__name__ for x in read] == ["SunLight", "PointLight", "SpotLight", "AreaLight"]
    s, p, sp, a = read
    np.testing.assert_allclose(s.irradiance, [4.0, 2.0, 1.0])
    np.testing.assert_allclose(s.direction, np.array(sun.matrix_world)[:3, 2])
    assert s.angle == pytest.approx(0.1)
    np.testing.assert_allclose(p.position, [1, 2, 3])
    assert not p.soft_falloff and p.radius == pytest.approx(0.5)
    np.testing.assert_allclose(p.intensity, 10.0 * 4 * math.pi * 0.25 / (4 * math.pi))
    np.testing.assert_allclose(sp.axis, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(sp.intensity, 20.0 / (4 * math.pi) * np.array(spot.data.temperature_color))
    assert sp.spot_size == pytest.approx(1.0) and sp.spot_blend == pytest.approx(0.2)
    assert a.area == pytest.approx(math.pi * 2.0 * 1.0 * 2.0 / 4.0 * 2.0 / 2.0)
    np.testing.assert_allclose(a.radiance, 30.0 / (math.pi * a.area))
    assert isinstance(a, lights_module.AreaLight)


@pytest.mark.parametrize("setup,message", [
    (lambda light: setattr(light.data, "energy", -1.0), "power"),
    (lambda light: setattr(light.data, "use_nodes", True), "node trees"),
])
def test_unsupported_lights_are_refused_by_name(extension, empty_file, setup, message):
    lighting = ops(extension, "scene_lighting")
    reading = ops(extension, "scene_reading")
    light = add_light("POINT", energy=10.0)
    setup(light)
    with pytest.raises(reading.SceneError, match=f"Light 'Point'.*{message}"):
        lighting.read_lights(bpy.context.scene, bpy.context.view_layer,
                             bpy.context.evaluated_depsgraph_get())


def test_world_background_is_read_as_a_constant_radiance(extension, empty_file):
    lighting = ops(extension, "scene_lighting")
    reading = ops(extension, "scene_reading")
    scene = bpy.context.scene
    assert np.all(lighting.read_world(scene) == 0.0)
    scene.world = bpy.data.worlds.new("Sky")
    background = scene.world.node_tree.nodes["Background"]
    background.inputs["Color"].default_value = (0.5, 0.25, 1.0, 1.0)
    background.inputs["Strength"].default_value = 2.0
    np.testing.assert_allclose(lighting.read_world(scene), [1.0, 0.5, 2.0])
    sky = scene.world.node_tree.nodes.new("ShaderNodeTexSky")
    scene.world.node_tree.links.new(sky.outputs[0], background.inputs["Color"])
    with pytest.raises(reading.SceneError, match="World 'Sky'.*constant"):
        lighting.read_world(scene)


def test_shading_settings_survive_save_and_reload(extension, empty_file, tmp_path):
    obj = bpy.data.objects.new("Blob", bpy.data.meshes.new("Blob"))
    bpy.context.scene.collection.objects.link(obj)
    obj.gpis.surface = "MIX"
    obj.gpis.mirror_mix = 0.25
    settings = bpy.context.scene.gpis_render
    settings.max_bounces = 7
    settings.memory_model = "GLOBAL"
    settings.pass_combined = True
    settings.pass_combined_error = True
    path = str(tmp_path / "shading.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    blob = bpy.data.objects["Blob"].gpis
    assert blob.surface == "MIX" and blob.mirror_mix == pytest.approx(0.25)
    settings = bpy.context.scene.gpis_render
    assert (settings.max_bounces, settings.memory_model) == (7, "GLOBAL")
    assert settings.enabled_passes()[-2:] == ("Combined", "CombinedError")
    material = ops(extension, "scene_reading").read_material(bpy.data.objects["Blob"], blob)
    assert material.mirror == pytest.approx(0.25)
    np.testing.assert_allclose(material.color, [0.8, 0.8, 0.8], rtol=1e-6)


def test_operator_writes_the_combined_pass_and_its_image(extension, empty_file, tmp_path):
    scene = bpy.context.scene
    blender_scenes.add_camera(location=(0.0, -5.0, 1.0), resolution=(16, 12))
    sphere = blender_scenes.add_gpis_uv_sphere(sigma=0.05, lengthscale=0.3)
    sphere.gpis.surface = "MIX"
    sphere.gpis.mirror_mix = 0.3
    sphere.gpis.color = (0.9, 0.6, 0.3)
    add_light("SUN", rotation=(0.7, 0.0, 0.4), energy=3.0)
    scene.world = bpy.data.worlds.new("Sky")
    scene.world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.1, 0.1, 0.2, 1)
    output = tmp_path / "shaded.exr"
    settings = blender_scenes.set_render(samples=4, passes=("Alpha",), output_path=str(output),
                                         seed=3, sdf_resolution=32)
    settings.pass_combined = settings.pass_combined_error = True
    settings.max_bounces = 2
    bpy.ops.gpis.render_passes()

    channels = read_exr(output)
    combined = np.stack([channels[f"ViewLayer.Combined.{c}"] for c in "RGBA"], axis=-1)
    assert {f"ViewLayer.CombinedError.{c}" for c in "RGB"} <= set(channels)
    np.testing.assert_array_equal(combined[..., 3], channels["ViewLayer.Alpha.A"])
    header = core(extension, "render.exr").read_exr_attributes(str(output))
    assert header["gpis/max_bounces"] == 2 and header["gpis/memory_model"] == "renewal+"
    image = bpy.data.images["GPIS Combined"]
    assert image.alpha_mode == "PREMUL" and not image.colorspace_settings.is_data
    assert bpy.data.images["GPIS CombinedError"].colorspace_settings.is_data
    pixels = np.empty(16 * 12 * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    np.testing.assert_array_equal(pixels.reshape(12, 16, 4), combined)
    # The operator adds nothing to the core: same scene values, same seed, same image.
    job = ops(extension, "render_job").read_job(bpy.context)
    core_result = core(extension, "render.passes").render_passes(
        job.build_fields(), job.camera, shading=job.shading, **job.options.as_kwargs())
    np.testing.assert_array_equal(core_result.passes["Combined"], combined)
    assert combined[..., :3].max() > 0.05 and np.all(np.isfinite(combined))


def test_angles_at_the_top_of_their_sliders_are_read_as_pi(extension, empty_file):
    """Blender keeps a sun's Angle and a spot's Size as float32: 180 degrees is
    float32(pi), just above pi, and is read as pi."""
    lighting = ops(extension, "scene_lighting")
    sun = add_light("SUN", angle=math.pi)
    spot = add_light("SPOT", spot_size=math.pi)
    assert sun.data.angle > math.pi and spot.data.spot_size > math.pi
    read = lighting.read_lights(bpy.context.scene, bpy.context.view_layer,
                                bpy.context.evaluated_depsgraph_get())
    assert [x.angle if type(x).__name__ == "SunLight" else x.spot_size for x in read] == [math.pi, math.pi]
