"""``gpis.render_passes``: render the GPIS passes of the scene camera.

The scene is read and checked first (nothing is created on error).  From
the UI the core runs in a worker thread while a modal timer shows progress;
Esc stops it after the current batch and the samples finished so far are
kept.  In background mode, and when called from a script, it runs
synchronously in ``execute``.  Each pass is baked into a float image named
``GPIS <Pass>`` (replaced on the next render) and all passes are written to
one multilayer OpenEXR file.
"""

import os
import threading
import time
import traceback

import bpy
import numpy as np

from ..gpis_addon.folders import remove_created
from ..gpis_addon.render.exr import write_multilayer_exr
from ..gpis_addon.render.film import PASS_TABLE
from .render_job import BuildStopped, read_job, result_warnings
from .scene_reading import SceneError

IMAGE_PREFIX = "GPIS "
# Passes holding colour-like data; the others are data (Non-Color).
COLOR_PASSES = frozenset(spec.name for spec in PASS_TABLE if spec.color)
TIMER_INTERVAL = 0.1


def image_name(pass_name):
    return IMAGE_PREFIX + pass_name


def rgba_pixels(array):
    """A (H, W, 1, 3 or 4) pass as flat float32 RGBA (grey for one channel, alpha 1
    unless the pass has its own, as Combined)."""
    h, w, c = array.shape
    if c == 4:
        return np.ascontiguousarray(array, dtype=np.float32).ravel()
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[..., :3] = array if c == 3 else array[..., :1]
    return rgba.ravel()


def bake_image(pass_name, array):
    """Write a pass into the float image ``GPIS <pass>``, reusing it when possible."""
    h, w, _ = array.shape
    name = image_name(pass_name)
    image = bpy.data.images.get(name)
    if image is not None and (tuple(image.size) != (w, h) or not image.is_float
                              or image.source != "GENERATED"):
        bpy.data.images.remove(image)
        image = None
    if image is None:
        image = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    image.colorspace_settings.is_data = pass_name not in COLOR_PASSES
    if array.shape[2] == 4:
        image.alpha_mode = "PREMUL"
    image.pixels.foreach_set(rgba_pixels(array))
    image.update()
    return image


def drop_stale_images(rendered):
    """Remove the ``GPIS <pass>`` images of passes other than ``rendered``, left by
    an earlier render; one that something uses (a material, a node) is kept.
    Returns the names of those kept."""
    kept = []
    for spec in PASS_TABLE:
        image = bpy.data.images.get(image_name(spec.name))
        if spec.name in rendered or image is None:
            continue
        if image.users > 0:
            kept.append(image.name)
        else:
            bpy.data.images.remove(image)
    return kept


def exr_attributes(job, result):
    options = job.options
    attributes = {
        "gpis/method": options.method,
        "gpis/samples": int(result.samples_done),
        "gpis/seed": options.seed,
        "gpis/objects": ", ".join(obj.name for obj in job.objects),
    }
    if options.method == "adaptive":
        attributes["gpis/eta"] = options.eta
    else:
        attributes["gpis/n_steps"] = options.n_steps
    if options.n_max is not None:
        attributes["gpis/n_max"] = options.n_max
    if job.shading is not None:
        attributes["gpis/max_bounces"] = job.shading.max_bounces
        attributes["gpis/memory_model"] = job.shading.memory_model
        attributes["gpis/lights"] = len(job.shading.lights)
    return attributes


class OutputError(Exception):
    """The OpenEXR file could not be written."""


def store_result(job, result, elapsed):
    """Write the OpenEXR file (if any), then bake one image per pass.

    Nothing is baked when the file cannot be written (OutputError).  Returns
    the report ``(level, message)``: a summary, a warning when stopped early.
    """
    if job.output_path is not None:
        try:
            os.makedirs(os.path.dirname(job.output_path), exist_ok=True)
            write_multilayer_exr(job.output_path, result.passes,
                                 attributes=exr_attributes(job, result))
        except (OSError, RuntimeError, ValueError) as exc:  # OpenEXR raises RuntimeError
            raise OutputError(f"Could not write '{job.output_path}': {exc}") from None
    for pass_name in job.options.passes:
        bake_image(pass_name, result.passes[pass_name])
    stale = drop_stale_images(job.options.passes)
    size = f"{job.camera.width} x {job.camera.height}"
    done = f"{result.samples_done}/{job.options.samples} samples"
    where = f" -> {job.output_path}" if job.output_path else ""
    stopped = " (stopped early)" if result.cancelled else ""
    notes = job.warnings + result_warnings(result)
    if stale:
        notes.append(f"{', '.join(stale)} still hold{'s' if len(stale) == 1 else ''} an earlier "
                     "render (in use, so not removed)")
    warnings = "".join(f"; {warning}" for warning in notes)
    level = "WARNING" if result.cancelled or warnings else "INFO"
    return level, f"GPIS: {size}, {done}{stopped} in {elapsed:.1f} s{where}{warnings}"


