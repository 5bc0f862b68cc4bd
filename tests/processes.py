"""Worker processes must be gone within seconds of a map ending (polled, never timed)."""

import multiprocessing
import time

GRACE_SECONDS = 5.0


def assert_no_worker_left(grace=GRACE_SECONDS):
    """No child process is left ``grace`` seconds after the call, at the latest.

    A terminated worker can still be in the act of exiting when the pool
    hands back control; the check waits for it instead of racing it.
    """
    deadline = time.monotonic() + grace
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not multiprocessing.active_children()
