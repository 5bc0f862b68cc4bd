"""Blender's lights as emitters, with Cycles' units (checked against Cycles renders).

Each light gives, at receiving points ``x``, a sampled direction ``w`` to
it, the distance along ``w`` to the light and the *weight* ``W``: the
incident radiance divided by the sampling density, so that the direct
light reflected by a BSDF ``f`` is ``f(w) cos(theta_w) W`` and its mean over
samples is ``int f L_i cos`` (next-event estimation). ``W`` is zero where
the light cannot reach ``x`` (below a spot's cone, behind an area light);
such samples need no shadow ray. Lights of finite size can also be hit by
rays (``hit``), which a mirror bounce uses; lights of zero size (a point
light of radius 0, a sun of angle 0) cannot.

Units, as Cycles renders them (``tests/blender/test_blender_shading.py``
compares every light type with Cycles on a diffuse plane):

- **Sun**, strength ``E`` (W/m^2): the irradiance on a surface facing the
  sun is ``E * color``. With an angular diameter ``alpha`` it is a disk of
  half-angle ``theta = alpha / 2`` of uniform radiance
  ``L = E / (pi sin^2 theta)`` (its projected solid angle is
  ``pi sin^2 theta``), so a tilted surface still receives ``E cos``.
- **Point**, power ``P`` (W): radiant intensity ``I = P / (4 pi)`` W/sr, so
  the irradiance at distance ``d`` is ``I cos / d^2``. With a radius ``r``
  and *Soft Falloff* off it is a sphere of radiance ``L = I / (pi r^2)``
  (exactly ``I cos / d^2`` wherever the whole sphere is above the horizon).
  With Soft Falloff on (Blender's default) it is a disk of radius ``r`` and
  radiance ``L`` facing the receiver: ``pi r^2 L cos_l / dist^2`` summed
  over the disk, ``I cos / (d^2 + r^2)`` on the axis.
- **Spot**: a point light times the cone mask ``smoothstep((cos a -
  cos(size / 2)) / ((1 - cos(size / 2)) blend))`` (``a`` the angle between
  the spot's axis and the direction to the receiver; a hard edge for blend
  0). No extra cosine: on its axis a spot is as bright as a point light of
  the same power.
- **Area** (square, rectangle, disk, ellipse), power ``P``: one-sided,
  emitting along the light's local -Z with uniform radiance
  ``L = P / (pi A)``, ``A`` the area of the shape scaled with the object.
  Sampled uniformly over its shape: ``W = L A cos_l / dist^2``. The *spread*
  setting is not modelled (180 degrees, Blender's default).

Colours multiply the radiance. Light objects are not seen by camera rays
and do not block rays.
"""

import numpy as np

from .. import validation
from .sampling import orthonormal_basis, ray_sphere, uniform_cone, uniform_disk, uniform_sphere

AREA_SHAPES = ("SQUARE", "RECTANGLE", "DISK", "ELLIPSE")
# Receivers closer than this to a point light's centre get no light from it
# (the inverse-square law has no finite value there).
_MIN_DISTANCE = 1e-12


def _color(name, value):
    c = validation.vector3(name, value)
    if np.any(c < 0.0):
        raise validation.ArgumentError(f"{name} must not be negative, got {c.tolist()}")
    return c


def _non_negative(name, value):
    v = validation.finite_scalar(name, value)
    if v < 0.0:
        raise validation.ArgumentError(f"{name} must be >= 0, got {value!r}")
    return v


def _unit(name, value):
    v = validation.vector3(name, value)
    length = np.linalg.norm(v)
    if not length > 0.0:
        raise validation.ArgumentError(f"{name} must not be the zero vector")
    return v / length


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


