"""Fixtures of the Blender tests: the extension runs from source in ``bpy``.

Blender's user resources go to a private temporary folder (set before
``bpy`` is imported), the extension is enabled once per session through a
local extension repository, and every test starts from an empty file.
"""

import os
import shutil
import sys

import pytest

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

from operators import source_extension  # noqa: E402

# Another test module may have imported bpy already, with its own private
# user resources; the extension then lives there too.
_OWN_USER_RESOURCES = "bpy" not in sys.modules
if _OWN_USER_RESOURCES:
    USER_RESOURCES = source_extension.use_private_user_resources()
else:
    USER_RESOURCES = os.environ["BLENDER_USER_RESOURCES"]

import bpy  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _user_resources_cleanup():
    yield
    if _OWN_USER_RESOURCES:
        shutil.rmtree(USER_RESOURCES, ignore_errors=True)


@pytest.fixture(scope="session")
def extension():
    """The enabled extension's top-level module name (``bl_ext.gpis_source.gpis``)."""
    return source_extension.enable_from_source()


@pytest.fixture
def empty_file(extension):
    """An empty main file with the extension enabled, and no signed distance
    grid kept from an earlier test."""
    bpy.ops.wm.read_homefile(use_empty=True)
    sys.modules[f"{extension}.operators.render_job"].SDF_GRIDS.clear()
    return bpy.context


@pytest.fixture
def tiny_blend(empty_file, tmp_path):
    """A saved .blend of a GPIS sphere and a camera, small enough to render in a second."""
    import blender_scenes

    blender_scenes.add_camera(resolution=(12, 8))
    blender_scenes.add_gpis_uv_sphere()
    blender_scenes.set_render(samples=3, sdf_resolution=32, output_path="//ignored.exr")
    path = tmp_path / "tiny.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path
