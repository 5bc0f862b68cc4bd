"""GPIS core: Gaussian process implicit surfaces, pure numpy and scipy.

Never imports bpy: the Blender layer lives in ``operators/``. Subpackages:
``gp`` (kernels, bounds, sampler), ``geometry`` (means, mesh SDF, culling),
``marching`` (adaptive and uniform marchers, normals, memory), ``render``
(camera, lights, materials, integrator, passes, EXR), ``study`` (error
against run time) and ``realization`` (sampled surfaces).
"""

from .field import GPIS
from .geometry.means import AffineMean, BoxSDF, Mean, PlaneSDF, SphereSDF
from .geometry.mesh_sdf import MeshSDF
from .gp.kernels import Exponential, Matern32, Matern52, RationalQuadratic, SquaredExponential
from .marching.march import MarchResult, march
from .realization.grid import sample_realizations
from .render.camera import Camera
from .render.integrator import Shading
from .render.lights import AreaLight, Light, PointLight, SpotLight, SunLight
from .render.materials import Material
from .render.passes import RenderResult, render_passes

__all__ = [
    "GPIS",
    "AffineMean",
    "AreaLight",
    "BoxSDF",
    "Camera",
    "Exponential",
    "Light",
    "MarchResult",
    "Matern32",
    "Matern52",
    "Material",
    "Mean",
    "MeshSDF",
    "PlaneSDF",
    "PointLight",
    "RationalQuadratic",
    "RenderResult",
    "Shading",
    "SphereSDF",
    "SpotLight",
    "SquaredExponential",
    "SunLight",
    "march",
    "render_passes",
    "sample_realizations",
]
