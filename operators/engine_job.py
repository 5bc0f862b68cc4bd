"""What one frame of the GPIS engine renders: the passes of a view layer, the
frame's seed and its job (the scene read from the frame's depsgraph, with the
view layer's holdouts); shared by F12 (``engine``) and the viewport
(``engine_viewport``).
"""

from dataclasses import dataclass, replace

import numpy as np

from ..gpis_addon.gp.kernels import SquaredExponential
from ..gpis_addon.render.materials import Material
from ..gpis_addon.render.passes import BACKGROUND_DEPTH, PASS_CHANNELS
from .render_job import RenderJob, read_scheduler, read_sdf_resolution
from .scene_lighting import read_shading
from .scene_reading import (
    GPISObject,
    _check_mesh,
    _frame_object,
    _world_mesh,
    check_render_memory,
    ignored_effects,
    read_camera,
    read_gpis_objects,
    read_render_options,
    read_workers,
    renderable_objects,
)

ENGINE_ID = "GPIS"
# spawn_key stream of the frame seeds (render_passes keys its own streams
# under the seed it is given, so any constant works; this one names them).
FRAME_STREAM = 3
# Blender's frame numbers lie within +-1048574: mod 2^32 keeps them apart.
FRAME_MODULUS = 2**32
# A holdout is the zero set of its mesh's signed distance plus a GP of this
# sigma and lengthscale (fractions of the mesh's extent): a surface with
# sigma practically 0, located to the SDF grid's accuracy.
HOLDOUT_SIGMA = 1e-4
HOLDOUT_LENGTHSCALE = 0.05


def frame_seed(seed, frame):
    """The ``render_passes`` seed of frame ``frame`` for the scene seed ``seed``:
    31 bits of ``SeedSequence(seed, spawn_key=(FRAME_STREAM, frame mod 2^32))``,
    so different frames draw independent streams, and the seed fits the
    scene's Seed setting (a frame can be rendered again by the operator)."""
    ss = np.random.SeedSequence(int(seed), spawn_key=(FRAME_STREAM, int(frame) % FRAME_MODULUS))
    return int(ss.generate_state(1, dtype=np.uint32)[0] >> np.uint32(1))


@dataclass(frozen=True)
class EnginePass:
    """A pass of the Render Result: Blender's name, channel ids and socket type,
    and the GPIS core pass it shows."""

    name: str
    chan_id: str
    kind: str
    core: str

    @property
    def channels(self):
        return len(self.chan_id)


COMBINED = EnginePass("Combined", "RGBA", "COLOR", "Combined")
# Passes after Combined: (pass, whether the scene and view layer ask for it).
OPTIONAL_PASSES = (
    (EnginePass("Depth", "Z", "VALUE", "Depth"), lambda settings, layer: layer.use_pass_z),
    (EnginePass("Normal", "XYZ", "VECTOR", "Normal"),
     lambda settings, layer: layer.use_pass_normal),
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
    if engine_pass == COMBINED and "Combined" not in passes:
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


@dataclass
class EngineJob(RenderJob):
    """A ``RenderJob`` with ``holdouts``: the indices of its objects that only hide
    the others (``render_passes(holdouts=...)``)."""

    holdouts: frozenset = frozenset()

    def render_kwargs(self):
        """``render_passes`` keywords besides the fields, camera and callbacks."""
        return dict(shading=self.shading, holdouts=self.holdouts, **self.options.as_kwargs())


def _holdout_collections(layer_collection, inherited=False):
    """The collections marked Holdout in a view layer (a child inherits it)."""
    holdout = inherited or layer_collection.holdout
    if holdout:
        yield layer_collection.collection
    for child in layer_collection.children:
        if not child.exclude:
            yield from _holdout_collections(child, holdout)


def read_holdouts(view_layer, depsgraph):
    """The renderable meshes without GPIS in the view layer's Holdout collections,
    as ``GPISObject`` holdouts: their own surface (``HOLDOUT_SIGMA``), black."""
    seen, holdouts = set(), []
    renderable = renderable_objects(view_layer, depsgraph)
    for collection in _holdout_collections(view_layer.layer_collection):
        for obj in collection.all_objects:
            if (obj.name in seen or obj.type != "MESH" or not renderable(obj)
                    or _frame_object(obj, depsgraph).gpis.enabled):
                continue
            seen.add(obj.name)
            vertices, triangles, boundary_edges = _world_mesh(obj, depsgraph)
            _check_mesh(obj.name, vertices, triangles, kind="Holdout")
            extent = float(np.max(np.ptp(vertices, axis=0)))
            kernel = SquaredExponential(HOLDOUT_SIGMA * extent, HOLDOUT_LENGTHSCALE * extent)
            holdouts.append(GPISObject(obj.name, vertices, triangles, kernel, 1.0, 0.0,
                                       Material((0.0, 0.0, 0.0)), boundary_edges))
    return holdouts


def read_engine_job(depsgraph, camera=None, workers=None, cluster=False, allow_empty=False):
    """The ``EngineJob`` of the frame and view layer of ``depsgraph`` (SceneError on a
    problem): the readers of ``render_job.read_job`` on the evaluated scene, with the
    passes of the view layer, the seed of the frame, no output file, and the
    meshes of the view layer's Holdout collections as holdouts (``read_holdouts``).
    ``camera`` (a core ``Camera``) and ``workers`` replace the scene camera and
    its Performance > Threads when given (the viewport's view, one process).
    With ``cluster`` the job runs on the scene's Dask Scheduler when it has one
    (``render_job.read_scheduler``). With ``allow_empty`` a frame without a
    renderable GPIS object (its checkbox or visibility keyframed off in an
    animation) is a job of no objects, with a warning, instead of SceneError."""
    scene = depsgraph.scene_eval
    view_layer = depsgraph.view_layer
    settings = scene.gpis_render
    ignored = ()
    if camera is None:
        camera = read_camera(scene, depsgraph)
        ignored = tuple(ignored_effects(scene, depsgraph))
    options = read_render_options(settings, read_workers(scene) if workers is None else workers,
                                  passes=core_passes(settings, view_layer))
    options = replace(options, seed=frame_seed(options.seed, scene.frame_current))
    sdf_resolution = read_sdf_resolution(settings)
    objects = read_gpis_objects(scene, view_layer, depsgraph, allow_none=allow_empty)
    if not objects:
        empty = (f"Frame {scene.frame_current}: scene '{scene.name}' has no renderable object with "
                 "GPIS enabled; the frame is empty (transparent)")
        return EngineJob(camera, [], options, sdf_resolution, None, None, ignored=ignored + (empty,))
    holdouts = read_holdouts(view_layer, depsgraph)
    objects += holdouts
    check_render_memory(camera, options, sdf_resolution, len(objects))
    shading = None
    if settings.pass_combined or settings.pass_combined_error:
        shading = read_shading(scene, view_layer, depsgraph, objects)
    scheduler, ignored_scheduler = read_scheduler(settings) if cluster else (None, "")
    return EngineJob(camera, objects, options, sdf_resolution, None, shading,
                     scheduler=scheduler, ignored_scheduler=ignored_scheduler,
                     ignored=ignored,
                     holdouts=frozenset(range(len(objects) - len(holdouts), len(objects))))
