"""Worker processes: results in input order, errors and early stops, fallback."""

import multiprocessing
import os
import signal
import time

import pytest

import gpis_addon.workers as workers
from gpis_addon.workers import effective_workers, ordered_map, parallel_available

needs_workers = pytest.mark.skipif(not parallel_available(), reason="no worker processes here")


def slow_when_even(piece):
    # Even pieces finish last, so results arrive out of order unless they are re-ordered.
    time.sleep(0.05 if piece % 2 == 0 else 0.0)
    return piece, os.getpid()


@needs_workers
def test_results_come_in_input_order_from_several_processes():
    pieces = range(40)
    results = list(ordered_map(slow_when_even, pieces, 3))
    assert [r[0] for r in results] == list(pieces)
    pids = {r[1] for r in results}
    assert os.getpid() not in pids and len(pids) > 1
    assert not multiprocessing.active_children()


@needs_workers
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
    assert not multiprocessing.active_children()


@needs_workers
def test_an_error_in_a_task_stops_the_workers():
    def fails_at_five(piece):
        if piece == 5:
            raise ValueError("piece 5 is bad")
        return piece

    results = ordered_map(fails_at_five, range(20), 2)
    assert [next(results) for _ in range(5)] == list(range(5))
    with pytest.raises(ValueError, match="piece 5 is bad"):
        next(results)
    assert not multiprocessing.active_children()


@needs_workers
def test_a_worker_that_dies_raises_instead_of_hanging():
    def killed_at_three(piece):
        if piece == 3:
            os.kill(os.getpid(), signal.SIGKILL)
        return piece

    with pytest.raises(RuntimeError, match="ended abruptly"):
        list(ordered_map(killed_at_three, range(10), 2))
    assert not multiprocessing.active_children()


def _workers_inside_a_daemon(queue):
    queue.put(effective_workers(4))


@needs_workers
def test_a_daemon_process_works_alone():
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_workers_inside_a_daemon, args=(queue,), daemon=True)
    child.start()
    assert queue.get(timeout=60) == 1
    child.join()
    assert effective_workers(4) == 4


def test_one_worker_runs_in_the_calling_process():
    assert {pid for _, pid in ordered_map(slow_when_even, range(3), 1)} == {os.getpid()}


def test_without_fork_the_work_stays_in_this_process(monkeypatch):
    monkeypatch.setattr(workers.sys, "platform", "darwin")
    assert not parallel_available() and effective_workers(4) == 1
    assert {pid for _, pid in ordered_map(slow_when_even, range(3), 4)} == {os.getpid()}


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", None])
def test_bad_worker_counts_are_refused(bad):
    with pytest.raises(ValueError, match="workers"):
        effective_workers(bad)
