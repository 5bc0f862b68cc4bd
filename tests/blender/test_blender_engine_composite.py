"""A GPIS sphere composited into a Cycles render by ``gpis.composite_setup``.

Cube A stands in front of the sphere's left part, cube B behind its right
part; both emit a flat colour so that one Cycles sample with a tiny filter
gives exact pixels.  The composite must be, per pixel, the GPIS render of
the companion scene over the Cycles render (premultiplied) where the GPIS
depth is the nearer, and the Cycles render elsewhere, each read from its
own F12 render.  Cube
pixels in front of the sphere then show the cube, and sphere pixels in
front of cube B show the sphere.
"""

import bpy
import numpy as np
import pytest

import blender_scenes
from test_blender_engine import read_exr, use_multilayer_exr

OpenEXR = pytest.importorskip("OpenEXR")

SIZE = (24, 16)


def emitting_cube(name, size, location, color):
    bpy.ops.mesh.primitive_cube_add(size=size, location=location)
    cube = bpy.context.active_object
    cube.name = name
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.clear()
    emission = tree.nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = (*color, 1.0)
    output = tree.nodes.new("ShaderNodeOutputMaterial")
    tree.links.new(emission.outputs["Emission"], output.inputs["Surface"])
    cube.data.materials.append(material)
    return cube


@pytest.fixture
def scene(empty_file, tmp_path):
    blender_scenes.add_camera(location=(0.0, -6.0, 0.0), resolution=SIZE)
    blender_scenes.add_gpis_uv_sphere(radius=1.0, sigma=0.01, lengthscale=0.3)
    blender_scenes.set_render(samples=2, seed=1, sdf_resolution=40, passes=("Alpha",))
    emitting_cube("Front", 0.8, (-0.6, -1.6, 0.0), (1.0, 0.0, 0.0))
    emitting_cube("Back", 1.2, (1.0, 1.4, 0.3), (0.0, 1.0, 0.0))
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.cycles.device = "CPU"
    scene.cycles.use_denoising = False
    scene.cycles.filter_width = 0.01
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 1
    use_multilayer_exr(scene.render.image_settings)
    return scene


def test_the_composite_is_the_depth_combination_of_cycles_and_gpis(scene, tmp_path):
    bpy.ops.gpis.composite_setup()
    companion = bpy.data.scenes[scene.name + " GPIS"]
    sphere = bpy.data.objects["Sphere"]
    assert companion.render.engine == "GPIS" and companion.camera == scene.camera
    cubes = {bpy.data.objects["Front"], bpy.data.objects["Back"]}
    assert set(companion.objects) == {sphere, scene.camera} | cubes
    holdouts = bpy.data.collections[companion.name + " Holdouts"]
    assert set(holdouts.objects) == cubes
    assert companion.view_layers[0].layer_collection.children[holdouts.name].holdout
    assert not sphere.visible_camera and not sphere.visible_shadow

    scene.render.filepath = str(tmp_path / "main.exr")
    bpy.ops.render.render(write_still=True, scene=scene.name)
    use_multilayer_exr(companion.render.image_settings)
    companion.render.filepath = str(tmp_path / "gpis.exr")
    bpy.ops.render.render(write_still=True, scene=companion.name)

    composite = read_exr(tmp_path / "main.exr", layer="Composite")["Combined"]
    main = read_exr(tmp_path / "main.exr")
    gpis = read_exr(tmp_path / "gpis.exr")
    cycles, cycles_depth = main["Combined"], main["Depth"][..., 0]
    gpis_image, gpis_depth = gpis["Combined"], gpis["Depth"][..., 0]

    gpis_nearer = gpis_depth < cycles_depth
    over = gpis_image + cycles * (1.0 - gpis_image[..., 3:])
    expected = np.where(gpis_nearer[..., None], over, cycles)
    np.testing.assert_allclose(composite, expected, atol=1e-4)

    red, green = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    sphere_hit = gpis_image[..., 3] == 1.0
    front = np.all(np.abs(cycles[..., :3] - red) < 1e-4, axis=-1)
    back = np.all(np.abs(cycles[..., :3] - green) < 1e-4, axis=-1)
    # the Front cube is a holdout: no GPIS coverage inside its silhouette (at
    # its edges, jittered GPIS samples may pass beside it; Cycles samples the
    # pixel centre)
    inside = front.copy()
    inside[1:-1, 1:-1] &= (front[:-2, 1:-1] & front[2:, 1:-1] & front[1:-1, :-2]
                           & front[1:-1, 2:])
    inside[[0, -1]] = inside[:, [0, -1]] = False
    covered = gpis_image[..., 3] > 0
    assert inside.sum() >= 4 and not np.any(covered & inside)
    sphere_hit = gpis_image[..., 3] == 1.0
    cube_in_front = inside
    sphere_in_front = back & sphere_hit
    assert cube_in_front.sum() >= 4 and sphere_in_front.sum() >= 4
    assert np.all(np.abs(composite[cube_in_front][:, :3] - red) < 1e-4)
    assert np.all(np.abs(composite[sphere_in_front][:, :3] - 1.0) < 1e-4)


def test_the_setup_needs_gpis_objects_and_another_engine(scene):
    bpy.data.objects["Sphere"].gpis.enabled = False
    with pytest.raises(RuntimeError, match="no renderable mesh with GPIS enabled"):
        bpy.ops.gpis.composite_setup()
    scene.render.engine = "GPIS"
    assert not bpy.ops.gpis.composite_setup.poll()


