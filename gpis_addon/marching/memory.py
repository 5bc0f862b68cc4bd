"""Secondary rays that start on the realization they leave (method note section 7).

A shadow ray or a bounce leaving a hit ``x*`` must see the same realization
near ``x*``. ``march(..., keep_memory=True)`` stores, per hit, what was
drawn: the last ``MAX_POINTS`` values of the ray's conditioning set (world
positions and residuals ``f - mu``), the hit's residual ``-mu(x*)``
(``f(x*) = 0``) and the GP part of the sampled gradient there.
``secondary_memory`` turns that into observations that ``march(...,
memory=...)`` conditions the new rays on:

- ``none``: the new ray is independent (``None``);
- ``renewal``: ``f(x*) = 0``;
- ``renewal+``: also the slope ``d_new . grad f(x*)`` of the sampled gradient;
- ``global``: also every stored value of the previous segment.

New rays start at ``x*``, where ``f = 0`` exactly: march them from a small
offset, ``t_min = START_OFFSET * lengthscale`` being a safe choice, so that
the first sample has a sign.
"""

import numpy as np

from ..validation import ArgumentError, unit_directions

MEMORY_MODELS = ("none", "renewal", "renewal+", "global")
MAX_POINTS = 32
# Observations a secondary ray's memory holds at most: the ``global`` model's
# stored values and the hit's value and slope.
MAX_OBSERVATIONS = MAX_POINTS + 2
START_OFFSET = 1e-3


class RayMemory:
    """Per-ray observations: ``points`` (R, P, 3), ``values`` (R, P),
    ``is_derivative`` (R, P), ``directions`` (R, P, 3) of derivative
    observations, ``count`` (R,): the first ``count`` of the P are used, and
    a derivative observation, if any, comes last."""

    def __init__(self, points, values, is_derivative, directions, count):
        self.points = np.asarray(points, dtype=np.float64)
        self.values = np.asarray(values, dtype=np.float64)
        self.is_derivative = np.asarray(is_derivative, dtype=bool)
        self.directions = np.asarray(directions, dtype=np.float64)
        self.count = np.asarray(count, dtype=np.int64)
        r, p = self.values.shape
        if (self.points.shape != (r, p, 3) or self.directions.shape != (r, p, 3)
                or self.is_derivative.shape != (r, p) or self.count.shape != (r,)):
            raise ArgumentError("memory arrays have inconsistent shapes")
        if not (np.all(np.isfinite(self.points)) and np.all(np.isfinite(self.values))):
            raise ArgumentError("memory observations must be finite")

    @property
    def size(self):
        return self.values.shape[1]

    @property
    def n_rays(self):
        return self.values.shape[0]

    def subset(self, index):
        return RayMemory(self.points[index], self.values[index], self.is_derivative[index],
                         self.directions[index], self.count[index])


class HitMemory:
    """What ``march(..., keep_memory=True)`` keeps per ray (zeros for misses)."""

    def __init__(self, n_rays):
        self.points = np.zeros((n_rays, MAX_POINTS, 3))
        self.values = np.zeros((n_rays, MAX_POINTS))
        self.count = np.zeros(n_rays, dtype=np.int64)
        self.hit_residual = np.zeros(n_rays)
        self.gp_gradient = np.zeros((n_rays, 3))

    def store(self, index, origins, directions, slots, n):
        """Record the value slots of rays ``index`` (slot arrays of those rays),
        except derivative slots (``deriv``) and slots marked ``skip``."""
        t = slots["t"]
        if "deriv" in slots or "skip" in slots:
            valid = np.arange(t.shape[1])[None, :] < n[:, None]
            for excluded in ("deriv", "skip"):
                if excluded in slots:
                    valid &= ~slots[excluded]
            # The value slots first, in order.
            order = np.argsort(~valid, axis=1, kind="stable")
            count = valid.sum(axis=1)
        else:
            # Without derivative slots the first n slots are the values.
            order, count = None, n
        # Keep the most recent MAX_POINTS value slots, nearest to the hit.
        first = np.maximum(count - MAX_POINTS, 0)
        take = np.minimum(count, MAX_POINTS)
        cols = first[:, None] + np.arange(MAX_POINTS)[None, :]
        cols = np.minimum(cols, t.shape[1] - 1)
        src = cols if order is None else np.take_along_axis(order, cols, axis=1)
        keep = np.arange(MAX_POINTS)[None, :] < take[:, None]
        rows = np.arange(t.shape[0])[:, None]
        pos = origins[:, None, :] + t[..., None] * directions[:, None, :]
        if "e" in slots:
            pos = pos + slots["e"]
        self.points[index] = np.where(keep[..., None], pos[rows, src], 0.0)
        self.values[index] = np.where(keep, slots["y"][rows, src], 0.0)
        self.count[index] = take


