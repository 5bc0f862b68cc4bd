"""Panels: GPIS settings in the Object tab, the renderer in the Render tab.

The Render and View Layer panels show under the GPIS render engine only;
Object > GPIS shows under every engine, since its settings and the bake
operators work whatever renders the scene.  Blender's own panels show for
an engine listed in their ``COMPAT_ENGINES``: ``register_extras`` adds GPIS
to those of the panels that apply to it (``engine_panels``).
"""

import math

import bpy

from ..gpis_addon.geometry.mesh_sdf import MIN_RESOLUTION
from ..gpis_addon.workers import dask_installed
from .cost_estimate import stored_estimate
from .engine_job import ENGINE_ID
from .properties import PASS_PROPERTIES
from .render_job import MAX_SDF_RESOLUTION, THIN_CELLS, thinness, truncation_band
from .scene_reading import SceneError, _check_mesh, _world_mesh, boundary_edge_count

# Evaluated mesh (pointer, loop and edge counts) -> its boundary edges: panels
# redraw often, the count changes only with the mesh.
_BOUNDARY_EDGES = {}


def evaluated_boundary_edges(obj):
    """Boundary edges of ``obj``'s evaluated mesh (after modifiers), as the render reads it."""
    mesh = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    key = (mesh.as_pointer(), len(mesh.loops), len(mesh.edges))
    if key not in _BOUNDARY_EDGES:
        if len(_BOUNDARY_EDGES) > 64:
            _BOUNDARY_EDGES.clear()
        _BOUNDARY_EDGES[key] = boundary_edge_count(mesh)
    return _BOUNDARY_EDGES[key]

# (evaluated mesh, its counts and bounding box, its transform, the settings of
# its grid) -> render_job.thinness. The bounding box tells apart meshes of
# the same counts at one address (a mesh freed and another made); reading
# every vertex on each redraw would take 70 ms for a million vertices.
_THINNESS = {}


def evaluated_thinness(obj, scene):
    """``render_job.thinness`` of ``obj``'s evaluated mesh in world space, at the
    scene's SDF Resolution and with the render's truncation band, or None: an
    open, flat or degenerate mesh, or settings the render refuses (it says
    so itself when it starts)."""
    settings = obj.gpis
    sigma, scale, offset = settings.sigma, settings.mean_scale, settings.mean_offset
    resolution = scene.gpis_render.sdf_resolution
    if not (math.isfinite(sigma) and sigma > 0.0 and math.isfinite(scale) and scale > 0.0
            and math.isfinite(offset) and MIN_RESOLUTION <= resolution <= MAX_SDF_RESOLUTION):
        return None
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.data
    key = (mesh.as_pointer(), len(mesh.loops), len(mesh.edges),
           tuple(value for corner in evaluated.bound_box for value in corner),
           tuple(value for row in evaluated.matrix_world for value in row), resolution, sigma, scale, offset)
    if key not in _THINNESS:
        if len(_THINNESS) > 64:
            _THINNESS.clear()
        vertices, triangles, boundary_edges = _world_mesh(obj, depsgraph)
        thin = None
        if boundary_edges == 0:
            try:
                _check_mesh(obj.name, vertices, triangles)
                thin = thinness(vertices, triangles, resolution, truncation_band(sigma, offset, scale))
            except SceneError:
                pass
        _THINNESS[key] = thin
    return _THINNESS[key]


# Blender panels open to its own renderer (BLENDER_RENDER) that do not apply
# to GPIS, by name prefix: materials and textures (GPIS has its own colour and
# surface), particles, Grease Pencil, Freestyle, Simplify, stereo views and
# the light preview (GPIS renders no previews).
FOREIGN_PANEL_PREFIXES = (
    "MATERIAL_PT_", "EEVEE_", "TEXTURE_PT_", "PARTICLE_PT_", "RENDER_PT_gpencil",
    "RENDER_PT_grease_pencil", "RENDER_PT_freestyle", "VIEWLAYER_PT_freestyle",
    "RENDER_PT_simplify", "RENDER_PT_stereoscopy", "DATA_PT_camera_stereoscopy",
    "RENDER_PT_output_views", "DATA_PT_preview",
)
_opened = []  # the COMPAT_ENGINES sets GPIS was added to


def _gpis_only(cls):
    """A panel shown under the GPIS engine only."""
    cls.COMPAT_ENGINES = {ENGINE_ID}
    cls.poll = classmethod(lambda c, context: context.engine in c.COMPAT_ENGINES)
    return cls


def engine_panels():
    """Blender's panels GPIS is added to: those open to BLENDER_RENDER, but the foreign ones."""
    return [p for p in bpy.types.Panel.__subclasses__()
            if "BLENDER_RENDER" in getattr(p, "COMPAT_ENGINES", ())
            and not p.__name__.startswith(FOREIGN_PANEL_PREFIXES)]


def register_extras():
    for panel in engine_panels():
        if ENGINE_ID not in panel.COMPAT_ENGINES:
            panel.COMPAT_ENGINES.add(ENGINE_ID)
            _opened.append(panel.COMPAT_ENGINES)


