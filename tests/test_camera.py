"""Camera model: view plane, sensor fit, shift, clip distances, jitter."""

import math

import numpy as np
import pytest

from gpis_addon.render.camera import Camera


def rotation_matrix(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                              math.cos(rz), math.sin(rz))
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def pose(rotation=(0.3, -0.2, 0.7), location=(1.0, -2.0, 0.5), scale=(1.0, 1.0, 1.0)):
    m = np.eye(4)
    m[:3, :3] = rotation_matrix(*rotation) @ np.diag(scale)
    m[:3, 3] = location
    return m


def half_angle_tangents(cam):
    """tan of the half field of view along x and y (centred camera)."""
    W, H = cam.width, cam.height
    _, d, _, _ = cam.rays([W, 0.5 * W], [0.5 * H, H])
    return d[0, 0] / -d[0, 2], d[1, 1] / -d[1, 2]


def test_size_after_percentage_truncates_like_blender():
    cam = Camera(resolution_x=1921, resolution_y=1081, resolution_percentage=50)
    assert (cam.width, cam.height) == (960, 540)
    cam = Camera(resolution_x=7, resolution_y=5, resolution_percentage=300)
    assert (cam.width, cam.height) == (21, 15)


@pytest.mark.parametrize("field, value", [
    ("lens", 0.0), ("lens", -1.0), ("sensor_width", 0.0), ("sensor_height", float("nan")),
    ("ortho_scale", -2.0), ("pixel_aspect_x", 0.0), ("pixel_aspect_y", float("inf")),
    ("resolution_x", 0), ("resolution_y", -4), ("resolution_x", 10.0),
    ("resolution_percentage", 0), ("shift_x", float("nan")), ("clip_start", -0.1),
    ("type", "PANO"), ("sensor_fit", "DIAGONAL"), ("matrix_world", np.eye(3)),
])
def test_invalid_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        Camera(**{field: value})


def test_clip_end_must_exceed_clip_start():
    with pytest.raises(ValueError, match="clip_end"):
        Camera(clip_start=2.0, clip_end=2.0)


def test_percentage_giving_zero_pixels_is_refused():
    with pytest.raises(ValueError, match="resolution_y"):
        Camera(resolution_x=100, resolution_y=1, resolution_percentage=50)


def test_degenerate_matrix_is_refused():
    m = np.eye(4)
    m[:3, 2] = 0.0
    with pytest.raises(ValueError, match="matrix_world"):
        Camera(matrix_world=m)
    m = np.eye(4)
    m[:3, 1] = m[:3, 0]
    with pytest.raises(ValueError, match="matrix_world"):
        Camera(matrix_world=m)


def test_centre_ray_looks_down_minus_z_from_the_camera():
    m = pose()
    cam = Camera(matrix_world=m, resolution_x=64, resolution_y=48)
    o, d, _, _ = cam.rays(32.0, 24.0)
    np.testing.assert_allclose(o[0], m[:3, 3], atol=1e-15)
    np.testing.assert_allclose(d[0], -m[:3, 2], atol=1e-15)


def test_directions_are_unit_and_shapes_broadcast():
    cam = Camera(matrix_world=pose(), resolution_x=10, resolution_y=6, shift_x=0.3)
    px, py = np.meshgrid(np.arange(10) + 0.5, np.arange(6) + 0.5)
    o, d, t0, t1 = cam.rays(px, py)
    assert o.shape == d.shape == (60, 3) and t0.shape == t1.shape == (60,)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-15)
    _, d2, _, _ = cam.rays(px[2, 4], py[2, 4])
    np.testing.assert_allclose(d2[0], d[2 * 10 + 4], atol=1e-15)


def test_object_scale_is_ignored():
    base = Camera(matrix_world=pose(), resolution_x=16, resolution_y=9)
    scaled = Camera(matrix_world=pose(scale=(2.0, 0.5, 3.0)), resolution_x=16, resolution_y=9)
    px, py = np.array([0.5, 7.25, 15.9]), np.array([0.1, 4.5, 8.5])
    for a, b in zip(base.rays(px, py), scaled.rays(px, py)):
        np.testing.assert_allclose(a, b, atol=1e-14)


def test_horizontal_field_of_view_uses_sensor_width():
    cam = Camera(resolution_x=64, resolution_y=48, lens=35.0, sensor_width=36.0)
    tx, ty = half_angle_tangents(cam)
    assert tx == pytest.approx(18.0 / 35.0, rel=1e-14)
    assert ty == pytest.approx(18.0 / 35.0 * 48 / 64, rel=1e-14)


def test_auto_fit_on_a_portrait_image_puts_sensor_width_on_the_height():
    cam = Camera(resolution_x=48, resolution_y=64, lens=35.0, sensor_width=36.0,
                 sensor_height=10.0)
    tx, ty = half_angle_tangents(cam)
    assert ty == pytest.approx(18.0 / 35.0, rel=1e-14)
    assert tx == pytest.approx(18.0 / 35.0 * 48 / 64, rel=1e-14)


def test_vertical_fit_uses_sensor_height_on_the_height():
    cam = Camera(resolution_x=64, resolution_y=48, lens=50.0, sensor_height=24.0,
                 sensor_fit="VERTICAL")
    tx, ty = half_angle_tangents(cam)
    assert ty == pytest.approx(12.0 / 50.0, rel=1e-14)
    assert tx == pytest.approx(12.0 / 50.0 * 64 / 48, rel=1e-14)


