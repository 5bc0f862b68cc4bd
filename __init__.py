"""GPIS Render: a Blender extension rendering Gaussian process implicit surfaces.

A GPIS object is a mesh whose surface is the zero set of a random function
``f(x) = mu(x) + g(x)`` with ``mu`` an affine map of the mesh's signed distance
and ``g`` a zero-mean Gaussian process; the extension renders the expected
passes (Alpha, Depth, Normal, ...) of such objects through the scene camera.

The numerical core lives in ``gpis_addon`` (numpy and scipy only); the Blender
side (properties, panels, operators) lives in ``operators``.
"""

from . import operators


def register():
    operators.register()


def unregister():
    operators.unregister()
