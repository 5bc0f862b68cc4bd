"""Render parts from the command line (--sample-range) and their merge."""

import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT
from gpis_addon.render.exr import read_exr_attributes, read_multilayer_exr

OpenEXR = pytest.importorskip("OpenEXR")


def cli(*args):
    return subprocess.run([sys.executable, "-m", "operators.cli", *map(str, args)],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)


def test_parts_rendered_and_merged_on_the_command_line_equal_one_run(tiny_blend, tmp_path):
    common = ("--samples", 5, "--passes", "Alpha,Depth,Normal,Samples")
    done = cli("render", tiny_blend, "--out", tmp_path / "frame.exr", *common)
    assert done.returncode == 0, done.stderr
    paths = []
    for k, (sample_range, count, last) in enumerate((("0:2", 2, 1), ("2:5", 3, 4))):
        paths.append(tmp_path / "parts" / f"part{k}.exr")
        done = cli("render", tiny_blend, "--out", paths[-1], "--sample-range", sample_range,
                   *common)
        assert done.returncode == 0, done.stderr
        assert re.fullmatch(rf".*tiny\.blend: 12x8, {count} samples per pixel \(samples "
                            rf"{2 * k} to {last} of 5\), adaptive, [0-9.]+ s -> .*\.exr",
                            done.stdout.strip())
        assert read_exr_attributes(paths[-1])["gpis/sample_range"] == sample_range
    done = cli("merge", *paths, "--out", tmp_path / "merged.exr")
    assert done.returncode == 0, done.stderr
    assert re.fullmatch(r"2 parts: 12x8, 5 samples per pixel, [0-9.]+ s -> .*merged\.exr",
                        done.stdout.strip())
    single, merged = read_multilayer_exr(tmp_path / "frame.exr"), \
        read_multilayer_exr(tmp_path / "merged.exr")
    assert single.keys() == merged.keys() == {"Alpha", "Depth", "Normal", "Samples"}
    for name in single:
        np.testing.assert_array_equal(merged[name], single[name], err_msg=name)
    attributes = read_exr_attributes(tmp_path / "merged.exr")
    assert attributes["gpis/samples"] == 5 and attributes["gpis/method"] == "adaptive"

    done = cli("merge", paths[1], "--out", tmp_path / "half.exr")
    assert done.returncode == 1
    assert done.stderr.strip() == "error: samples 0 to 1 of the 5 are in no part"
    junk = tmp_path / "junk.exr"
    junk.write_text("junk\n")
    done = cli("merge", paths[0], junk, "--out", tmp_path / "junk_merged.exr")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.startswith(f"error: {junk}: not an OpenEXR file, or a damaged one"), done.stderr
    done = cli("merge", *paths, "--out", paths[0] / "merged.exr")  # a file where a folder would be
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.startswith(f"error: {paths[0] / 'merged.exr'}: cannot be written"), done.stderr
    done = cli("render", tiny_blend, "--out", tmp_path / "bad.exr", "--sample-range", "4:9",
               *common)
    assert done.returncode == 1 and "sample_range" in done.stderr, done.stderr


@pytest.mark.slow
def test_cli_renders_on_a_dask_cluster_as_it_renders_here(tiny_blend, tmp_path):
    distributed = pytest.importorskip("distributed")
    common = ("--samples", 4, "--passes", "Alpha,Depth,Normal")
    done = cli("render", tiny_blend, "--out", tmp_path / "local.exr", *common)
    assert done.returncode == 0, done.stderr
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None, scheduler_port=0,
                                  silence_logs=40) as cluster:
        done = cli("render", tiny_blend, "--out", tmp_path / "dask.exr",
                   "--scheduler", cluster.scheduler_address, *common)
        assert done.returncode == 0, done.stderr
        parts = []
        for k, sample_range in enumerate(("0:1", "1:4")):
            parts.append(tmp_path / f"part{k}.exr")
            done = cli("render", tiny_blend, "--out", parts[-1], "--sample-range", sample_range,
                       "--scheduler", cluster.scheduler_address, *common)
            assert done.returncode == 0, done.stderr
    done = cli("merge", *parts, "--out", tmp_path / "merged.exr")
    assert done.returncode == 0, done.stderr
    local = read_multilayer_exr(tmp_path / "local.exr")
    for name in ("dask.exr", "merged.exr"):
        other = read_multilayer_exr(tmp_path / name)
        assert other.keys() == local.keys()
        for pass_name in local:
            np.testing.assert_array_equal(other[pass_name], local[pass_name],
                                          err_msg=f"{name} {pass_name}")
    assert read_exr_attributes(tmp_path / "dask.exr")["gpis/samples"] == 4


@pytest.mark.slow  # the client waits cli.SCHEDULER_TIMEOUT seconds
def test_cli_reports_an_unreachable_scheduler(tiny_blend, tmp_path):
    pytest.importorskip("distributed")
    done = cli("render", tiny_blend, "--out", tmp_path / "x.exr", "--scheduler",
               "tcp://127.0.0.1:9", "--samples", 1)
    assert done.returncode == 1
    assert done.stderr.strip().startswith("error: cannot reach the Dask scheduler "
                                          "tcp://127.0.0.1:9"), done.stderr