def secondary_memory(result, indices, new_directions, model="renewal+"):
    """Observations for new rays leaving the hits ``result`` ``[indices]`` along ``new_directions``.

    ``result`` is a ``MarchResult`` of ``march(..., keep_memory=True)``.
    Returns ``None`` for model ``none``.
    """
    if model not in MEMORY_MODELS:
        raise ArgumentError(f"model must be one of {MEMORY_MODELS}, got {model!r}")
    if model == "none":
        return None
    mem = result.memory
    if mem is None:
        raise ArgumentError("result has no memory: march it with keep_memory=True")
    indices = np.asarray(indices)
    if indices.ndim != 1 or indices.dtype.kind not in "iu":
        raise ArgumentError(f"indices must be a 1-D array of ray indices, got {indices.dtype} of "
                            f"shape {indices.shape}")
    if indices.size and not (indices.min() >= 0 and indices.max() < result.n_rays):
        raise ArgumentError(f"indices must lie in [0, {result.n_rays}), got {indices.min()} to "
                            f"{indices.max()}")
    if not np.all(result.hit[indices]):
        raise ArgumentError("indices must select rays that hit")
    d = unit_directions("new_directions", new_directions)
    if d.shape[0] != indices.size:
        raise ArgumentError(f"new_directions must have one row per index ({indices.size}), "
                            f"got {d.shape[0]}")
    n = indices.size
    x = result.position[indices]
    points, values, deriv, dirs, count = [], [], [], [], np.zeros(n, dtype=np.int64)
    if model == "global":
        points.append(mem.points[indices])
        values.append(mem.values[indices])
        deriv.append(np.zeros((n, MAX_POINTS), dtype=bool))
        dirs.append(np.zeros((n, MAX_POINTS, 3)))
        count += mem.count[indices]
    points.append(x[:, None, :])
    values.append(mem.hit_residual[indices][:, None])
    deriv.append(np.zeros((n, 1), dtype=bool))
    dirs.append(np.zeros((n, 1, 3)))
    if model in ("renewal+", "global"):
        points.append(x[:, None, :])
        values.append(np.einsum("ri,ri->r", d, mem.gp_gradient[indices])[:, None])
        deriv.append(np.ones((n, 1), dtype=bool))
        dirs.append(d[:, None, :])
    points, values = np.concatenate(points, axis=1), np.concatenate(values, axis=1)
    deriv, dirs = np.concatenate(deriv, axis=1), np.concatenate(dirs, axis=1)
    extra = points.shape[1] - (MAX_POINTS if model == "global" else 0)
    if model == "global":
        # Move the hit observations right after each ray's stored values.
        valid = np.concatenate([np.arange(MAX_POINTS)[None, :] < count[:, None],
                                np.ones((n, extra), dtype=bool)], axis=1)
        order = np.argsort(~valid, axis=1, kind="stable")
        rows = np.arange(n)[:, None]
        points, values = points[rows, order], values[rows, order]
        deriv, dirs = deriv[rows, order], dirs[rows, order]
    return RayMemory(points, values, deriv, dirs, count + extra)
