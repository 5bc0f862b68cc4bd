"""Error against run time (``python -m gpis_addon.study --scene volumetric``: ``command_line``).

The study renders a **reference** of the expected image, then every method
and setting (adaptive at several ``eta``, uniform at several ``N``) at
increasing samples per pixel, recording wall time, GP samples and the mean
squared error against the reference, and compares the methods at equal time.

Passes. The study measures ``Combined`` when ``render_passes`` offers it
(``gpis_addon.render.passes.PASSES``) and a ``shading`` (lights and materials) is
given, otherwise ``Alpha`` and ``Depth``:

- Alpha and Combined: averaged over all camera samples of a pixel; the
  MSE is the mean over all pixels of ``(x - x_ref)^2`` (for Combined: of
  its mean over the R, G, B channels of premultiplied linear radiance).
- Depth: averaged over the samples that hit; the MSE is the mean of
  ``(d - d_ref)^2`` over the pixels where the render has a hit and at
  least two of the reference's batches have one (so that the reference's
  noise can be estimated there); ``depth_pixels`` counts them.

Reference. ``reference_batches = K`` independent renders (different seeds)
of ``reference_batch_samples`` samples each with a conservative marcher:
by default adaptive with ``reference_eta``, step floor
``reference_floor_fraction`` and exact conditioning. The reference is
their weighted mean ``x = sum_b w_b x_b / sum_b w_b`` (weights: samples for
Alpha and Combined, hits for Depth) and its per-pixel variance the
linearised estimate ``v = K'/(K'-1) sum_b w_b^2 (x_b - x)^2 / (sum_b w_b)^2``
over the ``K'`` batches with ``w_b > 0`` (for Alpha: the batch variance over
``K``). A render independent of the reference has
``E MSE(render, ref) = MSE(render, truth) + mean(v)``, so every row reports
the raw MSE and the corrected ``raw - mean(v)`` (an unbiased estimate of
the error against the truth if the reference is unbiased; it can come out
negative when the render's error is below the reference's noise).

The reference is checked on a crop of the image (where its variance in the
first pass is largest) against the other conservative marcher, by default
a dense uniform run (``dense_n_steps`` jointly drawn points per segment of
``dense_n_steps * dense_spacing`` lengthscales, culling band at
``reference_eta``), itself rendered in batches: the crop MSE between the
two is reported with the expected noise ``mean(v_ref + v_check)``, their
difference (the squared bias between the two marchers) and its z-score.
A large z says the two conservative marchers disagree, and then the MSE of
the rows measures the distance to the reference, not to the truth;
``reference_method="uniform"`` swaps the roles.

Sample counts. A setting's rows at ``sample_counts = (1, 2, 4, ...)`` are
nested: the samples are rendered in chunks (1, 1, 2, 4, ...) with their own
seeds and merged exactly (weights as above), and the time and GP samples of a
row are those of its chunks. The chunks of all settings are interleaved
(chunk 1 of every setting, then chunk 2, ...), so that a change of machine
load affects all settings alike and a stopped study has rows for all.

Equal time. Each setting's curve of log-MSE against log-time is
interpolated linearly between its rows, without extrapolation; at a time
budget the best setting of a method is the one of lowest interpolated MSE
among the curves that cover the budget, and the ratio reported is
``uniform_over_adaptive = MSE(best uniform) / MSE(best adaptive)`` (how many
times lower adaptive's MSE is). It is computed on the raw and on the
corrected MSE (corrected points <= 0 are left out of the curve). Default
budgets: ``n_budgets`` log-spaced times across the span both methods cover.
Rows record wall time and CPU time; the ratios are given on both clocks,
``clock`` chooses the one of the plot and the headline. CPU time is that of
the thread that renders (``time.thread_time``): a render without an executor
runs in it, and the process's other threads are either someone else's (a
Blender session's interface) or OpenBLAS's helpers, which in these renders
only spin after a BLAS call, waiting for the next one (on an idle core
that doubled the process's CPU time of some renders without making them
faster). With an executor the renders' pieces run elsewhere, and CPU time
is that of this process.

Outputs (``gpis_addon.study.outputs.write_outputs``): ``study.csv`` (one
row per setting and sample count), ``ratios.csv``, ``summary.md`` and, when
matplotlib is installed, ``study.png`` (log-log MSE against time, one curve
per setting).
"""

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .. import validation
from ..render import passes as render
from ..marching.march import MAX_SAMPLES
from ..render.camera import Camera
from .statistics import (
    MIN_BATCHES,
    SAMPLE_AVERAGED,
    curves_of,
    default_budgets,
    equal_time_ratios,
    squared_error_mse,
    weighted_mean_and_variance,
)