class Light:
    """Base class: ``sample(points, u)`` and ``hit(origins, directions)``."""

    #: True when the light has no extent: rays cannot hit it.
    delta = True
    #: False when the light's power or colour is zero: it is skipped.
    emits = True

    def sample(self, points, u):
        """``(directions (P,3), distance (P,), weight (P,3))`` for receivers
        ``points`` (P,3) and uniform numbers ``u`` (P,2)."""
        raise NotImplementedError

    def hit(self, origins, directions):
        """``(distance (R,), radiance (R,3))`` seen along unit rays; ``inf`` and 0 on a miss."""
        n = origins.shape[0]
        return np.full(n, np.inf), np.zeros((n, 3))


class SunLight(Light):
    """Distant light: ``direction`` points from the scene towards the sun
    (the light object's local +Z), ``strength`` in W/m^2, ``angle`` its
    angular diameter in radians (0 to pi)."""

    def __init__(self, direction, strength, color=(1.0, 1.0, 1.0), angle=0.0):
        self.direction = _unit("direction", direction)
        self.strength = _non_negative("strength", strength)
        self.color = _color("color", color)
        self.angle = _non_negative("angle", angle)
        if self.angle > np.pi:
            raise validation.ArgumentError(f"angle must be at most pi, got {angle!r}")
        self.delta = self.angle == 0.0
        self.irradiance = self.strength * self.color
        self.emits = bool(np.any(self.irradiance > 0.0))
        if not self.delta:
            half = 0.5 * self.angle
            self.cos_max = np.cos(half)
            self.solid_angle = 2.0 * np.pi * (1.0 - self.cos_max)
            self.radiance = self.irradiance / (np.pi * np.sin(half) ** 2)

    def sample(self, points, u):
        n = points.shape[0]
        if self.delta:
            w = np.broadcast_to(self.direction, (n, 3)).copy()
            return w, np.full(n, np.inf), np.broadcast_to(self.irradiance, (n, 3)).copy()
        axis = np.broadcast_to(self.direction, (n, 3))
        w = uniform_cone(axis, self.cos_max, u)
        weight = np.broadcast_to(self.radiance * self.solid_angle, (n, 3)).copy()
        return w, np.full(n, np.inf), weight

    def hit(self, origins, directions):
        n = origins.shape[0]
        if self.delta:
            return super().hit(origins, directions)
        inside = directions @ self.direction >= self.cos_max
        return np.full(n, np.inf), np.where(inside[:, None], self.radiance, 0.0)


