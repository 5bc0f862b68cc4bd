"""The Combined pass against exact references, its error pass, and the work it skips.

References: with a tiny sigma a GPIS is its mean, so a diffuse sphere under
a sun must give, sample by sample, the Lambert radiance of the analytic
sphere at the same jittered rays (tolerance from the bounds on the hit and
normal of ``tests/test_render.py``); under a uniform world of radiance
``L`` a convex diffuse object gives ``rho L`` at every hit (its cosine-
distributed environment rays all escape) and a white object, with any
number of bounces, can only lose energy.
"""

import math

import numpy as np
import pytest

import gpis_addon.render.integrator as integrator
from gpis_addon.render.camera import Camera
from gpis_addon.render.exr import read_multilayer_exr, write_multilayer_exr
from gpis_addon.field import GPIS
from gpis_addon.render.integrator import COUNT_KEYS, Shading, depth_keys
from gpis_addon.gp.kernels import Matern32, SquaredExponential
from gpis_addon.render.lights import AreaLight, PointLight, SpotLight, SunLight
from gpis_addon.render.materials import Material
from gpis_addon.geometry.means import PlaneSDF, SphereSDF
from gpis_addon.render.passes import RAYS_PER_TILE, SHADING_TILES, render_passes

SIGMA = 1e-5
LENGTHSCALE = 0.3
SHADED = ("Combined", "CombinedError", "Alpha")


def camera_at(z=4.0, width=24, height=20, **kw):
    m = np.eye(4)
    m[2, 3] = z
    return Camera(matrix_world=m, resolution_x=width, resolution_y=height, lens=50.0,
                  sensor_width=36.0, clip_start=0.1, clip_end=100.0, **kw)


def sphere(sigma=SIGMA, lengthscale=LENGTHSCALE, radius=1.0, kernel=SquaredExponential):
    return GPIS(SphereSDF([0.0, 0.0, 0.0], radius), kernel(sigma, lengthscale))


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def render(fields, shading, camera=None, samples=4, seed=0, passes=SHADED, **kw):
    fields = fields if isinstance(fields, list) else [fields]
    return render_passes(fields, camera or camera_at(), samples=samples, passes=passes,
                         seed=seed, shading=shading, **kw)


def area_matrix(height, up=False):
    """An area light's matrix at (0, 0, height), emitting down (its local -Z), or up."""
    m = np.diag([1.0, -1.0, -1.0, 1.0]) if up else np.eye(4)
    m[2, 3] = height
    return m


def analytic_sphere_samples(camera, samples, seed, radius=1.0):
    """Per camera sample: hit mask, unit normal, |cos| to the ray, closest-approach margin."""
    out = []
    for k in range(samples):
        px, py = camera.pixel_samples(1, seed, first_sample=k)
        o, d, _, _ = camera.rays(px.reshape(-1), py.reshape(-1))
        b = np.einsum("ij,ij->i", d, o)
        dist2 = np.einsum("ij,ij->i", o, o) - b * b
        disc = radius * radius - dist2
        hit = disc > 0
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        n = (o + t[:, None] * d) / radius
        cos = np.abs(np.einsum("ij,ij->i", n, d))
        margin = np.abs(np.sqrt(np.maximum(dist2, 0.0)) - radius)
        out.append((hit, n, cos, margin))
    return out


def test_zero_variance_diffuse_sphere_is_lambert_under_a_sun():
    """sigma -> 0, no bounces: each sample is rho E max(0, n.s) / pi of the analytic sphere."""
    camera = camera_at(width=32, height=24)
    s = unit([0.5, 0.3, 0.6])
    color = np.array([0.8, 0.5, 0.2])
    strength = 2.5
    shading = Shading(materials=[Material(color)], lights=[SunLight(s, strength)], max_bounces=0)
    samples = 4
    res = render(sphere(), shading, camera, samples=samples, seed=3)
    assert res.stats["bounce_rays"] == 0 and res.stats["environment_rays"] == 0
    combined = res.passes["Combined"].reshape(-1, 4)
    ref = np.zeros((combined.shape[0], 3))
    slack = np.zeros(combined.shape[0])
    peak = color.max() * strength / math.pi
    # Hit moved by <= refinement tolerance + 6 sigma / cos along the ray; normal
    # by the GP gradient (<= 6 sqrt3 sigma / l) plus the hit's shift over R.
    tol = 1e-3 * LENGTHSCALE
    for hit, n, cos, margin in analytic_sphere_samples(camera, samples, 3):
        value = color / math.pi * strength * np.maximum(n @ s, 0.0)[:, None]
        ref += np.where(hit[:, None], value, 0.0)
        shift = tol + 6 * SIGMA / np.maximum(cos, 1e-12)
        err = np.minimum(6 * math.sqrt(3) * SIGMA / LENGTHSCALE + shift, 1.0) * peak
        ambiguous = margin < 1e-3
        slack += np.where(ambiguous, peak, np.where(hit, err, 0.0))
    ref /= samples
    slack /= samples
    diff = np.abs(combined[:, :3] - ref).max(axis=1)
    assert np.all(diff <= slack + 1e-6), (diff - slack).max()
    assert (combined[:, 3] > 0).sum() > 100 and ref.max() > 0.5 * peak
    # The terminator is in view: some covered pixels are dark.
    assert np.any((combined[:, 3] == 1.0) & (combined[:, :3].max(axis=1) < 0.05 * peak))


