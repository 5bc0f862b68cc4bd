"""Expected rendering of GPIS objects under lights: a wavefront path tracer.

A camera ray's radiance is estimated on one realization per ray segment:
the camera ray meets an independent realization of each object (the
expected rendering of the method note, section 1); every ray that leaves
a hit (a shadow ray, a bounce) continues on the realization it leaves
through the chosen memory model (``gpis_addon.marching.memory``, method note
section 7) and meets independent realizations of the other objects.

At each hit (vertex ``k = 0, 1, ...``) with throughput ``beta``, material
colour ``c`` and mirror fraction ``m`` (``gpis_addon.render.materials``), with the
shading normal ``n`` the sampled normal turned towards the incoming ray:

1. **Direct light** (the diffuse part): for every light, one sample
   ``(w, W)`` (``gpis_addon.render.lights``) and, where ``W > 0`` and
   ``w . n > 0``, a shadow ray through every GPIS object up to the light;
   unblocked, it adds ``beta (1 - m) c / pi W (w . n)``.
2. **Continuation**: with probability ``m`` the mirror direction about
   ``n``, otherwise a cosine-distributed direction about ``n``; either way
   ``beta <- beta c`` (the BSDF times the cosine over the density). A
   continuation ray that leaves every object adds ``beta L_world`` (the
   constant world radiance: the diffuse part of the world light is
   gathered here, not by shadow rays); a mirror ray also adds the
   radiance of every light of finite size it hits before the next object
   (lights are only reached this way after a mirror choice, and only by
   shadow rays after a diffuse one, so no light path is counted twice).
3. Russian roulette: once a path has made ``russian_roulette_depth`` hits
   (the camera hit is the first), it continues from each further hit with
   probability ``q = min(1, max(beta))`` and ``beta <- beta / q``.

``max_bounces`` is the number of bounces after the camera hit, as in
Cycles: 0 is direct light only. The continuation ray of the last vertex is
marched without normals, only to gather the world and lights (an
*environment ray*); it is not traced when there is nothing to gather.

All rays of one stage (the shadow rays of a vertex depth, the
continuation rays) are marched together, with one ``march`` call per
object, also over several runs of tiles shaded together. Only what the scene needs is computed, and what is skipped is
counted (``COUNT_KEYS``): no shadow ray where a light cannot contribute
(below the horizon, outside a spot's cone, behind an area light, a pure
mirror), no shadow ray through later objects once an earlier one blocks
it, no mirror or light-hit code in a scene without mirror materials, no
path at all when the scene has nothing that emits.

Randomness is tied to the work: stage ``(vertex depth, purpose, object)``
of the run of tiles starting at tile ``t`` of camera sample ``s`` uses the
seed drawn from ``SeedSequence(seed, spawn_key=(SHADING_STREAM, s, t, depth,
purpose, object))``; with the adaptive marcher, ray ``i`` of the run in
that stage draws from the ``i``-th stream of that seed
(``gpis_addon.marching.streams.ray_keys``), with the uniform one the run is
marched alone with that seed. So a render does not depend on how tiles are
batched, nor on which runs are shaded together.
"""

from dataclasses import dataclass

import numpy as np

from .. import validation
from ..gp import markov as state_space
from ..marching.march import march
from ..marching.markov import markov_startable
from ..marching.memory import MEMORY_MODELS, START_OFFSET, RayMemory, secondary_memory
from ..marching.streams import ray_keys
from .lights import Light
from .materials import Material
from .sampling import cosine_hemisphere, reflect
from .scene import Hits, scattered_results

SHADING_STREAM = 2
_SHADOW, _CONTINUATION, _CHOICES = 0, 1, 2

COUNT_KEYS = (
    "shadow_rays",            # shadow rays marched (each through the objects it needed)
    "shadow_rays_blocked",    # shadow rays that met an object before the light
    "shadow_rays_skipped",    # light samples that cannot contribute: no ray
    "shadow_marches_saved",   # (shadow ray, object) pairs skipped: an earlier object blocked it
    "shadow_samples",         # GP samples of shadow rays
    "bounce_rays",            # continuation rays marched with normals (the path goes on)
    "bounce_samples",
    "environment_rays",       # continuation rays of the last vertex (gather only)
    "environment_samples",
    "environment_rays_skipped",  # last vertices with nothing to gather: no ray
    "mirror_vertices",        # vertices that continued as a mirror
    "roulette_terminated",    # paths stopped by Russian roulette
    "paths_skipped",          # camera hits not shaded: the scene emits nothing
    "secondary_march_calls",
)


