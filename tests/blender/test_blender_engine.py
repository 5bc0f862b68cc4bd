"""The GPIS render engine (F12) against the core on the same scene and seed.

The reference is the render job the ``gpis.render_passes`` operator reads
(``render_job.read_job``, itself checked against ``render_passes`` on values
read independently in ``test_blender_render``), run with the seed the
engine gives the frame.  The engine's passes are read back from the
multilayer OpenEXR file Blender writes for the Render Result and from a
compositor File Output node; both must equal the reference bit for bit
(float32 all the way).
"""

import importlib

import bpy
import numpy as np
import pytest

import blender_scenes

OpenEXR = pytest.importorskip("OpenEXR")

RESOLUTION = (16, 12)
SAMPLES = 2
SEED = 5
SDF_RESOLUTION = 40
FRAME = 4


def module(extension, name):
    return importlib.import_module(f"{extension}.{name}")


def read_exr(path, layer="ViewLayer"):
    """Pass name -> float32 (H, W, C), row 0 = bottom, of a multilayer EXR written by
    Blender (Render Result: ``<layer>.<pass>.<channel>``, other layers skipped;
    File Output node: ``<pass>.<channel>``, or ``<pass>`` for a colour socket)."""
    passes = {}
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        for part in exr.parts:
            for name, channel in part.channels.items():
                pieces = name.split(".")
                if len(pieces) == 3 and pieces[0] != layer:
                    continue
                pass_name = pieces[1] if len(pieces) == 3 else pieces[0]
                letter = pieces[-1] if len(pieces) > 1 else "?"
                passes.setdefault(pass_name, []).append(
                    (letter, np.array(channel.pixels, dtype=np.float32)))
    order = "RGBAXYZVW"
    out = {}
    for name, channels in passes.items():
        channels.sort(key=lambda c: order.index(c[0]) if c[0] in order else -1)
        out[name] = np.ascontiguousarray(np.stack([c for _, c in channels], axis=-1)[::-1])
    return out


def use_multilayer_exr(image_settings):
    image_settings.media_type = "MULTI_LAYER_IMAGE"
    image_settings.color_depth = "32"


@pytest.fixture
def scene(empty_file, tmp_path):
    """A GPIS sphere and torus seen by the camera, rendered by the GPIS engine with
    the Z, Normal and Position passes of the view layer and GPIS Samples."""
    blender_scenes.add_camera(location=(0.3, -7.0, 1.0), target=(0.2, 0.0, 0.0),
                              resolution=RESOLUTION)
    blender_scenes.add_gpis_uv_sphere(location=(-0.8, 0.0, 0.0), radius=0.8, sigma=0.1,
                                      lengthscale=0.3)
    blender_scenes.add_gpis_torus(location=(1.1, 0.4, 0.2), rotation=(0.7, 0.3, 0.2),
                                  sigma=0.08, lengthscale=0.25)
    blender_scenes.set_render(samples=SAMPLES, seed=SEED, sdf_resolution=SDF_RESOLUTION,
                              passes=("Alpha", "Depth", "Normal", "Position", "Samples"))
    scene = bpy.context.scene
    scene.render.engine = "GPIS"
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 1
    scene.frame_set(FRAME)
    layer = bpy.context.view_layer
    layer.use_pass_z = layer.use_pass_normal = layer.use_pass_position = True
    use_multilayer_exr(scene.render.image_settings)
    scene.render.filepath = str(tmp_path / "still.exr")
    return scene


def reference(extension, scene, frame, passes):
    """The core's passes of the operator's job for ``frame`` with the engine's frame seed."""
    settings = scene.gpis_render
    seed = settings.seed
    settings.seed = module(extension, "operators.engine_job").frame_seed(seed, frame)
    try:
        job = module(extension, "operators.render_job").read_job(bpy.context)
    finally:
        settings.seed = seed
    assert job.options.passes == passes
    return job.run()