def test_convex_sphere_under_a_uniform_world_reflects_rho_times_it():
    world = np.array([0.5, 0.25, 1.0])
    rho = np.array([0.6, 0.9, 0.3])
    shading = Shading(materials=[Material(rho)], world=world, max_bounces=0)
    res = render(sphere(), shading, samples=4)
    combined = res.passes["Combined"]
    alpha = combined[..., 3]
    np.testing.assert_allclose(combined[..., :3], alpha[..., None] * rho * world, rtol=1e-5, atol=1e-6)
    assert res.stats["environment_rays"] == res.stats["hits"] and res.stats["shadow_rays"] == 0


@pytest.mark.parametrize("model", ["none", "renewal+"])
def test_white_furnace_does_not_gain_energy(model):
    """A rough white GPIS inside a world of radiance 1, up to 8 bounces: never above 1."""
    field = sphere(sigma=0.15, lengthscale=0.15)
    shading = Shading(materials=[Material((1.0, 1.0, 1.0))], world=(1.0, 1.0, 1.0),
                      max_bounces=8, memory_model=model)
    res = render(field, shading, camera_at(z=3.5, width=20, height=16), samples=8)
    c = res.passes["Combined"].reshape(-1, 4).astype(np.float64)
    covered = c[:, 3] == 1.0
    assert covered.sum() > 50
    value = c[covered, 0]
    se = math.sqrt(np.sum(res.passes["CombinedError"].reshape(-1, 3)[covered, 0] ** 2)) / covered.sum()
    assert value.mean() <= 1.0 + 4 * se, (value.mean(), se)
    # With albedo 1 every path carries exactly 1 to the world or stops with
    # 0: each pixel is (escaped samples) / 8, never more than 1.
    escaped = c[covered, 0] * 8
    np.testing.assert_allclose(escaped, np.round(escaped), atol=1e-5)
    assert res.stats["bounce2_rays"] > 0 and np.all(escaped <= 8 + 1e-5)
    np.testing.assert_allclose(c[covered, 0], c[covered, 1], rtol=1e-6)


def test_same_seed_same_image_any_batch_size_or_workers_and_no_nan():
    field = sphere(sigma=0.08, lengthscale=0.1, kernel=Matern32)
    lights = [SunLight(unit([1, 0.2, 0.05]), 3.0, angle=0.1),
              PointLight([0.0, 2.0, 1.5], 200.0, radius=0.2),
              AreaLight(area_matrix(-2.0, up=True), 80.0, shape="DISK", size=0.5)]
    shading = Shading(materials=[Material((0.7, 0.7, 0.7), mirror=0.4)], lights=lights,
                      world=(0.05, 0.05, 0.05), max_bounces=3)
    # 4480 rays: one tile per sample, batches of one sample or of both
    camera = camera_at(z=2.5, width=70, height=64)
    a = render(field, shading, camera, samples=2, seed=5, max_rays_per_batch=RAYS_PER_TILE)
    b = render(field, shading, camera, samples=2, seed=5, max_rays_per_batch=65536)
    c = render(field, shading, camera, samples=2, seed=6)
    # This render is one piece, so it runs in this process whatever the workers.
    others = [b, render(field, shading, camera, samples=2, seed=5, workers=2)]
    assert others[-1].stats["workers"] == 1
    # One sample per piece of a larger image: two pieces, one per process.
    large = camera_at(z=2.5, width=130, height=130)
    one, two = (render(field, shading, large, samples=2, seed=5, workers=w,
                       max_rays_per_batch=RAYS_PER_TILE) for w in (1, 2))
    assert (one.stats["workers"], two.stats["workers"]) == (1, 2)
    for name in ("Combined", "CombinedError"):
        np.testing.assert_array_equal(one.passes[name], two.passes[name], err_msg=name)
    for other in others:
        for name in ("Combined", "CombinedError"):
            np.testing.assert_array_equal(a.passes[name], other.passes[name])
        assert {k: a.stats[k] for k in COUNT_KEYS} == {k: other.stats[k] for k in COUNT_KEYS}
    for name in ("Combined", "CombinedError"):
        assert np.all(np.isfinite(a.passes[name]))
    assert not np.array_equal(a.passes["Combined"], c.passes["Combined"])
    # Grazing rays at the silhouette (the fix of inconsistent normals is covered
    # by tests/test_normals.py; this scene rarely produces one).
    assert a.stats["mirror_vertices"] > 0
    assert a.stats["shadow_rays"] > 0 and a.stats["bounce3_rays"] > 0


