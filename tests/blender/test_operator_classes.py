"""Every GPIS operator stays reachable from Python after registration.

Registering a subclass of a registered operator class makes Blender lose the
parent's Python class ("unable to get Python class for RNA struct"), and the
parent's poll() then fails; the operators share a plain mixin instead.
"""

import bpy
import pytest

OPERATORS = ["render_passes", "error_report", "sample_mesh"]


@pytest.mark.parametrize("name", OPERATORS)
def test_operator_class_resolves(empty_file, name):
    op = getattr(bpy.ops.gpis, name)
    rna = op.get_rna_type()
    assert rna.identifier == f"GPIS_OT_{name}"
    cls = getattr(bpy.types, f"GPIS_OT_{name}")
    assert cls.bl_idname == f"gpis.{name}"


def test_render_poll_passes_on_a_scene(empty_file):
    assert bpy.ops.gpis.render_passes.poll()
    assert bpy.ops.gpis.error_report.poll()
