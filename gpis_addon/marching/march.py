"""Public ray-marching entry point: ``march(field, origins, directions, ...)``.

Each ray meets its own independent realization of the GPIS; the result is
the first crossing of ``f = 0`` along ``o + t d`` for ``t_min <= t <= t_max``.
``method="adaptive"`` is the bound-driven marcher with the online sampler,
``method="uniform"`` the uniform-grid baseline; both see the same culling
band, so they can be compared ray for ray.

For Matern 3/2 and 5/2 kernels ``method="adaptive"`` draws with the exact
state-space sampler (``gpis_addon.marching.markov``) whenever the rays carry
no memory off the ray: no memory, ``renewal`` or ``renewal+`` (a value and
a slope on the ray, which become the start state). ``global`` memory, other
kernels and ``markov=False`` use the online Cholesky sampler.
"""

import time

import numpy as np

from .. import validation
from .adaptive import DEFAULT_N_MAX, march_adaptive
from ..gp import markov as state_space
from ..gp.sampler import window_slack
from ..field import GPIS
from .markov import march_markov, start_from_memory
from .memory import HitMemory, RayMemory
from .normals import conditional_gradient_sample, consistent_normals, split_prior_gradient
from .streams import GRADIENT, RayStreams, ray_keys
from .uniform import march_uniform

METHODS = ("adaptive", "uniform")
# Rays per batch of the uniform marcher (at most; see ``uniform_batch_rays``).
BATCH = 8192
# Most and fewest rays per batch of the Cholesky sampler, and the bytes a
# batch's factors may take (C x C float64 per ray at capacity C): 29127 rays
# at the default window, 3.5 times as many samples per numpy call as with
# batches of 8192 and 15-25% faster on the canonical cases; with exact
# conditioning (C = 97) the fewest, 1024 rays, whose factors take 77 MiB.
CHOLESKY_BATCH = 32768
CHOLESKY_BATCH_MIN = 1024
FACTOR_BYTES = 2**25
# The step floor as a fraction of the smaller of a lengthscale and the band's width.
DEFAULT_FLOOR_FRACTION = 0.1
# Rays per batch of the state-space sampler (a few vectors per ray): 65536
# drew 4-11% more samples per second than 32768 on the canonical cases.
MARKOV_BATCH = 65536
# Bytes of one (rays, N + 1, N + 1) covariance array of the uniform marcher.
# Above glibc's largest mmap threshold (32 MiB) every such temporary is a
# fresh mapping whose pages the kernel zeroes: with 128 MiB, uniform N = 32 on
# 65,536 rays took 6.1 s (4.4 s of it system time), with 4 MiB 1.2 s.
UNIFORM_BATCH_BYTES = 2**22
# (rays, N + 1, N + 1) float64 arrays of a uniform batch counted for its
# memory: four alive at once (the lags, the covariances, their jittered copy
# and its factor), and one for the smaller temporaries.
UNIFORM_BATCH_ARRAYS = 5
# (C, C, rays) arrays of a uniform batch whose rays carry memory (their first
# segment is drawn by the online sampler, C = N + observations + 1): its
# factor and the temporaries of its draws (traced peaks of 1 to 2.3 factors).
UNIFORM_MEMORY_ARRAYS = 3
# GP samples of one ray at most, by default (``march(max_samples=...)``).
MAX_SAMPLES = 100000


