"""Panels: GPIS settings in the Object tab, the renderer in the Render tab."""

import bpy

from .properties import PASS_PROPERTIES
from .scene_reading import boundary_edge_count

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


class RENDER_PT_gpis(bpy.types.Panel):
    """Render properties > GPIS: marching method, samples, passes, output."""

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

        col = layout.column(heading="Passes", align=True)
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
        layout.operator("gpis.render_passes", icon="RENDER_STILL")


CLASSES = (OBJECT_PT_gpis, RENDER_PT_gpis)
