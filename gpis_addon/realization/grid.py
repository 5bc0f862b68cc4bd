"""Single realizations of a GPIS on a regular grid, exact in law.

A realization of ``f = mu + g`` is drawn at the nodes
``x_ijk = origin + h (i, j, k)`` of a grid with cubic cells of side ``h``.

**Where.** The grid covers the band ``{|mu| <= w}`` with ``w = z sigma`` and
``z = Phi^-1(1 - tolerance)``: at a point outside the band the sign of ``f``
differs from the sign of ``mu`` with probability below ``tolerance``. The
mean's ``band_box(w)`` gives the box; one cell of margin on every side puts the
outermost nodes strictly outside the band.

**How fine.** ``h = min(L / resolution, l_min / 4)`` with ``L`` the longest
side of the band box and ``l_min`` the kernel's shortest lengthscale: at least
the asked resolution, and at least four nodes per lengthscale. Linear
interpolation between nodes (what an iso-surface extractor does) then errs at
a cell's midpoint by a standard deviation of ``sqrt(3/2 + phi(h)/2 - 2 phi(h/2))``
times sigma: 0.013 for the squared exponential, 0.033 for Matern 5/2, 0.073
for Matern 3/2 (0.35 for the exponential kernel, whose paths are rough at any
spacing).

**Exact in law: circulant embedding** (Dietrich and Newsam 1997). The grid's
covariance ``K_pq = k(h (p - q))`` is a block of the covariance of a periodic
torus of ``m_a >= 2 n_a - 1`` nodes per axis whose covariance is the wrapped
kernel ``c(j) = k(h j~)``, ``j~`` the representative of ``j`` in
``[-m/2, m/2]``. A circulant is diagonalised by the discrete Fourier
transform: ``C = F^-1 diag(lambda) F`` with ``lambda = DFT(c)``, real because
``c`` is even. When every ``lambda >= 0``,
``g = F^-1 diag(sqrt(lambda)) F W`` with white noise ``W`` has covariance
``C`` and its restriction to the grid has covariance ``K``: exact.

The wrapped kernel is exact for every displacement shorter than half the
torus; its truncation at half the torus is what can make eigenvalues
negative. The minimal torus is tried first; while eigenvalues beyond
round-off (``ROUNDOFF`` times the largest) are negative, the torus is
enlarged, its volume at most doubling per step, until each side is twice the
kernel's correlation range (the distance beyond which the correlation stays
below ``CORRELATION_CUTOFF``, at round-off level: the kernel has vanished
before it wraps) or the memory limit is reached. Eigenvalues still negative
then are set to zero and the result reports
``clipped_weight = sum |lambda_-| / sum |lambda|``. Clipping adds the
positive semi-definite matrix ``sum |lambda_-| v v^T``, which raises the
variance of every node by the factor ``1 + w / (1 - 2 w)`` for
``w = clipped_weight`` (the trace of ``C`` is ``sum lambda = m^3 sigma^2``).

This module never imports bpy.
"""

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
from scipy.stats import norm

from .. import validation
from ..limits import MEMORY_LIMIT
from ..workers import Stopped, report

DEFAULT_RESOLUTION = 64
NODES_PER_LENGTHSCALE = 4
DEFAULT_TOLERANCE = 1e-6
DEFAULT_MAX_BYTES = MEMORY_LIMIT
CORRELATION_CUTOFF = 1e-12
TORUS_GROWTH = 2.0 ** (1.0 / 3.0)
# Negative eigenvalues smaller than this times the largest are FFT round-off.
ROUNDOFF = 1e-12
# Peak bytes per torus node: sqrt(lambda), the real part of a complex half
# spectrum (8), and the complex half spectrum being transformed (8), plus
# slabs and FFT work space (while preparing: the covariance (8) and its half
# spectrum (8)). 32 is the bound of the earlier whole-array transforms, whose
# measured peak was 25-30 with tracemalloc; the slab-wise ones need less.
TORUS_BYTES_PER_NODE = 32
# Per grid node: the mean on the grid, the realization, a slab of points.
GRID_BYTES_PER_NODE = 24
# Points per slab when the kernel or the mean is evaluated.
_CHUNK_POINTS = 1 << 18
# Torus nodes per slab of the axis-by-axis FFTs: a few tenths of a second.
_FFT_SLAB_NODES = 1 << 22