def file_output_node(scene, folder, names):
    """A compositor tree: Render Layers -> a multilayer File Output node of ``names``."""
    tree = bpy.data.node_groups.new("Compositing", "CompositorNodeTree")
    scene.compositing_node_group = tree
    layers = tree.nodes.new("CompositorNodeRLayers")
    node = tree.nodes.new("CompositorNodeOutputFile")
    node.directory = str(folder)
    node.file_name = "composited"
    use_multilayer_exr(node.format)
    socket_types = {"VALUE": "FLOAT", "VECTOR": "VECTOR", "RGBA": "RGBA"}
    for name in names:
        socket = layers.outputs[name]
        assert socket.enabled, name
        node.file_output_items.new(socket_types[socket.type], name)
        tree.links.new(socket, node.inputs[name])
    return node


def test_frame_seeds_differ_between_frames_and_seeds(extension):
    frame_seed = module(extension, "operators.engine_job").frame_seed
    seeds = {frame_seed(seed, frame) for seed in range(4) for frame in range(-50, 50)}
    assert len(seeds) == 400
    assert all(0 <= s < 2**31 for s in seeds)
    assert frame_seed(3, 7) == frame_seed(3, 7)


def test_render_layers_node_shows_the_enabled_passes(scene):
    tree = bpy.data.node_groups.new("Compositing", "CompositorNodeTree")
    scene.compositing_node_group = tree
    node = tree.nodes.new("CompositorNodeRLayers")
    enabled = {s.name for s in node.outputs if s.enabled}
    assert {"Image", "Alpha", "Depth", "Normal", "Position", "GPIS Samples"} <= enabled
    assert "GPIS Combined Error" not in enabled
    scene.gpis_render.pass_samples = False
    bpy.context.view_layer.use_pass_position = False
    scene.gpis_render.pass_combined_error = True
    node.update()
    enabled = {s.name for s in node.outputs if s.enabled}
    assert "GPIS Combined Error" in enabled
    assert "GPIS Samples" not in enabled and "Position" not in enabled


def test_f12_equals_the_core_in_the_render_result_and_the_file_output(extension, scene,
                                                                      tmp_path):
    names = ("Image", "Depth", "Normal", "Position", "GPIS Samples")
    file_output_node(scene, tmp_path / "composited", names)
    bpy.ops.render.render(write_still=True)
    ref = reference(extension, scene, FRAME, ("Alpha", "Depth", "Normal", "Position", "Samples"))
    assert ref.samples_done == SAMPLES and ref.passes["Alpha"].any()
    expected = {
        "Combined": np.repeat(ref.passes["Alpha"], 4, axis=2),
        "Depth": ref.passes["Depth"],
        "Normal": ref.passes["Normal"],
        "Position": ref.passes["Position"],
        "GPIS Samples": ref.passes["Samples"],
    }
    still = read_exr(scene.render.filepath)
    assert set(still) == set(expected)
    for name, value in expected.items():
        np.testing.assert_array_equal(still[name], value, err_msg=name)
    composited = read_exr(tmp_path / "composited" / "composited.exr")
    for name, socket in zip(expected, names):
        np.testing.assert_array_equal(composited[socket], expected[name], err_msg=socket)


def test_the_render_result_fills_in_after_every_sample(extension, scene, monkeypatch):
    engine = module(extension, "operators.engine")
    written, stats = [], []
    write = engine.FrameRender.write
    show_stats = engine.FrameRender._show_stats

    def recorded_write(self, passes):
        written.append({name: value.copy() for name, value in passes.items()})
        write(self, passes)

    def recorded_stats(self, phase):
        stats.append(self.stats_text(phase))
        show_stats(self, phase)

    monkeypatch.setattr(engine.FrameRender, "write", recorded_write)
    monkeypatch.setattr(engine.FrameRender, "_show_stats", recorded_stats)
    scene.gpis_render.samples = 3
    bpy.ops.render.render(write_still=True)
    assert len(written) == 3
    names = ("Alpha", "Depth", "Normal", "Position", "Samples")
    for samples, passes in enumerate(written, start=1):
        scene.gpis_render.samples = samples
        ref = reference(extension, scene, FRAME, names)
        for name in names:
            np.testing.assert_array_equal(passes[name], ref.passes[name], err_msg=name)
    assert stats[0] == f"Frame {FRAME} | Signed distance 0/2 | Sample 0/3"
    assert stats[-1].startswith(f"Frame {FRAME} | Done | Sample 3/3 | ")
    assert stats[-1].endswith(" GP samples/s")


