"""The command-line renderer and benchmark, run as a user runs them."""

import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT
from gpis_addon.render.exr import read_multilayer_exr

OpenEXR = pytest.importorskip("OpenEXR")


def run_module(module, *args):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=300)


def test_cli_renders_a_blend_file_and_prints_one_line(tiny_blend, tmp_path):
    out = tmp_path / "renders" / "frame.exr"
    done = run_module("operators.cli", "render", tiny_blend, "--out", out, "--samples", 2,
                      "--method", "uniform", "--passes", "Alpha,Depth")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout
    assert re.fullmatch(r".*tiny\.blend: 12x8, 2 samples per pixel, uniform, [0-9.]+ s -> .*frame\.exr",
                        lines[0])
    with OpenEXR.File(str(out), header_only=True) as exr:
        assert [p.name() for p in exr.parts] == ["ViewLayer.Alpha", "ViewLayer.Depth"]
        assert exr.parts[0].header["gpis/samples"] == 2
        assert exr.parts[0].header["gpis/method"] == "uniform"
    assert not (tmp_path / "ignored.exr").exists()


def test_cli_renders_the_same_file_in_one_or_three_processes(tiny_blend, tmp_path):
    images = []
    for processes in (1, 3):
        out = tmp_path / f"frame{processes}.exr"
        done = run_module("operators.cli", "render", tiny_blend, "--out", out, "--samples", 4,
                          "--passes", "Alpha,Depth,Normal,Samples", "--processes", processes)
        assert done.returncode == 0, done.stderr
        images.append(read_multilayer_exr(out))
    assert images[0].keys() == images[1].keys() == {"Alpha", "Depth", "Normal", "Samples"}
    for name, image in images[0].items():
        np.testing.assert_array_equal(image, images[1][name], err_msg=name)
    assert 0 < images[0]["Alpha"].mean() < 1


def test_cli_names_the_file_it_writes_when_the_name_is_not_exr(tiny_blend, tmp_path):
    done = run_module("operators.cli", "render", tiny_blend, "--out", tmp_path / "frame.png",
                      "--samples", 1, "--passes", "Alpha")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("frame.png.exr") and (tmp_path / "frame.png.exr").is_file()


@pytest.mark.parametrize("option, value", [("--seed", 2**40), ("--resolution", "2x2"), ("--eta", "1e-300"),
                                           ("--eta", "0.99999999"), ("--resolution", "100000x8"),
                                           ("--percentage", 40000), ("--processes", 5000)])
def test_cli_refuses_settings_blender_cannot_hold(tiny_blend, tmp_path, option, value):
    done = run_module("operators.cli", "render", tiny_blend, "--out", tmp_path / "f.exr", option, value)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert option in done.stderr, done.stderr


@pytest.mark.parametrize("option, value, message", [
    ("--samples", 10**11, "more than Blender's setting can hold"),
    ("--sdf-resolution", 2000, "outside the setting's range 24 to 1024"),
])
def test_cli_refuses_values_the_setting_would_clamp_or_cannot_hold(tiny_blend, tmp_path, option, value, message):
    done = run_module("operators.cli", "render", tiny_blend, "--out", tmp_path / "f.exr", option, value)
    assert done.returncode == 1 and not (tmp_path / "f.exr").exists()
    assert done.stderr.strip() == f"error: {option} {value}: {message}"


def test_cli_reports_errors_with_exit_status_1(tiny_blend, tmp_path):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    done = run_module("operators.cli", "render", tiny_blend, "--out", blocker / "frame.exr")
    assert done.returncode == 1
    assert done.stdout == ""
    assert re.search(r"^error: GPIS render settings: '.*not_a_folder' is not a folder$",
                     done.stderr, re.M), done.stderr


@pytest.mark.parametrize("out, message", [
    ("", "error: --out is empty; give the OpenEXR file to write"),
    ("{tmp}", "error: --out {tmp}: is a folder; give the OpenEXR file to write in it (e.g. frame.exr)"),
    ("{tmp}/new/", "error: --out {tmp}/new/: is a folder; give the OpenEXR file to write in it "
                   "(e.g. frame.exr)"),
])
def test_cli_refuses_an_out_that_names_no_file(tiny_blend, tmp_path, out, message):
    """An empty ``--out`` or a folder used to write ``<folder>.exr`` beside it."""
    folder = tmp_path / "out"
    folder.mkdir()
    done = run_module("operators.cli", "render", tiny_blend, "--out", out.format(tmp=folder))
    assert done.returncode == 1 and done.stderr.strip() == message.format(tmp=folder)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "tiny.blend"]
    assert list(folder.iterdir()) == []


