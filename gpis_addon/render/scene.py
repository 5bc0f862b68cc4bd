"""The GPIS objects of a render and the nearest hit of a ray over them.

Every object is marched on its own (its own realization per ray); the hit
of a ray is the object with the smallest crossing distance ``t``, the
earlier object on a tie. Camera rays (``render.passes``) and secondary rays
(``render.integrator``) take their hits the same way.
"""

import time
from dataclasses import dataclass

import numpy as np

from ..field import GPIS
from ..marching.march import MarchResult, march
from ..marching.memory import HitMemory
from ..marching.streams import ray_keys
from ..validation import ArgumentError


def checked_fields(fields):
    """``fields`` as a non-empty list of ``GPIS`` (one is accepted alone); ValueError otherwise."""
    if isinstance(fields, GPIS):
        fields = [fields]
    try:
        fields = list(fields)
    except TypeError:
        raise ArgumentError("fields must be a list of GPIS objects") from None
    if not fields:
        raise ArgumentError("fields must contain at least one GPIS")
    for k, f in enumerate(fields):
        if not isinstance(f, GPIS):
            raise ArgumentError(f"fields[{k}] must be a GPIS, got {type(f).__name__}")
    return fields


def joined_results(results):
    """One ``MarchResult`` holding the rays of ``results`` in order (memory included)."""
    edges = np.cumsum([0] + [r.n_rays for r in results])
    return scattered_results(int(edges[-1]), [(slice(lo, hi), r) for lo, hi, r
                                              in zip(edges[:-1], edges[1:], results)])


def scattered_results(n, parts):
    """One ``MarchResult`` of ``n`` rays from ``parts``, a list of ``(rows, result)``
    whose rows (index arrays or slices) cover ``0 .. n - 1`` once (memory included)."""
    whole = MarchResult(n, parts[0][1].method)
    for name, value in vars(whole).items():
        if isinstance(value, np.ndarray):
            for rows, r in parts:
                value[rows] = getattr(r, name)
    whole.determined = sum(r.determined for _, r in parts)
    whole.wall_time = sum(r.wall_time for _, r in parts)
    if all(r.memory is not None for _, r in parts):
        whole.memory = HitMemory(n)
        for name, value in vars(whole.memory).items():
            for rows, r in parts:
                value[rows] = getattr(r.memory, name)
    return whole


def _result_rows(result, rows):
    """A ``MarchResult`` of the rays ``rows`` (a slice) of ``result`` (views)."""
    part = MarchResult(0, result.method)
    for name, value in vars(result).items():
        setattr(part, name, value[rows] if isinstance(value, np.ndarray) else value)
    if result.memory is not None:
        part.memory = HitMemory(0)
        for name, value in vars(result.memory).items():
            setattr(part.memory, name, value[rows])
    return part


@dataclass
class Hits:
    """The nearest hit of each ray over the objects' march ``results``.

    ``obj`` is the index of the object hit (-1 for a miss), ``t`` its
    distance (inf for a miss), ``position`` and ``normal`` its point and
    sampled normal (0 for a miss), ``inconsistent`` whether that normal was
    corrected by the marcher.
    """

    results: list
    obj: np.ndarray
    t: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    inconsistent: np.ndarray

    @classmethod
    def nearest(cls, results):
        n = results[0].n_rays
        obj = np.full(n, -1)
        t = np.full(n, np.inf)
        position = np.zeros((n, 3))
        normal = np.zeros((n, 3))
        inconsistent = np.zeros(n, dtype=bool)
        for k, r in enumerate(results):
            nearer = r.t < t
            obj[nearer] = k
            t[nearer] = r.t[nearer]
            position[nearer] = r.position[nearer]
            normal[nearer] = r.normal[nearer]
            inconsistent[nearer] = r.inconsistent[nearer]
        return cls(results, obj, t, position, normal, inconsistent)

    @property
    def hit(self):
        return self.obj >= 0

    def rows(self, rows):
        """The hits of the rays ``rows`` (a slice), with their objects' results."""
        if rows.indices(self.obj.shape[0]) == (0, self.obj.shape[0], 1):
            return self
        return Hits([_result_rows(r, rows) for r in self.results], self.obj[rows], self.t[rows],
                    self.position[rows], self.normal[rows], self.inconsistent[rows])


class Scene:
    """The GPIS objects ``fields`` (a list of ``GPIS``) of a render."""

    def __init__(self, fields):
        self.fields = checked_fields(fields)

    def __len__(self):
        return len(self.fields)

    def intersect(self, origins, directions, t_min, t_max, seed_of, bounds, starts=None, **march_args):
        """March the rays against every object and take the nearest hits.

        ``bounds`` splits the rays into ranges ``(lo, hi)``; range ``i`` of
        object ``k`` draws from the seed ``seed_of(k, i)``, so that the result
        does not depend on how callers group their ranges. The adaptive
        marcher takes every range in one call, each ray with its own stream
        key (``march(keys=...)``), in ``march``'s batches (``march.cholesky_batch``
        rays with the Cholesky sampler): the per-step cost of a batch is then
        shared by more rays. The uniform
        marcher marches range by range. ``starts`` (None, or one (R,) array
        per object) raises each ray's ``t_min`` for that object
        (``gpis_addon.render.pixel_cones``). ``march_args`` go to every
        ``march``. Returns ``(hits, samples, march_time)``: the ``Hits``, the
        GP samples drawn per ray over all objects, and the seconds spent
        marching.
        """
        n = origins.shape[0]
        samples = np.zeros(n)
        results = []
        start = time.perf_counter()
        adaptive = march_args.get("method", "adaptive") == "adaptive"
        for k, f in enumerate(self.fields):
            t_min_k = t_min if starts is None else np.maximum(t_min, starts[k])
            if adaptive:
                keys = np.concatenate([ray_keys(seed_of(k, i), hi - lo)
                                       for i, (lo, hi) in enumerate(bounds)])
                r = march(f, origins, directions, t_min=t_min_k, t_max=t_max, keys=keys, **march_args)
            else:
                parts = [march(f, origins[lo:hi], directions[lo:hi], t_min=t_min_k[lo:hi],
                               t_max=t_max[lo:hi], seed=seed_of(k, i), **march_args)
                         for i, (lo, hi) in enumerate(bounds)]
                r = parts[0] if len(parts) == 1 else joined_results(parts)
            results.append(r)
            samples += r.n_samples
        return Hits.nearest(results), samples, time.perf_counter() - start