STUDY_STREAM = 2  # SeedSequence spawn-key tag of the study's render seeds
CLOCKS = ("wall", "cpu")
REFERENCE_METHODS = ("adaptive", "uniform")
_REFERENCE, _DENSE, _SETTING = 0, 1, 2


def study_passes(shaded):
    """``("Combined",)`` if ``shaded``, else ``("Alpha", "Depth")``."""
    return ("Combined",) if shaded else ("Alpha", "Depth")


def _measured(result, name):
    """A pass's measured channels: R, G, B of Combined, all of the others."""
    value = result.passes[name]
    return value[..., :3] if name == "Combined" else value


def _rendered_passes(passes):
    """Depth needs Alpha: the hit counts that weight it come from Alpha."""
    return tuple(dict.fromkeys((("Alpha",) if "Depth" in passes else ()) + tuple(passes)))


@dataclass(frozen=True)
class Setting:
    """A method and its parameter: ``eta`` (adaptive) or ``N`` (uniform and
    published), and for these the segment length in lengthscales (None: one
    segment over the band)."""

    method: str
    value: float
    segment: float = None

    @property
    def label(self):
        if self.method == "adaptive":
            return f"adaptive eta={self.value:g}"
        segment = "" if self.segment is None else f" seg={self.segment:g}l"
        return f"{self.method} N={int(self.value)}{segment}"


def _sequence(name, values, check, distinct=True):
    if isinstance(values, (str, bytes)):
        raise validation.ArgumentError(f"{name} must be a sequence, got the string {values!r}")
    try:
        items = list(values)
    except TypeError:
        raise validation.ArgumentError(f"{name} must be a sequence, got {values!r}") from None
    values = tuple(check(f"{name}[{k}]", v) for k, v in enumerate(items))
    if distinct and len(set(values)) < len(values):
        raise validation.ArgumentError(f"{name} holds a value twice, got {list(values)}: each is a "
                                       "setting of the study")
    return values


