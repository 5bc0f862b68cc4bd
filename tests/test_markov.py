"""The exact state-space sampler of Matern 3/2 and 5/2 along rays.

References are built here from the kernels' closed forms, independently of
``gpis_addon.gp.markov``: the joint covariance of values and derivatives on
a line, ``Cov(g^(i)(s), g^(j)(t)) = (-1)^j k^(i+j)(s - t)``, conditioned
densely (in 50-digit decimal arithmetic where short steps make float64
cancel). Statistical checks whiten the draws with the reference moments:
``u = L_ref^{-1} (s - m_ref)`` must be standard normal, so every mean lies
within ``Z / sqrt(n)`` and every covariance entry within
``Z sqrt((1 + delta_ij) / n)`` (``Z = 5``: all comparisons of the file stay
well below one expected false alarm).
"""

from decimal import Decimal, getcontext
from fractions import Fraction

import numpy as np
import pytest

from gpis_addon import GPIS, Matern32, Matern52, PlaneSDF, SphereSDF, SquaredExponential, march
from gpis_addon.gp import markov
from gpis_addon.marching import bracket
from gpis_addon.marching.march import _MarkovHitRecorder
from gpis_addon.marching.memory import RayMemory, secondary_memory
from gpis_addon.gp.reference import dense_first_hits
from tests.test_march_law import MISS, N_RAYS, N_REF, band, case, ks_pvalue

Z = 5.0
ALPHA = 1e-3
getcontext().prec = 50

P0 = {2: [Fraction(1), Fraction(1)], 3: [Fraction(1), Fraction(1), Fraction(1, 3)]}
ROT = np.linalg.qr(np.random.default_rng(5).normal(size=(3, 3)))[0]


def kappa_polys(order, n):
    """``kappa^(m)(x) = e^{-x} p_m(x)`` for the Matern correlation in ``x = lambda tau``."""
    polys = [P0[order]]
    for _ in range(n):
        c = polys[-1]
        deriv = [k * c[k] for k in range(1, len(c))] + [Fraction(0)]
        polys.append([a - b for a, b in zip(deriv, c)])
    return polys


def kappa_deriv(order, m, x, exact=False):
    """``kappa^(m)(|x|) sign(x)^m`` (the correlation is even), float or Decimal."""
    c = kappa_polys(order, m)[m]
    if exact:
        xd = abs(Decimal(repr(float(x))))
        acc = Decimal(0)
        for q in reversed(c):
            acc = acc * xd + Decimal(q.numerator) / Decimal(q.denominator)
        val = acc * (-xd).exp()
        return val if (x >= 0 or m % 2 == 0) else -val
    ax = abs(x)
    val = sum(float(q) * ax**k for k, q in enumerate(c)) * np.exp(-ax)
    return val if (x >= 0 or m % 2 == 0) else -val


def joint_state_cov(order, times, exact=False):
    """Covariance of the scaled states ``s_i = g^(i) / (sigma lambda^i)`` at ``times`` (in ``x``)."""
    p = order
    n = len(times)
    cov = [[None] * (n * p) for _ in range(n * p)]
    for a, ta in enumerate(times):
        for b, tb in enumerate(times):
            for i in range(p):
                for j in range(p):
                    v = kappa_deriv(order, i + j, ta - tb, exact)
                    cov[a * p + i][b * p + j] = v * (-1) ** j
    return cov


def dec_solve(m, b):
    """``m^{-1} b`` in Decimal (Gauss-Jordan, partial pivoting); ``b`` a list of columns."""
    n = len(m)
    aug = [list(m[i]) + [col[i] for col in b] for i in range(n)]
    for c in range(n):
        piv = max(range(c, n), key=lambda r: abs(aug[r][c]))
        aug[c], aug[piv] = aug[piv], aug[c]
        inv = 1 / aug[c][c]
        aug[c] = [v * inv for v in aug[c]]
        for r in range(n):
            if r != c:
                f = aug[r][c]
                if f:
                    aug[r] = [v - f * w for v, w in zip(aug[r], aug[c])]
    return [[aug[i][n + k] for i in range(n)] for k in range(len(b))]


def conditional(cov, target, given, values, exact=True):
    """Mean and covariance of components ``target`` given ``given = values`` (Decimal or float)."""
    if exact:
        s_gg = [[cov[i][j] for j in given] for i in given]
        cols = [[cov[i][t] for i in given] for t in target]
        w = dec_solve(s_gg, cols)
        vals = [Decimal(repr(float(v))) for v in values]
        mean = [float(sum(wk[i] * vals[i] for i in range(len(given)))) for wk in w]
        c = [[float(cov[ta][tb] - sum(w[a][i] * cov[given[i]][tb] for i in range(len(given))))
              for tb in target] for a, ta in enumerate(target)]
        return np.array(mean), np.array(c)
    cov = np.array(cov, dtype=float)
    s_gg = cov[np.ix_(given, given)]
    s_tg = cov[np.ix_(target, given)]
    w = np.linalg.solve(s_gg, s_tg.T).T
    return w @ values, cov[np.ix_(target, target)] - w @ s_tg.T


