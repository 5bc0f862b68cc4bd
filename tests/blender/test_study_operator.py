"""``gpis.error_report`` on a small scene: tables, stored ratios, baked plot, errors.

In background mode the operator runs synchronously; the stopped study runs
the ``Worker`` the modal loop uses (Blender runs no modal handler here).
"""

import csv
import importlib
import importlib.util
import math
import os
import types

import bpy
import pytest

import blender_scenes

HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None
# Tiny images make every render call cost about the same, so the curves'
# time spans (a factor 32 each) overlap and the ratio exists.
SMALL = dict(resolution=8, sample_counts="1,2,4,8,16,32", etas="0.01", n_steps="8,16",
             reference_batches=2, reference_batch_samples=4, crop_size=4)


def _scene():
    blender_scenes.add_camera(resolution=(40, 30))
    blender_scenes.add_gpis_uv_sphere(sigma=0.1, lengthscale=0.3, segments=12, rings=6)
    bpy.context.scene.gpis_render.sdf_resolution = 32


def _counts():
    return {name: len(getattr(bpy.data, name)) for name in ("images", "objects", "meshes")}


def test_error_report_writes_tables_stores_ratios_and_bakes_the_plot(extension, empty_file,
                                                                       tmp_path):
    _scene()
    out = tmp_path / "report"
    assert bpy.ops.gpis.error_report(output_dir=str(out), **SMALL) == {"FINISHED"}
    with open(out / "study.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["setting"], r["samples"]) for r in rows[:3]] == [
        ("adaptive eta=0.01", "1"), ("uniform N=8", "1"), ("uniform N=16", "1")]
    assert len(rows) == 3 * 6
    assert {r["samples"] for r in rows} == {"1", "2", "4", "8", "16", "32"}
    # The study image is 8 x 6: the camera's 40 x 30 resized to 8 along its longer side.
    assert all(0 < int(r["depth_pixels"]) <= 48 for r in rows)
    # CPU time is the rendering thread's, over the same interval as the elapsed
    # time: never more than it (up to the 500 ppm an NTP slew may take from the
    # elapsed clock), whatever else Blender's process runs.
    assert all(0 < float(r["cpu_time_s"]) <= float(r["wall_time_s"]) * (1 + 5e-4) + 1e-6 for r in rows)

    stored = bpy.context.scene[study_operator(extension).REPORT_PROPERTY].to_dict()
    assert stored["csv"] == str(out / "study.csv")
    assert stored["passes"] == ["Alpha", "Depth"] and stored["rows"] == 18
    with open(out / "ratios.csv") as f:
        corrected = [r for r in csv.DictReader(f) if r["mse"] == "corrected"
                     and r["pass_name"] == "Alpha" and r["clock"] == "wall"]
    assert corrected
    assert stored["Alpha"]["uniform_over_adaptive"] == pytest.approx(
        [float(r["uniform_over_adaptive"]) for r in corrected], rel=1e-5)
    assert stored["Alpha"]["best_uniform"] == [r["best_uniform"] for r in corrected]

    image = bpy.data.images.get("GPIS Error Report")
    if HAS_MATPLOTLIB:
        assert (out / "study.png").exists()
        assert image is not None and image.size[0] > 100 and image.size[1] > 100
        pixels = list(image.pixels[: 4 * image.size[0]])
        assert min(pixels) < max(pixels) or pixels[0] > 0.9  # drawn, not left black
        assert stored["plot"] == str(out / "study.png")
    else:
        assert image is None and stored["plot"] == ""


def _add_sun():
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    bpy.context.scene.collection.objects.link(sun)
    sun.data.energy = 3.0
    bpy.context.scene.gpis_render.max_bounces = 0
    return sun


def test_with_a_light_the_combined_pass_is_measured(extension, empty_file, tmp_path):
    _scene()
    _add_sun()
    small = dict(SMALL, sample_counts="1,2", n_steps="8", crop_size=3)
    assert bpy.ops.gpis.error_report(output_dir=str(tmp_path / "auto"), **small) == {"FINISHED"}
    with open(tmp_path / "auto" / "study.csv") as f:
        rows = list(csv.DictReader(f))
    assert "combined_mse" in rows[0] and "alpha_mse" not in rows[0]
    assert all(float(r["combined_mse_raw"]) > 0 for r in rows)
    assert bpy.context.scene[study_operator(extension).REPORT_PROPERTY]["passes"] == ["Combined"]
    # Alpha and Depth on request, whatever the lights.
    assert bpy.ops.gpis.error_report(output_dir=str(tmp_path / "plain"), passes="ALPHA_DEPTH",
                                     **small) == {"FINISHED"}
    with open(tmp_path / "plain" / "study.csv") as f:
        assert "alpha_mse" in next(csv.DictReader(f))


