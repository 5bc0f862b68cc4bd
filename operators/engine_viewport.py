"""Rendered viewport shading with the GPIS engine.

``view_update`` (Blender's main thread) reads the scene of the viewport's
depsgraph into a ``RenderJob`` whose camera is the viewport's own view
(:func:`viewport_camera`) at ``1 / PREVIEW_DIVIDER`` of the region's size,
rendered in one process; a :class:`PreviewWorker` thread builds the fields
and renders one camera sample after the other (``render_passes`` with
``on_sample``), keeping the display buffer of the samples finished so far,
which equals a render of that many samples.  ``view_draw`` only draws the
latest buffer with the ``gpu`` module and asks for the next redraw while the
worker runs.  A changed view (navigating, resizing) restarts the
accumulation with the fields already built; a changed scene (the next
``view_update``) is read again, and only the fields of objects whose mesh,
kernel or mean changed are built again.  A worker whose view or
scene is gone is stopped (after its current tile of rays) and its buffer
dropped.  The worker touches no Blender data.
"""

import threading
from dataclasses import replace

import numpy as np

from ..gpis_addon.render.camera import Camera
from ..gpis_addon.render.passes import RAYS_PER_TILE, render_passes
from ..gpis_addon.validation import ArgumentError
from .engine_job import COMBINED, read_engine_job, result_pixels
from .render_job import BuildStopped
from .scene_reading import SceneError, check_render_memory

PREVIEW_DIVIDER = 4
# Sensor width of the cameras made from a projection (any value: the lens follows it).
SENSOR_WIDTH = 36.0