class MarchResult:
    """Per-ray arrays and totals of one ``march`` call.

    Per ray: ``t`` (hit distance, ``inf`` on a miss), ``hit``, ``position``
    (NaN-free: zero on a miss), ``normal`` (unit, zero on a miss or when
    normals were not asked for), ``n_samples`` (GP samples drawn),
    ``culled`` (no sample needed), ``inconsistent`` (normal fixed, see
    ``gpis_addon.marching.normals``), ``truncated`` (stopped by ``max_samples``),
    ``pruned`` (conditioning set capped). ``sampler`` is ``"cholesky"`` (the
    online sampler), ``"markov"`` (the exact state-space sampler of Matern
    3/2 and 5/2) or ``"grid"`` (the uniform baseline's joint draws).
    """

    def __init__(self, n_rays, method):
        self.method = method
        self.t = np.full(n_rays, np.inf)
        self.position = np.zeros((n_rays, 3))
        self.normal = np.zeros((n_rays, 3))
        self.n_samples = np.zeros(n_rays, dtype=np.int64)
        self.culled = np.zeros(n_rays, dtype=bool)
        self.inconsistent = np.zeros(n_rays, dtype=bool)
        self.truncated = np.zeros(n_rays, dtype=bool)
        self.pruned = np.zeros(n_rays, dtype=bool)
        self.determined = 0
        self.wall_time = 0.0
        self.memory = None
        self.sampler = "grid" if method == "uniform" else "cholesky"

    @property
    def hit(self):
        return np.isfinite(self.t)

    @property
    def n_rays(self):
        return self.t.shape[0]

    @property
    def n_hits(self):
        return int(np.count_nonzero(self.hit))

    @property
    def total_samples(self):
        return int(self.n_samples.sum())

    @property
    def n_culled(self):
        return int(np.count_nonzero(self.culled))

    @property
    def n_inconsistent(self):
        return int(np.count_nonzero(self.inconsistent))

    @property
    def n_truncated(self):
        return int(np.count_nonzero(self.truncated))

    @property
    def n_pruned(self):
        return int(np.count_nonzero(self.pruned))

    def summary(self):
        return {
            "method": self.method,
            "rays": self.n_rays,
            "hits": self.n_hits,
            "culled": self.n_culled,
            "samples": self.total_samples,
            "samples_per_ray": self.total_samples / max(self.n_rays, 1),
            "inconsistent_normals": self.n_inconsistent,
            "truncated": self.n_truncated,
            "pruned": self.n_pruned,
            "determined": self.determined,
            "wall_time": self.wall_time,
        }


def _checked_keys(keys, n):
    keys = np.asarray(keys)
    if keys.shape != (n,) or keys.dtype != np.uint64:
        raise validation.ArgumentError(f"keys must be a uint64 array of one key per ray ({n}), got "
                                       f"{keys.dtype} of shape {keys.shape}")
    return keys


def _check_arguments(field, origins, directions, t_min, t_max, method, eta, n_steps, n_max):
    if not isinstance(field, GPIS):
        raise validation.ArgumentError(f"field must be a GPIS, got {type(field).__name__}")
    if method not in METHODS:
        raise validation.ArgumentError(f"method must be one of {METHODS}, got {method!r}")
    o = validation.points3("origins", origins)
    d = validation.unit_directions("directions", directions)
    if o.shape != d.shape:
        raise validation.ArgumentError(f"origins and directions must have the same shape, got {o.shape} and {d.shape}")
    n = o.shape[0]
    tmin = validation.ray_interval("t_min", t_min, n, 0.0)
    tmax = validation.ray_interval("t_max", t_max, n, np.inf)
    if np.any(~np.isfinite(tmin)):
        raise validation.ArgumentError("t_min must be finite")
    eta = validation.open_unit_interval("eta", eta)
    n_steps = validation.positive_int("n_steps", n_steps, minimum=2)
    if n_max is None:
        n_max = DEFAULT_N_MAX
    elif n_max == 0:
        n_max = None
    else:
        n_max = validation.positive_int("n_max", n_max, minimum=2)
        if n_max > MAX_WINDOW:
            raise validation.ArgumentError(f"n_max must be at most {MAX_WINDOW}, got {n_max}")
    if method == "adaptive":
        check_adaptive_kernel(field.kernel)
    return o, d, tmin, tmax, eta, n_steps, n_max


def check_adaptive_kernel(kernel, owner=""):
    """ArgumentError when ``kernel``'s paths have no derivative (``M`` infinite),
    so that the adaptive bounds of eq. (1)-(2) do not apply; ``owner`` (e.g.
    ``"fields[1]: "``) starts the message."""
    if not np.isfinite(kernel.curvature):
        raise validation.ArgumentError(
            f"{owner}kernel {kernel.name} has non-differentiable paths (M = infinity): "
            "the adaptive bounds do not apply; use method='uniform'")


# The largest conditioning window and exact set: a window of C points keeps C x C
# floats per ray (4096 rays of a batch at C = 1024 take 32 GiB).
MAX_WINDOW = 1024


def _check_options(seed, floor_fraction, refine_fraction, max_samples, max_points, segment_length,
                   should_stop):
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) \
            or not 0 <= seed < 2**64:
        raise validation.ArgumentError(f"seed must be an integer from 0 to 2**64 - 1, got {seed!r}")
    floor_fraction = validation.positive_scalar("floor_fraction", floor_fraction)
    refine_fraction = validation.positive_scalar("refine_fraction", refine_fraction)
    max_samples = validation.positive_int("max_samples", max_samples)
    max_points = validation.positive_int("max_points", max_points, minimum=2)
    if max_points > MAX_WINDOW:
        raise validation.ArgumentError(f"max_points must be at most {MAX_WINDOW}, got {max_points}")
    if segment_length is not None:
        segment_length = validation.positive_scalar("segment_length", segment_length)
    if should_stop is not None and not callable(should_stop):
        raise validation.ArgumentError("should_stop must be a callable or None")
    return int(seed), floor_fraction, refine_fraction, max_samples, max_points, segment_length


