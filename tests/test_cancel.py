"""Stopping on request: the time from the request to the stop, measured and
bounded, for the render loop, in process and with worker processes, and for
the realization sampler's preparation and draws, and for the mesh SDF build
after its scatter (far distances, signs, Lipschitz constant); the scatter's
own is in tests/test_mesh_sdf.py."""

import threading
import time

import numpy as np
import pytest

from gpis_addon.field import GPIS
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render.camera import Camera
from gpis_addon.render.passes import render_passes
from tests.processes import assert_no_worker_left

STOP_BOUND = 10.0


def camera(width, height):
    m = np.eye(4)
    m[2, 3] = 5.0
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0)


class StopLater:
    """``should_stop`` that turns True ``delay`` seconds after it is first asked."""

    def __init__(self, delay):
        self.delay = delay
        self.requested_at = None
        self._timer = None

    def __call__(self):
        if self._timer is None:
            self._timer = threading.Timer(self.delay, self._request)
            self._timer.start()
        return self.requested_at is not None

    def _request(self):
        self.requested_at = time.perf_counter()

    def seconds_since_request(self):
        return time.perf_counter() - self.requested_at


@pytest.mark.parametrize("workers", [1, 2])
def test_render_stops_within_a_tile_of_the_request(workers):
    """A render of many one-batch samples stops between tiles, not only after a
    whole batch of 65536 rays: the request comes 1 s in, the render returns
    its finished samples soon after."""
    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.05))
    stop = StopLater(1.0)
    result = render_passes([field], camera(256, 256), samples=64, workers=workers,
                           should_stop=stop)
    elapsed = stop.seconds_since_request()
    print(f"render with {workers} worker(s) stopped {elapsed:.2f} s after the request")
    assert result.cancelled and result.samples_done < 64
    assert elapsed < STOP_BOUND
    assert_no_worker_left()


def test_a_stop_before_any_tile_returns_an_empty_cancelled_render():
    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.3))
    result = render_passes([field], camera(32, 24), samples=2, should_stop=lambda: True)
    assert result.cancelled and result.samples_done == 0
    assert np.all(result.passes["Alpha"] == 0)


def test_should_stop_must_be_callable():
    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.3))
    with pytest.raises(ValueError, match="^should_stop"):
        render_passes([field], camera(8, 8), should_stop=True)


def test_render_stops_inside_a_long_tile():
    """One tile of 8190 rays with a very short lengthscale, each value
    conditioned on all its ray's points (``n_max=0``), takes over 20 s to
    march on this machine (1.2 s with the default window at l = 0.01: too
    short to be stopped inside); a stop requested 1 s in ends it inside the
    march."""
    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.2, 0.001))
    stop = StopLater(1.0)
    started = time.perf_counter()
    result = render_passes([field], camera(90, 91), samples=1, should_stop=stop, n_max=0)
    elapsed = stop.seconds_since_request()
    print(f"tile march stopped {elapsed:.2f} s after the request "
          f"({time.perf_counter() - started:.2f} s in)")
    assert result.cancelled and result.samples_done == 0
    assert elapsed < STOP_BOUND


def test_uniform_render_stops_inside_its_march():
    """The uniform method with N = 1000 draws each batch of rays in one joint
    factorization; a 24 x 24 image is one piece, marched in this process, which ran to the end (10 s here) before
    the marcher asked ``should_stop`` (it was asked only between tiles). A
    stop requested 1 s in now ends it within a segment's draw."""
    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.3))
    stop = StopLater(1.0)
    started = time.perf_counter()
    result = render_passes([field], camera(24, 24), samples=1, should_stop=stop, method="uniform",
                           n_steps=1000)
    elapsed = stop.seconds_since_request()
    print(f"uniform march stopped {elapsed:.2f} s after the request "
          f"({time.perf_counter() - started:.2f} s in)")
    assert result.cancelled and result.samples_done == 0
    assert elapsed < STOP_BOUND


class SlowSphere(SphereSDF):
    """A sphere's mean that takes 0.5 s per call, as a large mesh grid would."""

    def value(self, x):
        time.sleep(0.5)
        return super().value(x)


def test_realization_prepare_stops_between_slabs():
    from gpis_addon.realization.grid import RealizationSampler
    from gpis_addon.workers import Stopped

    field = GPIS(SlowSphere((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.1))
    sampler = RealizationSampler(field, resolution=96)
    stop = StopLater(1.0)
    with pytest.raises(Stopped):
        sampler.prepare(should_stop=stop)
    elapsed = stop.seconds_since_request()
    print(f"realization prepare stopped {elapsed:.2f} s after the request")
    assert elapsed < STOP_BOUND
    with pytest.raises(ValueError, match="^should_stop"):
        sampler.prepare(should_stop=1)


def test_realization_prepare_reports_its_progress_and_stops_on_false():
    """``prepare(progress=...)``: fractions rise through [0, 1] over the mean's
    slabs and the covariance's; ``False`` stops it at that call, and a later
    ``prepare`` still completes."""
    from gpis_addon.realization.grid import RealizationSampler
    from gpis_addon.workers import Stopped

    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.1))
    sampler = RealizationSampler(field, resolution=64)
    fractions = []
    sampler.prepare(progress=lambda fraction: fractions.append(fraction))
    assert len(fractions) >= 4 and fractions == sorted(fractions)
    assert 0.0 <= fractions[0] and fractions[-1] <= 1.0

    stopped = RealizationSampler(field, resolution=64)
    calls = []

    def stop_at_the_third_call(fraction):
        calls.append(fraction)
        return len(calls) < 3

    with pytest.raises(Stopped):
        stopped.prepare(progress=stop_at_the_third_call)
    assert len(calls) == 3
    stopped.prepare()
    assert np.array_equal(stopped.draw(np.random.default_rng(1)).values,
                          sampler.draw(np.random.default_rng(1)).values)
    with pytest.raises(ValueError, match="^progress"):
        RealizationSampler(field, resolution=8).prepare(progress=2)


