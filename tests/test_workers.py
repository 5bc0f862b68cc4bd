"""Worker processes: results in input order, errors and early stops, fallback."""

import functools
import multiprocessing
import os
import pathlib
import subprocess
import sys
import threading
import time

import pytest

import gpis_addon.workers as workers
from gpis_addon.workers import START_METHODS, effective_workers, ordered_map
from tests.processes import assert_no_worker_left

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
AVAILABLE = [m for m in START_METHODS if m in multiprocessing.get_all_start_methods()]


def slow_when_even(piece):
    # Even pieces finish last, so results arrive out of order unless they are re-ordered.
    time.sleep(0.05 if piece % 2 == 0 else 0.0)
    return piece, os.getpid()


@pytest.mark.parametrize("start_method", AVAILABLE)
def test_results_come_in_input_order_from_several_processes(start_method):
    pieces = range(40)
    results = list(ordered_map(slow_when_even, pieces, 3, start_method))
    assert [r[0] for r in results] == list(pieces)
    pids = {r[1] for r in results}
    assert os.getpid() not in pids and len(pids) > 1
    assert_no_worker_left()


def test_pieces_are_read_lazily_a_window_ahead():
    read = []

    def pieces():
        for k in range(100):
            read.append(k)
            yield k

    results = ordered_map(abs, pieces(), 2)
    assert next(results) == 0
    assert len(read) <= 2 * workers._AHEAD_PER_WORKER + 1
    results.close()
    assert len(read) < 100
    assert_no_worker_left()


def fails_at_five(piece):
    if piece == 5:
        raise ValueError("piece 5 is bad")
    return piece


def exits_at_three(piece):
    if piece == 3:
        os._exit(1)
    return piece


@pytest.mark.parametrize("start_method", AVAILABLE)
def test_an_error_in_a_task_stops_the_workers(start_method):
    results = ordered_map(fails_at_five, range(20), 2, start_method)
    assert [next(results) for _ in range(5)] == list(range(5))
    with pytest.raises(ValueError, match="piece 5 is bad"):
        next(results)
    assert_no_worker_left()


@pytest.mark.parametrize("start_method", AVAILABLE)
def test_a_worker_that_dies_raises_instead_of_hanging(start_method):
    with pytest.raises(RuntimeError, match="ended abruptly"):
        list(ordered_map(exits_at_three, range(10), 2, start_method))
    assert_no_worker_left()


class ExitsWhenLoaded:
    """Unpickling it ends the process, as a worker that cannot start."""

    def __reduce__(self):
        return os._exit, (3,)

    def __call__(self, piece):
        return piece


def test_a_worker_that_cannot_start_raises_instead_of_hanging():
    # A task far larger than a pipe's buffer, which a dead worker never reads.
    task = functools.partial(ExitsWhenLoaded(), b"x" * (8 << 20))
    with pytest.raises(RuntimeError, match="could not start"):
        list(ordered_map(task, range(4), 2, "spawn"))
    assert_no_worker_left()


UNGUARDED_SCRIPT = """
import sys
sys.path.insert(0, {root!r})
from gpis_addon.workers import ordered_map
print(sum(ordered_map(abs, range(-10, 0), 2, "spawn")))
"""


def test_spawned_workers_do_not_run_the_callers_script(tmp_path):
    """A script without a main guard (as Blender's ``--python`` scripts) is not
    run again by the workers it starts."""
    script = tmp_path / "script.py"
    script.write_text(UNGUARDED_SCRIPT.format(root=str(REPO_ROOT)))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["55"]


def _workers_inside_a_daemon(queue):
    queue.put(effective_workers(4))


def test_a_daemon_process_works_alone():
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=_workers_inside_a_daemon, args=(queue,), daemon=True)
    child.start()
    assert queue.get(timeout=60) == 1
    child.join()
    assert effective_workers(4) == 4


def test_one_worker_runs_in_the_calling_process():
    assert {pid for _, pid in ordered_map(slow_when_even, range(3), 1)} == {os.getpid()}


def test_linux_forks_and_other_systems_spawn(monkeypatch):
    for platform, method in (("linux", "fork"), ("darwin", "spawn"), ("win32", "spawn")):
        monkeypatch.setattr(workers.sys, "platform", platform)
        assert workers.default_start_method() == method


def test_unknown_start_methods_are_refused():
    with pytest.raises(ValueError, match="start_method"):
        next(ordered_map(abs, range(3), 2, "forkserver"))


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", None])
def test_bad_worker_counts_are_refused(bad):
    with pytest.raises(ValueError, match="workers"):
        effective_workers(bad)


def sleeps_after_the_first(piece):
    if piece > 0:
        time.sleep(120)
    return piece


@pytest.mark.parametrize("start_method", AVAILABLE)
def test_a_stopped_map_terminates_running_workers(start_method):
    """Closing the map while every worker runs a two-minute piece ends them
    at once instead of waiting for the pieces."""
    results = ordered_map(sleeps_after_the_first, range(10), 2, start_method)
    assert next(results) == 0
    time.sleep(0.5)  # both workers are inside a long piece
    started = time.perf_counter()
    results.close()
    elapsed = time.perf_counter() - started
    print(f"stop took {elapsed:.2f} s")
    assert elapsed < 10.0
    assert_no_worker_left()


