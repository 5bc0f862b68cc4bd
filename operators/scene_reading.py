"""Read a Blender scene into plain values for the GPIS core.

Everything here runs on Blender's main thread and copies what the render
needs (camera values, world-space triangle meshes, kernel parameters,
render options) so that the render itself can run in a worker thread
without touching Blender data.  Every problem raises :class:`SceneError`
with a message naming the object or setting, before anything is created.
"""

import os
from dataclasses import dataclass

import bpy
import numpy as np

from ..gpis_addon import folders, validation
from ..gpis_addon.limits import MEMORY_LIMIT
from ..gpis_addon.render.camera import Camera
from ..gpis_addon.gp.kernels import Matern32, Matern52, RationalQuadratic, SquaredExponential
from ..gpis_addon.render.materials import Material
from ..gpis_addon.render.passes import estimated_memory
from ..gpis_addon.validation import ArgumentError
from .properties import PASS_PROPERTIES

KERNELS = {
    "SQUARED_EXPONENTIAL": SquaredExponential,
    "MATERN32": Matern32,
    "MATERN52": Matern52,
    "RATIONAL_QUADRATIC": RationalQuadratic,
}

CAMERA_DATA_FIELDS = ("type", "lens", "sensor_width", "sensor_height", "sensor_fit",
                      "ortho_scale", "shift_x", "shift_y", "clip_start", "clip_end")
RENDER_FIELDS = ("resolution_x", "resolution_y", "resolution_percentage",
                 "pixel_aspect_x", "pixel_aspect_y")

# Refuse renders whose buffers alone would need more memory than this.
MEMORY_LIMIT_BYTES = MEMORY_LIMIT
# Bytes per pixel of each baked image (float32 RGBA).
BYTES_PER_IMAGE_PIXEL = 16
# A mesh is flat when its vertices lie this close to one plane, relative to its
# extent: float32 coordinates of a rotated plane scatter by ~1e-7.
FLAT_TOLERANCE = 1e-6
# Bytes per SDF grid node: float64 distance (and a float64 copy while built).
BYTES_PER_SDF_NODE = 16


class SceneError(ValueError):
    """A problem in the scene or settings, worded for the user."""


@dataclass(frozen=True)
class GPISObject:
    """One GPIS object as plain values: world-space mesh, kernel, affine mean."""

    name: str
    vertices: np.ndarray     # (V, 3) float64, world space
    triangles: np.ndarray    # (T, 3) int64 vertex indices
    kernel: object           # a gpis_addon.gp.kernels.Kernel
    mean_scale: float
    mean_offset: float
    material: object = None  # a gpis_addon.render.materials.Material (the Combined pass)
    boundary_edges: int = 0  # edges of the evaluated mesh used by exactly one face
    unapplied: tuple = ()    # its modifiers the depsgraph did not evaluate (unapplied_modifiers)

    @property
    def warnings(self):
        """The user's warnings about this object's mesh (a list, maybe empty)."""
        found = [open_mesh_warning(self.name, self.boundary_edges)]
        if self.unapplied:
            found.append(f"GPIS object '{self.name}' is disabled in viewports (itself or its "
                         "collection), so Blender does not evaluate it there: its modifiers "
                         f"({', '.join(self.unapplied)}) are not applied here (F12 applies its "
                         "render modifiers); enable it in viewports (the Outliner's screen "
                         "icon, on the object or its collection) to use them")
        return [text for text in found if text is not None]


def unapplied_modifiers(obj, depsgraph):
    """Names of ``obj``'s viewport modifiers that ``depsgraph`` left unevaluated: a
    viewport depsgraph does not evaluate an object disabled in viewports, whose
    ``evaluated_get`` is then the original, without its modifiers."""
    if obj.evaluated_get(depsgraph).is_evaluated:
        return ()
    return tuple(m.name for m in obj.modifiers if m.show_viewport)


def open_mesh_warning(name, boundary_edges):
    """Warning text for a mesh with ``boundary_edges`` > 0 (not closed), else None."""
    if boundary_edges == 0:
        return None
    return (f"GPIS object '{name}' is not closed: {boundary_edges} boundary "
            f"edge{'s' if boundary_edges != 1 else ''} (used by one face); its inside is "
            "only approximately defined (generalized winding number)")


