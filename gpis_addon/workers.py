"""Run independent pieces of a render in worker processes, results in order.

The marcher is numpy code driven by a Python loop, so threads share one
core (the interpreter lock); processes use them all. On Linux, workers are
made by ``fork``: they inherit the task (fields, camera, shading) without
pickling it. Elsewhere (macOS, whose system frameworks do not survive
``fork``, and Windows, which has no ``fork``) they are fresh interpreters
(``spawn``) that load the task from a file it is pickled into once. Inside Blender this core is
a subpackage of the extension (``bl_ext.<repository>.<id>.gpis_addon``),
whose top package only Blender can import; a spawned worker therefore
registers empty stand-ins for the packages above ``gpis_addon`` (with the
parent's search paths) before it reads the task, so the core's modules keep
their names and nothing of Blender is imported.

Results come back in the order of the inputs whatever the number of
workers, so a caller that adds them up gets the same floating-point sums
as a serial run.

Workers never outlive their parent. On Linux each worker asks the kernel
for ``SIGKILL`` when the thread that started it ends
(``prctl(PR_SET_PDEATHSIG)``), then checks that its parent is still the one
that started it (the parent may have died before the request). Elsewhere,
and on Linux if ``prctl`` is unavailable, a daemon thread in the worker waits
on the parent's process sentinel (``multiprocessing.parent_process()``,
a pipe end that becomes readable when the parent ends) and polls
``getppid``, and ends the worker within half a second of the parent. A
stopped or failed map terminates the workers still running a piece instead
of waiting for them.

Any ``concurrent.futures.Executor`` can run the pieces instead
(``ordered_map(executor=...)``). A Dask ``distributed`` client (a
``distributed.Client`` or its ``get_executor()``) is driven directly: the
task (fields with their SDF grids, camera, shading) goes to every worker
once (one Dask task the workers fetch from one another), and each piece
carries only its own rays; the workers need the core (this package, numpy
and scipy), never Blender. ``distributed`` is imported only by
``connect_scheduler``: a client is recognised only when its module is loaded.
"""

import collections
import concurrent.futures
import contextlib
import ctypes
import gc
import importlib.util
import json
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import sys
import tempfile
import threading
import time
import types
import warnings
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool

from . import validation

# Pieces handed out ahead of the one being waited for, per worker.
_AHEAD_PER_WORKER = 8
# Seconds between two looks at the parent by a worker's watch thread.
_PARENT_POLL = 0.5
# Seconds a stopped map gives terminated workers to end before killing them.
_TERMINATE_GRACE = 2.0
_PR_SET_PDEATHSIG = 1
# Seconds between two calls of should_stop while waiting for a worker.
_STOP_POLL = 0.25
START_METHODS = ("fork", "spawn")

# Seconds a Dask render may go without any worker before it fails.
DASK_NO_WORKER_SECONDS = 60.0
# Seconds between checks of the Dask cluster while a piece is awaited.
_DASK_POLL_SECONDS = 0.25
# Dask settings (``dask.config.set``) for a cluster started from Python on this
# machine, e.g. a ``LocalCluster``: its workers get the environment of this
# process, as the built-in worker processes do (None drops a variable the
# nanny would set). The nanny's ``MALLOC_TRIM_THRESHOLD_=65536`` fixes a malloc
# threshold, which turns off glibc's dynamic mmap threshold: every numpy
# temporary above 128 KiB then becomes a fresh mmap (zeroed pages, one fault
# each), and the marcher ran about 1.3x slower. Its one-thread BLAS settings
# change the bits of the dense factorizations of the uniform marcher (OpenBLAS
# splits them by thread), so the passes would differ from this machine's.
DASK_WORKER_CONFIG = {f"distributed.nanny.pre-spawn-environ.{name}": None
                      for name in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS",
                                   "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}

_task = None


class Stopped(Exception):
    """A computation stopped because its ``progress(fraction)`` returned False."""


def report(progress, fraction):
    """Call ``progress(fraction)`` (when not None); raise Stopped if it returns False."""
    if progress is not None and progress(float(fraction)) is False:
        raise Stopped(f"stopped at {100 * fraction:.0f}%")


def reporting_call(function, progress, fraction):
    """``function()``, with ``report(progress, fraction)`` every ``0.25`` s while it runs.

    For one long call into compiled code that releases the GIL (a distance
    transform): it runs in a thread, so that a stop need not wait for it.
    On a stop the call is left to finish in its thread and its result is
    dropped. Without ``progress`` it is simply called.
    """
    if progress is None:
        return function()
    outcome = {}

    def run():
        try:
            outcome["value"] = function()
        except BaseException as exc:  # handed to the caller
            outcome["error"] = exc

    thread = threading.Thread(target=run, name="gpis-reporting-call", daemon=True)
    thread.start()
    while thread.is_alive():
        report(progress, fraction)
        thread.join(_STOP_POLL)
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]

