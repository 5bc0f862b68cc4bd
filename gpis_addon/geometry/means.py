"""Mean functions of a GPIS: ``f(x) = mu(x) + g(x)`` with ``f < 0`` inside.

Every mean gives its value, its gradient and its Lipschitz constant
``Lambda_mu = sup |mu(x) - mu(y)| / |x - y|``, which the step bounds of the
seed's eq. (1) need. A true signed distance has ``Lambda_mu = 1``.

``local_slope(x, d)`` bounds the mean's rate of change along directions
``d`` near points ``x``: it returns ``(slope, reach)`` with
``|d/ds mu(x + s d)| <= slope`` for ``0 <= s <= reach``. On a ray that runs
nearly parallel to a surface this is much smaller than ``Lambda_mu``, and
the adaptive marcher's local step may use it (method note section 4: the
local bound of eq. (1) needs only a bound on how fast the mean falls over
the step). The default is ``(Lambda_mu, inf)``; ``has_local_slope`` says
whether a mean gives anything better: the plane's exact ``|d . n|`` does
(a rough plane seen at a grazing angle takes 2.4 times fewer samples).
Mesh grids keep the default: bounds over blocks of cells around the point
(the range of each gradient component) would cut the example's samples by
a tenth, at a look-up cost as large as the saving.

``band_box(width)`` returns an axis-aligned box ``(lo, hi)`` that contains
every point with ``|mu(x)| <= width`` (or ``None`` when that set is
unbounded): both marchers limit their rays to it. A mean whose band is
unbounded may give ``band_interval(o, d, width)`` instead: per ray, the
``(enter, leave)`` of the ray's parameters outside which ``mu > width``
(or ``None``); for the plane it is the half-space ``mu <= width``, so that
a ray leaving the plane ends at the band's outer face, not after
``max_samples`` ever longer steps. ``segment_range(o, d, t0, t1)`` optionally returns
exact ``(min, max)`` of ``mu`` on each ray segment (or ``None``), which
culls rays of unbounded means such as planes.
"""

import numpy as np

from .. import validation
from ..immutable import Immutable
from ..vectors import norms


class Mean(Immutable):
    """Base class. Subclasses implement ``value``, ``gradient``, ``band_box``.

    A mean is immutable once made (its Lipschitz constant and bounds follow
    from its settings): make a new one to change a setting.
    """

    lipschitz = 1.0
    has_local_slope = False

    def value(self, x):
        raise NotImplementedError

    def local_slope(self, x, directions):
        """``(slope, reach)``: ``|d/ds mu(x + s d)| <= slope`` (P,) for ``0 <= s <= reach``."""
        return np.full(np.shape(x)[0], float(self.lipschitz)), np.inf

    def gradient(self, x):
        raise NotImplementedError

    def band_box(self, width):
        return None

    def band_interval(self, origins, directions, width):
        return None

    def segment_range(self, origins, directions, t0, t1):
        return None


class SphereSDF(Mean):
    """Signed distance to a sphere: ``mu(x) = |x - c| - r``; Lambda_mu = 1."""

    def __init__(self, center, radius):
        self.center = validation.vector3("center", center)
        self.radius = validation.positive_scalar("radius", radius)
        self.lipschitz = 1.0

    def value(self, x):
        # Coordinate by coordinate: a quarter of the time of broadcasting
        # ``x - center`` over a short last axis and reducing it.
        d = x[..., 0] - self.center[0]
        square = d * d
        for i in (1, 2):
            d = x[..., i] - self.center[i]
            square += d * d
        return np.sqrt(square) - self.radius

    def gradient(self, x):
        d = x - self.center
        n = norms(d)[..., None]
        out = np.zeros_like(d)
        np.divide(d, n, out=out, where=n > 0)
        out[(n[..., 0] == 0)] = (1.0, 0.0, 0.0)
        return out

    def band_box(self, width):
        e = self.radius + width
        return self.center - e, self.center + e

    def segment_range(self, origins, directions, t0, t1):
        """Exact: the distance to the centre is convex along the segment."""
        rel = origins - self.center
        t_closest = np.clip(-np.einsum("ri,ri->r", rel, directions), t0, t1)
        near, end0, end1 = (self.value(origins + t[:, None] * directions) for t in (t_closest, t0, t1))
        return near, np.maximum(end0, end1)


