"""Surface materials of GPIS objects: Lambert, perfect mirror, or a mix.

A ``Material(color, mirror)`` is the BSDF

    f(w_i, w_o) = (1 - m) * color / pi  +  m * color * delta_mirror(w_i, w_o)

with ``m = mirror`` in [0, 1]: Cycles' Mix Shader of a Diffuse BSDF
(roughness 0) and a Glossy BSDF of roughness 0 (no Fresnel term), both of
colour ``color``, with factor ``m``. The mirror reflects about the
*sampled* normal of the realization at the hit, so the glossy look of a
GPIS comes from the spread of its random normals, not from a roughness
parameter: over realizations, a mirror GPIS with ``sigma / lengthscale``
large has a wide, soft highlight.

The surface is two-sided: it is shaded on the side the ray arrives from.
"""

from dataclasses import dataclass

import numpy as np

from .. import validation


@dataclass(frozen=True, eq=False)
class Material:
    """``color`` (linear RGB reflectance, each in [0, 1]) and ``mirror`` (the
    mirror fraction ``m`` in [0, 1]; 0 is Lambert, 1 a perfect mirror)."""

    color: tuple = (0.8, 0.8, 0.8)
    mirror: float = 0.0

    def __post_init__(self):
        c = validation.vector3("color", self.color)
        if np.any(c < 0.0) or np.any(c > 1.0):
            raise validation.ArgumentError(f"color must have components in [0, 1], got {c.tolist()}")
        m = validation.finite_scalar("mirror", self.mirror)
        if not 0.0 <= m <= 1.0:
            raise validation.ArgumentError(f"mirror must lie in [0, 1], got {self.mirror!r}")
        object.__setattr__(self, "color", c)
        object.__setattr__(self, "mirror", m)

    @property
    def has_diffuse(self):
        return self.mirror < 1.0 and bool(np.any(self.color > 0.0))

    @property
    def has_mirror(self):
        return self.mirror > 0.0 and bool(np.any(self.color > 0.0))