@dataclass(frozen=True)
class StudyOptions:
    """What the study renders; see the module docstring for each step.

    ``sample_counts`` strictly increasing samples per pixel of the rows;
    ``etas`` / ``n_steps`` the adaptive / uniform settings (either may be
    empty, not both); ``segment_lengths`` (in lengthscales) adds, for each
    of them, uniform settings with segments of that length besides the one
    segment over the band, so that the best uniform setting is the best
    ``N`` and segment length; ``published_n_steps`` runs the published
    baseline (fixed segments of ``published_segment`` lengthscales from the
    ray's start, no band clipping) at those ``N``;
    ``uniform_eta`` the culling band of the uniform
    settings (the renderer's default); ``n_max`` goes to every march;
    ``crop_size = 0`` skips the dense cross-check; ``budgets`` (seconds) or
    ``n_budgets`` log-spaced defaults; ``reference_method`` "adaptive" (the
    conservative adaptive reference, checked on the crop by the dense
    uniform run) or "uniform" (the roles swapped); ``clock`` the time of the curves and
    ratios: "wall" (elapsed) or "cpu" (CPU time of the thread that renders,
    see the module docstring, which other programs sharing the machine do
    not inflate).
    """

    sample_counts: tuple = (1, 2, 4, 8, 16)
    etas: tuple = (1e-1, 1e-2, 1e-3, 1e-4)
    n_steps: tuple = (8, 16, 32, 64)
    segment_lengths: tuple = ()
    published_n_steps: tuple = ()
    published_segment: float = 4.0
    uniform_eta: float = 1e-3
    n_max: object = None
    reference_batches: int = 8
    reference_batch_samples: int = 16
    reference_eta: float = 1e-6
    reference_floor_fraction: float = 1.0 / 200.0
    reference_method: str = "adaptive"
    crop_size: int = 16
    dense_batches: int = 4
    dense_batch_samples: int = 8
    dense_n_steps: int = 64
    dense_spacing: float = 1.0 / 16.0
    budgets: object = None
    n_budgets: int = 4
    clock: str = "wall"
    seed: int = 0

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        counts = _sequence("sample_counts", self.sample_counts, validation.positive_int, distinct=False)
        if not counts:
            raise validation.ArgumentError("sample_counts must hold at least one sample count")
        if any(b <= a for a, b in zip(counts, counts[1:])):
            raise validation.ArgumentError(f"sample_counts must be strictly increasing, got {list(counts)}")
        put("sample_counts", counts)
        put("etas", _sequence("etas", self.etas, validation.open_unit_interval))
        put("n_steps", _sequence("n_steps", self.n_steps,
                                 lambda n, v: validation.positive_int(n, v, minimum=2)))
        if not self.etas and not self.n_steps:
            raise validation.ArgumentError("etas and n_steps are both empty: the study needs a setting")
        put("segment_lengths", _sequence("segment_lengths", self.segment_lengths,
                                         validation.positive_scalar))
        put("published_n_steps", _sequence("published_n_steps", self.published_n_steps,
                                           lambda n, v: validation.positive_int(n, v, minimum=2)))
        put("published_segment", validation.positive_scalar("published_segment",
                                                            self.published_segment))
        put("uniform_eta", validation.open_unit_interval("uniform_eta", self.uniform_eta))
        if self.n_max is not None:
            put("n_max", validation.positive_int("n_max", self.n_max, minimum=2))
        put("reference_batches", validation.positive_int(
            "reference_batches", self.reference_batches, minimum=MIN_BATCHES))
        put("reference_batch_samples", validation.positive_int(
            "reference_batch_samples", self.reference_batch_samples))
        put("reference_eta", validation.open_unit_interval("reference_eta", self.reference_eta))
        put("reference_floor_fraction", validation.open_unit_interval(
            "reference_floor_fraction", self.reference_floor_fraction))
        put("crop_size", validation.positive_int("crop_size", self.crop_size, minimum=0))
        put("dense_batches", validation.positive_int("dense_batches", self.dense_batches,
                                                     minimum=MIN_BATCHES))
        put("dense_batch_samples", validation.positive_int("dense_batch_samples",
                                                           self.dense_batch_samples))
        put("dense_n_steps", validation.positive_int("dense_n_steps", self.dense_n_steps,
                                                     minimum=2))
        put("dense_spacing", validation.positive_scalar("dense_spacing", self.dense_spacing))
        if self.budgets is not None:
            budgets = _sequence("budgets", self.budgets, validation.positive_scalar)
            if not budgets:
                raise validation.ArgumentError("budgets must hold at least one time, or be None")
            put("budgets", tuple(sorted(budgets)))
        put("n_budgets", validation.positive_int("n_budgets", self.n_budgets))
        if self.reference_method not in REFERENCE_METHODS:
            raise validation.ArgumentError(f"reference_method must be one of {', '.join(REFERENCE_METHODS)}, "
                             f"got {self.reference_method!r}")
        if self.clock not in CLOCKS:
            raise validation.ArgumentError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        put("seed", validation.positive_int("seed", self.seed, minimum=0))

    @property
    def settings(self):
        return ([Setting("adaptive", eta) for eta in self.etas]
                + [Setting("uniform", n) for n in self.n_steps]
                + [Setting("uniform", n, s) for s in self.segment_lengths for n in self.n_steps]
                + [Setting("published", n, self.published_segment)
                   for n in self.published_n_steps])

    def conservative_marchers(self, fields):
        """``(label, render keywords)`` of the reference and of the crop's check.

        Conservative adaptive: ``reference_eta``, step floor
        ``reference_floor_fraction``, exact conditioning. Dense uniform:
        ``dense_n_steps`` points per segment at ``dense_spacing`` times the
        smallest lengthscale, culling band at ``reference_eta``.
        """
        adaptive = (f"adaptive eta={self.reference_eta:g}, floor "
                    f"{self.reference_floor_fraction:g} l",
                    dict(method="adaptive", eta=self.reference_eta, n_max=0,
                         march_options=dict(floor_fraction=self.reference_floor_fraction)))
        spacing = self.dense_spacing * min(f.kernel.min_lengthscale for f in fields)
        uniform = (f"dense uniform N={self.dense_n_steps}, spacing {spacing:.3g} "
                   f"({self.dense_spacing:g} l)",
                   dict(method="uniform", eta=self.reference_eta, n_steps=self.dense_n_steps,
                        n_max=None, march_options=dict(segment_length=self.dense_n_steps
                                                       * spacing)))
        return (adaptive, uniform) if self.reference_method == "adaptive" else (uniform, adaptive)

    def march_kwargs(self, setting, fields):
        if setting.method == "adaptive":
            return dict(method="adaptive", eta=setting.value, n_max=self.n_max)
        kwargs = dict(method="uniform", eta=self.uniform_eta, n_steps=int(setting.value),
                      n_max=self.n_max)
        options = {}
        if setting.segment is not None:
            lengthscale = min(f.kernel.min_lengthscale for f in fields)
            options["segment_length"] = setting.segment * lengthscale
        if setting.method == "published":
            options["band_clip"] = False
        if options:
            kwargs["march_options"] = options
        return kwargs