def viewport_camera(view_matrix, window_matrix, width, height):
    """The core ``Camera`` of a 3D view: world-to-view ``view_matrix`` and OpenGL
    projection ``window_matrix`` (``RegionView3D``), rendered at ``width`` x ``height``.

    With a horizontal sensor fit of width ``s`` the camera model puts the
    view plane's x range at unit distance at ``(-1/2 + shift_x, 1/2 +
    shift_x) s / lens`` and its y range at ``ycor H / W`` times that width,
    so a perspective projection ``P`` gives ``lens = s P00 / 2``, ``shift_x
    = P02 / 2``, ``ycor = P00 W / (P11 H)``, ``shift_y = P12 H ycor / (2 W)``
    and the clip depths ``n = P23 / (P22 - 1)``, ``f = P23 / (P22 + 1)``;
    an orthographic one gives ``ortho_scale = 2 / P00``, ``shift_x = -P03 / 2``,
    ``shift_y = -P13 H ycor / (2 W)``, ``f - n = -2 / P22`` and ``f + n = 2
    P23 / P22``.  An orthographic view clips from a negative depth (behind
    its eye): the camera is then moved back by ``-n`` and clips from 0.
    """
    p = np.array(window_matrix, dtype=np.float64)
    matrix_world = np.linalg.inv(np.array(view_matrix, dtype=np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):  # a degenerate view: Camera refuses it
        ycor = p[0, 0] * width / (p[1, 1] * height)
    common = dict(resolution_x=width, resolution_y=height, resolution_percentage=100,
                  sensor_fit="HORIZONTAL", sensor_width=SENSOR_WIDTH, pixel_aspect_x=1.0,
                  pixel_aspect_y=ycor)
    if p[3, 3] == 0.0:
        near = p[2, 3] / (p[2, 2] - 1.0)
        far = p[2, 3] / (p[2, 2] + 1.0)
        return Camera(matrix_world=matrix_world, type="PERSP", lens=SENSOR_WIDTH * p[0, 0] / 2,
                      shift_x=p[0, 2] / 2, shift_y=p[1, 2] * height * ycor / (2 * width),
                      clip_start=near, clip_end=far, **common)
    depth = -2.0 / p[2, 2]
    near = (2.0 * p[2, 3] / p[2, 2] - depth) / 2.0
    if near < 0.0:
        back = np.eye(4)
        back[2, 3] = -near
        matrix_world = matrix_world @ back
        near = 0.0
    return Camera(matrix_world=matrix_world, type="ORTHO", ortho_scale=2.0 / p[0, 0],
                  shift_x=-p[0, 3] / 2, shift_y=-p[1, 3] * height * ycor / (2 * width),
                  clip_start=near, clip_end=near + depth, **common)


def _same_values(a, b):
    """``a == b`` for plain values, numpy arrays and objects of them (kernels)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same_values(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dict__"):
        return _same_values(sorted(vars(a).items()), sorted(vars(b).items()))
    return a == b


def reusable_fields(old_job, old_fields, job):
    """The fields of ``old_job`` that ``job`` can keep, one entry per object of
    ``job`` (None: to build): an object with the same name, mesh, kernel and mean
    at the same SDF Resolution has the same field."""
    if old_job is None or old_fields is None or old_job.sdf_resolution != job.sdf_resolution:
        return [None] * len(job.objects)
    kept = []
    for obj in job.objects:
        match = None
        for old, field in zip(old_job.objects, old_fields):
            if field is not None and _same_values(
                    (old.name, old.vertices, old.triangles, old.kernel, old.mean_scale,
                     old.mean_offset),
                    (obj.name, obj.vertices, obj.triangles, obj.kernel, obj.mean_scale,
                     obj.mean_offset)):
                match = field
                break
        kept.append(match)
    return kept


def display_pixels(passes):
    """The flat float32 RGBA rows (row 0 at the bottom) the viewport draws: the
    Render Result's Combined of the core ``passes``."""
    return result_pixels(COMBINED, passes).ravel()


class PreviewWorker:
    """Renders a job's samples one after the other in a thread.

    ``fields`` (one per object of the job, None for one to build) may hold
    fields already built; the thread builds the others and keeps them all in
    ``fields``.
    ``latest()`` is ``(samples_done, display_pixels)`` of the samples
    finished so far (``(0, None)`` before the first); ``stop()`` ends the
    thread after its current tile of rays and waits for it.
    """

    def __init__(self, job, fields=None):
        self.job = job
        self.fields = list(fields) if fields is not None else [None] * len(job.objects)
        self.error = None
        self._samples_done = 0
        self._pixels = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="GPIS viewport", daemon=True)

    def start(self):
        self.thread.start()
        return self

    @property
    def running(self):
        return self.thread.is_alive()

    def latest(self):
        with self._lock:
            return self._samples_done, self._pixels

    def stop(self):
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join()

    def _run(self):
        job = self.job
        try:
            for k, obj in enumerate(job.objects):
                if self.fields[k] is None:
                    if self._stop.is_set():
                        return
                    self.fields[k] = replace(job, objects=[obj]).build_fields(
                        progress=lambda _: not self._stop.is_set())[0]
            render_passes(self.fields, job.camera, progress=lambda _: not self._stop.is_set(),
                          on_sample=self._on_sample, max_rays_per_batch=RAYS_PER_TILE,
                          **job.render_kwargs())
        except BuildStopped:  # stopped: the view or the scene changed
            pass
        except Exception as exc:  # shown by the next draw
            self.error = exc

    def _on_sample(self, samples_done, counts, passes):
        if self._stop.is_set():
            return
        pixels = display_pixels(passes())
        with self._lock:
            self._samples_done, self._pixels = samples_done, pixels


