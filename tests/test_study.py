"""The error-against-time study: its statistics, interpolation, cameras and outputs.

The end-to-end checks run one small study (a fuzzy sphere seen at 16 x 16
pixels) shared by the tests of this module. The statistical checks use the
standard errors the study reports (the pixels' squared errors are
independent: every ray meets its own realization), with margins of 4
standard errors.
"""

import csv
import dataclasses
import hashlib
import importlib.util
import math
import os
import sys
import threading
import time

import numpy as np
import pytest

from gpis_addon.study import outputs as study_outputs
from gpis_addon.study import command_line as study_command_line
from gpis_addon.study import run as study
from gpis_addon.study import statistics as study_statistics
from gpis_addon.study.scenes import SCENES
from gpis_addon.render.camera import Camera
from gpis_addon.field import GPIS
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.render.passes import RenderResult, render_passes

K_SIGMA = 4.0
HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None


def small_scene(size=16):
    m = np.eye(4)
    m[2, 3] = 4.0
    camera = Camera(matrix_world=m, resolution_x=size, resolution_y=size, clip_start=0.1,
                    clip_end=100.0)
    return [GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), SquaredExponential(0.15, 0.25))], camera


SMALL_OPTIONS = dict(sample_counts=(1, 4, 16), etas=(1e-2, 1e-6), n_steps=(8, 32),
                     reference_batches=4, reference_batch_samples=32,
                     reference_floor_fraction=1.0 / 50.0, crop_size=6, dense_batches=2,
                     dense_batch_samples=4)


@pytest.fixture(scope="module")
def small_study():
    fields, camera = small_scene()
    seen = []
    result = study.run_study(fields, camera, study.StudyOptions(**SMALL_OPTIONS),
                             progress=lambda f: seen.append(f) or True, title="small")
    return result, seen


# ----------------------------------------------------------------- statistics

def test_mse_of_a_hand_computed_case():
    x = np.array([[[1.0], [2.0]], [[3.0], [4.0]]])
    mse, se, n = study_statistics.squared_error_mse(x, np.zeros_like(x))
    assert (mse, n) == (7.5, 4)
    assert se == pytest.approx(np.std([1.0, 4.0, 9.0, 16.0], ddof=1) / 2.0)
    mask = np.array([[True, False], [False, True]])
    assert study_statistics.squared_error_mse(x, np.zeros_like(x), mask)[:1] == (8.5,)
    # Channels are averaged per pixel first: (1 + 9) / 2 and (0 + 4) / 2.
    two = np.array([[[1.0, 3.0], [0.0, 2.0]]])
    assert study_statistics.squared_error_mse(two, np.zeros_like(two))[0] == pytest.approx(3.5)
    assert study_statistics.squared_error_mse(x, x, np.zeros((2, 2), bool)) == (None, None, 0)
    with pytest.raises(ValueError, match="same shape"):
        study_statistics.squared_error_mse(x, np.zeros((2, 2, 2)))


def test_weighted_variance_of_a_hand_computed_case():
    values = np.array([1.0, 2.0, 3.0, 7.0]).reshape(4, 1, 1, 1)
    weights = np.array([1.0, 1.0, 1.0, 0.0]).reshape(4, 1, 1)
    mean, var, batches = study_statistics.weighted_mean_and_variance(values, weights)
    # The batch without weight is left out: mean 2, var = sample variance 1 / 3 batches.
    assert mean[0, 0, 0] == pytest.approx(2.0)
    assert var[0, 0] == pytest.approx(1.0 / 3.0)
    assert batches[0, 0] == 3
    # Unequal weights: mean (2*1 + 1*4) / 3 = 2; var = 2/1 * (4 * 1 + 1 * 4) / 9.
    mean, var, _ = study_statistics.weighted_mean_and_variance(
        np.array([1.0, 4.0]).reshape(2, 1, 1, 1), np.array([2.0, 1.0]).reshape(2, 1, 1))
    assert mean[0, 0, 0] == pytest.approx(2.0)
    assert var[0, 0] == pytest.approx(16.0 / 9.0)
    # One weighted batch: no spread to estimate.
    _, var, batches = study_statistics.weighted_mean_and_variance(
        np.ones((2, 1, 1, 1)), np.array([3.0, 0.0]).reshape(2, 1, 1))
    assert var[0, 0] == 0.0 and batches[0, 0] == 1