def test_cli_reads_double_slash_as_the_folder_of_the_blend_file(tiny_blend, tmp_path):
    done = run_module("operators.cli", "render", tiny_blend, "--out", "//beside.exr",
                      "--samples", 1, "--passes", "Alpha")
    assert done.returncode == 0, done.stderr
    assert (tiny_blend.parent / "beside.exr").is_file()


def test_cli_names_a_file_that_is_not_a_blend_file_in_one_line(tmp_path):
    fake = tmp_path / "notes.blend"
    fake.write_text("not a blend file")
    done = run_module("operators.cli", "render", fake, "--out", tmp_path / "f.exr")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.startswith(f"error: {fake}: ") and len(done.stderr.strip().splitlines()) == 1


def test_cli_fills_the_hashes_of_a_single_frame_with_the_current_frame(tiny_blend, tmp_path):
    done = run_module("operators.cli", "render", tiny_blend, "--out", tmp_path / "out" / "f_###.exr",
                      "--samples", 1, "--passes", "Alpha")
    assert done.returncode == 0, done.stderr
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["f_001.exr"]


def test_cli_renders_the_scene_it_is_given(tiny_blend, tmp_path):
    """Without --scene the scene active when the file was saved; with it, the
    scene named (its own size); an unknown name is refused, listing them."""
    import bpy

    other = bpy.data.scenes.new("Other")
    for obj in bpy.context.scene.objects:
        other.collection.objects.link(obj)
    other.camera = bpy.context.scene.camera
    other.render.resolution_x, other.render.resolution_y, other.render.resolution_percentage = 16, 10, 100
    other.gpis_render.samples, other.gpis_render.sdf_resolution = 1, 32
    two = tmp_path / "two.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(two))
    sizes = {}
    for scene in (None, "Other"):
        chosen = () if scene is None else ("--scene", scene)
        done = run_module("operators.cli", "render", two, "--out", tmp_path / "f.exr", *chosen)
        assert done.returncode == 0, done.stderr
        sizes[scene] = re.search(r": (\d+x\d+),", done.stdout).group(1)
    assert sizes == {None: "12x8", "Other": "16x10"}
    done = run_module("operators.cli", "render", two, "--out", tmp_path / "f.exr", "--scene", "Missing")
    assert done.returncode == 1
    assert done.stderr.strip() == f"error: --scene Missing: {two} has no such scene (it has 'Other', 'Scene')"


def test_bench_prints_one_row_per_method(tiny_blend):
    done = run_module("operators.bench", "--blend", tiny_blend, "--size", 8, "--samples", 1,
                      "--processes", 1)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert lines[0].endswith("8 x 8, 1 samples per pixel, passes Alpha, Depth, Normal, "
                             "SDF resolution 32")
    rows = [[cell.strip() for cell in line.split("|")[1:-1]] for line in lines[3:]]
    assert [(row[0], row[2]) for row in rows] == [("adaptive", "1"), ("uniform", "1")]


def test_bench_repeats_the_methods_in_turn_and_prints_medians(tiny_blend):
    done = run_module("operators.bench", "--blend", tiny_blend, "--size", 8, "--samples", 1,
                      "--processes", 1, "--repeat", 3)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    rows = [[cell.strip() for cell in line.split("|")[1:-1]] for line in lines[3:9]]
    assert [row[0] for row in rows] == ["adaptive", "uniform"] * 3
    medians = lines.index("medians of 3 runs, the methods in turn")
    assert [line.split("|")[1].strip() for line in lines[medians + 3:medians + 5]] == ["adaptive", "uniform"]
    assert re.fullmatch(r"uniform / adaptive, run by run: median march \d+\.\d\d \(\d+\.\d\d to \d+\.\d\d\), "
                        r"total \d+\.\d\d \(\d+\.\d\d to \d+\.\d\d\)", lines[-1]), lines[-1]
