"""Lights against exact irradiance, and their hit radiance against their samples.

Next-event estimation of a light at a receiver of normal ``n`` estimates
the irradiance ``E = int L_i max(0, w . n) dw`` by the mean of
``W max(0, w . n)``. Each light is checked against a closed form (or an
adaptive quadrature) of that integral, with a tolerance of 5 standard
errors of the Monte Carlo mean (N samples, fixed seed). A light of finite
size must also be *seen* with the radiance its samples assume: ``pi``
times the mean hit radiance along cosine-distributed directions estimates
the same ``E`` (two independent estimators, 5 combined standard errors).
"""

import math

import numpy as np
import pytest
from scipy import integrate

from gpis_addon.render.lights import AreaLight, PointLight, SpotLight, SunLight
from gpis_addon.render.sampling import cosine_hemisphere, orthonormal_basis, uniform_cone

N = 200_000


def nee(light, point, normal, n=N, seed=0):
    """Per-sample irradiance estimates of ``light`` at one receiver."""
    u = np.random.default_rng(seed).random((n, 2))
    p = np.tile(point, (n, 1))
    w, dist, weight = light.sample(p, u)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(weight)) and not np.any(np.isnan(dist))
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-12)
    return weight[:, 0] * np.maximum(w @ normal, 0.0)


def seen(light, point, normal, n=N, seed=1):
    """Per-sample irradiance estimates from the radiance hit along cosine directions."""
    u = np.random.default_rng(seed).random((n, 2))
    w = cosine_hemisphere(np.tile(normal, (n, 1)), u)
    t, radiance = light.hit(np.tile(point, (n, 1)), w)
    assert not np.any(np.isnan(t)) and np.all(np.isfinite(radiance))
    assert np.all(t[radiance[:, 0] > 0] > 0)
    return np.pi * radiance[:, 0]


def assert_mean(samples, exact, k=5.0):
    se = samples.std() / math.sqrt(samples.size)
    assert abs(samples.mean() - exact) <= k * se + 1e-12 * abs(exact), (samples.mean(), exact, se)


def assert_same(a, b, k=5.0):
    se = math.hypot(a.std() / math.sqrt(a.size), b.std() / math.sqrt(b.size))
    assert abs(a.mean() - b.mean()) <= k * se, (a.mean(), b.mean(), se)


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def test_delta_sun_gives_its_strength_times_cosine():
    sun = SunLight(direction=[0, 0, 2], strength=3.0, color=(1.0, 0.5, 0.25))
    p = np.zeros((4, 3))
    w, dist, weight = sun.sample(p, np.zeros((4, 2)))
    np.testing.assert_allclose(w, [[0, 0, 1]] * 4)
    assert np.all(np.isinf(dist))
    np.testing.assert_allclose(weight, [[3.0, 1.5, 0.75]] * 4)
    assert sun.delta and np.all(sun.hit(p, w)[1] == 0.0)


@pytest.mark.parametrize("tilt", [0.0, 30.0, 70.0])
def test_sun_disk_keeps_the_irradiance_of_its_strength(tilt):
    """A sun of angle alpha on a surface tilted by ``tilt``: E cos(tilt), as Cycles."""
    sun = SunLight(direction=[0, 0, 1], strength=2.0, angle=math.radians(20.0))
    n = np.array([math.sin(math.radians(tilt)), 0.0, math.cos(math.radians(tilt))])
    e = nee(sun, np.zeros(3), n)
    assert_mean(e, 2.0 * math.cos(math.radians(tilt)))
    if tilt == 0.0:
        assert_same(seen(sun, np.zeros(3), n, n=2 * N), e)


def test_point_light_follows_the_inverse_square_law():
    light = PointLight(position=[0.3, -0.2, 2.0], power=100.0, color=(1.0, 1.0, 0.5))
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, -1.0]])
    w, dist, weight = light.sample(pts, np.zeros((2, 2)))
    rel = light.position - pts
    d = np.linalg.norm(rel, axis=1)
    np.testing.assert_allclose(w, rel / d[:, None])
    np.testing.assert_allclose(dist, d)
    np.testing.assert_allclose(weight, (100.0 / (4 * math.pi) / d**2)[:, None] * [1.0, 1.0, 0.5])