def test_batch_variance_estimates_the_variance_of_the_mean_of_coverage():
    """K batches of S Bernoulli(p) samples: E v = p (1 - p) / (K S) exactly."""
    rng = np.random.default_rng(3)
    K, S, pixels = 8, 16, 20000
    p = rng.uniform(0.05, 0.95, pixels)
    batches = rng.binomial(S, p, size=(K, pixels)) / S
    _, var, _ = study_statistics.weighted_mean_and_variance(batches.reshape(K, pixels, 1, 1),
                                                 np.full((K, pixels, 1), float(S)))
    truth = p * (1.0 - p) / (K * S)
    se = var.std(ddof=1) / math.sqrt(pixels)
    assert abs(var.mean() - truth.mean()) < K_SIGMA * se


# -------------------------------------------------------------- interpolation

def test_interpolation_is_exact_on_a_power_law_and_does_not_extrapolate():
    t = np.array([0.5, 2.0, 8.0])
    m = 3.0 / t**1.5
    for budget in (0.5, 1.0, 3.7, 8.0):
        assert study_statistics.interpolate_log_curve(t, m, budget) == \
            pytest.approx(3.0 / budget**1.5)
    assert study_statistics.interpolate_log_curve(t, m, 0.49) is None
    assert study_statistics.interpolate_log_curve(t, m, 8.01) is None
    with pytest.raises(ValueError, match="strictly increasing"):
        study_statistics.interpolate_log_curve([1.0, 1.0], [1.0, 1.0], 1.0)
    with pytest.raises(ValueError, match="mses must be positive"):
        study_statistics.interpolate_log_curve([1.0, 2.0], [1.0, 0.0], 1.5)


def test_equal_time_ratio_of_crossing_curves():
    adaptive = {"a": ([1.0, 10.0], [1.0, 0.01])}
    uniform = {"u": ([1.0, 10.0], [0.1, 0.1])}
    ratios = study_statistics.equal_time_ratios(adaptive, uniform, [1.0, math.sqrt(10.0), 10.0])
    assert [r["uniform_over_adaptive"] for r in ratios] == pytest.approx([0.1, 1.0, 10.0])
    assert {r["best_uniform"] for r in ratios} == {"u"}


def test_best_setting_switches_where_curves_cross_and_ignores_curves_not_covering():
    adaptive = {
        "coarse": ([1.0, 4.0], [0.1, 0.05]),     # crosses "fine" at t = 2
        "fine": ([1.0, 4.0], [0.4, 0.0125]),
        "late": ([5.0, 6.0], [1e-9, 1e-9]),      # covers no budget below
    }
    uniform = {"u": ([0.5, 8.0], [1.0, 1.0])}
    ratios = study_statistics.equal_time_ratios(adaptive, uniform, [1.5, 3.0])
    assert [r["best_adaptive"] for r in ratios] == ["coarse", "fine"]
    mse_fine_3 = math.exp(np.interp(math.log(3.0), np.log([1.0, 4.0]), np.log([0.4, 0.0125])))
    assert ratios[1]["adaptive_mse"] == pytest.approx(mse_fine_3)


