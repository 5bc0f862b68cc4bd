"""Panels follow the render engine; operators record undo steps."""

import importlib

import bpy
import pytest

ENGINES = ("GPIS", "CYCLES", "BLENDER_EEVEE", "BLENDER_WORKBENCH")


@pytest.fixture
def mesh_scene(empty_file):
    bpy.ops.mesh.primitive_cube_add()
    return bpy.context


@pytest.mark.parametrize("engine", ENGINES)
def test_render_panels_show_under_gpis_only_and_the_object_panel_everywhere(mesh_scene,
                                                                            engine):
    bpy.context.scene.render.engine = engine
    assert bpy.context.engine == engine
    gpis = engine == "GPIS"
    assert bpy.types.RENDER_PT_gpis.poll(bpy.context) is gpis
    assert bpy.types.VIEWLAYER_PT_gpis_passes.poll(bpy.context) is gpis
    assert bpy.types.OBJECT_PT_gpis.poll(bpy.context)


def test_blenders_own_panels_that_apply_show_under_gpis(mesh_scene):
    bpy.context.scene.render.engine = "GPIS"
    for name in ("RENDER_PT_format", "RENDER_PT_frame_range", "RENDER_PT_output",
                 "RENDER_PT_color_management", "RENDER_PT_post_processing", "DATA_PT_lens",
                 "DATA_PT_light", "OBJECT_PT_visibility"):
        assert "GPIS" in getattr(bpy.types, name).COMPAT_ENGINES, name
    for name in ("MATERIAL_PT_custom_props", "RENDER_PT_freestyle", "PARTICLE_PT_render"):
        assert "GPIS" not in getattr(bpy.types, name).COMPAT_ENGINES, name


def test_unregistering_closes_blenders_panels_again(extension):
    panels = importlib.import_module(extension + ".operators.panels")
    opened = [p for p in panels.engine_panels() if "GPIS" in p.COMPAT_ENGINES]
    assert opened
    panels.unregister_extras()
    try:
        assert not any("GPIS" in p.COMPAT_ENGINES for p in opened)
    finally:
        panels.register_extras()
    assert all("GPIS" in p.COMPAT_ENGINES for p in opened)


def test_every_gpis_operator_records_an_undo_step(empty_file):
    names = [name for name in dir(bpy.ops.gpis) if not name.startswith("_")]
    assert {"render_passes", "sample_mesh", "error_report"} <= set(names)
    for name in names:
        assert "UNDO" in getattr(bpy.types, f"GPIS_OT_{name}").bl_options, name