def unregister_extras():
    while _opened:
        _opened.pop().discard(ENGINE_ID)


def _inactive_unless(layout, used):
    """A row drawn greyed out when its setting does not apply."""
    row = layout.row()
    row.active = used
    return row


class OBJECT_PT_gpis(bpy.types.Panel):
    """Object properties > GPIS: the prior of this object's surface."""

    bl_label = "GPIS"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == "MESH"

    def draw_header(self, context):
        self.layout.prop(context.object.gpis, "enabled", text="")

    def draw(self, context):
        settings = context.object.gpis
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        layout.active = settings.enabled

        boundary_edges = evaluated_boundary_edges(context.object)
        if boundary_edges:
            col = layout.column()
            col.label(text=f"Not closed: {boundary_edges} boundary "
                           f"edge{'s' if boundary_edges != 1 else ''}", icon="ERROR")
            col.label(text="its inside is only approximately defined")
        thin = evaluated_thinness(context.object, context.scene)
        if thin is not None:
            thickness, cell, needed = thin
            col = layout.column()
            col.label(text=f"Thin: {thickness:.3g} on average, under {THIN_CELLS:g} SDF cells "
                           f"({cell:.3g} each)", icon="ERROR")
            col.label(text=f"may render with holes: SDF Resolution {needed} or thicker"
                      if needed is not None else "may render with holes: make it thicker")

        col = layout.column()
        col.prop(settings, "kernel")
        col.prop(settings, "sigma")
        col.prop(settings, "anisotropic")
        _inactive_unless(col, not settings.anisotropic).prop(settings, "lengthscale")
        _inactive_unless(col, settings.anisotropic).prop(settings, "lengthscales")
        _inactive_unless(col, settings.kernel == "RATIONAL_QUADRATIC").prop(settings, "rq_alpha")

        col = layout.column(heading="Mean")
        col.prop(settings, "mean_scale", text="Scale")
        col.prop(settings, "mean_offset", text="Offset")
        layout.prop(settings, "color")
        layout.prop(settings, "surface")
        _inactive_unless(layout, settings.surface == "MIX").prop(settings, "mirror_mix")
        layout.operator("gpis.sample_mesh", icon="MESH_ICOSPHERE")
        layout.operator("gpis.composite_setup", icon="NODE_COMPOSITING")


@_gpis_only
class RENDER_PT_gpis(bpy.types.Panel):
    """Render properties > GPIS: marching method, samples, baked passes, output."""

    bl_label = "GPIS"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"

    def draw(self, context):
        settings = context.scene.gpis_render
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False

        col = layout.column()
        col.prop(settings, "method")
        _inactive_unless(col, settings.method == "ADAPTIVE").prop(settings, "eta")
        _inactive_unless(col, settings.method == "UNIFORM").prop(settings, "n_steps")
        col.prop(settings, "n_max")

        col = layout.column()
        col.prop(settings, "samples")
        col.prop(settings, "seed")
        col.prop(settings, "sdf_resolution")
        render = context.scene.render
        col.prop(render, "threads_mode", text="Processes")
        _inactive_unless(col, render.threads_mode == "FIXED").prop(render, "threads")
        if dask_installed():
            col.prop(settings, "scheduler")

        col = layout.column(heading="Baked Passes", align=True)
        for _, prop in PASS_PROPERTIES:
            col.prop(settings, prop)

        shaded = settings.pass_combined or settings.pass_combined_error
        col = layout.column()
        col.active = shaded
        col.prop(settings, "max_bounces")
        col.prop(settings, "memory_model")
        col.label(text="Combined: GPIS objects under the scene's lights and world;", icon="INFO")
        col.label(text="meshes without GPIS are ignored (not seen, cast no shadow)")

        layout.prop(settings, "output_path")
        row = layout.row()
        row.operator("gpis.estimate_cost", icon="TIME")
        estimate = stored_estimate(context.scene)
        if estimate:
            layout.label(text=estimate, icon="INFO")
        layout.operator("gpis.render_passes", icon="RENDER_STILL")


@_gpis_only
class VIEWLAYER_PT_gpis_passes(bpy.types.Panel):
    """View Layer properties > Passes: what F12 writes into the Render Result."""

    bl_label = "Passes"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "view_layer"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        view_layer = context.view_layer
        settings = context.scene.gpis_render
        col = layout.column(heading="Data", align=True)
        col.prop(view_layer, "use_pass_z")
        col.prop(view_layer, "use_pass_normal")
        col.prop(view_layer, "use_pass_position")
        col = layout.column(heading="GPIS", align=True)
        col.prop(settings, "pass_combined", text="Shaded Combined")
        col.prop(settings, "pass_samples", text="GPIS Samples")
        col.prop(settings, "pass_combined_error", text="GPIS Combined Error")
        if not settings.pass_combined:
            layout.label(text="Combined shows the coverage (Alpha) in white", icon="INFO")


CLASSES = (OBJECT_PT_gpis, RENDER_PT_gpis, VIEWLAYER_PT_gpis_passes)
