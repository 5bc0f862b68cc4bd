"""Renders on executors: a thread pool, and a real Dask cluster of worker processes.

The pieces of a render are independent and their results are added in
order, so any executor gives the passes of the single-process render bit
for bit. The Dask tests share one ``distributed.LocalCluster`` (worker
processes, one thread each), scaled up from 1 to 3 workers.
"""

import concurrent.futures
import multiprocessing
import os
import signal
import threading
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
from tests.clusters import CLUSTER_WAIT, one_worker_cluster

PLAIN = ("Alpha", "Depth", "Normal", "Samples")
SHADED = ("Combined", "CombinedError")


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


UNIFORM_64 = dict(samples=2, method="uniform", n_steps=64)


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


def assert_same_uniform_passes(a, b, max_pixels=0.02, rounding=1e-3):
    """The uniform method factors its 65 x 65 covariances with LAPACK, whose
    rounding can change with another process's BLAS setup (README, Dask). The
    normals, conditioned through that nearly singular factor (condition number
    up to 65 / nugget), amplify a last-bit change to visible digits, so values
    may differ within ``rounding``; a last-bit change can also move one
    sample's crossing to the next grid point, so at most ``max_pixels`` of the
    pixels may differ by more."""
    assert a.keys() == b.keys()
    for name in a:
        gap = np.abs(a[name].astype(np.float64) - b[name]).reshape(a[name].shape[0], a[name].shape[1], -1)
        differs = np.any(gap > rounding, axis=2)
        assert differs.mean() <= max_pixels, (name, int(differs.sum()), float(gap.max()))


@pytest.fixture(scope="module")
def single():
    # The uniform reference is rendered in a process started like the cluster's
    # workers (spawned, with this process's environment), so that its BLAS is set
    # up as theirs: this test process's own BLAS may have been set up otherwise.
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        uniform = plain(executor=pool, **UNIFORM_64)
    return {"plain": plain(), "shaded": shaded(), "uniform": uniform}


def test_should_stop_is_asked_here_not_sent_with_the_pieces(single):
    """With an executor ``should_stop`` stays in this process: a callable that
    cannot be pickled works with a process pool, and changes nothing."""
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        result = plain(executor=pool, should_stop=lambda: False)
    assert_same_passes(result.passes, single["plain"].passes)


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
    pytest.importorskip("distributed")
    from gpis_addon.workers import DASK_WORKER_CONFIG
    with one_worker_cluster(DASK_WORKER_CONFIG) as (local, client):
        yield local, client


def test_dask_workers_get_this_processs_environment(cluster):
    # no fixed malloc threshold (each numpy temporary above 128 KiB would be a fresh
    # mmap), and the BLAS threads of this process (they change the dense factorizations)
    names = ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
             "OPENBLAS_NUM_THREADS")
    here = {name: os.environ.get(name) for name in names}
    env = cluster[1].run(lambda: {name: os.environ.get(name) for name in names})
    assert env and all(variables == here for variables in env.values())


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


def test_a_failed_connection_leaves_no_client_behind():
    """A Client whose start failed lives on in reference cycles; collected later, its
    close can run inside the start of the next Client and deadlock on distributed's
    loop lock. ``connect_scheduler`` collects it before reporting the failure."""
    import gc
    distributed = pytest.importorskip("distributed")
    from gpis_addon.workers import SchedulerError, connect_scheduler

    def clients():
        return [o for o in gc.get_objects() if isinstance(o, distributed.Client)]

    gc.collect()
    before = len(clients())
    for bad in ("tcp://127.0.0.1:9", "no scheduler here"):
        with pytest.raises(SchedulerError, match="cannot reach the Dask scheduler"):
            connect_scheduler(bad, 1)
        assert len(clients()) == before, bad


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
    assert_same_uniform_passes(plain(executor=client, **UNIFORM_64).passes, single["uniform"].passes)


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


def without_times(value):
    """A study's result without its clock readings (they differ between runs)."""
    if isinstance(value, dict):
        return {k: without_times(v) for k, v in value.items() if "time" not in k}
    if isinstance(value, list):
        return [without_times(v) for v in value]
    return value


def test_dask_study_equals_the_default_run(cluster):
    from test_study import SMALL_OPTIONS, small_scene
    from gpis_addon.study import run as study
    client = scaled(cluster, 2) if len(cluster[1].nthreads()) < 2 else cluster[1]
    scene_fields, scene_camera = small_scene(8)
    options = study.StudyOptions(**dict(SMALL_OPTIONS, reference_batch_samples=4,
                                        sample_counts=(1, 2), etas=(1e-2,), n_steps=(8,),
                                        crop_size=4))
    here = study.run_study(scene_fields, scene_camera, options)
    remote = study.run_study(scene_fields, scene_camera, options, executor=client)
    assert not here.cancelled and not remote.cancelled
    assert len(here.rows) == 4 and here.crop is not None  # 2 settings x 2 sample counts
    for name in ("rows", "reference"):
        assert without_times(getattr(remote, name)) == without_times(getattr(here, name)), name
    # the crop check's dense uniform run (N = 64) factors with LAPACK: see assert_same_uniform_passes
    assert_close(without_times(remote.crop), without_times(here.crop), rel=1e-3)


def assert_close(a, b, rel):
    """Nested dicts and lists of numbers equal within ``rel`` (other values exactly)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_close(a[k], b[k], rel)
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_close(x, y, rel)
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=rel, abs=1e-12)
    else:
        assert a == b


def kill_a_worker(client, monkeypatch, when):
    """SIGKILL one of the cluster's workers during the next map: ``"before the task"``
    just before the task is submitted, ``"while a piece runs"`` as soon as the
    scheduler sees one running. Returns the list that gets the killed pid."""
    pids = client.run(os.getpid)
    submit = client.submit
    killed = []

    def kill_the_first_running():
        deadline = time.monotonic() + CLUSTER_WAIT
        while time.monotonic() < deadline:
            running = [w for w, keys in client.processing().items()
                       if any(str(key).startswith("_call") for key in keys)]
            if running:
                os.kill(pids[running[0]], signal.SIGKILL)
                killed.append(pids[running[0]])
                return
            time.sleep(0.01)

    def counted(*args, **kwargs):
        if when == "before the task" and not killed:
            os.kill(pids[min(pids)], signal.SIGKILL)
            killed.append(pids[min(pids)])
        future = submit(*args, **kwargs)
        if when == "while a piece runs" and not watcher.is_alive() and not killed:
            watcher.start()
        return future

    watcher = threading.Thread(target=kill_the_first_running, daemon=True)
    monkeypatch.setattr(client, "submit", counted)
    return killed, watcher


@pytest.mark.slow
@pytest.mark.parametrize("when", ["before the task", "while a piece runs"])
def test_dask_worker_killed_during_the_mesh_sdf_build_gives_the_same_grid(cluster, monkeypatch,
                                                                          when):
    from test_mesh_sdf import box_mesh
    client = scaled(cluster, 3)
    v, t = box_mesh(0.5)
    # 3 pieces of band distances (one per worker), of about half a second each
    kw = dict(resolution=128, workers=3)
    local = MeshSDF(v, t, **kw)
    killed, watcher = kill_a_worker(client, monkeypatch, when)
    remote = MeshSDF(v, t, executor=client, **kw)
    monkeypatch.undo()
    if watcher.ident is not None:
        watcher.join()
    assert killed
    assert np.array_equal(remote._grid, local._grid)
    # the nanny restarted the worker
    client.wait_for_workers(3, timeout=CLUSTER_WAIT)
    assert killed[0] not in client.run(os.getpid).values()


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
