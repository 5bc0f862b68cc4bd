"""Settings that would run for hours on the example scene are refused before
marching, naming the setting, and a stop during the SDF build is prompt.

Run through the operator in background mode, where an error report makes
``bpy.ops`` raise ``RuntimeError("Error: ...")``.
"""

import importlib
import pathlib
import time

import bpy
import pytest

from tests.processes import StopRequest

EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "examples" / "example.blend"
BOUND_SECONDS = 60.0


@pytest.fixture
def example(extension, tmp_path):
    bpy.ops.wm.open_mainfile(filepath=str(EXAMPLE))
    bpy.context.scene.gpis_render.output_path = str(tmp_path / "out.exr")
    return bpy.data.objects["Suzanne"]


@pytest.mark.slow
@pytest.mark.parametrize("setting, value", [("sigma", 2.0), ("lengthscale", 1e-6)])
def test_an_expensive_setting_finishes_or_is_refused_naming_it(example, tmp_path, setting, value):
    setattr(example.gpis, setting, value)
    started = time.perf_counter()
    try:
        bpy.ops.gpis.render_passes()
        outcome = "finished"
    except RuntimeError as exc:
        outcome = str(exc)
    elapsed = time.perf_counter() - started
    print(f"{setting} = {value}: {outcome} after {elapsed:.1f} s")
    assert elapsed < BOUND_SECONDS
    if outcome != "finished":
        assert f"'Suzanne': {setting}: the render needs about" in outcome
        assert not (tmp_path / "out.exr").exists()


@pytest.mark.slow
def test_a_stop_during_the_sdf_build_ends_the_job_soon(example, extension):
    """``progress`` answers False from one second in: the job ends during the
    signed distance build (a 256 grid takes several seconds) with a report."""
    render_job = importlib.import_module(extension + ".operators.render_job")
    scene_reading = importlib.import_module(extension + ".operators.scene_reading")
    bpy.context.scene.gpis_render.sdf_resolution = 256
    example.gpis.sigma = 0.5
    job = render_job.read_job(bpy.context)
    with pytest.raises(scene_reading.SceneError, match="stopped while building the signed distance"):
        with StopRequest(1.0) as stop:
            job.run(progress=stop.keep_going)
    print(f"SDF build stopped {stop.delay:.2f} s after the request")
    assert stop.delay < 10.0