def assert_standard_normal(u, what):
    """``u`` (k, n) whitened draws: mean 0 and identity covariance within Z standard errors."""
    k, n = u.shape
    mean = u.mean(axis=1)
    assert np.all(np.abs(mean) < Z / np.sqrt(n)), f"{what}: whitened means {mean}"
    c = np.cov(u)
    tol = Z * np.sqrt((1.0 + np.eye(k)) / n)
    assert np.all(np.abs(c - np.eye(k)) < tol), f"{what}: whitened covariance\n{c}"


def whiten(s, mean, cov):
    return np.linalg.solve(np.linalg.cholesky(cov), s - mean[:, None])


@pytest.mark.parametrize("kernel_cls,order", [(Matern32, 2), (Matern52, 3)])
def test_correlation_is_the_kernel_profile(kernel_cls, order):
    """The references' ``kappa`` is the kernel's ``phi`` in ``x = sqrt(2 nu) r``."""
    kernel = kernel_cls(1.0, 1.0)
    r = np.linspace(0.0, 20.0, 41)
    x = np.sqrt(2.0 * (order - 0.5)) * r
    assert np.allclose([kappa_deriv(order, 0, v) for v in x], kernel.phi(r), rtol=1e-13, atol=0)


STEPS = [0.0, 1e-7, 1e-4, 0.02, 0.0999, 0.1, 0.3, 1.0, 4.0, 40.0, 350.0]


@pytest.mark.parametrize("order", [2, 3])
def test_transition_and_noise_match_the_exact_conditional(order):
    """``A = K(x) P^-1`` and ``Q = P - K P^-1 K^T`` entrywise to 1e-9 relative precision,
    from zero-length steps to steps of 150 lengthscales, each step alone and
    beside the others."""
    model = markov.MODELS[{2: "matern32", 3: "matern52"}[order]]
    x = np.array(STEPS)
    A, Q = model.transition(x), model.noise(x)
    for k, xk in enumerate(STEPS):
        cov = joint_state_cov(order, [xk, 0.0], exact=True)
        p = order
        a_ref = dec_solve([[cov[p + i][p + j] for j in range(p)] for i in range(p)],
                          [[cov[m][p + i] for i in range(p)] for m in range(p)])
        a_ref = np.array([[float(v) for v in col] for col in a_ref])
        _, q_ref = conditional(cov, list(range(p)), list(range(p, 2 * p)), np.zeros(p))
        assert np.allclose(A[:, :, k], a_ref, rtol=1e-12, atol=1e-15), (xk, A[:, :, k], a_ref)
        scale = np.sqrt(np.outer(np.diag(q_ref), np.diag(q_ref)))
        # Alone, a short step's series is summed to fewer terms.
        for q in (Q[:, :, k], model.noise(np.array([xk]))[:, :, 0]):
            err = np.abs(q - q_ref)
            assert np.all(err <= 1e-9 * scale + 1e-300), (xk, q, q_ref)


@pytest.mark.parametrize("kernel", [Matern32(0.7, 0.3), Matern52(0.4, [0.2, 0.5, 0.9], rotation=ROT)])
def test_forward_draws_have_the_kernel_covariance(kernel):
    """Joint law of ``(g, g', [g''])`` at ``t`` and ``t + D`` for short, medium and very long steps.

    In kernel units the covariance entries are ``k``, ``-k'``, ``k''``, ...
    at lag ``D``; the draws are also whitened with the exact transition so
    that steps where the noise is far below sigma are tested as sharply
    (down to ``x = 1e-3``, where it is ~1e-8 sigma).
    """
    model = markov.model_for(kernel)
    p = model.order
    d = np.array([0.3, -0.5, 0.81])
    d /= np.linalg.norm(d)
    lam = float(model.rate(kernel.direction_scale(d)))
    rng = np.random.default_rng(7)
    n = 60_000
    units = kernel.sigma * lam ** np.arange(p)
    for step in [1e-6 / lam, 1e-3 / lam, 0.03 / lam, 0.7 / lam, 2.5 / lam, 150.0 * np.sqrt(2 * model.nu) / lam]:
        x = np.full(n, lam * step)
        s0 = markov.stationary_draw(model, rng.standard_normal((p, n)))
        s1, clamped = markov.forward_draw(model, s0, x, rng.standard_normal((p, n)))
        assert not np.any(clamped)
        g = np.concatenate([s0 * units[:, None], s1 * units[:, None]])
        cov = np.array(joint_state_cov(p, [0.0, lam * step]), dtype=float)
        cov_units = cov * np.outer(np.tile(units, 2), np.tile(units, 2))
        emp = np.cov(g)
        se = np.sqrt((np.outer(np.diag(cov_units), np.diag(cov_units)) + cov_units**2) / n)
        assert np.all(np.abs(emp - cov_units) < Z * se), (step, emp, cov_units)
        if lam * step < 1e-4:
            # The innovation is below the rounding of the values themselves
            # (5e-16 sigma at x = 1e-6 for 5/2): only the joint law above is
            # observable; the noise there is checked entrywise in
            # test_transition_and_noise_match_the_exact_conditional.
            continue
        exact = joint_state_cov(p, [lam * step, 0.0], exact=True)
        # Whitened innovation: the conditional law of s1 given s0, per draw.
        given = list(range(p, 2 * p))
        mean_w = dec_solve([[exact[i][j] for j in given] for i in given], [[exact[t][i] for i in given] for t in range(p)])
        w = np.array([[float(v) for v in col] for col in mean_w])
        _, q_ref = conditional(exact, list(range(p)), given, np.zeros(p))
        u = whiten(s1 - w @ s0, np.zeros(p), q_ref)
        assert_standard_normal(u, f"innovation at D = {step:.3g}")


