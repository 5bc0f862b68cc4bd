"""The GPIS render engine: F12, Render Animation and the compositor.

``GPISRenderEngine.render(depsgraph)`` renders one frame of one view layer
through the same core as the ``gpis.render_passes`` operator
(``gpis_addon.render.passes.render_passes``): the scene is read from the
given depsgraph only (objects, camera and lights as evaluated at the frame,
so animated transforms and GPIS settings apply), the signed distance grids
are built, and the camera samples are marched in the render thread itself,
without any other thread touching Blender data.  After every finished
sample the passes of the samples so far are written into the Render Result,
so the Image Editor fills in progressively.  Esc (``test_break``) is checked
before each object's signed distance grid and after every tile of
``RAYS_PER_TILE`` rays (the smallest batch ``render_passes`` takes; one
tile per call keeps the wait short); it stops the render there, and the
finished samples stay in the Render Result.

The seed of frame ``n`` is :func:`frame_seed` of the scene's GPIS seed and
``n``: the frames of an animation are independent realizations, and a frame
rendered alone equals the same frame of the animation.

Passes of the Render Result (the compositor's Render Layers node shows them,
File Output nodes write them), by the view layer's toggles where Blender has
one and by the GPIS render settings otherwise:

- ``Combined`` (always): the shaded GPIS Combined pass when the GPIS
  *Combined* toggle is on, else the coverage ``a`` as premultiplied white
  ``(a, a, a, a)``; its alpha is the GPIS Alpha pass either way;
- ``Depth`` (*Z*), ``Normal``, ``Position``: the GPIS passes of those names;
- ``GPIS Samples`` (GPIS *Samples*), ``GPIS Combined Error`` (GPIS
  *Combined Error*).
"""

import time
from dataclasses import replace

import bpy
import numpy as np

from ..gpis_addon.render.passes import (
    BACKGROUND_DEPTH,
    PASS_CHANNELS,
    RAYS_PER_TILE,
    render_passes,
)
from .render_job import RenderJob, read_sdf_resolution
from .scene_lighting import read_shading
from .scene_reading import (
    SceneError,
    check_memory,
    read_camera,
    read_gpis_objects,
    read_render_options,
    read_workers,
)

ENGINE_ID = "GPIS"
# spawn_key stream of the frame seeds (render_passes keys its own streams
# under the seed it is given, so any constant works; this one names them).
FRAME_STREAM = 3
# Blender's frame numbers lie within +-1048574: mod 2^32 keeps them apart.
FRAME_MODULUS = 2**32
# Share of the progress bar taken by the signed distance grids.
SDF_SHARE = 0.1


def frame_seed(seed, frame):
    """The ``render_passes`` seed of frame ``frame`` for the scene seed ``seed``:
    31 bits of ``SeedSequence(seed, spawn_key=(FRAME_STREAM, frame mod 2^32))``,
    so different frames draw independent streams, and the seed fits the
    scene's Seed setting (a frame can be rendered again by the operator)."""
    ss = np.random.SeedSequence(int(seed), spawn_key=(FRAME_STREAM, int(frame) % FRAME_MODULUS))
    return int(ss.generate_state(1, dtype=np.uint32)[0] >> np.uint32(1))


class EnginePass:
    """A pass of the Render Result: Blender's name, channel ids and socket type,
    and the GPIS core pass it shows."""

    def __init__(self, name, chan_id, kind, core):
        self.name, self.chan_id, self.kind, self.core = name, chan_id, kind, core

    @property
    def channels(self):
        return len(self.chan_id)


COMBINED = EnginePass("Combined", "RGBA", "COLOR", "Combined")
# Passes after Combined: (pass, whether the scene and view layer ask for it).
OPTIONAL_PASSES = (
    (EnginePass("Depth", "Z", "VALUE", "Depth"), lambda settings, layer: layer.use_pass_z),
    (EnginePass("Normal", "XYZ", "VECTOR", "Normal"), lambda settings, layer: layer.use_pass_normal),
    (EnginePass("Position", "XYZ", "VECTOR", "Position"),
     lambda settings, layer: layer.use_pass_position),
    (EnginePass("GPIS Samples", "X", "VALUE", "Samples"),
     lambda settings, layer: settings.pass_samples),
    (EnginePass("GPIS Combined Error", "RGB", "COLOR", "CombinedError"),
     lambda settings, layer: settings.pass_combined_error),
)
# Passes Blender adds to a Render Result itself when the view layer asks for them.
BUILTIN_PASSES = frozenset({"Combined", "Depth", "Normal", "Position"})