@dataclass
class StudyResult:
    """``rows`` (dicts, the CSV table), ``ratios`` (dicts), ``reference`` and
    ``crop`` (dicts; ``crop`` None when skipped or stopped), ``passes``
    measured, ``clock`` of the ratios, ``cancelled`` and ``wall_time``.
    """

    passes: tuple
    rows: list = field(default_factory=list)
    ratios: list = field(default_factory=list)
    reference: dict = field(default_factory=dict)
    crop: object = None
    cancelled: bool = False
    wall_time: float = 0.0
    title: str = ""
    clock: str = "wall"


# ------------------------------------------------------------------- cameras

def resized_camera(camera, longest_side):
    """``camera`` rendering ``longest_side`` pixels along its longer image side.

    The view is unchanged: the image keeps its aspect (to the nearest pixel)
    and its pixels are scaled; the percentage becomes 100.
    """
    longest_side = validation.positive_int("longest_side", longest_side)
    scale = longest_side / max(camera.width, camera.height)
    return replace(camera, resolution_x=max(1, round(camera.width * scale)),
                   resolution_y=max(1, round(camera.height * scale)), resolution_percentage=100)


def crop_camera(camera, x0, y0, width, height):
    """Camera whose pixel ``(i, j)`` is pixel ``(x0 + i, y0 + j)`` of ``camera``.

    Same pixel size and rays: the sensor fit is made explicit, the sensor (or
    ortho scale) scaled to the crop and the shift moved to the crop's centre.
    """
    W, H = camera.width, camera.height
    if not (0 <= x0 and 0 <= y0 and 1 <= width and 1 <= height and x0 + width <= W
            and y0 + height <= H):
        raise validation.ArgumentError(f"crop ({x0}, {y0}, {width}, {height}) is not inside the "
                         f"{W} x {H} image")
    ycor = camera.pixel_aspect_y / camera.pixel_aspect_x
    if camera.sensor_fit == "AUTO":
        horizontal = camera.pixel_aspect_x * W >= camera.pixel_aspect_y * H
    else:
        horizontal = camera.sensor_fit == "HORIZONTAL"
    viewfac, crop_viewfac = (W, width) if horizontal else (ycor * H, ycor * height)
    if camera.type == "ORTHO":
        extent = camera.ortho_scale
    else:
        sensor = camera.sensor_height if camera.sensor_fit == "VERTICAL" else camera.sensor_width
        extent = sensor / camera.lens
    crop_extent = extent / viewfac * crop_viewfac
    shift_x = (x0 - 0.5 * W + 0.5 * width + camera.shift_x * viewfac) / crop_viewfac
    shift_y = ((y0 - 0.5 * H + 0.5 * height) * ycor + camera.shift_y * viewfac) / crop_viewfac
    lens = dict(ortho_scale=crop_extent) if camera.type == "ORTHO" else (
        dict(sensor_width=crop_extent * camera.lens) if horizontal
        else dict(sensor_height=crop_extent * camera.lens))
    return replace(camera, resolution_x=width, resolution_y=height, resolution_percentage=100,
                   sensor_fit="HORIZONTAL" if horizontal else "VERTICAL", shift_x=shift_x,
                   shift_y=shift_y, **lens)


def _crop_window(weight, size):
    """``(x0, y0, w, h)``: the ``size`` square (clipped to the image) holding the
    largest sum of ``weight`` (H, W), the first such in raster order."""
    H, W = weight.shape
    w, h = min(size, W), min(size, H)
    table = np.zeros((H + 1, W + 1))
    table[1:, 1:] = np.cumsum(np.cumsum(weight, axis=0), axis=1)
    sums = table[h:, w:] - table[:-h, w:] - table[h:, :-w] + table[:-h, :-w]
    y0, x0 = np.unravel_index(int(np.argmax(sums)), sums.shape)
    return int(x0), int(y0), w, h


