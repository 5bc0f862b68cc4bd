"""Pixel starts: one mean pre-march per pixel for all of its camera rays.

Safety is checked ray by ray: along every ray of a pixel (its corners and
jittered positions), from its own ``t_min`` to the pixel's start, ``|mu|``
stays at least the ray's own band ``Q_eta sigma`` on a dense grid of ``t``.
A negative control (the pixel's reach set to zero) must break it. The law of
a march that starts there is checked against the dense exact reference.
"""

import numpy as np
import pytest

from gpis_addon import GPIS, SphereSDF, SquaredExponential, march
from gpis_addon.gp.reference import dense_first_hits
from gpis_addon.marching.adaptive import step_constants
from gpis_addon.render import pixel_cones
from gpis_addon.render.camera import Camera
from tests.test_march_law import N_RAYS, N_REF, ks_pvalue

ALPHA = 1e-3
ETA = 1e-3


def _camera(kind, width=24, height=16):
    # Looking down -z from z = 4 at spheres near the origin.
    m = np.eye(4)
    m[:3, 3] = (0.1, -0.05, 4.0)
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, type=kind, lens=50.0, ortho_scale=3.0,
                  shift_x=0.05, clip_start=0.1, clip_end=20.0)


FIELDS = {
    "sphere": GPIS(SphereSDF([0.0, 0.0, 0.0], 0.8), SquaredExponential(0.05, 0.2)),
    # The shortest lengthscale along the view: the rays have the kernel's
    # largest direction scale, so a band taken at a smaller one is too thin.
    "anisotropic": GPIS(SphereSDF([0.3, 0.1, 0.0], 0.6), SquaredExponential(0.1, [0.5, 0.3, 0.1])),
}


def _violations(camera, field, starts, rng, per_pixel=6, grid=400):
    """Rays of each pixel whose skipped part ``[t_min, start]`` comes within their band."""
    H, W = camera.height, camera.width
    cols = np.tile(np.arange(W), H).astype(float)
    rows = np.repeat(np.arange(H), W).astype(float)
    offsets = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)]
    offsets += [tuple(rng.uniform(0.0, 1.0, 2)) for _ in range(per_pixel)]
    bad = 0
    for dx, dy in offsets:
        o, d, t_min, _ = camera.rays(cols + dx, rows + dy)
        band = step_constants(field, d, ETA, 0.1, 1e-3)[6]
        frac = np.linspace(0.0, 1.0, grid)
        t = t_min[:, None] + frac[None, :] * np.maximum(starts - t_min, 0.0)[:, None]
        mu = field.mean.value((o[:, None, :] + t[..., None] * d[:, None, :]).reshape(-1, 3)).reshape(t.shape)
        bad += int(np.count_nonzero(np.any(np.abs(mu) < band[:, None], axis=1)))
    return bad