# Run by a spawned worker before anything of the core is unpickled.
_SPAWN_BOOTSTRAP = """
import importlib, pickle, sys, types
for name, path in stubs:
    if name not in sys.modules:
        package = types.ModuleType(name)
        package.__path__ = list(path)
        sys.modules[name] = package
with open(task_path, "rb") as task_file:
    task = pickle.load(task_file)
importlib.import_module(module)._start_worker(task, parent)
"""


def default_start_method():
    """``fork`` on Linux, ``spawn`` elsewhere."""
    return "fork" if sys.platform.startswith("linux") else "spawn"


def effective_workers(workers):
    """The worker processes ``ordered_map`` will use for ``workers``: 1 inside
    a worker process of a pool (which may not have children)."""
    workers = validation.positive_int("workers", workers)
    return 1 if multiprocessing.current_process().daemon else workers


def _start_worker(task, parent):
    global _task
    _die_with_parent(parent)
    _task = task
    # Ctrl-C reaches the whole process group; the parent alone decides to stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _die_with_parent(parent):
    """End this worker when process ``parent`` ends (module docstring)."""
    if sys.platform.startswith("linux") and _parent_death_signal():
        if os.getppid() != parent:
            os._exit(1)
        return
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True,
                     name="gpis-parent-watch").start()


def _parent_death_signal():
    """Ask Linux to SIGKILL this process when its parent thread ends; True if done."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent):
    process = multiprocessing.parent_process()
    sentinel = process.sentinel if process is not None else None
    while os.getppid() == parent:
        if sentinel is not None:
            if multiprocessing.connection.wait([sentinel], timeout=_PARENT_POLL):
                break
        else:
            threading.Event().wait(_PARENT_POLL)
    os._exit(1)


def _run(piece):
    return _task(piece)


def _spawn_bootstrap(task_path):
    """``exec`` arguments that make a spawned worker load its task from ``task_path``.

    The task travels in a file rather than with the process: the start of a
    process blocks until its pipe is read, for ever if the new interpreter
    dies first, and a task holds whole SDF grids.
    """
    package = __name__.rpartition(".")[0]
    above = package.split(".")[:-1]
    names = [".".join(above[:k]) for k in range(1, len(above) + 1)]
    stubs = [(name, list(getattr(sys.modules[name], "__path__", []))) for name in names]
    return _SPAWN_BOOTSTRAP, {"stubs": stubs, "module": __name__, "task_path": task_path,
                              "parent": os.getpid()}


@contextlib.contextmanager
def _task_file(task):
    """The path of a temporary file holding ``task`` pickled, removed on exit."""
    with tempfile.TemporaryDirectory(prefix="gpis-task-") as folder:
        path = os.path.join(folder, "task.pickle")
        with open(path, "wb") as task_file:
            pickle.dump(task, task_file, protocol=pickle.HIGHEST_PROTOCOL)
        yield path


@contextlib.contextmanager
def _main_without_file():
    """A main module without a file while workers are spawned, so that they do
    not run the caller's script again (a ``--python`` script in Blender
    imports ``bpy``, which they cannot)."""
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        sys.modules["__main__"] = main


# Run on each Dask worker when the core is a subpackage (inside Blender): the
# packages above it become stand-ins over the folder of the worker's own
# ``gpis_addon``, so that the core's modules keep their names there. It runs
# in a worker plugin, so that a worker the nanny starts again gets it too.
_DASK_STUBS = """
import importlib.util, os, sys, types
spec = importlib.util.find_spec("gpis_addon")
if spec is None:
    raise ImportError("a Dask worker needs the GPIS core: the gpis_addon package on its path")
