"""Rendered passes against analytic spheres, batching, cancelling, validation.

The reference scenes use a squared-exponential GP with a tiny sigma, so a
realization is the mean sphere up to ``|g| < 6 sigma`` (a 6-sigma event per
ray has probability 2e-9). A hit then moves along the ray by at most
``6 sigma / cos(theta)`` (theta between ray and normal) plus the marcher's
refinement tolerance (its default ``refine_fraction = 1e-3`` of the
lengthscale), and the sampled normal by at most the GP gradient,
``6 sqrt(3) sigma / lengthscale`` (component sd ``sigma / l``), plus the
normal change over that displacement, ``dt / r``.
"""

import math
import multiprocessing

import numpy as np
import pytest

import gpis_addon.render.scene as scene_module
from gpis_addon.render.camera import Camera
from gpis_addon.field import GPIS
from gpis_addon.gp.kernels import SquaredExponential
from gpis_addon.geometry.means import SphereSDF
from gpis_addon.render.passes import (
    BACKGROUND_DEPTH,
    RAYS_PER_TILE,
    estimated_memory,
    render_passes,
)
import gpis_addon.workers as workers_module
from gpis_addon.workers import START_METHODS
from tests.processes import assert_no_worker_left

SIGMA = 1e-4
LENGTHSCALE = 0.3
BAND = 6.0 * SIGMA
REFINE = 1e-3 * LENGTHSCALE
ALL_PASSES = ("Alpha", "Depth", "Normal", "Position", "Samples")


def camera_at(z=5.0, width=32, height=24, **kw):
    m = np.eye(4)
    m[2, 3] = z
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0, **kw)


def sphere_field(center, radius, sigma=SIGMA, lengthscale=LENGTHSCALE):
    return GPIS(SphereSDF(center, radius), SquaredExponential(sigma, lengthscale))


def analytic_hits(origins, directions, t_min, t_max, spheres):
    """Nearest analytic sphere hit per ray: t, normal, cos, closest-approach margin."""
    n = origins.shape[0]
    best_t = np.full(n, np.inf)
    best_normal = np.zeros((n, 3))
    margin = np.full(n, np.inf)
    for center, radius in spheres:
        oc = origins - np.asarray(center)
        b = np.einsum("ij,ij->i", directions, oc)
        dist2 = np.einsum("ij,ij->i", oc, oc) - b * b
        margin = np.minimum(margin, np.abs(np.sqrt(np.maximum(dist2, 0.0)) - radius))
        disc = radius * radius - dist2
        t = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
        t = np.where((t >= t_min) & (t <= t_max), t, np.inf)
        nearer = t < best_t
        best_t[nearer] = t[nearer]
        p = origins[nearer] + t[nearer, None] * directions[nearer]
        best_normal[nearer] = (p - np.asarray(center)) / radius
    cos = np.abs(np.einsum("ij,ij->i", best_normal, directions))
    return best_t, best_normal, cos, margin


def exact_reference(camera, samples, seed, spheres):
    """Per-pixel reference of the passes from the render's own jitter positions."""
    H, W = camera.height, camera.width
    px, py = camera.pixel_samples(samples, seed)
    o, d, t0, t1 = camera.rays(px, py)
    t, normal, cos, margin = analytic_hits(o, d, t0, t1, spheres)
    hit = np.isfinite(t)
    pos = np.where(hit[:, None], o + np.where(hit, t, 0.0)[:, None] * d, 0.0)
    depth = np.zeros(hit.shape)
    depth[hit] = camera.planar_depth(pos[hit])
    with np.errstate(divide="ignore"):
        tol_t = np.where(hit, BAND / np.maximum(cos, 1e-300) + REFINE, 0.0)
    shape = (samples, H, W)
    return dict(hit=hit.reshape(shape), depth=depth.reshape(shape),
                normal=normal.reshape(shape + (3,)), position=pos.reshape(shape + (3,)),
                tol_t=tol_t.reshape(shape), ambiguous=(margin < BAND).reshape(shape))


def as_spheres(spheres):
    return [(np.asarray(c, dtype=float), float(r)) for c, r in spheres]


