"""``gpis.sample_mesh``: bake realizations of the active GPIS object as meshes.

Each realization of ``f = a * sdf + b + g`` (the field the renderer draws,
with the scene's SDF Resolution; the signed distance is truncated only
beyond the band, ``realization_band``) is drawn exactly in law on a grid
covering the band where the surface can be (``gpis_addon.realization.grid``),
written to an OpenVDB file as ``density = -f`` (positive inside, as
Blender's Volume to Mesh modifier expects: it keeps values above its
threshold, here 0), and meshed by that modifier at the grid's own voxel size
with adaptivity 0.

Transforms: the field lives in world space. The OpenVDB grid carries the
world position of its voxels and its Volume object keeps the identity
transform; the new mesh object gets the source object's ``matrix_world``
and the modifier expresses the vertices in that object's local space, so
the baked surface sits where the GPIS is and moves with the same transform.
A mirroring transform (negative determinant) gets its faces' winding
reversed, so that Blender shows their normals outwards, as for the source.

From the UI the numerical work runs in a worker thread while a modal timer
shows progress. Esc stops within about a second in every phase: while the
signed distance grid is built or the sampler is prepared nothing is
created; while realizations are drawn the finished ones are kept and the
one being drawn is dropped. In background mode, and from scripts, it runs
in ``execute``.
Bad settings are reported before anything is created; a failure while
baking removes whatever this run created.
"""

import os
import re
import shutil
import sys
import tempfile
import threading
from dataclasses import dataclass, field

import bpy
import numpy as np
from bpy.props import BoolProperty, IntProperty, StringProperty

from ..gpis_addon.field import GPIS
from ..gpis_addon.geometry.means import AffineMean
from ..gpis_addon.realization.grid import RealizationSampler
from ..gpis_addon.validation import ArgumentError
from ..gpis_addon.workers import Stopped
from . import scene_reading
from .properties import _BLEND_RELATIVE_PATH
from .render_job import SDF_GRIDS, StatusText, read_sdf_resolution, thin_mesh_warning, truncation_band
from .render_operator import JobOperator
from .scene_reading import SceneError

GRID_NAME = "density"
MAX_COUNT = 256


def openvdb_module():
    """The OpenVDB Python module bundled with Blender (not on ``sys.path`` by default)."""
    site = os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib",
                        f"python{sys.version_info.major}.{sys.version_info.minor}", "site-packages")
    if os.path.isdir(site) and site not in sys.path:
        sys.path.append(site)
    try:
        import openvdb
    except ImportError:
        raise SceneError("This Blender build has no OpenVDB Python module; "
                         "GPIS meshes cannot be baked") from None
    return openvdb


def write_vdb(openvdb, grid, path):
    """Write ``-grid.values`` as a float grid whose voxel ``(i, j, k)`` sits at
    ``origin + h (i, j, k)`` in world space. The background, seen beyond the
    grid, is the most outside value, so a surface reaching the boundary is
    closed there."""
    inside = np.ascontiguousarray(-grid.values, dtype=np.float32)
    background = -float(np.max(np.abs(inside))) or -1.0
    volume = openvdb.FloatGrid(background)
    volume.copyFromArray(inside)
    h = float(grid.spacing[0])
    o = [float(v) for v in grid.origin]
    volume.transform = openvdb.createLinearTransform(
        [[h, 0.0, 0.0, 0.0], [0.0, h, 0.0, 0.0], [0.0, 0.0, h, 0.0], [o[0], o[1], o[2], 1.0]])
    volume.name = GRID_NAME
    openvdb.write(path, grids=[volume])