def depth_keys(max_bounces):
    """Per-depth counters: ``shadow<k>_rays/_samples`` for the shadow rays of
    vertex ``k`` and ``bounce<k>_rays/_samples`` for the rays that leave
    vertex ``k - 1`` (bounce ``k``), ``k = 0 .. max_bounces``."""
    keys = []
    for k in range(max_bounces + 1):
        keys += [f"shadow{k}_rays", f"shadow{k}_samples"]
        if k:
            keys += [f"bounce{k}_rays", f"bounce{k}_samples"]
    return tuple(keys)


@dataclass(frozen=True, eq=False)
class Shading:
    """What the Combined pass needs besides the fields and the camera.

    ``materials``: one ``Material`` per field (same order); ``lights``: a
    sequence of ``gpis_addon.render.lights`` lights; ``world``: the constant
    radiance of the environment (linear RGB, Cycles' world Background
    colour times strength); ``max_bounces`` >= 0; ``memory_model`` one of
    ``gpis_addon.marching.memory.MEMORY_MODELS``; ``russian_roulette_depth`` >= 1;
    ``ray_length`` the longest distance a shadow or continuation ray is
    marched. The default ``inf`` relies on each mean's band box to end the
    rays (every mesh and sphere mean has one); a mean without one, such as
    ``PlaneSDF``, needs a finite ``ray_length``.
    """

    materials: tuple
    lights: tuple = ()
    world: tuple = (0.0, 0.0, 0.0)
    max_bounces: int = 4
    memory_model: str = "renewal+"
    russian_roulette_depth: int = 3
    ray_length: float = np.inf

    def __post_init__(self):
        try:
            materials = tuple(self.materials)
            lights = tuple(self.lights)
        except TypeError:
            raise validation.ArgumentError("materials and lights must be sequences") from None
        if not materials:
            raise validation.ArgumentError("materials must hold one Material per field")
        for k, m in enumerate(materials):
            if not isinstance(m, Material):
                raise validation.ArgumentError(f"materials[{k}] must be a Material, got {type(m).__name__}")
        for k, light in enumerate(lights):
            if not isinstance(light, Light):
                raise validation.ArgumentError(f"lights[{k}] must be a gpis_addon light, got {type(light).__name__}")
        world = validation.vector3("world", self.world)
        if np.any(world < 0.0):
            raise validation.ArgumentError(f"world must not be negative, got {world.tolist()}")
        if self.memory_model not in MEMORY_MODELS:
            raise validation.ArgumentError(f"memory_model must be one of {MEMORY_MODELS}, got {self.memory_model!r}")
        object.__setattr__(self, "materials", materials)
        object.__setattr__(self, "lights", lights)
        object.__setattr__(self, "world", world)
        object.__setattr__(self, "max_bounces",
                           validation.positive_int("max_bounces", self.max_bounces, minimum=0))
        try:
            length = float(self.ray_length)
        except (TypeError, ValueError):
            length = np.nan
        if not length > 0.0:
            raise validation.ArgumentError(f"ray_length must be a positive number or inf, got {self.ray_length!r}")
        object.__setattr__(self, "ray_length", length)
        object.__setattr__(self, "russian_roulette_depth",
                           validation.positive_int("russian_roulette_depth",
                                                   self.russian_roulette_depth))

    @property
    def count_keys(self):
        return COUNT_KEYS + depth_keys(self.max_bounces)

    @property
    def needs_memory(self):
        return self.memory_model != "none"


def _seed(key, depth, purpose, obj):
    seed, sample, tile = key
    ss = np.random.SeedSequence(seed, spawn_key=(SHADING_STREAM, sample, tile, depth, purpose, obj))
    return int(ss.generate_state(1, dtype=np.uint64)[0])


