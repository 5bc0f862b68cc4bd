"""Run independent pieces of a render in worker processes, results in order.

The marcher is numpy code driven by a Python loop, so threads share one
core (the interpreter lock); processes use them all. Workers are made by
``fork``: they inherit the task (fields, camera, shading) without copying
or pickling it, and only the small inputs and outputs of each piece cross
the pipe. Where ``fork`` is not offered (Windows) or not safe (macOS, whose
system frameworks do not survive it) the pieces run in the calling process.

Results come back in the order of the inputs whatever the number of
workers, so a caller that adds them up gets the same floating-point sums
as a serial run.
"""

import collections
import multiprocessing
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from . import validation

# Pieces handed out ahead of the one being waited for, per worker.
_AHEAD_PER_WORKER = 8

_task = None


def parallel_available():
    """True when worker processes can be made: ``fork`` exists and is safe."""
    return sys.platform != "darwin" and "fork" in multiprocessing.get_all_start_methods()


def effective_workers(workers):
    """The worker processes ``ordered_map`` will use for ``workers``: 1 without
    them, or inside a worker process of a pool (which may not have children)."""
    workers = validation.positive_int("workers", workers)
    if not parallel_available() or multiprocessing.current_process().daemon:
        return 1
    return workers


def _start_worker(task):
    global _task
    _task = task
    # Ctrl-C reaches the whole process group; the parent alone decides to stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run(piece):
    return _task(piece)


def ordered_map(task, pieces, workers):
    """Yield ``task(piece)`` for each of ``pieces`` (an iterable, read lazily), in order.

    With ``effective_workers(workers) > 1`` the calls run in that many forked
    processes, with at most ``8 * workers`` pieces handed out ahead. Closing
    the generator early (a cancelled render) or an exception in a task drops
    the pieces not started and waits for the ones running (one per worker).
    A worker that dies (killed, out of memory) raises RuntimeError instead of
    leaving the caller waiting. Pieces and results cross a pipe and must be
    picklable; the task is inherited by ``fork``.
    """
    workers = effective_workers(workers)
    if workers == 1:
        for piece in pieces:
            yield task(piece)
        return
    pending = collections.deque()
    pieces = iter(pieces)
    executor = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_start_worker, initargs=(task,))
    try:
        for piece in pieces:
            pending.append(executor.submit(_run, piece))
            if len(pending) >= _AHEAD_PER_WORKER * workers:
                break
        while pending:
            try:
                result = pending.popleft().result()
            except BrokenProcessPool:
                raise RuntimeError(f"a worker process of the {workers} ended abruptly (killed, "
                                   "or out of memory?); try fewer processes") from None
            for piece in pieces:
                pending.append(executor.submit(_run, piece))
                break
            yield result
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