def check_against_reference(result, camera, samples, seed, spheres):
    ref = exact_reference(camera, samples, seed, as_spheres(spheres))
    alpha = result.passes["Alpha"][..., 0].astype(np.float64)
    hits = ref["hit"].sum(axis=0)
    ambiguous = ref["ambiguous"].sum(axis=0)
    assert np.all(np.abs(alpha * samples - hits) <= ambiguous + 1e-6)
    assert ambiguous.sum() <= 0.01 * ambiguous.size * samples

    clean = (ambiguous == 0) & (hits > 0)
    assert clean.sum() > 50
    n_hit = np.maximum(hits, 1)
    max_tol_t = np.where(ref["hit"], ref["tol_t"], 0.0).max(axis=0)
    ref_depth = ref["depth"].sum(axis=0) / n_hit
    depth = result.passes["Depth"][..., 0]
    # float32 output: 1e-6 relative rounding of depths around 4
    assert np.all(np.abs(depth - ref_depth)[clean] <= (max_tol_t + 1e-5)[clean])
    assert np.all(depth[(hits == 0) & (ambiguous == 0)] == BACKGROUND_DEPTH)

    ref_position = ref["position"].sum(axis=0) / n_hit[..., None]
    err = np.abs(result.passes["Position"] - ref_position).max(axis=-1)
    assert np.all(err[clean] <= (max_tol_t + 1e-5)[clean])

    radius = min(r for _, r in spheres)
    tol_n = 6.0 * math.sqrt(3.0) * SIGMA / LENGTHSCALE + max_tol_t / radius + 1e-6
    ref_normal = ref["normal"].sum(axis=0) / n_hit[..., None]
    err = np.abs(result.passes["Normal"] - ref_normal).max(axis=-1)
    assert np.all(err[clean] <= tol_n[clean])
    empty = (hits == 0) & (ambiguous == 0)
    assert np.all(result.passes["Normal"][empty] == 0.0)
    assert np.all(result.passes["Position"][empty] == 0.0)
    return ref


def test_pass_shapes_dtypes_and_stats():
    cam = camera_at(width=20, height=12)
    res = render_passes([sphere_field((0, 0, 0), 1.0)], cam, samples=2, passes=ALL_PASSES)
    assert set(res.passes) == set(ALL_PASSES)
    for name, channels in (("Alpha", 1), ("Depth", 1), ("Normal", 3), ("Position", 3),
                           ("Samples", 1)):
        a = res.passes[name]
        assert a.shape == (12, 20, channels) and a.dtype == np.float32
        assert a.flags.c_contiguous and np.all(np.isfinite(a))
    assert res.samples_done == 2 and not res.cancelled
    s = res.stats
    assert s["rays"] == 2 * 12 * 20 and s["discarded_rays"] == 0
    assert s["hits"] == round(float(res.passes["Alpha"].sum()) * 2)
    assert s["gp_samples"] == round(float(res.passes["Samples"].sum()))
    assert s["gp_samples"] > 0 and s["march_calls"] == 2
    assert 0.0 <= s["march_time"] <= s["wall_time"]


def test_only_requested_passes_are_returned():
    cam = camera_at(width=8, height=6)
    res = render_passes([sphere_field((0, 0, 0), 1.0)], cam, samples=1, passes=["Depth"])
    assert list(res.passes) == ["Depth"]


def test_sphere_matches_the_analytic_reference_at_the_render_jitter():
    spheres = [((0.6, 0.4, 0.0), 1.0)]
    cam = camera_at()
    res = render_passes([sphere_field(*spheres[0])], cam, samples=4, seed=7, passes=ALL_PASSES)
    check_against_reference(res, cam, 4, 7, spheres)


def pixel_grid(camera, n=11):
    """Points of an n x n grid over every pixel: px, py of shape (n*n, H, W)."""
    H, W = camera.height, camera.width
    u = (np.arange(n) + 0.0) / (n - 1)
    du, dv = np.meshgrid(u, u)
    px = np.arange(W)[None, None, :] + du.reshape(-1, 1, 1)
    py = np.arange(H)[None, :, None] + dv.reshape(-1, 1, 1)
    return np.broadcast_arrays(px, py)