BRIDGES = [(0.5, 0.5), (0.01, 0.99), (0.99, 0.01), (1e-4, 2e-3), (3e-3, 1e-5), (2.0, 7.0), (40.0, 0.3)]


@pytest.mark.parametrize("order", [2, 3])
def test_bridge_draws_have_the_exact_conditional_moments(order):
    model = markov.MODELS[{2: "matern32", 3: "matern52"}[order]]
    p = order
    rng = np.random.default_rng(11)
    n = 50_000
    for x1, x2 in BRIDGES:
        exact = joint_state_cov(p, [x1, 0.0, x1 + x2], exact=True)
        # Fixed end states drawn from their joint law: s_a stationary, then s_b | s_a.
        s_a0 = np.linalg.cholesky(np.array(joint_state_cov(p, [0.0]), dtype=float)) @ rng.standard_normal(p)
        m_b, c_b = conditional(exact, list(range(2 * p, 3 * p)), list(range(p, 2 * p)), s_a0)
        sa_sb = np.concatenate([s_a0, m_b + np.linalg.cholesky(c_b) @ rng.standard_normal(p)])
        s_a = np.repeat(sa_sb[:p, None], n, axis=1)
        s_b = np.repeat(sa_sb[p:, None], n, axis=1)
        mean, cov = conditional(exact, list(range(p)), list(range(p, 3 * p)), sa_sb)
        # Legs from the step table where they are on its grid, and computed.
        for tabled in (True, False):
            s, clamped = bridge(model, s_a, s_b, np.full(n, x1), np.full(n, x2), rng.standard_normal((p, n)),
                                tabled)
            assert not np.any(clamped) and np.all(np.isfinite(s))
            assert_standard_normal(whiten(s, mean, cov), f"bridge ({x1}, {x2}), table {tabled}")


def bridge(model, s_a, s_b, x1, x2, z, tabled=False):
    """A bridge draw with legs from the step table where they are grid points
    (``tabled``), or all computed."""
    table = markov.TABLES[{2: "matern32", 3: "matern52"}[model.order]]
    index = table.index if tabled else (lambda x: np.full(x.shape, -1))
    return markov.table_bridge_draw(model, table, s_a, s_b, index(x1), x1, index(x2), x2, z)


@pytest.mark.parametrize("name", ["matern32", "matern52"])
def test_a_steps_matrices_do_not_depend_on_the_other_steps_of_the_call(name):
    """Bit for bit, so that a ray's draws do not depend on the rays beside it."""
    model = markov.MODELS[name]
    x = np.concatenate([np.exp(np.random.default_rng(8).uniform(np.log(1e-7), np.log(0.2), 400)),
                        [0.009813354454675237, 0.0999, 0.1, 3.0]])
    together_a, together_q = model.step(x)
    for k in range(x.size):
        alone_a, alone_q = model.step(x[k:k + 1])
        assert np.array_equal(alone_a[:, :, 0], together_a[:, :, k])
        for row_alone, row_together in zip(alone_q, together_q):
            for alone, together in zip(row_alone, row_together):
                assert alone[0] == together[k], (x[k], alone[0], together[k])


@pytest.mark.parametrize("name", ["matern32", "matern52"])
def test_the_step_table_rounds_steps_down_to_its_grid(name):
    table = markov.TABLES[name]
    rng = np.random.default_rng(3)
    x = np.concatenate([np.exp(rng.uniform(np.log(1e-8), np.log(1e4), 20_000)), table.x,
                        np.nextafter(table.x, 0.0), [0.0, markov.TABLE_LOW, 2 * markov.TABLE_HIGH]])
    k = markov.StepTable.below(table, x)
    on = k >= 0
    assert np.all(table.x[k[on]] <= x[on])
    above = np.append(table.x, np.inf)[k[on] + 1]
    assert np.all(x[on] < above)
    assert np.all(k[x < markov.TABLE_LOW] == -1) and k[-1] == -1
    assert np.all(on[(x >= markov.TABLE_LOW) & (x <= table.x[-1])])
    assert np.array_equal(markov.StepTable.below(table, table.x), np.arange(table.x.size))


