"""
Tests of the type-3 / interval type-2 / type-1 fuzzy systems and their RLS estimator.

The reference implementation ``_paper_output`` below follows eqs. (3)-(13) literally (loops
over inputs, memberships and rules) and is independent of the vectorized module code.
"""

import itertools
import math

import numpy as np
import pytest

from t3mpc_ros.core.fuzzy import (EstimatorSettings, FuzzySettings, FuzzySystem,
                                  identification_target, membership_grades, OnlineEstimator)
from t3mpc_ros.core.settings import SettingsError

T = 0.02


def _grade(z, c, s_left, s_right, e):
    """Return one grade of eqs. (3)-(6), written as printed (with its three cases)."""
    if c - s_left < z <= c:
        return 1.0 - (abs(z - c) / s_left) ** e
    if c < z <= c + s_right:
        return 1.0 - (abs(z - c) / s_right) ** e
    return 0.0


def _paper_output(fs: FuzzySettings, x, theta):
    """Return f from a loop implementation of (7)-(13) with the (15)-(16) layout."""
    scale = fs.input_scale or (1.0,) * fs.n_inputs
    low = min(fs.centers) - fs.spread_left + fs.clip_margin
    high = max(fs.centers) + fs.spread_right - fs.clip_margin
    z = [min(max(xi / si, low), high) for xi, si in zip(x, scale)]
    rules = list(itertools.product(range(len(fs.centers)), repeat=fs.n_inputs))
    nr = len(rules)

    def firing(rule, e):
        out = 1.0
        for i, j in enumerate(rule):
            out *= _grade(z[i], fs.centers[j], fs.spread_left, fs.spread_right, e)
        return out

    def level(a, th_lo, th_up):
        num = sum(firing(r, a) * th_up[k] + firing(r, 1.0 / a) * th_lo[k]
                  for k, r in enumerate(rules))
        den = sum(firing(r, a) + firing(r, 1.0 / a) for r in rules)
        return num / den

    th = [theta[k * nr:(k + 1) * nr] for k in range(len(theta) // nr)]
    if fs.kind == 't1':
        return sum(firing(r, 1.0) * th[0][k] for k, r in enumerate(rules)) / sum(
            firing(r, 1.0) for r in rules)
    if fs.kind == 'it2':
        return level(fs.alpha_upper, th[0], th[1])
    a_lo, a_up = fs.alpha_lower, fs.alpha_upper
    l_under = level(a_lo, th[0], th[2])     # (13): level alpha_lower
    l_bar = level(a_up, th[1], th[3])       # (12): level alpha_upper
    return (a_lo * l_bar + a_up * l_under) / (a_lo + a_up)    # (11) as printed


@pytest.mark.parametrize('kind', ['t3', 'it2', 't1'])
def test_output_equals_theta_dot_beta_and_paper_formula(kind):
    rng = np.random.default_rng(1)
    fs = FuzzySettings(kind=kind, spread_left=1.5, spread_right=2.5, input_scale=(0.5, 1, 2))
    system = FuzzySystem(fs)
    assert system.n_params == {'t3': 32, 'it2': 16, 't1': 8}[kind]
    points = np.concatenate([rng.uniform(-4, 4, (200, 3)), rng.uniform(-1e3, 1e3, (20, 3)),
                             np.array(list(itertools.product((-1e6, 1e6), repeat=3)))])
    for x in points:
        theta = rng.normal(size=system.n_params)
        beta = system.basis(x)
        f = system.output(x, theta)
        assert beta.shape == (system.n_params,)
        assert abs(f - theta @ beta) <= 1e-12
        assert abs(f - _paper_output(fs, x, theta)) <= 1e-12
        # Normalized firings: beta >= 0 sums to 1, so f is a convex combination of theta.
        assert np.all(beta >= 0.0) and abs(beta.sum() - 1.0) <= 1e-12


def test_memberships_and_table2_defaults():
    fs = FuzzySettings()
    assert (fs.n_inputs, fs.kind, fs.centers) == (3, 't3', (-1.0, 1.0))
    assert (fs.spread_left, fs.spread_right, fs.alpha_lower, fs.alpha_upper) == (2, 2, 0.5, 2)
    system = FuzzySystem(fs)
    assert (system.n_rules, system.n_params) == (8, 32)
    centers = (-1.0, 1.0)
    for e in (0.5, 1.0, 2.0):
        g = membership_grades(np.array([-1.0, 1.0]), centers, 1.5, 2.5, e)
        assert np.allclose(np.diag(g), 1.0, atol=0.0)            # grade 1 at each centre
        # Grade 0 at distance s_left on the left and s_right on the right (and beyond).
        edge = membership_grades(np.array([-2.5, 3.5, -1.0 + 2.5, -10.0]), centers, 1.5, 2.5, e)
        assert edge[0, 0] == 0.0 and edge[1, 1] == 0.0 and edge[2, 0] == 0.0
        assert np.all(edge[3] == 0.0)
    z = np.linspace(-3.5, 3.5, 701)
    upper, lower = (membership_grades(z, centers, 2.0, 2.0, e) for e in (2.0, 0.5))
    assert np.all(upper >= lower) and np.any(upper > lower + 0.1)
    # At alpha = 0.5 the printed "upper" 1 - r**0.5 is the lower one in value (documented).
    up_half = membership_grades(z, centers, 2.0, 2.0, 0.5)
    assert np.all(up_half <= membership_grades(z, centers, 2.0, 2.0, 1.0 / 0.5))
    # Half-way to the edge: 1 - 0.5**2 and 1 - 0.5**0.5.
    g = membership_grades(np.array([0.0]), (-1.0,), 2.0, 2.0, 2.0)
    assert g[0, 0] == pytest.approx(0.75, abs=1e-15)


@pytest.mark.parametrize('kind', ['t3', 'it2', 't1'])
def test_far_inputs_are_clipped_and_nan_is_handled(kind):
    system = FuzzySystem(FuzzySettings(kind=kind))
    for x in itertools.product((-1e6, 1e6, 0.0), repeat=3):
        beta = system.basis(np.array(x))
        assert np.all(np.isfinite(beta))
        assert np.all(system.denominators(np.array(x)) > 0.0)
        assert np.all(np.abs(system.normalize(np.array(x))) <= 2.95 + 1e-15)
    est = OnlineEstimator(FuzzySettings(kind=kind))
    est.update(np.array([0.1, 0.2, 0.3]), None, 1.0)
    theta, cov = est.theta, est.covariance
    assert est.predict(np.array([np.nan, 0.0, 0.0])) == 0.0
    assert est.predict(np.array([np.inf, 0.0, 0.0])) == 0.0
    for x, target in ((np.array([np.nan, 0.0, 0.0]), 1.0), (np.zeros(3), math.nan),
                      (np.zeros(3), math.inf)):
        step = est.update(x, None, target)
        assert not step.accepted and step.status == 'rejected_nonfinite'
        assert math.isnan(step.error) and math.isfinite(step.prediction)
    assert est.n_rejected == 3 and est.n_updates == 1
    assert np.array_equal(est.theta, theta) and np.array_equal(est.covariance, cov)


def _rank(fs: FuzzySettings, n=500, seed=2):
    system = FuzzySystem(fs)
    rng = np.random.default_rng(seed)
    basis = np.array([system.basis(x) for x in rng.uniform(-3.0, 3.0, (n, fs.n_inputs))])
    return np.linalg.matrix_rank(basis), basis


def test_basis_rank():
    # Table 2 (alphas 0.5 and 2 = reciprocal): both levels use the grades 1 - r**2 and
    # 1 - r**0.5 (roles swapped) and the same denominator, so 32 betas span only the 16
    # functions prod(1 - r**2)/D, prod(1 - r**0.5)/D: rank 2 * 8 = 16 (ERRATA 4).
    rank, b_t3 = _rank(FuzzySettings())
    assert rank == 16
    # ... which is exactly the span of the interval type-2 system with a = 2.
    rank_it2, b_it2 = _rank(FuzzySettings(kind='it2'))
    assert rank_it2 == 16
    assert np.linalg.matrix_rank(np.hstack([b_t3, b_it2])) == 16
    assert _rank(FuzzySettings(kind='t1'))[0] == 8
    # Equal level weights alpha_lower = alpha_upper = 1: exponents a = 1/a = 1 make upper and
    # lower grades identical, so only the 8 triangular firings remain: rank 8 (ERRATA 4).
    assert _rank(FuzzySettings(alpha_lower=1.0, alpha_upper=1.0))[0] == 8
    # Equal weights alone do not drop the rank: alphas 2 and 2 still have two distinct grades.
    assert _rank(FuzzySettings(alpha_lower=2.0, alpha_upper=2.0))[0] == 16
    # Non-reciprocal alphas: four distinct grades; each level's betas sum to its weight,
    # one linear relation, so the rank is 4 * 8 - 1.
    assert _rank(FuzzySettings(alpha_lower=0.3, alpha_upper=2.0))[0] == 31


def _trajectory(t):
    """Return sums of incommensurate sinusoids; each state stays within [-2, 2]."""
    x1 = 1.3 * np.sin(0.71 * t) + 0.6 * np.sin(2.13 * t + 0.4)
    x2 = 1.2 * np.sin(math.sqrt(2.0) * 1.01 * t + 1.0) + 0.7 * np.sin(0.37 * math.pi * t)
    x3 = 1.1 * np.sin(0.53 * math.e * t + 2.0) + 0.8 * np.sin(0.95 * math.sqrt(3.0) * t)
    return np.stack([x1, x2, x3], axis=1)


@pytest.mark.parametrize('kind', ['t3', 'it2', 't1'])
def test_online_learning(kind):
    t = np.arange(0.0, 60.0, T)
    x = _trajectory(t)
    assert np.all(np.abs(x) <= 2.0)
    y = 0.5 * np.sin(x[:, 0]) * x[:, 2] + 0.2 * x[:, 1] ** 2 + 0.3 * np.sin(0.2 * t)
    # input_scale 2 maps [-2, 2] into [-1, 1], where both memberships of every input fire
    # (Table 2: supports (-3, 1) and (-1, 3)), so all 8 rules are active everywhere.
    # forgetting 0.98 (memory about 50 samples = 1 s): two memberships per input cannot
    # represent f globally (see the static floor below), so the estimator must track.
    fuzzy = FuzzySettings(kind=kind, input_scale=(2.0, 2.0, 2.0))
    est = OnlineEstimator(fuzzy, EstimatorSettings(forgetting=0.98))
    pred = np.empty_like(y)
    for k in range(len(t)):
        step = est.update(x[k], None, y[k])
        assert step.accepted and step.status == 'updated'
        pred[k] = step.prediction
        assert step.error == pytest.approx(y[k] - pred[k], abs=1e-15)
    last = t >= 40.0
    rmse = math.sqrt(np.mean((pred[last] - y[last]) ** 2))
    rmse_zero = math.sqrt(np.mean(y[last] ** 2))
    # Static floor: the best fixed theta in hindsight (batch least squares over all 60 s).
    basis = np.array([est.system.basis(xk) for xk in x])
    theta_ls = np.linalg.lstsq(basis, y, rcond=None)[0]
    rmse_static = math.sqrt(np.mean((basis[last] @ theta_ls - y[last]) ** 2))
    # Measured (t3 / it2 / t1): rmse 0.054 / 0.052 / 0.064, zero estimate 0.548, static
    # floor 0.24 / 0.24 / 0.38.  Threshold: half the static floor (no fixed consequents can
    # do it; a 2.2-3x margin on the measured values) and 3x better than the zero estimate.
    # (With the default forgetting 0.995 the rmse is 0.17 / 0.17 / 0.23: memory too long
    # for a state that sweeps the domain in a few seconds.)
    assert rmse < 0.5 * rmse_static
    assert rmse * 3.0 < rmse_zero
    assert est.n_updates == len(t) and est.n_rejected == 0


def test_covariance_bounded_without_excitation_and_reset():
    settings = EstimatorSettings()
    est = OnlineEstimator(settings=settings)
    x = np.array([0.4, -0.7, 1.1])
    for _ in range(20000):
        step = est.update(x, None, 1.25)
        assert step.accepted
    p = est.covariance
    assert np.array_equal(p, p.T)
    eig = np.linalg.eigvalsh(p)
    assert eig.max() <= settings.p_max * (1.0 + 1e-9)
    assert eig.min() > 0.0
    # The bound is active: without it P would have grown by 1/0.995**20000 ~ 1e43.
    assert eig.max() > 0.99 * settings.p_max
    assert np.all(np.isfinite(est.theta)) and np.all(np.abs(est.theta) <= settings.theta_cap)
    assert est.predict(x) == pytest.approx(1.25, abs=1e-9)
    est.reset()
    assert np.array_equal(est.theta, np.zeros(32))
    assert np.array_equal(est.covariance, settings.p0 * np.eye(32))
    assert est.n_updates == 0 and est.n_rejected == 0


def test_output_and_theta_caps():
    x = np.array([0.2, 0.1, -0.3])
    est = OnlineEstimator(settings=EstimatorSettings(output_cap=5.0))
    # With a constant regressor the prior theta = 0 (weight 1/p0) fades as lambda^k: after
    # 2000 steps (0.995^2000 = 4e-5) the estimate sits on the (clipped) target.
    for _ in range(2000):
        step = est.update(x, None, 1.0e3)
        assert abs(step.prediction) <= 5.0
    # A target beyond the cap is learned as the cap (robust to spikes); reported as given.
    assert step.status == 'target_clipped' and step.target == 1.0e3
    assert est.predict(x) == pytest.approx(5.0, abs=1e-6)
    # f is a convex combination of theta, so |theta_i| <= theta_cap bounds f as well.
    est = OnlineEstimator(settings=EstimatorSettings(theta_cap=0.5))
    for _ in range(200):
        est.update(x, None, 3.0)
    assert np.max(np.abs(est.theta)) == pytest.approx(0.5, abs=0.0)
    assert abs(est.predict(x)) <= 0.5 + 1e-12


def test_gradient_matches_finite_difference():
    settings = EstimatorSettings(inputs=('x1', 'x3', 'u1'), input_scale=(1.5, 2.0, 1.0))
    est = OnlineEstimator(settings=settings)
    rng = np.random.default_rng(4)
    for _ in range(400):
        x = rng.uniform(-2, 2, 3)
        u = rng.uniform(-1, 1, 2)
        est.update(x, u, math.sin(x[0]) * x[2] + 0.5 * u[0] ** 2 * x[0])
    assert np.linalg.norm(est.theta) > 0.1
    assert np.array_equal(est.features(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0])),
                          [1.0, 3.0, 4.0])
    h = 1e-5
    for _ in range(50):
        x = rng.uniform(-2, 2, 3)
        u = rng.uniform(-1, 1, 2)
        grad = est.gradient(x, u)
        assert grad.shape == (3,) and grad[1] == 0.0        # x2 is not an input
        fd = np.array([(est.predict(x + h * e, u) - est.predict(x - h * e, u)) / (2 * h)
                       for e in np.eye(3)])
        assert np.allclose(grad, fd, atol=1e-6, rtol=1e-5)
    # Clipped inputs (x1 / 1.5 beyond 2.95): no slope along x1.
    assert est.gradient(np.array([10.0, 0.0, 0.5]), np.array([0.1, 0.0]))[0] == 0.0
    with pytest.raises(ValueError):
        est.predict(np.zeros(3))                               # u1 is an input: u_prev needed
    with pytest.raises(ValueError):
        OnlineEstimator(settings=EstimatorSettings(inputs=('x1', 'x2', 'u3'))).predict(
            np.zeros(3), np.zeros(2))                          # u3 needs a 3-entry u_prev