def boundary_edge_count(mesh):
    """Edges of ``mesh`` used by exactly one face: 0 for a closed mesh."""
    edge_of_loop = np.empty(len(mesh.loops), dtype=np.int64)
    mesh.loops.foreach_get("edge_index", edge_of_loop)
    uses = np.bincount(edge_of_loop, minlength=len(mesh.edges))
    return int(np.count_nonzero(uses == 1))


@dataclass(frozen=True)
class RenderOptions:
    """Keyword arguments of ``render_passes`` taken from ``Scene.gpis_render``."""

    samples: int
    passes: tuple
    method: str
    eta: float
    n_steps: int
    n_max: object            # int or None
    seed: int
    workers: int = 1         # worker processes: the scene's Performance > Threads

    def as_kwargs(self):
        return dict(samples=self.samples, passes=self.passes, method=self.method, eta=self.eta,
                    n_steps=self.n_steps, n_max=self.n_max, seed=self.seed, workers=self.workers)


def _positive(owner, label, value):
    """``validation.setting_positive``, its error worded for ``owner``'s ``label``."""
    try:
        return validation.setting_positive(label, value)
    except ArgumentError as exc:
        raise SceneError(f"{owner}: {exc}") from None


def _finite(owner, label, value):
    """``validation.setting_finite``, its error worded for ``owner``'s ``label``."""
    try:
        return validation.setting_finite(label, value)
    except ArgumentError as exc:
        raise SceneError(f"{owner}: {exc}") from None


def read_camera(scene, depsgraph):
    """The scene camera and render size as a :class:`Camera`."""
    if scene.camera is None:
        raise SceneError(f"Scene '{scene.name}' has no active camera")
    if scene.camera.type != "CAMERA":
        raise SceneError(f"The active camera '{scene.camera.name}' is not a camera object")
    cam = scene.camera.evaluated_get(depsgraph)
    if cam.data.type not in ("PERSP", "ORTHO"):
        raise SceneError(f"Camera '{scene.camera.name}': panoramic cameras are not supported "
                         "(use Perspective or Orthographic)")
    values = {name: getattr(cam.data, name) for name in CAMERA_DATA_FIELDS}
    values.update({name: getattr(scene.render, name) for name in RENDER_FIELDS})
    try:
        return Camera(matrix_world=np.array(cam.matrix_world), **values)
    except ArgumentError as exc:
        raise SceneError(f"Camera '{scene.camera.name}': {exc}") from None


def ignored_effects(scene, depsgraph):
    """Warnings for the scene's camera effects that GPIS does not render: the
    camera's depth of field and the scene's motion blur."""
    warnings = []
    if scene.camera is not None and scene.camera.type == "CAMERA":
        if scene.camera.evaluated_get(depsgraph).data.dof.use_dof:
            warnings.append(f"Camera '{scene.camera.name}': Depth of Field is ignored; GPIS "
                            "renders through a pinhole, everything in focus")
    if scene.render.use_motion_blur:
        warnings.append("Motion Blur is ignored; GPIS renders each frame at one instant")
    return warnings