@pytest.mark.parametrize("name", ["matern32", "matern52"])
def test_table_draws_equal_the_direct_draws_bit_for_bit(name):
    model, table = markov.MODELS[name], markov.TABLES[name]
    p = model.order
    rng = np.random.default_rng(4)
    n = 600
    k = rng.integers(0, table.x.size, n)
    k[::5] = -1
    x = np.where(k >= 0, table.x[np.maximum(k, 0)], rng.uniform(1e-9, 50.0, n))
    s, s_b, z = (rng.standard_normal((p, n)) for _ in range(3))
    direct = markov.forward_draw(model, s, x, z)
    tabled = markov.table_draw(model, table, s, k, x, z)
    assert np.array_equal(direct[0], tabled[0]) and np.array_equal(direct[1], tabled[1])
    k2 = rng.integers(0, table.x.size, n)
    k2[::3] = -1
    x2 = np.where(k2 >= 0, table.x[np.maximum(k2, 0)], rng.uniform(1e-9, 5.0, n))
    direct = bridge(model, s, s_b, x, x2, z)
    for rows in (slice(None), k >= 0, (k >= 0) & (k2 >= 0), (k < 0) & (k2 < 0)):
        tabled = markov.table_bridge_draw(model, table, s[:, rows], s_b[:, rows], k[rows], x[rows], k2[rows],
                                          x2[rows], z[:, rows])
        assert np.array_equal(direct[0][:, rows], tabled[0]) and np.array_equal(direct[1][rows], tabled[1])


@pytest.mark.parametrize("order,k", [(2, 1), (3, 1), (3, 2)])
def test_start_states_are_conditioned_on_the_known_components(order, k):
    model = markov.MODELS[{2: "matern32", 3: "matern52"}[order]]
    n = 100_000
    known = np.array([0.8, -0.4])[:k]
    rng = np.random.default_rng(3)
    s = markov.start_draw(model, np.repeat(known[:, None], n, axis=1), rng.standard_normal((order - k, n)))
    assert np.all(s[:k] == known[:, None])
    cov = joint_state_cov(order, [0.0])
    mean, c = conditional(cov, list(range(k, order)), list(range(k)), known, exact=False)
    assert_standard_normal(whiten(s[k:], mean, c), "start state")


@pytest.mark.parametrize("kernel", [Matern32(0.5, 0.4), Matern52(0.7, [0.3, 0.6, 0.9], rotation=ROT)])
def test_normals_have_the_conditional_gradient_moments(kernel):
    """``grad g(x*)`` given the bracketing states: bridge to ``t*``, then the
    along-ray derivative plus the independent part ``xi``, against the dense
    conditional law of the gradient given both states.

    Analytic covariances: ``Cov(grad g(x*)) = sigma^2 c_0 A`` and
    ``Cov(grad g(x*), g^(j)(x* + tau d)) = -(A d / a) k_d^(j+1)(tau)``
    (``j`` derivatives along ``d`` of ``sigma^2 phi'(r)/r A (x* - y)``).
    """
    model = markov.model_for(kernel)
    p = model.order
    d = np.array([0.3, -0.5, 0.81])
    d /= np.linalg.norm(d)
    a = float(kernel.direction_scale(d))
    lam = float(model.rate(a))
    t_lo, t_hit, t_hi = 0.0, 0.07, 0.16
    sig = kernel.sigma
    units = sig * lam ** np.arange(p)
    # Joint of (s(t_lo), s(t_hi)) and of the gradient at t_hit, in kernel units.
    x_lo, x_hi = lam * (t_lo - t_hit), lam * (t_hi - t_hit)
    s_cov = np.array(joint_state_cov(p, [x_lo, x_hi]), dtype=float)
    b = kernel.precision @ d
    cross = np.zeros((3, 2 * p))
    for e, xe in enumerate([x_lo, x_hi]):
        for j in range(p):
            # k_d^(j+1)(tau) = sigma^2 lambda^(j+1) kappa^(j+1)(lambda tau); s_j = g^(j) / (sigma lambda^j).
            kd = sig**2 * lam ** (j + 1) * kappa_deriv(p, j + 1, xe)
            cross[:, e * p + j] = -(b / a) * kd / units[j]
    g_cov = kernel.gradient_covariance()
    rng = np.random.default_rng(2)
    states = np.linalg.cholesky(s_cov) @ rng.standard_normal(2 * p)
    w = np.linalg.solve(s_cov, cross.T).T
    mean, cov = w @ states, g_cov - w @ cross.T
    n = 200_000
    s_hit, clamped = bridge(model, np.repeat(states[:p, None], n, axis=1), np.repeat(states[p:, None], n, axis=1),
                            np.full(n, lam * (t_hit - t_lo)), np.full(n, lam * (t_hi - t_hit)),
                            rng.standard_normal((p, n)))
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), kernel)
    dd = np.tile(d, (n, 1))
    rec = _MarkovHitRecorder(field, np.zeros((n, 3)), dd, lambda rows: rng.standard_normal((rows.size, 3)),
                             True, None, 0)
    rec(np.arange(n), sig * lam * s_hit[1], None, None)
    assert_standard_normal(whiten(rec.gp_gradient.T, mean, cov), "gradient")


# First-hit laws through ``march``: the state-space path against dense exact references.

MATERN = {"matern32": Matern32, "matern52": Matern52}
LAW_REGIMES = {"surface": (0.01, 0.3), "medium": (0.15, 0.25), "volumetric": (0.1, 0.1)}
_LAW_REFS = {}


