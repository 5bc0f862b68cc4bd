"""One GPIS render as plain values: read on the main thread, run anywhere.

:func:`read_job` reads and checks everything in the scene (raising
``SceneError`` before anything is created); :meth:`RenderJob.run` touches
no Blender data, so the modal operator runs it in a worker thread.  The
object's prior is ``f = a * sdf + b + g`` with ``sdf`` the signed distance of
its world-space mesh on a grid (``MeshSDF``), truncated at ``sdf_band``.
"""

import contextlib
import os
import threading
from dataclasses import dataclass, field

import numpy as np

from ..gpis_addon.field import GPIS
from ..gpis_addon.geometry.means import AffineMean
from ..gpis_addon.geometry.mesh_checks import mean_thickness
from ..gpis_addon.geometry.mesh_sdf import MIN_RESOLUTION
from ..gpis_addon.geometry.narrow_band import grid_layout
from ..gpis_addon.geometry.sdf_cache import SDFCache
from ..gpis_addon.marching.march import MAX_SAMPLES
from ..gpis_addon.render.cost import check_render_cost, estimate_render_cost
from ..gpis_addon.render.passes import SHADED_PASSES, render_passes
from ..gpis_addon.workers import (SchedulerError, Stopped, connect_scheduler, dask_installed,
                                  executor_slots)
from ..gpis_addon.validation import ArgumentError
from .scene_lighting import read_shading
from .scene_reading import (
    BYTES_PER_SDF_NODE,
    MEMORY_LIMIT_BYTES,
    SceneError,
    absolute_path,
    check_render_memory,
    ignored_effects,
    prepare_folder,
    read_camera,
    read_gpis_objects,
    read_output_path,
    read_render_options,
    read_workers,
)

MAX_SDF_RESOLUTION = 1024
# The SDF grid stores clamp(sdf, -B, B): where the clamp acts the mean is
# b + a B outside and b - a B inside instead of a * sdf + b, so both must be
# where the GP can no longer reach zero.  With a B = 6 sigma + |b| both are
# at least 6 sigma from zero, and Rice's formula puts the expected number of
# zero crossings of g below -6 sigma at about exp(-18) / (2 pi) ~ 2.4e-9 per
# lengthscale of ray: none in a render.
BAND_SIGMAS = 6.0
# A render estimated to take longer than this is refused before it starts.
MAX_RENDER_SECONDS = 3600.0
# Seconds a job waits for its Dask scheduler to answer before it fails.
SCHEDULER_TIMEOUT = 10.0
# The signed distance grids of the latest renders, reused while their meshes
# and settings do not change (``gpis_addon.geometry.sdf_cache``).
SDF_GRIDS = SDFCache()


def read_scheduler(settings):
    """``(address, ignored)`` of ``Scene.gpis_render``'s Scheduler: the Dask
    scheduler to run on (None: the worker processes), and the address set but
    ignored because ``distributed`` is not installed ("" if none). A path
    starting with "//" (a scheduler file) is made absolute."""
    address = settings.scheduler.strip()
    if not address:
        return None, ""
    if not dask_installed():
        return None, address
    if address.startswith("//"):
        address = absolute_path("GPIS render settings", address, "the scheduler file")
    return address, ""


def read_sdf_resolution(settings):
    """``Scene.gpis_render``'s SDF Resolution, checked against the grid's limits."""
    sdf_resolution = int(settings.sdf_resolution)
    if not MIN_RESOLUTION <= sdf_resolution <= MAX_SDF_RESOLUTION:
        raise SceneError(f"GPIS render settings: SDF Resolution must be between "
                         f"{MIN_RESOLUTION} and {MAX_SDF_RESOLUTION}, got {sdf_resolution}")
    return sdf_resolution


# A closed mesh thinner on average than this many cells of its SDF grid is warned about.
THIN_CELLS = 2.0