class _Source:
    """Where secondary rays start: the object and the row of its last march
    result for each ray (``obj`` -1: nowhere, an independent start)."""

    def __init__(self, results, obj, row):
        self.results, self.obj, self.row = results, obj, row

    def take(self, rows):
        return _Source(self.results, self.obj[rows], self.row[rows])


def _padded_memory(source, k, directions, model):
    """``RayMemory`` for all rays of a march on object ``k``: the rays that
    start on ``k`` carry its realization, the others nothing (count 0)."""
    own = np.flatnonzero(source.obj == k)
    if own.size == 0:
        return None
    mem = secondary_memory(source.results[k], source.row[own], directions[own], model)
    n, p = directions.shape[0], mem.size
    points = np.zeros((n, p, 3))
    values = np.zeros((n, p))
    deriv = np.zeros((n, p), dtype=bool)
    dirs = np.zeros((n, p, 3))
    count = np.zeros(n, dtype=np.int64)
    points[own], values[own], deriv[own] = mem.points, mem.values, mem.is_derivative
    dirs[own], count[own] = mem.directions, mem.count
    return RayMemory(points, values, deriv, dirs, count)


def _run_slices(run, n_runs):
    """``(r, slice)`` of every run present in ``run`` (non-decreasing run indices)."""
    edges = np.searchsorted(run, np.arange(n_runs + 1))
    return [(r, slice(edges[r], edges[r + 1])) for r in range(n_runs) if edges[r + 1] > edges[r]]