def test_runs_of_shaded_tiles_do_not_depend_on_the_batch_size():
    """Two runs of SHADING_TILES tiles, the second partial; the camera rays of a
    run are marched tile by tile exactly as in a render without shading."""
    camera = camera_at(width=184, height=180)
    assert RAYS_PER_TILE * SHADING_TILES < 184 * 180 < 2 * RAYS_PER_TILE * SHADING_TILES
    shading = Shading(materials=[Material()], lights=[SunLight([0, 0, 1], 1.0)],
                      world=(0.2, 0.2, 0.2), max_bounces=1)
    field = sphere(sigma=0.02)
    a = render(field, shading, camera, samples=1, seed=5, max_rays_per_batch=RAYS_PER_TILE)
    b = render(field, shading, camera, samples=1, seed=5, max_rays_per_batch=65536)
    np.testing.assert_array_equal(a.passes["Combined"], b.passes["Combined"])
    plain = render_passes([field], camera, samples=1, passes=("Alpha", "Normal"), seed=5)
    np.testing.assert_array_equal(plain.passes["Alpha"][..., 0], a.passes["Combined"][..., 3])
    assert a.stats["bounce1_rays"] > RAYS_PER_TILE


MOVED_COUNTS = ("march_time", "wall_time", "workers")


@pytest.mark.parametrize("method, model", [("adaptive", "renewal+"), ("adaptive", "global"),
                                           ("adaptive", "none"), ("uniform", "renewal+")])
def test_runs_shaded_together_give_the_image_of_runs_shaded_alone(method, model):
    """Three samples of a one-run image of more than half a tile: batches of one
    run, or all three shaded together (each stage of the three runs marched in
    one call per object)."""
    near = GPIS(SphereSDF([0.3, 0.2, 0.8], 0.35), SquaredExponential(0.03, 0.2))
    far = sphere(sigma=0.05, lengthscale=0.25)
    lights = [SunLight(unit([0.6, 0.3, 1.0]), 2.0),
              PointLight([1.5, -1.0, 2.0], 150.0, radius=0.1)]
    shading = Shading(materials=[Material((0.8, 0.7, 0.6), mirror=0.3), Material((0.6, 0.8, 0.7))],
                      lights=lights, world=(0.1, 0.1, 0.1), max_bounces=3, memory_model=model)
    camera = camera_at(z=3.0, width=66, height=64)
    assert RAYS_PER_TILE < 2 * 66 * 64 and 3 * 66 * 64 <= RAYS_PER_TILE * SHADING_TILES
    kw = dict(samples=3, seed=7, method=method, n_steps=16)
    alone = render([near, far], shading, camera, max_rays_per_batch=RAYS_PER_TILE, **kw)
    together = render([near, far], shading, camera, max_rays_per_batch=65536, **kw)
    for name in SHADED:
        np.testing.assert_array_equal(alone.passes[name], together.passes[name])
    assert ({k: v for k, v in alone.stats.items() if k not in MOVED_COUNTS}
            == {k: v for k, v in together.stats.items() if k not in MOVED_COUNTS})
    assert alone.stats["bounce3_rays"] > 0 and alone.stats["shadow_rays_blocked"] > 0
    assert alone.stats["mirror_vertices"] > 0


