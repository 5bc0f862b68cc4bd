"""How many GP samples a render will draw, and about how long it will take.

A render marches ``W x H x samples`` primary rays through every object. A
ray draws GP samples only on the part of it that lies in the object's band
``|mu| <= Q_eta sigma`` (``gpis_addon.geometry.culling``), and there the
adaptive step of the seed's eq. (1) is

    D(t) = max(floor, D_long, D_local),
    D_long  = (|mu(t)| - Q_eta sigma) / Lambda_mu,
    D_local = |f(t)| / (Lambda_mu + C_eta sqrt(M)),   sqrt(M) = sigma sqrt(c) / l_d,

with ``l_d`` the kernel's lengthscale along the ray, ``c`` its curvature and
``floor = floor_fraction * min(l_d, Q_eta sigma / Lambda_mu)``. The estimate
replaces ``|f(t)|`` by its typical size ``max(|mu(t)|, sigma)`` and counts
``int dt / D(t)`` along the ray, from where it enters the band box up to the
first point where ``mu <= 0`` (the ray has hit there, or soon after, with high
probability), plus the bisection of the bracket down to the refinement
tolerance ``refine_fraction * l_d`` (``log2`` of the ratio). Where ``mu``
falls at the rate ``Lambda_mu`` the integral is about
``(1 + C_eta sqrt(M) / Lambda_mu) (1 + ln Q_eta)``: it grows like
``sigma / l_d``, which is what makes a tiny lengthscale or a large sigma
expensive. The uniform method draws ``n_steps`` samples per segment of
every ray that reaches the band box, each costing at least
``UNIFORM_SECONDS_PER_SAMPLE_PER_N2 n_steps^2`` (its segment's Cholesky
factor).

The integral is evaluated on a subset of the camera's rays (pixel centres
of a grid of at most ``probe^2`` pixels) with the mean sampled at 256 points
along each ray, so the estimate costs milliseconds to a second, never a
march. Seconds are samples times ``SECONDS_PER_SAMPLE`` divided by the
worker processes: the CPU time per sample measured on the renderer's
benchmark machine ranged from 2 us (a smooth sphere, few conditioning points)
to 18 us (a short lengthscale, a full conditioning set); the constant takes
the upper end. Secondary rays of a shaded render are not counted.
"""

from dataclasses import dataclass

import numpy as np

from .. import validation
from ..geometry.culling import band_limits
from ..gp import bounds
from .camera import Camera

# CPU seconds per GP sample (upper end of the measured range, module docstring).
SECONDS_PER_SAMPLE = 2e-5
# The uniform method's seconds per sample grow as n_steps^2 (a Cholesky factor
# of n_steps^3 / 3 flops per segment): this times n_steps^2, where it exceeds
# SECONDS_PER_SAMPLE (from n_steps = 580 on). Measured, one process: 54 us per
# sample at n_steps = 1024 and 205 us at 2048 (4.9e-11 to 5.2e-11 n^2).
UNIFORM_SECONDS_PER_SAMPLE_PER_N2 = 6e-11
# Renders estimated above this many seconds are refused by check_render_cost.
DEFAULT_MAX_SECONDS = 3600.0
_POINTS_PER_RAY = 256


@dataclass(frozen=True)
class RenderCost:
    """Estimated GP samples and seconds of a render (``estimate_render_cost``).

    ``samples_per_ray`` and ``band_fraction`` are per object (the mean over the
    probed rays that reach its band box, and the fraction of rays that do);
    ``limiting`` names the setting that makes the steps short: ``"lengthscale"``
    when the local step is set by the kernel's lengthscale rather than by
    sigma, ``"sigma"`` when a wide band (large sigma) makes the rays long,
    ``"n_steps"`` when the uniform method's points per segment make each
    sample expensive.
    """

    gp_samples: float
    seconds: float
    samples_per_ray: tuple
    band_fraction: tuple
    limiting: str

    def describe(self):
        return f"about {self.gp_samples:.3g} GP samples, ~{_duration(self.seconds)} on this machine"


def _duration(seconds):
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.3g} days"


def _probe_pixels(camera, probe):
    nx, ny = min(camera.width, probe), min(camera.height, probe)
    px = (np.arange(nx) + 0.5) * camera.width / nx
    py = (np.arange(ny) + 0.5) * camera.height / ny
    return np.meshgrid(px, py, indexing="xy")


def _adaptive_samples(field, origins, directions, t0, t1, eta, floor_fraction, refine_fraction):
    """Expected samples of each ray on ``[t0, t1]`` (the part in the band box)."""
    kernel, mean = field.kernel, field.mean
    sigma = kernel.sigma
    lip = float(mean.lipschitz)
    length = 1.0 / np.sqrt(kernel.direction_scale(directions))
    sqrt_m = np.sqrt(kernel.derivative_bound(directions))
    q = bounds.q_eta(eta, bounds.C1 * sqrt_m / lip)
    band = q * sigma
    ceta = bounds.c_eta(eta)
    floor = floor_fraction * np.minimum(length, band / lip)
    u = (np.arange(_POINTS_PER_RAY) + 0.5) / _POINTS_PER_RAY
    t = t0[:, None] + (t1 - t0)[:, None] * u[None, :]
    dt = ((t1 - t0) / _POINTS_PER_RAY)[:, None]
    points = origins[:, None, :] + t[..., None] * directions[:, None, :]
    mu = np.asarray(mean.value(points.reshape(-1, 3)), dtype=np.float64).reshape(t.shape)
    size = np.maximum(np.abs(mu), sigma)
    d_local = size / (lip + ceta * sqrt_m)[:, None]
    d_long = (np.abs(mu) - band[:, None]) / lip
    step = np.maximum(np.maximum(d_local, d_long), floor[:, None])
    before_hit = np.cumsum(mu <= 0.0, axis=1) == 0
    hit = ~before_hit[:, -1]
    samples = np.where(before_hit, dt / step, 0.0).sum(axis=1)
    samples += np.where(hit, np.log2(np.maximum(2.0, floor / (refine_fraction * length))) + 2.0, 0.0)
    return samples + 1.0