# ------------------------------------------------------------------ the study

class _Merged:
    """Exact merge of renders of the same image: per pass, weights and sums."""

    def __init__(self, passes):
        self.passes = passes
        self.weights = {}
        self.sums = {}
        self.wall_time = 0.0
        self.cpu_time = 0.0
        self.gp_samples = 0
        self.samples = 0

    @staticmethod
    def weights_of(result, name):
        if name in SAMPLE_AVERAGED:
            return np.full(result.passes[name].shape[:2], float(result.samples_done))
        return np.rint(result.passes["Alpha"][..., 0].astype(np.float64)
                       * result.samples_done)  # hits

    def add(self, result):
        for name in self.passes:
            w = self.weights_of(result, name)
            x = np.where(w[..., None] > 0, _measured(result, name).astype(np.float64), 0.0)
            if name in self.weights:
                self.weights[name] += w
                self.sums[name] += w[..., None] * x
            else:
                self.weights[name] = w
                self.sums[name] = w[..., None] * x
        self.wall_time += result.stats["wall_time"]
        self.cpu_time += result.stats["cpu_time"]
        self.gp_samples += result.stats["gp_samples"]
        self.samples += result.samples_done

    def value(self, name):
        w = self.weights[name]
        return self.sums[name] / np.where(w > 0, w, 1.0)[..., None]


class _Batches:
    """Independent renders of one image, combined with their noise estimate."""

    def __init__(self, passes):
        self.passes = passes
        self.results = []

    def add(self, result):
        self.results.append(result)

    def __len__(self):
        return len(self.results)

    def combine(self):
        """Per pass ``(mean, variance, batches with weight)``."""
        out = {}
        for name in self.passes:
            values = np.stack([_measured(r, name).astype(np.float64) for r in self.results])
            weights = np.stack([_Merged.weights_of(r, name) for r in self.results])
            out[name] = weighted_mean_and_variance(values, weights)
        return out

    @property
    def wall_time(self):
        return sum(r.stats["wall_time"] for r in self.results)

    def stat(self, key):
        return sum(int(r.stats[key]) for r in self.results)


def _seed(base, role, *key):
    ss = np.random.SeedSequence(base, spawn_key=(STUDY_STREAM, role) + tuple(key))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def _errors(passes, rendered, reference):
    """Raw MSE, its standard error and corrected MSE per pass, for one render.

    ``rendered`` maps passes to ``(value, weight)``, ``reference`` to
    ``(mean, variance, batches)``.
    """
    out = {}
    for name in passes:
        value, weight = rendered[name]
        ref, var, batches = reference[name]
        mask = None if name in SAMPLE_AVERAGED else (weight > 0) & (batches >= MIN_BATCHES)
        mse, se, n = squared_error_mse(value, ref, mask)
        noise = None if n == 0 else float(var.mean() if mask is None else var[mask].mean())
        out[name] = dict(raw=mse, se=se, pixels=n, noise=noise,
                         corrected=None if mse is None else mse - noise)
    return out


class _Run:
    """Render calls with progress over the whole study and a stop flag."""

    def __init__(self, fields, progress, report, total_rays, render_kwargs):
        self.fields = fields
        self.render_kwargs = render_kwargs
        self.progress = progress
        self.report = report
        self.total_rays = float(total_rays)
        self.rays_done = 0.0
        self.stopped = False

    def say(self, text):
        if self.report is not None:
            self.report(text)

    def render(self, camera, samples, passes, seed, **kwargs):
        """A complete render, or None once stopped (a render under way keeps its
        finished samples only if they are all it was asked for)."""
        if self.stopped:
            return None
        rays = float(samples * camera.width * camera.height)
        cpu_clock = time.process_time if "executor" in self.render_kwargs else time.thread_time
        # Both clocks over the same interval, CPU inside wall, so that a row's
        # CPU time never exceeds its wall time.
        wall_start = time.perf_counter()
        cpu_start = cpu_clock()

        def inner(fraction):
            if self.progress is not None and \
                    self.progress((self.rays_done + fraction * rays) / self.total_rays) is False:
                self.stopped = True
            return not self.stopped

        result = render.render_passes(self.fields, camera, samples=samples, passes=passes,
                                      seed=seed, progress=inner, **self.render_kwargs,
                                      **kwargs)
        result.stats["cpu_time"] = cpu_clock() - cpu_start
        result.stats["wall_time"] = time.perf_counter() - wall_start
        self.rays_done += rays
        return None if result.cancelled else result