@pytest.mark.parametrize("kernel", [SquaredExponential, Matern32])
def test_runs_that_see_different_objects_are_shaded_together_as_alone(kernel):
    """One run sees only the left sphere, the other only the right one: marched
    together, the rays of a run without memory on an object keep the sampler they
    have alone (no memory), the others theirs (memory of the object they leave)."""
    from gpis_addon.render.passes import _render_tiles
    from gpis_addon.render.sampling import ray_sphere
    from gpis_addon.render.scene import Scene
    left = GPIS(SphereSDF([-0.9, 0.0, 0.0], 0.45), kernel(0.03, 0.2))
    right = GPIS(SphereSDF([0.9, 0.0, 0.0], 0.45), kernel(0.03, 0.2))
    shading = Shading(materials=[Material((0.8, 0.8, 0.8)), Material((0.7, 0.7, 0.9), mirror=0.5)],
                      lights=[SunLight(unit([0.2, 0.5, 1.0]), 2.0)], world=(0.2, 0.2, 0.2),
                      max_bounces=2)
    camera = camera_at(z=3.5, width=48, height=24)
    px, py = (v.reshape(-1) for v in camera.pixel_samples(1, 3))
    columns = np.tile(np.arange(camera.width), camera.height)
    sides = [columns < camera.width // 3, columns >= 2 * camera.width // 3]
    pieces = [(px[side], py[side], 0, k * SHADING_TILES, None) for k, side in enumerate(sides)]
    for (x, y, _, _, _), other in zip(pieces, (right, left)):
        o, d, _, _ = camera.rays(x, y)
        assert np.all(np.isinf(ray_sphere(o, d, other.mean.center, other.mean.radius + 0.2)))
    march_args = dict(method="adaptive", eta=1e-3, n_steps=32, n_max=None, normals=True)
    args = (Scene([left, right]), camera, SHADED, 3, march_args, shading, frozenset())
    together = _render_tiles(*args, pieces)
    alone = [_render_tiles(*args, [piece])[0] for piece in pieces]
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a.hits, b.hits)
        assert a.sums.keys() == b.sums.keys()
        for name in a.sums:
            np.testing.assert_array_equal(a.sums[name], b.sums[name])
        assert a.counts == b.counts
        assert a.counts["hits"] > 0 and a.counts["bounce2_rays"] > 0


