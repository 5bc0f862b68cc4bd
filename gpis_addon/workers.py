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

from . import validation

# Pieces handed out ahead of the one being waited for, per worker.
_AHEAD_PER_WORKER = 8

_task = None


def parallel_available():
    """True when worker processes can be made: ``fork`` exists and is safe."""
    return sys.platform != "darwin" and "fork" in multiprocessing.get_all_start_methods()


def effective_workers(workers):
    """The worker processes ``ordered_map`` will use for ``workers`` (1 without them)."""
    workers = validation.positive_int("workers", workers)
    return workers if parallel_available() else 1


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
    processes, with at most ``8 * workers`` pieces handed out ahead; closing
    the generator early (a cancelled render) or an exception in a task stops
    the workers at once. Pieces and results cross a pipe and must be
    picklable; the task is inherited by ``fork``.
    """
    workers = effective_workers(workers)
    if workers == 1:
        for piece in pieces:
            yield task(piece)
        return
    pending = collections.deque()
    pieces = iter(pieces)
    pool = multiprocessing.get_context("fork").Pool(workers, initializer=_start_worker,
                                                    initargs=(task,))
    try:
        for piece in pieces:
            pending.append(pool.apply_async(_run, (piece,)))
            if len(pending) >= _AHEAD_PER_WORKER * workers:
                break
        while pending:
            result = pending.popleft().get()
            for piece in pieces:
                pending.append(pool.apply_async(_run, (piece,)))
                break
            yield result
    finally:
        pool.terminate()
        pool.join()
