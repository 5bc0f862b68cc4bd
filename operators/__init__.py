"""Blender side of the extension: properties, operators and panels.

Every module imported in ``_modules`` defines ``CLASSES``, the Blender classes
it registers, in order; modules are registered in import order and
unregistered in reverse.  A module may also define ``register_properties`` /
``unregister_properties`` (run after its classes are registered / before
they are unregistered) and ``register_extras`` / ``unregister_extras``
(other changes to Blender, run after those).  They are imported when the
extension registers, not when this package is imported, so that ``python -m
operators.cli`` can prepare Blender's environment before anything imports
``bpy``.
"""


def _modules():
    """The operator modules, in registration order (one import line each)."""
    from . import properties
    from . import render_operator
    from . import cost_estimate
    from . import engine
    from . import engine_composite
    from . import sample_mesh
    from . import panels
    from . import study_operator
    return list(locals().values())


def register():
    import bpy

    for module in _modules():
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)
        if hasattr(module, "register_properties"):
            module.register_properties()
        if hasattr(module, "register_extras"):
            module.register_extras()


def unregister():
    import bpy

    for module in reversed(_modules()):
        if hasattr(module, "unregister_extras"):
            module.unregister_extras()
        if hasattr(module, "unregister_properties"):
            module.unregister_properties()
        for cls in reversed(module.CLASSES):
            bpy.utils.unregister_class(cls)
