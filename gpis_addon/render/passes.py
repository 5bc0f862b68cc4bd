"""Render passes of GPIS objects seen through a Blender camera.

Every camera sample of every pixel is one ray, and every ray meets its own
independent realization of each object's GP (the expected rendering of the
method note, section 1). The hit of a ray is the nearest of the objects'
first crossings. Per pixel, over the ``S`` camera samples finished:

- ``Alpha`` (1 channel): coverage, ``hits / S``;
- ``Depth`` (1): planar camera depth (Cycles' Depth/Z pass) averaged over
  the samples that hit; a pixel without any hit gets ``BACKGROUND_DEPTH``
  = 1e10, the value Cycles writes for the background (whatever the clip
  end is);
- ``Normal`` (3): world-space unit normal averaged over the hits (the mean
  is not renormalised, as Cycles accumulates its Normal pass); 0 without hit;
  facing the camera, as Cycles turns a back-facing hit's normal (a ray
  starting inside an object meets its surface from behind);
- ``Position`` (3): world-space hit position averaged over the hits; 0
  without hit;
- ``Samples`` (1): GP samples drawn for the pixel, summed over its camera
  samples and objects (with Combined: over its secondary rays too);
- ``Combined`` (4): the shaded image under the scene's lights
  (``gpis_addon.render.integrator``), premultiplied linear RGBA: RGB is the mean
  radiance over the ``S`` samples (a miss adds 0, as Cycles' Combined with
  a transparent film), A the coverage;
- ``CombinedError`` (3): the standard error of that RGB mean estimated
  from the samples, ``sqrt(s^2 / S)`` with ``s^2`` the unbiased sample
  variance of the ``S`` per-sample radiances (0 while ``S < 2``).

Arrays are float32 of shape (H, W, C) with row 0 at the bottom.

Randomness is tied to the work, not to its order: sample ``k`` of pixel
``(i, j)`` is at the jitter ``camera.pixel_samples(1, seed, k)`` gives it,
and the rays of sample ``k`` are marched in fixed tiles of
``RAYS_PER_TILE`` consecutive pixels (raster order, bottom row first); tile
``t`` of object ``o`` is marched with the seed drawn from
``SeedSequence(seed, spawn_key=(MARCH_STREAM, k, o, t))``. With a shaded
pass, runs of ``SHADING_TILES`` consecutive tiles (aligned on multiples of
it) are shaded together, so that the secondary rays of a bounce are
marched in batches of thousands; the run starting at tile ``t`` uses the
streams of ``gpis_addon.render.integrator`` keyed by ``(seed, k, t)``. Batches
group whole tiles (whole runs when shading), all marched (and shaded)
together, each tile and run on its own streams, so the result does not
depend on ``max_rays_per_batch``, nor on the number of worker processes
(their results are added in the same order).

The samples of a pixel are added over the canonical dyadic tree of
``gpis_addon.render.parts`` (each sample's sums are a leaf; a block of
``2^k`` aligned samples is the sum of its halves), not left to right, so
that ``sample_range=(start, stop)`` renders exactly samples ``start`` to
``stop - 1`` of the full render and parts merge into the single run's
passes bit for bit; a render stopped after ``k`` samples is exactly the
``k``-sample render.
"""

import functools
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .. import validation
from .. import workers as workers_module
from ..limits import MEMORY_LIMIT
from .camera import Camera
from .film import (BACKGROUND_DEPTH, PASS_CHANNELS, PASSES, SHADED_PASSES, Film, RayValues,
                   checked_passes, ray_sums, summed_values_per_pixel)
from .integrator import Shading, shade_rays
from .materials import Material
from .pixel_cones import pixel_starts
from .parts import PART_FORMAT, BlockStack, PartSums, fingerprint, fold, max_blocks
from ..gp.sampler import window_slack
from ..marching.adaptive import DEFAULT_N_MAX
from ..marching.march import DEFAULT_FLOOR_FRACTION, check_adaptive_kernel, cholesky_batch, uniform_batch_bytes
from ..marching.memory import MAX_OBSERVATIONS
from .scene import Scene, checked_fields

