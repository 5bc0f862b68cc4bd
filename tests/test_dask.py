"""Renders on executors: a thread pool, and a real Dask cluster of worker processes.

The pieces of a render are independent and their results are added in
order, so any executor gives the passes of the single-process render bit
for bit. The Dask tests share one ``distributed.LocalCluster`` (worker
processes, one thread each), scaled up from 1 to 3 workers.
"""

import os
import signal
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from gpis_addon.field import GPIS
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.geometry.mesh_sdf import MIN_RESOLUTION, MeshSDF
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render.camera import Camera
from gpis_addon.render.integrator import Shading
from gpis_addon.render.lights import SunLight
from gpis_addon.render.materials import Material
from gpis_addon.render.passes import RAYS_PER_TILE, render_passes

PLAIN = ("Alpha", "Depth", "Normal", "Samples")
SHADED = ("Combined", "CombinedError")
# Seconds the cluster tests wait for workers to come or tasks to go.
CLUSTER_WAIT = 120


def camera(width=16, height=12):
    m = np.eye(4)
    m[2, 3] = 5.0
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0)


def fields():
    return [GPIS(SphereSDF((0.1, 0.05, 0.0), 1.0), SquaredExponential(0.05, 0.3)),
            GPIS(SphereSDF((-0.6, 0.0, -0.5), 0.5), SquaredExponential(0.05, 0.3))]


def shading():
    direction = np.array([0.48, 0.29, 0.83])
    return Shading(materials=[Material((0.8, 0.5, 0.2)), Material((0.3, 0.6, 0.9))],
                   lights=[SunLight(direction / np.linalg.norm(direction), 2.5)],
                   world=(0.1, 0.1, 0.1), max_bounces=1)


def plain(**kw):
    kw.setdefault("samples", 6)
    return render_passes(fields(), camera(), passes=PLAIN, seed=4, **kw)


def shaded(**kw):
    return render_passes(fields(), camera(), samples=3, passes=SHADED, seed=4,
                         shading=shading(), **kw)


def assert_same_passes(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name]), name


@pytest.fixture(scope="module")
def single():
    return {"plain": plain(), "shaded": shaded()}


def test_a_thread_pool_gives_the_single_process_passes(single):
    with ThreadPoolExecutor(3) as pool:
        assert_same_passes(plain(executor=pool).passes, single["plain"].passes)
        # 128 x 64 pixels: one tile, so one sample per batch
        kw = dict(passes=PLAIN, seed=4, max_rays_per_batch=RAYS_PER_TILE)
        result = render_passes(fields(), camera(128, 64), samples=4, executor=pool,
                               progress=lambda fraction: False, **kw)
    assert result.cancelled and result.samples_done == 1
    assert_same_passes(result.passes,
                       render_passes(fields(), camera(128, 64), samples=1, **kw).passes)


# --- Dask ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    import dask
    from gpis_addon.workers import DASK_WORKER_CONFIG
    # held while the cluster lives: the workers it restarts get it too
    with dask.config.set(DASK_WORKER_CONFIG):
        with distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1,
                                      dashboard_address=None, scheduler_port=0,
                                      silence_logs=40) as local:
            with distributed.Client(local) as client:
                client.wait_for_workers(1, timeout=CLUSTER_WAIT)
                yield local, client