def test_render_animation_composites_each_frame_of_the_companion(scene, tmp_path):
    sphere = bpy.data.objects["Sphere"]
    for frame, x in ((1, -0.6), (2, 0.6)):
        sphere.location.x = x
        sphere.keyframe_insert("location", index=0, frame=frame)
    scene.frame_start, scene.frame_end = 1, 2
    scene.frame_set(1)
    bpy.ops.gpis.composite_setup()
    companion = bpy.data.scenes[scene.name + " GPIS"]
    scene.render.filepath = str(tmp_path / "main_#")
    bpy.ops.render.render(animation=True, scene=scene.name)
    use_multilayer_exr(companion.render.image_settings)
    composites = []
    for frame in (1, 2):
        scene.frame_set(frame)  # the companion follows
        assert companion.frame_current == frame
        companion.render.filepath = str(tmp_path / f"gpis_{frame}.exr")
        bpy.ops.render.render(write_still=True, scene=companion.name)
        main = read_exr(tmp_path / f"main_{frame}.exr")
        gpis = read_exr(tmp_path / f"gpis_{frame}.exr")
        composite = read_exr(tmp_path / f"main_{frame}.exr", layer="Composite")["Combined"]
        over = gpis["Combined"] + main["Combined"] * (1.0 - gpis["Combined"][..., 3:])
        nearer = gpis["Depth"][..., 0] < main["Depth"][..., 0]
        np.testing.assert_allclose(composite, np.where(nearer[..., None], over, main["Combined"]),
                                   atol=1e-4, err_msg=str(frame))
        composites.append(gpis["Combined"][..., 3])
    # the sphere moved between the frames
    columns = np.arange(SIZE[0])
    centroids = [np.sum(a.sum(axis=0) * columns) / a.sum() for a in composites]
    assert centroids[0] < centroids[1] - 2


def test_a_second_setup_follows_the_changes_of_the_scene(scene):
    """Run again after GPIS is turned off on one object and on on another, the
    setup gives the first back the ray visibilities it had (the user's own
    choices included), moves each to its place (GPIS object or holdout), and
    rebuilds its own compositor tree instead of adding another; a node group
    of the user's stays in the file."""
    sphere, front = bpy.data.objects["Sphere"], bpy.data.objects["Front"]
    sphere.visible_shadow = False  # the user's own choice, kept
    users_tree = bpy.data.node_groups.new("Mine", "CompositorNodeTree")
    scene.compositing_node_group = users_tree
    bpy.ops.gpis.composite_setup()
    companion = bpy.data.scenes[scene.name + " GPIS"]
    holdouts = bpy.data.collections[companion.name + " Holdouts"]
    tree = scene.compositing_node_group
    assert tree != users_tree and "Mine" in bpy.data.node_groups and users_tree.use_fake_user
    assert not sphere.visible_camera and not sphere.visible_shadow

    sphere.gpis.enabled = False
    front.gpis.enabled = True
    bpy.ops.gpis.composite_setup()
    assert sphere.visible_camera and sphere.visible_diffuse and not sphere.visible_shadow
    assert not front.visible_camera and not front.visible_shadow
    assert set(holdouts.objects) == {sphere, bpy.data.objects["Back"]}
    assert front in set(companion.collection.objects) and sphere not in set(companion.collection.objects)
    assert scene.compositing_node_group == tree
    assert sorted(g.name for g in bpy.data.node_groups if g.bl_idname == "CompositorNodeTree") == \
        ["GPIS Composite", "Mine"]
    assert [s.name for s in tree.interface.items_tree] == ["Image"]


def test_a_setup_made_by_the_previous_release_is_taken_over(scene):
    """The previous release's setup left no notes: its node group (by its name)
    is rebuilt in place, and a mesh it hid that is no longer GPIS gets every
    ray back."""
    sphere = bpy.data.objects["Sphere"]
    bpy.ops.gpis.composite_setup()
    tree = scene.compositing_node_group
    del tree["gpis_composite_of"]
    del sphere["gpis_hidden_rays"]
    sphere.gpis.enabled = False
    bpy.data.objects["Front"].gpis.enabled = True
    bpy.ops.gpis.composite_setup()
    assert scene.compositing_node_group == tree
    assert all(getattr(sphere, attr) for attr in ("visible_camera", "visible_diffuse", "visible_glossy",
                                                  "visible_transmission", "visible_volume_scatter",
                                                  "visible_shadow"))


def test_objects_the_scene_does_not_render_stay_out_of_the_composite(scene):
    """A GPIS object or a mesh in a collection with Render visibility off is
    neither a GPIS object nor a holdout of the companion scene."""
    off = bpy.data.collections.new("Off")
    scene.collection.children.link(off)
    off.hide_render = True
    back = bpy.data.objects["Back"]
    off.objects.link(back)
    scene.collection.objects.unlink(back)
    bpy.ops.gpis.composite_setup()
    companion = bpy.data.scenes[scene.name + " GPIS"]
    holdouts = bpy.data.collections[companion.name + " Holdouts"]
    assert set(holdouts.objects) == {bpy.data.objects["Front"]}
    sphere = bpy.data.objects["Sphere"]
    off.objects.link(sphere)
    scene.collection.objects.unlink(sphere)
    with pytest.raises(RuntimeError, match="no renderable mesh with GPIS enabled"):
        bpy.ops.gpis.composite_setup()