def test_a_setting_that_ends_before_the_budget_counts_with_its_last_mse():
    adaptive = {"a": ([1.0, 4.0], [0.1, 0.01])}
    uniform = {"short": ([0.5, 2.0], [0.2, 0.005]), "long": ([1.0, 8.0], [1.0, 0.5])}
    ratios = study_statistics.equal_time_ratios(adaptive, uniform, [1.0, 3.0])
    assert [r["best_uniform"] for r in ratios] == ["short", "short"]
    assert ratios[1]["uniform_mse"] == pytest.approx(0.005)
    a_at_3 = math.exp(np.interp(math.log(3.0), np.log([1.0, 4.0]), np.log([0.1, 0.01])))
    assert ratios[1]["uniform_over_adaptive"] == pytest.approx(0.005 / a_at_3)


def test_no_overlap_gives_no_budget_and_no_ratio_before_both_start():
    adaptive = {"a": ([1.0, 2.0], [1.0, 0.5])}
    uniform = {"u": ([3.0, 4.0], [1.0, 0.5])}
    assert study_statistics.default_budgets(adaptive, uniform, 4) == ()
    ratios = study_statistics.equal_time_ratios(adaptive, uniform, [2.5, 1.5, 3.5])
    assert [r["budget_s"] for r in ratios] == [3.5]
    assert ratios[0]["adaptive_mse"] == 0.5
    assert study_statistics.default_budgets(adaptive, {}, 4) == ()


def test_curves_follow_the_chosen_clock_and_drop_non_positive_mse():
    rows = [dict(method="adaptive", setting="a", wall_time_s=2.0, cpu_time_s=1.0, alpha_mse=0.5,
                 alpha_mse_raw=0.6),
            dict(method="adaptive", setting="a", wall_time_s=4.0, cpu_time_s=3.0, alpha_mse=-0.1,
                 alpha_mse_raw=0.1),
            dict(method="uniform", setting="u", wall_time_s=1.0, cpu_time_s=0.5, alpha_mse=None,
                 alpha_mse_raw=0.2)]
    assert study_statistics.curves_of(rows, "Alpha", clock="cpu") == {
        "adaptive": {"a": ([1.0], [0.5])}, "uniform": {}}
    assert study_statistics.curves_of(rows, "Alpha", "raw") == {
        "adaptive": {"a": ([2.0, 4.0], [0.6, 0.1])}, "uniform": {"u": ([1.0], [0.2])}}


def test_default_budgets_span_the_common_times():
    adaptive = {"a": ([1.0, 8.0], [1.0, 0.1]), "b": ([2.0, 40.0], [1.0, 0.1])}
    uniform = {"u": ([0.5, 16.0], [1.0, 0.1])}
    assert study_statistics.default_budgets(adaptive, uniform, 3) == pytest.approx((1.0, 4.0, 16.0))


# -------------------------------------------------------------------- cameras

@pytest.mark.parametrize("kw", [
    dict(resolution_x=40, resolution_y=30),
    dict(resolution_x=30, resolution_y=40, shift_x=0.1, shift_y=-0.2, pixel_aspect_y=1.3),
    dict(resolution_x=40, resolution_y=30, sensor_fit="VERTICAL", sensor_height=20.0),
    dict(resolution_x=40, resolution_y=30, type="ORTHO", ortho_scale=3.0, shift_y=0.3),
    dict(resolution_x=50, resolution_y=60, resolution_percentage=50, sensor_fit="HORIZONTAL"),
])
def test_crop_camera_shoots_the_full_cameras_rays(kw):
    m = np.eye(4)
    m[:3, 3] = (0.3, -0.2, 4.0)
    camera = Camera(matrix_world=m, **kw)
    x0, y0, w, h = 7, 5, 11, 9
    crop = study.crop_camera(camera, x0, y0, w, h)
    assert (crop.width, crop.height) == (w, h)
    rng = np.random.default_rng(0)
    px, py = rng.uniform(0, w, 50), rng.uniform(0, h, 50)
    for a, b in zip(crop.rays(px, py), camera.rays(px + x0, py + y0)):
        np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-12)
    with pytest.raises(ValueError, match="crop"):
        study.crop_camera(camera, camera.width - 3, 0, 4, 4)