def _world_mesh(obj, depsgraph):
    """World-space vertices (V, 3), triangles (T, 3) and the number of boundary
    edges (``boundary_edge_count``) of the evaluated mesh.

    A transform ``M`` with ``det M < 0`` (a mirror: an odd number of negative
    scales, with or without a parent's shear) turns the mesh inside out: the
    face normal ``(b - a) x (c - a)`` of a local triangle maps to
    ``det(M) M^-T n``, pointing inward.  Such triangles are rewound
    (``c, b, a``) so that the world-space winding keeps the outward normals the
    signed distance's sign rules rely on."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        n_vertices = len(mesh.vertices)
        local = np.empty(n_vertices * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", local)
        triangles = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", triangles)
        boundary_edges = boundary_edge_count(mesh)
    finally:
        evaluated.to_mesh_clear()
    matrix = np.array(evaluated.matrix_world, dtype=np.float64)
    vertices = local.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    triangles = triangles.reshape(-1, 3).astype(np.int64)
    if np.linalg.det(matrix[:3, :3]) < 0.0:
        triangles = triangles[:, ::-1].copy()
    return vertices, triangles, boundary_edges


def _check_mesh(name, vertices, triangles, kind="GPIS object"):
    """SceneError naming the ``kind`` of object (a GPIS object, a holdout) when its
    world-space mesh has no faces, non-finite vertices, no area, or no volume."""
    if len(triangles) == 0:
        raise SceneError(f"{kind} '{name}': the mesh has no faces")
    if not np.all(np.isfinite(vertices)):
        raise SceneError(f"{kind} '{name}': the mesh has non-finite vertex coordinates")
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    extent = float(np.max(np.ptp(vertices[np.unique(triangles)], axis=0)))
    if not extent > 0.0 or not np.max(area) > 1e-12 * extent**2:
        raise SceneError(f"{kind} '{name}': the mesh is degenerate (all faces have zero area)")
    # Flat: every vertex within float32 rounding (FLAT_TOLERANCE of the extent)
    # of the least-squares plane, the eigenvector of the smallest eigenvalue of
    # the vertices' scatter matrix.  Such a mesh encloses no volume.
    used = vertices[np.unique(triangles)]
    centred = used - used.mean(axis=0)
    normal = np.linalg.eigh(centred.T @ centred)[1][:, 0]
    if np.max(np.abs(centred @ normal)) <= FLAT_TOLERANCE * extent:
        raise SceneError(f"{kind} '{name}': the mesh is flat (all its vertices lie in one "
                         "plane), so it encloses no volume; give it thickness (Solidify)"
                         + (" or take it out of the Holdout collection" if kind == "Holdout" else ""))


def _rotation(obj):
    """Proper world rotation of the object's axes: the polar factor ``Q = U V^T``
    of its 3x3 matrix ``M = U S V^T`` (scale and shear removed), negated when
    ``det M < 0``.

    For ``M = R diag(s)`` (rotation ``R``, scales ``s``) ``Q = R diag(sign s)``:
    column ``i`` is the object's axis ``i`` up to its sign.  A mirror makes
    ``Q`` improper; ``-Q`` is then a rotation (``det(-Q) = -det Q`` in 3D) whose
    columns are still those axes, so an anisotropic kernel's precision
    ``R diag(l^-2) R^T``, blind to the columns' signs, measures each
    lengthscale along its own local axis in mirrored objects too."""
    u, _, vt = np.linalg.svd(np.array(obj.matrix_world, dtype=np.float64)[:3, :3])
    rotation = u @ vt
    return -rotation if np.linalg.det(rotation) < 0.0 else rotation


def read_kernel(obj, settings):
    """The object's kernel from its GPIS settings."""
    owner = f"GPIS object '{obj.name}'"
    sigma = _positive(owner, "Sigma", settings.sigma)
    if settings.anisotropic:
        lengthscale = tuple(_positive(owner, f"Lengthscale {axis}", value)
                            for axis, value in zip("XYZ", settings.lengthscales))
        rotation = _rotation(obj)
    else:
        lengthscale = _positive(owner, "Lengthscale", settings.lengthscale)
        rotation = None
    kernel_class = KERNELS[settings.kernel]
    extra = ()
    if kernel_class is RationalQuadratic:
        extra = (_positive(owner, "Alpha", settings.rq_alpha),)
    try:
        return kernel_class(sigma, lengthscale, *extra, rotation=rotation)
    except ArgumentError as exc:
        raise SceneError(f"{owner}: {exc}") from None


def read_material(obj, settings):
    """The object's material for the Combined pass: its colour and mirror fraction."""
    mirror = {"DIFFUSE": 0.0, "MIRROR": 1.0}.get(settings.surface, settings.mirror_mix)
    try:
        return Material(tuple(settings.color), float(mirror))
    except ArgumentError as exc:
        raise SceneError(f"GPIS object '{obj.name}': {exc}") from None


