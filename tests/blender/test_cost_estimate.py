"""Render properties > GPIS > Estimate Cost: the estimate for the current settings,
drawn in the panel, with no file written and nothing else in the scene changed."""

import importlib
import sys

import bpy
import pytest

import blender_scenes


@pytest.fixture
def sphere_scene(empty_file, tmp_path):
    blender_scenes.add_camera(resolution=(24, 16))
    blender_scenes.add_gpis_uv_sphere()
    blender_scenes.set_render(samples=4, sdf_resolution=32,
                              output_path=str(tmp_path / "not-made" / "out.exr"))
    return tmp_path


def _estimate_samples():
    text = bpy.context.scene["gpis_cost_estimate"]
    return float(text.split("about ")[1].split(" GP samples")[0]), text


def test_the_estimate_is_stored_for_the_panel_and_follows_the_settings(sphere_scene):
    bpy.ops.gpis.estimate_cost()
    samples_4, text = _estimate_samples()
    assert "4 samples, adaptive eta 0.001" in text and samples_4 > 0
    assert not (sphere_scene / "not-made").exists()  # the output is not prepared
    bpy.context.scene.gpis_render.samples = 8
    bpy.ops.gpis.estimate_cost()
    samples_8, text = _estimate_samples()
    assert "8 samples" in text
    # The same probe rays, twice the camera samples (the text rounds to 3 digits).
    assert samples_8 == pytest.approx(2 * samples_4, rel=0.01)


def test_a_tiny_lengthscale_is_estimated_above_the_limit(sphere_scene):
    bpy.data.objects["Sphere"].gpis.lengthscale = 1e-6
    bpy.ops.gpis.estimate_cost()  # a warning, not an error
    _, text = _estimate_samples()
    assert "days" in text or " h " in text


def test_a_scene_without_gpis_objects_is_reported(empty_file):
    blender_scenes.add_camera()
    with pytest.raises(RuntimeError, match="no renderable object with GPIS"):
        bpy.ops.gpis.estimate_cost()
    assert "gpis_cost_estimate" not in bpy.context.scene


def test_a_small_image_on_many_processes_is_not_refused_for_memory(sphere_scene):
    """Each process holds one piece of the render, and a piece at most the
    render's rays: 8 x 8 pixels need the same memory on 64 processes as on one."""
    render = bpy.context.scene.render
    render.threads_mode, render.threads = "FIXED", 64
    render.resolution_x = render.resolution_y = 32
    render.resolution_percentage = 25
    bpy.ops.gpis.estimate_cost()
    assert "GP samples" in bpy.context.scene["gpis_cost_estimate"]


def test_a_refusal_for_memory_names_the_processes_when_there_are_several(sphere_scene):
    render = bpy.context.scene.render
    render.resolution_x = render.resolution_y = 1024
    render.threads_mode, render.threads = "FIXED", 64
    with pytest.raises(RuntimeError, match=r"on 64 processes .*Processes \(Performance > Threads\)"):
        bpy.ops.gpis.estimate_cost()
    render.threads = 1
    bpy.ops.gpis.estimate_cost()


def test_a_huge_n_of_the_uniform_method_is_refused_naming_n(sphere_scene):
    settings = bpy.context.scene.gpis_render
    settings.method, settings.n_steps = "UNIFORM", 100_000
    with pytest.raises(RuntimeError, match=r"GPIS render settings: N: .* lower N"):
        bpy.ops.gpis.render_passes()


def test_f12_renders_a_frame_estimated_above_an_hour_and_warns(sphere_scene, extension, capfd, monkeypatch):
    """F12 does not refuse a long frame (Render GPIS Passes does), but says how long it may take."""
    scene = bpy.context.scene
    scene.render.engine = "GPIS"
    render_job = sys.modules[f"{extension}.operators.render_job"]
    engine = sys.modules[f"{extension}.operators.engine"]
    monkeypatch.setattr(engine, "MAX_RENDER_SECONDS", 1e-6)
    capfd.readouterr()
    bpy.ops.render.render()
    out = capfd.readouterr().out
    assert "Warning: GPIS: this frame needs about" in out and "Esc stops it" in out
    monkeypatch.setattr(engine, "MAX_RENDER_SECONDS", render_job.MAX_RENDER_SECONDS)
    bpy.ops.render.render()
    assert "this frame needs" not in capfd.readouterr().out


def test_grids_too_large_to_keep_add_their_build_to_the_estimate(sphere_scene, extension, monkeypatch):
    """A grid larger than the cache is built again by every render: the estimate
    says so and adds its build time (it read about 0 s after an 87 s build)."""
    render_job = importlib.import_module(extension + ".operators.render_job")
    render_job.SDF_GRIDS.clear()
    bpy.ops.gpis.estimate_cost()
    assert "built again" not in bpy.context.scene["gpis_cost_estimate"]
    monkeypatch.setattr(render_job.SDF_GRIDS, "max_bytes", 1024)
    bpy.context.scene.gpis_render.sdf_resolution = 33
    bpy.ops.gpis.estimate_cost()
    text = bpy.context.scene["gpis_cost_estimate"]
    assert "its signed distance grids, too large to keep between renders, are built again by each " \
           "render: " in text and text.endswith(" s more")


def test_escape_during_the_grid_build_stops_the_estimate(sphere_scene, extension):
    """The estimate runs as a job in a worker thread (its modal path), so Esc
    during the grid build stops it there; nothing is stored."""
    cost_estimate = importlib.import_module(extension + ".operators.cost_estimate")
    render_job = importlib.import_module(extension + ".operators.render_job")
    render_job.SDF_GRIDS.clear()
    bpy.context.scene.gpis_render.sdf_resolution = 96
    job = cost_estimate.EstimateJob(render_job.read_job(bpy.context, output=False), bpy.context.scene.name)
    calls = []

    def progress(fraction):
        calls.append((fraction, job.get_status()))
        return fraction < 0.3

    with pytest.raises(render_job.BuildStopped):
        job.run(progress=progress)
    assert all(status.startswith("signed distance") for _, status in calls)
    fractions = [fraction for fraction, _ in calls]
    assert fractions == sorted(fractions) and 0.3 <= fractions[-1] < 1.0, "the bar moves with the build"
    assert "gpis_cost_estimate" not in bpy.context.scene
