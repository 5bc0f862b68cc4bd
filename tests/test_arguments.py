"""Bad arguments raise ArgumentError (a ValueError) naming the argument."""

import warnings

import numpy as np
import pytest

from gpis_addon import (GPIS, BoxSDF, Exponential, Matern32, PlaneSDF, RationalQuadratic, SphereSDF,
                        SquaredExponential, march)
from gpis_addon.validation import ArgumentError

FIELD = GPIS(SphereSDF([0, 0, 0], 1.0), SquaredExponential(0.1, 0.3))
O = np.zeros((4, 3)) + [0, 0, -3]
D = np.tile([0.0, 0, 1], (4, 1))


@pytest.mark.parametrize("name,kwargs", [
    ("sigma", dict(sigma=-1.0, lengthscale=1.0)),
    ("sigma", dict(sigma=np.nan, lengthscale=1.0)),
    ("sigma", dict(sigma=0.0, lengthscale=1.0)),
    ("lengthscale", dict(sigma=1.0, lengthscale=-0.5)),
    ("lengthscale", dict(sigma=1.0, lengthscale=np.nan)),
    ("lengthscale", dict(sigma=1.0, lengthscale=[1.0, 0.0, 1.0])),
    ("lengthscale", dict(sigma=1.0, lengthscale=[1.0, 1.0])),
    ("rotation", dict(sigma=1.0, lengthscale=1.0, rotation=np.ones((3, 3)))),
])
@pytest.mark.parametrize("cls", [SquaredExponential, Matern32])
def test_kernel_parameters(cls, name, kwargs):
    with pytest.raises(ArgumentError, match=name) as raised:
        cls(**kwargs)
    assert raised.value.argument == name


def test_rq_alpha():
    with pytest.raises(ValueError, match="alpha"):
        RationalQuadratic(1.0, 1.0, alpha=-2.0)


@pytest.mark.parametrize("make,name", [
    (lambda: SphereSDF([0, 0], 1.0), "center"),
    (lambda: SphereSDF([0, 0, 0], -1.0), "radius"),
    (lambda: PlaneSDF([0, 0, 0], 0.0), "normal"),
    (lambda: PlaneSDF([0, 0, 1], np.inf), "offset"),
    (lambda: BoxSDF([0, 0, 0], [1, -1, 1]), "half_extents"),
])
def test_mean_parameters(make, name):
    with pytest.raises(ArgumentError, match=name) as raised:
        make()
    assert raised.value.argument == name


@pytest.mark.parametrize("kwargs,name", [
    (dict(eta=0.0), "eta"), (dict(eta=1.0), "eta"), (dict(eta=np.nan), "eta"), (dict(eta=-1e-3), "eta"),
    (dict(method="grid"), "method"),
    (dict(n_steps=1, method="uniform"), "n_steps"),
    (dict(n_max=1), "n_max"), (dict(n_max=-3), "n_max"),
    (dict(t_min=np.zeros(3)), "t_min"),
    (dict(t_max=np.array([1.0, np.nan, 1.0, 1.0])), "t_max"),
    (dict(n_max=10**6), "n_max"), (dict(n_max=0, max_points=10**6), "max_points"),
    (dict(floor_fraction=0.0), "floor_fraction"), (dict(floor_fraction=np.nan), "floor_fraction"),
    (dict(floor_fraction=-1.0), "floor_fraction"),
    (dict(refine_fraction=0.0), "refine_fraction"), (dict(refine_fraction=np.nan), "refine_fraction"),
    (dict(max_samples=0), "max_samples"), (dict(max_samples=-1), "max_samples"),
    (dict(seed=-1), "seed"), (dict(seed=2**70), "seed"), (dict(seed="a"), "seed"), (dict(seed=1.5), "seed"),
    (dict(segment_length=0.0, method="uniform"), "segment_length"),
    (dict(segment_length=-1.0, method="uniform"), "segment_length"),
    (dict(should_stop=True), "should_stop"),
])
def test_march_options(kwargs, name):
    with pytest.raises(ArgumentError, match=name) as raised:
        march(FIELD, O, D, **kwargs)
    assert raised.value.argument == name


def test_zero_length_direction():
    d = D.copy()
    d[2] = 0.0
    with pytest.raises(ValueError, match="directions"):
        march(FIELD, O, d)


def test_mismatched_shapes():
    with pytest.raises(ValueError, match="origins and directions"):
        march(FIELD, O, D[:3])
    with pytest.raises(ValueError, match="origins"):
        march(FIELD, np.zeros((4, 2)), D)


def test_field_type():
    with pytest.raises(ValueError, match="field"):
        march("sphere", O, D)
    with pytest.raises(ValueError, match="mean"):
        GPIS(None, SquaredExponential(1, 1))


def test_exponential_kernel_is_refused_by_adaptive_and_accepted_by_uniform():
    field = GPIS(SphereSDF([0, 0, 0], 1.0), Exponential(0.1, 0.3))
    with pytest.raises(ValueError, match="uniform"):
        march(field, O, D)
    res = march(field, O, D, method="uniform", t_max=6.0, normals=False)
    assert res.n_hits == 4