def read_active_gpis_object(context):
    """The active object as a ``scene_reading.GPISObject``; SceneError on any problem."""
    obj = context.active_object
    if obj is None:
        raise SceneError("No active object: select a mesh with GPIS enabled")
    if obj.type != "MESH":
        raise SceneError(f"The active object '{obj.name}' is not a mesh "
                         f"(it is {scene_reading.object_kind(obj)} object)")
    settings = obj.gpis
    if not settings.enabled:
        raise SceneError(f"GPIS is not enabled on the active object '{obj.name}' "
                         "(Object properties > GPIS)")
    owner = f"GPIS object '{obj.name}'"
    kernel = scene_reading.read_kernel(obj, settings)
    mean_scale = scene_reading._positive(owner, "Mean Scale", settings.mean_scale)
    mean_offset = scene_reading._finite(owner, "Mean Offset", settings.mean_offset)
    depsgraph = context.evaluated_depsgraph_get()
    vertices, triangles, boundary_edges = scene_reading._world_mesh(obj, depsgraph)
    scene_reading._check_mesh(obj.name, vertices, triangles)
    return scene_reading.GPISObject(obj.name, vertices, triangles, kernel, mean_scale, mean_offset,
                                    boundary_edges=boundary_edges,
                                    unapplied=scene_reading.unapplied_modifiers(obj, depsgraph))


@dataclass(frozen=True)
class BakedGrid:
    """One realization written to ``path``, with what the report needs."""

    path: str
    index: int
    shape: tuple
    spacing: float
    clipped_weight: float
    exact: bool


@dataclass
class BakeJob(StatusText):
    """Everything the worker needs, as plain values read on the main thread."""

    source: object            # scene_reading.GPISObject
    sdf_resolution: int
    resolution: int
    count: int
    seed: int
    directory: object         # folder of kept .vdb files, or None for a temporary one
    openvdb: object
    workers: int = 1          # processes of the SDF grid: the scene's Performance > Threads
    status: str = "waiting"
    written: list = field(default_factory=list)   # paths of the .vdb files written
    created_directory: object = None              # the folder this job created, if any
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def warnings(self):
        """The user's warnings about the source mesh, reported when the bake starts."""
        thin = thin_mesh_warning(self.source, self.sdf_resolution, realization_band(self.source))
        return self.source.warnings + ([thin] if thin is not None else [])

    @property
    def keep_volume(self):
        return self.directory is not None

    @property
    def sdf_bytes(self):
        return (self.sdf_resolution + 1) ** 3 * scene_reading.BYTES_PER_SDF_NODE

    def _output_folder(self):
        if self.directory is None:
            self.created_directory = tempfile.mkdtemp(prefix="gpis-realization-")
            return self.created_directory
        if not os.path.isdir(self.directory):
            os.makedirs(self.directory)
            self.created_directory = self.directory
        return self.directory

    def _new_path(self, folder, index):
        """A file name not in use, so that earlier kept volumes keep their files."""
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.source.name)
        path = os.path.join(folder, f"{stem}_seed{self.seed}_{index + 1}.vdb")
        copy = 1
        while os.path.exists(path):
            copy += 1
            path = os.path.join(folder, f"{stem}_seed{self.seed}_{index + 1}_{copy}.vdb")
        return path

    def discard_files(self, keep):
        """Remove the .vdb files and folder this job wrote, unless ``keep``."""
        if keep:
            return
        for path in self.written:
            if os.path.exists(path):
                os.remove(path)
        self.written.clear()
        if self.created_directory is not None:
            shutil.rmtree(self.created_directory, ignore_errors=True)
            self.created_directory = None

    def prepared_sampler(self, progress=None, relay=None):
        """The source's SDF grid and the prepared ``RealizationSampler`` of its
        field; ``progress(fraction) -> False`` raises ``Stopped`` (``relay``, a
        ``_BakeProgress``, is moved to the preparation's part of the bar).

        The grid truncates the signed distance at ``B = realization_band``,
        so the mean is exact wherever the sampler's band can reach."""
        source = self.source
        self.set_status(f"signed distance of '{source.name}'")
        try:
            sdf = SDF_GRIDS.get(source.vertices, source.triangles, resolution=self.sdf_resolution,
                                band=realization_band(source), workers=self.workers, progress=progress)
            gpis = GPIS(AffineMean(sdf, source.mean_scale, source.mean_offset), source.kernel)
            sampler = RealizationSampler(gpis, resolution=self.resolution,
                                         max_bytes=scene_reading.MEMORY_LIMIT_BYTES - self.sdf_bytes)
            if relay is not None:
                relay.phase(1)
            self.set_status(f"circulant embedding on a {'x'.join(map(str, sampler.shape))} grid")
            sampler.prepare(progress=progress)
        except ArgumentError as exc:
            raise SceneError(f"GPIS object '{source.name}': {exc}") from None
        return sampler

    def run(self, progress=None):
        """Draw and write the realizations; ``progress(fraction) -> False`` stops early.

        ``progress`` is called about once a second or more often in every
        phase: the SDF build, the sampler's preparation and each realization
        (``_BakeProgress``). A stop ends the phase at once; the realizations
        finished before it are kept, the one being drawn is dropped. Returns
        the list of :class:`BakedGrid` written (shorter when stopped, empty
        when stopped before the first).
        """
        relay = _BakeProgress(progress, self.count)
        hook = relay if progress is not None else None
        try:
            sampler = self.prepared_sampler(hook, relay)
        except Stopped:
            return []
        folder = self._output_folder()
        rng = np.random.default_rng(self.seed)
        baked = []
        for index in range(self.count):
            relay.phase(index + 2)
            self.set_status(f"realization {index + 1}/{self.count}")
            try:
                grid = sampler.draw(rng, progress=hook)
            except Stopped:
                break
            path = self._new_path(folder, index)
            self.written.append(path)
            write_vdb(self.openvdb, grid, path)
            baked.append(BakedGrid(path, index, grid.values.shape, float(grid.spacing[0]),
                                   grid.clipped_weight, grid.exact))
        return baked