class Worker:
    """A job's numerical part in a thread; it only touches the job's plain values.

    ``fraction`` follows the job's progress; setting ``cancel_requested``
    stops it after the current batch, keeping what is finished.
    """

    def __init__(self, job):
        self.job = job
        self.fraction = 0.0
        self.cancel_requested = False
        self.result = None
        self.error = None
        self.thread = threading.Thread(target=self._run, name="GPIS job", daemon=True)

    def _progress(self, fraction):
        self.fraction = float(fraction)
        return not self.cancel_requested

    def _run(self):
        try:
            self.result = self.job.run(progress=self._progress)
        except Exception as exc:  # reported on the main thread
            self.error = exc


def failure_report(label, error):
    """``({level}, message)`` for a job of the operator ``label`` that ended with
    ``error``: a stop during a grid build is the user's request (a warning), a
    ``SceneError`` a setting to change, anything else a bug, with its traceback
    printed to the console."""
    if isinstance(error, BuildStopped):
        return {"WARNING"}, f"{error}: nothing was rendered"
    if isinstance(error, SceneError):
        return {"ERROR"}, str(error)
    traceback.print_exception(error)
    return {"ERROR"}, f"{label} failed: {error!r} (traceback in the console)"


class JobOperator:
    """What every GPIS job operator shares: validation first, then a worker thread
    under a modal timer in the UI, or ``execute`` in background mode.

    Not an operator itself: Blender loses track of a registered operator
    class once a subclass of it is registered too, so operators combine this
    mixin with ``bpy.types.Operator`` and define ``_read(context)`` (the checked
    job; a SceneError is reported as the operator's error) and
    ``_finish(job, result, elapsed)``; they may refine ``_failed(job, error)``
    and ``_on_cancel(job)``. ``poll`` refuses a second job of the same kind
    while one runs (``_busy``, with ``_busy_message``).
    """

    _running = False  # one job of each kind at a time
    _busy_message = "A GPIS job is already running"

    @classmethod
    def _busy(cls):
        return cls._running

    @classmethod
    def poll(cls, context):
        if cls._busy():
            cls.poll_message_set(cls._busy_message)
            return False
        return context.scene is not None

    def _failed(self, job, error):
        remove_created(getattr(job, "created_folders", ()))
        self.report(*failure_report(self.bl_label, error))
        return {"CANCELLED"}

    def _on_cancel(self, job):
        """Blender ended the operator before the job finished."""
        remove_created(getattr(job, "created_folders", ()))

    def _read_and_warn(self, context):
        try:
            job = self._read(context)
        except SceneError as exc:
            self.report({"ERROR"}, str(exc))
            return None
        for warning in getattr(job, "warnings", ()):
            self.report({"WARNING"}, warning)
        return job

    def execute(self, context):
        job = self._read_and_warn(context)
        if job is None:
            return {"CANCELLED"}
        start = time.perf_counter()
        try:
            result = job.run()
        except KeyboardInterrupt:  # Ctrl-C in a background script: clean up, and stop it
            self._on_cancel(job)
            raise
        except Exception as exc:  # reported like a worker's error
            return self._failed(job, exc)
        return self._finish(job, result, time.perf_counter() - start)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        job = self._read_and_warn(context)
        if job is None:
            return {"CANCELLED"}
        self._worker = Worker(job)
        self._start = time.perf_counter()
        type(self)._running = True
        wm = context.window_manager
        wm.progress_begin(0.0, 1.0)
        self._timer = wm.event_timer_add(TIMER_INTERVAL, window=context.window)
        wm.modal_handler_add(self)
        self._worker.thread.start()
        self._show_status(context)
        return {"RUNNING_MODAL"}

    def _show_status(self, context):
        worker = self._worker
        percent = 100.0 * worker.fraction
        action = "stopping" if worker.cancel_requested else "Esc to stop"
        text = f"GPIS: {worker.job.get_status()} {percent:.0f}% ({action})"
        context.window_manager.progress_update(worker.fraction)
        if context.workspace is not None:
            context.workspace.status_text_set(text)

    def _cleanup(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        type(self)._running = False

    def modal(self, context, event):
        worker = self._worker
        if event.type == "ESC" and event.value == "PRESS":
            worker.cancel_requested = True
            self._show_status(context)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if worker.thread.is_alive():
            self._show_status(context)
            return {"PASS_THROUGH"}
        self._cleanup(context)
        if worker.error is not None:
            return self._failed(worker.job, worker.error)
        return self._finish(worker.job, worker.result, time.perf_counter() - self._start)

    def cancel(self, context):
        """Blender ends the operator (file loaded, window closed): stop the worker."""
        self._worker.cancel_requested = True
        self._worker.thread.join()
        self._cleanup(context)
        self._on_cancel(self._worker.job)


class GPIS_OT_render_passes(JobOperator, bpy.types.Operator):
    """Render the GPIS passes through the scene camera into images and an OpenEXR file"""

    bl_idname = "gpis.render_passes"
    bl_label = "Render GPIS Passes"
    bl_options = {"REGISTER", "UNDO"}

    _running = False
    _busy_message = "A GPIS render is already running"

    def _read(self, context):
        return read_job(context)

    def _finish(self, job, result, elapsed):
        try:
            level, message = store_result(job, result, elapsed)
        except OutputError as exc:
            remove_created(job.created_folders)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({level}, message)
        return {"FINISHED"}


CLASSES = (GPIS_OT_render_passes,)