def law_reference(kname, regime, mean_name):
    key = (kname, regime, mean_name)
    if key not in _LAW_REFS:
        kernel = MATERN[kname](*LAW_REGIMES[regime])
        _, _, _, _, (ta, tb), mu = case(mean_name, kernel)
        _LAW_REFS[key] = dense_first_hits(kernel, mu, ta, tb, kernel.lengthscale[0] / 50.0, N_REF, seed=17)
    return _LAW_REFS[key]


def march_case(kernel, mean_name, seed=23, **kw):
    mean, o, d, (t0, t1), _, _ = case(mean_name, kernel)
    res = march(GPIS(mean, kernel), np.tile(o, (N_RAYS, 1)), np.tile(d, (N_RAYS, 1)), t0, t1,
                seed=seed, normals=False, **kw)
    assert res.sampler == "markov"
    return res


@pytest.mark.parametrize("mean_name", ["plane", "sphere"])
@pytest.mark.parametrize("regime", list(LAW_REGIMES))
@pytest.mark.parametrize("kname", list(MATERN))
def test_markov_march_matches_dense_reference(kname, regime, mean_name):
    kernel = MATERN[kname](*LAW_REGIMES[regime])
    ref = law_reference(kname, regime, mean_name)
    res = march_case(kernel, mean_name, eta=1e-3)
    assert res.n_pruned == 0
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}; hit rate {res.hit.mean():.3f} vs {np.isfinite(ref).mean():.3f}"


@pytest.mark.parametrize("kname", list(MATERN))
def test_markov_march_on_grazing_rays_matches_dense_reference(kname):
    """Rays passing 0.1 outside a unit sphere through a volumetric band."""
    kernel = MATERN[kname](0.1, 0.1)
    impact = 1.1
    mu = lambda t: np.sqrt(impact**2 + (t - 3.0) ** 2) - 1.0
    ref = dense_first_hits(kernel, mu, 1.0, 5.0, kernel.lengthscale[0] / 50.0, N_REF, seed=3)
    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), kernel)
    res = march(field, np.tile([impact, 0.0, -3.0], (N_RAYS, 1)), np.tile([0.0, 0.0, 1.0], (N_RAYS, 1)),
                0.0, 6.0, seed=1, normals=False)
    assert res.sampler == "markov"
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}: hit probability {res.hit.mean():.3f} vs {np.isfinite(ref).mean():.3f}"


def long_chord(kernel, chord_lengthscales=120.0):
    """A plane crossed at a shallow angle: ~``chord_lengthscales`` lengthscales inside the band."""
    b = band(kernel)
    l = kernel.lengthscale[0]
    s = 2.0 * b / (chord_lengthscales * l)
    h0 = b + 0.05
    direction = np.array([np.sqrt(1.0 - s * s), 0.0, -s])
    t_end = (h0 + b) / s
    return np.array([0.0, 0.0, h0]), direction, (h0 - b) / s, t_end, (lambda t: h0 - s * t)


@pytest.mark.slow
@pytest.mark.parametrize("kname", list(MATERN))
def test_markov_march_on_long_chords_matches_dense_reference(kname):
    """Fine fuzz (sigma 0.05, l 0.02) crossed over ~120 lengthscales: the
    regime where a conditioning window would have to be pruned."""
    kernel = MATERN[kname](0.05, 0.02)
    o, d, t_in, t_end, mu = long_chord(kernel)
    ref = dense_first_hits(kernel, mu, t_in, t_end, kernel.lengthscale[0] / 25.0, N_REF, seed=9)
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), kernel)
    res = march(field, np.tile(o, (N_RAYS, 1)), np.tile(d, (N_RAYS, 1)), 0.0, t_end, seed=4,
                eta=1e-3, normals=False)
    assert res.sampler == "markov" and res.n_truncated == 0
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}: hit probability {res.hit.mean():.3f} vs {np.isfinite(ref).mean():.3f}"


def dense_conditional_first_hits(kernel, mu, t_a, t_b, spacing, y0, y1, n_draws, seed):
    """Dense reference for a ray ``o + t d`` whose GP is known at ``t = 0``:
    ``g(0) = y0`` and, unless ``y1`` is None, ``g'(0) = y1``.

    ``Cov(g(t), g(0)) = k_d(t)``, ``Cov(g(t), g'(0)) = k_d'(-t) = -k_d'(t)`` with
    ``k_d'(tau) = sigma^2 a tau (phi'/r)(|tau| sqrt(a))``, ``Var g'(0) = sigma^2 c_0 a``.
    """
    a = 1.0 / kernel.lengthscale[0] ** 2
    n = int(np.ceil((t_b - t_a) / spacing)) + 1
    t = np.linspace(t_a, t_b, n)
    cov = kernel.variance * kernel.phi(np.abs(t[:, None] - t[None, :]) * np.sqrt(a))
    cross = [kernel.variance * kernel.phi(t * np.sqrt(a))]
    obs_cov = [[kernel.variance]]
    values = [y0]
    if y1 is not None:
        cross.append(-kernel.variance * a * t * kernel.dphi_over_r(t * np.sqrt(a)))
        obs_cov = [[kernel.variance, 0.0], [0.0, kernel.variance * kernel.curvature * a]]
        values.append(y1)
    cross = np.array(cross).T
    w = np.linalg.solve(np.array(obs_cov), cross.T).T
    mean = mu(t) + w @ np.array(values)
    vals, vecs = np.linalg.eigh(cov - w @ cross.T)
    factor = vecs * np.sqrt(np.maximum(vals, 0.0))
    f = mean[:, None] + factor @ np.random.default_rng(seed).standard_normal((n, n_draws))
    sign = np.signbit(f)
    change = sign[1:] != sign[:-1]
    k = np.argmax(change, axis=0)
    cols = np.arange(n_draws)
    fa, fb = f[k, cols], f[k + 1, cols]
    return np.where(change.any(axis=0), t[k] + fa / (fa - fb) * (t[k + 1] - t[k]), np.inf)


