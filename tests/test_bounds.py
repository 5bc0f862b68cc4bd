"""Constants and step rule of eq. (1)-(2) against independent computations."""

import numpy as np
import pytest
from scipy import optimize, special

from gpis_addon.gp import bounds


def test_c1_matches_the_series_value():
    assert abs(bounds.C1 - 0.793135) < 5e-7


@pytest.mark.parametrize("eta", [0.5, 1e-2, 1e-4, 1e-8, 1e-12])
@pytest.mark.parametrize("alpha", [0.0, 0.3, 2.0, 50.0])
def test_q_eta_is_the_minimum_over_kappa(eta, alpha):
    c = eta * np.sqrt(2 / np.pi)
    h = lambda k: k * (alpha + 1) + np.sqrt(2) * special.erfcinv(k * c)
    ref = optimize.minimize_scalar(h, bounds=(1e-12, 1 / c), method="bounded",
                                   options={"xatol": 1e-14}).fun
    grid = np.exp(np.linspace(np.log(1e-9), np.log(1 / c), 200_001))
    assert bounds.q_eta(eta, alpha) == pytest.approx(ref, rel=1e-9)
    assert bounds.q_eta(eta, alpha) <= h(grid).min() + 1e-9


def test_q_eta_is_vectorised_and_increasing_in_alpha():
    alpha = np.array([0.0, 0.1, 1.0, 10.0])
    q = bounds.q_eta(1e-3, alpha)
    assert q.shape == (4,) and np.all(np.diff(q) > 0)
    assert np.allclose(q, [bounds.q_eta(1e-3, a) for a in alpha])


def test_c_eta_formula():
    assert bounds.c_eta(1e-4) == pytest.approx(0.793135 + np.sqrt(-2 * np.log(1e-4)), abs=1e-6)


@pytest.mark.parametrize("eta", [0.0, 1.0, -0.1, np.nan])
def test_eta_outside_the_unit_interval_is_refused(eta):
    with pytest.raises(ValueError, match="eta"):
        bounds.c_eta(eta)
    with pytest.raises(ValueError, match="eta"):
        bounds.q_eta(eta, 1.0)


def test_step_is_the_larger_safe_step_for_either_sign():
    q, ceta = 4.0, 5.0
    sigma, sqrt_m, lip = 0.1, 0.5, 1.0
    d = bounds.step_length(np.array([0.3, -0.3, 0.01]), np.array([2.0, -2.0, 0.02]), q * sigma, lip,
                           lip + ceta * sqrt_m)
    assert d[0] == pytest.approx(max(2.0 - 0.4, 0.3 / 3.5))
    assert d[1] == pytest.approx(d[0])
    assert d[2] == pytest.approx(0.01 / 3.5)


def test_local_bound_holds_with_probability_one_minus_eta():
    """Monte Carlo on a dense grid: P(f crosses zero within D_local of f(0) > 0) <= eta."""
    from gpis_addon import SquaredExponential
    k = SquaredExponential(1.0, 1.0)
    eta = 0.05
    t = np.linspace(0, 1, 201)
    cov = k.variance * k.phi(np.abs(t[:, None] - t[None, :]))
    vals, vecs = np.linalg.eigh(cov)
    rng = np.random.default_rng(1)
    g = (vecs * np.sqrt(np.clip(vals, 0, None))) @ rng.standard_normal((201, 40000))
    f0 = np.abs(g[0])  # a plane mean with slope -1 is absorbed by Lambda: use mu = 0, Lambda -> 0
    d = f0 / (1e-12 + bounds.c_eta(eta) * 1.0)
    inside = t[:, None] <= d[None, :]
    below = np.where(inside, np.sign(g[0])[None, :] * g, np.inf).min(axis=0) < 0
    n = below.size
    assert below.mean() <= eta + 3 * np.sqrt(eta * (1 - eta) / n)
