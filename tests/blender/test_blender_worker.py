"""The interactive path: the render in a worker thread, stopped early like Esc does.

Blender runs no modal handlers in background mode, so the operator's modal
loop itself cannot run here; these tests drive the same ``Worker`` and
``store_result`` it uses.
"""

import importlib

import bpy
import numpy as np

import blender_scenes

# 128 x 128 pixels are 2 tiles of 8192 rays, and one batch holds 8 tiles:
# 4 samples per batch.
RESOLUTION = (128, 128)
SAMPLES = 8


def _job(extension, tmp_path):
    blender_scenes.add_camera(resolution=RESOLUTION)
    blender_scenes.add_gpis_uv_sphere(sigma=0.02, segments=12, rings=6)
    blender_scenes.set_render(samples=SAMPLES, passes=("Alpha", "Depth"), sdf_resolution=32,
                              output_path=str(tmp_path / "frame.exr"))
    return importlib.import_module(extension + ".operators.render_job").read_job(bpy.context)


def test_worker_stopped_early_keeps_the_finished_samples(extension, empty_file, tmp_path):
    operator = importlib.import_module(extension + ".operators.render_operator")
    render = importlib.import_module(extension + ".gpis_addon.render.passes")
    job = _job(extension, tmp_path)
    worker = operator.Worker(job)
    progress = worker._progress

    def escape_when_the_first_batch_ends(fraction):
        # Esc is seen at once in every phase, so it is pressed once 4 samples are done.
        if fraction >= 0.5:
            worker.cancel_requested = True
        return progress(fraction)

    worker._progress = escape_when_the_first_batch_ends
    worker.thread.start()
    worker.thread.join(timeout=600)
    assert not worker.thread.is_alive()
    assert worker.error is None
    result = worker.result
    assert result.cancelled
    assert result.samples_done == 4
    assert worker.fraction == 0.5

    level, message = operator.store_result(job, result, elapsed=1.0)
    assert level == "WARNING"
    assert "4/8 samples (stopped early)" in message
    # The baked passes are those of the first 4 samples, as the core renders them.
    fields = job.build_fields()
    first_four = render.render_passes(fields, job.camera, **dict(job.options.as_kwargs(),
                                                                 samples=4))
    w, h = RESOLUTION
    pixels = np.empty(w * h * 4, dtype=np.float32)
    bpy.data.images["GPIS Alpha"].pixels.foreach_get(pixels)
    np.testing.assert_array_equal(pixels.reshape(h, w, 4)[..., :1], first_four.passes["Alpha"])
    assert (tmp_path / "frame.exr").exists()


def test_worker_reports_scene_errors_from_the_thread(extension, empty_file, tmp_path):
    operator = importlib.import_module(extension + ".operators.render_operator")
    reading = importlib.import_module(extension + ".operators.scene_reading")
    job = _job(extension, tmp_path)
    flat = job.objects[0]
    # A mesh whose triangles all collapse to one point once cleaned up.
    job.objects[0] = reading.GPISObject(flat.name, np.zeros_like(flat.vertices), flat.triangles,
                                        flat.kernel, flat.mean_scale, flat.mean_offset)
    worker = operator.Worker(job)
    worker.thread.start()
    worker.thread.join(timeout=600)
    assert isinstance(worker.error, reading.SceneError)
    assert str(worker.error).startswith("GPIS object 'Sphere': ")
    assert worker.result is None


def test_esc_during_the_grid_build_is_reported_as_a_warning(extension, empty_file, tmp_path):
    """A stop while the signed distance grid is built ends the job with
    ``BuildStopped``, which the operator reports as the warning of a stop the
    user asked for, not as an error; other errors stay errors."""
    operator = importlib.import_module(extension + ".operators.render_operator")
    render_job = importlib.import_module(extension + ".operators.render_job")
    reading = importlib.import_module(extension + ".operators.scene_reading")
    job = _job(extension, tmp_path)
    render_job.SDF_GRIDS.clear()
    worker = operator.Worker(job)
    worker.cancel_requested = True
    worker.thread.start()
    worker.thread.join(timeout=600)
    assert isinstance(worker.error, render_job.BuildStopped) and worker.result is None
    level, message = operator.failure_report("Render GPIS Passes", worker.error)
    assert level == {"WARNING"}
    assert message == "GPIS render stopped while building the signed distance of 'Sphere': nothing was rendered"
    assert not (tmp_path / "frame.exr").exists()
    assert operator.failure_report("Render GPIS Passes", reading.SceneError("bad"))[0] == {"ERROR"}