folder = os.path.dirname(os.path.dirname(spec.origin))
for name in names:
    if name not in sys.modules:
        package = types.ModuleType(name)
        package.__path__ = [folder]
        sys.modules[name] = package
"""


class SchedulerError(Exception):
    """No Dask client could be had: ``distributed`` is missing or the scheduler
    did not answer."""


def dask_installed():
    """True when the ``distributed`` package can be found (it is not imported)."""
    try:
        return importlib.util.find_spec("distributed") is not None
    except (ImportError, ValueError):
        return False


def connect_scheduler(address, timeout):
    """A ``distributed.Client`` of the Dask scheduler at ``address``
    (``tcp://host:port``, or the path of a scheduler file), within ``timeout``
    seconds; SchedulerError naming the address otherwise."""
    try:
        import distributed
    except ImportError:
        raise SchedulerError("a Dask scheduler needs the distributed package "
                             "(pip install distributed)") from None
    where = address
    if os.path.isfile(address):
        try:
            with open(address, encoding="utf-8") as scheduler_file:
                address = json.load(scheduler_file)["address"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SchedulerError(f"{where} is not a Dask scheduler file (the JSON file "
                                 f"'dask scheduler --scheduler-file' writes): {exc!r}") from None
        where = f"{address} (from {where})"
    try:
        return distributed.Client(address, timeout=timeout)
    except Exception as exc:  # an unreachable host, a malformed address
        message = f"cannot reach the Dask scheduler {where}: {exc}"
    # The half-made Client lives on in reference cycles through the exception's
    # frames. Collected at some later moment, its __del__ closes it, and when that
    # moment falls inside the start of another Client, both wait on distributed's
    # loop lock for ever. It is collected here, where no Client is starting.
    gc.collect()
    raise SchedulerError(message)


def _stubs_plugin(names):
    """A Dask worker plugin running ``_DASK_STUBS`` for the packages ``names`` on
    every worker, present and future. Its class is made here, so that it is
    pickled by value: the workers cannot import this module under its name
    before the stand-ins exist."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class PackageStubs(WorkerPlugin):
        idempotent = True

        def __init__(self, source, names):
            self.source, self.names = source, names

        def setup(self, worker):
            exec(self.source, {"names": self.names})

    return PackageStubs(_DASK_STUBS, names)


def _identity(value):
    return value


def _call(task, piece):
    return task(piece)


def dask_client(executor):
    """The ``distributed.Client`` behind ``executor`` (a Client or its
    ``get_executor()``), None for any other executor."""
    distributed = sys.modules.get("distributed")
    if distributed is None:
        return None
    if isinstance(executor, distributed.Client):
        return executor
    cf = sys.modules.get("distributed.cfexecutor")
    if cf is not None and isinstance(executor, cf.ClientExecutor):
        return executor._client
    return None


def executor_slots(executor):
    """Pieces ``executor`` runs at once: a Dask cluster's worker threads, a pool's
    ``_max_workers``, else 1."""
    client = dask_client(executor)
    if client is not None:
        return max(1, sum(client.nthreads().values()))
    return max(1, int(getattr(executor, "_max_workers", 1) or 1))


def _dask_map(task, pieces, client, should_stop=None):
    """``ordered_map`` on a Dask cluster: the task goes once to each worker; a
    worker lost mid-piece has its pieces rerun elsewhere (Dask's
    retries) and a piece whose workers keep dying raises RuntimeError, as does
    a cluster left without workers for ``DASK_NO_WORKER_SECONDS``."""
    package = __name__.rpartition(".")[0]
    above = package.split(".")[:-1]
    if above:
        names = [".".join(above[:k]) for k in range(1, len(above) + 1)]
        client.register_plugin(_stubs_plugin(names), name=f"gpis-stubs-{package}")
    no_workers = RuntimeError(
        f"the Dask cluster at {client.scheduler.address} has had no worker for "
        f"{DASK_NO_WORKER_SECONDS:.0f} s; start workers (dask worker {client.scheduler.address})")
    # The task is a computed key, not scattered data: the workers fetch it from one
    # another when their first piece needs it, and when every worker holding it
    # is lost it is computed again from the scheduler's copy. (A broadcast scatter
    # waits for ever on a worker that dies while it replicates.)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sending large graph")
        task_future = client.submit(_identity, task, pure=False)
    pending = collections.deque()
    pieces = iter(pieces)
    ahead = _AHEAD_PER_WORKER * executor_slots(client)

    def submit(piece):
        pending.append(client.submit(_call, task_future, piece, pure=False))

    try:
        for piece in pieces:
            submit(piece)
            if len(pending) >= ahead:
                break
        without_workers = None
        while pending:
            try:
                result = pending[0].result(timeout=_DASK_POLL_SECONDS)
            except (FutureTimeout, TimeoutError, UnboundLocalError):
                # distributed's ``result(timeout=...)`` can also fail with an
                # UnboundLocalError of its own when the worker computing the
                # piece dies as it waits (dask/distributed#8514); the piece is
                # then still pending, and is waited for again as after a timeout.
                _check_stop(should_stop)
                if client.nthreads():
                    without_workers = None
                elif without_workers is None:
                    without_workers = time.monotonic()
                elif time.monotonic() - without_workers > DASK_NO_WORKER_SECONDS:
                    raise no_workers from None
                continue
            except Exception as exc:
                if type(exc).__name__ == "KilledWorker":
                    raise RuntimeError(
                        f"Dask workers kept dying while running a piece of the render ({exc}); "
                        "they may be short of memory") from None
                raise
            pending.popleft()
            for piece in pieces:
                submit(piece)
                break
            yield result
    finally:
        if pending:
            client.cancel(list(pending))
        client.cancel([task_future])


def _executor_map(task, pieces, executor, should_stop=None):
    """``ordered_map`` on any ``concurrent.futures.Executor``: ``task`` goes with
    every piece (pickled each time by a process pool)."""
    pending = collections.deque()
    pieces = iter(pieces)
    ahead = _AHEAD_PER_WORKER * executor_slots(executor)
    try:
        for piece in pieces:
            pending.append(executor.submit(task, piece))
            if len(pending) >= ahead:
                break
        while pending:
            try:
                result = _result(pending[0], should_stop)
            except BrokenProcessPool:
                raise RuntimeError("a worker process of the executor ended abruptly (killed, "
                                   "out of memory?)") from None
            pending.popleft()
            for piece in pieces:
                pending.append(executor.submit(task, piece))
                break
            yield result
    finally:
        for future in pending:
            future.cancel()


def ordered_map(task, pieces, workers, start_method=None, should_stop=None,
                executor=None):
    """Yield ``task(piece)`` for each of ``pieces`` (an iterable, read lazily), in order.

    With ``effective_workers(workers) > 1`` the calls run in that many
    worker processes (``start_method`` ``"fork"`` or ``"spawn"``, default
    ``default_start_method()``), with at most ``8 * workers`` pieces handed
    out ahead. Closing the generator early (a cancelled render) or an
    exception in a task drops the pieces not started and terminates the
    workers still running one (``SIGTERM``, then ``SIGKILL`` after two
    seconds), so a stop never waits for a long piece. A worker that dies (killed, out of memory) or
    cannot start raises RuntimeError instead of leaving the caller waiting.
    Pieces and results cross a pipe and must be picklable; so must the task
    with ``spawn`` (and not be defined in the caller's main script).
    ``should_stop()`` (no argument, True to stop) is called before each piece
    and, while waiting for a worker, every ``0.25`` s; when it returns True the
    map raises ``Stopped`` (and terminates its workers).

    With an ``executor`` (any ``concurrent.futures.Executor``, or a Dask
    client) the pieces run there instead, ``8`` per slot ahead
    (``executor_slots``), and ``workers`` is not used; closing the generator
    or a stop cancels the pieces not finished. A Dask client gets the task once per
    worker (see the module docstring).
    """
    if should_stop is not None and not callable(should_stop):
        raise validation.ArgumentError("should_stop must be a callable or None")
    if executor is not None:
        client = dask_client(executor)
        if client is not None:
            yield from _dask_map(task, pieces, client, should_stop)
        else:
            yield from _executor_map(task, pieces, executor, should_stop)
        return
    workers = effective_workers(workers)
    if hasattr(pieces, "__len__"):  # no more processes than pieces
        workers = max(1, min(workers, len(pieces)))
    if start_method is None:
        start_method = default_start_method()
    if start_method not in START_METHODS:
        raise validation.ArgumentError(f"start_method must be one of {START_METHODS}, got {start_method!r}")
    if workers == 1:
        for piece in pieces:
            _check_stop(should_stop)
            yield task(piece)
        return
    pending = collections.deque()
    pieces = iter(pieces)
    with contextlib.ExitStack() as stack:
        if start_method == "fork":
            initializer, initargs = _start_worker, (task, os.getpid())
            starts = contextlib.nullcontext()
        else:
            initializer, initargs = exec, _spawn_bootstrap(stack.enter_context(_task_file(task)))
            starts = _main_without_file()
        executor = ProcessPoolExecutor(workers,
                                       mp_context=multiprocessing.get_context(start_method),
                                       initializer=initializer, initargs=initargs)
        finished = False
        stack.callback(lambda: _shut_down(executor, finished))
        with starts:  # the first submissions start every worker
            for piece in pieces:
                pending.append(executor.submit(_run, piece))
                if len(pending) >= _AHEAD_PER_WORKER * workers:
                    break
        while pending:
            try:
                result = _result(pending.popleft(), should_stop)
            except BrokenProcessPool:
                raise RuntimeError(f"a worker process of the {workers} ended abruptly or could "
                                   "not start (killed, out of memory?); try fewer processes"
                                   ) from None
            for piece in pieces:
                pending.append(executor.submit(_run, piece))
                break
            yield result
        finished = True


def _check_stop(should_stop):
    if should_stop is not None and should_stop():
        raise Stopped("stopped on request")


def _result(future, should_stop):
    """The result of ``future``, checking ``should_stop`` while waiting."""
    while True:
        _check_stop(should_stop)
        try:
            return future.result(timeout=None if should_stop is None else _STOP_POLL)
        except concurrent.futures.TimeoutError:
            continue


def _shut_down(executor, finished):
    """Shut ``executor`` down: a finished map waits for its idle workers; a
    stopped one drops its queued pieces and terminates the running ones."""
    if finished:
        executor.shutdown(wait=True)
        return
    processes = set((executor._processes or {}).values())
    manager = getattr(executor, "_executor_manager_thread", None)
    results = getattr(executor, "_result_queue", None)
    executor.shutdown(wait=False, cancel_futures=True)
    # A worker the pool started while it was being shut down is ended too.
    processes |= set((executor._processes or {}).values())
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(_TERMINATE_GRACE)
        if process.is_alive():
            process.kill()
            process.join()
    # A worker terminated while it sent a result leaves part of a message in the
    # result pipe: the pool's manager thread then waits for the rest forever,
    # and so does the interpreter's exit (Blender's quit), which joins it. With
    # every worker gone, closing this process's copy of the pipe's writing end
    # gives that read an end of file.
    if results is not None:
        results._writer.close()
    if manager is not None:
        manager.join(_TERMINATE_GRACE)
    executor.shutdown(wait=True)