def test_sphere_passes_against_pixel_centres_and_footprints():
    center, radius = np.array([0.6, 0.4, 0.0]), 1.0
    cam = camera_at()
    H, W = cam.height, cam.width
    res = render_passes([sphere_field(center, radius)], cam, samples=4, seed=3,
                        passes=("Alpha", "Depth", "Normal"))
    # analytic values over each pixel's footprint (grid including the corners)
    gx, gy = pixel_grid(cam)
    o, d, t0, t1 = cam.rays(gx, gy)
    t, normal, cos, margin = analytic_hits(o, d, t0, t1, [(center, radius)])
    k = gx.shape[0]
    hit = np.isfinite(t).reshape(k, H, W)
    margin = margin.reshape(k, H, W)
    depth = np.zeros(t.shape)
    depth[np.isfinite(t)] = cam.planar_depth((o + np.where(np.isfinite(t), t, 0)[:, None] * d)
                                             [np.isfinite(t)])
    depth = depth.reshape(k, H, W)
    normal = normal.reshape(k, H, W, 3)
    cos = cos.reshape(k, H, W)
    # the projected sphere is convex: a pixel whose corners hit with margin is inside;
    # between grid points the closest approach moves by at most |o - c| times the grid step
    step = np.max(np.linalg.norm(np.diff(d.reshape(k, H, W, 3), axis=0), axis=-1))
    slack = np.linalg.norm(cam.location - center) * step
    inside = np.all(hit & (margin > BAND), axis=0)
    outside = np.all(~hit & (margin > BAND + slack), axis=0)
    assert inside.sum() > 50 and outside.sum() > 200
    alpha = res.passes["Alpha"][..., 0]
    assert np.all(alpha[inside] == 1.0)
    assert np.all(alpha[outside] == 0.0)
    assert np.all(res.passes["Depth"][outside] == BACKGROUND_DEPTH)

    centre = (k - 1) // 2  # grid point (0.5, 0.5)
    tol_t = BAND / np.where(hit, cos, 1.0).min(axis=0) + REFINE
    spread = np.abs(depth - depth[centre]).max(axis=0)
    neighbour = np.abs(np.diff(depth.reshape(11, 11, H, W), axis=1)).max(axis=(0, 1))
    err = np.abs(res.passes["Depth"][..., 0] - depth[centre])
    assert np.all(err[inside] <= (spread + neighbour + tol_t + 1e-5)[inside])
    tol_n = 6.0 * math.sqrt(3.0) * SIGMA / LENGTHSCALE + tol_t / radius + 1e-6
    n_spread = np.abs(normal - normal[centre]).max(axis=(0, 3))
    err = np.abs(res.passes["Normal"] - normal[centre]).max(axis=-1)
    assert np.all(err[inside] <= (2.0 * n_spread + tol_n)[inside])
    # orientation: the sphere is up and to the right, row 0 is the bottom row
    rows, cols = np.nonzero(alpha > 0.5)
    assert rows.mean() > H / 2 and cols.mean() > W / 2


@pytest.mark.parametrize("near_first", [False, True])
def test_two_objects_give_the_nearest_hit(near_first):
    spheres = [((0.0, 0.0, 0.0), 1.0), ((0.5, 0.3, 2.0), 0.4)]
    if near_first:
        spheres.reverse()
    cam = camera_at()
    fields = [sphere_field(c, r) for c, r in spheres]
    res = render_passes(fields, cam, samples=3, seed=11, passes=ALL_PASSES)
    ref = check_against_reference(res, cam, 3, 11, spheres)
    depth = res.passes["Depth"][..., 0]
    covered = res.passes["Alpha"][..., 0] == 1.0
    assert np.any(covered & (depth < 3.2)) and np.any(covered & (depth > 3.9))
    assert res.stats["march_calls"] == 3 * 2  # samples x tiles x objects
    assert ref["hit"].any()


def test_batch_size_does_not_change_the_result():
    cam = camera_at(width=120, height=80)
    assert cam.width * cam.height > RAYS_PER_TILE
    fields = [sphere_field((0.2, 0.1, 0.0), 1.0, sigma=0.05)]
    kw = dict(samples=2, seed=5, passes=ALL_PASSES)
    a = render_passes(fields, cam, max_rays_per_batch=RAYS_PER_TILE, **kw)
    b = render_passes(fields, cam, max_rays_per_batch=65536, **kw)
    c = render_passes(fields, cam, max_rays_per_batch=12000, **kw)
    again = render_passes(fields, cam, max_rays_per_batch=65536, **kw)
    for other in (b, c, again):
        for name in ALL_PASSES:
            np.testing.assert_array_equal(a.passes[name], other.passes[name], err_msg=name)
        for key in ("rays", "hits", "gp_samples", "culled", "inconsistent_normals"):
            assert a.stats[key] == other.stats[key], key
    # the GP is not negligible here: another seed changes the coverage
    d = render_passes(fields, cam, max_rays_per_batch=65536, samples=2, seed=6,
                      passes=ALL_PASSES)
    assert not np.array_equal(a.passes["Alpha"], d.passes["Alpha"])


