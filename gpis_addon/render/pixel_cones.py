"""Where the camera rays of each pixel may start: one mean pre-march per pixel.

The adaptive march first advances each ray along the mean alone
(``gpis_addon.marching.adaptive.pre_march``): a step ``(|mu| - Q_eta sigma) /
Lambda_mu`` keeps ``|mu| > Q_eta sigma`` on its way, so ``f`` keeps the
mean's sign there (eq. (1)-(2)). Every camera sample of a pixel repeats that
walk on nearly the same ray. Here it is done once per pixel, for all of its
rays at once.

**The pixel's rays.** A camera ray through the pixel square has origin
``o`` and direction ``d``; the ray through the centre has ``o_c``, ``d_c``.
Both maps are such that ``|o - o_c| <= r_o`` and ``|d - d_c| <= r_d``, the
largest values at the square's four corners (the origins are affine in the
pixel position; for directions, the points of the view plane within a given
angle of ``d_c`` form a convex conic section, so the square lies within the
largest angle of its corners). So at the same ``t`` every ray of the pixel
is within ``r_o + t r_d`` of the centre ray's point ``c(t) = o_c + t d_c``.

**The step.** For ``s`` in ``[t, t + D]`` and any ray of the pixel,
``|o + s d - c(t)| <= (s - t) + r_o + t r_d``, so with ``Lambda_mu`` the
mean's Lipschitz constant

    D = (|mu(c(t))| - band) / Lambda_mu - r_o - t r_d

keeps ``|mu| >= band`` along every ray of the pixel over the step, as a ray's
own pre-march step does on its own ray. ``band`` is ``Q_eta sigma`` at the
kernel's largest direction scale (``Q_eta`` grows with it), so it is at least
each ray's own band.

The pixel's walk starts at ``first_t(camera)``, a lower bound of every
camera ray's ``t_min`` (``clip_start`` times the smallest singular value of
the camera's rotation, at most 1: a sheared camera matrix starts some rays
before ``clip_start``), or where the centre ray enters the band's box
(``Mean.band_box``, outside which ``|mu| > band``) grown by the pixel's
reach, and stops where a step falls below the floor or the grown box ends.
Pixels whose grown box lies behind the camera or beyond the clip range are
left to their rays' own box clipping (their start is ``-inf``). A ray then
starts at the beginning of the pixel's last step, not at its end: its own
pre-march takes that step again, so it knows where its last step began and
the mean there (``crossed_before_start``), as it would have from the
camera.
"""

import numpy as np

from ..geometry.culling import ray_box_interval
from ..gp import bounds
from ..vectors import norms

# Relative margin on the pixel's reach and band, for their rounding.
MARGIN = 1e-9


def pixel_reach(camera, pixels):
    """``(o_c, d_c, r_o, r_d, t_end)`` of ``pixels`` (indices into the C-order
    H x W image): the centre rays, the reaches of the module docstring, and
    the largest ``t_max`` of the pixel's rays (at a corner: ``t_max`` is a
    norm of an affine map of the pixel position)."""
    rows, cols = np.divmod(np.asarray(pixels, dtype=np.int64), camera.width)
    cols, rows = cols.astype(np.float64), rows.astype(np.float64)
    o_c, d_c, _, t_end = camera.rays(cols + 0.5, rows + 0.5)
    r_o, r_d = np.zeros(cols.size), np.zeros(cols.size)
    for dx in (0.0, 1.0):
        for dy in (0.0, 1.0):
            o, d, _, t_max = camera.rays(cols + dx, rows + dy)
            np.maximum(r_o, norms(o - o_c), out=r_o)
            np.maximum(r_d, norms(d - d_c), out=r_d)
            np.maximum(t_end, t_max, out=t_end)
    scale = 1.0 + MARGIN
    return o_c, d_c, r_o * scale, r_d * scale, t_end


def first_t(camera):
    """A lower bound of every camera ray's ``t_min``: ``t_min = clip_start |M d|``
    with ``d = (x, y, -1)`` (perspective) or ``(0, 0, -1)`` (orthographic), so
    ``|M d| >= sigma_min(M) |d| >= sigma_min(M)``."""
    smallest = float(np.linalg.svd(camera.matrix_world[:3, :3], compute_uv=False).min())
    return float(camera.clip_start) * min(1.0, smallest) * (1.0 - MARGIN)


def _largest_direction_scale(kernel):
    """``max d^T A d`` over unit directions: the largest eigenvalue of ``A``."""
    return float(np.linalg.eigvalsh(kernel.precision).max())


def pixel_band(field, eta):
    """``Q_eta sigma`` at the kernel's largest direction scale
    (``_largest_direction_scale``), with ``MARGIN``: at least every ray's own band."""
    kernel = field.kernel
    a = _largest_direction_scale(kernel)
    alpha = bounds.C1 * np.sqrt(kernel.derivative_bound_of(a)) / float(field.mean.lipschitz)
    return float(bounds.q_eta(eta, alpha)) * kernel.sigma * (1.0 + MARGIN)


def pixel_starts(camera, field, eta, floor_fraction, pixels, max_iterations=512):
    """Per pixel of ``pixels`` (indices into the C-order H x W image) the ``t``
    from which each of its camera rays may start its adaptive march against
    ``field`` (module docstring): the start of the pixel's last pre-march
    step, where the walk began if it took none, or ``-inf`` (every ray keeps
    its own ``t_min``) for a pixel that is not walked."""
    kernel, mean = field.kernel, field.mean
    lip = float(mean.lipschitz)
    a = _largest_direction_scale(kernel)
    band = pixel_band(field, eta)
    floor = floor_fraction * min(1.0 / np.sqrt(a), band / lip)
    o_c, d_c, r_o, r_d, t_end = pixel_reach(camera, pixels)
    n = o_c.shape[0]
    start = np.full(n, -np.inf)
    box = mean.band_box(band) if np.isfinite(band) else None
    if box is None:
        return start
    t0 = first_t(camera)
    enter, leave = _box_interval(box, o_c, d_c, r_o, r_d)
    index = np.flatnonzero((enter < np.minimum(leave, t_end)) & (leave > t0))
    t = np.maximum(t0, enter[index])
    start[index] = t
    t_end = np.minimum(t_end, leave)
    for _ in range(max_iterations):
        if not index.size:
            break
        mu = mean.value(o_c[index] + t[:, None] * d_c[index])
        step = (np.abs(mu) - band) / lip - r_o[index] - t * r_d[index]
        moving = step >= floor
        start[index[moving]] = t[moving]
        t = t + step
        going = moving & (t < t_end[index])
        index, t = index[going], t[going]
    return start


def _box_interval(box, o_c, d_c, r_o, r_d):
    """Where the centre rays meet the band's box grown per pixel by its reach:
    a point of the box lies within ``T`` (the farthest corner plus ``r_o``) of
    every origin of the pixel, so within ``rho = r_o + T r_d`` of the centre
    ray's point at the same ``t``; outside the grown box no ray of the pixel
    is in the box, where ``|mu| > band``."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in box)
    corners = np.array([[(lo, hi)[(k >> i) & 1][i] for i in range(3)] for k in range(8)])
    far = np.max(norms(corners[None, :, :] - o_c[:, None, :]), axis=1) + r_o
    rho = ((r_o + far * r_d) * (1.0 + MARGIN))[:, None]
    return ray_box_interval(o_c, d_c, lo - rho, hi + rho)