def study_operator(extension):
    return importlib.import_module(extension + ".operators.study_operator")


def test_a_stopped_study_keeps_its_rows(extension, empty_file, tmp_path):
    _scene()
    module = study_operator(extension)
    worker_module = importlib.import_module(extension + ".operators.render_operator")
    props = types.SimpleNamespace(output_dir=str(tmp_path),
                                  **dict(SMALL, seed=0, reference_eta=1e-6, clock="WALL",
                                         reference_method="ADAPTIVE", passes="AUTO"))
    job = module.read_study_job(bpy.context, props)
    worker = worker_module.Worker(job)
    worker.cancel_requested = True
    worker.thread.start()
    worker.thread.join(timeout=600)
    assert worker.error is None
    outcome = worker.result
    assert outcome.result.cancelled
    level, message = module.store_report(bpy.context.scene, outcome, elapsed=1.0)
    assert level == "WARNING" and "stopped early" in message
    assert bpy.context.scene[module.REPORT_PROPERTY]["cancelled"]
    assert (tmp_path / "study.csv").exists()


def _unsaved_relative(tmp_path):
    return dict(output_dir="//report")


def _output_is_a_file(tmp_path):
    (tmp_path / "taken").write_text("")
    return dict(output_dir=str(tmp_path / "taken"))


def _no_camera(tmp_path):
    bpy.context.scene.camera = None
    return {}


def _combined_without_light(tmp_path):
    return dict(passes="COMBINED")


def _no_gpis_object(tmp_path):
    bpy.data.objects["Sphere"].gpis.enabled = False
    return {}


@pytest.mark.parametrize("change, message", [
    (lambda p: dict(sample_counts="4,2"), "Sample Counts must be strictly increasing"),
    (lambda p: dict(sample_counts="1,two"), "Sample Counts must be comma-separated numbers"),
    (lambda p: dict(etas="0.1,2"), r"Eta Values \(value 2\) must lie strictly between 0 and 1"),
    (lambda p: dict(n_steps="1"), r"N Values \(value 1\) must be an integer >= 2"),
    (lambda p: dict(etas="", n_steps=""), "Eta Values and N Values are both empty"),
    (lambda p: dict(n_steps="8,16,5000"),
     r"N Values \(value 5000\): N: the uniform method's covariances need about [0-9.]+ GiB at N = 5000"),
    (lambda p: dict(reference_eta=math.nan), "Reference Eta must be finite"),
    (lambda p: dict(resolution=4), r"Resolution 4 gives 4 x \d pixels; the study needs at least 16"),
    (_unsaved_relative, "relative to the .blend file, which is not saved yet"),
    (_output_is_a_file, "is a file"),
    (_no_camera, "has no active camera"),
    (_no_gpis_object, "no renderable object with GPIS enabled"),
    (_combined_without_light, "the scene emits no light, so its Combined pass is black"),
])
def test_bad_inputs_are_named_and_change_nothing(extension, empty_file, tmp_path, change,
                                                 message):
    _scene()
    before = _counts()
    kwargs = dict(SMALL, output_dir=str(tmp_path / "report"))
    kwargs.update(change(tmp_path))
    listing = sorted(os.listdir(tmp_path))
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.gpis.error_report(**kwargs)
    assert _counts() == before
    assert study_operator(extension).REPORT_PROPERTY not in bpy.context.scene
    assert sorted(os.listdir(tmp_path)) == listing


class _RecordingLayout:
    def __init__(self, record):
        self.record = record

    def operator(self, idname, **kw):
        self.record.append(("operator", idname))

    def label(self, text="", **kw):
        self.record.append(("label", text))

    def column(self, **kw):
        return self


def test_panel_offers_the_operator_and_lists_the_stored_ratios(extension, empty_file):
    module = study_operator(extension)
    record = []
    panel = types.SimpleNamespace(layout=_RecordingLayout(record))
    module.RENDER_PT_gpis_error_report.draw(panel, bpy.context)
    assert record == [("operator", "gpis.error_report")]
    bpy.context.scene[module.REPORT_PROPERTY] = dict(
        passes=["Alpha"], csv="/tmp/study.csv",
        Alpha=dict(budget_s=[0.5], uniform_over_adaptive=[12.0], best_adaptive=["a"],
                   best_uniform=["u"]))
    record.clear()
    module.RENDER_PT_gpis_error_report.draw(panel, bpy.context)
    assert ("label", "Alpha: uniform / adaptive MSE 12 at 0.5 s") in record
