"""Run the extension from its source tree inside the ``bpy`` module.

Blender loads an extension as ``bl_ext.<repository>.<id>`` from a folder
named after its id inside an extension repository.  To run the checked-out
source exactly as an installed extension (relative imports, manifest, wheels,
add-on preferences), a private user-resource folder gets a local repository
whose only entry is a link named ``gpis`` to the source tree.

Used by the command-line tools and the Blender tests.  Call
``use_private_user_resources`` before anything imports ``bpy``: Blender reads
``BLENDER_USER_RESOURCES`` once, when it starts.
"""

import os
import sys
import tempfile

EXTENSION_ID = "gpis"
SOURCE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPOSITORY_MODULE = "gpis_source"
MODULE_NAME = f"bl_ext.{REPOSITORY_MODULE}.{EXTENSION_ID}"


def use_private_user_resources(path=None):
    """Point Blender's user resources at ``path`` (a new temporary folder by default).

    Keeps the user's own preferences, extensions and startup file out of
    scripted runs.  Returns the folder.
    """
    if "bpy" in sys.modules:
        raise RuntimeError("use_private_user_resources() must run before bpy is imported")
    if path is None:
        path = tempfile.mkdtemp(prefix="gpis-blender-")
    os.makedirs(path, exist_ok=True)
    os.environ["BLENDER_USER_RESOURCES"] = path
    return path


def _raise(exception):
    raise exception


def enable_from_source():
    """Enable the extension from ``SOURCE_DIR``; returns its module name.

    Idempotent: the repository is added once, and enabling an enabled
    extension does nothing.
    """
    import addon_utils
    import bpy

    user_resources = os.environ.get("BLENDER_USER_RESOURCES")
    if not user_resources:
        raise RuntimeError("call use_private_user_resources() before importing bpy")
    repository_dir = os.path.join(user_resources, "source_repository")
    os.makedirs(repository_dir, exist_ok=True)
    link = os.path.join(repository_dir, EXTENSION_ID)
    if not os.path.lexists(link):
        os.symlink(SOURCE_DIR, link, target_is_directory=True)

    repos = bpy.context.preferences.extensions.repos
    if not any(repo.module == REPOSITORY_MODULE for repo in repos):
        repos.new(name="GPIS source", module=REPOSITORY_MODULE,
                  custom_directory=repository_dir, source="USER")

    if MODULE_NAME not in bpy.context.preferences.addons:
        # As Blender does when a user enables an extension: install the
        # wheels it declares (those present in wheels/), then register it.
        addon_utils.extensions_refresh(ensure_wheels=True, addon_modules_pending=[MODULE_NAME],
                                       handle_error=_raise)
        addon_utils.enable(MODULE_NAME, default_set=True, handle_error=_raise)
    return MODULE_NAME


def disable():
    """Disable the extension (unregisters its classes and properties)."""
    import addon_utils

    addon_utils.disable(MODULE_NAME, default_set=True, handle_error=_raise)


def extension_cli(args):
    """Blender's ``blender --command extension`` (validate, build, ...); returns its exit code."""
    import bpy

    addons_core = os.path.join(bpy.utils.resource_path("LOCAL"), "scripts", "addons_core")
    if addons_core not in sys.path:
        sys.path.append(addons_core)
    from bl_pkg import bl_extension_cli

    return bl_extension_cli.cli_extension_handler(list(args))