def object_kind(obj):
    """``"a mesh"``, ``"an empty"``, ...: the kind of ``obj`` for a message."""
    kind = obj.type.lower()
    return f"{'an' if kind[0] in 'aeiou' else 'a'} {kind}"


def _frame_object(obj, depsgraph):
    """``obj`` as it is in the frame of ``depsgraph``: a render's evaluated
    copy holds the frame's animated values (Render visibility, the GPIS
    settings), which are not flushed back to the originals; a viewport's
    frame is the scene's, which the originals hold."""
    return obj.evaluated_get(depsgraph) if depsgraph.mode == "RENDER" else obj


def renderable_objects(view_layer, depsgraph):
    """A test ``renderable(obj)``: whether ``obj`` renders in ``view_layer`` at the
    frame of ``depsgraph``, as Blender decides it: its own Render visibility
    is on in the frame, and one of its collections is neither excluded from
    the view layer nor under (or itself) a collection whose Render
    visibility is off."""
    shown = set()  # the objects of those collections, found once (O(links), not per object)
    pending = [view_layer.layer_collection]
    while pending:
        layer = pending.pop()
        if layer.exclude or layer.collection.hide_render:
            continue
        shown.update(obj.as_pointer() for obj in layer.collection.objects)
        pending.extend(layer.children)

    def renderable(obj):
        return obj.as_pointer() in shown and not _frame_object(obj, depsgraph).hide_render
    return renderable


def read_gpis_objects(scene, view_layer, depsgraph, allow_none=False):
    """Every renderable object with GPIS enabled (in the frame of ``depsgraph``),
    as :class:`GPISObject`; SceneError when there is none, unless ``allow_none``."""
    objects = []
    renderable = renderable_objects(view_layer, depsgraph)
    for obj in scene.objects:
        if not renderable(obj):
            continue
        obj = _frame_object(obj, depsgraph)
        if not obj.gpis.enabled:
            continue
        if obj.type != "MESH":
            raise SceneError(f"GPIS object '{obj.name}' is not a mesh "
                             f"(it is {object_kind(obj)} object)")
        settings = obj.gpis
        kernel = read_kernel(obj, settings)
        owner = f"GPIS object '{obj.name}'"
        mean_scale = _positive(owner, "Mean Scale", settings.mean_scale)
        mean_offset = _finite(owner, "Mean Offset", settings.mean_offset)
        vertices, triangles, boundary_edges = _world_mesh(obj, depsgraph)
        _check_mesh(obj.name, vertices, triangles)
        objects.append(GPISObject(obj.name, vertices, triangles, kernel, mean_scale, mean_offset,
                                  read_material(obj, settings), boundary_edges,
                                  unapplied_modifiers(obj, depsgraph)))
    if not objects and not allow_none:
        raise SceneError(f"Scene '{scene.name}' has no renderable object with GPIS enabled "
                         "(Object properties > GPIS)")
    return objects


def read_workers(scene):
    """Worker processes of the scene's jobs: its Performance > Threads."""
    return max(int(scene.render.threads), 1)


def read_render_options(settings, workers=1, passes=None):
    """``render_passes`` options from ``Scene.gpis_render``, with ``workers``
    processes (``read_workers``); ``passes`` replaces the operator's pass
    toggles (F12 renders the view layer's passes)."""
    owner = "GPIS render settings"
    try:  # the adaptive step bounds; the culling band of both methods
        eta = validation.open_unit_interval("Eta", settings.eta)
    except ArgumentError as exc:
        raise SceneError(f"{owner}: {exc}") from None
    if passes is None:
        passes = settings.enabled_passes()
    if not passes:
        raise SceneError(f"{owner}: no pass is selected "
                         f"(choose from {', '.join(name for name, _ in PASS_PROPERTIES)})")
    n_max = int(settings.n_max)
    if n_max == 1:
        raise SceneError(f"{owner}: Max Conditioning must be 0 (the default window) or at least 2, "
                         "got 1")
    return RenderOptions(samples=int(settings.samples), passes=passes,
                         method=settings.method.lower(), eta=eta,
                         n_steps=int(settings.n_steps), n_max=n_max or None,
                         seed=int(settings.seed), workers=workers)