def test_pixel_aspect_stretches_the_frame_and_decides_auto_fit():
    # 40 x 30 pixels, each twice as tall as wide: the frame is 40 x 60, i.e. portrait.
    cam = Camera(resolution_x=40, resolution_y=30, pixel_aspect_y=2.0, lens=50.0,
                 sensor_width=36.0)
    tx, ty = half_angle_tangents(cam)
    assert ty == pytest.approx(18.0 / 50.0, rel=1e-14)
    assert tx == pytest.approx(18.0 / 50.0 * 40 / 60, rel=1e-14)


def test_shift_is_in_units_of_the_fitted_dimension():
    for res, shift in (((64, 48), (0.25, -0.1)), ((48, 64), (-0.2, 0.3))):
        cam = Camera(resolution_x=res[0], resolution_y=res[1], lens=40.0, sensor_width=32.0,
                     shift_x=shift[0], shift_y=shift[1])
        _, d, _, _ = cam.rays(0.5 * res[0], 0.5 * res[1])
        plane = d[0, :2] / -d[0, 2]
        np.testing.assert_allclose(plane, np.array(shift) * 32.0 / 40.0, rtol=1e-14)


def test_orthographic_rays_are_parallel_and_span_ortho_scale():
    m = pose()
    cam = Camera(matrix_world=m, type="ORTHO", ortho_scale=4.0, resolution_x=20,
                 resolution_y=10, shift_y=0.1)
    o, d, _, _ = cam.rays([0.0, 20.0, 10.0], [5.0, 5.0, 5.0])
    np.testing.assert_allclose(d, np.broadcast_to(-m[:3, 2], (3, 3)), atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(o[1] - o[0]), 4.0, rtol=1e-14)
    centre = m[:3, 3] + 0.1 * 4.0 * m[:3, 1]
    np.testing.assert_allclose(o[2], centre, atol=1e-14)


@pytest.mark.parametrize("kind", ["PERSP", "ORTHO"])
def test_clip_distances_land_on_the_clip_planes(kind):
    cam = Camera(matrix_world=pose(scale=(1.0, 2.0, 0.5)), type=kind, resolution_x=30,
                 resolution_y=20, shift_x=-0.4, pixel_aspect_x=1.5, clip_start=0.25,
                 clip_end=40.0)
    rng = np.random.default_rng(3)
    px, py = rng.uniform(0, 30, 50), rng.uniform(0, 20, 50)
    o, d, t0, t1 = cam.rays(px, py)
    np.testing.assert_allclose(cam.planar_depth(o + t0[:, None] * d), 0.25, rtol=1e-13)
    np.testing.assert_allclose(cam.planar_depth(o + t1[:, None] * d), 40.0, rtol=1e-13)
    if kind == "PERSP":
        assert np.all(t0 > 0.25) and np.all(t1 > 40.0)
    else:
        np.testing.assert_allclose(t0, 0.25, rtol=1e-14)


def test_planar_depth_is_not_distance():
    cam = Camera()
    p = np.array([[3.0, 4.0, -12.0], [0.0, 0.0, 5.0]])
    np.testing.assert_allclose(cam.planar_depth(p), [12.0, -5.0])


def test_pixel_samples_stay_in_their_pixel():
    cam = Camera(resolution_x=7, resolution_y=5)
    px, py = cam.pixel_samples(4, seed=11)
    assert px.shape == py.shape == (4, 5, 7)
    i = np.arange(7)[None, None, :]
    j = np.arange(5)[None, :, None]
    assert np.all((px >= i) & (px < i + 1)) and np.all((py >= j) & (py < j + 1))


def test_pixel_samples_are_deterministic_and_independent_of_batching():
    cam = Camera(resolution_x=6, resolution_y=4)
    px, py = cam.pixel_samples(5, seed=2)
    px2, py2 = cam.pixel_samples(5, seed=2)
    np.testing.assert_array_equal(px, px2)
    parts = [cam.pixel_samples(2, 2, 0), cam.pixel_samples(1, 2, 2), cam.pixel_samples(2, 2, 3)]
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), px)
    np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), py)
    other, _ = cam.pixel_samples(5, seed=3)
    assert not np.any(other == px)


def test_pixel_jitter_is_uniform():
    cam = Camera(resolution_x=50, resolution_y=40)
    px, py = cam.pixel_samples(10, seed=5)
    u = np.concatenate([(px % 1.0).ravel(), (py % 1.0).ravel()])
    n = u.size
    # Mean and variance of n uniforms: sd of the mean is sqrt(1/12n), of the
    # sample second moment about 1/2 it is sqrt(1/180n); 5 sigma bounds.
    assert abs(u.mean() - 0.5) < 5.0 * math.sqrt(1.0 / (12 * n))
    assert abs(((u - 0.5) ** 2).mean() - 1.0 / 12.0) < 5.0 * math.sqrt(1.0 / (180 * n))
    counts, _ = np.histogram(u, bins=10, range=(0.0, 1.0))
    chi2 = ((counts - n / 10) ** 2 / (n / 10)).sum()
    assert chi2 < 33.7  # 99.99th percentile of chi-square with 9 degrees of freedom
    # jitter of x and y within one sample must not be the same numbers
    assert not np.allclose(px % 1.0, py % 1.0)


def test_camera_is_immutable():
    cam = Camera()
    with pytest.raises(AttributeError):
        cam.lens = 20.0