class _BakeProgress:
    """The bake's ``progress(fraction) -> False`` over its phases: of
    ``count + 2`` equal parts of the bar, the SDF build fills the first, the
    sampler's preparation the second, and realization ``i`` (from 0) part
    ``i + 2``; ``phase(k)`` moves to part ``k``."""

    def __init__(self, progress, count):
        self.progress = progress
        self.parts = count + 2
        self.part = 0

    def phase(self, part):
        self.part = part

    def __call__(self, fraction):
        return self.progress((self.part + min(max(float(fraction), 0.0), 1.0)) / self.parts)


def realization_band(source):
    """Truncation half-width ``B`` of the source's SDF grid for its realizations.

    The mean is ``a clamp(sdf, -B, B) + b``; where the clamp acts it is
    ``a B + b`` outside and ``b - a B`` inside. With
    ``a B = BAND_SIGMAS sigma + |b|`` both are at least ``BAND_SIGMAS sigma``
    away from zero, beyond the sampler's band ``|mu| <= Phi^-1(1 - 1e-6) sigma``
    (4.75 sigma), so inside that band the mean is the untruncated one.
    """
    return truncation_band(source.kernel.sigma, source.mean_offset, source.mean_scale)


def read_job(context, operator):
    """Read and check the bake; SceneError on any problem, before anything is created."""
    resolution = int(operator.resolution)
    if resolution < 2:
        raise SceneError(f"GPIS sample mesh: Resolution must be at least 2, got {resolution}")
    count = int(operator.count)
    if not 1 <= count <= MAX_COUNT:
        raise SceneError(f"GPIS sample mesh: Count must be between 1 and {MAX_COUNT}, got {count}")
    sdf_resolution = read_sdf_resolution(context.scene.gpis_render)
    source = read_active_gpis_object(context)
    directory = volume_directory(operator.volume_directory) if operator.keep_volume else None
    job = BakeJob(source, sdf_resolution, resolution, count, int(operator.seed), directory,
                  openvdb_module(), workers=scene_reading.read_workers(context.scene))
    if job.sdf_bytes >= scene_reading.MEMORY_LIMIT_BYTES:
        raise SceneError(f"GPIS render settings: SDF Resolution {sdf_resolution} needs "
                         f"{job.sdf_bytes / 2**30:.1f} GiB, more than the limit of "
                         f"{scene_reading.MEMORY_LIMIT_BYTES / 2**30:.0f} GiB")
    if directory is not None:  # last: nothing is created when another check fails
        created = scene_reading.prepare_folder("GPIS sample mesh", directory)
        job.created_directory = created[0] if created else None
    return job