@pytest.mark.parametrize("model", ["renewal", "renewal+"])
@pytest.mark.parametrize("kname", list(MATERN))
def test_markov_march_from_memory_matches_dense_conditional_reference(kname, model):
    """A ray leaving a known point: ``f(0) = 0.02`` and, for renewal+, the slope ``g'(0) = 0.5``."""
    kernel = MATERN[kname](0.1, 0.1)
    h0, y0, y1 = 0.1, -0.08, (0.5 if model == "renewal+" else None)
    o, d = np.array([0.0, 0.0, h0]), np.array([0.0, 0.0, -1.0])
    mu = lambda t: h0 - t
    t_min, t_end = 1e-3 * kernel.lengthscale[0], h0 + band(kernel) + 0.05
    ref = dense_conditional_first_hits(kernel, mu, t_min, t_end, kernel.lengthscale[0] / 50.0,
                                       y0, y1, N_REF, seed=5)
    count = 2 if y1 is not None else 1
    memory = RayMemory(np.tile(o, (N_RAYS, 2, 1)), np.tile([y0, y1 or 0.0], (N_RAYS, 1)),
                       np.tile([False, True], (N_RAYS, 1)), np.tile([np.zeros(3), d], (N_RAYS, 1, 1)),
                       np.full(N_RAYS, count))
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), kernel)
    res = march(field, np.tile(o, (N_RAYS, 1)), np.tile(d, (N_RAYS, 1)), t_min, t_end, seed=8,
                normals=False, memory=memory)
    assert res.sampler == "markov"
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}: hit probability {res.hit.mean():.3f} vs {np.isfinite(ref).mean():.3f}"
    # The memory matters: the unconditioned law differs.
    free = march(field, np.tile(o, (N_RAYS, 1)), np.tile(d, (N_RAYS, 1)), t_min, t_end, seed=8, normals=False)
    assert ks_pvalue(free.t, ref) < ALPHA


def test_dispatch_global_memory_and_other_kernels_use_the_cholesky_sampler():
    rng = np.random.default_rng(0)
    o = rng.normal(size=(400, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-0.3, 0.3, size=(400, 3)) - o
    sphere = SphereSDF([0.0, 0.0, 0.0], 1.0)
    matern = GPIS(sphere, Matern52(0.05, 0.3))
    first = march(matern, o, d, seed=1, keep_memory=True)
    assert first.sampler == "markov" and first.n_hits == 400
    assert np.all(first.memory.count > 0)
    hits = np.flatnonzero(first.hit)
    new_d = first.normal[hits]
    for model, expected in [("renewal", "markov"), ("renewal+", "markov"), ("global", "cholesky")]:
        mem = secondary_memory(first, hits, new_d, model)
        res = march(matern, first.position[hits], new_d, 1e-3 * 0.3, 2.0, seed=2, memory=mem)
        assert res.sampler == expected, model
        assert np.all(np.isfinite(res.normal))
    assert march(matern, o, d, seed=1, markov=False).sampler == "cholesky"
    assert march(GPIS(sphere, SquaredExponential(0.05, 0.3)), o, d, seed=1).sampler == "cholesky"
    assert march(matern, o, d, seed=1, method="uniform").sampler == "grid"


def test_markov_march_with_an_anisotropic_kernel_matches_dense_reference():
    """A rotated anisotropic Matern 5/2: the ray sees the 1-D Matern with ``l_d = 1 / sqrt(d^T A d)``."""
    kernel = Matern52(0.1, [0.06, 0.12, 0.25], rotation=ROT)
    mean, o, d, (t0, t1), (ta, tb), mu = case("sphere", Matern52(0.1, 0.06))
    a = float(kernel.direction_scale(d))
    ref = dense_first_hits(kernel, mu, ta - 0.3, tb, 1.0 / (50.0 * np.sqrt(a)), N_REF, seed=21, a=a)
    res = march(GPIS(mean, kernel), np.tile(o, (N_RAYS, 1)), np.tile(d, (N_RAYS, 1)), t0, t1,
                seed=6, normals=False)
    assert res.sampler == "markov"
    p = ks_pvalue(res.t, ref)
    assert p > ALPHA, f"KS p-value {p:.2e}; hit rate {res.hit.mean():.3f} vs {np.isfinite(ref).mean():.3f}"


@pytest.mark.parametrize("kernel", [Matern32(0.1, 0.3), Matern52(0.1, 0.3)], ids=["matern32", "matern52"])
def test_global_memory_of_a_state_space_hit_holds_its_point_once(kernel):
    """A state-space hit is a bracket end whose value was drawn and kept. Memory
    records the hit as ``f = 0`` there, so the drawn value at the same point
    is left out: with both, ``global`` memory held two values at one point (a
    duplicate observation that contradicts itself), and secondary rays started
    from the drawn side, half of them just past the surface."""
    n = 4000
    rng = np.random.default_rng(5)
    o = np.column_stack([rng.uniform(-1.0, 1.0, (n, 2)), np.full(n, 2.0)])
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    first = march(GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), kernel), o, d, seed=3, keep_memory=True)
    assert first.sampler == "markov" and first.n_hits > 0.9 * n
    rows = np.flatnonzero(first.hit)
    glob = secondary_memory(first, rows, first.normal[rows], "global")
    values = ~glob.is_derivative & (np.arange(glob.size)[None, :] < glob.count[:, None])
    gap = np.linalg.norm(glob.points - first.position[rows][:, None, :], axis=2)
    # The hit's own observation (f = 0) is the one value slot at distance 0.
    at_hit = np.count_nonzero(values & (gap == 0.0), axis=1)
    assert np.all(at_hit == 1), np.bincount(at_hit)