def test_dask_workers_keep_the_dynamic_malloc_thresholds(cluster):
    # a fixed malloc threshold would make each numpy temporary above 128 KiB a fresh mmap
    env = cluster[1].run(lambda: {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")})
    assert env and all(not variables for variables in env.values())


def test_connect_scheduler_by_address_or_scheduler_file(cluster, tmp_path):
    import json
    from gpis_addon.workers import SchedulerError, connect_scheduler
    address = cluster[1].scheduler.address
    scheduler_file = tmp_path / "scheduler.json"
    scheduler_file.write_text(json.dumps({"address": address, "type": "Scheduler"}))
    for where in (address, str(scheduler_file)):
        with connect_scheduler(where, CLUSTER_WAIT) as client:
            assert client.scheduler.address == address
    not_one = tmp_path / "notes.txt"
    not_one.write_text("tcp://nowhere")
    with pytest.raises(SchedulerError, match="notes.txt is not a Dask scheduler file"):
        connect_scheduler(str(not_one), 1)
    with pytest.raises(SchedulerError, match="cannot reach the Dask scheduler no address"):
        connect_scheduler("no address", 1)


def scaled(cluster, n):
    local, client = cluster
    if len(client.nthreads()) != n:
        local.scale(n)
        client.wait_for_workers(n, timeout=CLUSTER_WAIT)
    assert len(client.nthreads()) == n
    return client


@pytest.mark.slow
@pytest.mark.parametrize("n_workers", [1, 2, 3])
def test_dask_passes_equal_the_single_process_render(cluster, single, n_workers):
    client = scaled(cluster, n_workers)
    result = plain(executor=client)
    assert_same_passes(result.passes, single["plain"].passes)
    assert result.stats["workers"] == n_workers
    assert_same_passes(shaded(executor=client.get_executor()).passes, single["shaded"].passes)


def test_dask_builds_the_same_mesh_sdf(cluster):
    from test_mesh_sdf import box_mesh
    client = scaled(cluster, 2) if len(cluster[1].nthreads()) < 2 else cluster[1]
    v, t = box_mesh(0.5)
    local = MeshSDF(v, t, resolution=MIN_RESOLUTION)
    remote = MeshSDF(v, t, resolution=MIN_RESOLUTION, executor=client)
    assert np.array_equal(remote._grid, local._grid)


@pytest.mark.slow
def test_dask_render_reports_every_piece_in_order(cluster):
    client = scaled(cluster, 2) if len(cluster[1].nthreads()) < 2 else cluster[1]
    seen = []
    # 160 x 128 pixels: 3 tiles of RAYS_PER_TILE rays per sample
    result = render_passes(fields(), camera(160, 128), samples=3, passes=PLAIN, seed=4,
                           executor=client, on_piece=lambda done, total: seen.append((done, total)))
    assert result.samples_done == 3
    assert seen == [(k, 9) for k in range(1, 10)]


def wait_until_idle(client):
    def tasks(dask_scheduler):
        return len(dask_scheduler.tasks)

    deadline = time.monotonic() + CLUSTER_WAIT
    while client.run_on_scheduler(tasks) and time.monotonic() < deadline:
        time.sleep(0.2)
    return client.run_on_scheduler(tasks)


@pytest.mark.slow
def test_dask_cancel_keeps_the_finished_samples_and_cancels_the_rest(cluster):
    client = scaled(cluster, 2) if len(cluster[1].nthreads()) < 2 else cluster[1]
    calls = []

    def stop_after_two(fraction):
        calls.append(fraction)
        return len(calls) < 2

    # 128 x 64 pixels: one tile, so one sample per batch
    kw = dict(passes=PLAIN, seed=4, max_rays_per_batch=RAYS_PER_TILE)
    result = render_passes(fields(), camera(128, 64), samples=8, executor=client,
                           progress=stop_after_two, **kw)
    assert result.cancelled and result.samples_done == 2
    reference = render_passes(fields(), camera(128, 64), samples=2, **kw)
    assert_same_passes(result.passes, reference.passes)
    assert wait_until_idle(client) == 0


@pytest.mark.slow
def test_dask_worker_killed_mid_render_gives_the_same_passes(cluster):
    client = scaled(cluster, 3)
    pids = list(client.run(os.getpid).values())
    killed = []

    def kill_one(fraction):
        if not killed:
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])
        return True

    kw = dict(passes=PLAIN, seed=4, max_rays_per_batch=RAYS_PER_TILE)
    result = render_passes(fields(), camera(128, 64), samples=6, executor=client,
                           progress=kill_one, **kw)
    assert killed and not result.cancelled and result.samples_done == 6
    reference = render_passes(fields(), camera(128, 64), samples=6, **kw)
    assert_same_passes(result.passes, reference.passes)
    # the nanny restarted the worker
    client.wait_for_workers(3, timeout=CLUSTER_WAIT)
    assert pids[0] not in client.run(os.getpid).values()


@pytest.mark.slow
def test_dask_render_without_workers_fails_clearly_in_bounded_time(cluster, monkeypatch):
    import gpis_addon.workers as workers_module
    local, client = cluster
    monkeypatch.setattr(workers_module, "DASK_NO_WORKER_SECONDS", 3.0)
    local.scale(0)
    deadline = time.monotonic() + CLUSTER_WAIT
    while client.nthreads() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not client.nthreads()
    try:
        with pytest.raises(RuntimeError, match="has had no worker for 3 s"):
            plain(executor=client)
    finally:
        local.scale(1)
        client.wait_for_workers(1, timeout=CLUSTER_WAIT)
