"""Direction sampling for the path tracer (batched, float64).

Every sampler maps uniform numbers ``u`` in [0, 1) to directions; each
returns unit vectors and never NaN (square roots are taken of clamped
arguments).
"""

import numpy as np


def orthonormal_basis(n):
    """Two unit tangents ``(t, b)`` with ``(t, b, n)`` right-handed, for unit ``n`` (P, 3).

    The branch-free construction of Duff et al. (2017): with ``s = sign(n_z)``
    (+1 at ``n_z = 0``), ``a = -1 / (s + n_z)``, ``c = n_x n_y a``,
    ``t = (1 + s n_x^2 a, s c, -s n_x)`` and ``b = (c, s + n_y^2 a, -n_y)``.
    """
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    s = np.where(z >= 0.0, 1.0, -1.0)
    a = -1.0 / (s + z)
    c = x * y * a
    t = np.stack([1.0 + s * x * x * a, s * c, -s * x], axis=1)
    b = np.stack([c, s + y * y * a, -y], axis=1)
    return t, b


def to_world(local, n):
    """Rotate local directions (z along ``n``) into world space."""
    t, b = orthonormal_basis(n)
    return local[:, :1] * t + local[:, 1:2] * b + local[:, 2:] * n


def cosine_hemisphere(n, u):
    """Directions with density ``cos(theta) / pi`` about unit normals ``n``; ``u`` (P, 2)."""
    r = np.sqrt(u[:, 0])
    phi = 2.0 * np.pi * u[:, 1]
    z = np.sqrt(np.maximum(1.0 - u[:, 0], 0.0))
    return to_world(np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1), n)


def uniform_cone(axis, cos_max, u):
    """Directions uniform in solid angle within ``cos_max`` of unit ``axis`` (P, 3).

    The cone's solid angle is ``2 pi (1 - cos_max)``.
    """
    cos_t = 1.0 - u[:, 0] * (1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(1.0 - cos_t * cos_t, 0.0))
    phi = 2.0 * np.pi * u[:, 1]
    return to_world(np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1), axis)


def uniform_sphere(u):
    """Directions uniform on the unit sphere (density ``1 / 4 pi``)."""
    z = 1.0 - 2.0 * u[:, 0]
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def uniform_disk(u):
    """Points uniform on the unit disk, ``(x, y)`` each (P,)."""
    r = np.sqrt(u[:, 0])
    phi = 2.0 * np.pi * u[:, 1]
    return r * np.cos(phi), r * np.sin(phi)


def ray_sphere(origins, directions, center, radius):
    """Distance along unit rays to a sphere, ``inf`` when missed.

    From outside, the near intersection in front of the origin; from inside,
    the exit point.
    """
    oc = center - origins
    b = np.einsum("ij,ij->i", oc, directions)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - c
    root = np.sqrt(np.maximum(disc, 0.0))
    t = np.where(c > 0.0, b - root, b + root)
    return np.where((disc >= 0.0) & (t > 0.0), t, np.inf)


def reflect(d, n):
    """Mirror direction of ``d`` about unit normals ``n``: ``d - 2 (d . n) n``."""
    return d - 2.0 * np.einsum("ij,ij->i", d, n)[:, None] * n