def test_each_secondary_ray_gets_the_sampler_its_own_memory_allows():
    """``markov_startable`` decides per ray, and a shaded stage groups rays by it: a
    ray that carries no memory on an object, or on-ray (renewal+) memory, keeps the
    state-space sampler there, whatever memory the other rays of its run carry."""
    from gpis_addon.marching.markov import markov_startable
    from gpis_addon.render.integrator import Shading, _padded_memory, _Source, _Tracer
    from gpis_addon.render.materials import Material

    rng = np.random.default_rng(4)
    o = rng.normal(size=(60, 3))
    o = 3 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.uniform(-0.3, 0.3, size=(60, 3)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    matern = GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), Matern52(0.05, 0.3))
    first = march(matern, o, d, seed=1, keep_memory=True)
    assert first.n_hits == 60
    rows = np.arange(60)
    start = first.position
    new_d = first.normal
    renewal = secondary_memory(first, rows, new_d, "renewal+")
    glob = secondary_memory(first, rows, new_d, "global")
    t_min = np.full(60, 1e-3 * 0.3)
    assert np.all(markov_startable(matern.kernel, start, new_d, t_min, renewal))
    assert not np.any(markov_startable(matern.kernel, start, new_d, t_min, glob))
    mixed = RayMemory(np.where((rows % 2 == 0)[:, None, None], glob.points, np.pad(
        renewal.points, ((0, 0), (0, glob.size - renewal.size), (0, 0)))),
        np.where(rows[:, None] % 2 == 0, glob.values, np.pad(renewal.values, ((0, 0), (0, glob.size - renewal.size)))),
        np.where(rows[:, None] % 2 == 0, glob.is_derivative,
                 np.pad(renewal.is_derivative, ((0, 0), (0, glob.size - renewal.size)))),
        np.where((rows % 2 == 0)[:, None, None], glob.directions, np.pad(
            renewal.directions, ((0, 0), (0, glob.size - renewal.size), (0, 0)))),
        np.where(rows % 2 == 0, glob.count, renewal.count))
    assert np.array_equal(markov_startable(matern.kernel, start, new_d, t_min, mixed), rows % 2 == 1)

    # One run, two objects: rays 0-19 start on object 0, 20-39 on object 1, 40-59 on none.
    other = GPIS(SphereSDF([5.0, 0.0, 0.0], 1.0), Matern52(0.05, 0.3))
    obj = np.repeat([0, 1, -1], 20)
    run = np.zeros(60, dtype=np.int64)
    for model, on_object_0 in [("global", "cholesky"), ("renewal+", "markov")]:
        shading = Shading(materials=(Material([0.8, 0.8, 0.8]),) * 2, memory_model=model)
        tracer = _Tracer([matern, other], shading, [(0, 0, 0)], run, dict(method="adaptive"))
        source = _Source([first, first], obj, rows)
        groups = tracer._sampler_class(matern, 0, start, new_d, t_min, source, run,
                                       _padded_memory(source, 0, new_d, model))
        assert [g.tolist() for g in groups] == [list(range(20, 60)), list(range(20))], model
        samplers = [march(matern, start[g], new_d[g], t_min[g], 2.0, seed=2,
                          memory=_padded_memory(source.take(g), 0, new_d[g], model)).sampler for g in groups]
        assert samplers == ["markov", on_object_0], model