def test_f12_shaded_combined_and_its_error_equal_the_core(extension, scene):
    bpy.ops.object.light_add(type="SUN", location=(0.0, -3.0, 4.0), rotation=(0.6, 0.0, 0.3))
    settings = scene.gpis_render
    settings.pass_combined = settings.pass_combined_error = True
    settings.max_bounces = 1
    for prop in ("pass_alpha", "pass_depth", "pass_normal", "pass_samples"):
        setattr(settings, prop, False)
    layer = bpy.context.view_layer
    layer.use_pass_z = layer.use_pass_normal = False
    bpy.ops.render.render(write_still=True)
    ref = reference(extension, scene, FRAME, ("Position", "Combined", "CombinedError"))
    still = read_exr(scene.render.filepath)
    assert set(still) == {"Combined", "Position", "GPIS Combined Error"}
    assert ref.passes["Combined"][..., :3].any() and ref.passes["CombinedError"].any()
    np.testing.assert_array_equal(still["Combined"], ref.passes["Combined"])
    np.testing.assert_array_equal(still["GPIS Combined Error"], ref.passes["CombinedError"])
    np.testing.assert_array_equal(still["Position"], ref.passes["Position"])


def test_scene_errors_are_reported(scene):
    scene.render.use_border = True
    with pytest.raises(RuntimeError, match="GPIS renders whole frames"):
        bpy.ops.render.render(write_still=True)
    scene.render.use_border = False
    scene.gpis_render.eta = float("nan")
    with pytest.raises(RuntimeError, match="Eta must be finite"):
        bpy.ops.render.render(write_still=True)


def test_a_frame_without_gpis_objects_renders_empty_with_a_warning(scene, tmp_path, capfd):
    """Like Cycles with nothing in view, F12 writes an empty frame (an animation
    goes on past a frame whose GPIS objects are all keyframed off)."""
    for obj in scene.objects:
        obj.gpis.enabled = False
    use_multilayer_exr(scene.render.image_settings)
    scene.render.filepath = str(tmp_path / "empty.exr")
    capfd.readouterr()
    bpy.ops.render.render(write_still=True)
    assert "has no renderable object with GPIS enabled; the frame is empty" in capfd.readouterr().out
    written = read_exr(tmp_path / "empty.exr")
    assert not written["Combined"].any() and not written["Normal"].any()


@pytest.fixture
def esc(extension, monkeypatch):
    """Esc is pressed when ``stop(state)`` is first true (``FrameRender.stopped``,
    Blender's ``test_break``, then returns True); ``state`` counts the fields
    built, the samples written, the checks, and the checks from the first True on."""
    engine = module(extension, "operators.engine")
    render_job = module(extension, "operators.render_job")
    state = {"fields": 0, "samples": 0, "checks": 0, "calls_after_break": 0, "stop": None}
    build_fields = render_job.RenderJob.build_fields
    on_sample = engine.FrameRender._on_sample

    def counted_build(self, progress=None):
        fields = build_fields(self, progress=progress)
        state["fields"] += len(fields)
        return fields

    def counted_sample(self, samples_done, counts, passes):
        state["samples"] = samples_done
        on_sample(self, samples_done, counts, passes)

    def stopped(self):
        state["checks"] += 1
        if state["calls_after_break"] or state["stop"](state):
            state["calls_after_break"] += 1
            return True
        return False

    monkeypatch.setattr(render_job.RenderJob, "build_fields", counted_build)
    monkeypatch.setattr(engine.FrameRender, "_on_sample", counted_sample)
    monkeypatch.setattr(engine.FrameRender, "stopped", stopped)
    return state