def _chunks(sample_counts):
    previous = 0
    for count in sample_counts:
        yield count, count - previous
        previous = count


# Pixels a study needs at least: its standard errors are taken over the pixels.
MIN_PIXELS = 16


def _checked_fields_and_camera(fields, camera):
    fields = render.checked_fields(fields)
    if not isinstance(camera, Camera):
        raise validation.ArgumentError(f"camera must be a gpis_addon Camera, got {type(camera).__name__}")
    if camera.width * camera.height < MIN_PIXELS:
        raise validation.ArgumentError(
            f"the study needs at least {MIN_PIXELS} pixels for its standard errors, got "
            f"{camera.width} x {camera.height}: raise the resolution")
    return fields


def run_study(fields, camera, options=None, progress=None, report=None, title="",
              shading=None, executor=None):
    """Run the study of the GPIS ``fields`` seen by ``camera``; returns a ``StudyResult``.

    ``options`` a ``StudyOptions`` (defaults when None); ``shading`` (a
    ``gpis_addon.render.integrator.Shading``) makes it measure the Combined pass
    when the renderer has it. ``progress(fraction)``
    is called as for ``render_passes``; when it returns False the study
    stops, keeping the rows measured (a study stopped before the reference
    has ``MIN_BATCHES`` batches has no rows). ``report(text)``
    receives a line per step. ``executor`` (a ``concurrent.futures.Executor``
    or a Dask client) runs the renders' pieces (``render_passes(executor=...)``).
    """
    start = time.perf_counter()
    fields = _checked_fields_and_camera(fields, camera)
    options = StudyOptions() if options is None else options
    if not isinstance(options, StudyOptions):
        raise validation.ArgumentError(f"options must be a StudyOptions, got {type(options).__name__}")
    if progress is not None and not callable(progress):
        raise validation.ArgumentError("progress must be a callable or None")
    passes = study_passes(shading is not None)
    rendered = _rendered_passes(passes)
    settings = options.settings
    _check_published_segments(settings, fields, camera)
    n_pixels = camera.width * camera.height
    crop = options.crop_size > 0
    total = n_pixels * (options.reference_batches * options.reference_batch_samples
                        + len(settings) * options.sample_counts[-1])
    if crop:
        total += options.crop_size**2 * options.dense_batches * options.dense_batch_samples
    render_kwargs = {} if passes != ("Combined",) else dict(shading=shading)
    if executor is not None:
        render_kwargs["executor"] = executor
    run = _Run(fields, progress, report, total, render_kwargs)
    result = StudyResult(passes=passes, title=title, clock=options.clock)

    reference_batches = _Batches(passes)
    (reference_label, reference_march), check = options.conservative_marchers(fields)
    for b in range(options.reference_batches):
        run.say(f"reference batch {b + 1}/{options.reference_batches}")
        r = run.render(camera, options.reference_batch_samples, rendered,
                       _seed(options.seed, _REFERENCE, b), **reference_march)
        if r is None:
            break
        reference_batches.add(r)
    if len(reference_batches) < MIN_BATCHES:
        return _finished(result, start, cancelled=True)
    reference = reference_batches.combine()
    result.reference = dict(
        marcher=reference_label, batches=len(reference_batches),
        samples=len(reference_batches) * options.reference_batch_samples,
        wall_time=reference_batches.wall_time,
        gp_samples=reference_batches.stat("gp_samples"),
        truncated=reference_batches.stat("truncated"), pruned=reference_batches.stat("pruned"),
        noise={name: float(v.mean()) for name, (_, v, _) in reference.items()},
        noise_se={name: float(v.std(ddof=1) / math.sqrt(v.size))
                  for name, (_, v, _) in reference.items()})

    if crop and not run.stopped:
        result.crop = _crop_check(run, camera, options, passes, rendered, reference, check)

    merged = {s.label: _Merged(passes) for s in settings}
    for c, (count, chunk) in enumerate(_chunks(options.sample_counts)):
        if run.stopped:
            break
        for k, s in enumerate(settings):
            run.say(f"{s.label}: {count} samples per pixel")
            r = run.render(camera, chunk, rendered, _seed(options.seed, _SETTING, k, c),
                           **options.march_kwargs(s, fields))
            if r is None:
                break
            m = merged[s.label]
            m.add(r)
            errors = _errors(passes, {n: (m.value(n), m.weights[n]) for n in passes}, reference)
            result.rows.append(_row(s, m, errors))
    result.ratios = _ratios(result.rows, passes, options)
    return _finished(result, start, cancelled=run.stopped)