@pytest.mark.parametrize("start_method", [m for m in START_METHODS
                                          if m in multiprocessing.get_all_start_methods()])
def test_worker_processes_do_not_change_the_result(monkeypatch, start_method):
    monkeypatch.setattr(workers_module, "default_start_method", lambda: start_method)
    cam = camera_at(width=120, height=80)
    fields = [sphere_field((0.2, 0.1, 0.0), 1.0, sigma=0.05),
              sphere_field((-0.6, 0.0, -0.5), 0.5, sigma=0.05)]
    kw = dict(samples=3, seed=5, passes=ALL_PASSES, max_rays_per_batch=RAYS_PER_TILE)
    serial = render_passes(fields, cam, **kw)
    for workers in (2, 3):
        calls = []
        par = render_passes(fields, cam, workers=workers, progress=calls.append, **kw)
        assert par.stats["workers"] == workers
        for name in ALL_PASSES:
            np.testing.assert_array_equal(serial.passes[name], par.passes[name], err_msg=name)
        for key in ("rays", "hits", "gp_samples", "culled", "inconsistent_normals", "truncated",
                    "pruned", "march_calls"):
            assert serial.stats[key] == par.stats[key], key
        n = cam.width * cam.height
        np.testing.assert_allclose(calls, np.cumsum([RAYS_PER_TILE, n - RAYS_PER_TILE] * 3)
                                   / (3 * n), rtol=1e-15)


def test_cancel_with_worker_processes_keeps_finished_samples():
    cam = camera_at(width=120, height=80)
    fields = [sphere_field((0.2, 0.1, 0.0), 1.0, sigma=0.05)]
    calls = []

    def cancel_after_three(fraction):
        calls.append(fraction)
        return len(calls) < 3

    part = render_passes(fields, cam, samples=4, seed=9, passes=ALL_PASSES, workers=2,
                         progress=cancel_after_three, max_rays_per_batch=RAYS_PER_TILE)
    assert len(calls) == 3 and part.cancelled and part.samples_done == 1
    one = render_passes(fields, cam, samples=1, seed=9, passes=ALL_PASSES)
    for name in ALL_PASSES:
        np.testing.assert_array_equal(part.passes[name], one.passes[name], err_msg=name)
    assert_no_worker_left()


def test_an_error_in_a_worker_process_reaches_the_caller(monkeypatch):
    def broken(*args, **kwargs):
        raise FloatingPointError("broken march")

    monkeypatch.setattr(scene_module, "march", broken)
    cam = camera_at(width=120, height=80)
    with pytest.raises(FloatingPointError, match="broken march"):
        render_passes([sphere_field((0, 0, 0), 1.0)], cam, samples=2, workers=2)
    assert_no_worker_left()


def test_progress_is_reported_and_cancel_keeps_finished_samples():
    cam = camera_at(width=120, height=80)
    n = cam.width * cam.height
    fields = [sphere_field((0.2, 0.1, 0.0), 1.0, sigma=0.05)]
    calls = []

    def record(fraction):
        calls.append(fraction)

    full = render_passes(fields, cam, samples=2, seed=9, passes=ALL_PASSES, progress=record,
                         max_rays_per_batch=RAYS_PER_TILE)
    expected = np.cumsum([RAYS_PER_TILE, n - RAYS_PER_TILE] * 2) / (2 * n)
    np.testing.assert_allclose(calls, expected, rtol=1e-15)
    assert full.samples_done == 2 and not full.cancelled

    calls.clear()

    def cancel_after_three(fraction):
        calls.append(fraction)
        return len(calls) < 3

    part = render_passes(fields, cam, samples=3, seed=9, passes=ALL_PASSES,
                         progress=cancel_after_three, max_rays_per_batch=RAYS_PER_TILE)
    assert len(calls) == 3 and part.cancelled and part.samples_done == 1
    assert part.stats["rays"] == n and part.stats["discarded_rays"] == RAYS_PER_TILE
    one = render_passes(fields, cam, samples=1, seed=9, passes=ALL_PASSES)
    for name in ALL_PASSES:
        np.testing.assert_array_equal(part.passes[name], one.passes[name], err_msg=name)


