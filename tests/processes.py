"""Worker processes must be gone within seconds of a map ending (polled, never timed),
and stops requested while work runs."""

import multiprocessing
import threading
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


class StopRequest:
    """A stop requested ``after`` seconds into a ``with`` block.

    ``keep_going`` answers a progress callback (False once the stop is
    requested); ``delay`` is how long after the request the block ended.
    """

    def __init__(self, after=1.0):
        self.requested = threading.Event()
        self.requested_at = None
        self.ended_at = None
        self._timer = threading.Timer(after, self._request)

    def _request(self):
        self.requested_at = time.perf_counter()
        self.requested.set()

    def keep_going(self, fraction=None):
        return not self.requested.is_set()

    def __enter__(self):
        self._timer.start()
        return self

    def __exit__(self, *exc):
        self.ended_at = time.perf_counter()
        self._timer.cancel()
        return False

    @property
    def delay(self):
        return self.ended_at - self.requested_at