def _check_published_segments(settings, fields, camera):
    """Refuse, before any render, a published baseline whose segments would cut
    a ray from ``clip_start`` to ``clip_end`` into more than ``MAX_SAMPLES`` GP samples."""
    lengthscale = min(f.kernel.min_lengthscale for f in fields)
    for s in settings:
        if s.method != "published":
            continue
        segments = math.ceil((camera.clip_end - camera.clip_start) / (s.segment * lengthscale))
        if segments * int(s.value) > MAX_SAMPLES:
            raise validation.ArgumentError(
                f"published_segment {s.segment:g} (lengthscales) cuts a ray from the camera's clip "
                f"start to its clip end into {segments} segments of {int(s.value)} points "
                f"({segments * int(s.value)} GP samples, above {MAX_SAMPLES}): lengthen the segment")


def _finished(result, start, cancelled):
    result.cancelled = cancelled
    result.wall_time = time.perf_counter() - start
    return result


def _crop_check(run, camera, options, passes, rendered, reference, check):
    """The reference against the other conservative marcher on a crop (None if stopped).

    Per pass: the crop MSE between the two, its standard error, the expected
    noise ``mean(v_ref + v_check)``, the excess (MSE - noise: the squared bias
    between the two) and ``z`` = excess / standard error.
    """
    label, check_march = check
    x0, y0, w, h = _crop_window(reference[passes[0]][1], options.crop_size)
    sub = crop_camera(camera, x0, y0, w, h)
    batches = _Batches(passes)
    for b in range(options.dense_batches):
        run.say(f"crop check batch {b + 1}/{options.dense_batches}")
        r = run.render(sub, options.dense_batch_samples, rendered,
                       _seed(options.seed, _DENSE, b), **check_march)
        if r is None:
            return None
        batches.add(r)
    dense = batches.combine()
    window = (slice(y0, y0 + h), slice(x0, x0 + w))
    out = dict(marcher=label, x0=x0, y0=y0, width=w, height=h,
               samples=len(batches) * options.dense_batch_samples,
               wall_time=batches.wall_time, passes={})
    for name in passes:
        ref, ref_var, ref_batches = (a[window] for a in reference[name])
        value, var, dense_batches = dense[name]
        mask = None if name in SAMPLE_AVERAGED else \
            (ref_batches >= MIN_BATCHES) & (dense_batches >= MIN_BATCHES)
        mse, se, n = squared_error_mse(value, ref, mask)
        both = ref_var + var
        noise = None if n == 0 else float(both.mean() if mask is None else both[mask].mean())
        excess = None if mse is None else mse - noise
        out["passes"][name] = dict(raw=mse, se=se, pixels=n, noise=noise, excess=excess,
                                   z=None if mse is None or not se > 0 else excess / se)
    return out


def _row(setting, merged, errors):
    row = dict(method=setting.method, setting=setting.label,
               eta=setting.value if setting.method == "adaptive" else "",
               n_steps=int(setting.value) if setting.method != "adaptive" else "",
               segment_lengthscales="" if setting.segment is None else setting.segment,
               samples=merged.samples, wall_time_s=merged.wall_time,
               cpu_time_s=merged.cpu_time, gp_samples=merged.gp_samples)
    for name, e in errors.items():
        key = name.lower()
        row[f"{key}_mse_raw"] = e["raw"]
        row[f"{key}_mse_se"] = e["se"]
        row[f"{key}_mse"] = e["corrected"]
        if name not in SAMPLE_AVERAGED:
            row[f"{key}_pixels"] = e["pixels"]
    return row


def _ratios(rows, passes, options):
    """Ratios on the options' clock first, then on the other one."""
    out = []
    for clock in sorted(CLOCKS, key=lambda c: c != options.clock):
        for name in passes:
            for kind in ("corrected", "raw"):
                curves = curves_of(rows, name, kind, clock)
                budgets = options.budgets or default_budgets(
                    curves["adaptive"], curves["uniform"], options.n_budgets)
                for r in equal_time_ratios(curves["adaptive"], curves["uniform"], budgets,
                                           curves.get("published")):
                    out.append(dict(pass_name=name, mse=kind, clock=clock, **r))
    return out