def test_cancel_before_any_sample_gives_empty_passes():
    cam = camera_at(width=120, height=80)
    fields = [sphere_field((0.0, 0.0, 0.0), 1.0)]
    res = render_passes(fields, cam, samples=2, passes=ALL_PASSES, progress=lambda f: False,
                        max_rays_per_batch=RAYS_PER_TILE)
    assert res.cancelled and res.samples_done == 0 and res.stats["rays"] == 0
    assert np.all(res.passes["Alpha"] == 0.0) and np.all(res.passes["Samples"] == 0.0)
    assert np.all(res.passes["Depth"] == BACKGROUND_DEPTH)
    assert np.all(res.passes["Normal"] == 0.0)


def test_cancel_on_the_last_batch_changes_nothing():
    cam = camera_at(width=10, height=8)
    fields = [sphere_field((0.0, 0.0, 0.0), 1.0)]
    res = render_passes(fields, cam, samples=2, progress=lambda f: False)
    assert res.samples_done == 2 and not res.cancelled


def test_normals_are_only_sampled_for_the_normal_pass(monkeypatch):
    seen = []
    real = scene_module.march

    def spy(*args, **kwargs):
        seen.append(kwargs["normals"])
        return real(*args, **kwargs)

    monkeypatch.setattr(scene_module, "march", spy)
    cam = camera_at(width=8, height=6)
    fields = [sphere_field((0.0, 0.0, 0.0), 1.0)]
    render_passes(fields, cam, samples=1, passes=("Alpha", "Depth", "Position", "Samples"))
    render_passes(fields, cam, samples=1, passes=("Alpha", "Normal"))
    assert seen == [False, True]


def test_march_options_are_passed_on():
    cam = camera_at(width=16, height=12)
    fields = [sphere_field((0.0, 0.0, 0.0), 1.0)]
    res = render_passes(fields, cam, samples=1, method="uniform", n_steps=16, passes=ALL_PASSES)
    assert res.stats["gp_samples"] > 0
    with pytest.raises(ValueError, match="method"):
        render_passes(fields, cam, samples=1, method="bisect")


@pytest.mark.parametrize("kwargs, name", [
    (dict(passes=("Alpha", "Mist")), "passes"),
    (dict(passes="Alpha"), "passes"),
    (dict(passes=()), "passes"),
    (dict(samples=0), "samples"),
    (dict(samples=2.0), "samples"),
    (dict(seed=-1), "seed"),
    (dict(max_rays_per_batch=RAYS_PER_TILE - 1), "max_rays_per_batch"),
    (dict(progress="yes"), "progress"),
    (dict(memory_limit=0), "memory_limit"),
    (dict(workers=0), "workers"),
    (dict(workers=1.5), "workers"),
])
def test_invalid_arguments_are_refused(kwargs, name):
    cam = camera_at(width=8, height=6)
    with pytest.raises(ValueError, match=name):
        render_passes([sphere_field((0.0, 0.0, 0.0), 1.0)], cam, **kwargs)


def test_invalid_fields_and_camera_are_refused():
    cam = camera_at(width=8, height=6)
    with pytest.raises(ValueError, match="fields"):
        render_passes([], cam)
    with pytest.raises(ValueError, match=r"fields\[1\]"):
        render_passes([sphere_field((0, 0, 0), 1.0), "sphere"], cam)
    with pytest.raises(ValueError, match="camera"):
        render_passes([sphere_field((0, 0, 0), 1.0)], "camera")


def test_too_large_images_are_refused_before_any_work():
    cam = Camera(resolution_x=40000, resolution_y=30000)
    # The message says what a Blender user can change.
    with pytest.raises(ValueError, match="GiB.*resolution percentage, render fewer passes or use fewer processes"):
        render_passes([sphere_field((0, 0, 0), 1.0)], cam, samples=1)
    small = camera_at(width=8, height=6)
    need = estimated_memory(small, ALL_PASSES)
    assert need > estimated_memory(small, ("Alpha",))
    with pytest.raises(ValueError, match="memory_limit"):
        render_passes([sphere_field((0, 0, 0), 1.0)], small, passes=ALL_PASSES,
                      memory_limit=need - 1)