def test_the_state_space_march_asks_should_stop_before_every_step():
    from gpis_addon.workers import Stopped
    field = GPIS(SphereSDF([0, 0, 0], 1.0), Matern52(0.05, 0.3))
    o, d = np.tile([0.3, 0.0, -3.0], (200, 1)), np.tile([0.0, 0.0, 1.0], (200, 1))
    asked = []
    steps = march(field, o, d, should_stop=lambda: asked.append(1) and False)
    assert steps.sampler == "markov" and len(asked) >= 5
    asked.clear()
    with pytest.raises(Stopped):
        march(field, o, d, should_stop=lambda: len(asked) >= 3 or asked.append(1))
    assert len(asked) == 3


def test_stepping_only_the_marching_rows_gives_the_same_rays(monkeypatch):
    from gpis_addon.marching import markov as marching_markov

    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), Matern52(0.1, 0.2))
    rng = np.random.default_rng(9)
    o = np.tile([0.4, 0.0, -3.0], (600, 1)) + rng.normal(0.0, 0.5, (600, 3))
    d = np.tile([0.0, 0.0, 1.0], (600, 1))
    results = []
    # 0: only the marching rows step, always; a huge value: every row steps, always.
    for few in (0, 10**9):
        monkeypatch.setattr(marching_markov, "FEW_MARCHING", few)
        results.append(march(field, o, d, 0.0, 6.0, seed=4))
    assert results[0].sampler == "markov"
    for name in ("t", "normal", "n_samples", "determined"):
        assert np.array_equal(getattr(results[0], name), getattr(results[1], name)), name
    assert np.any(results[0].hit) and not np.all(results[0].hit)


def _grid_mismatch(table, k, x):
    """Largest relative gap between the grid steps ``table.x[k]`` that a draw used
    and the distances ``x`` between the positions it was drawn at (rows ``k >= 1``)."""
    on = k >= 1
    return float(np.max(np.abs(table.x[k[on]] - x[on]) / table.x[k[on]], initial=0.0))


@pytest.mark.parametrize("kernel", [Matern32(0.1, 0.2), Matern52(0.1, 0.2)], ids=["matern32", "matern52"])
def test_table_steps_are_drawn_at_the_positions_the_march_records(kernel, monkeypatch):
    """A forward step or a refinement probe is placed at a grid step of the
    table and drawn with that step's matrices; a probe's two legs, to it from
    the bracket's low end and from it to the high end, are both grid steps.
    Each must be the grid point the positions are apart: one grid step off
    (0.8% to 1.6%) the values would be drawn for a place they are not
    recorded at, which the law tests are too coarse to see. Every table draw
    is recorded, and the grid step it uses is compared with the distance
    between the positions it draws at (for probes, the positions the bracket
    update receives next); the same comparison one grid step off is the
    negative control."""
    table = markov.TABLES[kernel.name]
    forward, bridges, probes = [], [], []
    table_draw, table_bridge_draw, update = markov.table_draw, markov.table_bridge_draw, bracket.update

    def record_forward(model, tab, s, k, x, z):
        forward.append((k.copy(), x.copy()))
        return table_draw(model, tab, s, k, x, z)

    def record_bridge(model, tab, s_a, s_b, k1, x1, k2, x2, z):
        bridges.append((k1.copy(), k2.copy()))
        return table_bridge_draw(model, tab, s_a, s_b, k1, x1, k2, x2, z)

    def record_update(b, crossed, probed, t_cur, f_cur, t_next, f_next):
        if probed.size:
            lam, t = b.lam[probed], t_next[probed]
            probes.append((lam * (t - b.lo_t[probed]), lam * (b.hi_t[probed] - t)))
        return update(b, crossed, probed, t_cur, f_cur, t_next, f_next)

    monkeypatch.setattr(markov, "table_draw", record_forward)
    monkeypatch.setattr(markov, "table_bridge_draw", record_bridge)
    monkeypatch.setattr(bracket, "update", record_update)
    field = GPIS(SphereSDF([0.0, 0.0, 0.0], 1.0), kernel)
    rng = np.random.default_rng(11)
    n = 2000
    o = np.tile([0.0, 0.0, -3.0], (n, 1)) + np.column_stack([rng.uniform(-1.1, 1.1, (n, 2)), np.zeros(n)])
    d = np.tile([0.0, 0.0, 1.0], (n, 1))
    res = march(field, o, d, 0.0, 6.0, seed=2)
    assert res.sampler == "markov" and np.any(res.hit)
    assert len(bridges) == len(probes)
    legs = {"forward steps": (np.concatenate([k for k, _ in forward]), np.concatenate([x for _, x in forward]))}
    for leg, what in enumerate(("first legs of probes", "second legs of probes")):
        legs[what] = (np.concatenate([k[leg] for k in bridges]), np.concatenate([x[leg] for x in probes]))
    for what, (k, x) in legs.items():
        # A march that stepped only on the first grid point would test nothing.
        assert np.count_nonzero(k >= 1) > 1000, what
        assert _grid_mismatch(table, k, x) < 1e-4, what
        off_by_one = np.where(k >= 1, np.minimum(k + 1, table.x.size - 1), k)
        assert _grid_mismatch(table, off_by_one, x) > 0.01, what