@dataclass(frozen=True)
class RealizationGrid:
    """One realization ``values[i, j, k] = f(origin + spacing * (i, j, k))``.

    ``torus_shape`` is the circulant torus the values were drawn on;
    ``clipped_weight`` the relative weight of the negative eigenvalues set to
    zero (0 up to round-off when the draw is exact in law).
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: np.ndarray
    band_width: float
    torus_shape: tuple
    clipped_weight: float

    @property
    def exact(self):
        """True when no eigenvalue beyond round-off had to be clipped."""
        return self.clipped_weight <= ROUNDOFF

    @property
    def variance_inflation(self):
        """Factor by which clipping raised the variance of every node."""
        w = self.clipped_weight
        return 1.0 + w / (1.0 - 2.0 * w)

    def node_positions(self, axis):
        """World coordinates of the nodes along ``axis`` (0, 1 or 2)."""
        return self.origin[axis] + self.spacing[axis] * np.arange(self.values.shape[axis])


def _field_parts(field):
    mean = getattr(field, "mean", None)
    kernel = getattr(field, "kernel", None)
    if mean is None or kernel is None or not callable(kernel):
        raise validation.ArgumentError("field must be a GPIS with a mean and a stationary kernel")
    return mean, kernel


def _box(name, bounds):
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        raise validation.ArgumentError(f"{name} must be a pair (lo, hi) of 3-vectors") from None
    lo = validation.vector3(name, lo)
    hi = validation.vector3(name, hi)
    if np.any(hi < lo):
        raise validation.ArgumentError(f"{name} must have lo <= hi on every axis, got {lo.tolist()} and {hi.tolist()}")
    return lo, hi


def _grid_spacing(extent, kernel, resolution, spacing):
    finest = kernel.min_lengthscale / NODES_PER_LENGTHSCALE
    if spacing is not None:
        if resolution is not None:
            raise validation.ArgumentError("spacing: give either resolution or spacing, not both")
        h = validation.positive_scalar("spacing", spacing)
        if h > finest * (1.0 + 1e-12):
            raise validation.ArgumentError(
                f"spacing must be at most min_lengthscale / {NODES_PER_LENGTHSCALE} = {finest:g} "
                f"to resolve the kernel, got {h:g}"
            )
        return h
    if resolution is None:
        resolution = DEFAULT_RESOLUTION
    resolution = validation.positive_int("resolution", resolution, minimum=2)
    longest = float(extent.max())
    return min(longest / resolution, finest) if longest > 0.0 else finest


def _correlation_range(kernel, spacing, limit):
    """Nodes per axis beyond which the correlation stays below the cutoff.

    For ``k = sigma^2 phi(sqrt(d^T A d))`` with decreasing ``phi``, the largest
    correlation on the plane ``d_a = t`` is reached at
    ``d = t A^-1 e_a / (A^-1)_aa``; the range along ``a`` is the first node
    distance ``t`` where that value falls below ``CORRELATION_CUTOFF``, capped
    at ``limit`` nodes.
    """
    cov = np.linalg.inv(kernel.precision)
    t = spacing * np.arange(limit + 1, dtype=np.float64)
    ranges = []
    for a in range(3):
        u = cov[:, a] / cov[a, a]
        corr = np.abs(kernel(t[:, None] * u[None, :])) / kernel.variance
        below = corr <= CORRELATION_CUTOFF
        tail = np.flatnonzero(~below)
        ranges.append(int(min(tail[-1] + 1 if tail.size else 0, limit)))
    return np.array(ranges)


def _torus_bytes(shape):
    return TORUS_BYTES_PER_NODE * math.prod(int(n) for n in shape)  # Python ints: no overflow


def _torus_ladder(shape, correlation_range, budget):
    """Candidate tori, smallest first, each within ``budget`` bytes.

    The first is the minimal embedding, sides ``2 n - 1``: the grid fits
    without wrapping. The next ones have sides ``max(2 n - 1, f 2 R)`` for
    the correlation range ``R`` and growing ``f``, each side at most
    ``TORUS_GROWTH`` times the previous one, up to ``f = 1``, where the kernel
    has decayed to round-off at half the torus and enlarging cannot help.
    Sides are rounded up to fast FFT lengths.
    """
    minimal = 2 * np.asarray(shape, dtype=np.int64) - 1
    target = 2 * np.asarray(correlation_range, dtype=np.int64)

    def torus(f):
        sides = np.maximum(minimal, np.ceil(f * target).astype(np.int64))
        return tuple(scipy.fft.next_fast_len(int(s), real=True) for s in sides)

    ladder = [torus(0.0)]
    longer = target > minimal
    if not np.any(longer):
        return ladder
    f = float(np.min(minimal[longer] / target[longer]))
    while f < 1.0:
        f = min(1.0, f * TORUS_GROWTH)
        candidate = torus(f)
        if _torus_bytes(candidate) > budget:
            break
        if candidate != ladder[-1]:
            ladder.append(candidate)
    return ladder


class _Checkpoints:
    """Stop checks of a long computation, and its progress over stages of [0, 1].

    ``stage(lo, hi)`` maps the fraction of the current stage onto
    ``[lo, hi]``; calling the object with that fraction asks ``should_stop()``
    and reports ``progress(lo + (hi - lo) fraction)``, and raises ``Stopped``
    when the first says True or the second returns False.
    """

    def __init__(self, should_stop=None, progress=None):
        for name, hook in (("should_stop", should_stop), ("progress", progress)):
            if hook is not None and not callable(hook):
                raise validation.ArgumentError(f"{name} must be a callable or None")
        self.should_stop, self.progress = should_stop, progress
        self.lo, self.hi = 0.0, 1.0
        self.last = 0.0  # the last fraction reported

    def stage(self, lo, hi):
        self.lo, self.hi = float(lo), float(hi)

    def __call__(self, fraction=0.0):
        if self.should_stop is not None and self.should_stop():
            raise Stopped("realization sampling stopped on request")
        self.last = self.lo + (self.hi - self.lo) * min(max(fraction, 0.0), 1.0)
        if self.progress is not None:
            report(self.progress, self.last)


def _wrapped_covariance(kernel, torus, spacing, check):
    """``c(j) = k(h j~)`` on the torus.

    Built slab by slab along axis 0 for ``j_0 <= m_0 / 2``; the other half
    follows from ``k(-d) = k(d)``: ``c(j) = c(-j mod m)``. ``check(fraction)``
    is called before each slab of rows, computed or mirrored: the rows fill
    the first half of the torus's stage of ``prepare``, its FFT the second.
    """
    offsets = []
    for m in torus:
        j = np.arange(m)
        offsets.append(spacing * np.where(j <= m // 2, j, j - m).astype(np.float64))
    c = np.empty(torus, dtype=np.float64)
    half = torus[0] // 2 + 1
    slab = max(1, _CHUNK_POINTS // (torus[1] * torus[2]))
    dyz = np.stack(np.meshgrid(offsets[1], offsets[2], indexing="ij"), axis=-1)
    for start in range(0, half, slab):
        check(0.5 * start / torus[0])
        x = offsets[0][start:min(start + slab, half)]
        delta = np.empty((x.size, torus[1], torus[2], 3))
        delta[..., 0] = x[:, None, None]
        delta[..., 1:] = dyz[None]
        c[start:start + x.size] = kernel(delta)
    flip1 = (-np.arange(torus[1])) % torus[1]
    flip2 = (-np.arange(torus[2])) % torus[2]
    for j0 in range(half, torus[0]):
        if (j0 - half) % slab == 0:
            check(0.5 * j0 / torus[0])
        c[j0] = c[torus[0] - j0][np.ix_(flip1, flip2)]
    return c


def _half_spectrum_weights(m_last):
    """Multiplicity of each rfft frequency along the last axis in the full spectrum."""
    w = np.full(m_last // 2 + 1, 2.0)
    w[0] = 1.0
    if m_last % 2 == 0:
        w[-1] = 1.0
    return w


def _slabs(length, nodes_per_index):
    """``(start, stop)`` ranges of ``range(length)`` of about ``_FFT_SLAB_NODES`` nodes each."""
    step = max(1, _FFT_SLAB_NODES // max(1, nodes_per_index))
    return [(start, min(start + step, length)) for start in range(0, length, step)]


def _rows_forward(real_rows, torus, check):
    """``rfft`` along axis 2, then ``fft`` along axis 1, slab by slab along axis 0.

    ``real_rows(start, stop)`` gives the real torus array's rows
    ``[start, stop)``; ``check(fraction)`` is called before each slab. Returns
    the complex ``(m0, m1, m2 // 2 + 1)`` array, transformed along axes 1 and 2.
    """
    m0, m1, m2 = torus
    out = np.empty((m0, m1, m2 // 2 + 1), dtype=np.complex128)
    slabs = _slabs(m0, m1 * m2)
    for k, (start, stop) in enumerate(slabs):
        check(k / len(slabs))
        part = scipy.fft.rfft(real_rows(start, stop), axis=2, workers=-1)
        out[start:stop] = scipy.fft.fft(part, axis=1, workers=-1, overwrite_x=True)
    return out


def _spectrum(kernel, torus, spacing, check):
    """Eigenvalues of the torus covariance (half spectrum) and their clipped weight.

    ``lambda = rfftn(c)``, computed axis by axis (the DFT is separable, and
    this is how ``rfftn`` itself proceeds) in slabs, with ``check(fraction)``
    between slabs, so a stop never waits for a whole 3-D transform.
    """
    c = _wrapped_covariance(kernel, torus, spacing, check)
    rows = _slabs(torus[0], torus[1] * torus[2])
    columns = _slabs(torus[1], torus[0] * (torus[2] // 2 + 1))
    total = 2 * len(rows) + len(columns)
    spectrum = _rows_forward(lambda start, stop: c[start:stop], torus,
                             lambda f: check(0.5 + 0.5 * f * len(rows) / total))
    del c
    for k, (start, stop) in enumerate(columns):
        check(0.5 + 0.5 * (len(rows) + k) / total)
        spectrum[:, start:stop] = scipy.fft.fft(spectrum[:, start:stop], axis=0, workers=-1)
    lam = spectrum.real
    weights = _half_spectrum_weights(torus[2])
    summed, clipped, smallest, largest = 0.0, 0.0, np.inf, -np.inf
    for k, (start, stop) in enumerate(rows):
        check(0.5 + 0.5 * (len(rows) + len(columns) + k) / total)
        part = lam[start:stop]
        summed += float(np.sum(np.abs(part) * weights))
        clipped += float(np.sum(np.maximum(-part, 0.0) * weights))
        smallest, largest = min(smallest, float(part.min())), max(largest, float(part.max()))
    significant = smallest < -ROUNDOFF * largest
    return lam, (clipped / summed if summed > 0.0 else 0.0), significant


def _clipped_square_root(lam, check):
    """``sqrt(max(lam, 0))`` in place, slab by slab along axis 0."""
    for start, stop in _slabs(lam.shape[0], lam.shape[1] * lam.shape[2]):
        check(1.0)
        part = lam[start:stop]
        np.maximum(part, 0.0, out=part)
        np.sqrt(part, out=part)
    return lam


class RealizationSampler:
    """Grid, torus and spectrum of a GPIS, ready to draw realizations.

    The constructor validates everything and decides the grid and the torus
    (cheap, raises ``ValueError``); ``prepare()`` evaluates the mean on the
    grid and the torus spectrum (the costly part, done once);
    ``draw(rng)`` returns one :class:`RealizationGrid` per call.

    Arguments: ``resolution`` cells along the longest side of the band box
    (default ``DEFAULT_RESOLUTION``) or an explicit ``spacing``;
    ``tolerance`` the pointwise probability of a sign change outside the grid;
    ``bounds = (lo, hi)`` replaces the mean's band box (needed when the band
    is unbounded, e.g. a plane); ``max_bytes`` the memory limit of the grid,
    the torus and ``keep`` realizations held at once.
    """

    def __init__(self, field, resolution=None, spacing=None, tolerance=DEFAULT_TOLERANCE,
                 max_bytes=DEFAULT_MAX_BYTES, bounds=None, keep=1):
        self.mean, self.kernel = _field_parts(field)
        tolerance = validation.open_unit_interval("tolerance", tolerance)
        max_bytes = validation.positive_scalar("max_bytes", max_bytes)
        keep = validation.positive_int("keep", keep)
        self.band_width = float(norm.isf(tolerance)) * self.kernel.sigma
        self._band_box = bounds is None
        if bounds is None:
            box = self.mean.band_box(self.band_width)
            if box is None:
                raise validation.ArgumentError("bounds must be given: the mean's band is unbounded")
            lo, hi = _box("field", box)
        else:
            lo, hi = _box("bounds", bounds)
        h = _grid_spacing(hi - lo, self.kernel, resolution, spacing)
        cells = [math.ceil(c) + 2 for c in (hi - lo) / h - 1e-9]  # exact ints, however many
        self.shape = tuple(c + 1 for c in cells)
        self.spacing = np.full(3, h)
        self.origin = 0.5 * (lo + hi) - 0.5 * h * np.array(cells, dtype=np.float64)

        grid_bytes = (GRID_BYTES_PER_NODE + 8 * (keep - 1)) * math.prod(self.shape)
        try:
            minimal = tuple(scipy.fft.next_fast_len(2 * n - 1, real=True) for n in self.shape)
        except OverflowError:  # beyond any memory: the torus is at least 2n - 1 per axis
            minimal = tuple(2 * n - 1 for n in self.shape)
        needed = grid_bytes + _torus_bytes(minimal)
        if needed > max_bytes:
            by_lengthscale = h >= self.kernel.min_lengthscale / NODES_PER_LENGTHSCALE * (1.0 - 1e-12)
            box = "x".join(f"{side:.3g}" for side in hi - lo)
            advice = (f"the spacing is 1/{NODES_PER_LENGTHSCALE} of the lengthscale, so a lower "
                      "resolution does not help: lengthen the lengthscale, or shrink the band box "
                      f"({box}, where |mean| <= {self.band_width:.3g}) with a smaller sigma or a "
                      "steeper mean" if by_lengthscale and spacing is None else
                      "lower the resolution" if spacing is None else "give a larger spacing")
            raise validation.ArgumentError(
                f"a {self.shape[0]}x{self.shape[1]}x{self.shape[2]} grid (spacing {h:g}) "
                f"on its {minimal[0]}x{minimal[1]}x{minimal[2]} circulant torus needs "
                f"{needed / 2**30:.{'2f' if needed < 2**60 else '3g'}} GiB, more than the memory "
                f"limit of {max_bytes / 2**30:.2f} GiB; {advice}"
            )
        limit = int(np.cbrt((max_bytes - grid_bytes) / TORUS_BYTES_PER_NODE)) + 1
        correlation_range = _correlation_range(self.kernel, h, limit)
        self._ladder = _torus_ladder(self.shape, correlation_range, max_bytes - grid_bytes)
        self.estimated_bytes = grid_bytes + _torus_bytes(self._ladder[-1])
        self._prepared = False

    def prepare(self, should_stop=None, progress=None):
        """Evaluate the mean on the grid and factor the torus covariance (once).

        ``should_stop()`` (no argument) is asked between slabs of the mean, of
        the covariance and of its FFT (``_spectrum``), and between tori; True
        raises ``gpis_addon.workers.Stopped``.
        ``progress(fraction)`` is called at the same points with the fraction
        done, counted in nodes: the grid's for the mean, then the first
        torus's (its covariance slabs, then its FFT); each larger torus tried
        after it takes half of what is left. ``progress`` returning False
        stops like ``should_stop``.
        """
        if self._prepared:
            return
        check = _Checkpoints(should_stop, progress)
        grid_nodes = float(math.prod(self.shape))
        check.stage(0.0, grid_nodes / (grid_nodes + float(math.prod(int(n) for n in self._ladder[0]))))
        self._mean_grid = self._evaluate_mean(check)
        if self._band_box:
            self._check_band_reached()
        for step, torus in enumerate(self._ladder):
            if step == 0:
                check.stage(check.hi, 1.0)
            else:
                check.stage(check.last, 0.5 * (1.0 + check.last))
            check(0.0)
            lam, clipped_weight, significant = _spectrum(self.kernel, torus, self.spacing[0], check)
            if not significant:
                break
        self._sqrt_lam = _clipped_square_root(lam, check)
        self.torus_shape = torus
        self.clipped_weight = clipped_weight
        self._prepared = True

    def _check_band_reached(self):
        """ArgumentError when the mean stays outside the band ``|mu| <= band_width``
        on the whole grid of its band box (a conservative box, such as that of
        an ``AffineMean`` with a large offset, can miss the band): every
        realization then keeps the mean's sign at every node but with the
        pointwise probability ``tolerance`` (the band's own bound), so none has
        a surface, and the costly torus is not built."""
        low, high = float(self._mean_grid.min()), float(self._mean_grid.max())
        if low > self.band_width or high < -self.band_width:
            side, value = ("above", low) if low > self.band_width else ("below", high)
            raise validation.ArgumentError(
                f"the mean stays {side} the band |mean| <= {self.band_width:.3g} on the whole grid "
                f"(its value nearest zero: {value:.3g}), so no realization has a surface there; "
                "move the mean's zero level (its offset) back onto the mesh or raise sigma")

    def _evaluate_mean(self, check):
        nx, ny, nz = self.shape
        axes = [self.origin[a] + self.spacing[a] * np.arange(n) for a, n in enumerate(self.shape)]
        yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 2)
        out = np.empty(self.shape)
        slab = max(1, _CHUNK_POINTS // (ny * nz))
        for start in range(0, nx, slab):
            check(start / nx)
            x = axes[0][start:start + slab]
            points = np.empty((x.size, ny * nz, 3))
            points[..., 0] = x[:, None]
            points[..., 1:] = yz[None]
            values = np.asarray(self.mean.value(points.reshape(-1, 3)), dtype=np.float64)
            out[start:start + slab] = values.reshape(x.size, ny, nz)
        if not np.all(np.isfinite(out)):
            raise validation.ArgumentError("field: the mean is not finite on the grid")
        return out

    def draw(self, rng, should_stop=None, progress=None):
        """One realization; ``rng`` is a ``numpy.random.Generator``.

        ``g = irfftn(sqrt(lambda) rfftn(W))`` for white noise ``W`` on the
        torus, restricted to the grid, computed axis by axis in slabs of about
        ``_FFT_SLAB_NODES`` nodes: the noise is drawn and transformed along
        axes 2 and 1 slab by slab along axis 0; then, slab by slab along axis
        1, transformed along axis 0, scaled by ``sqrt(lambda)`` and transformed
        back along axis 0, keeping the ``nx`` rows of the grid; last, those
        rows are transformed back along axes 1 and 2, keeping the grid's
        ``ny`` columns and ``nz`` layers. The noise comes from ``rng`` in row
        order, as one ``standard_normal(torus_shape)`` would give it.
        ``should_stop`` and ``progress`` are asked before each slab as in
        ``prepare`` (``progress`` counts the slabs of this draw; an unprepared
        sampler is first prepared with ``should_stop`` alone); a stop raises
        ``Stopped`` and ``rng`` has then advanced.
        """
        self.prepare(should_stop)
        check = _Checkpoints(should_stop, progress)
        m0, m1, m2 = self.torus_shape
        nx, ny, nz = self.shape
        rows = _slabs(m0, m1 * m2)
        columns = _slabs(m1, m0 * (m2 // 2 + 1))
        back = _slabs(nx, m1 * m2)
        total = float(len(rows) + len(columns) + len(back))
        check.stage(0.0, len(rows) / total)
        spectrum = _rows_forward(lambda start, stop: rng.standard_normal((stop - start, m1, m2)),
                                 self.torus_shape, check)
        check.stage(0.0, 1.0)
        for k, (start, stop) in enumerate(columns):
            check((len(rows) + k) / total)
            part = scipy.fft.fft(spectrum[:, start:stop], axis=0, workers=-1)
            part *= self._sqrt_lam[:, start:stop]
            spectrum[:nx, start:stop] = scipy.fft.ifft(part, axis=0, workers=-1, overwrite_x=True)[:nx]
        values = np.empty(self.shape)
        for k, (start, stop) in enumerate(back):
            check((len(rows) + len(columns) + k) / total)
            part = scipy.fft.ifft(spectrum[start:stop], axis=1, workers=-1)[:, :ny]
            g = scipy.fft.irfft(part, n=m2, axis=2, workers=-1)
            values[start:stop] = g[:, :, :nz] + self._mean_grid[start:stop]
        del spectrum
        return RealizationGrid(
            values=values,
            origin=self.origin.copy(),
            spacing=self.spacing.copy(),
            band_width=self.band_width,
            torus_shape=self.torus_shape,
            clipped_weight=self.clipped_weight,
        )


def sample_realizations(field, count, resolution=None, seed=0, spacing=None,
                        tolerance=DEFAULT_TOLERANCE, max_bytes=DEFAULT_MAX_BYTES, bounds=None):
    """``count`` independent realizations on one grid, from one seed.

    Realization ``i`` is the ``i``-th draw of ``numpy.random.default_rng(seed)``,
    so the first one equals ``sample_realization_grid(field, seed=seed, ...)``.
    """
    count = validation.positive_int("count", count)
    seed = validation.positive_int("seed", seed, minimum=0)
    sampler = RealizationSampler(field, resolution=resolution, spacing=spacing, tolerance=tolerance,
                                 max_bytes=max_bytes, bounds=bounds, keep=count)
    rng = np.random.default_rng(seed)
    return [sampler.draw(rng) for _ in range(count)]


def sample_realization_grid(field, resolution=None, seed=0, spacing=None,
                            tolerance=DEFAULT_TOLERANCE, max_bytes=DEFAULT_MAX_BYTES, bounds=None):
    """One realization of ``field`` on the grid covering its band (see the module doc)."""
    return sample_realizations(field, 1, resolution=resolution, seed=seed, spacing=spacing,
                               tolerance=tolerance, max_bytes=max_bytes, bounds=bounds)[0]


def realization_mesh(grid):
    """Zero level set of a realization as a triangle mesh in world space.

    Marching cubes (Lewiner et al. 2003) from scikit-image, an optional
    dependency; the values are converted to float32 there. Returns
    ``(vertices (V, 3) float64, faces (F, 3) int)``, faces oriented with
    outward normals (towards ``f > 0``), no zero-area faces. The mesh is
    closed when the surface does not reach the grid's boundary; it is empty
    when ``f`` does not change sign on the grid.
    """
    try:
        from skimage import measure
    except ImportError:
        raise ImportError("realization_mesh needs scikit-image: pip install scikit-image") from None
    values = grid.values
    if not (values.min() < 0.0 < values.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    vertices, faces, _, _ = measure.marching_cubes(
        values, level=0.0, spacing=tuple(grid.spacing), gradient_direction="descent", allow_degenerate=False
    )
    return grid.origin + vertices.astype(np.float64), faces.astype(np.int64)


def _benchmark(n=128):
    """Time and peak memory of one ``n^3`` realization and its mesh (Matern 5/2)."""
    import resource
    import time
    import tracemalloc

    from ..field import GPIS
    from ..gp.kernels import Matern52, SquaredExponential
    from ..geometry.means import SphereSDF

    for kernel in (SquaredExponential(0.05, 0.1), Matern52(0.05, 0.1)):
        field = GPIS(SphereSDF((0.0, 0.0, 0.0), 1.0), kernel)
        tracemalloc.start()
        start = time.perf_counter()
        sampler = RealizationSampler(field, resolution=n - 3)
        grid = sampler.draw(np.random.default_rng(0))
        sampled = time.perf_counter()
        try:
            vertices, faces = realization_mesh(grid)
            mesh = f"{len(vertices)} vertices, {len(faces)} faces in {time.perf_counter() - sampled:.2f} s"
        except ImportError as error:
            mesh = f"mesh skipped ({error})"
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        print(
            f"{kernel.name}: grid {grid.values.shape}, torus {grid.torus_shape}, "
            f"clipped weight {grid.clipped_weight:.1e}; realization {sampled - start:.2f} s; {mesh}; "
            f"peak traced {peak / 2**30:.2f} GiB, peak RSS {rss / 2**30:.2f} GiB "
            f"(estimate {sampler.estimated_bytes / 2**30:.2f} GiB)"
        )


if __name__ == "__main__":
    _benchmark()