__all__ = ["BACKGROUND_DEPTH", "PASSES", "PASS_CHANNELS", "SHADED_PASSES", "RenderResult",
           "checked_fields", "estimated_memory", "progressive_rays_per_batch", "render_passes",
           "shaded_rays_per_batch"]

RAYS_PER_TILE = 8192
MARCH_STREAM = 1
# Tiles shaded together (a batch of a shaded render holds at least one run).
SHADING_TILES = 4
DEFAULT_MEMORY_LIMIT = MEMORY_LIMIT
# Most camera rays of one piece of work (a batch of tiles) without a shaded pass.
MAX_RAYS_PER_BATCH = 65536
# With a shaded pass: the camera rays of the pieces all workers hold at once,
# and the most runs of one piece (see shaded_rays_per_batch).
SHADED_RAYS_IN_FLIGHT = 2**19
MAX_RUNS_PER_BATCH = 8
# The camera sample (index) from which the rays of a pixel start where the
# pixel's one walk says (``pixel_cones``): a walk costs about what 2.3 samples
# of its rays save (the example at 256 x 256: 0.16 s against 0.07 s per
# sample), and the first samples, which a progressive render shows first, are
# not delayed by it. A sample's rays depend on its index alone, not on the
# samples or sample range asked for.
PIXEL_STARTS_FROM = 2
# Options of ``march`` a caller may pass through ``render_passes(march_options=...)``;
# the others are set by the render itself.
MARCH_OPTIONS = ("floor_fraction", "refine_fraction", "max_samples", "max_points",
                 "segment_length", "batch_size", "band_clip")
# Counters of every render (a shading adds its own).
COUNT_KEYS = ("rays", "hits", "gp_samples", "culled", "inconsistent_normals", "truncated",
              "pruned")

# Float64 values per ray of one tile and object: origins, directions, clip
# distances, and the march result (t, position, normal, counts, flags).
_VALUES_PER_TILE_RAY = 24
# Float64 values per ray and object of a shaded run: the kept memory of the
# hit (gpis_addon.marching.memory.HitMemory, 164 values) and the path state.
_VALUES_PER_SHADED_RAY = 200


@dataclass
class RenderResult:
    """``passes`` (name -> float32 (H, W, C), row 0 = bottom), the number of
    camera samples per pixel in them (``samples_done``), whether the render
    stopped early (``cancelled``) and ``stats``:

    ``rays`` camera rays, ``hits`` rays that hit an object, ``gp_samples``
    GP samples drawn, ``culled`` (ray, object) pairs settled without a
    sample, ``inconsistent_normals`` hits whose sampled normal had to be
    fixed, ``truncated`` and ``pruned`` (ray, object) pairs that hit the
    marcher's caps (all counted over the finished samples only),
    ``discarded_rays`` rays of an unfinished sample dropped on cancel,
    ``march_calls``, ``march_time`` (summed over the worker processes) and
    ``wall_time`` in seconds, ``workers`` the processes used. With a
    shaded pass, ``gp_samples`` includes the secondary rays and
    ``march_time`` the shading, and the counters of
    ``gpis_addon.render.integrator.COUNT_KEYS`` and ``depth_keys`` are added
    (``march_calls`` counts the camera rays' marches only).

    ``sums`` (a ``gpis_addon.render.parts.PartSums``) holds the per-pixel
    float64 sums of the samples done, as their canonical dyadic blocks,
    for writing a part (``parts.write_part``) that merges exactly.
    """

    passes: dict
    samples_done: int
    cancelled: bool
    stats: dict = field(default_factory=dict)
    sums: PartSums = None


def _checked_march_options(options):
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise validation.ArgumentError(f"march_options must be a dict or None, got {type(options).__name__}")
    unknown = [k for k in options if k not in MARCH_OPTIONS]
    if unknown:
        raise validation.ArgumentError(f"march_options: unknown option {unknown[0]!r}; allowed are "
                         f"{', '.join(MARCH_OPTIONS)}")
    return dict(options)