def engine_passes(settings, view_layer):
    """The Render Result passes of ``view_layer`` with the GPIS render ``settings``."""
    return [COMBINED] + [p for p, wanted in OPTIONAL_PASSES if wanted(settings, view_layer)]


def core_passes(settings, view_layer):
    """The ``render_passes`` passes behind ``engine_passes``: Combined needs the
    shaded Combined pass when the GPIS Combined toggle is on, Alpha otherwise."""
    names = ["Combined" if settings.pass_combined else "Alpha"]
    names += [p.core for p in engine_passes(settings, view_layer)[1:]]
    return tuple(names)


def result_pixels(engine_pass, passes):
    """The (W*H, channels) float32 rows of ``engine_pass`` from the core ``passes``
    (row 0 at the bottom in both)."""
    if engine_pass is COMBINED and "Combined" not in passes:
        alpha = passes["Alpha"].reshape(-1, 1)
        return np.ascontiguousarray(np.repeat(alpha, 4, axis=1), dtype=np.float32)
    array = passes[engine_pass.core]
    assert array.shape[2] == PASS_CHANNELS[engine_pass.core] == engine_pass.channels
    return np.ascontiguousarray(array.reshape(-1, engine_pass.channels), dtype=np.float32)


def empty_passes(names, height, width):
    """The core passes ``names`` of zero samples, as ``render_passes`` gives them:
    zero, and ``BACKGROUND_DEPTH`` in Depth."""
    passes = {}
    for name in names:
        fill = BACKGROUND_DEPTH if name == "Depth" else 0.0
        passes[name] = np.full((height, width, PASS_CHANNELS[name]), fill, dtype=np.float32)
    return passes


def read_engine_job(depsgraph):
    """The ``RenderJob`` of the frame and view layer of ``depsgraph`` (SceneError on a
    problem): the readers of ``render_job.read_job`` on the evaluated scene, with the
    passes of the view layer and the seed of the frame, and no output file."""
    scene = depsgraph.scene_eval
    view_layer = depsgraph.view_layer
    settings = scene.gpis_render
    camera = read_camera(scene, depsgraph)
    options = read_render_options(settings, read_workers(scene))
    options = replace(options, passes=core_passes(settings, view_layer),
                      seed=frame_seed(options.seed, scene.frame_current))
    sdf_resolution = read_sdf_resolution(settings)
    objects = read_gpis_objects(scene, view_layer, depsgraph)
    check_memory(camera, options.passes, sdf_resolution, len(objects), options.workers)
    shading = None
    if settings.pass_combined or settings.pass_combined_error:
        shading = read_shading(scene, view_layer, depsgraph, objects)
    return RenderJob(camera, objects, options, sdf_resolution, None, shading)


def _duration(seconds):
    minutes, seconds = divmod(int(round(seconds)), 60)
    return f"{minutes:02d}:{seconds:02d}"