def test_shaded_pieces_hold_fewer_runs_with_more_workers():
    from gpis_addon.render.passes import estimated_memory, shaded_rays_per_batch
    run = RAYS_PER_TILE * SHADING_TILES
    assert [shaded_rays_per_batch(w) // run for w in (1, 2, 4, 8, 16, 64)] == [8, 8, 4, 2, 1, 1]
    camera = camera_at(width=512, height=512)
    assert estimated_memory(camera, SHADED, workers=4) == \
        estimated_memory(camera, SHADED, workers=4, max_rays_per_batch=4 * run)
    assert estimated_memory(camera, SHADED, max_rays_per_batch=2 * run) > \
        estimated_memory(camera, SHADED, max_rays_per_batch=run) == \
        estimated_memory(camera, SHADED, max_rays_per_batch=RAYS_PER_TILE)


def test_progressive_batches_hold_at_most_one_sample():
    """F12's batches: the default, but no more than one sample's whole tiles
    (or runs of tiles with a shading)."""
    from gpis_addon.render.passes import MAX_RAYS_PER_BATCH, progressive_rays_per_batch, shaded_rays_per_batch
    run = RAYS_PER_TILE * SHADING_TILES
    small, large = camera_at(width=96, height=90), camera_at(width=512, height=512)
    assert progressive_rays_per_batch(small, False) == 2 * RAYS_PER_TILE
    assert progressive_rays_per_batch(large, False) == MAX_RAYS_PER_BATCH
    assert progressive_rays_per_batch(small, True, workers=2) == run
    assert progressive_rays_per_batch(large, True, workers=2) == shaded_rays_per_batch(2) == 8 * run


def test_combined_error_is_the_standard_error_of_the_pixel_mean():
    """With two samples the standard error is |L0 - L1| / 2, L0 the one-sample image."""
    shading = Shading(materials=[Material((0.8, 0.8, 0.8))], lights=[SunLight([0, 0, 1], 2.0)],
                      world=(0.2, 0.2, 0.2), max_bounces=1)
    field = sphere(sigma=0.05, lengthscale=0.2)
    one = render(field, shading, samples=1, seed=2)
    two = render(field, shading, samples=2, seed=2)
    assert np.all(one.passes["CombinedError"] == 0.0)
    l0 = one.passes["Combined"][..., :3].astype(np.float64)
    l1 = 2 * two.passes["Combined"][..., :3].astype(np.float64) - l0
    np.testing.assert_allclose(two.passes["CombinedError"], np.abs(l0 - l1) / 2, atol=2e-6)
    assert two.passes["CombinedError"].max() > 0.01


def test_a_scene_without_emitters_marches_no_secondary_ray():
    res = render(sphere(), Shading(materials=[Material()]), passes=("Combined",))
    c = res.passes["Combined"]
    assert np.all(c[..., :3] == 0.0) and c[..., 3].max() == 1.0
    assert res.stats["secondary_march_calls"] == 0 and res.stats["shadow_rays"] == 0
    assert res.stats["paths_skipped"] == res.stats["hits"] > 0


def test_zero_bounces_and_no_world_march_only_shadow_rays():
    shading = Shading(materials=[Material()], lights=[SunLight([0, 0, 1], 1.0)], max_bounces=0)
    res = render(sphere(), shading)
    st = res.stats
    assert st["shadow_rays"] > 0 and st["bounce_rays"] == st["environment_rays"] == 0
    assert st["environment_rays_skipped"] == st["hits"]
    assert st["secondary_march_calls"] == 4     # one shadow march per object and tile


def test_a_diffuse_scene_never_runs_the_mirror_code(monkeypatch):
    def forbidden(*args):
        raise AssertionError("specular code ran in a diffuse scene")

    monkeypatch.setattr(integrator, "reflect", forbidden)
    monkeypatch.setattr(AreaLight, "hit", forbidden)
    area = AreaLight(area_matrix(2.5), 50.0)
    shading = Shading(materials=[Material()], lights=[area], world=(0.1, 0.1, 0.1), max_bounces=2)
    res = render(sphere(sigma=0.05), shading)
    assert res.stats["mirror_vertices"] == 0 and res.stats["bounce_rays"] > 0


def test_a_pure_mirror_and_a_spot_facing_away_need_no_shadow_ray():
    sun = SunLight([0, 0, 1], 1.0)
    mirror = render(sphere(), Shading(materials=[Material(mirror=1.0)], lights=[sun],
                                      world=(0.3, 0.3, 0.3), max_bounces=1))
    assert mirror.stats["shadow_rays"] == 0 and mirror.stats["mirror_vertices"] > 0
    # A convex mirror in a uniform world reflects color * world.
    c = mirror.passes["Combined"]
    np.testing.assert_allclose(c[..., :3], np.repeat(c[..., 3:], 3, axis=-1) * 0.8 * 0.3,
                               rtol=1e-5, atol=1e-6)
    away = SpotLight([0, 0, 3.0], [0, 0, 1], 100.0)
    dark = render(sphere(), Shading(materials=[Material()], lights=[away], max_bounces=0))
    assert dark.stats["shadow_rays"] == 0
    assert dark.stats["shadow_rays_skipped"] == dark.stats["hits"] > 0
    assert np.all(dark.passes["Combined"][..., :3] == 0.0)


def test_shadow_rays_stop_at_the_first_blocking_object():
    """A small sphere between a big one and the sun: blocked rays skip the second march."""
    big = sphere(radius=1.0)
    small = GPIS(SphereSDF([0.0, 0.0, 1.6], 0.3), SquaredExponential(SIGMA, LENGTHSCALE))
    sun = SunLight([0, 0, 1], 2.0)
    shading = Shading(materials=[Material(), Material()], lights=[sun], max_bounces=0)
    camera = Camera(matrix_world=_look_from([3.0, 0.0, 2.0]), resolution_x=32, resolution_y=24)
    res = render([small, big], shading, camera)
    st = res.stats
    assert st["shadow_rays_blocked"] > 0 and st["shadow_marches_saved"] > 0


def _look_from(position):
    """A camera matrix at ``position`` looking at the origin (z up)."""
    p = np.asarray(position, dtype=float)
    back = unit(p)
    right = unit(np.cross([0.0, 0.0, 1.0], back))
    up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, back, p
    return m


def test_counters_cover_every_depth():
    keys = Shading(materials=[Material()], max_bounces=2).count_keys
    assert keys == COUNT_KEYS + depth_keys(2)
    assert "bounce2_samples" in keys and "shadow0_rays" in keys and "bounce0_rays" not in keys


def test_combined_passes_go_to_the_exr_under_blender_names(tmp_path):
    shading = Shading(materials=[Material()], lights=[SunLight([0, 0, 1], 1.0)], max_bounces=0)
    res = render(sphere(), shading, samples=2)
    path = tmp_path / "shaded.exr"
    write_multilayer_exr(str(path), res.passes)
    back = read_multilayer_exr(str(path))
    np.testing.assert_array_equal(back["Combined"], res.passes["Combined"])
    np.testing.assert_array_equal(back["CombinedError"], res.passes["CombinedError"])
    import OpenEXR
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        names = {n for part in exr.parts for n in part.channels}
    assert {"ViewLayer.Combined.R", "ViewLayer.Combined.G", "ViewLayer.Combined.B",
            "ViewLayer.Combined.A", "ViewLayer.CombinedError.R"} <= names


@pytest.mark.parametrize("kwargs,message", [
    (dict(materials=[]), "materials"),
    (dict(materials=["white"]), r"materials\[0\]"),
    (dict(materials=[Material()], lights=[object()]), r"lights\[0\]"),
    (dict(materials=[Material()], world=(1, -1, 0)), "world"),
    (dict(materials=[Material()], max_bounces=-1), "max_bounces"),
    (dict(materials=[Material()], memory_model="all"), "memory_model"),
    (dict(materials=[Material()], russian_roulette_depth=0), "russian_roulette_depth"),
])
def test_bad_shading_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Shading(**kwargs)


def test_shaded_passes_need_a_matching_shading():
    with pytest.raises(ValueError, match="shading"):
        render_passes([sphere()], camera_at(), samples=1, passes=("Combined",))
    with pytest.raises(ValueError, match="one material per field"):
        render_passes([sphere(), sphere()], camera_at(), samples=1, passes=("CombinedError",),
                      shading=Shading(materials=[Material()]))
    flat = GPIS(PlaneSDF([0, 0, 1], 0.0), SquaredExponential(SIGMA, LENGTHSCALE))
    with pytest.raises(ValueError, match="ray_length"):
        render_passes([flat], camera_at(), samples=1, passes=("Combined",),
                      shading=Shading(materials=[Material()]))
    with pytest.raises(ValueError, match="ray_length"):
        Shading(materials=[Material()], ray_length=0.0)
    with pytest.raises(ValueError, match="mirror"):
        Material(mirror=1.5)
    with pytest.raises(ValueError, match="color"):
        Material(color=(2.0, 0.0, 0.0))


def test_plane_under_a_point_light_follows_cycles_units():
    """sigma -> 0 plane seen from above, point light of power P at height h above
    the hit: rho / pi * P / (4 pi) * h / r^3 per sample."""
    field = GPIS(PlaneSDF([0, 0, 1], 0.0), SquaredExponential(SIGMA, LENGTHSCALE))
    camera = Camera(matrix_world=np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 3.0], [0, 0, 0, 1]]),
                    type="ORTHO", ortho_scale=4.0, resolution_x=16, resolution_y=16)
    light = PointLight([0.2, -0.1, 1.5], 100.0, radius=0.0)
    shading = Shading(materials=[Material((1, 1, 1))], lights=[light], max_bounces=0,
                      ray_length=5.0)
    res = render(field, shading, camera, samples=1, seed=1, passes=("Combined", "Position"))
    hit = res.passes["Position"].reshape(-1, 3).astype(np.float64)
    rel = light.position - hit
    r = np.linalg.norm(rel, axis=1)
    expected = 1 / math.pi * 100.0 / (4 * math.pi) * rel[:, 2] / r**3
    # The sampled normal tilts by at most 6 sqrt3 sigma / l: cos changes by that times tan.
    tan = np.linalg.norm(rel[:, :2], axis=1) / rel[:, 2]
    rtol = 6 * math.sqrt(3) * SIGMA / LENGTHSCALE * (1 + tan) + 1e-6
    got = res.passes["Combined"][..., 0].reshape(-1)
    assert np.all(np.abs(got - expected) <= rtol * expected)