def volume_directory(path):
    """Absolute folder for kept .vdb files, a folder or none yet (``prepare_folder`` tests it)."""
    path = path.strip()
    if not path:
        raise SceneError("GPIS sample mesh: Volume Folder is empty")
    path = scene_reading.absolute_path("GPIS sample mesh", path, "the Volume Folder")
    scene_reading.require_no_file_in_the_way("GPIS sample mesh", path)
    return path


def _link_like(obj, source):
    for collection in source.users_collection:
        collection.objects.link(obj)


def _mesh_from_volume(volume_object, matrix_world, name):
    """Mesh the volume's grid with a temporary Volume to Mesh object at ``matrix_world``."""
    helper_mesh = bpy.data.meshes.new(name + " (volume to mesh)")
    helper = bpy.data.objects.new(helper_mesh.name, helper_mesh)
    try:
        bpy.context.scene.collection.objects.link(helper)
        helper.matrix_world = matrix_world
        modifier = helper.modifiers.new("Volume to Mesh", "VOLUME_TO_MESH")
        modifier.object = volume_object
        modifier.grid_name = GRID_NAME
        modifier.threshold = 0.0
        modifier.adaptivity = 0.0
        modifier.resolution_mode = "GRID"
        depsgraph = bpy.context.evaluated_depsgraph_get()
        return bpy.data.meshes.new_from_object(helper.evaluated_get(depsgraph))
    finally:
        bpy.data.objects.remove(helper)
        bpy.data.meshes.remove(helper_mesh)


def bake_objects(job, baked):
    """Create one mesh object per baked grid with a surface next to the source.
    Returns ``(objects, empty)``: the mesh objects and the numbers (from 1) of
    the realizations without a surface on their grid (``f`` keeps one sign
    there: a legitimate draw of a wide prior), which get no mesh object.

    Runs on the main thread. On failure, or when no realization has a
    surface (SceneError), everything created here is removed.
    """
    source = bpy.data.objects.get(job.source.name)
    if source is None:
        raise SceneError(f"GPIS object '{job.source.name}' was removed while baking")
    created = []
    empty = []
    try:
        for grid in baked:
            label = f"{source.name} realization {grid.index + 1} (seed {job.seed})"
            volume = bpy.data.volumes.new(label + " field")
            created.append(volume)
            volume.filepath = bpy.path.relpath(grid.path) if bpy.data.filepath else grid.path
            volume_object = bpy.data.objects.new(volume.name, volume)
            created.append(volume_object)
            _link_like(volume_object, source)
            mesh = _mesh_from_volume(volume_object, source.matrix_world, label)
            if len(mesh.polygons) == 0:
                empty.append(grid.index + 1)
                bpy.data.meshes.remove(mesh)
                if not job.keep_volume:
                    for datablock in (volume_object, volume):
                        created.remove(datablock)
                        _remove(datablock)
                continue
            created.append(mesh)
            if source.matrix_world.to_3x3().determinant() < 0.0:
                # The faces come wound outwards in world space; in the local space
                # of a mirroring matrix that winding faces inwards, and Blender
                # shows and renders the faces of such an object flipped.
                mesh.flip_normals()
            mesh.shade_smooth()
            obj = bpy.data.objects.new(label, mesh)
            created.append(obj)
            obj.matrix_world = source.matrix_world
            _link_like(obj, source)
            obj["gpis_seed"] = job.seed
            obj["gpis_realization"] = grid.index + 1
            obj["gpis_grid_spacing"] = grid.spacing
            obj["gpis_clipped_weight"] = grid.clipped_weight
            if not job.keep_volume:
                bpy.data.objects.remove(volume_object)
                bpy.data.volumes.remove(volume)
                created.remove(volume_object)
                created.remove(volume)
        if baked and len(empty) == len(baked):
            raise SceneError(f"GPIS object '{source.name}': {_no_surface(empty)} "
                             "(f does not change sign)")
    except BaseException:
        for datablock in reversed(created):
            _remove(datablock)
        raise
    return [d for d in created if isinstance(d, bpy.types.Object) and d.type == "MESH"], empty