class PointLight(Light):
    """Point light at ``position`` with ``power`` in W; ``radius`` > 0 makes
    it a sphere (``soft_falloff=False``) or a disk facing the receiver
    (``soft_falloff=True``), see the module docstring."""

    def __init__(self, position, power, color=(1.0, 1.0, 1.0), radius=0.0, soft_falloff=True):
        self.position = validation.vector3("position", position)
        self.power = _non_negative("power", power)
        self.color = _color("color", color)
        self.radius = _non_negative("radius", radius)
        self.soft_falloff = bool(soft_falloff)
        self.delta = self.radius == 0.0
        self.intensity = self.power / (4.0 * np.pi) * self.color
        self.emits = bool(np.any(self.intensity > 0.0))
        if not self.delta:
            self.radiance = self.intensity / (np.pi * self.radius**2)

    def _mask(self, points):
        """Directional factor of the emission towards ``points`` (1 for a point light)."""
        return np.ones(points.shape[0])

    def sample(self, points, u):
        to_light = self.position - points
        d = np.linalg.norm(to_light, axis=1)
        far = d > max(self.radius, _MIN_DISTANCE)
        axis = np.where(far[:, None], to_light / np.where(far, d, 1.0)[:, None], (0.0, 0.0, 1.0))
        mask = np.where(far, self._mask(points), 0.0)
        if self.delta:
            weight = self.intensity * (mask / np.where(far, d * d, 1.0))[:, None]
            return axis, np.where(far, d, np.inf), weight
        if self.soft_falloff:
            return self._sample_facing_disk(points, u, d, axis, far, mask)
        # Uniform in the cone the sphere subtends: weight = L * solid angle.
        sin2 = np.minimum((self.radius / np.where(far, d, 1.0)) ** 2, 1.0)
        cos_max = np.sqrt(1.0 - sin2)
        w = uniform_cone(axis, cos_max, u)
        dist = ray_sphere(points, w, self.position, self.radius)
        solid = 2.0 * np.pi * (1.0 - cos_max)
        ok = far & np.isfinite(dist)
        weight = self.radiance * (np.where(ok, solid * mask, 0.0))[:, None]
        inside = ~far
        if np.any(inside):
            # A receiver inside the sphere sees radiance L all around.
            w_in = uniform_sphere(u[inside])
            w[inside] = w_in
            dist[inside] = ray_sphere(points[inside], w_in, self.position, self.radius)
            weight[inside] = self.radiance * 4.0 * np.pi * self._mask(points[inside])[:, None]
        return w, dist, weight

    def _sample_facing_disk(self, points, u, d, axis, far, mask):
        x, y = uniform_disk(u)
        t, b = orthonormal_basis(axis)
        p = self.position + self.radius * (x[:, None] * t + y[:, None] * b)
        to_p = p - points
        dist = np.linalg.norm(to_p, axis=1)
        ok = far & (dist > _MIN_DISTANCE)
        w = np.where(ok[:, None], to_p / np.where(ok, dist, 1.0)[:, None], axis)
        cos_l = _dot(w, axis)
        area = np.pi * self.radius**2
        falloff = area * np.maximum(cos_l, 0.0) * mask / np.where(ok, dist * dist, 1.0)
        scale = np.where(ok, falloff, 0.0)
        return w, np.where(ok, dist, np.inf), self.radiance * scale[:, None]

    def hit(self, origins, directions):
        if self.delta:
            return super().hit(origins, directions)
        mask = self._mask(origins)
        if self.soft_falloff:
            to_light = self.position - origins
            d = np.linalg.norm(to_light, axis=1)
            far = d > max(self.radius, _MIN_DISTANCE)
            axis = to_light / np.where(far, d, 1.0)[:, None]
            denom = _dot(directions, axis)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(far & (denom > 0.0), d / denom, np.inf)
            q = origins + np.where(np.isfinite(t), t, 0.0)[:, None] * directions - self.position
            ok = np.isfinite(t) & (np.einsum("ij,ij->i", q, q) <= self.radius**2)
        else:
            t = ray_sphere(origins, directions, self.position, self.radius)
            ok = np.isfinite(t)
        radiance = self.radiance * np.where(ok, mask, 0.0)[:, None]
        return np.where(ok, t, np.inf), radiance


class SpotLight(PointLight):
    """A point light masked to a cone around ``axis`` (the direction the
    spot points to, the light object's local -Z): ``spot_size`` is the full
    cone angle in radians (0 to pi), ``spot_blend`` in [0, 1] the soft edge."""

    def __init__(self, position, axis, power, color=(1.0, 1.0, 1.0), radius=0.0,
                 spot_size=np.pi / 4, spot_blend=0.15, soft_falloff=True):
        super().__init__(position, power, color, radius, soft_falloff)
        self.axis = _unit("axis", axis)
        size = validation.positive_scalar("spot_size", spot_size)
        if size > np.pi:
            raise validation.ArgumentError(f"spot_size must be at most pi, got {spot_size!r}")
        blend = _non_negative("spot_blend", spot_blend)
        if blend > 1.0:
            raise validation.ArgumentError(f"spot_blend must lie in [0, 1], got {spot_blend!r}")
        self.spot_size, self.spot_blend = size, blend
        self.cos_half = np.cos(0.5 * size)
        self.smooth = (1.0 - self.cos_half) * blend

    def _mask(self, points):
        rel = points - self.position
        d = np.linalg.norm(rel, axis=1)
        cos_a = rel @ self.axis / np.where(d > 0.0, d, 1.0)
        excess = cos_a - self.cos_half
        if self.smooth > 0.0:
            s = np.clip(excess / self.smooth, 0.0, 1.0)
            soft = s * s * (3.0 - 2.0 * s)
        else:
            soft = np.ones_like(excess)
        return np.where((excess > 0.0) & (d > 0.0), soft, 0.0)


