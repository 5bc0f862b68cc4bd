"""What the realizations do to the shading: self-shadowing and the mirror highlight.

1. A shadow ray leaving a surface-like GPIS starts where ``f = 0``. Marched
   on an independent realization (memory ``none``) it finds itself inside
   the surface half of the time and is blocked; conditioned on the value
   and slope of the realization it leaves (``renewal+``, the default) it is
   not. The test prints both blocked fractions.
2. A mirror GPIS plane under a sun of angular radius ``theta`` shows a
   highlight whose width is set by the spread of the sampled normals. For
   an isotropic kernel the gradient of ``g`` across the ray is independent
   of the values drawn on the ray, so the normal at a hit has a known law:
   across the ray ``N(0, s^2)`` per component (``s = sigma / l``), along
   the ray the slope of the crossing, whose density is ``|a|`` times its
   Gaussian (Rice). The reference image is the probability that the
   mirror direction about such normals falls inside the sun, computed by
   direct Monte Carlo over normals (no marching). The width of a highlight
   is its RMS angular radius ``sqrt(sum I alpha^2 / sum I)`` over the
   pixels, ``alpha`` the angle between the sun and the mirror direction of
   the pixel's centre ray about the mean plane; rendered and reference
   widths agree within 4 standard errors (delta method on the per-pixel
   errors of both images), and the width grows with ``sigma / l``.
"""

import math

import numpy as np

from gpis_addon.render.camera import Camera
from gpis_addon.field import GPIS
from gpis_addon.render.integrator import Shading
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.render.lights import SunLight
from gpis_addon.render.materials import Material
from gpis_addon.geometry.means import PlaneSDF
from gpis_addon.marching.memory import MEMORY_MODELS
from gpis_addon.render.passes import render_passes
from gpis_addon.render.sampling import orthonormal_basis, reflect


def plane(sigma, lengthscale):
    return GPIS(PlaneSDF([0, 0, 1], 0.0), SquaredExponential(sigma, lengthscale))


def test_memory_models_decide_self_shadowing():
    camera = Camera(matrix_world=np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2.0], [0, 0, 0, 1]]),
                    type="ORTHO", ortho_scale=8.0, resolution_x=32, resolution_y=32)
    sun = SunLight([0.5, 0.2, 0.8], 1.0)
    blocked = {}
    for model in MEMORY_MODELS:
        shading = Shading(materials=[Material()], lights=[sun], max_bounces=0, memory_model=model,
                          ray_length=4.0)
        st = render_passes([plane(0.03, 0.5)], camera, samples=4, passes=("Combined",),
                           shading=shading, seed=1).stats
        assert st["shadow_rays"] + st["shadow_rays_skipped"] == st["hits"] == 4096
        blocked[model] = st["shadow_rays_blocked"] / st["shadow_rays"]
    print("blocked shadow-ray fraction by memory model:", blocked)
    se = math.sqrt(0.25 / 4096)
    assert abs(blocked["none"] - 0.5) < 5 * se + 0.05, blocked
    assert blocked["renewal+"] < 0.01 and blocked["global"] < 0.01, blocked
    assert blocked["renewal"] < blocked["none"], blocked


SUN_RADIUS = math.radians(3.0)
SIZE = 40


def highlight_camera():
    m = np.eye(4)
    m[2, 3] = 2.0
    return Camera(matrix_world=m, resolution_x=SIZE, resolution_y=SIZE, lens=18.0, sensor_width=36.0)


def mirror_angle(camera, px, py):
    """Angle between the sun (zenith) and the mirror direction about z of rays through (px, py)."""
    _, d, _, _ = camera.rays(px, py)
    return np.arccos(np.clip(-d[:, 2], -1.0, 1.0))


def reference_highlight(camera, s, draws=2000, seed=0):
    """Mean and standard error per pixel of P(mirror direction inside the sun) x radiance."""
    rng = np.random.default_rng(seed)
    cols, rows = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
    mean = np.zeros(SIZE * SIZE)
    var = np.zeros(SIZE * SIZE)
    sun = SunLight([0, 0, 1], 1.0, angle=2 * SUN_RADIUS)
    for p, (i, j) in enumerate(zip(cols.ravel(), rows.ravel())):
        u = rng.random((draws, 2))
        _, d, _, _ = camera.rays(i + u[:, 0], j + u[:, 1])
        t, b = orthonormal_basis(d)
        g_across = s * rng.standard_normal((draws, 2))
        # Along the ray: slope a of the crossing, density ~ |a| N(a; d.z, s^2).
        a = d[:, 2] + s * rng.standard_normal(draws)
        weight = np.abs(a)
        grad = (a[:, None] * d + (t[:, 2] + g_across[:, 0])[:, None] * t
                + (b[:, 2] + g_across[:, 1])[:, None] * b)
        n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
        n = np.where((np.einsum("ij,ij->i", n, d) > 0)[:, None], -n, n)
        seen = reflect(d, n) @ sun.direction >= math.cos(SUN_RADIUS)
        x = seen * sun.radiance[0]
        w = weight / weight.sum()
        mean[p] = np.sum(w * x)
        var[p] = np.sum(w * w * (x - mean[p]) ** 2)
    return mean, np.sqrt(var)


def width_and_error(image, error, alpha):
    """RMS radius sqrt(A / B), A = sum I alpha^2, B = sum I, and its standard error."""
    a2 = alpha * alpha
    A, B = np.sum(image * a2), np.sum(image)
    var_ratio = np.sum((error * (a2 - A / B) / B) ** 2)   # delta method for A / B
    width = math.sqrt(A / B)
    return width, math.sqrt(var_ratio) / (2 * width)


def test_mirror_highlight_widens_as_the_normals_spread():
    camera = highlight_camera()
    cols, rows = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)
    alpha = mirror_angle(camera, cols.ravel(), rows.ravel())
    lengthscale = 0.5
    widths = {}
    for s in (0.01, 0.05):
        shading = Shading(materials=[Material((1, 1, 1), mirror=1.0)],
                          lights=[SunLight([0, 0, 1], 1.0, angle=2 * SUN_RADIUS)], max_bounces=0,
                          ray_length=3.0)
        res = render_passes([plane(s * lengthscale, lengthscale)], camera, samples=32,
                            passes=("Combined", "CombinedError"), shading=shading, seed=1)
        image = res.passes["Combined"][..., 0].astype(np.float64).ravel()
        error = res.passes["CombinedError"][..., 0].astype(np.float64).ravel()
        assert res.stats["shadow_rays"] == 0 and res.stats["mirror_vertices"] == res.stats["hits"]
        width, se = width_and_error(image, error, alpha)
        ref_width, ref_se = width_and_error(*reference_highlight(camera, s), alpha)
        print(f"s = sigma / l = {s}: highlight RMS radius {width:.4f} +- {se:.4f} rad, "
              f"reference {ref_width:.4f} +- {ref_se:.4f}")
        assert abs(width - ref_width) <= 4 * math.hypot(se, ref_se), (s, width, ref_width, se, ref_se)
        widths[s] = (width, se)
    (w0, e0), (w1, e1) = widths[0.01], widths[0.05]
    assert w1 - w0 > 4 * math.hypot(e0, e1) and w1 > 2 * w0, widths