def cholesky_batch(n_max, max_points=96):
    """Rays per batch of the Cholesky sampler conditioning on a window of ``n_max``
    points (None: on every point, up to ``max_points``): at most
    ``CHOLESKY_BATCH``, at least ``CHOLESKY_BATCH_MIN``, and factors within
    ``FACTOR_BYTES`` where that minimum allows."""
    capacity = max_points + 1 if n_max is None else n_max + window_slack(n_max)
    return int(min(CHOLESKY_BATCH, max(CHOLESKY_BATCH_MIN, FACTOR_BYTES // (8 * capacity ** 2))))


def uniform_batch_rays(n_steps):
    """Rays of a batch of the uniform marcher with ``N = n_steps``: those whose
    ``(N + 1, N + 1)`` covariances fill ``UNIFORM_BATCH_BYTES``, at least 16."""
    return max(16, UNIFORM_BATCH_BYTES // (8 * (n_steps + 1) ** 2))


def uniform_batch_bytes(n_steps, rays=BATCH, observations=0):
    """Peak bytes of the covariance arrays of one uniform batch of at most ``rays``
    rays (``UNIFORM_BATCH_ARRAYS`` of them): ``5 x 16 x 8 (N + 1)^2`` for large N;
    with ``observations`` in the rays' memory, at least ``UNIFORM_MEMORY_ARRAYS``
    of the online sampler's ``(C, C)`` blocks per ray, ``C = N + observations + 1``."""
    rays = min(rays, uniform_batch_rays(n_steps))
    grid = UNIFORM_BATCH_ARRAYS * rays * 8 * (n_steps + 1) ** 2
    if not observations:
        return grid
    return max(grid, UNIFORM_MEMORY_ARRAYS * rays * 8 * (n_steps + observations + 1) ** 2)


def march(field, origins, directions, t_min=0.0, t_max=np.inf, method="adaptive", eta=1e-3,
          n_steps=32, n_max=None, seed=0, normals=True, floor_fraction=DEFAULT_FLOOR_FRACTION,
          refine_fraction=1e-3, max_samples=MAX_SAMPLES, max_points=96, segment_length=None,
          batch_size=None, memory=None, keep_memory=False, markov=True, should_stop=None,
          band_clip=True, keys=None):
    """Find the first zero crossing of an independent GPIS realization per ray.

    Parameters: ``field`` a ``GPIS``; ``origins``/``directions`` (R, 3)
    (directions are normalised; zero length is refused); ``t_min``/``t_max``
    scalars or (R,); ``method`` "adaptive" or "uniform"; ``eta`` the failure
    probability of each step bound (0 < eta < 1; for "uniform" it sets the
    culling band only); ``n_steps`` the baseline's points per segment;
    ``n_max`` the conditioning window: each value is conditioned on the
    last ``n_max`` points of its ray (seed section 2, approximate; ``None``
    is ``DEFAULT_N_MAX``, chosen by measurement, see README), ``n_max=0``
    on every point (exact, up to ``max_points``);
    ``seed`` makes the result deterministic: adaptive rays draw from
    per-ray streams (``gpis_addon.marching.streams``) keyed by the seed and
    the ray's index, so their result does not depend on ``batch_size``;
    ``keys`` ((R,) uint64) gives each ray its own stream key instead, so
    that rays of several calls can be marched together with the results of
    the separate calls; ``normals=False`` skips all
    gradient work; ``floor_fraction`` and ``refine_fraction`` are the step
    floor and the refinement tolerance as fractions of the lengthscale along
    the ray; ``max_samples`` caps the samples of one ray (an adaptive ray that
    reaches it stops as a miss, counted in ``truncated``; a ``segment_length``
    that would give a uniform ray more is refused); ``max_points``
    caps the exact conditioning set when ``n_max`` is None (rays past it are
    pruned and counted); rays are processed ``batch_size`` at a time
    (``None``: ``MARKOV_BATCH`` rays with the state-space sampler, whose
    working set is a few vectors per ray, ``cholesky_batch`` with the
    Cholesky sampler, ``BATCH`` for the uniform marcher).
    ``keep_memory=True`` stores in ``result.memory`` what secondary rays
    need to stay on the realization (``gpis_addon.marching.memory``); ``memory`` (a
    ``RayMemory`` from ``secondary_memory``) conditions the rays on it.
    ``markov=True`` lets Matern 3/2 and 5/2 rays without off-ray memory use
    the exact state-space sampler (module docstring; ``n_max`` and
    ``max_points`` do not apply to it: it needs no conditioning window);
    ``result.sampler`` says which sampler drew the values.
    ``should_stop()`` is asked before every step (adaptive, either sampler) or
    before every segment's joint draw (uniform); True raises
    ``gpis_addon.workers.Stopped``. ``band_clip=False`` (uniform only, with a
    ``segment_length``) is the published baseline: segments from ``t_min``
    along the whole ray, no culling to the band.
    """
    o, d, tmin, tmax, eta, n_steps, n_max = _check_arguments(
        field, origins, directions, t_min, t_max, method, eta, n_steps, n_max)
    seed, floor_fraction, refine_fraction, max_samples, max_points, segment_length = _check_options(
        seed, floor_fraction, refine_fraction, max_samples, max_points, segment_length, should_stop)
    if (normals or keep_memory) and not np.isfinite(field.kernel.curvature):
        raise validation.ArgumentError(
            f"kernel {field.kernel.name} has non-differentiable paths: they have no normals "
            "(and no memory of a hit's gradient); use normals=False and keep_memory=False")
    start = time.perf_counter()
    result = MarchResult(o.shape[0], method)
    if memory is not None:
        if not isinstance(memory, RayMemory) or memory.n_rays != o.shape[0]:
            raise validation.ArgumentError("memory must be a RayMemory with one row per ray")
    if keep_memory:
        result.memory = HitMemory(o.shape[0])
    start_state = None
    use_markov = method == "adaptive" and markov and state_space.model_for(field.kernel) is not None
    if use_markov and memory is not None:
        start_state = start_from_memory(field.kernel, o, d, tmin, memory)
        use_markov = start_state is not None
    result.sampler = "markov" if use_markov else ("cholesky" if method == "adaptive" else "grid")
    if batch_size is None:
        batch_size = (MARKOV_BATCH if use_markov else cholesky_batch(n_max, max_points) if method == "adaptive"
                      else BATCH)
    batch_size = validation.positive_int("batch_size", batch_size)
    if method == "uniform":
        batch_size = min(batch_size, uniform_batch_rays(n_steps))
    if method == "adaptive":
        keys = _checked_keys(keys, o.shape[0]) if keys is not None else ray_keys(seed, o.shape[0])
    for b, lo in enumerate(range(0, o.shape[0], batch_size)):
        sl = slice(lo, min(lo + batch_size, o.shape[0]))
        mem = memory.subset(sl) if memory is not None else None
        want_normals = normals or keep_memory
        if method == "adaptive":
            streams = RayStreams(keys[sl])
        else:
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), b]))
        if use_markov:
            _march_markov_batch(field, o[sl], d[sl], tmin[sl], tmax[sl], eta, streams, want_normals,
                                floor_fraction, refine_fraction, max_samples, result, sl,
                                None if start_state is None else start_state.subset(sl), should_stop)
        elif method == "adaptive":
            _march_adaptive_batch(field, o[sl], d[sl], tmin[sl], tmax[sl], eta, streams, n_max, want_normals,
                                  floor_fraction, refine_fraction, max_samples, max_points, result, sl, mem,
                                  should_stop)
        else:
            _march_uniform_batch(field, o[sl], d[sl], tmin[sl], tmax[sl], n_steps, eta, rng, want_normals,
                                 segment_length, result, sl, mem, band_clip, max_samples, should_stop)
    if keep_memory and not normals:
        result.normal[:] = 0.0
        result.inconsistent[:] = False
    result.wall_time = time.perf_counter() - start
    return result