class AreaLight(Light):
    """One-sided area light of world ``matrix`` (4x4; the shape lies in its
    local XY plane, centred at the origin, and emits along local -Z), with
    ``power`` in W and ``shape`` one of ``AREA_SHAPES``: ``size`` along
    local X and ``size_y`` along local Y (SQUARE and DISK use ``size`` for
    both), both multiplied by the matrix's axis lengths."""

    delta = False

    def __init__(self, matrix, power, color=(1.0, 1.0, 1.0), shape="SQUARE", size=1.0,
                 size_y=None):
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise validation.ArgumentError("matrix must be a finite 4x4 matrix")
        if shape not in AREA_SHAPES:
            raise validation.ArgumentError(f"shape must be one of {', '.join(AREA_SHAPES)}, got {shape!r}")
        self.power = _non_negative("power", power)
        self.color = _color("color", color)
        self.shape = shape
        sx = validation.positive_scalar("size", size)
        sy = sx if shape in ("SQUARE", "DISK") or size_y is None else \
            validation.positive_scalar("size_y", size_y)
        self.center = m[:3, 3].copy()
        self.u = 0.5 * sx * m[:3, 0]
        self.v = 0.5 * sy * m[:3, 1]
        cross = np.cross(self.u, self.v)
        if not np.linalg.norm(cross) > 0.0:
            raise validation.ArgumentError("matrix has a zero-area light shape (zero or degenerate scale)")
        self.normal = -_unit("matrix z axis", m[:3, 2])
        self.elliptic = shape in ("DISK", "ELLIPSE")
        self.area = (np.pi if self.elliptic else 4.0) * np.linalg.norm(cross)
        self.radiance = self.power / (np.pi * self.area) * self.color
        self.emits = bool(np.any(self.radiance > 0.0))
        gram = np.array([[self.u @ self.u, self.u @ self.v], [self.u @ self.v, self.v @ self.v]])
        self._gram_inv = np.linalg.inv(gram)

    def sample(self, points, u):
        if self.elliptic:
            a, b = uniform_disk(u)
        else:
            a, b = 2.0 * u[:, 0] - 1.0, 2.0 * u[:, 1] - 1.0
        p = self.center + a[:, None] * self.u + b[:, None] * self.v
        to_p = p - points
        dist = np.linalg.norm(to_p, axis=1)
        ok = dist > _MIN_DISTANCE
        w = to_p / np.where(ok, dist, 1.0)[:, None]
        cos_l = -(w @ self.normal)
        ok &= cos_l > 0.0
        scale = np.where(ok, self.area * cos_l / np.where(ok, dist * dist, 1.0), 0.0)
        return w, np.where(ok, dist, np.inf), self.radiance * scale[:, None]

    def hit(self, origins, directions):
        denom = directions @ self.normal
        front = denom < 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(front, ((self.center - origins) @ self.normal) / np.where(front, denom, 1.0),
                         np.inf)
        t = np.where(t > 0.0, t, np.inf)
        q = origins + np.where(np.isfinite(t), t, 0.0)[:, None] * directions - self.center
        ab = np.stack([q @ self.u, q @ self.v], axis=1) @ self._gram_inv
        if self.elliptic:
            inside = ab[:, 0] ** 2 + ab[:, 1] ** 2 <= 1.0
        else:
            inside = (np.abs(ab[:, 0]) <= 1.0) & (np.abs(ab[:, 1]) <= 1.0)
        ok = np.isfinite(t) & inside
        return np.where(ok, t, np.inf), np.where(ok[:, None], self.radiance, 0.0)