def _rk4_chained(x, u, c, T, n_sub):
    """Integrate x1' = u1, x2' = u2, x3' = c + x2 u1 (u held) by fine RK4."""
    def rhs(s):
        return np.array([u[0], u[1], c + s[1] * u[0]])
    h = T / n_sub
    s = np.array(x, dtype=float)
    for _ in range(n_sub):
        k1 = rhs(s)
        k2 = rhs(s + 0.5 * h * k1)
        k3 = rhs(s + 0.5 * h * k2)
        k4 = rhs(s + h * k3)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def test_identification_target():
    rng = np.random.default_rng(5)
    c = 0.731
    x = np.array([0.2, -0.4, 0.9])
    naive_errors = []
    for _ in range(50):
        u = rng.uniform(-2, 2, 2)
        x_next = _rk4_chained(x, u, c, T, 20)
        # Analytic solution for comparison: x3 gains c T + u1 (x2 T + u2 T^2 / 2).
        assert x_next[2] == pytest.approx(
            x[2] + c * T + u[0] * (x[1] * T + u[1] * T * T / 2), abs=1e-13)
        assert identification_target(x, u, x_next, T) == pytest.approx(c, abs=1e-9)
        naive_errors.append((x_next[2] - x[2]) / T - u[0] * x[1] - c)   # Euler: u1 u2 T / 2
        x = x_next
    assert max(abs(e) for e in naive_errors) > 1e-3
    # Paper model x3' = c + u3 (three independent inputs).
    u = np.array([0.3, -0.2, 1.7])
    x_next = x + T * np.array([u[0], u[1], c + u[2]])
    assert identification_target(x, u, x_next, T, model='paper') == pytest.approx(c, abs=1e-9)
    with pytest.raises(ValueError):
        identification_target(x, u, x_next, T, model='bicycle')
    with pytest.raises(ValueError):
        identification_target(x, u[:2], x_next, T, model='paper')
    with pytest.raises(ValueError):
        identification_target(x, u, x_next, 0.0)