def test_resized_camera_keeps_the_view():
    camera = Camera(resolution_x=1920, resolution_y=1080, resolution_percentage=50)
    small = study.resized_camera(camera, 64)
    assert (small.width, small.height) == (64, 36)
    # The view plane's corners are unchanged.
    np.testing.assert_allclose(small.view_plane(64, 36), camera.view_plane(960, 540), atol=1e-12)


def test_study_passes_use_combined_when_shaded():
    assert study.study_passes(True) == ("Combined",)
    assert study.study_passes(False) == ("Alpha", "Depth")


def test_render_passes_forwards_march_options():
    fields, camera = small_scene(8)
    coarse = render_passes(fields, camera, samples=1, passes=("Alpha",), seed=2)
    fine = render_passes(fields, camera, samples=1, passes=("Alpha",), seed=2,
                         march_options=dict(floor_fraction=1.0 / 400.0))
    assert fine.stats["gp_samples"] > coarse.stats["gp_samples"]
    with pytest.raises(ValueError, match="march_options: unknown option 'seed'"):
        render_passes(fields, camera, samples=1, march_options=dict(seed=1))


# ---------------------------------------------------------------------- merge

def _fake(alpha, depth, samples, wall=1.0, gp=10):
    return RenderResult(passes={"Alpha": np.array(alpha, np.float32).reshape(1, -1, 1),
                                "Depth": np.array(depth, np.float32).reshape(1, -1, 1)},
                        samples_done=samples, cancelled=False,
                        stats=dict(wall_time=wall, cpu_time=wall / 2, gp_samples=gp))


def test_chunks_merge_like_one_render():
    """Alpha weighted by samples, Depth by hits (1 of 1 and 3 of 4 samples hit pixel 0)."""
    merged = study._Merged(("Alpha", "Depth"))
    merged.add(_fake([1.0, 0.0], [2.0, 1e10], 1, wall=0.5, gp=3))
    merged.add(_fake([0.75, 0.5], [6.0, 4.0], 4, wall=1.5, gp=7))
    np.testing.assert_allclose(merged.value("Alpha")[0, :, 0], [4.0 / 5.0, 2.0 / 5.0])
    np.testing.assert_allclose(merged.value("Depth")[0, :, 0], [(2.0 + 3 * 6.0) / 4.0, 4.0])
    np.testing.assert_array_equal(merged.weights["Depth"][0], [4.0, 2.0])
    assert (merged.samples, merged.wall_time, merged.cpu_time, merged.gp_samples) == \
        (5, 2.0, 1.0, 10)


# ----------------------------------------------------------------- arguments

@pytest.mark.parametrize("kw, message", [
    (dict(sample_counts=(1, 4, 4)), "sample_counts must be strictly increasing"),
    (dict(sample_counts=()), "sample_counts must hold"),
    (dict(sample_counts="1,2"), "sample_counts must be a sequence"),
    (dict(etas=(0.1, 1.5)), r"etas\[1\]"),
    (dict(n_steps=(1,)), r"n_steps\[0\]"),
    (dict(etas=(), n_steps=()), "both empty"),
    (dict(reference_batches=1), "reference_batches"),
    (dict(reference_floor_fraction=0.0), "reference_floor_fraction"),
    (dict(budgets=(1.0, -2.0)), r"budgets\[1\]"),
    (dict(n_max=1), "n_max"),
    (dict(seed=-1), "seed"),
    (dict(clock="gpu"), "clock must be one of wall, cpu"),
    (dict(reference_method="exact"), "reference_method must be one of adaptive, uniform"),
])
def test_bad_options_are_named(kw, message):
    with pytest.raises(ValueError, match=message):
        study.StudyOptions(**kw)