def estimate_render_cost(fields, camera, samples, method="adaptive", eta=1e-3, n_steps=32,
                         segment_length=None, floor_fraction=0.1, refine_fraction=1e-3,
                         workers=1, probe=48, seconds_per_sample=SECONDS_PER_SAMPLE):
    """Estimate the GP samples and seconds of ``render_passes(fields, camera,
    samples, method, eta, n_steps, ...)`` (module docstring); a ``RenderCost``."""
    if not isinstance(camera, Camera):
        raise validation.ArgumentError(f"camera must be a gpis_addon Camera, got {type(camera).__name__}")
    samples = validation.positive_int("samples", samples)
    workers = validation.positive_int("workers", workers)
    probe = validation.positive_int("probe", probe)
    eta = validation.open_unit_interval("eta", eta)
    seconds_per_sample = validation.positive_scalar("seconds_per_sample", seconds_per_sample)
    if method not in ("adaptive", "uniform"):
        raise validation.ArgumentError(f"method must be 'adaptive' or 'uniform', got {method!r}")
    px, py = _probe_pixels(camera, probe)
    origins, directions, t_min, t_max = camera.rays(px, py)
    n_rays = camera.width * camera.height * samples
    per_ray, fractions, total = [], [], 0.0
    wide = False
    for field in fields:
        kernel, mean = field.kernel, field.mean
        lip = float(mean.lipschitz)
        sqrt_m = np.sqrt(kernel.derivative_bound(directions))
        band = bounds.q_eta(eta, bounds.C1 * sqrt_m / lip) * kernel.sigma
        t0, t1 = t_min.copy(), t_max.copy()
        limits = band_limits(mean, origins, directions, band)
        if limits is not None:
            t0, t1 = np.maximum(t0, limits[0]), np.minimum(t1, limits[1])
        box = mean.band_box(float(np.max(band)))
        if box is not None:
            # The band's own width makes up most of the box: sigma is large.
            wide |= bool(np.all(np.asarray(box[1]) - np.asarray(box[0])
                                < 4 * float(np.max(band)) / lip))
        live = np.flatnonzero(t0 < t1)
        fraction = live.size / t0.size
        if live.size == 0:
            per_ray.append(0.0)
            fractions.append(0.0)
            continue
        if method == "uniform":
            span = t1[live] - t0[live]
            segments = 1.0 if segment_length is None else np.ceil(span / segment_length)
            counts = n_steps * np.asarray(segments, dtype=np.float64) * np.ones(live.size)
        else:
            counts = _adaptive_samples(field, origins[live], directions[live], t0[live],
                                       t1[live], eta, floor_fraction, refine_fraction)
        per_ray.append(float(counts.mean()))
        fractions.append(fraction)
        total += fraction * float(counts.mean()) * n_rays
    limiting = "sigma" if wide else "lengthscale"
    if method == "uniform" and UNIFORM_SECONDS_PER_SAMPLE_PER_N2 * n_steps ** 2 > seconds_per_sample:
        seconds_per_sample = UNIFORM_SECONDS_PER_SAMPLE_PER_N2 * n_steps ** 2
        limiting = "n_steps"
    return RenderCost(gp_samples=total, seconds=total * seconds_per_sample / workers,
                      samples_per_ray=tuple(per_ray), band_fraction=tuple(fractions),
                      limiting=limiting)


def check_render_cost(fields, camera, samples, max_seconds=DEFAULT_MAX_SECONDS, **kwargs):
    """``estimate_render_cost`` (same arguments), raising ``ValueError`` naming the
    setting to change when the estimate exceeds ``max_seconds``; the estimate."""
    max_seconds = validation.positive_scalar("max_seconds", max_seconds)
    cost = estimate_render_cost(fields, camera, samples, **kwargs)
    if cost.seconds > max_seconds:
        if cost.limiting == "n_steps":
            advice = ("lower N, the uniform method's points per segment (a sample's cost grows "
                      "as N^2)")
        elif cost.limiting == "lengthscale":
            advice = "raise the lengthscale (the steps are a fraction of it) or lower sigma"
        else:
            advice = "lower sigma (the band where the surface can be is wide) or raise the lengthscale"
        raise validation.ArgumentError(f"{cost.limiting}: the render needs {cost.describe()}, more than the "
                         f"limit of {_duration(max_seconds)}; {advice}, or render fewer samples "
                         "or pixels")
    return cost