def test_esc_while_marching_keeps_the_finished_samples(extension, scene, esc):
    # a batch holds at most one sample (progressive_rays_per_batch): with two
    # tiles per sample, sample 1 ends a batch before sample 2 is marched
    tile = module(extension, "gpis_addon.render.passes").RAYS_PER_TILE
    scene.render.resolution_x, scene.render.resolution_y = 96, 90
    assert tile < 96 * 90 < 2 * tile
    esc["stop"] = lambda state: state["samples"] >= 1
    bpy.ops.render.render(write_still=True)
    # stopped at the first check after sample 1, before any further march
    assert esc["samples"] == 1 and esc["calls_after_break"] == 1
    scene.gpis_render.samples = 1
    ref = reference(extension, scene, FRAME, ("Alpha", "Depth", "Normal", "Position", "Samples"))
    still = read_exr(scene.render.filepath)
    np.testing.assert_array_equal(still["Combined"], np.repeat(ref.passes["Alpha"], 4, axis=2))
    for name in ("Depth", "Normal", "Position"):
        np.testing.assert_array_equal(still[name], ref.passes[name], err_msg=name)
    np.testing.assert_array_equal(still["GPIS Samples"], ref.passes["Samples"])


def test_esc_is_asked_at_every_step_of_the_march(extension, scene, esc):
    """Esc is asked before every step of the march, not only between batches
    (here each batch is one sample of two tiles), so a stop does not wait for
    the end of a sample."""
    scene.render.resolution_x, scene.render.resolution_y = 96, 90
    marching = {}

    def stop(state):
        if state["fields"] >= 1:
            marching.setdefault("first", state["checks"])
        return False

    esc["stop"] = stop
    bpy.ops.render.render(write_still=True)
    samples = scene.gpis_render.samples
    assert esc["samples"] == samples
    # Checks between batches come to about ten per sample here; a sample's
    # march takes over a hundred steps.
    assert esc["checks"] - marching["first"] > 20 * samples


@pytest.mark.parametrize("fields_before_esc", [0, 1])
def test_esc_while_building_the_fields_stops_before_marching(extension, scene, esc,
                                                             fields_before_esc):
    esc["stop"] = lambda state: state["fields"] >= fields_before_esc
    bpy.ops.render.render(write_still=True)
    assert esc["fields"] == fields_before_esc and esc["samples"] == 0
    assert esc["calls_after_break"] == 1
    # the passes of no sample, as render_passes gives them
    passes = module(extension, "gpis_addon.render.passes")
    still = read_exr(scene.render.filepath)
    assert not still["Combined"].any() and not still["Normal"].any()
    assert np.all(still["Depth"] == np.float32(passes.BACKGROUND_DEPTH))


def test_each_view_layer_gets_its_own_passes(extension, scene):
    first = bpy.context.view_layer
    first.use_pass_normal = first.use_pass_position = False
    second = scene.view_layers.new("Second")
    second.use_pass_z = False
    second.use_pass_normal = True
    scene.gpis_render.pass_samples = False
    bpy.ops.render.render(write_still=True)
    layers = {name: read_exr(scene.render.filepath, layer=name)
              for name in (first.name, second.name)}
    assert set(layers[first.name]) == {"Combined", "Depth"}
    assert set(layers[second.name]) == {"Combined", "Normal"}
    # each layer is the core's render of its own passes (sampling normals
    # draws more GP values, so the two realizations differ)
    for layer, name in ((first.name, "Depth"), (second.name, "Normal")):
        blender_scenes.set_render(samples=SAMPLES, seed=SEED, sdf_resolution=SDF_RESOLUTION,
                                  passes=("Alpha", name))
        ref = reference(extension, scene, FRAME, ("Alpha", name))
        np.testing.assert_array_equal(layers[layer]["Combined"],
                                      np.repeat(ref.passes["Alpha"], 4, axis=2), err_msg=layer)
        np.testing.assert_array_equal(layers[layer][name], ref.passes[name], err_msg=layer)


def test_esc_inside_a_signed_distance_grid_stops_it(extension, scene, esc):
    # check 1 comes before the first grid, check 2 from inside MeshSDF
    esc["stop"] = lambda state: state["checks"] >= 2
    bpy.ops.render.render(write_still=True)
    assert esc["fields"] == 0 and esc["samples"] == 0 and esc["calls_after_break"] == 1
    assert not read_exr(scene.render.filepath)["Combined"].any()