def test_bad_study_arguments_are_named():
    fields, camera = small_scene(4)
    with pytest.raises(ValueError, match="fields"):
        study.run_study([], camera)
    with pytest.raises(ValueError, match="camera"):
        study.run_study(fields, "camera")
    with pytest.raises(ValueError, match="options"):
        study.run_study(fields, camera, options={"etas": (0.1,)})
    with pytest.raises(ValueError, match="progress"):
        study.run_study(fields, camera, progress=3)


# ------------------------------------------------------------------ the study

def test_small_study_measures_every_setting_and_count(small_study):
    result, seen = small_study
    assert not result.cancelled
    options = study.StudyOptions(**SMALL_OPTIONS)
    assert [(r["setting"], r["samples"]) for r in result.rows] == [
        (s.label, n) for n in options.sample_counts for s in options.settings]
    for label in {r["setting"] for r in result.rows}:
        rows = [r for r in result.rows if r["setting"] == label]
        assert all(b[key] > a[key] for a, b in zip(rows, rows[1:])
                   for key in ("wall_time_s", "cpu_time_s", "gp_samples"))
    ref = result.reference
    for r in result.rows:
        assert r["alpha_mse"] == pytest.approx(r["alpha_mse_raw"] - ref["noise"]["Alpha"])
        assert 0 < r["depth_pixels"] <= 16 * 16
    assert ref["samples"] == 128 and ref["batches"] == 4
    assert result.crop is not None and set(result.crop["passes"]) == {"Alpha", "Depth"}
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0)
    assert {r["pass_name"] for r in result.ratios} <= {"Alpha", "Depth"}
    for clock in study.CLOCKS:
        curves = study_statistics.curves_of(result.rows, "Alpha", "corrected", clock)
        budgets = study_statistics.default_budgets(curves["adaptive"], curves["uniform"], 4)
        expected = study_statistics.equal_time_ratios(curves["adaptive"], curves["uniform"],
                                                      budgets)
        got = [r for r in result.ratios
               if (r["clock"], r["pass_name"], r["mse"]) == (clock, "Alpha", "corrected")]
        assert [r["uniform_over_adaptive"] for r in got] == \
            [r["uniform_over_adaptive"] for r in expected]


def test_crop_check_compares_the_reference_with_the_other_marcher(small_study):
    result, _ = small_study
    assert result.reference["marcher"] == "adaptive eta=1e-06, floor 0.02 l"
    crop = result.crop
    assert crop["marcher"].startswith("dense uniform N=64")
    assert (crop["width"], crop["height"], crop["samples"]) == (6, 6, 8)
    alpha = crop["passes"]["Alpha"]
    assert alpha["excess"] == pytest.approx(alpha["raw"] - alpha["noise"])
    assert alpha["z"] == pytest.approx(alpha["excess"] / alpha["se"])
    # On these short rays (about ten lengthscales in the band) both marchers follow
    # the GPIS law: the crop shows no excess error beyond the noise (a negative
    # z only says the noise estimate is on the safe side).
    assert all(c["z"] < K_SIGMA for c in crop["passes"].values())


def test_uniform_reference_swaps_the_roles():
    fields, camera = small_scene(8)
    options = study.StudyOptions(**dict(SMALL_OPTIONS, reference_method="uniform",
                                        reference_batch_samples=4, sample_counts=(1,),
                                        etas=(1e-2,), n_steps=(8,), crop_size=4))
    result = study.run_study(fields, camera, options)
    assert result.reference["marcher"].startswith("dense uniform N=64, spacing")
    assert result.crop["marcher"] == "adaptive eta=1e-06, floor 0.02 l"
    assert len(result.rows) == 2


def test_mse_falls_with_the_sample_count_for_every_setting(small_study):
    result, _ = small_study
    for label in {r["setting"] for r in result.rows}:
        first, last = (r for r in result.rows if r["setting"] == label and r["samples"] in (1, 16))
        margin = K_SIGMA * math.hypot(first["alpha_mse_se"], last["alpha_mse_se"])
        assert last["alpha_mse_raw"] < first["alpha_mse_raw"] - margin, label