def _checked_sample_range(sample_range, samples):
    """``(start, stop)`` with ``0 <= start < stop <= samples``; None is ``(0, samples)``."""
    if sample_range is None:
        return 0, samples
    try:
        start, stop = (int(v) for v in sample_range)
        exact = all(int(v) == v for v in sample_range)
    except (TypeError, ValueError):
        raise validation.ArgumentError(f"sample_range must be a pair (start, stop), got {sample_range!r}"
                         ) from None
    if not exact or not 0 <= start < stop <= samples:
        raise validation.ArgumentError(f"sample_range must be integers 0 <= start < stop <= samples = "
                         f"{samples}, got {tuple(sample_range)!r}")
    return start, stop


def _settings_text(march_args, holdouts):
    """The settings of a render as text (what parts of one frame must share; not
    the stop callback a render in one process hands to the marcher)."""
    return ";".join([f"{k}={march_args[k]!r}" for k in sorted(march_args) if k != "should_stop"]
                    + [f"holdouts={sorted(holdouts)!r}"])


def _checked_shading(shading, names, fields):
    """The ``Shading`` of a render with a shaded pass, None otherwise."""
    if not any(n in SHADED_PASSES for n in names):
        return None
    if not isinstance(shading, Shading):
        raise validation.ArgumentError("shading must be a gpis_addon.render.integrator.Shading for the Combined and "
                         f"CombinedError passes, got {type(shading).__name__}")
    if len(shading.materials) != len(fields):
        raise validation.ArgumentError(f"shading must have one material per field: {len(shading.materials)} "
                         f"materials for {len(fields)} fields")
    if not np.isfinite(shading.ray_length):
        for k, f in enumerate(fields):
            if f.mean.band_box(1.0) is None:
                raise validation.ArgumentError(f"shading: ray_length must be finite, fields[{k}] has an "
                                 f"unbounded mean ({type(f.mean).__name__})")
    return shading


def _checked_holdouts(holdouts, n_fields):
    """``holdouts`` as a frozenset of field indices."""
    try:
        indices = frozenset(holdouts)
    except TypeError:
        raise validation.ArgumentError(f"holdouts must be a collection of field indices, got {holdouts!r}"
                         ) from None
    for k in indices:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < n_fields:
            raise validation.ArgumentError(f"holdouts: {k!r} is not the index of one of the {n_fields} fields")
    return indices


def shaded_rays_per_batch(workers):
    """Default ``max_rays_per_batch`` of a shaded render with ``workers`` processes:
    ``SHADED_RAYS_IN_FLIGHT / workers`` camera rays in whole runs of
    ``SHADING_TILES`` tiles, at least one run and at most ``MAX_RUNS_PER_BATCH``.

    The runs of a piece are shaded together, so that the deep stages of the
    path tracer (a few hundred rays per run) share the marcher's per-step
    cost; dividing by the workers keeps the memory of all pieces in flight
    (``estimated_memory``) the same whatever their number.
    """
    run = RAYS_PER_TILE * SHADING_TILES
    runs = SHADED_RAYS_IN_FLIGHT // (validation.positive_int("workers", workers) * run)
    return run * min(max(runs, 1), MAX_RUNS_PER_BATCH)


def _tile_size(shaded):
    """Pixels of one tile of a render: a run of ``SHADING_TILES`` tiles when ``shaded``."""
    return RAYS_PER_TILE * (SHADING_TILES if shaded else 1)