def thinness(vertices, triangles, sdf_resolution, band):
    """``(thickness, cell, needed)`` when the closed mesh is thinner on average
    (``mean_thickness``) than ``THIN_CELLS`` cells of the SDF grid it gets at
    ``sdf_resolution`` with truncation ``band``, else None: its mean
    thickness, the grid's cell, and the smallest SDF Resolution (up to
    ``max_sdf_resolution()``, else None) whose cells are thin enough. The
    grid's nodes then lie mostly outside the mesh, and its interpolant loses
    it in part or whole: a 100 x 100 x 0.1 slab at resolution 128 (cells of
    0.84) renders empty."""
    used = vertices[np.unique(triangles)]
    extent = float(np.max(np.ptp(used, axis=0)))
    cell = grid_layout(extent, sdf_resolution, band)[0]
    thickness = mean_thickness(vertices, triangles)
    if thickness >= THIN_CELLS * cell:
        return None
    needed = next((r for r in range(sdf_resolution + 1, max_sdf_resolution() + 1)
                   if THIN_CELLS * grid_layout(extent, r, band)[0] <= thickness), None)
    return thickness, cell, needed


def max_sdf_resolution():
    """The largest SDF Resolution whose grid the memory check lets one object have:
    it counts ``(resolution + 1)^3`` nodes, whatever the mesh's shape."""
    fits = int(round((MEMORY_LIMIT_BYTES / BYTES_PER_SDF_NODE) ** (1 / 3))) - 1
    while (fits + 1) ** 3 * BYTES_PER_SDF_NODE > MEMORY_LIMIT_BYTES:
        fits -= 1
    return min(MAX_SDF_RESOLUTION, fits)


def thin_mesh_warning(obj, sdf_resolution, band, kind="GPIS object"):
    """The user's warning when the closed mesh of ``obj`` (a ``GPISObject``: a GPIS
    object or a holdout, ``kind``) is too thin for its SDF grid (``thinness``),
    else None."""
    thin = None if obj.boundary_edges else thinness(obj.vertices, obj.triangles, sdf_resolution, band)
    if thin is None:
        return None
    thickness, cell, needed = thin
    advice = f"raise SDF Resolution to {needed}, or " if needed is not None else ""
    return (f"{kind} '{obj.name}' is {thickness:.3g} thick on average, less than "
            f"{THIN_CELLS:g} cells of its signed distance grid ({cell:.3g} each at SDF Resolution "
            f"{sdf_resolution}): it may render with holes or not at all; {advice}make it at least "
            f"{THIN_CELLS * cell:.3g} thick (Solidify)")


def truncation_band(sigma, mean_offset, mean_scale):
    """Truncation half-width ``B = (BAND_SIGMAS sigma + |b|) / a`` of the SDF grid
    of an object with kernel sigma ``sigma`` and mean ``a * sdf + b``.

    The grid must be exact wherever ``|a * sdf + b| <= BAND_SIGMAS sigma``, that
    is for ``sdf`` in ``[(-BAND_SIGMAS sigma - b) / a, (BAND_SIGMAS sigma - b) / a]``;
    ``B`` is the larger of the two ends' magnitudes, so the clamped mean
    ``b +- a B`` is at least ``BAND_SIGMAS sigma`` from zero on both sides.
    """
    return (BAND_SIGMAS * sigma + abs(mean_offset)) / mean_scale


def sdf_band(obj):
    """``truncation_band`` of a ``GPISObject``."""
    return truncation_band(obj.kernel.sigma, obj.mean_offset, obj.mean_scale)


def result_warnings(result):
    """Warnings about a finished render's result (``render_passes``' stats):
    rays that reached the marcher's cap of GP samples per ray, which end as
    misses, so that the surface is missing where they look."""
    truncated = result.stats.get("truncated", 0)
    if not truncated:
        return []
    return [f"{truncated} camera ray marches (of {result.stats['rays']} rays, one march per object) "
            f"stopped at the cap of {MAX_SAMPLES} GP samples per ray before finding the surface "
            "and count as misses (a lengthscale tiny against the object's size): raise the "
            "lengthscale"]


class BuildStopped(SceneError):
    """The user stopped the job while a signed distance grid was being built."""


