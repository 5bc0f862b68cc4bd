"""The manifest validates and the extension registers like an installed one."""

import bpy
import pytest

from operators import source_extension


def test_manifest_passes_blenders_validation(capsys):
    assert source_extension.extension_cli(["validate", source_extension.SOURCE_DIR]) == 0
    assert "Success parsing" in capsys.readouterr().out


def test_extension_is_enabled_from_the_source_repository(extension):
    assert extension in bpy.context.preferences.addons
    import importlib
    module = importlib.import_module(extension)
    [repo] = [r for r in bpy.context.preferences.extensions.repos
              if r.module == source_extension.REPOSITORY_MODULE]
    assert module.__file__.startswith(repo.directory)
    assert importlib.import_module(extension + ".operators.properties").CLASSES
    assert hasattr(bpy.types.Object, "gpis")
    assert hasattr(bpy.types.Scene, "gpis_render")


def test_disable_and_enable_twice_in_a_row(extension):
    for _ in range(2):
        source_extension.disable()
        assert extension not in bpy.context.preferences.addons
        assert not hasattr(bpy.types.Object, "gpis")
        assert not hasattr(bpy.types.Scene, "gpis_render")
        assert not hasattr(bpy.types, "OBJECT_PT_gpis")
        source_extension.enable_from_source()
        assert extension in bpy.context.preferences.addons
        assert hasattr(bpy.types.Object, "gpis")
        assert hasattr(bpy.types, "RENDER_PT_gpis")
