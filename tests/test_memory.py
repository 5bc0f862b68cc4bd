"""Secondary rays conditioned on the realization they leave (memory models)."""

import numpy as np
import pytest

from gpis_addon import GPIS, PlaneSDF, SquaredExponential, march
from gpis_addon.marching.memory import MEMORY_MODELS, START_OFFSET, RayMemory, secondary_memory
from gpis_addon.gp.sampler import OnlineSampler

N = 4000


def surface_hits(method="adaptive"):
    field = GPIS(PlaneSDF([0, 0, 1], 0.0), SquaredExponential(0.03, 0.5))
    rng = np.random.default_rng(0)
    o = np.column_stack([rng.uniform(-5, 5, N), rng.uniform(-5, 5, N), np.full(N, 2.0)])
    d = np.tile([0.3, 0.0, -1.0], (N, 1))
    res = march(field, o, d, 0.0, 10.0, method=method, seed=1, keep_memory=True)
    assert res.n_hits == N
    return field, res


def shadow_fraction(field, res, model, method="adaptive"):
    sun = np.tile(np.array([0.5, 0.2, 0.8]) / np.linalg.norm([0.5, 0.2, 0.8]), (N, 1))
    idx = np.arange(N)
    mem = secondary_memory(res, idx, sun, model)
    l = field.kernel.min_lengthscale
    # Uniform needs a grid fine enough to see the thin negative region at the start.
    shadow = march(field, res.position, sun, START_OFFSET * l, 1.0, method=method, n_steps=200, seed=2,
                   memory=mem, normals=False)
    return shadow.hit.mean()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["adaptive", "uniform"])
def test_memory_models_decide_self_shadowing(method):
    field, res = surface_hits(method)
    frac = {m: shadow_fraction(field, res, m, method) for m in MEMORY_MODELS}
    # An independent shadow ray starts inside the surface half of the time.
    se = np.sqrt(0.25 / N)
    assert abs(frac["none"] - 0.5) < 5 * se + 0.05, frac
    # Conditioned on the value and slope of the realization, it leaves it.
    assert frac["renewal+"] < 0.01 and frac["global"] < 0.01, frac
    assert frac["renewal"] < frac["none"], frac


def test_observed_values_are_reproduced_and_condition_the_next_samples():
    """A value and a derivative observed at x0 fix f and its slope at the ray origin."""
    kernel = SquaredExponential(1.0, 0.4)
    d = np.tile([0.0, 0.0, 1.0], (3, 1))
    o = np.zeros((3, 3))
    mem = RayMemory(points=np.zeros((3, 2, 3)), values=np.array([[0.3, -1.5]] * 3),
                    is_derivative=np.array([[False, True]] * 3),
                    directions=np.tile([0.0, 0.0, 1.0], (3, 2, 1)), count=np.array([2, 2, 2]))
    s = OnlineSampler(kernel, d, memory=True)
    s.observe(o, mem)
    h = 1e-4
    m0, v0, _ = s.conditional(np.zeros(3), np.zeros(3))
    m1, v1, _ = s.conditional(np.full(3, h), np.zeros(3))
    assert np.allclose(m0, 0.3) and np.all(v0 < 1e-9)
    assert np.allclose((m1 - m0) / h, -1.5, rtol=1e-3)


def test_memory_needs_kept_state():
    field = GPIS(PlaneSDF([0, 0, 1], 0.0), SquaredExponential(0.03, 0.5))
    res = march(field, np.array([[0, 0, 1.0]]), np.array([[0, 0, -1.0]]), 0, 3, seed=0)
    with pytest.raises(ValueError, match="keep_memory"):
        secondary_memory(res, [0], np.array([[0, 0, 1.0]]), "renewal")
    with pytest.raises(ValueError, match="model"):
        secondary_memory(res, [0], np.array([[0, 0, 1.0]]), "total")


def test_secondary_memory_refuses_bad_indices_and_directions():
    from gpis_addon.marching.memory import secondary_memory
    from gpis_addon.validation import ArgumentError
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), SquaredExponential(0.02, 0.5))
    o, d = np.tile([0.0, 0.0, 1.0], (4, 1)), np.tile([0.0, 0.0, -1.0], (4, 1))
    res = march(field, o, d, 0.0, 3.0, keep_memory=True)
    up = np.tile([0.0, 0.0, 1.0], (2, 1))
    for indices, directions, message in [
            (np.array([0, 7]), up, r"indices must lie in \[0, 4\)"),
            (np.array([0.0, 1.0]), up, "indices must be a 1-D array of ray indices"),
            (np.array([0, 1]), up[:1], "one row per index"),
            (np.array([0, 1]), np.zeros((2, 3)), "new_directions has zero length")]:
        with pytest.raises(ArgumentError, match=message):
            secondary_memory(res, indices, directions)