def view_key(region, region_data):
    """What a preview depends on in a 3D view: its matrices and the preview size."""
    return (tuple(map(tuple, region_data.view_matrix)),
            tuple(map(tuple, region_data.window_matrix)),
            max(1, region.width // PREVIEW_DIVIDER), max(1, region.height // PREVIEW_DIVIDER))


class ViewportSession:
    """The preview of one 3D view: the scene as last read, the view, the worker."""

    def __init__(self):
        self.job = None
        self.view = None
        self.error = None
        self.worker = None
        self._fields = None  # the fields of the last worker, for the next one
        self._fields_job = None  # the job those fields are of, when the last read failed
        self._unread = False  # the last read failed: read again at the next view

    def update(self, depsgraph, view):
        """Read the scene again (main thread) and restart, keeping the fields of
        the objects that did not change (``reusable_fields``)."""
        self.view = view
        old_job = self.job if self.job is not None else self._fields_job
        old_fields = self.worker.fields if self.worker is not None else self._fields
        if self.worker is not None:
            self.worker.stop()
            self.worker = None
        try:
            self.job = read_engine_job(depsgraph, camera=viewport_camera(*view), workers=1)
            self.error, self._unread = None, False
        except (SceneError, ArgumentError) as exc:
            # The view's camera or memory, or the scene: read again at the next view.
            self.job, self.error, self._unread = None, exc, True
            self._fields, self._fields_job = old_fields, old_job
            return
        self._start(reusable_fields(old_job, old_fields, self.job))

    def set_view(self, view, depsgraph=None):
        """Follow the view; a changed one restarts the samples (True), keeping the fields.

        A view the camera model or the memory check refuses shows its error
        and keeps the scene as read, so the next good view renders again;
        after a failed read the scene is read again (from ``depsgraph``), with
        the fields of the last good read kept where they still apply."""
        if view == self.view:
            return False
        if self.job is None and self._unread and depsgraph is not None:
            self.update(depsgraph, view)
            return True
        self.view = view
        if self.worker is not None:
            self.worker.stop()
            self._fields = self.worker.fields
            self.worker = None
        if self.job is None:  # no depsgraph to read the scene again with
            return True
        try:
            camera = viewport_camera(*view)
            check_render_memory(camera, self.job.options, self.job.sdf_resolution,
                                len(self.job.objects))
        except (ArgumentError, SceneError) as exc:
            self.error = exc
            return True
        self.job, self.error = replace(self.job, camera=camera), None
        self._start(self._fields)
        return True

    def latest(self):
        """``(samples_done, display_pixels or None, width, height)`` to draw."""
        if self.worker is None:
            return 0, None, 0, 0
        samples_done, pixels = self.worker.latest()
        return samples_done, pixels, self.worker.job.camera.width, self.worker.job.camera.height

    @property
    def running(self):
        return self.worker is not None and self.worker.running

    def status(self):
        """The viewport's statistics line."""
        error = self.error or (self.worker.error if self.worker is not None else None)
        if error is not None:
            return f"GPIS: {error}"
        samples_done = self.latest()[0]
        total = self.job.options.samples if self.job is not None else 0
        return f"GPIS preview | Sample {samples_done}/{total}"

    def free(self):
        """The view is gone: stop the worker and drop its buffer."""
        if self.worker is not None:
            self.worker.stop()
            self.worker = None

    def _start(self, fields):
        """A worker for the current job (none without one), with ``fields`` kept."""
        self.worker = None
        if self.job is not None:
            self.worker = PreviewWorker(self.job, fields).start()


class DrawnTexture:
    """The latest buffer as a GPU texture, drawn over the whole region (main thread)."""

    def __init__(self, width, height, pixels):
        import gpu

        self.size = (width, height)
        self.pixels = pixels
        buffer = gpu.types.Buffer("FLOAT", width * height * 4, pixels)
        self.texture = gpu.types.GPUTexture((width, height), format="RGBA16F", data=buffer)

    def draw(self, region_width, region_height):
        from gpu_extras.presets import draw_texture_2d

        draw_texture_2d(self.texture, (0, 0), region_width, region_height)


def draw(engine, session, texture, context, depsgraph=None):
    """``view_draw``: follow the view, draw the latest buffer; returns the texture kept."""
    import gpu

    region = context.region
    session.set_view(view_key(region, context.region_data), depsgraph)
    samples_done, pixels, width, height = session.latest()
    engine.update_stats("", session.status())
    if pixels is not None:
        if texture is None or texture.pixels is not pixels:
            texture = DrawnTexture(width, height, pixels)
        gpu.state.blend_set("ALPHA_PREMULT")
        engine.bind_display_space_shader(context.scene)
        texture.draw(region.width, region.height)
        engine.unbind_display_space_shader()
        gpu.state.blend_set("NONE")
    if session.running:
        engine.tag_redraw()
    return texture
