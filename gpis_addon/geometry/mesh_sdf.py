"""Signed distance to a triangle mesh, sampled on a grid, as a GPIS mean.

``MeshSDF(vertices, triangles)`` turns a world-space triangle mesh into a
mean ``mu`` with ``mu < 0`` inside. Two functions are involved:

* the **exact signed distance** ``s(x) = sign(x) * d(x)``, where ``d`` is the
  Euclidean distance to the union of the triangles (``exact_value``);
* the **mean itself**: the trilinear interpolant ``I`` of the truncated
  distance ``clamp(s, -B, B)`` sampled on a regular grid covering the mesh's
  bounding box plus a margin (``value``, ``gradient``). The renderer evaluates
  the mean on the order of 1e8 times per image, so it must be a table lookup.

Everything the marcher relies on is stated for ``I``, not for ``s``: its
Lipschitz constant ``lipschitz`` is the exact one of the interpolant, and
``band_box`` contains every point where ``|I| <= width``. How far ``I`` is from
``s`` is measured, not assumed: ``measure_error`` samples points in the band
and records ``max |I - s|`` as ``interpolation_error``. For a smooth surface
of curvature radius ``rho`` it is about ``3 h^2 / (8 rho)`` (trilinear
interpolation of a C^2 function errs by at most ``sum_i h^2 max|f_ii| / 8``)
plus the kinks of the polyhedral distance at the mesh's edges.

Cost: ``value`` is 8 table look-ups and 7 linear interpolations per point
(~80 ns per point here); building takes about a second for 1e4 triangles on
a 128^3 grid (``python -m gpis_addon.bench --sdf``).

Sign rules
----------
``pseudonormal``: on a closed, consistently oriented 2-manifold the sign of
``(x - c) . n_c`` is the sign of ``s`` (Baerentzen and Aanaes, 2005), where
``c`` is the closest point and ``n_c`` the angle-weighted pseudonormal of the
feature containing ``c``: the face normal, the sum of the two face normals of
an edge, or ``sum_t alpha_t n_t`` over the triangles at a vertex (``alpha_t``
is the triangle's angle at that vertex).

``winding``: the generalized winding number
``w(x) = (1 / 4 pi) sum_t Omega_t(x)`` (``Omega_t`` the signed solid angle of
triangle ``t`` seen from ``x``); ``x`` is inside where ``w(x) > 1/2``. It is
integer off the surface of a closed mesh (also when it self-intersects) and
degrades gracefully on open meshes. On an open mesh the set ``w = 1/2`` is a
sheet spanning each hole; ``s`` changes sign across it although ``d > 0``
there, so the mean jumps from ``+d`` to ``-d`` across one grid cell and its
Lipschitz constant grows accordingly (the value stays exact for the marcher,
it just makes the steps short near the sheet).

``auto`` picks ``pseudonormal`` when ``is_closed`` holds and ``winding``
otherwise. ``is_closed`` means: every edge is shared by exactly two triangles
that traverse it in opposite directions, and the triangles around every
vertex form a single fan. Self-intersections are not detected; pass
``sign="winding"`` for a closed mesh that intersects itself.

Mesh clean-up: vertices with identical coordinates are merged, and triangles
whose area is zero to rounding (``|ab x ac| <= 64 eps L^2``, ``L`` the longest
edge) are dropped.

The parts live in their own modules: ``mesh_checks`` (input checks,
clean-up, closed-manifold test), ``predicates`` (exact orientation),
``triangle_distance`` (the exact nearest triangle), ``winding`` (the winding
number), ``narrow_band`` (the grid build); this module holds the mean.
"""

import time

import numpy as np

from .. import validation
from ..workers import Stopped, effective_workers, report
from .means import Mean
from .mesh_checks import checked_mesh, cleaned_mesh, is_closed_manifold
from .narrow_band import DEFAULT_RESOLUTION, MIN_RESOLUTION, NarrowBandGrid
from .triangle_distance import TriangleDistance
from .winding import WindingNumber

__all__ = ["DEFAULT_RESOLUTION", "MIN_RESOLUTION", "SIGN_RULES", "MeshSDF", "Stopped"]

SIGN_RULES = ("auto", "pseudonormal", "winding")
_EVAL_CHUNK = 1 << 14