class _ProgressRelay:
    """One ``progress(fraction) -> False`` callback for every phase of a job:
    the bar stays at 0 while the SDF grids are built, follows the render, and
    ``should_stop`` asks it again at the last fraction reported."""

    def __init__(self, progress):
        self.progress = progress
        self.last = 0.0

    def building(self, fraction):
        return self.progress(0.0)

    def marching(self, fraction):
        self.last = fraction
        return self.progress(fraction)

    def should_stop(self):
        return self.progress(self.last) is False


class StatusText:
    """The job's status line, written by the worker thread and read by the UI.

    Dataclass jobs mixing it in declare ``status: str`` and a ``_lock`` field.
    """

    def set_status(self, text):
        with self._lock:
            self.status = text

    def get_status(self):
        with self._lock:
            return self.status


@dataclass
class RenderJob(StatusText):
    camera: object            # gpis_addon.render.camera.Camera
    objects: list             # [scene_reading.GPISObject]
    options: object           # scene_reading.RenderOptions
    sdf_resolution: int
    output_path: object       # absolute path or None
    shading: object = None    # gpis_addon.render.integrator.Shading when a Combined pass is rendered
    created_folders: tuple = ()  # folders made for the output (scene_reading.prepare_folder)
    # runs the pieces of the SDF grids and the render (a concurrent.futures.Executor
    # or a Dask client); None: the worker processes, or the cluster of ``scheduler``
    executor: object = None
    scheduler: object = None        # Dask scheduler address or file (read_scheduler), or None
    ignored_scheduler: str = ""     # the Scheduler set without distributed installed
    ignored: tuple = ()             # warnings for scene effects not rendered (ignored_effects)
    status: str = "waiting"
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def workers(self):
        """Worker processes of the SDF grids and the render (1 for a study)."""
        return self.options.workers if self.options is not None else 1

    @property
    def warnings(self):
        """The user's warnings about the scene (open meshes, effects not rendered),
        reported when the job starts."""
        warnings = [text for obj in self.objects for text in obj.warnings]
        holdouts = getattr(self, "holdouts", frozenset())
        thin = (thin_mesh_warning(obj, self.sdf_resolution, sdf_band(obj),
                                  "Holdout" if k in holdouts else "GPIS object")
                for k, obj in enumerate(self.objects))
        warnings += [text for text in thin if text is not None]
        warnings += self.ignored
        if self.ignored_scheduler:
            warnings.append(f"Scheduler '{self.ignored_scheduler}' ignored: the distributed "
                            "package is not installed; rendered with the worker processes")
        return warnings

    @contextlib.contextmanager
    def on_cluster(self):
        """While inside, ``executor`` is a client of the job's Dask ``scheduler``
        (when it has one and no executor is set), closed on exit. SceneError
        when the scheduler does not answer within ``SCHEDULER_TIMEOUT`` seconds."""
        if self.scheduler is None or self.executor is not None:
            yield self.executor
            return
        self.set_status(f"connecting to the Dask scheduler {self.scheduler}")
        try:
            client = connect_scheduler(self.scheduler, SCHEDULER_TIMEOUT)
        except SchedulerError as exc:
            raise SceneError(f"GPIS render settings: {exc}") from None
        self.executor = client
        try:
            yield client
        finally:
            self.executor = None
            client.close()

    def piece_status(self, detail):
        """An ``on_piece(done, total)`` callback of ``render_passes`` that shows
        the pieces done in the status line on a cluster (None without one)."""
        if self.executor is None:
            return None
        where = self.scheduler or "the executor"

        def show(done, total):
            self.set_status(f"marching on {where}: {done}/{total} pieces ({detail})")
        return show

    def build_fields(self, progress=None):
        """One ``GPIS`` per object; a mesh the SDF cannot use raises SceneError,
        and so does a stop (``progress(fraction) -> False``, the fraction of
        all the objects' builds) during a build."""
        fields = []
        n = len(self.objects)
        for k, obj in enumerate(self.objects):
            self.set_status(f"signed distance of '{obj.name}' ({k + 1}/{n})")
            part = None if progress is None else (lambda fraction, k=k: progress((k + fraction) / n))
            try:
                sdf = SDF_GRIDS.get(obj.vertices, obj.triangles, resolution=self.sdf_resolution,
                                    band=sdf_band(obj), workers=self.workers, progress=part,
                                    executor=self.executor)
            except ArgumentError as exc:
                raise SceneError(f"GPIS object '{obj.name}': {exc}") from None
            except Stopped:
                raise BuildStopped(f"GPIS render stopped while building the signed distance of "
                                   f"'{obj.name}'") from None
            fields.append(GPIS(AffineMean(sdf, obj.mean_scale, obj.mean_offset), obj.kernel))
        return fields

    def check_cost(self, fields, max_seconds=MAX_RENDER_SECONDS):
        """The render's estimated cost (``gpis_addon.render.cost``); SceneError
        naming the setting to change when it is above ``max_seconds`` (None:
        no limit)."""
        options = self.options
        try:
            workers = (options.workers if self.executor is None
                       else executor_slots(self.executor))
            arguments = dict(method=options.method, eta=options.eta, n_steps=options.n_steps,
                             workers=workers)
            if max_seconds is None:
                return estimate_render_cost(fields, self.camera, options.samples, **arguments)
            return check_render_cost(fields, self.camera, options.samples, max_seconds, **arguments)
        except ArgumentError as exc:
            text = str(exc)
            if text.startswith("n_steps:"):  # a render setting, not an object's
                raise SceneError(f"GPIS render settings: N{text[len('n_steps'):]}") from None
            names = ", ".join(f"'{obj.name}'" for obj in self.objects)
            raise SceneError(f"GPIS object {names}: {text}") from None

    def run(self, progress=None, **render_options):
        """Build the fields, check the cost and render; ``progress(fraction) -> False``
        stops early (between pieces of about a second in every phase).
        ``render_options`` (e.g. ``sample_range``) go to ``render_passes``."""
        relay = _ProgressRelay(progress) if progress is not None else None
        with self.on_cluster():
            fields = self.build_fields(relay.building if relay else None)
            self.set_status("estimating the cost")
            cost = self.check_cost(fields)
            self.set_status(f"marching ({cost.describe()})")
            try:
                return render_passes(fields, self.camera,
                                     progress=relay.marching if relay else None,
                                     should_stop=relay.should_stop if relay else None,
                                     shading=self.shading, executor=self.executor,
                                     on_piece=self.piece_status(
                                         f"about {cost.gp_samples:.3g} GP samples"),
                                     **self.options.as_kwargs(), **render_options)
            except ArgumentError as exc:  # the core names the offending argument
                raise SceneError(f"GPIS render: {exc}") from None


def read_job(context, output=True):
    """Read the render of ``context.scene`` through its camera; SceneError on any problem.
    ``output=False`` leaves the output file out (nothing is checked or created for it)."""
    scene = context.scene
    depsgraph = context.evaluated_depsgraph_get()
    settings = scene.gpis_render
    camera = read_camera(scene, depsgraph)
    options = read_render_options(settings, read_workers(scene))
    sdf_resolution = read_sdf_resolution(settings)
    output_path = read_output_path(settings) if output else None
    objects = read_gpis_objects(scene, context.view_layer, depsgraph)
    check_render_memory(camera, options, sdf_resolution, len(objects))
    shading = None
    if any(name in SHADED_PASSES for name in options.passes):
        shading = read_shading(scene, context.view_layer, depsgraph, objects)
    scheduler, ignored_scheduler = read_scheduler(settings)
    created = ()
    if output_path is not None:  # last: nothing is created when another check fails
        created = prepare_folder("GPIS render settings", os.path.dirname(output_path))
    return RenderJob(camera, objects, options, sdf_resolution, output_path, shading,
                     created_folders=created, scheduler=scheduler,
                     ignored_scheduler=ignored_scheduler,
                     ignored=tuple(ignored_effects(scene, depsgraph)))