@pytest.mark.parametrize('cls, kwargs, field', [
    (FuzzySettings, {'spread_left': -1.0}, 'spread_left'),
    (FuzzySettings, {'spread_right': 0.0}, 'spread_right'),
    (FuzzySettings, {'kind': 't4'}, 'kind'),
    (FuzzySettings, {'n_inputs': 0}, 'n_inputs'),
    (FuzzySettings, {'n_inputs': 2.0}, 'n_inputs'),
    (FuzzySettings, {'centers': (1.0, -1.0)}, 'centers'),
    (FuzzySettings, {'centers': (-5.0, 5.0)}, 'centers'),
    (FuzzySettings, {'alpha_lower': 3.0}, 'alpha_lower'),
    (FuzzySettings, {'alpha_upper': math.nan}, 'alpha_upper'),
    (FuzzySettings, {'input_scale': (1.0, 2.0)}, 'input_scale'),
    (FuzzySettings, {'input_scale': (1.0, 0.0, 1.0)}, 'input_scale'),
    (FuzzySettings, {'clip_margin': 0.0}, 'clip_margin'),
    (EstimatorSettings, {'forgetting': 1.5}, 'forgetting'),
    (EstimatorSettings, {'forgetting': 0.3}, 'forgetting'),
    (EstimatorSettings, {'p0': 2.0e4}, 'p0'),
    (EstimatorSettings, {'p_max': -1.0}, 'p_max'),
    (EstimatorSettings, {'output_cap': 0.0}, 'output_cap'),
    (EstimatorSettings, {'theta_cap': math.inf}, 'theta_cap'),
    (EstimatorSettings, {'inputs': ('x1', 'y2')}, 'inputs'),
    (EstimatorSettings, {'inputs': ('x1', 'x1')}, 'inputs'),
    (EstimatorSettings, {'input_scale': (1.0,)}, 'input_scale'),
])
def test_settings_validation(cls, kwargs, field):
    with pytest.raises(SettingsError, match=r'{}\.{} = '.format(cls.__name__, field)):
        cls(**kwargs)


def test_estimator_settings_consistency():
    with pytest.raises(SettingsError, match='inputs'):
        OnlineEstimator(FuzzySettings(n_inputs=2), EstimatorSettings())
    est = OnlineEstimator(FuzzySettings(n_inputs=2),
                          EstimatorSettings(inputs=('x2', 'u1'), input_scale=(2.0, 4.0)))
    assert est.system.settings.input_scale == (2.0, 4.0)       # forwarded
    assert est.system.n_params == 16
    est = OnlineEstimator(FuzzySettings(input_scale=(1.0, 1.0, 3.0)),
                          EstimatorSettings(input_scale=(2.0, 2.0, 2.0)))
    assert est.system.settings.input_scale == (1.0, 1.0, 3.0)  # FuzzySettings wins