class PlaneSDF(Mean):
    """Signed distance to the plane ``dot(n, x) = offset`` (n normalised).

    Positive on the side the normal points to; Lambda_mu = 1.
    """

    def __init__(self, normal, offset=0.0):
        n = validation.vector3("normal", normal)
        length = np.linalg.norm(n)
        if length == 0.0:
            raise validation.ArgumentError("normal must not be the zero vector")
        self.normal = n / length
        self.offset = validation.finite_scalar("offset", offset) / length
        self.lipschitz = 1.0

    has_local_slope = True

    def value(self, x):
        return x @ self.normal - self.offset

    def gradient(self, x):
        return np.broadcast_to(self.normal, np.shape(x)).copy()

    def local_slope(self, x, directions):
        """Exact everywhere: ``|d . n|``."""
        return np.abs(directions @ self.normal), np.inf

    def band_interval(self, origins, directions, width):
        """Exact: where ``a + b t <= width`` (``a = mu(o)``, ``b = d . n``), the band
        and the inside below it, as a bounded mean's box holds its inside: a ray
        that has not crossed by the inner face of the band crosses beyond it.
        A ray parallel to the plane is there everywhere or nowhere."""
        a = origins @ self.normal - self.offset
        b = directions @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            face = (width - a) / b
        enter = np.where(b < 0.0, face, -np.inf)
        leave = np.where(b > 0.0, face, np.inf)
        parallel = b == 0.0
        if parallel.any():
            inside = (a <= width)[parallel]
            enter[parallel] = np.where(inside, -np.inf, np.inf)
            leave[parallel] = np.where(inside, np.inf, -np.inf)
        return enter, leave

    def segment_range(self, origins, directions, t0, t1):
        """Exact: ``mu`` is affine along a ray."""
        a = origins @ self.normal - self.offset
        b = directions @ self.normal
        with np.errstate(invalid="ignore"):
            v0 = a + b * t0
            v1 = np.where(b == 0.0, a, a + b * t1)
        return np.minimum(v0, v1), np.maximum(v0, v1)


class BoxSDF(Mean):
    """Exact signed distance to an axis-aligned box; Lambda_mu = 1.

    With ``q = |x - c| - h``: ``mu = |max(q, 0)| + min(max_i q_i, 0)``.
    """

    def __init__(self, center, half_extents):
        self.center = validation.vector3("center", center)
        h = validation.vector3("half_extents", half_extents)
        if np.any(h <= 0):
            raise validation.ArgumentError(f"half_extents must be positive, got {h.tolist()}")
        self.half_extents = h
        self.lipschitz = 1.0

    def value(self, x):
        q = np.abs(x - self.center) - self.half_extents
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        return outside + inside

    def gradient(self, x):
        p = x - self.center
        s = np.where(p < 0, -1.0, 1.0)
        q = np.abs(p) - self.half_extents
        qpos = np.maximum(q, 0.0)
        norm = np.linalg.norm(qpos, axis=-1, keepdims=True)
        g_out = np.zeros_like(q)
        np.divide(qpos, norm, out=g_out, where=norm > 0)
        g_in = np.zeros_like(q)
        g_in[np.arange(q.shape[0]), np.argmax(q, axis=-1)] = 1.0
        g = np.where(norm > 0, g_out, g_in)
        return g * s

    def band_box(self, width):
        e = self.half_extents + width
        return self.center - e, self.center + e


class AffineMean(Mean):
    """``mu(x) = a * inner(x) + b``; Lambda_mu = |a| * inner.lipschitz.

    ``a > 0`` keeps the inside negative; ``b > 0`` shrinks the surface.
    """

    def __init__(self, inner, scale=1.0, offset=0.0):
        if not isinstance(inner, Mean):
            raise validation.ArgumentError("inner must be a Mean")
        self.inner = inner
        self.scale = validation.setting_positive("scale", scale)
        self.offset = validation.setting_finite("offset", offset)
        self.lipschitz = self.scale * inner.lipschitz
        self.has_local_slope = inner.has_local_slope

    def value(self, x):
        return self.scale * self.inner.value(x) + self.offset

    def local_slope(self, x, directions):
        slope, reach = self.inner.local_slope(x, directions)
        return self.scale * slope, reach

    def gradient(self, x):
        return self.scale * self.inner.gradient(x)

    def band_box(self, width):
        return self.inner.band_box((width + abs(self.offset)) / self.scale)

    def band_interval(self, origins, directions, width):
        """The inner mean's interval for ``(width + |b|) / a``, which holds every
        point of ``a inner + b <= width``."""
        return self.inner.band_interval(origins, directions, (width + abs(self.offset)) / self.scale)

    def segment_range(self, origins, directions, t0, t1):
        inner = self.inner.segment_range(origins, directions, t0, t1)
        if inner is None:
            return None
        return self.scale * inner[0] + self.offset, self.scale * inner[1] + self.offset