@pytest.mark.parametrize("kind", ["PERSP", "ORTHO"])
@pytest.mark.parametrize("name", sorted(FIELDS))
def test_no_ray_of_a_pixel_skips_its_band(kind, name):
    camera, field = _camera(kind), FIELDS[name]
    pixels = np.arange(camera.width * camera.height)
    starts = pixel_cones.pixel_starts(camera, field, ETA, 0.1, pixels)
    rng = np.random.default_rng(2)
    assert _violations(camera, field, starts, rng) == 0
    # The walk did real work: pixels that see the sphere start far from the camera.
    o, d, _, _ = camera.rays(pixels % camera.width + 0.5, pixels // camera.width + 0.5)
    centre = field.mean.center
    rel = o - centre
    b = np.einsum("ij,ij->i", rel, d)
    seen = b * b - (np.einsum("ij,ij->i", rel, rel) - field.mean.radius ** 2) > 0
    assert seen.sum() > 20
    near = -b - np.sqrt(np.maximum(b * b - (np.einsum("ij,ij->i", rel, rel) - field.mean.radius ** 2), 0.0))
    assert np.median(starts[seen] / near[seen]) > 0.7


@pytest.mark.parametrize("name", sorted(FIELDS))
def test_the_pixel_band_is_at_least_every_rays_band(name):
    field = FIELDS[name]
    rng = np.random.default_rng(6)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    # The kernel's own axes, the shortest lengthscale's among them.
    d = np.concatenate([d, np.eye(3), -np.eye(3)])
    band = step_constants(field, d, ETA, 0.1, 1e-3)[6]
    assert np.all(band <= pixel_cones.pixel_band(field, ETA))
    assert band.max() > pixel_cones.pixel_band(field, ETA) * (1.0 - 1e-6)


def test_rays_that_start_before_clip_start_keep_their_start():
    """A sheared camera matrix (columns normalised, not orthogonal) starts some rays
    before ``clip_start``; a small sphere there must not be skipped."""
    axis = np.array([0.7, 0.0, 1.0]) / np.linalg.norm([0.7, 0.0, 1.0])
    m = np.eye(4)
    m[:3, 2] = axis
    camera = Camera(matrix_world=m, resolution_x=32, resolution_y=32, lens=20.0, clip_start=1.0, clip_end=50.0)
    pixels = np.arange(camera.width * camera.height)
    o, d, t_min, _ = camera.rays(pixels % camera.width + 0.5, pixels // camera.width + 0.5)
    k = int(np.argmin(t_min))
    assert t_min[k] < 0.9 < camera.clip_start
    field = GPIS(SphereSDF(o[k] + 0.9 * d[k], 0.04), SquaredExponential(0.002, 0.05))
    starts = pixel_cones.pixel_starts(camera, field, ETA, 0.1, pixels)
    assert starts[k] <= t_min[k]
    assert _violations(camera, field, starts, np.random.default_rng(3)) == 0


def test_without_the_pixel_reach_rays_skip_their_band(monkeypatch):
    """Negative control: walking the centre ray alone is not safe for the pixel's other rays."""
    camera, field = _camera("PERSP"), FIELDS["sphere"]
    reach = pixel_cones.pixel_reach

    def centre_only(camera, pixels):
        o_c, d_c, r_o, r_d, t_end = reach(camera, pixels)
        return o_c, d_c, 0.0 * r_o, 0.0 * r_d, t_end

    monkeypatch.setattr(pixel_cones, "pixel_reach", centre_only)
    starts = pixel_cones.pixel_starts(camera, field, ETA, 0.1, np.arange(camera.width * camera.height))
    assert _violations(camera, field, starts, np.random.default_rng(2)) > 0


def test_starts_of_any_subset_of_pixels_are_those_of_the_whole_image():
    camera, field = _camera("PERSP"), FIELDS["anisotropic"]
    pixels = np.arange(camera.width * camera.height)
    whole = pixel_cones.pixel_starts(camera, field, ETA, 0.1, pixels)
    part = np.array([0, 7, 100, 101, 383])
    np.testing.assert_array_equal(pixel_cones.pixel_starts(camera, field, ETA, 0.1, part), whole[part])


def test_a_march_from_the_pixel_start_has_the_exact_first_hit_law():
    """The centre ray of a pixel at the sphere's edge, started at the pixel's start
    against the dense reference from the camera's clip_start."""
    camera = _camera("PERSP", width=48, height=32)
    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 0.8), SquaredExponential(0.1, 0.15))
    pixels = np.arange(camera.width * camera.height)
    starts = pixel_cones.pixel_starts(camera, field, ETA, 0.1, pixels)
    o, d, t_min, t_max = camera.rays(pixels % camera.width + 0.5, pixels // camera.width + 0.5)
    rel = o - field.mean.center
    b = np.einsum("ij,ij->i", rel, d)
    miss = np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - b * b, 0.0))
    # A grazing pixel: its centre ray passes 0.75 from the centre, inside the band.
    k = int(np.argmin(np.abs(miss - 0.75)))
    assert starts[k] > t_min[k] + 1.0
    ray_o, ray_d = np.repeat(o[k:k + 1], N_RAYS, axis=0), np.repeat(d[k:k + 1], N_RAYS, axis=0)
    res = march(field, ray_o, ray_d, t_min=starts[k], t_max=8.0, seed=5, method="adaptive", eta=ETA)
    mean_along = lambda t: field.mean.value(o[k] + np.asarray(t)[:, None] * d[k])
    a = field.kernel.direction_scale(d[k])
    ref = dense_first_hits(field.kernel, mean_along, t_min[k], 8.0, 0.01, N_REF, seed=9, a=a)
    assert ks_pvalue(res.t, ref) > ALPHA


def test_renders_with_and_without_pixel_starts_have_the_same_coverage(monkeypatch):
    """Alpha summed over a fuzzy sphere's image: ``n`` camera rays, each a hit or
    not, so the two totals differ by less than ``5 sqrt(2 n / 4)`` rays."""
    from gpis_addon.render import passes
    camera = _camera("PERSP", width=40, height=28)
    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 0.8), SquaredExponential(0.15, 0.1))
    samples = 16
    n = samples * camera.width * camera.height
    walked = passes.render_passes([field], camera, samples=samples, passes=("Alpha",), seed=4)
    monkeypatch.setattr(passes, "PIXEL_STARTS_FROM", samples)
    alone = passes.render_passes([field], camera, samples=samples, passes=("Alpha",), seed=4)
    hits = [samples * r.passes["Alpha"][..., 0].sum() for r in (walked, alone)]
    assert 0.05 * n < hits[1] < 0.95 * n
    assert abs(hits[0] - hits[1]) < 5.0 * np.sqrt(2 * n / 4)
    # The walk was used: the realizations differ.
    assert not np.array_equal(walked.passes["Alpha"], alone.passes["Alpha"])


def test_only_samples_from_pixel_starts_from_on_start_at_the_walk(monkeypatch):
    """A sample's rays do not depend on how many samples are asked for, and each
    pixel is walked once, only when a sample from ``PIXEL_STARTS_FROM`` on is asked for."""
    from gpis_addon.render import passes
    camera = _camera("PERSP", width=20, height=14)
    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 0.8), SquaredExponential(0.15, 0.1))
    first = passes.PIXEL_STARTS_FROM
    short = passes.render_passes([field], camera, samples=first + 1, passes=("Alpha", "Depth"), seed=4)
    seen = {}
    passes.render_passes([field], camera, samples=first + 2, passes=("Alpha", "Depth"), seed=4,
                         on_sample=lambda k, counts, get: seen.setdefault(k, get()))
    for name in ("Alpha", "Depth"):
        np.testing.assert_array_equal(seen[first + 1][name], short.passes[name])
    walked = []
    walk = passes.pixel_starts
    monkeypatch.setattr(passes, "pixel_starts", lambda *args: walked.append(args[-1].size) or walk(*args))
    passes.render_passes([field], camera, samples=first, passes=("Alpha",), seed=4)
    assert not walked
    passes.render_passes([field], camera, samples=first + 1, passes=("Alpha",), seed=4)
    assert sum(walked) == camera.width * camera.height