def test_the_memory_check_counts_the_blocks_of_every_sample(extension, scene, monkeypatch):
    """The engine renders all the samples of a frame in one run, so its memory
    check counts their film blocks (``parts.max_blocks``) as the render
    operator's does, and a limit between the estimate of one sample and that
    of the frame's samples refuses the frame."""
    scene_reading = module(extension, "operators.scene_reading")
    engine_job = module(extension, "operators.engine_job")
    render_job = module(extension, "operators.render_job")
    real = scene_reading.estimated_memory
    calls = []
    monkeypatch.setattr(scene_reading, "estimated_memory",
                        lambda *args, **options: calls.append(args) or real(*args, **options))
    scene.gpis_render.samples = 64
    job = engine_job.read_engine_job(bpy.context.evaluated_depsgraph_get())
    render_job.read_job(bpy.context, output=False)
    (engine_call, operator_call) = calls
    assert engine_call[4] == operator_call[4] == 64
    camera, passes, n_objects, workers, _ = engine_call
    one, every = real(camera, passes, n_objects, workers, 1), real(*engine_call)
    assert every > one
    # check_memory adds the images and the SDF grids, the same for both.
    others = (camera.width * camera.height * scene_reading.BYTES_PER_IMAGE_PIXEL * len(passes)
              + n_objects * (job.sdf_resolution + 1) ** 3 * scene_reading.BYTES_PER_SDF_NODE)
    monkeypatch.setattr(scene_reading, "estimated_memory", real)
    monkeypatch.setattr(scene_reading, "MEMORY_LIMIT_BYTES", others + (one + every) // 2)
    scene_reading.check_memory(camera, passes, job.sdf_resolution, n_objects, workers, 1)
    with pytest.raises(RuntimeError, match="The render needs about"):
        bpy.ops.render.render(write_still=True)


def test_f12_refuses_a_uniform_n_whose_covariances_do_not_fit(extension, scene, monkeypatch):
    """F12 only warns about a long frame, but the uniform method's covariance
    batches grow as N^2: a frame with N = 100000 is refused before it starts,
    naming N, instead of failing in the march."""
    scene.gpis_render.method = "UNIFORM"
    scene.gpis_render.n_steps = 100000
    with pytest.raises(RuntimeError, match=r"GPIS render settings: N: the uniform method's covariances "
                                           r"need about .* GiB at N = 100000 \(limit 4 GiB\): lower N"):
        bpy.ops.render.render(write_still=True)
    # Where N is not the cause alone, the refusal lists every setting, N among them.
    reading = module(extension, "operators.scene_reading")
    scene.gpis_render.n_steps = 32
    job = module(extension, "operators.render_job").read_job(bpy.context, output=False)
    args = (job.camera, job.options.passes, len(job.objects), 2, job.options.samples)
    uniform = reading.estimated_memory(*args, n_steps=32) - reading.estimated_memory(*args)
    monkeypatch.setattr(reading, "MEMORY_LIMIT_BYTES", uniform + 1)
    with pytest.raises(reading.SceneError, match=r"uniform N = 32 on 2 processes .*lower the resolution, "
                                                 r"its percentage, the SDF resolution, N or the Processes"):
        reading.check_memory(job.camera, job.options.passes, job.sdf_resolution, len(job.objects),
                             2, job.options.samples, 32)


def test_f12_renders_with_every_baked_pass_toggle_off(scene, tmp_path):
    """The panel's Baked Passes are the Render GPIS Passes operator's; F12 renders
    the view layer's passes whatever they are (it refused, finding no pass)."""
    settings = scene.gpis_render
    toggles = [p.identifier for p in settings.bl_rna.properties
               if p.identifier.startswith("pass_") and not p.identifier.startswith("pass_combined")]
    assert len(toggles) >= 5
    for name in toggles:
        setattr(settings, name, False)
    use_multilayer_exr(scene.render.image_settings)
    scene.render.filepath = str(tmp_path / "f12.exr")
    bpy.ops.render.render(write_still=True)
    written = read_exr(tmp_path / "f12.exr")
    assert {"Combined", "Depth", "Normal", "Position"} <= set(written)
    assert written["Combined"][..., 3].any()