class _Tracer:
    """The paths of one or more runs of tiles; ``run`` fills ``radiance``,
    ``samples`` and ``counts``.

    ``keys[r]`` is the key ``(seed, sample, tile)`` of run ``r``, and
    ``run_of_ray`` the run of each camera ray (non-decreasing: the runs'
    rays are consecutive). Every stage keeps its rays ordered by run and,
    within a run, in the order that run alone would give them, and ray
    ``i`` of run ``r`` in a stage draws from the stream ``i`` of that run's
    stage seed (``march(keys=...)`` with ``gpis_addon.marching.streams.ray_keys``):
    the adaptive marcher then marches the stage of all runs in one call per
    object and sampler with the result of marching each run alone. A ray's
    sampler follows from its own memory (none on the object, memory the
    state-space sampler can start from, other memory: ``_sampler_class``);
    the uniform marcher marches run by run.
    ``counts[name]`` holds one counter per run.
    """

    def __init__(self, fields, shading, keys, run_of_ray, march_args):
        self.fields = fields
        self.shading = shading
        self.keys = list(keys)
        self.n_runs = len(self.keys)
        self.run_of_ray = np.asarray(run_of_ray, dtype=np.int64)
        self.march_args = march_args
        self.adaptive = march_args.get("method", "adaptive") == "adaptive"
        self.colors = np.array([m.color for m in shading.materials])
        self.mirror = np.array([m.mirror for m in shading.materials])
        self.offsets = np.array([START_OFFSET * f.kernel.min_lengthscale for f in fields])
        self.world = shading.world
        self.world_emits = bool(np.any(self.world > 0.0))
        self.has_mirror = any(m.has_mirror for m in shading.materials)
        self.has_diffuse = any(m.has_diffuse for m in shading.materials)
        self.lights = [light for light in shading.lights if light.emits]
        self.hittable = [light for light in self.lights if not light.delta]
        self.counts = {key: np.zeros(self.n_runs, dtype=np.int64) for key in shading.count_keys}

    def _per_run(self, run, weights=None):
        """Rays (or ``weights`` summed) per run, for the runs ``run`` of some rays."""
        counts = np.bincount(run, weights=weights, minlength=self.n_runs)
        return counts.astype(np.int64) if weights is not None else counts

    def _stage_keys(self, run, depth, purpose, k):
        """Stream keys of rays of runs ``run`` (non-decreasing): ray ``i`` of run ``r``
        gets key ``i`` of the seed of ``(r, depth, purpose, k)``."""
        return np.concatenate([ray_keys(_seed(self.keys[r], depth, purpose, k), sl.stop - sl.start)
                               for r, sl in _run_slices(run, self.n_runs)])

    def _sampler_class(self, f, k, origins, directions, t_min, source, run, memory):
        """The rays of a march on object ``k`` grouped by the sampler they get: without
        memory on ``k``, with memory the state-space sampler can start from, with
        other memory. Each adaptive ray is classed by its own memory, so that a
        ray's sampler does not depend on the other rays of its run. The uniform
        marcher draws a run from one seed: it marches run by run (the rays of a
        run that carry no memory on ``k`` padded with none). ``memory`` is the
        padded memory of all the rays (None when none carries any)."""
        if not self.adaptive:
            return [np.arange(sl.start, sl.stop) for _, sl in _run_slices(run, self.n_runs)]
        own = np.flatnonzero(source.obj == k) if memory is not None else np.zeros(0, dtype=np.int64)
        label = np.zeros(run.shape, dtype=np.int64)
        label[own] = 1
        markov_possible = self.march_args.get("markov", True) and state_space.model_for(f.kernel) is not None
        if markov_possible and own.size:
            startable = markov_startable(f.kernel, origins[own], directions[own], t_min[own],
                                         memory.subset(own))
            label[own[~startable]] = 2
        return [np.flatnonzero(label == c) for c in range(3) if np.any(label == c)]

    def _march_object(self, k, f, origins, directions, t_min, t_max, source, run, depth, purpose,
                      normals, keep_memory):
        """March the rays of runs ``run`` against object ``k``; one ``MarchResult`` for all."""
        memory = (_padded_memory(source, k, directions, self.shading.memory_model)
                  if self.shading.needs_memory else None)
        keys = self._stage_keys(run, depth, purpose, k) if self.adaptive else None
        parts = []
        for rows in self._sampler_class(f, k, origins, directions, t_min, source, run, memory):
            carries = memory is not None and np.any(source.obj[rows] == k)
            if self.adaptive:
                stream = dict(keys=keys[rows])
            else:
                stream = dict(seed=_seed(self.keys[run[rows[0]]], depth, purpose, k))
            r = march(f, origins[rows], directions[rows], t_min=t_min[rows], t_max=t_max[rows],
                      normals=normals, keep_memory=keep_memory,
                      memory=memory.subset(rows) if carries else None, **stream, **self.march_args)
            parts.append((rows, r))
        if len(parts) == 1:
            return parts[0][1]
        return scattered_results(origins.shape[0], parts)

    def _march(self, origins, directions, t_max, source, run, depth, purpose, normals, keep_memory,
               shadow=False):
        """March rays (of runs ``run``) against every object; returns the results
        and the GP samples per ray.

        For ``shadow`` rays the objects are marched in turn, a ray already
        blocked is not marched again, and the blocked mask is returned
        instead of the results.
        """
        n = origins.shape[0]
        t_min = np.where(source.obj >= 0, self.offsets[np.maximum(source.obj, 0)], 0.0)
        samples = np.zeros(n, dtype=np.int64)
        results = []
        blocked = np.zeros(n, dtype=bool)
        for k, f in enumerate(self.fields):
            rows = np.flatnonzero(~blocked) if shadow else np.arange(n)
            marched = self._per_run(run[rows])
            if shadow:
                self.counts["shadow_marches_saved"] += self._per_run(run) - marched
                if rows.size == 0:
                    continue
            r = self._march_object(k, f, origins[rows], directions[rows], t_min[rows], t_max[rows],
                                   source.take(rows), run[rows], depth, purpose, normals,
                                   keep_memory)
            self.counts["secondary_march_calls"] += marched > 0
            samples[rows] += r.n_samples
            if shadow:
                blocked[rows[r.hit]] = True
            results.append(r)
        return (blocked if shadow else results), samples

    def _add_samples(self, path_ray, samples):
        per_ray = np.bincount(path_ray, weights=samples, minlength=self.samples.size)
        self.samples += per_ray.astype(np.int64)

    def _direct_light(self, depth, path_ray, beta, obj, pos, n_s, source, u):
        """Shadow rays of the lights at the vertices; adds their contributions."""
        c = self.counts
        run = self.run_of_ray[path_ray]
        diffuse = (1.0 - self.mirror[obj])[:, None] * self.colors[obj] / np.pi
        groups = []
        for j, light in enumerate(self.lights):
            w, dist, weight = light.sample(pos, u[:, 2 * j:2 * j + 2])
            cos = np.einsum("ij,ij->i", w, n_s)
            contribution = beta * diffuse * weight * np.maximum(cos, 0.0)[:, None]
            useful = np.flatnonzero(np.any(contribution > 0.0, axis=1))
            c["shadow_rays_skipped"] += self._per_run(run) - self._per_run(run[useful])
            groups.append((useful, w[useful], dist[useful], contribution[useful]))
        rows = np.concatenate([g[0] for g in groups])
        if rows.size == 0:
            return
        # Light by light within each run, runs in order: the order of each run alone.
        order = np.argsort(run[rows], kind="stable")
        rows = rows[order]
        directions = np.concatenate([g[1] for g in groups])[order]
        t_max = np.minimum(np.concatenate([g[2] for g in groups])[order], self.shading.ray_length)
        contribution = np.concatenate([g[3] for g in groups])[order]
        blocked, samples = self._march(pos[rows], directions, t_max, source.take(rows), run[rows],
                                       depth, _SHADOW, normals=False, keep_memory=False,
                                       shadow=True)
        free = ~blocked
        c["shadow_rays_blocked"] += self._per_run(run[rows[blocked]])
        np.add.at(self.radiance, path_ray[rows[free]], contribution[free])
        self._add_samples(path_ray[rows], samples)
        rays, drawn = self._per_run(run[rows]), self._per_run(run[rows], samples)
        c["shadow_rays"] += rays
        c["shadow_samples"] += drawn
        c[f"shadow{depth}_rays"] += rays
        c[f"shadow{depth}_samples"] += drawn

    def _gather_light_hits(self, origins, directions, t_next, beta, path_ray):
        """Radiance of finite lights seen by mirror rays before their next hit
        (a sun only by rays that escape)."""
        for light in self.hittable:
            t, radiance = light.hit(origins, directions)
            seen = (t < t_next) | np.isinf(t_next)
            if np.any(seen):
                np.add.at(self.radiance, path_ray[seen], beta[seen] * radiance[seen])

    def _uniforms(self, path_ray, depth):
        """The uniform numbers of the vertices ``path_ray`` at ``depth``: one
        stream per run, drawn for that run's vertices in order."""
        u = np.empty((path_ray.size, 2 * len(self.lights) + 4))
        for r, sl in _run_slices(self.run_of_ray[path_ray], self.n_runs):
            rng = np.random.default_rng(_seed(self.keys[r], depth, _CHOICES, 0))
            u[sl] = rng.random((sl.stop - sl.start, u.shape[1]))
        return u

    def run(self, origins, directions, hits):
        n = origins.shape[0]
        self.radiance = np.zeros((n, 3))
        self.samples = np.zeros(n, dtype=np.int64)
        path_ray = np.flatnonzero(hits.obj >= 0)
        if not (self.lights or self.world_emits):
            self.counts["paths_skipped"] += self._per_run(self.run_of_ray[path_ray])
            return
        beta = np.ones((path_ray.size, 3))
        d_in = directions[path_ray]
        obj = hits.obj[path_ray]
        pos, nrm = hits.position[path_ray], hits.normal[path_ray]
        source = _Source(hits.results, obj, path_ray)
        shadows = bool(self.lights) and self.has_diffuse
        max_bounces = self.shading.max_bounces
        c = self.counts
        for depth in range(max_bounces + 1):
            if path_ray.size == 0:
                break
            run = self.run_of_ray[path_ray]
            flip = np.einsum("ij,ij->i", nrm, d_in) > 0.0
            n_s = np.where(flip[:, None], -nrm, nrm)
            u = self._uniforms(path_ray, depth)
            if shadows:
                self._direct_light(depth, path_ray, beta, obj, pos, n_s, source, u)
            last = depth == max_bounces
            mirror_lobe = (u[:, -4] < self.mirror[obj]) if self.has_mirror else \
                np.zeros(path_ray.size, dtype=bool)
            if last:
                # Only the world (any lobe) and finite lights (mirror) can still be seen.
                gather = self.world_emits | (mirror_lobe & bool(self.hittable))
            else:
                gather = np.ones(path_ray.size, dtype=bool)
            beta = beta * self.colors[obj]
            alive = gather & np.any(beta > 0.0, axis=1)
            if not last and depth + 1 >= self.shading.russian_roulette_depth:
                q = np.minimum(beta.max(axis=1), 1.0)
                survive = u[:, -3] < q
                c["roulette_terminated"] += self._per_run(run[alive & ~survive])
                alive &= survive
                beta = beta / np.where(alive, q, 1.0)[:, None]
            if last:
                c["environment_rays_skipped"] += self._per_run(run[~alive])
            keep = np.flatnonzero(alive)
            if keep.size == 0:
                break
            new_d = cosine_hemisphere(n_s[keep], u[keep, -2:])
            lobe = mirror_lobe[keep]
            if self.has_mirror and np.any(lobe):
                new_d[lobe] = reflect(d_in[keep][lobe], n_s[keep][lobe])
                c["mirror_vertices"] += self._per_run(run[keep][lobe])
            path_ray, beta, obj, pos = path_ray[keep], beta[keep], obj[keep], pos[keep]
            run = run[keep]
            results, samples = self._march(pos, new_d, np.full(keep.size, self.shading.ray_length),
                                           source.take(keep), run, depth, _CONTINUATION,
                                           normals=not last,
                                           keep_memory=not last and self.shading.needs_memory)
            self._add_samples(path_ray, samples)
            rays, drawn = self._per_run(run), self._per_run(run, samples)
            kind = "environment" if last else "bounce"
            c[f"{kind}_rays"] += rays
            c[f"{kind}_samples"] += drawn
            if not last:
                c[f"bounce{depth + 1}_rays"] += rays
                c[f"bounce{depth + 1}_samples"] += drawn
            nxt = Hits.nearest(results)
            escaped = nxt.obj < 0
            if self.world_emits and np.any(escaped):
                np.add.at(self.radiance, path_ray[escaped], beta[escaped] * self.world)
            if self.hittable and np.any(lobe):
                self._gather_light_hits(pos[lobe], new_d[lobe], nxt.t[lobe], beta[lobe],
                                        path_ray[lobe])
            if last:
                break
            hit = np.flatnonzero(~escaped)
            path_ray, beta = path_ray[hit], beta[hit]
            d_in, obj = new_d[hit], nxt.obj[hit]
            pos, nrm = nxt.position[hit], nxt.normal[hit]
            source = _Source(results, obj, hit)


