"""The Flamenco job type (docs/flamenco/gpis.js) compiled under node.

Flamenco's job compiler API is stood in for by ``flamenco_harness.js``
(tasks, commands, dependencies and its frame chunker), so this checks the
script's own logic: one task per frame and sample range, one merge per frame
that depends on exactly its frame's parts, ranges covering all samples.
"""

import json
import os
import shutil
import subprocess

import pytest

from gpis_addon.render import parts as parts_module

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "..", "docs", "flamenco", "gpis.js")
NODE = shutil.which("node")

pytestmark = pytest.mark.skipif(NODE is None, reason="node is not installed")


def compiled(**settings):
    done = subprocess.run([NODE, os.path.join(HERE, "flamenco_harness.js"), SCRIPT,
                           json.dumps(settings)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def cli_args(task):
    (command,) = task["commands"]
    assert command["name"] == "exec" and command["parameters"]["exe"] == "/bin/sh"
    args = command["parameters"]["args"]
    assert args[0] == "-c" and args[2] == "/opt/gpis"
    return args[3:]


def test_frames_split_into_sample_ranges_and_one_merge_per_frame():
    tasks = compiled(frames="3-4, 9", samples=100, samples_per_task=32,
                     render_output_root="/out", gpis_root="/opt/gpis", blendfile="/b/s.blend")
    merges = [t for t in tasks if t["name"].startswith("merge-")]
    renders = [t for t in tasks if t["name"].startswith("render-")]
    assert [m["name"] for m in merges] == ["merge-0003", "merge-0004", "merge-0009"]
    assert len(renders) == 3 * 4
    for merge in merges:
        frame = merge["name"].split("-")[1]
        mine = [t for t in renders if t["name"].startswith(f"render-{frame}-")]
        assert merge["dependencies"] == [t["name"] for t in mine]
        ranges = []
        outs = []
        for task in mine:
            args = cli_args(task)
            assert args[:4] == ["render", "/b/s.blend", "--frame", str(int(frame))]
            assert args[args.index("--samples") + 1] == "100"
            start, stop = map(int, args[args.index("--sample-range") + 1].split(":"))
            ranges.append((start, stop))
            outs.append(args[args.index("--out") + 1])
        assert ranges == [(0, 32), (32, 64), (64, 96), (96, 100)]
        # parts of a power-of-two size are each one block
        assert [len(parts_module.canonical_blocks(*r)) for r in ranges[:3]] == [1, 1, 1]
        merge_args = cli_args(merge)
        assert merge_args == ["merge"] + outs + ["--out", f"/out/frame_{frame}.exr"]
        assert all(o.startswith(f"/out/parts_{frame}/") for o in outs)


def test_bad_sample_settings_are_refused():
    done = subprocess.run([NODE, os.path.join(HERE, "flamenco_harness.js"), SCRIPT,
                           json.dumps(dict(frames="1", samples=16, samples_per_task=0,
                                           render_output_root="/o", gpis_root="/g",
                                           blendfile="/b"))],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "samples_per_task (0)" in done.stderr
