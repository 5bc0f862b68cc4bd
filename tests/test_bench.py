"""The core benchmark's timing: the median of three runs of a short march."""

import itertools

from gpis_addon import bench


def _clock(readings):
    values = iter(readings)
    return lambda: next(values)


def test_a_short_call_is_timed_three_times_and_its_median_kept():
    calls = itertools.count()
    # Runs of 4, 1 and 3 seconds.
    result, seconds = bench.timed(_clock([0.0, 4.0, 10.0, 11.0, 20.0, 23.0]), lambda: next(calls))
    assert result == 0 and next(calls) == 3
    assert seconds == 3.0


def test_a_long_call_is_timed_once(monkeypatch):
    monkeypatch.setattr(bench, "REPEAT_BELOW", 1.0)
    calls = itertools.count()
    result, seconds = bench.timed(_clock([0.0, 2.5]), lambda: next(calls))
    assert (result, seconds, next(calls)) == (0, 2.5, 1)