def shade_rays(fields, shading, origins, directions, hits, runs, march_args):
    """Radiance (R, 3) of camera rays whose nearest hits are ``hits``.

    ``hits`` is the ``scene.Hits`` of one ``MarchResult`` per field for the rays
    ``origins``/``directions`` (marched with normals, and with
    ``keep_memory=True`` unless the memory model is ``none``). The rays are
    one or more runs of tiles, consecutive: ``runs`` lists ``(key, size)``
    per run, ``key`` being ``(seed, sample, tile)`` (see the module
    docstring); each run's radiance is the one it has when shaded alone.
    ``march_args`` go to every secondary ``march`` (method, eta, ...).
    Returns ``(radiance, samples, counts)``: the GP samples of the
    secondary rays of each camera ray (R,) and, per run, a dict of the
    counters of ``shading.count_keys``.
    """
    keys = [key for key, _ in runs]
    sizes = [size for _, size in runs]
    if sum(sizes) != origins.shape[0]:
        raise validation.ArgumentError(f"runs hold {sum(sizes)} rays, not {origins.shape[0]}")
    tracer = _Tracer(fields, shading, keys, np.repeat(np.arange(len(runs)), sizes), march_args)
    tracer.run(origins, directions, hits)
    counts = [{key: int(values[r]) for key, values in tracer.counts.items()}
              for r in range(len(runs))]
    return tracer.radiance, tracer.samples, counts
