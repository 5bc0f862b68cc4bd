"""The Scheduler setting: the render operator and the GPIS engine on a Dask cluster.

One small ``distributed.LocalCluster`` (one worker process, one thread) serves
the module. A render on it must give the passes of the same render here bit
for bit, show its pieces in the status line, and a scheduler that does not
answer must fail the render with a message naming it. Without ``distributed``
the setting is neither drawn nor used.
"""

import importlib
import sys

import bpy
import numpy as np
import pytest

from test_blender_engine import read_exr, scene  # noqa: F401 (scene is a fixture)
from test_blender_settings import _drawn
from tests.clusters import one_worker_cluster

distributed = pytest.importorskip("distributed")

# No scheduler listens on the discard port.
UNREACHABLE = "tcp://127.0.0.1:9"


def module(extension, name):
    return importlib.import_module(f"{extension}.{name}")


@pytest.fixture(scope="module")
def address(extension):
    config = module(extension, "gpis_addon.workers").DASK_WORKER_CONFIG
    with one_worker_cluster(config) as (cluster, _):
        yield cluster.scheduler_address


@pytest.fixture
def statuses(extension, monkeypatch):
    """Every status line the render jobs set, in order."""
    job_class = module(extension, "operators.render_job").RenderJob
    set_status = job_class.set_status
    seen = []

    def recorded(self, text):
        seen.append(text)
        set_status(self, text)

    monkeypatch.setattr(job_class, "set_status", recorded)
    return seen


def operator_passes(extension, scene, path):  # noqa: F811 (the fixture's value)
    scene.gpis_render.output_path = str(path)
    bpy.ops.gpis.render_passes()
    return module(extension, "gpis_addon.render.exr").read_multilayer_exr(path)


def assert_same_passes(a, b):
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_the_scheduler_is_drawn_only_when_distributed_imports(empty_file, extension,
                                                              monkeypatch):
    panels = module(extension, "operators.panels")
    settings = bpy.context.scene.gpis_render
    context = type("Context", (), {"scene": bpy.context.scene})()
    assert (settings, "scheduler") in _drawn(panels.RENDER_PT_gpis, context)
    monkeypatch.setitem(sys.modules, "distributed", None)
    drawn = _drawn(panels.RENDER_PT_gpis, context)
    assert (settings, "scheduler") not in drawn
    assert (settings, "samples") in drawn


def test_a_scheduler_without_distributed_is_ignored_with_a_warning(extension, scene,  # noqa: F811
                                                                   tmp_path, statuses,
                                                                   monkeypatch):
    local = operator_passes(extension, scene, tmp_path / "local.exr")
    scene.gpis_render.scheduler = UNREACHABLE
    monkeypatch.setitem(sys.modules, "distributed", None)  # as where it is not installed
    job = module(extension, "operators.render_job").read_job(bpy.context)
    assert job.scheduler is None
    assert any(f"Scheduler '{UNREACHABLE}' ignored" in w for w in job.warnings)
    ignored = operator_passes(extension, scene, tmp_path / "ignored.exr")
    assert_same_passes(ignored, local)
    assert not any("Dask" in text or "pieces" in text for text in statuses)


def test_the_operator_renders_on_the_scheduler_as_here(extension, scene, tmp_path,  # noqa: F811
                                                       address, statuses):
    local = operator_passes(extension, scene, tmp_path / "local.exr")
    assert not any("pieces" in text for text in statuses)
    scene.gpis_render.scheduler = address
    on_cluster = operator_passes(extension, scene, tmp_path / "cluster.exr")
    assert_same_passes(on_cluster, local)
    assert f"connecting to the Dask scheduler {address}" in statuses
    pieces = [text.split(": ")[1].split(" pieces")[0] for text in statuses
              if text.startswith(f"marching on {address}: ")]
    # 16 x 12 pixels: one tile, so one piece per sample
    assert pieces == ["1/2", "2/2"]


def test_f12_renders_on_the_scheduler_as_here(extension, scene, address,  # noqa: F811
                                              monkeypatch):
    bpy.ops.render.render(write_still=True)
    local = read_exr(scene.render.filepath)
    engine = module(extension, "operators.engine")
    stats = []
    stats_text = engine.FrameRender.stats_text

    def recorded(self, phase):
        text = stats_text(self, phase)
        stats.append(text)
        return text

    monkeypatch.setattr(engine.FrameRender, "stats_text", recorded)
    scene.gpis_render.scheduler = address
    bpy.ops.render.render(write_still=True)
    assert_same_passes(read_exr(scene.render.filepath), local)
    pieces = [part for text in stats for part in text.split(" | ") if part.startswith("Pieces")]
    assert pieces[0] == "Pieces 1/2 on the cluster" and pieces[-1] == "Pieces 2/2 on the cluster"
    assert any(text.split(" | ")[1] == f"Connecting to {address}" for text in stats)


@pytest.mark.parametrize("bad", [UNREACHABLE, "no scheduler here"])
def test_a_scheduler_that_does_not_answer_is_reported(extension, scene, monkeypatch,  # noqa: F811
                                                      bad):
    monkeypatch.setattr(module(extension, "operators.render_job"), "SCHEDULER_TIMEOUT", 2.0)
    scene.gpis_render.scheduler = bad
    message = f"cannot reach the Dask scheduler {bad}"
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.gpis.render_passes()
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.render.render(write_still=True)


def test_f12_survives_its_only_worker_killed(extension, scene, address, monkeypatch):  # noqa: F811
    import os
    import signal

    bpy.ops.render.render(write_still=True)
    local = read_exr(scene.render.filepath)
    engine = module(extension, "operators.engine")
    on_piece = engine.FrameRender._on_piece
    with distributed.Client(address) as client:
        pids = list(client.run(os.getpid).values())
    killed = []

    def kill_at_the_first(self, done, total):
        if not killed:
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])
        on_piece(self, done, total)

    monkeypatch.setattr(engine.FrameRender, "_on_piece", kill_at_the_first)
    scene.gpis_render.scheduler = address
    # the pieces left wait for the worker the nanny starts again, which must load
    # the extension's core under its Blender name to run them
    bpy.ops.render.render(write_still=True)
    assert killed == pids[:1]
    assert_same_passes(read_exr(scene.render.filepath), local)