RENDERING_PARENT = """
import os, sys
sys.path.insert(0, {root!r})
import gpis_addon.workers as workers
if {no_prctl}:
    workers._parent_death_signal = lambda: False
from gpis_addon.field import GPIS
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render.camera import Camera
from gpis_addon.render.passes import render_passes
import numpy as np

m = np.eye(4)
m[2, 3] = 5.0
camera = Camera(matrix_world=m, resolution_x=160, resolution_y=120, lens=50.0,
                sensor_width=36.0, clip_start=0.1, clip_end=100.0)
field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.02))

def progress(fraction):
    print("rendering", flush=True)
    return True

workers.default_start_method = lambda: {start_method!r}
render_passes([field], camera, samples=10000, workers=2, progress=progress,
              max_rays_per_batch=8192)
"""


def _children(pid):
    found = set()
    for task in pathlib.Path(f"/proc/{pid}/task").iterdir():
        found.update(int(c) for c in (task / "children").read_text().split())
    return found


def _alive(pid):
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("start_method, no_prctl", [("fork", False), ("spawn", False),
                                                     ("fork", True)])
def test_workers_end_when_their_parent_is_killed(tmp_path, start_method, no_prctl):
    """SIGKILL a process in the middle of a render with 2 workers: 10 s later
    no worker is alive (by the parent-death signal, or by the watch thread
    when ``prctl`` is not available)."""
    script = tmp_path / "parent.py"
    script.write_text(RENDERING_PARENT.format(root=str(REPO_ROOT), start_method=start_method,
                                              no_prctl=no_prctl))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout.readline().strip() == "rendering"
        children = _children(parent.pid)
        # The resource tracker of spawn is a child too; the workers are the rest.
        assert len(children) >= 2
        assert all(_alive(pid) for pid in children)
        parent.kill()
        parent.wait(timeout=30)
        killed = time.perf_counter()
        while any(_alive(pid) for pid in children) and time.perf_counter() - killed < 10.0:
            time.sleep(0.1)
        print(f"workers gone {time.perf_counter() - killed:.2f} s after the parent")
        assert not any(_alive(pid) for pid in children)
    finally:
        parent.kill()
        parent.wait()


def test_a_reporting_call_returns_its_value_and_reports_while_it_runs():
    fractions = []

    def slow():
        time.sleep(0.6)
        return 42

    assert workers.reporting_call(slow, fractions.append, 0.5) == 42
    assert len(fractions) >= 2 and set(fractions) == {0.5}
    assert workers.reporting_call(lambda: 7, None, 0.5) == 7


def test_a_reporting_call_raises_what_its_function_raises():
    def broken():
        raise ValueError("bad grid")

    with pytest.raises(ValueError, match="bad grid"):
        workers.reporting_call(broken, lambda fraction: True, 0.1)


def large_result_after_a_moment(piece):
    time.sleep(0.2)
    return bytes(150_000_000)


def test_a_stop_while_a_worker_sends_its_result_leaves_no_pool_thread_behind():
    """Stopped while large results are on their way, the terminated workers leave
    part of a message in the result pipe; the pool's manager thread must still
    end, or the interpreter's exit (Blender's quit) waits for it forever."""
    import concurrent.futures.process as futures_process

    def manager_threads():
        return [t for t in threading.enumerate()
                if isinstance(t, futures_process._ExecutorManagerThread) and t.is_alive()]

    for delay in (0.22, 0.26, 0.30, 0.34, 0.38):
        started = time.perf_counter()
        with pytest.raises(workers.Stopped):
            for _ in ordered_map(large_result_after_a_moment, range(4), 2,
                                 should_stop=lambda: time.perf_counter() - started > delay):
                pass
        assert manager_threads() == [], f"a pool thread is left after a stop at {delay} s"
        assert_no_worker_left()


class _FlakyFuture:
    """A Dask future whose first waits fail as distributed's do when the worker
    computing it dies (dask/distributed#8514), then gives its value."""

    def __init__(self, value, failures):
        self.value, self.failures = value, failures

    def result(self, timeout=None):
        if self.failures:
            self.failures -= 1
            raise UnboundLocalError("cannot access local variable 'result' where it is not associated with a value")
        return self.value

    def done(self):
        return not self.failures


class _FlakyClient:
    """The part of a ``distributed.Client`` that ``_dask_map`` uses; every piece's
    future fails its first two waits."""

    class scheduler:
        address = "tcp://fake"

    def __init__(self):
        self.cancelled = []

    def submit(self, fn, *args, pure=True):
        args = [a.value if isinstance(a, _FlakyFuture) else a for a in args]
        return _FlakyFuture(fn(*args), 0 if fn is workers._identity else 2)

    def nthreads(self):
        return {"worker": 2}

    def cancel(self, futures):
        self.cancelled.extend(futures)


def test_a_dask_wait_that_fails_as_its_worker_dies_is_waited_for_again():
    client = _FlakyClient()
    assert list(workers._dask_map(abs, [-3, 1, -2, 5], client)) == [3, 1, 2, 5]