class MeshSDF(TriangleDistance, WindingNumber, NarrowBandGrid, Mean):
    """Trilinearly interpolated, truncated signed distance to a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float, world space.
    triangles : (T, 3) int, indices into ``vertices``; the winding
        ``(a, b, c)`` with normal ``(b - a) x (c - a)`` points outwards.
    resolution : grid nodes along the longest axis of the grid box.
    sign : ``"auto"``, ``"pseudonormal"`` or ``"winding"`` (module docstring).
    band : truncation half-width ``B``: the sampled values are
        ``clamp(s, -B, B)``. Default ``6 h``; never less than ``2 h``.
        Truncation replaces ``s`` by ``+-B`` only where ``|s| > B``, so it
        cannot create or remove zeros of the mean; as long as ``B`` exceeds
        the band the marcher samples (``Q_eta sigma`` plus its step margin),
        the truncated mean still certifies every long-range step there, so
        where ``f`` can cross zero is unchanged. The grid reaches
        ``R = min(B, L / 2)`` beyond the mesh's box (``L`` its longest side)
        and holds exact distances up to ``min(B, 6 h)``, beyond that within
        ``sqrt(3) h`` above them (``narrow_band``): the build costs the same
        for any ``B`` at least ``L / 2``.
    workers : processes that compute the distances of the nodes (in the band
        and beyond it) side by side (``gpis_addon.workers``); the grid does
        not depend on it.
    executor : a ``concurrent.futures.Executor`` or a Dask client that
        computes them instead (``gpis_addon.workers.ordered_map``).
    progress : ``progress(fraction)`` is called about once a second while the
        grid is built; if it returns ``False`` the build stops and raises
        ``gpis_addon.workers.Stopped`` (worker processes are terminated).
        During the single distance transform of a band wider than ``6 h``
        (``narrow_band``; a few seconds at resolution 384) it is called every
        0.25 s; a stop there leaves the transform to finish in a thread.

    Outside the grid box ``G`` (``x_G`` the closest point of ``G``):
    ``mu(x) = max(I(x_G), b + |x - x_G|)`` with ``b`` the smallest node value
    on the boundary of ``G`` (``b = B`` for closed meshes with ``B <= L / 2``,
    whose boundary nodes are all at distance ``>= B + 2 h``). This is
    continuous (on the boundary ``I >= b``), positive when ``b > 0``, grows
    linearly far away, and is Lipschitz with ``max(L_I, 1)``: ``x -> x_G`` is
    1-Lipschitz, the maximum of Lipschitz functions keeps the larger
    constant, and a segment crossing the boundary splits into pieces of each
    kind. For a wide band (``B > L / 2``) this far field stands in for the
    distance beyond the grid: every path from ``x`` to the mesh crosses the
    boundary of ``G``, so ``d(x) >= |x - x_G| + min_{boundary} d``, and
    ``d(x) <= |x - x_G| + d(x_G)``; ``b + |x - x_G|`` stays within the spread of
    the boundary values (about the mesh's size, plus ``sqrt(3) h``) of ``d``,
    however far ``x`` is.

    Attributes
    ----------
    lipschitz : exact Lipschitz constant of the mean, ``max(L_I, 1)``.
    grid_lipschitz : ``L_I``, the Lipschitz constant of the interpolant.
    is_closed, sign_rule, band (``B``), reach (``R``), exact_band (``E``),
    spacing (``h``), origin, shape, margin.
    box : ``(lo, hi)`` corners of the grid box; lo, hi : the mesh's bounding box.
    vertices, triangles : the cleaned mesh (merged vertices, no zero-area
        triangles).
    interpolation_error : ``None`` until ``measure_error`` runs.
    build_seconds : wall time of the construction.
    """

    def __init__(self, vertices, triangles, resolution=DEFAULT_RESOLUTION, sign="auto", band=None,
                 workers=1, progress=None, executor=None):
        started = time.perf_counter()
        resolution = validation.positive_int("resolution", resolution, minimum=MIN_RESOLUTION)
        workers = effective_workers(workers)
        if progress is not None and not callable(progress):
            raise validation.ArgumentError("progress must be a callable or None")
        if sign not in SIGN_RULES:
            raise validation.ArgumentError(f"sign must be one of {SIGN_RULES}, got {sign!r}")
        band = None if band is None else validation.positive_scalar("band", band)
        v, t = cleaned_mesh(*checked_mesh(vertices, triangles))
        self.vertices, self.triangles = v, t
        self.is_closed = is_closed_manifold(t, len(v))
        if sign == "pseudonormal" and not self.is_closed:
            raise validation.ArgumentError("sign 'pseudonormal' needs a closed mesh (is_closed is False); use 'winding'")
        if sign == "auto":
            sign = "pseudonormal" if self.is_closed else "winding"
        self.sign_rule = sign
        self._prepare_triangles()
        self._prepare_pseudonormals()
        self._prepare_boundary()
        self._layout_grid(resolution, band)
        self._tree = None
        self._grid = self._sample_grid(workers, progress, executor)
        self._flat = self._grid.reshape(-1)
        self.grid_lipschitz = self._grid_lipschitz(progress)
        self.lipschitz = max(self.grid_lipschitz, 1.0)
        faces = np.concatenate([self._grid[[0, -1]].ravel(), self._grid[:, [0, -1]].ravel(),
                                self._grid[:, :, [0, -1]].ravel()])
        self._boundary_min = float(faces.min())
        self._interpolation_error = None
        self.build_seconds = time.perf_counter() - started
        report(progress, 1.0)

    # ---------------------------------------------------------------- setup

    def exact_value(self, x):
        """Exact signed distance (P, 3) -> (P,), with the sign rule of the mesh."""
        x = validation.points3("x", x)
        d2, tri = self._nearest_triangles(x)
        d = np.sqrt(d2)
        if self.sign_rule == "pseudonormal":
            closest, normal = self._closest_features(x, tri)
            inside = ((x - closest) * normal).sum(1) < 0
        else:
            inside = self.winding_number(x) > 0.5
        return np.where(inside, -d, d)

    # ------------------------------------------------------------ the mean

    def _locate(self, x):
        """Cell corner flat index, fractions, and the offset ``x - x_G``."""
        x = np.asarray(x, dtype=np.float64)
        q = np.clip(x, self.box[0], self.box[1])
        upper = np.asarray(self.shape) - 1
        t = np.clip((q - self.origin) / self.spacing, 0.0, upper)
        i = np.minimum(t.astype(np.int64), upper - 1)
        frac = t - i
        base = (i[:, 0] * self.shape[1] + i[:, 1]) * self.shape[2] + i[:, 2]
        return base, frac, x - q

    @staticmethod
    def _norm(o):
        """Euclidean norm of rows, without overflow for huge coordinates."""
        return np.hypot(np.hypot(o[:, 0], o[:, 1]), o[:, 2])

    def _corner_values(self, base):
        ny, nz = self.shape[1], self.shape[2]
        g = self._flat
        sy, sx = nz, ny * nz
        return [np.take(g, base + off) for off in (0, 1, sy, sy + 1, sx, sx + 1, sx + sy, sx + sy + 1)]

    def value(self, x):
        """The mean at points (P, 3): the trilinear interpolant inside the grid
        box, ``max(I(x_G), b + |x - x_G|)`` outside. Points must be finite."""
        x = np.asarray(x, dtype=np.float64)
        val = np.empty(len(x))
        for s in range(0, len(x), _EVAL_CHUNK):
            val[s:s + _EVAL_CHUNK] = self._value_chunk(x[s:s + _EVAL_CHUNK])
        return val

    def _value_chunk(self, x):
        (lo0, lo1, lo2), (hi0, hi1, hi2) = self.box
        n0, n1, n2 = self.shape
        inv_h = 1.0 / self.spacing
        x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
        q0, q1, q2 = np.clip(x0, lo0, hi0), np.clip(x1, lo1, hi1), np.clip(x2, lo2, hi2)
        t0, t1, t2 = (q0 - lo0) * inv_h, (q1 - lo1) * inv_h, (q2 - lo2) * inv_h
        i0 = np.minimum(t0.astype(np.int64), n0 - 2)
        i1 = np.minimum(t1.astype(np.int64), n1 - 2)
        i2 = np.minimum(t2.astype(np.int64), n2 - 2)
        u, v, w = t0 - i0, t1 - i1, t2 - i2
        base = (i0 * n1 + i1) * n2 + i2
        g, sy, sx = self._flat, n2, n1 * n2
        c000, c001 = g.take(base), g.take(base + 1)
        c010, c011 = g.take(base + sy), g.take(base + (sy + 1))
        c100, c101 = g.take(base + sx), g.take(base + (sx + 1))
        c110, c111 = g.take(base + (sx + sy)), g.take(base + (sx + sy + 1))
        c00 = c000 + w * (c001 - c000)
        c01 = c010 + w * (c011 - c010)
        c10 = c100 + w * (c101 - c100)
        c11 = c110 + w * (c111 - c110)
        c0 = c00 + v * (c01 - c00)
        val = c0 + u * (c10 + v * (c11 - c10) - c0)
        outside = np.flatnonzero((q0 != x0) | (q1 != x1) | (q2 != x2))
        if outside.size:
            o = x[outside] - np.column_stack([q0[outside], q1[outside], q2[outside]])
            val[outside] = np.maximum(val[outside], self._boundary_min + self._norm(o))
        return val

    def gradient(self, x):
        """Gradient of ``value`` (one-sided on cell faces and kinks)."""
        base, f, out = self._locate(x)
        c000, c001, c010, c011, c100, c101, c110, c111 = self._corner_values(base)
        u, v, w = f[:, 0], f[:, 1], f[:, 2]
        du = ((c100 - c000) * (1 - v) * (1 - w) + (c110 - c010) * v * (1 - w)
              + (c101 - c001) * (1 - v) * w + (c111 - c011) * v * w)
        dv = ((c010 - c000) * (1 - u) * (1 - w) + (c110 - c100) * u * (1 - w)
              + (c011 - c001) * (1 - u) * w + (c111 - c101) * u * w)
        dw = ((c001 - c000) * (1 - u) * (1 - v) + (c101 - c100) * u * (1 - v)
              + (c011 - c010) * (1 - u) * v + (c111 - c110) * u * v)
        grad = np.column_stack([du, dv, dw]) / self.spacing
        outside = np.flatnonzero(np.any(out != 0, axis=1))
        if outside.size:
            o = out[outside]
            dist = self._norm(o)
            g_in = np.where(o != 0, 0.0, grad[outside])
            inner = self.value(np.asarray(x, dtype=np.float64)[outside] - o)
            radial = self._boundary_min + dist > inner
            grad[outside] = np.where(radial[:, None], o / dist[:, None], g_in)
        return grad

    def band_box(self, width):
        """Box containing every point with ``|mu(x)| <= width``.

        Inside the grid box, the interpolant on a cell lies between the
        smallest and largest of its 8 node values, so ``|I| <= width`` only
        on cells having a node ``<= width`` and a node ``>= -width``: the box
        is the bounding box of those cells. Outside, ``mu >= b + dist`` with
        ``b`` the smallest boundary value, which adds the grid box dilated by
        ``width - b`` when ``width >= b``. Every march asks for it, mostly
        at the same few widths: the last few boxes are kept.
        """
        width = validation.finite_scalar("width", width)
        if width < 0:
            raise validation.ArgumentError(f"width must be non-negative, got {width!r}")
        cache = self.__dict__.setdefault("_band_boxes", {})
        if width not in cache:
            if len(cache) >= 16:
                cache.pop(next(iter(cache)))
            cache[width] = self._band_box(width)
        lo, hi = cache[width]
        return lo.copy(), hi.copy()

    def _band_box(self, width):
        g = self._grid
        lo_node, hi_node = g <= width, g >= -width
        lo_cell = np.zeros(tuple(n - 1 for n in self.shape), dtype=bool)
        hi_cell = np.zeros_like(lo_cell)
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    sl = (slice(a, a + lo_cell.shape[0]), slice(b, b + lo_cell.shape[1]),
                          slice(c, c + lo_cell.shape[2]))
                    lo_cell |= lo_node[sl]
                    hi_cell |= hi_node[sl]
        cells = lo_cell & hi_cell
        boxes = []
        if cells.any():
            idx = [np.flatnonzero(cells.any(axis=tuple(j for j in range(3) if j != k))) for k in range(3)]
            lo = self.origin + self.spacing * np.array([i[0] for i in idx])
            hi = self.origin + self.spacing * np.array([i[-1] + 1 for i in idx])
            boxes.append((lo, hi))
        if width >= self._boundary_min:
            grow = width - self._boundary_min
            boxes.append((self.box[0] - grow, self.box[1] + grow))
        if not boxes:
            return self.lo.copy(), self.lo.copy()
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    # -------------------------------------------------------- measurement

    def sample_band(self, n_points, seed=0):
        """Random points within ``E - sqrt(3) h`` of the mesh (``E = exact_band``,
        which is ``B`` unless the band is wider than 6 h): a uniform point of
        the surface plus a uniform offset in the ball of that radius. Every
        corner of their cells is within ``E``, so the nodes there hold exact
        distances and truncation is inactive."""
        n_points = validation.positive_int("n_points", n_points)
        rng = np.random.default_rng(seed)
        p = self._corners
        area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        tri = rng.choice(len(area), size=n_points, p=area / area.sum())
        r1, r2 = rng.random(n_points), rng.random(n_points)
        flip = r1 + r2 > 1
        r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
        surface = p[tri, 0] + r1[:, None] * (p[tri, 1] - p[tri, 0]) + r2[:, None] * (p[tri, 2] - p[tri, 0])
        direction = rng.normal(size=(n_points, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        reach = self.exact_band - np.sqrt(3) * self.spacing
        radius = reach * rng.random(n_points) ** (1 / 3)
        return surface + radius[:, None] * direction

    def measure_error(self, n_points=20000, seed=0):
        """Measure ``max |I(x) - s(x)|`` over ``sample_band(n_points, seed)``.

        Stores and returns it as ``interpolation_error``: the error of
        interpolating the exact distance, away from the truncation kink at
        ``|s| = B`` (where clamping alone costs up to ~0.2 h). On an open mesh
        the sample reaches the ``w = 1/2`` sheet at the holes' rims, where the
        mean jumps by design, and the figure reflects that jump.
        """
        x = self.sample_band(n_points, seed)
        self._interpolation_error = float(np.max(np.abs(self.value(x) - self.exact_value(x))))
        return self._interpolation_error

    @property
    def interpolation_error(self):
        """``max |I - s|`` of the last ``measure_error``, None before it."""
        return self._interpolation_error

