"""GPIS settings persist in .blend files and the panels show all of them."""

import importlib
import math
import types

import bpy
import pytest


OBJECT_VALUES = {
    "enabled": True,
    "kernel": "RATIONAL_QUADRATIC",
    "sigma": 0.125,
    "lengthscale": 0.375,
    "anisotropic": True,
    "lengthscales": (0.25, 0.5, 0.75),
    "rq_alpha": 2.5,
    "mean_scale": 1.5,
    "mean_offset": -0.0625,
    "color": (0.25, 0.5, 1.0),
}

SCENE_VALUES = {
    "method": "UNIFORM",
    "eta": 0.0078125,
    "n_steps": 48,
    "n_max": 24,
    "samples": 3,
    "seed": 17,
    "pass_alpha": False,
    "pass_depth": True,
    "pass_normal": False,
    "pass_position": True,
    "pass_samples": True,
    "output_path": "//out/frame.exr",
    "sdf_resolution": 96,
}


def _assert_settings(settings, expected):
    for name, value in expected.items():
        got = getattr(settings, name)
        if isinstance(value, tuple):
            assert tuple(got) == pytest.approx(value), name
        elif isinstance(value, float):
            assert got == pytest.approx(value, rel=1e-7), name
        else:
            assert got == value, name


def test_settings_survive_save_and_reload(empty_file, tmp_path):
    mesh = bpy.data.meshes.new("Blob")
    obj = bpy.data.objects.new("Blob", mesh)
    bpy.context.scene.collection.objects.link(obj)
    for name, value in OBJECT_VALUES.items():
        setattr(obj.gpis, name, value)
    for name, value in SCENE_VALUES.items():
        setattr(bpy.context.scene.gpis_render, name, value)

    path = str(tmp_path / "settings.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_homefile(use_empty=True)
    assert "Blob" not in bpy.data.objects
    bpy.ops.wm.open_mainfile(filepath=path)

    _assert_settings(bpy.data.objects["Blob"].gpis, OBJECT_VALUES)
    _assert_settings(bpy.context.scene.gpis_render, SCENE_VALUES)


def test_enabled_passes_follow_the_toggles(empty_file):
    settings = bpy.context.scene.gpis_render
    assert settings.enabled_passes() == ("Alpha", "Depth", "Normal")
    for name, value in SCENE_VALUES.items():
        setattr(settings, name, value)
    assert settings.enabled_passes() == ("Depth", "Position", "Samples")


class _RecordingLayout:
    """Stands in for ``UILayout``: records the properties and operators drawn."""

    def __init__(self, record):
        self._record = record

    def prop(self, data, name, **_):
        self._record.append((data, name))

    def operator(self, idname, **_):
        self._record.append((None, idname))

    def label(self, **_):
        pass

    def column(self, **_):
        return _RecordingLayout(self._record)

    def row(self, **_):
        return _RecordingLayout(self._record)


def _drawn(panel_cls, context):
    record = []
    panel = types.SimpleNamespace(layout=_RecordingLayout(record))
    if hasattr(panel_cls, "draw_header"):
        panel_cls.draw_header(panel, context)
    panel_cls.draw(panel, context)
    return record


def _property_names(settings):
    return {p.identifier for p in settings.bl_rna.properties if p.identifier not in {"rna_type", "name"}}


@pytest.mark.parametrize("kernel", ["SQUARED_EXPONENTIAL", "RATIONAL_QUADRATIC"])
@pytest.mark.parametrize("method", ["ADAPTIVE", "UNIFORM"])
def test_panels_draw_every_setting(empty_file, extension, kernel, method):
    panels = importlib.import_module(extension + ".operators.panels")
    obj = bpy.data.objects.new("Blob", bpy.data.meshes.new("Blob"))
    obj.gpis.kernel = kernel
    scene = bpy.context.scene
    scene.gpis_render.method = method
    context = types.SimpleNamespace(object=obj, scene=scene)

    assert panels.OBJECT_PT_gpis.poll(context)
    drawn = _drawn(panels.OBJECT_PT_gpis, context)
    assert {name for data, name in drawn if data == obj.gpis} == _property_names(obj.gpis)
    assert (None, "gpis.sample_mesh") in drawn

    drawn = _drawn(panels.RENDER_PT_gpis, context)
    assert {name for data, name in drawn if data == scene.gpis_render} == \
        _property_names(scene.gpis_render)
    assert {name for data, name in drawn if data == scene.render} == {"threads_mode", "threads"}
    assert (None, "gpis.render_passes") in drawn


def test_object_panel_only_for_meshes(empty_file, extension):
    panels = importlib.import_module(extension + ".operators.panels")
    empty = bpy.data.objects.new("Empty", None)
    assert not panels.OBJECT_PT_gpis.poll(types.SimpleNamespace(object=empty))
    assert not panels.OBJECT_PT_gpis.poll(types.SimpleNamespace(object=None))