def test_receiver_at_a_point_light_gets_nothing_finite():
    light = PointLight(position=[0.0, 0.0, 0.0], power=10.0)
    w, dist, weight = light.sample(np.zeros((1, 3)), np.zeros((1, 2)))
    assert np.all(weight == 0.0) and np.all(np.isfinite(w))


@pytest.mark.parametrize("tilt", [0.0, 40.0])
def test_sphere_light_without_soft_falloff_matches_a_point(tilt):
    """A uniform sphere above the horizon gives exactly the point light's I cos / d^2."""
    light = PointLight(position=[0.0, 0.0, 1.5], power=50.0, radius=0.4, soft_falloff=False)
    n = np.array([math.sin(math.radians(tilt)), 0.0, math.cos(math.radians(tilt))])
    e = nee(light, np.zeros(3), n)
    assert_mean(e, 50.0 / (4 * math.pi) * math.cos(math.radians(tilt)) / 1.5**2)
    assert_same(seen(light, np.zeros(3), n), e)


def test_soft_falloff_point_light_is_a_disk_facing_the_receiver():
    """On the axis, a disk of radius r and radiance I / (pi r^2): I / (d^2 + r^2)."""
    light = PointLight(position=[0.0, 0.0, 1.5], power=50.0, radius=0.6, soft_falloff=True)
    n = np.array([0.0, 0.0, 1.0])
    e = nee(light, np.zeros(3), n)
    assert_mean(e, 50.0 / (4 * math.pi) / (1.5**2 + 0.6**2))
    assert_same(seen(light, np.zeros(3), n), e)


def test_receiver_inside_a_sphere_light_sees_its_radiance_all_around():
    light = PointLight(position=[0.0, 0.0, 0.0], power=50.0, radius=1.0, soft_falloff=False)
    e = nee(light, np.array([0.2, 0.1, 0.0]), np.array([0.0, 0.0, 1.0]))
    assert_mean(e, np.pi * 50.0 / (4 * math.pi) / math.pi)


@pytest.mark.parametrize("blend", [0.0, 0.4])
def test_spot_mask_is_cycles_smoothstep_without_cosine(blend):
    size = math.radians(60.0)
    spot = SpotLight(position=[0, 0, 0], axis=[0, 0, -1], power=40.0, spot_size=size,
                     spot_blend=blend)
    angles = np.radians([0.0, 10.0, 20.0, 27.0, 29.9, 30.1, 45.0, 120.0])
    pts = np.stack([np.sin(angles), np.zeros_like(angles), -np.cos(angles)], axis=1) * 2.0
    _, _, weight = spot.sample(pts, np.zeros((angles.size, 2)))
    cos_half = math.cos(size / 2)
    x = np.cos(angles) - cos_half
    if blend:
        s = np.clip(x / ((1 - cos_half) * blend), 0, 1)
        mask = np.where(x > 0, s * s * (3 - 2 * s), 0.0)
    else:
        mask = (x > 0).astype(float)
    np.testing.assert_allclose(weight[:, 0], 40.0 / (4 * math.pi) / 4.0 * mask, rtol=1e-12, atol=0)


def test_spot_sphere_is_seen_with_its_mask():
    spot = SpotLight(position=[0, 0, 1.0], axis=[0, 0, -1], power=40.0, radius=0.5,
                     spot_size=math.radians(90.0), spot_blend=0.3, soft_falloff=False)
    n = np.array([0.0, 0.0, 1.0])
    for x in (0.0, 0.8):
        p = np.array([x, 0.0, 0.0])
        assert_same(seen(spot, p, n), nee(spot, p, n))


def rectangle_irradiance(radiance, a, b, h):
    """Exact irradiance below the centre of a parallel a x b Lambertian rectangle at height h."""
    def corner(x, y):
        return (x / math.hypot(x, h) * math.atan(y / math.hypot(x, h))
                + y / math.hypot(y, h) * math.atan(x / math.hypot(y, h)))
    return 2.0 * radiance * corner(a / 2, b / 2)


def area_matrix(height, rotation_z=0.0, scale=(1.0, 1.0, 1.0)):
    c, s = math.cos(rotation_z), math.sin(rotation_z)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(scale)
    m[2, 3] = height
    return m