def progressive_rays_per_batch(camera, shaded, workers=1):
    """``max_rays_per_batch`` for a render shown sample by sample (F12): the
    default batch, but at most one camera sample of ``camera``'s image in
    whole tiles (whole runs of tiles when ``shaded``), so that a sample is
    finished, and can be shown, when its own rays are."""
    unit = _tile_size(shaded)
    one_sample = -(-camera.width * camera.height // unit) * unit
    return min(_rays_per_batch(None, shaded, workers), one_sample)


def _rays_per_batch(max_rays_per_batch, shaded, workers):
    """The most camera rays of a batch: ``max_rays_per_batch`` (None: the default
    of the render), and at least one tile, or one run of tiles when ``shaded``."""
    if max_rays_per_batch is None:
        max_rays_per_batch = shaded_rays_per_batch(workers) if shaded else MAX_RAYS_PER_BATCH
    rays = validation.positive_int("max_rays_per_batch", max_rays_per_batch, minimum=RAYS_PER_TILE)
    return max(rays, RAYS_PER_TILE * SHADING_TILES) if shaded else rays


def estimated_memory(camera, passes, n_objects=1, workers=1, samples=1, max_rays_per_batch=None,
                     n_steps=None):
    """Bytes the render keeps in memory for ``camera``'s image (an estimate).

    ``samples`` is the number of samples rendered, or their range ``(start,
    stop)``; ``max_rays_per_batch`` that of ``render_passes`` (None: its
    default). Per pixel: the float64 sums of the passes (the sample being
    rendered, at most ``parts.max_blocks(start, stop)`` blocks of finished
    samples and their fold), their float32
    output and the float64 jitter of one sample; per piece of work in
    flight (one per worker process, or per (sample, tile) unit of the render
    when it has fewer; a piece is a batch of at most ``max_rays_per_batch``
    camera rays, and of at most the render's rays): the rays and one march result per
    object, and with a shaded pass the path state and the kept memories of
    its runs of tiles, and the adaptive marcher's working set of
    ``march.cholesky_batch`` rays at the default window (its factors and
    their refactoring: about three ``(C, C)`` float64 blocks per ray at the
    window's capacity ``C``), or instead with the uniform method's ``n_steps = N``
    its batch of ``(N + 1, N + 1)`` covariances (``march.uniform_batch_bytes``:
    4 MiB each up to N = 180, then 16 rays' worth, 10 GiB at N = 4096; with a
    shaded pass, for secondary rays whose memory holds up to
    ``MAX_OBSERVATIONS`` values, the online sampler's blocks of their first
    segment if larger).
    """
    names = checked_passes(passes)
    workers = validation.positive_int("workers", workers)
    shaded = any(n in SHADED_PASSES for n in names)
    if isinstance(samples, (tuple, list)):
        start, stop = _checked_sample_range(samples, max(samples))
    else:
        start, stop = 0, validation.positive_int("samples", samples)
    films = 2 + max_blocks(start, stop)
    per_pixel = (films * 8 * summed_values_per_pixel(names)
                 + 4 * sum(PASS_CHANNELS[n] for n in names) + 2 * 8)
    n_pixels = camera.width * camera.height
    # A piece holds at most the render's own rays, and no more pieces are in
    # flight than the render has (sample, tile) units.
    piece_rays = min(_rays_per_batch(max_rays_per_batch, shaded, workers), (stop - start) * n_pixels)
    units = (stop - start) * -(-n_pixels // _tile_size(shaded))
    per_piece = 8 * _VALUES_PER_TILE_RAY * piece_rays * (1 + n_objects)
    if n_steps is None:
        window = DEFAULT_N_MAX + window_slack(DEFAULT_N_MAX)
        per_piece += (8 * (3 * window ** 2 + _VALUES_PER_TILE_RAY)
                      * min(cholesky_batch(DEFAULT_N_MAX), piece_rays))
    else:
        per_piece += uniform_batch_bytes(validation.positive_int("n_steps", n_steps), piece_rays,
                                         MAX_OBSERVATIONS if shaded else 0)
    if shaded:
        per_piece += 8 * _VALUES_PER_SHADED_RAY * piece_rays * n_objects
    return n_pixels * per_pixel + per_piece * min(workers, units)


def _tile_seed(seed, sample, obj, tile):
    ss = np.random.SeedSequence(seed, spawn_key=(MARCH_STREAM, sample, obj, tile))
    return int(ss.generate_state(1, dtype=np.uint64)[0])


@dataclass
class _TileSums:
    """What one run of tiles of one sample adds to its pixels: ``hits`` and
    ``sums`` (pass name -> (n, C)) over the run's pixels, the counters and
    the seconds spent marching and shading."""

    hits: np.ndarray
    sums: dict
    counts: dict
    march_time: float


def _render_tiles(scene, camera, names, seed, march_args, shading, holdouts, pieces):
    """March the runs of tiles ``pieces`` (a list of ``(px, py, sample, tile,
    starts)``: jittered pixel positions of consecutive tiles from ``tile`` on,
    of one sample, and None or per field the ``pixel_starts`` of their
    pixels, which raise the rays' ``t_min``) against the ``scene``, shade
    them when ``shading`` is given, and return one ``_TileSums`` per piece; a
    ray whose nearest hit is on a field of ``holdouts`` counts as a miss.

    The rays of all pieces are marched together, and with a shading their
    secondary rays are traced together, stage by stage: each tile keeps its
    own random streams (``Scene.intersect``) and each run its own shading
    streams (``integrator.shade_rays``), so the result is that of rendering
    the pieces one by one, and the marcher's per-step cost is shared by
    more rays."""
    rays = [camera.rays(px, py) for px, py, _, _, _ in pieces]
    origins, directions, t_min, t_max = (np.concatenate(parts) for parts in zip(*rays))
    sizes = [r[0].shape[0] for r in rays]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    bounds, tile_of = [], []
    for (_, _, sample, tile, _), lo, size in zip(pieces, offsets, sizes):
        for j, c in enumerate(range(0, size, RAYS_PER_TILE)):
            bounds.append((lo + c, lo + min(c + RAYS_PER_TILE, size)))
            tile_of.append((sample, tile + j))
    ray_starts = None
    if any(piece[4] is not None for piece in pieces):
        ray_starts = [np.concatenate([np.full(size, -np.inf) if piece[4] is None else piece[4][k]
                                      for piece, size in zip(pieces, sizes)])
                      for k in range(len(scene.fields))]
    hits, gp_samples, march_time = scene.intersect(
        origins, directions, t_min, t_max, bounds=bounds, starts=ray_starts,
        seed_of=lambda k, i: _tile_seed(seed, tile_of[i][0], k, tile_of[i][1]),
        keep_memory=shading is not None and shading.needs_memory, **march_args)
    radiance, shading_counts = None, [{} for _ in pieces]
    if shading is not None:
        start = time.perf_counter()
        secondary_args = {k: v for k, v in march_args.items() if k != "normals"}
        runs = [((seed, sample, tile), size) for (_, _, sample, tile, _), size in zip(pieces, sizes)]
        radiance, secondary, shading_counts = shade_rays(
            scene.fields, shading, origins, directions, hits, runs, secondary_args)
        march_time += time.perf_counter() - start
        gp_samples = gp_samples + secondary
    sums = []
    for lo, size, counts in zip(offsets, sizes, shading_counts):
        rows = slice(lo, lo + size)
        share = march_time * size / offsets[-1]
        sums.append(_piece_sums(camera, names, holdouts, directions[rows], hits.rows(rows),
                                gp_samples[rows], None if radiance is None else radiance[rows],
                                counts, share))
    return sums


def _piece_sums(camera, names, holdouts, directions, hits, gp_samples, radiance, shading_counts,
                march_time):
    """The ``_TileSums`` of one piece's rays from their nearest ``hits``, their
    radiance (None without a shading) and the counters of their shading."""
    n = directions.shape[0]
    counts = {key: sum(int(np.count_nonzero(getattr(r, key))) for r in hits.results)
              for key in ("culled", "truncated", "pruned")}
    counts.update(shading_counts)
    hit = hits.hit & ~np.isin(hits.obj, list(holdouts))
    position = np.where(hit[:, None], hits.position, 0.0)
    depth = np.zeros(n)
    if "Depth" in names:
        depth[hit] = camera.planar_depth(position[hit])
    normal = np.where(hit[:, None], hits.normal, 0.0)
    if "Normal" in names:
        # As Cycles' Normal pass: a back-facing hit (grad f . d > 0, from a ray
        # starting inside the object) reports the normal turned to face the ray.
        back = np.einsum("ij,ij->i", normal, directions) > 0.0
        normal = np.where(back[:, None], -normal, normal)
    values = RayValues(hit, depth, position, normal, gp_samples, radiance)
    counts["rays"] = n
    counts["hits"] = int(np.count_nonzero(hit))
    counts["gp_samples"] = int(gp_samples.sum())
    counts["inconsistent_normals"] = int(np.count_nonzero(hits.inconsistent & hit))
    return _TileSums(hit.astype(np.float64), ray_sums(names, values), counts, march_time)


def _pieces(camera, seed, batches, tiles, tile_size, starts_of=None):
    """The ``_render_tiles`` pieces of ``batches`` (lists of (sample, tile) units, in
    order): the jitter of each sample is drawn once, when its first unit comes,
    and the starts of a tile's pixels (``starts_of(pixels)``, when given) for
    the samples from ``PIXEL_STARTS_FROM`` on, when the first of them comes, as
    the workers march the pieces before it."""
    jitter_sample = None
    starts = {}
    for batch in batches:
        pieces = []
        for s, t in batch:
            if jitter_sample != s:
                px, py = camera.pixel_samples(1, seed, first_sample=s)
                jitter_sample, px, py = s, px.reshape(-1), py.reshape(-1)
            tile = tiles[t]
            walked = starts_of is not None and s >= PIXEL_STARTS_FROM
            if walked and t not in starts:
                starts[t] = starts_of(np.arange(tile.start, tile.stop))
            pieces.append((px[tile], py[tile], s, t * tile_size // RAYS_PER_TILE,
                           starts[t] if walked else None))
        yield pieces


def _pixel_starts(camera, fields, eta, floor_fraction, pixels):
    return [pixel_starts(camera, field, eta, floor_fraction, pixels) for field in fields]


def _starts_of(camera, fields, march_args):
    """``_pieces``'s ``starts_of`` for a render with ``march_args``: the pixel
    starts of every field for an adaptive render, None for a uniform one."""
    if march_args.get("method", "adaptive") != "adaptive":
        return None
    return functools.partial(_pixel_starts, camera, fields, march_args["eta"],
                             march_args.get("floor_fraction", DEFAULT_FLOOR_FRACTION))


def _block_counts(blocks, count_keys):
    """The counters summed over the films of ``blocks``."""
    counts = dict.fromkeys(count_keys, 0)
    for _, film in blocks:
        for key, value in film.counts.items():
            counts[key] += value
    return counts


def _folded_passes(blocks, n_pixels, names, samples_done, height, width):
    return fold(blocks, n_pixels, names).passes(samples_done, height, width)


def _batches(sample_range, tiles, max_rays):
    """Consecutive (sample, tile) units of the samples ``range(*sample_range)``,
    grouped into lists of at most ``max_rays`` rays."""
    batch, rays = [], 0
    for s in range(*sample_range):
        for t, tile in enumerate(tiles):
            size = tile.stop - tile.start
            if batch and rays + size > max_rays:
                yield batch
                batch, rays = [], 0
            batch.append((s, t))
            rays += size
    yield batch


def render_passes(fields, camera, samples=16, passes=("Alpha", "Depth", "Normal"),
                  method="adaptive", eta=1e-3, n_steps=32, n_max=None, seed=0, progress=None,
                  max_rays_per_batch=None, memory_limit=DEFAULT_MEMORY_LIMIT,
                  march_options=None, shading=None, workers=1, on_sample=None,
                  should_stop=None, holdouts=(), sample_range=None, executor=None,
                  on_piece=None):
    """Render ``passes`` of the GPIS objects ``fields`` seen by ``camera``.

    ``samples`` camera samples per pixel (each a jittered ray); ``method``,
    ``eta``, ``n_steps``, ``n_max`` go to ``gpis_addon.marching.march`` (normals
    are only sampled when the Normal pass is asked for); ``march_options``
    is a dict of further ``march`` keywords among ``MARCH_OPTIONS``
    (``floor_fraction``, ...). The Combined and CombinedError passes need
    ``shading`` (a ``gpis_addon.render.integrator.Shading`` with one material per
    field): lights, world, bounces and memory model. Work is done in
    batches of whole tiles of at most ``max_rays_per_batch`` rays (at least
    ``RAYS_PER_TILE``, or one run of ``SHADING_TILES`` tiles with a shaded
    pass; None is ``MAX_RAYS_PER_BATCH``, or ``shaded_rays_per_batch(workers)``
    with a shaded pass); after each batch ``progress(fraction_done)`` is
    called, and if it returns ``False`` the render stops and returns the
    passes of the camera samples finished by then (an unfinished sample is
    dropped; ``cancelled`` is then True). ``should_stop()`` (no argument, True
    to stop) stops the same way but is asked before every tile and, in
    process, before every step of the adaptive march (every 0.25 s while
    worker processes march; they are then terminated), so a stop does not
    wait for the end of a batch, nor of a tile. A render whose estimated memory
    (``estimated_memory``) exceeds ``memory_limit`` bytes is refused.
    ``workers`` processes march the runs of tiles side by side
    (``gpis_addon.workers``); the passes do not depend on it. An
    ``executor`` (a ``concurrent.futures.Executor`` or a Dask
    ``distributed`` client) runs the runs of tiles instead of the worker
    processes, with the same passes (``workers`` then only sizes the memory
    estimate); a cancel cancels its pieces not finished.
    ``on_piece(done, total)`` is called as each piece (one tile of one sample, the
    unit the workers or the executor run) is added to the
    passes, with the pieces added so far and those of the whole render:
    ``done`` goes 1, 2, ..., ``total`` unless the render stops.
    ``sample_range = (start, stop)`` with ``0 <= start < stop <= samples``
    renders samples ``start`` to ``stop - 1`` of the ``samples`` only (the
    passes are then their means; ``samples_done`` counts them) and fills
    ``sums.identity`` (seed, settings, scene hash) for a part file.
    ``on_sample(samples_done, counts, passes)`` is called whenever a camera
    sample of every pixel is finished, with the counters of ``stats`` so far
    and ``passes()``, which returns (during the call) the passes of the
    ``samples_done`` samples: since sample ``k`` does not depend on how many
    follow, they equal those of ``render_passes(..., samples=samples_done)``
    (with a ``sample_range``: of ``sample_range=(start, start + samples_done)``).
    ``holdouts`` are the indices of fields that only hide the others: a ray
    whose nearest hit is on one of them counts as a miss in every pass (no
    coverage, Depth, Normal or Position, and no radiance in Combined: they
    are shaded black, so they absorb light and cast shadows); their GP
    samples count in Samples and ``gp_samples``.
    Returns a ``RenderResult``; see the module docstring for the passes and
    for how the result is made independent of the batch size.
    """
    start = time.perf_counter()
    scene = Scene(fields)
    fields = scene.fields
    if not isinstance(camera, Camera):
        raise validation.ArgumentError(f"camera must be a gpis_addon Camera, got {type(camera).__name__}")
    names = checked_passes(passes)
    samples = validation.positive_int("samples", samples)
    given_range = sample_range is not None
    sample_range = _checked_sample_range(sample_range, samples)
    n_range = sample_range[1] - sample_range[0]
    seed = validation.positive_int("seed", seed, minimum=0)
    if max_rays_per_batch is not None:
        max_rays_per_batch = validation.positive_int("max_rays_per_batch", max_rays_per_batch,
                                                     minimum=RAYS_PER_TILE)
    if progress is not None and not callable(progress):
        raise validation.ArgumentError("progress must be a callable or None")
    if on_sample is not None and not callable(on_sample):
        raise validation.ArgumentError("on_sample must be a callable or None")
    if should_stop is not None and not callable(should_stop):
        raise validation.ArgumentError("should_stop must be a callable or None")
    if on_piece is not None and not callable(on_piece):
        raise validation.ArgumentError("on_piece must be a callable or None")
    limit = validation.positive_scalar("memory_limit", memory_limit)
    workers = workers_module.effective_workers(workers)
    uniform = method == "uniform"
    needed = estimated_memory(camera, names, len(fields), workers, sample_range,
                              max_rays_per_batch, n_steps=n_steps if uniform else None)
    if needed > limit:
        raise validation.ArgumentError(
            f"camera: a {camera.width} x {camera.height} render of {', '.join(names)}"
            f"{f' with uniform N = {n_steps}' if uniform else ''} needs "
            f"about {needed / 2**30:.1f} GiB, more than memory_limit = {limit / 2**30:.1f} GiB; "
            f"lower the resolution percentage{', N' if uniform else ''}, render fewer passes or "
            "use fewer processes (from Python, memory_limit may also be raised)")
    holdouts = _checked_holdouts(holdouts, len(fields))
    shading = _checked_shading(shading, names, fields)
    for k, field in enumerate(fields):
        if np.isfinite(field.kernel.curvature):
            continue
        if method == "adaptive":
            check_adaptive_kernel(field.kernel, f"fields[{k}]: ")
        if "Normal" in names or shading is not None:
            raise validation.ArgumentError(
                f"fields[{k}]: kernel {field.kernel.name} has non-differentiable paths, so no "
                "normals: the Normal pass and shading are not available; render Alpha and Depth")
    if shading is not None and holdouts:
        shading = replace(shading, materials=[
            Material((0.0, 0.0, 0.0)) if k in holdouts else m
            for k, m in enumerate(shading.materials)])
    march_args = dict(method=method, eta=eta, n_steps=n_steps, n_max=n_max,
                      normals="Normal" in names or shading is not None)
    march_args.update(_checked_march_options(march_options))
    extra_counts = shading.count_keys if shading is not None else ()

    H, W = camera.height, camera.width
    n_pixels = H * W
    tile_size = _tile_size(shading is not None)
    tiles = [slice(lo, min(lo + tile_size, n_pixels)) for lo in range(0, n_pixels, tile_size)]
    count_keys = COUNT_KEYS + tuple(extra_counts)
    # the scene as given, before the render builds anything on first use
    scene_hash = fingerprint(fields, camera, shading) if given_range else None
    stack = BlockStack()
    current = Film(n_pixels, names, count_keys)
    samples_done = 0
    march_time = 0.0
    march_calls = 0
    cancelled = False
    rays_done = 0
    batches = list(_batches(sample_range, tiles,
                            _rays_per_batch(max_rays_per_batch, shading is not None, workers)))
    units = [unit for batch in batches for unit in batch]
    batch_ends = set(np.cumsum([len(batch) for batch in batches]) - 1)
    # No more processes than pieces: a small render on many processes starts few.
    map_workers = max(1, min(workers, len(batches)))
    if should_stop is not None and map_workers == 1 and executor is None:
        march_args["should_stop"] = should_stop  # stops inside a tile's march, in this process
    task = functools.partial(_render_tiles, scene, camera, names, seed, march_args, shading,
                             holdouts)
    pieces = _pieces(camera, seed, batches, tiles, tile_size, _starts_of(camera, fields, march_args))
    results = workers_module.ordered_map(task, pieces, map_workers,
                                         should_stop=should_stop, executor=executor)
    try:
        per_unit = (tile_sums for batch_sums in results for tile_sums in batch_sums)
        for u, ((s, t), tile_sums) in enumerate(zip(units, per_unit)):
            tile = tiles[t]
            current.add_tile(tile, tile_sums.hits, tile_sums.sums, tile_sums.counts)
            march_time += tile_sums.march_time
            march_calls += len(fields) * -(-(tile.stop - tile.start) // RAYS_PER_TILE)
            rays_done += tile.stop - tile.start
            if on_piece is not None:
                on_piece(u + 1, len(units))
            if t == len(tiles) - 1:
                stack.push(s, current)
                current = Film(n_pixels, names, count_keys)
                samples_done += 1
                if on_sample is not None:
                    on_sample(samples_done, _block_counts(stack.blocks, count_keys),
                              functools.partial(_folded_passes, stack.blocks, n_pixels, names,
                                                samples_done, H, W))
            if u in batch_ends and progress is not None and u < len(units) - 1 \
                    and progress(rays_done / (n_range * n_pixels)) is False:
                cancelled = True
                break
        else:
            if progress is not None:
                progress(1.0)
    except workers_module.Stopped:
        cancelled = True
    finally:
        results.close()

    total = fold(stack.blocks, n_pixels, names, count_keys)
    stats = dict(total.counts)
    stats.update(discarded_rays=current.counts["rays"], march_calls=march_calls,
                 march_time=march_time,
                 workers=map_workers if executor is None else workers_module.executor_slots(executor),
                 wall_time=time.perf_counter() - start)
    identity = {}
    if given_range:
        identity = {"gpis/part": PART_FORMAT, "gpis/samples_total": samples,
                    "gpis/seed": str(seed), "gpis/settings": _settings_text(march_args, holdouts),
                    "gpis/scene": scene_hash,
                    "gpis/passes": ",".join(names), "gpis/size": f"{W}x{H}"}
    done = (sample_range[0], sample_range[0] + samples_done)
    return RenderResult(passes=total.passes(samples_done, H, W),
                        samples_done=samples_done, cancelled=cancelled, stats=stats,
                        sums=PartSums(stack.blocks, done, samples, identity))