class _HitRecorder:
    """Collects, per batch, what hits need: sampled GP gradients and memory."""

    def __init__(self, field, o, d, gradient_normals, want_normals, memory_out, offset):
        self.field, self.o, self.d = field, o, d
        self.gradient_normals = gradient_normals
        self.want_normals = want_normals
        self.memory_out = memory_out
        self.offset = offset
        self.gp_gradient = np.zeros_like(o)

    def __call__(self, indices, slots, chol, w, n, t_hit):
        if self.want_normals:
            self.gp_gradient[indices] = conditional_gradient_sample(
                self.field.kernel, np.take(self.d, indices, axis=0), t_hit, slots, chol, w, n,
                self.gradient_normals(indices))
        if self.memory_out is not None:
            self.memory_out.store(self.offset + indices, self.o[indices], self.d[indices], slots, n)

    def finish(self, state_t, slope, result, sl):
        hit = np.isfinite(state_t)
        result.t[sl] = state_t
        # When every ray hits (a close-up of a surface), slices instead of gathers.
        rows = np.flatnonzero(hit)
        every = rows.size == hit.size
        pick = (lambda a: a) if every else (lambda a: np.take(a, rows, axis=0))
        o, d = pick(self.o), pick(self.d)
        pos = o + pick(state_t)[:, None] * d
        result.position[sl][rows] = pos
        if not (self.want_normals and pos.shape[0]):
            return
        grad_mu = self.field.mean.gradient(pos)
        nrm, bad, grad = consistent_normals(grad_mu, pick(self.gp_gradient), d, pick(slope))
        result.normal[sl][rows] = nrm
        result.inconsistent[sl][rows] = bad
        if self.memory_out is not None:
            self.memory_out.hit_residual[self.offset + rows] = -self.field.mean.value(pos)
            self.memory_out.gp_gradient[self.offset + rows] = grad - grad_mu