def check_render_memory(camera, options, sdf_resolution, n_objects):
    """``check_memory`` of a render with ``options`` (``RenderOptions``): their
    passes, processes and samples, and N with the uniform method."""
    check_memory(camera, options.passes, sdf_resolution, n_objects, options.workers, options.samples,
                 options.n_steps if options.method == "uniform" else None)


def check_memory(camera, passes, sdf_resolution, n_objects, workers=1, samples=1, n_steps=None):
    """Refuse renders whose buffers, images and SDF grids exceed MEMORY_LIMIT_BYTES
    (``n_steps``: the uniform method's N, whose covariances count too)."""
    needed = estimated_memory(camera, passes, n_objects, workers, samples, n_steps=n_steps)
    if n_steps is not None:
        covariances = needed - estimated_memory(camera, passes, n_objects, workers, samples)
        if covariances > MEMORY_LIMIT_BYTES:
            raise SceneError(
                f"GPIS render settings: N: the uniform method's covariances need about "
                f"{covariances / 2**30:.1f} GiB at N = {n_steps} (limit "
                f"{MEMORY_LIMIT_BYTES / 2**30:.0f} GiB): lower N")
    needed += camera.width * camera.height * BYTES_PER_IMAGE_PIXEL * len(passes)
    needed += n_objects * (sdf_resolution + 1) ** 3 * BYTES_PER_SDF_NODE
    if needed > MEMORY_LIMIT_BYTES:
        processes = f" on {workers} processes" if workers > 1 else ""
        uniform = "" if n_steps is None else f", uniform N = {n_steps}"
        settings = ["the resolution", "its percentage", "the SDF resolution"]
        if n_steps is not None:
            settings.append("N")
        if workers > 1:
            settings.append("the Processes (Performance > Threads)")
        raise SceneError(
            f"The render needs about {needed / 2**30:.1f} GiB for {camera.width} x {camera.height} "
            f"pixels and SDF resolution {sdf_resolution}{uniform}{processes} (limit "
            f"{MEMORY_LIMIT_BYTES / 2**30:.0f} GiB): lower {', '.join(settings[:-1])} or {settings[-1]}")


def absolute_path(owner, text, what):
    """``text`` made absolute as Blender does ("//" is the .blend file's folder);
    a relative path in an unsaved file is refused, naming ``what``."""
    if text.startswith("//") and not bpy.data.filepath:
        raise SceneError(f"{owner}: {what} is relative to the .blend file, which is not saved "
                         "yet (save it or use an absolute path)")
    return os.path.abspath(bpy.path.abspath(text))


def require_no_file_in_the_way(owner, folder):
    """``folder`` exists or could be made: no file stands where one of its folders would."""
    try:
        folders.require_no_file_in_the_way(folder)
    except folders.FolderError as exc:
        raise SceneError(f"{owner}: {exc}") from None


def prepare_folder(owner, folder):
    """Create ``folder`` and test it for writing (``gpis_addon.folders.prepare_folder``),
    so that a render never starts for a file it cannot write; returns the folders
    created, outermost first."""
    try:
        return folders.prepare_folder(folder)
    except folders.FolderError as exc:
        raise SceneError(f"{owner}: {exc}") from None


def read_output_path(settings):
    """Absolute output path ending in ``.exr`` (added when missing), or None for
    no file.  Its folder is checked by ``prepare_folder`` once all else is read."""
    path = settings.output_path.strip()
    if not path:
        return None
    owner = "GPIS render settings"
    path = absolute_path(owner, path, "the output path")
    if os.path.isdir(path):
        raise SceneError(f"{owner}: the output path '{path}' is a folder")
    if not path.lower().endswith(".exr"):
        path += ".exr"
    if os.path.isdir(path):
        raise SceneError(f"{owner}: the output path '{path}' is a folder")
    require_no_file_in_the_way(owner, os.path.dirname(path))
    return path