class FrameRender:
    """One frame of ``GPISRenderEngine.render``: builds the fields, renders, writes
    the passes into the Render Result after each finished sample and relays
    progress, statistics and Esc (``test_break``) to the engine."""

    def __init__(self, engine, job, result_passes, layer, frame):
        self.engine = engine
        self.job = job
        self.result_passes = result_passes
        self.layer = layer
        self.frame = frame
        self.march_start = None
        self.fraction = 0.0
        self.samples_done = 0
        self.gp_samples = 0

    def run(self):
        """The ``RenderResult`` of the frame, or None when stopped while building
        the fields (SceneError on a problem the core finds)."""
        job = self.job
        fields = []
        for k, obj in enumerate(job.objects):
            if not self._sdf_progress(k):
                return self._stopped_before_marching()
            fields += replace(job, objects=[obj]).build_fields()
        if not self._sdf_progress(len(job.objects)):
            return self._stopped_before_marching()
        self.march_start = time.perf_counter()
        try:
            result = render_passes(fields, job.camera, progress=self._progress,
                                   on_sample=self._on_sample, shading=job.shading,
                                   max_rays_per_batch=RAYS_PER_TILE,
                                   **job.options.as_kwargs())
        except ValueError as exc:  # the core names the offending argument
            raise SceneError(f"GPIS render: {exc}") from None
        if result.samples_done == 0 or result.samples_done != self.samples_done:
            self.write(result.passes)
        self.samples_done = result.samples_done
        self._show_stats("Stopped" if result.cancelled else "Done")
        return result

    def _stopped_before_marching(self):
        """Esc before the first ray: the passes of no sample (Blender needs a
        written Render Result to save or composite)."""
        camera = self.job.camera
        self.write(empty_passes(self.job.options.passes, camera.height, camera.width))
        self._show_stats("Stopped")
        return None

    def write(self, passes):
        """The core ``passes`` into the Render Result (one rectangle: the whole frame)."""
        camera = self.job.camera
        result = self.engine.begin_result(0, 0, camera.width, camera.height, layer=self.layer)
        try:
            render_layer = result.layers[0]
            for engine_pass in self.result_passes:
                render_layer.passes[engine_pass.name].rect = result_pixels(engine_pass, passes)
        finally:
            self.engine.end_result(result)

    def _show_stats(self, phase):
        self.engine.update_stats("GPIS", self.stats_text(phase))

    def stats_text(self, phase):
        """The statistics line: frame, phase, samples, GP samples/s, time left."""
        info = [f"Frame {self.frame}", phase,
                f"Sample {self.samples_done}/{self.job.options.samples}"]
        if self.march_start is not None and self.samples_done:
            elapsed = time.perf_counter() - self.march_start
            info.append(f"{self.gp_samples / max(elapsed, 1e-9):,.0f} GP samples/s")
            if 0.0 < self.fraction < 1.0:
                info.append(f"{_duration(elapsed * (1.0 - self.fraction) / self.fraction)} left")
        return " | ".join(info)

    def stopped(self):
        """Esc: Blender's ``test_break``."""
        return self.engine.test_break()

    def _sdf_progress(self, built):
        total = len(self.job.objects)
        self.engine.update_progress(SDF_SHARE * built / total)
        self._show_stats(f"Signed distance {built}/{total}")
        return not self.stopped()

    def _progress(self, fraction):
        self.fraction = fraction
        self.engine.update_progress(SDF_SHARE + (1.0 - SDF_SHARE) * fraction)
        self._show_stats("Marching")
        return not self.stopped()

    def _on_sample(self, samples_done, counts, passes):
        self.samples_done = samples_done
        self.gp_samples = counts["gp_samples"]
        self.write(passes())


class GPISRenderEngine(bpy.types.RenderEngine):
    """GPIS: Gaussian Process Implicit Surfaces rendered as expected images."""

    bl_idname = ENGINE_ID
    bl_label = "GPIS"
    bl_use_postprocess = True
    bl_use_preview = False

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)

    def update_render_passes(self, scene=None, renderlayer=None):
        for p in engine_passes(scene.gpis_render, renderlayer):
            self.register_pass(scene, renderlayer, p.name, p.channels, p.chan_id, p.kind)

    def render(self, depsgraph):
        scene = depsgraph.scene_eval
        layer = depsgraph.view_layer
        try:
            job = read_engine_job(depsgraph)
            if (job.camera.width, job.camera.height) != (self.resolution_x, self.resolution_y):
                raise SceneError(f"GPIS renders whole frames: {job.camera.width} x "
                                 f"{job.camera.height} pixels, but Blender asks for "
                                 f"{self.resolution_x} x {self.resolution_y} (turn off "
                                 "Render Region or Crop to Render Region)")
            result_passes = engine_passes(scene.gpis_render, layer)
            for p in result_passes:
                if p.name not in BUILTIN_PASSES:
                    self.add_pass(p.name, p.channels, p.chan_id, layer=layer.name)
            FrameRender(self, job, result_passes, layer.name, scene.frame_current).run()
        except SceneError as exc:
            self.report({"ERROR"}, str(exc))
        except Exception as exc:  # reported, not lost in Blender's log
            self.report({"ERROR"}, f"GPIS render failed: {exc!r}")


CLASSES = (GPISRenderEngine,)
