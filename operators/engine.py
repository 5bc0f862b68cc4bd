"""The GPIS render engine: F12, Render Animation and the compositor.

(Rendered viewport shading: ``engine_viewport``.)

``GPISRenderEngine.render(depsgraph)`` renders one frame of one view layer
through the same core as the ``gpis.render_passes`` operator
(``gpis_addon.render.passes.render_passes``): the scene is read from the
given depsgraph only (objects, camera and lights as evaluated at the frame,
so animated transforms and GPIS settings apply), the signed distance grids
are built, and the camera samples are marched in the render thread itself,
without any other thread touching Blender data.  After every finished
sample the passes of the samples so far are written into the Render Result,
so the Image Editor fills in progressively.  Esc (``test_break``) is checked
before each object's signed distance grid, between the pieces of its
band distances (``MeshSDF(progress=...)``), and while marching before
every step of the march (every 0.25 s while worker processes march, which
are then stopped: ``render_passes(should_stop=...)``); it stops the render
there, and the finished samples stay in the Render Result. The camera rays
are marched in ``progressive_rays_per_batch`` batches: as large as the
core's default, which shares the marcher's per-step cost among many tiles,
but no larger than one sample, so that each sample shows when it is done.

The seed of frame ``n`` is ``engine_job.frame_seed`` of the scene's GPIS seed and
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

from ..gpis_addon.render.passes import progressive_rays_per_batch, render_passes
from ..gpis_addon.validation import ArgumentError
from . import engine_viewport
from .engine_job import (BUILTIN_PASSES, ENGINE_ID, empty_passes, engine_passes, read_engine_job,
                         result_pixels)
from .render_job import MAX_RENDER_SECONDS, BuildStopped, result_warnings
from .scene_reading import SceneError

# Share of the progress bar taken by the signed distance grids.
SDF_SHARE = 0.1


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
        self.pieces = None  # (done, total) on a cluster

    def run(self):
        """The ``RenderResult`` of the frame, or None when stopped while building
        the fields (SceneError on a problem the core finds). With a Dask
        Scheduler the grids and the render run on its cluster."""
        if self.job.scheduler is not None:
            self._show_stats(f"Connecting to {self.job.scheduler}")
        with self.job.on_cluster():
            return self._run()

    def _run(self):
        job = self.job
        if not job.objects:
            camera = job.camera
            self.write(empty_passes(job.options.passes, camera.height, camera.width))
            self._show_stats("Done")
            return None
        fields = []
        for k, obj in enumerate(job.objects):
            if not self._sdf_progress(k):
                return self._stopped_before_marching()
            try:
                fields += replace(job, objects=[obj]).build_fields(
                    progress=lambda _: not self.stopped())
            except BuildStopped:
                return self._stopped_before_marching()
        if not self._sdf_progress(len(job.objects)):
            return self._stopped_before_marching()
        # F12 renders however long a frame takes (a final frame may take hours),
        # but says so when the estimate is above the operator's limit.
        cost = job.check_cost(fields, max_seconds=None)
        if cost.seconds > MAX_RENDER_SECONDS:
            self.engine.report({"WARNING"}, f"GPIS: this frame needs {cost.describe()} (the estimate "
                                            "errs on the long side); Esc stops it and keeps the "
                                            "samples finished")
        self.march_start = time.perf_counter()
        try:
            kwargs = job.render_kwargs()
            batch = progressive_rays_per_batch(job.camera, job.shading is not None, kwargs["workers"])
            result = render_passes(fields, job.camera, progress=self._progress, should_stop=self.stopped,
                                   on_sample=self._on_sample, max_rays_per_batch=batch,
                                   executor=job.executor,
                                   on_piece=self._on_piece if job.executor is not None else None,
                                   **kwargs)
        except ArgumentError as exc:  # the core names the offending argument
            raise SceneError(f"GPIS render: {exc}") from None
        if result.samples_done == 0 or result.samples_done != self.samples_done:
            self.write(result.passes)
        self.samples_done = result.samples_done
        for warning in result_warnings(result):
            self.engine.report({"WARNING"}, warning)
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
        """The core ``passes`` into the Render Result (one rectangle: the whole frame).

        Each pass's pixels go in with ``foreach_set`` from the flat float32
        array (assigning the (W*H, C) array to ``rect`` reads it value by
        value: 0.1 s per write of a 256 x 256 frame, against 2 ms)."""
        camera = self.job.camera
        result = self.engine.begin_result(0, 0, camera.width, camera.height, layer=self.layer)
        try:
            render_layer = result.layers[0]
            for engine_pass in self.result_passes:
                pixels = result_pixels(engine_pass, passes)
                render_layer.passes[engine_pass.name].rect.foreach_set(pixels.ravel())
        finally:
            self.engine.end_result(result)

    def _show_stats(self, phase):
        self.engine.update_stats("GPIS", self.stats_text(phase))

    def stats_text(self, phase):
        """The statistics line: frame, phase, samples, GP samples/s, time left."""
        info = [f"Frame {self.frame}", phase,
                f"Sample {self.samples_done}/{self.job.options.samples}"]
        if self.pieces is not None:
            info.append(f"Pieces {self.pieces[0]}/{self.pieces[1]} on the cluster")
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

    def _on_piece(self, done, total):
        self.pieces = (done, total)
        self._show_stats("Marching")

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
        self._viewport = None   # engine_viewport.ViewportSession of a 3D view
        self._texture = None    # engine_viewport.DrawnTexture last drawn

    def __del__(self):
        try:
            viewport = self._viewport
        except (AttributeError, ReferenceError):  # never set, or Blender's side is gone
            return
        if viewport is not None:
            viewport.free()

    def update_render_passes(self, scene=None, renderlayer=None):
        for p in engine_passes(scene.gpis_render, renderlayer):
            self.register_pass(scene, renderlayer, p.name, p.channels, p.chan_id, p.kind)

    def render(self, depsgraph):
        scene = depsgraph.scene_eval
        layer = depsgraph.view_layer
        try:
            if scene.render.use_border:
                raise SceneError("GPIS renders whole frames: turn off Output properties > "
                                 "Format > Render Region")
            job = read_engine_job(depsgraph, cluster=True, allow_empty=True)
            for warning in job.warnings:
                self.report({"WARNING"}, warning)
            if (job.camera.width, job.camera.height) != (self.resolution_x, self.resolution_y):
                raise SceneError(f"GPIS renders whole frames: {job.camera.width} x "
                                 f"{job.camera.height} pixels, but Blender asks for "
                                 f"{self.resolution_x} x {self.resolution_y}")
            result_passes = engine_passes(scene.gpis_render, layer)
            for p in result_passes:
                if p.name not in BUILTIN_PASSES:
                    self.add_pass(p.name, p.channels, p.chan_id, layer=layer.name)
            FrameRender(self, job, result_passes, layer.name, scene.frame_current).run()
        except SceneError as exc:
            self.report({"ERROR"}, str(exc))
        except Exception as exc:  # reported, not lost in Blender's log
            self.report({"ERROR"}, f"GPIS render failed: {exc!r}")

    def view_update(self, context, depsgraph):

        if self._viewport is None:
            self._viewport = engine_viewport.ViewportSession()
        self._viewport.update(depsgraph, engine_viewport.view_key(context.region,
                                                                  context.region_data))

    def view_draw(self, context, depsgraph):

        if self._viewport is not None:
            self._texture = engine_viewport.draw(self, self._viewport, self._texture, context,
                                                 depsgraph)


CLASSES = (GPISRenderEngine,)