def test_corrected_mse_of_the_references_own_estimator_is_its_noise(small_study):
    """eta = 1e-6 at the reference's floor renders like the reference: no bias, so the
    corrected Alpha MSE at S samples estimates the render's variance, which is the
    reference's (mean v, from 128 samples) times 128 / S."""
    result, _ = small_study
    row = next(r for r in result.rows
               if r["setting"] == "adaptive eta=1e-06" and r["samples"] == 16)
    ref = result.reference
    scale = ref["samples"] / 16
    expected = ref["noise"]["Alpha"] * scale
    se = math.hypot(row["alpha_mse_se"], ref["noise_se"]["Alpha"] * scale)
    assert abs(row["alpha_mse"] - expected) < K_SIGMA * se


def test_outputs_are_written(small_study, tmp_path):
    result, _ = small_study
    paths = study_outputs.write_outputs(result, tmp_path / "out")
    with open(paths["csv"]) as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(result.rows)
    assert list(table[0]) == study_outputs.table_columns(result)
    assert float(table[0]["alpha_mse_raw"]) == pytest.approx(result.rows[0]["alpha_mse_raw"],
                                                             rel=1e-5)
    with open(paths["ratios"]) as f:
        assert len(list(csv.DictReader(f))) == len(result.ratios)
    assert "Equal-time MSE ratio" in open(paths["summary"]).read()
    if HAS_MATPLOTLIB:
        assert paths["plot"] is not None
        assert open(paths["plot"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
        rgba = study_outputs.plot_rgba(result)
        assert rgba.ndim == 3 and rgba.shape[2] == 4 and rgba.dtype == np.float32
    else:
        assert paths["plot"] is None and "matplotlib" in paths["note"]


@pytest.mark.skipif(not HAS_MATPLOTLIB, reason="needs matplotlib")
def test_a_long_title_stays_inside_the_plot(small_study):
    result, _ = small_study
    long = dataclasses.replace(result, title="a scene description of many words " * 8)
    fig = study_outputs._figure(long)
    fig.canvas.draw()
    box = fig._suptitle.get_window_extent(fig.canvas.get_renderer())
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height
    assert fig._suptitle.get_text().replace("\n", " ").split() == long.title.split()


def test_without_matplotlib_the_tables_are_still_written(small_study, tmp_path, monkeypatch):
    result, _ = small_study
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    paths = study_outputs.write_outputs(result, tmp_path)
    assert paths["plot"] is None and "matplotlib is not installed" in paths["note"]
    assert not (tmp_path / "study.png").exists()
    assert (tmp_path / "study.csv").exists() and (tmp_path / "ratios.csv").exists()


def test_a_stopped_study_keeps_its_rows_and_writes_outputs(tmp_path):
    fields, camera = small_scene(8)
    options = study.StudyOptions(**dict(SMALL_OPTIONS, reference_batch_samples=4, crop_size=0))
    # Stop once the reference and the first chunk of every setting are done.
    stop_at = (4 * 4 + 4 * 1 + 0.5) / (4 * 4 + 4 * 16)
    result = study.run_study(fields, camera, options, progress=lambda f: f < stop_at)
    assert result.cancelled
    assert 4 <= len(result.rows) < 12
    assert {r["samples"] for r in result.rows[:4]} == {1}
    paths = study_outputs.write_outputs(result, tmp_path)
    with open(paths["csv"]) as f:
        assert len(list(csv.DictReader(f))) == len(result.rows)
    assert "stopped early" in open(paths["summary"]).read()


def test_a_study_stopped_in_the_reference_has_no_rows(tmp_path):
    fields, camera = small_scene(8)
    options = study.StudyOptions(**dict(SMALL_OPTIONS, reference_batch_samples=4, crop_size=0))
    result = study.run_study(fields, camera, options, progress=lambda f: False)
    assert result.cancelled and result.rows == [] and result.reference == {}
    paths = study_outputs.write_outputs(result, tmp_path)
    assert "No reference" in open(paths["summary"]).read()
    assert open(paths["csv"]).read().startswith("method,setting,")


def test_command_line_runs_a_built_in_scene(tmp_path, capsys):
    code = study_command_line.main(["--scene", "surface", "--size", "6", "--out", str(tmp_path), "--samples",
                       "1,2", "--etas", "0.01", "--n-steps", "8", "--reference-batches", "2",
                       "--reference-batch-samples", "2", "--crop", "0", "--quiet"])
    assert code == 0
    out = capsys.readouterr().out
    assert "| uniform | uniform N=8 |" in out
    assert (tmp_path / "study.csv").exists()


def test_a_shaded_study_measures_the_combined_pass():
    from gpis_addon.render.integrator import Shading
    from gpis_addon.render.lights import SunLight
    from gpis_addon.render.materials import Material

    fields, camera = small_scene(6)
    shading = Shading(materials=(Material(),), lights=(SunLight((0.0, 0.3, 1.0), 3.0),),
                      max_bounces=0)
    options = study.StudyOptions(**dict(SMALL_OPTIONS, sample_counts=(1, 2), etas=(1e-2,),
                                        n_steps=(8,), reference_batch_samples=2, crop_size=3))
    result = study.run_study(fields, camera, options, shading=shading)
    assert result.passes == ("Combined",)
    assert study_outputs.table_columns(result)[-3:] == ["combined_mse_raw", "combined_mse_se",
                                                "combined_mse"]
    assert all(r["combined_mse_raw"] > 0 for r in result.rows)
    assert set(result.crop["passes"]) == {"Combined"}


def test_crop_window_holds_the_largest_weight():
    weight = np.zeros((10, 12))
    weight[6:9, 1:4] = 1.0    # a ring's worth of weight away from the centre
    weight[2, 9] = 2.0
    assert study._crop_window(weight, 3) == (1, 6, 3, 3)
    assert study._crop_window(weight, 20) == (0, 0, 12, 10)
    assert study._crop_window(np.zeros((4, 4)), 2) == (0, 0, 2, 2)


def test_uniform_segment_lengths_and_the_published_baseline_are_settings():
    options = study.StudyOptions(etas=(1e-2,), n_steps=(8, 16), segment_lengths=(10.0,),
                                 published_n_steps=(32,), published_segment=4.0)
    labels = [s.label for s in options.settings]
    assert labels == ["adaptive eta=0.01", "uniform N=8", "uniform N=16",
                      "uniform N=8 seg=10l", "uniform N=16 seg=10l", "published N=32 seg=4l"]
    fields, _ = small_scene(4)
    lengthscale = fields[0].kernel.min_lengthscale
    by_label = {s.label: options.march_kwargs(s, fields) for s in options.settings}
    assert "march_options" not in by_label["uniform N=8"]
    assert by_label["uniform N=16 seg=10l"]["march_options"] == dict(
        segment_length=10.0 * lengthscale)
    assert by_label["published N=32 seg=4l"]["march_options"] == dict(
        segment_length=4.0 * lengthscale, band_clip=False)
    assert by_label["published N=32 seg=4l"]["method"] == "uniform"


def test_equal_time_ratios_against_the_published_baseline():
    adaptive = {"a": ([1.0, 2.0], [1e-2, 1e-3])}
    uniform = {"u": ([1.0, 2.0], [2e-2, 1e-2])}
    published = {"p": ([1.5, 3.0], [1e-1, 5e-2])}
    ratios = study_statistics.equal_time_ratios(adaptive, uniform, [1.0, 2.0], published)
    assert ratios[0]["best_published"] is None and ratios[0]["published_over_adaptive"] is None
    assert ratios[1]["best_published"] == "p"
    expected = study_statistics.interpolate_log_curve([1.5, 3.0], [1e-1, 5e-2], 2.0) / 1e-3
    assert ratios[1]["published_over_adaptive"] == pytest.approx(expected)
    assert ratios[1]["uniform_over_adaptive"] == pytest.approx(10.0)


@pytest.mark.parametrize("name", sorted(SCENES))
def test_every_built_in_scene_renders_its_object(name):
    """Each built-in scene gives fields and a camera of the asked size whose view holds the
    object: an 8 x 8 Alpha pass in [0, 1] with coverage somewhere."""
    description, build = SCENES[name]
    fields, camera = build(8)
    assert description and camera.width == camera.height == 8
    alpha = render_passes(fields, camera, samples=1, passes=("Alpha",), seed=3, workers=1).passes["Alpha"]
    assert np.all((alpha >= 0.0) & (alpha <= 1.0)) and alpha.max() > 0.0


def test_a_study_of_too_few_pixels_is_refused_before_rendering():
    fields, camera = small_scene(size=3)
    with pytest.raises(ValueError, match="at least 16 pixels for its standard errors, got 3 x 3"):
        study.run_study(fields, camera, study.StudyOptions(**SMALL_OPTIONS))


def test_a_published_segment_too_short_for_the_rays_is_refused_before_rendering():
    fields, camera = small_scene()
    options = study.StudyOptions(**dict(SMALL_OPTIONS, published_n_steps=(8,),
                                        published_segment=1e-4))
    rendered = []
    with pytest.raises(ValueError, match="published_segment 0.0001 .* above 100000"):
        study.run_study(fields, camera, options, progress=lambda f: rendered.append(f) or True)
    assert rendered == []


@pytest.mark.parametrize("field_name", ["etas", "n_steps", "segment_lengths", "published_n_steps"])
def test_a_setting_given_twice_is_refused(field_name):
    value = {"etas": (0.1, 0.1), "n_steps": (8, 8), "segment_lengths": (5.0, 5.0),
             "published_n_steps": (32, 32)}[field_name]
    with pytest.raises(ValueError, match=f"{field_name} holds a value twice"):
        study.StudyOptions(**dict(SMALL_OPTIONS, **{field_name: value}))


def test_cpu_time_counts_the_rendering_thread_and_not_the_others():
    # A thread hashing a large buffer keeps another core busy without the GIL;
    # the process's CPU time would count it, the study's CPU clock must not.
    fields, camera = small_scene(32)
    stop = threading.Event()

    def burn():
        data = bytes(1 << 24)
        while not stop.is_set():
            hashlib.sha256(data)

    burner = threading.Thread(target=burn)
    burner.start()
    try:
        run = study._Run(fields, None, None, 8 * 32 * 32, {})
        process_start = time.process_time()
        result = run.render(camera, 8, ("Alpha", "Depth"), seed=1)
        process_time = time.process_time() - process_start
    finally:
        stop.set()
        burner.join()
    wall = result.stats["wall_time"]
    # The elapsed clock may be slewed by up to 500 ppm (NTP); the CPU clock is not.
    assert result.stats["cpu_time"] <= wall * (1 + 5e-4) + 1e-6
    # The burner did run beside the render (on a machine with a second core).
    if (os.cpu_count() or 1) > 1:
        assert process_time > 1.5 * result.stats["cpu_time"]


@pytest.mark.parametrize("args, message", [
    (["--samples", "2,1"], "error: --samples must be strictly increasing"),
    (["--etas", "0.1,2"], "error: --etas (value 2) must lie strictly between 0 and 1"),
    (["--crop", "-1"], "error: --crop must be an integer >= 0"),
    (["--size", "2"], "raise --size"),
])
def test_the_command_line_names_a_refused_value_by_its_option(args, message, tmp_path, capsys):
    assert study_command_line.main(args + ["--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
