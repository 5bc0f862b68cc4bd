"""GPIS core: Gaussian process implicit surfaces, pure numpy and scipy.

Never imports bpy: the Blender layer lives in ``operators/``.
"""

from .field import GPIS
from .kernels import Exponential, Matern32, Matern52, RationalQuadratic, SquaredExponential
from .march import MarchResult, march
from .means import AffineMean, BoxSDF, Mean, PlaneSDF, SphereSDF
from .mesh_sdf import MeshSDF

__all__ = [
    "GPIS",
    "AffineMean",
    "BoxSDF",
    "Exponential",
    "MarchResult",
    "Matern32",
    "Matern52",
    "Mean",
    "MeshSDF",
    "PlaneSDF",
    "RationalQuadratic",
    "SphereSDF",
    "SquaredExponential",
    "march",
]