def test_realization_draw_stops_between_fft_slabs():
    """A draw on a 270^3 torus (about 20 M nodes, over a second) stops
    between the slabs of its transforms, not after the whole draw."""
    from gpis_addon.realization.grid import RealizationSampler
    from gpis_addon.workers import Stopped

    field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), SquaredExponential(0.05, 0.3))
    sampler = RealizationSampler(field, resolution=128)
    sampler.prepare()
    calls = []
    stop = StopLater(0.2)
    with pytest.raises(Stopped):
        sampler.draw(np.random.default_rng(0), should_stop=stop,
                     progress=lambda fraction: calls.append(fraction))
    elapsed = stop.seconds_since_request()
    print(f"realization draw on a {sampler.torus_shape} torus stopped {elapsed:.2f} s after the "
          f"request, at {100 * calls[-1]:.0f}% of the draw")
    assert elapsed < STOP_BOUND


class StopAfterFraction:
    """``progress(fraction)`` of a build that requests a stop ``delay`` seconds
    after the first fraction at or above ``start``, and answers False from then."""

    def __init__(self, start, delay):
        self.start, self.delay = start, delay
        self.requested_at = None
        self.fractions = []
        self._timer = None

    def __call__(self, fraction):
        self.fractions.append(fraction)
        if self._timer is None and fraction >= self.start:
            self._timer = threading.Timer(self.delay, self._request)
            self._timer.start()
        return self.requested_at is None

    def _request(self):
        self.requested_at = time.perf_counter()


@pytest.mark.parametrize("workers, sign", [(1, "pseudonormal"), (2, "pseudonormal"), (1, "winding")])
def test_mesh_sdf_build_stops_after_the_scatter(workers, sign):
    """A stop requested while the far distances and signs of a wide band are
    computed (after the scatter: the distance transform, the far candidates,
    the labels and votes, or the winding number's curtain) ends the build
    there, not at its end."""
    from gpis_addon.geometry.mesh_sdf import MeshSDF
    from gpis_addon.geometry.narrow_band import _SCATTER_DONE
    from gpis_addon.workers import Stopped
    from meshes import torus

    v, t = torus(1.0, 0.35, 100, 50, u_span=2 * np.pi if sign == "pseudonormal" else 1.9 * np.pi)
    progress = StopAfterFraction(_SCATTER_DONE, 0.5)
    with pytest.raises(Stopped):
        try:
            MeshSDF(v, t, resolution=192, band=1.0, sign=sign, workers=workers, progress=progress)
        finally:
            stopped_at = time.perf_counter()
            if progress._timer is not None:
                progress._timer.cancel()
    elapsed = stopped_at - progress.requested_at
    print(f"SDF build ({sign}, {workers} worker(s)) stopped {elapsed:.2f} s after the request, "
          f"at {100 * progress.fractions[-1]:.1f}% of the build")
    assert _SCATTER_DONE <= progress.fractions[-1] < 1.0
    assert elapsed < STOP_BOUND
    assert_no_worker_left()


@pytest.mark.parametrize("sign", ["pseudonormal", "winding"])
def test_mesh_sdf_build_stops_in_each_phase_after_the_scatter(sign):
    """Each phase after the scatter reports before its slabs: a False answer
    at the first report of the far distances, of the signs (the curtain term
    under the winding rule) and of the Lipschitz constant stops the build at
    that report, before its end."""
    from gpis_addon.geometry.mesh_sdf import MeshSDF
    from gpis_addon.geometry.narrow_band import _FAR_DONE, _SCATTER_DONE, _SIGNS_DONE
    from gpis_addon.workers import Stopped
    from meshes import torus

    v, t = torus(1.0, 0.35, 40, 20, u_span=2 * np.pi if sign == "pseudonormal" else 1.9 * np.pi)
    for start in (_SCATTER_DONE, _FAR_DONE, _SIGNS_DONE):
        seen = []

        def progress(fraction):
            seen.append(fraction)
            return fraction < start

        with pytest.raises(Stopped):
            MeshSDF(v, t, resolution=64, band=1.0, sign=sign, progress=progress)
        assert start <= seen[-1] < 1.0 and all(f < start for f in seen[:-1])