def _no_surface(numbers):
    """``realization 4 has no surface on its grid`` or ``realizations 2, 5 have no
    surface on their grids``."""
    if len(numbers) == 1:
        return f"realization {numbers[0]} has no surface on its grid"
    return f"realizations {', '.join(map(str, numbers))} have no surface on their grids"


def _remove(datablock):
    if isinstance(datablock, bpy.types.Object):
        bpy.data.objects.remove(datablock)
    elif isinstance(datablock, bpy.types.Volume):
        bpy.data.volumes.remove(datablock)
    elif isinstance(datablock, bpy.types.Mesh):
        bpy.data.meshes.remove(datablock)


def summary(job, baked, stopped):
    """The report line: what was baked, on which grid, and whether it is exact."""
    if not baked:
        return "WARNING", f"GPIS: stopped before any realization of '{job.source.name}' was baked"
    first = baked[0]
    shape = "x".join(map(str, first.shape))
    law = ("exact in law" if first.exact else
           f"approximate: clipped eigenvalue weight {first.clipped_weight:.2e} "
           f"(variance x{1 + first.clipped_weight / (1 - 2 * first.clipped_weight):.4f})")
    done = f"{len(baked)}/{job.count}" if stopped else f"{len(baked)}"
    text = (f"GPIS: baked {done} realization(s) of '{job.source.name}' on a {shape} grid, "
            f"spacing {first.spacing:.4g}, {law}")
    if stopped:
        text += " (stopped early)"
    return ("WARNING" if stopped or not first.exact else "INFO"), text


class GPIS_OT_sample_mesh(JobOperator, bpy.types.Operator):
    """Bake realizations of the active GPIS object's random surface as new mesh objects"""

    bl_idname = "gpis.sample_mesh"
    bl_label = "Bake GPIS Realizations"
    bl_options = {"REGISTER", "UNDO"}

    count: IntProperty(
        name="Count",
        description="Number of independent realizations, one mesh object each",
        default=1, soft_min=1, soft_max=16,
    )
    resolution: IntProperty(
        name="Resolution",
        description="Grid cells along the longest side of the band where the surface can be "
                    "(the grid is refined further to 4 nodes per lengthscale)",
        default=64, soft_min=8, soft_max=256,
    )
    seed: IntProperty(
        name="Seed",
        description="Random seed: the same seed and settings give the same meshes",
        default=0, min=0,
    )
    keep_volume: BoolProperty(
        name="Keep Volume",
        description="Also keep a Volume object holding each sampled field (density = -f) "
                    "as an OpenVDB file in the Volume Folder",
        default=False,
    )
    volume_directory: StringProperty(
        name="Volume Folder",
        description="Where kept OpenVDB files are written (// is relative to the .blend)",
        default="//gpis_volumes",
        subtype="DIR_PATH",
        options=_BLEND_RELATIVE_PATH,
    )

    _running = False  # one bake at a time
    _busy_message = "A GPIS bake is already running"

    def _read(self, context):
        return read_job(context, self)

    def _finish(self, job, baked, elapsed):
        stopped = len(baked) < job.count
        try:
            _, empty = bake_objects(job, baked)
        except Exception as exc:  # reported, with the files of this run removed
            return self._failed(job, exc)
        job.discard_files(keep=job.keep_volume and bool(baked))
        if empty:
            self.report({"WARNING"}, f"GPIS object '{job.source.name}': {_no_surface(empty)} (f does "
                                     "not change sign): no mesh object made for "
                                     f"{'it' if len(empty) == 1 else 'them'}")
        level, text = summary(job, baked, stopped)
        self.report({level}, text)
        return {"FINISHED"} if baked else {"CANCELLED"}

    def _failed(self, job, error):
        job.discard_files(keep=False)
        if isinstance(error, MemoryError):
            self.report({"ERROR"}, "GPIS sample mesh: out of memory; lower the Resolution")
            return {"CANCELLED"}
        return super()._failed(job, error)

    def _on_cancel(self, job):
        job.discard_files(keep=False)


CLASSES = (GPIS_OT_sample_mesh,)