class _MarkovHitRecorder(_HitRecorder):
    """Hits of the state-space marcher: the gradient from the along-ray
    derivative ``g'(t*)`` drawn at the hit and the part of the gradient that
    the ray does not inform (``split_prior_gradient``):
    ``grad g(x*) = (b / a) g'(t*) + sigma sqrt(c_0) xi``. For an isotropic
    kernel ``b / a = d`` and ``xi`` is the prior draw of the transverse part.
    """

    def __call__(self, indices, along, slots, n):
        if self.want_normals:
            b, a, transverse, _ = split_prior_gradient(self.field.kernel, np.take(self.d, indices, axis=0),
                                                       self.gradient_normals(indices))
            self.gp_gradient[indices] = b * (along / a)[:, None] + transverse
        if self.memory_out is not None:
            self.memory_out.store(self.offset + indices, self.o[indices], self.d[indices], slots, n)


def _store_batch(result, sl, state, recorder):
    """Copy a batch's ``BatchResult`` into ``result[sl]`` and finish its hits."""
    result.n_samples[sl] = state.n_samples
    result.culled[sl] = state.culled
    result.truncated[sl] = state.truncated
    result.pruned[sl] = state.pruned
    result.determined += state.determined
    recorder.finish(state.t, state.slope, result, sl)


def _stream_gradients(streams):
    return lambda indices: streams.normal(indices, 0, GRADIENT, p=3).T


def _march_markov_batch(field, o, d, tmin, tmax, eta, streams, want_normals, floor_fraction,
                        refine_fraction, max_samples, result, sl, start, should_stop=None):
    recorder = _MarkovHitRecorder(field, o, d, _stream_gradients(streams), want_normals, result.memory,
                                  sl.start)
    state = march_markov(field, o, d, tmin, tmax, eta, streams, floor_fraction=floor_fraction,
                         refine_fraction=refine_fraction, max_samples=max_samples,
                         on_hit=recorder if (want_normals or result.memory is not None) else None,
                         start=start, keep_values=result.memory is not None, should_stop=should_stop)
    _store_batch(result, sl, state, recorder)


def _march_adaptive_batch(field, o, d, tmin, tmax, eta, streams, n_max, want_normals, floor_fraction,
                          refine_fraction, max_samples, max_points, result, sl, memory, should_stop=None):
    recorder = _HitRecorder(field, o, d, _stream_gradients(streams), want_normals, result.memory,
                            sl.start)
    state = march_adaptive(field, o, d, tmin, tmax, eta, streams, n_max=n_max,
                           floor_fraction=floor_fraction, refine_fraction=refine_fraction,
                           max_samples=max_samples, max_points=max_points, on_hit=recorder,
                           memory=memory, should_stop=should_stop)
    _store_batch(result, sl, state, recorder)


def _march_uniform_batch(field, o, d, tmin, tmax, n_steps, eta, rng, want_normals, segment_length,
                         result, sl, memory, band_clip=True, max_samples=None, should_stop=None):
    recorder = _HitRecorder(field, o, d, lambda indices: rng.standard_normal((indices.size, 3)),
                            want_normals, result.memory, sl.start)
    out = march_uniform(field, o, d, tmin, tmax, n_steps, eta, rng, segment_length=segment_length,
                        on_hit=recorder, memory=memory, band_clip=band_clip, max_samples=max_samples,
                        should_stop=should_stop)
    _store_batch(result, sl, out, recorder)