def test_the_exponential_kernel_s_field_is_named_when_adaptive_or_its_normals_are_refused():
    from gpis_addon import Camera, render_passes
    m = np.eye(4)
    m[2, 3] = 4.0
    camera = Camera(matrix_world=m, resolution_x=8, resolution_y=8, clip_start=0.1, clip_end=100.0)
    fields = [FIELD, GPIS(SphereSDF([0, 0, 0], 1.0), Exponential(0.1, 0.3))]
    with pytest.raises(ArgumentError, match=r"fields\[1\]: kernel exponential .* render Alpha and Depth"):
        render_passes(fields, camera, samples=1, method="uniform", n_steps=8)
    for passes in (("Alpha", "Depth"), ("Alpha", "Normal")):
        with pytest.raises(ArgumentError, match=r"fields\[1\]: kernel exponential .* use method='uniform'"):
            render_passes(fields, camera, samples=1, method="adaptive", passes=passes)
    result = render_passes(fields, camera, samples=1, method="uniform", n_steps=8, passes=("Alpha", "Depth"),
                           march_options=dict(segment_length=1.0))
    assert set(result.passes) == {"Alpha", "Depth"}


def test_a_one_segment_grid_of_a_kernel_without_a_band_is_refused_when_it_cannot_resolve_it():
    field = GPIS(SphereSDF([0, 0, 0], 1.0), Exponential(0.1, 0.3))
    # 1000 units in 32 points: about 100 lengthscales between points.
    with pytest.raises(ArgumentError, match=r"no band .* lengthscales between points.*segment_length"):
        march(field, O, D, method="uniform", t_max=1000.0, normals=False)
    res = march(field, O, D, method="uniform", t_max=1000.0, normals=False, segment_length=1.0)
    assert res.n_hits == 4 and np.all(np.abs(res.t - 2.0) < 0.5)


def test_normals_of_the_exponential_kernel_are_refused_before_marching_without_a_warning():
    field = GPIS(SphereSDF([0, 0, 0], 1.0), Exponential(0.1, 0.3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for kw in (dict(normals=True), dict(normals=False, keep_memory=True)):
            with pytest.raises(ArgumentError, match="non-differentiable paths: they have no normals"):
                march(field, O, D, method="uniform", t_max=6.0, **kw)


@pytest.mark.parametrize("band_clip", [True, False])
def test_a_segment_length_that_would_take_too_many_samples_is_refused(band_clip):
    field = GPIS(SphereSDF([0, 0, 0], 1.0), SquaredExponential(0.1, 0.1))
    o, d = np.array([[0.0, 0.0, -3.0]]), np.array([[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"segment_length 1e-06 cuts a ray into \d+ segments of 8 points"):
        march(field, o, d, 0.0, 6.0, method="uniform", n_steps=8, segment_length=1e-6,
              band_clip=band_clip)
    assert march(field, o, d, 0.0, 6.0, method="uniform", n_steps=8, segment_length=1e-3,
                 band_clip=band_clip).n_rays == 1


@pytest.mark.parametrize("origins", [O + 1j, np.full((4, 3), "a")])
def test_non_real_origins_are_refused(origins):
    with pytest.raises(ArgumentError, match="origins must hold real numbers"):
        march(FIELD, origins, D)


def test_huge_and_tiny_directions_are_normalised():
    base = march(FIELD, O, D, seed=3)
    for scale in (1e300, 1e-300):
        res = march(FIELD, O, D * scale, seed=3)
        assert np.array_equal(res.t, base.t) and res.n_hits == base.n_hits


def test_a_kernel_without_derivatives_marches_a_mesh_mean_with_uniform():
    """Its band is unbounded (no long-range bound), so nothing is clipped; the
    mesh's band box used to refuse the infinite width."""
    from gpis_addon import MeshSDF
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    t = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    field = GPIS(MeshSDF(v, t, resolution=24), Exponential(0.05, 0.3))
    o = np.tile([0.2, 0.2, -3.0], (50, 1))
    res = march(field, o, np.tile([0.0, 0.0, 1.0], (50, 1)), 0.0, 6.0, method="uniform", normals=False)
    assert res.n_hits == 50 and np.all((res.t > 2.5) & (res.t < 3.3))


def test_command_line_integers_are_named_as_integers(capsys):
    import argparse
    from gpis_addon.validation import int_at_least
    parser = argparse.ArgumentParser(prog="p")
    parser.add_argument("--rays", type=int_at_least(1))
    for text, message in (("abc", "invalid integer value: 'abc'"), ("0", "must be an integer >= 1, got 0")):
        with pytest.raises(SystemExit):
            parser.parse_args(["--rays", text])
        assert message in capsys.readouterr().err


def test_the_benchmark_refuses_only_long_chord_without_its_rays(capsys):
    from gpis_addon import bench
    with pytest.raises(SystemExit):
        bench.main(["--only-long-chord"])
    assert "--only-long-chord needs --long-chord RAYS" in capsys.readouterr().err