@pytest.mark.parametrize("shape,size,size_y", [("SQUARE", 1.2, None), ("RECTANGLE", 1.5, 0.6)])
def test_rectangular_area_light_against_the_closed_form(shape, size, size_y):
    light = AreaLight(area_matrix(1.0, 0.3), power=30.0, shape=shape, size=size, size_y=size_y)
    b = size if size_y is None else size_y
    assert light.area == pytest.approx(size * b)
    n = np.array([0.0, 0.0, 1.0])
    e = nee(light, np.zeros(3), n)
    assert_mean(e, rectangle_irradiance(30.0 / (math.pi * size * b), size, b, 1.0))
    assert_same(seen(light, np.zeros(3), n), e)


@pytest.mark.parametrize("shape,size,size_y", [("DISK", 1.4, None), ("ELLIPSE", 1.6, 0.7)])
def test_elliptic_area_light_against_quadrature(shape, size, size_y):
    """Off-axis receiver, tilted normal: the irradiance integral by adaptive quadrature."""
    light = AreaLight(area_matrix(1.0, 0.5, scale=(1.0, 1.5, 1.0)), power=30.0, shape=shape,
                      size=size, size_y=size_y)
    ax, ay = size / 2, (size if size_y is None else size_y) * 1.5 / 2
    assert light.area == pytest.approx(math.pi * ax * ay)
    p = np.array([0.4, -0.3, 0.0])
    n = unit([0.3, 0.1, 1.0])
    rot = area_matrix(0.0, 0.5)[:3, :3]
    radiance = 30.0 / (math.pi * math.pi * ax * ay)

    def integrand(r, phi):
        q = np.array([0, 0, 1.0]) + rot @ np.array([ax * r * math.cos(phi), ay * r * math.sin(phi), 0.0])
        v = q - p
        d2 = v @ v
        return radiance * max(v @ n, 0.0) * v[2] / d2**2 * ax * ay * r

    exact, _ = integrate.dblquad(integrand, 0.0, 2 * math.pi, 0.0, 1.0, epsabs=1e-10, epsrel=1e-9)
    e = nee(light, p, n)
    assert_mean(e, exact)
    assert_same(seen(light, p, n), e)


def test_area_light_is_one_sided():
    light = AreaLight(area_matrix(1.0), power=30.0, size=1.0)
    above = np.array([[0.0, 0.0, 2.0]])
    w, dist, weight = light.sample(above, np.full((1, 2), 0.5))
    assert np.all(weight == 0.0)
    t, radiance = light.hit(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
    assert t[0] == pytest.approx(1.0) and radiance[0, 0] > 0
    t, radiance = light.hit(above, np.array([[0.0, 0.0, -1.0]]))
    assert np.isinf(t[0]) and radiance[0, 0] == 0.0


def test_cone_and_basis_helpers():
    rng = np.random.default_rng(3)
    n = rng.normal(size=(1000, 3))
    n[:3] = [[0, 0, 1], [0, 0, -1], [0, 0, -1 + 1e-17]]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t, b = orthonormal_basis(n)
    for x, y in ((t, b), (t, n), (b, n)):
        np.testing.assert_allclose(np.einsum("ij,ij->i", x, y), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(t, b), n, atol=1e-12)
    w = uniform_cone(n, 0.9, rng.random((1000, 2)))
    assert np.all(np.einsum("ij,ij->i", w, n) >= 0.9 - 1e-12)


@pytest.mark.parametrize("make,message", [
    (lambda: SunLight([0, 0, 0], 1.0), "direction"),
    (lambda: SunLight([0, 0, 1], -1.0), "strength"),
    (lambda: SunLight([0, 0, 1], 1.0, angle=4.0), "angle"),
    (lambda: PointLight([0, 0, np.nan], 1.0), "position"),
    (lambda: PointLight([0, 0, 0], 1.0, color=(1, -1, 1)), "color"),
    (lambda: PointLight([0, 0, 0], 1.0, radius=-0.1), "radius"),
    (lambda: SpotLight([0, 0, 0], [0, 0, -1], 1.0, spot_size=0.0), "spot_size"),
    (lambda: SpotLight([0, 0, 0], [0, 0, -1], 1.0, spot_blend=2.0), "spot_blend"),
    (lambda: AreaLight(np.eye(4), 1.0, shape="STAR"), "shape"),
    (lambda: AreaLight(np.eye(4), 1.0, size=0.0), "size"),
    (lambda: AreaLight(np.diag([1.0, 0.0, 1.0, 1.0]), 1.0), "matrix"),
])
def test_bad_light_arguments_are_named(make, message):
    with pytest.raises(ValueError, match=message):
        make()
