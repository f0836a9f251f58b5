"""
The fast paths of the core compute what the plain forms compute (issue 11).

The compute benchmark runs and writes every figure.  Each fast path is checked against
the plainer form it replaced, kept in the package (the batched numpy basis, the term loop
of F, osqp.OSQP, the concatenated bounds) or written out here (np.clip, the RLS step as
the estimator's docstring states it).  No test times anything.
"""

import itertools
import json
import math
import sys

import numpy as np
import osqp
import pytest
from scipy import sparse
from t3mpc_ros.bench import compute as bench_compute
from t3mpc_ros.bench import cores as bench_cores
from t3mpc_ros.bench import peers as bench_peers
from t3mpc_ros.core import fuzzy
from t3mpc_ros.core.fuzzy.compiled import pairwise_sum
from t3mpc_ros.core.fuzzy.system import JACOBIAN_STEP
from t3mpc_ros.core.mpc import PaperMPC, PaperMPCSettings
from t3mpc_ros.core.mpc.qp import FastOSQP, OSQP_INFTY
from t3mpc_ros.core.plants import (Disturbance, DisturbanceSettings, Term, UnknownDynamics,
                                   UnknownDynamicsSettings)


@pytest.mark.parametrize('n', [1, 8, 9, 16, 17, 127, 128, 129, 256, 300])
def test_pairwise_sum_adds_in_numpys_order(n):
    rng = np.random.default_rng(n)
    values = rng.normal(size=n) * np.exp(rng.uniform(-20.0, 20.0, n))
    assert pairwise_sum(values.tolist()) == float(np.sum(values))


@pytest.mark.parametrize('kind', ['t3', 'it2', 't1'])
@pytest.mark.parametrize('kwargs', [{}, {'n_inputs': 4}, {'n_inputs': 5, 'input_scale': (
    0.5, 1.0, 2.0, 1.0, 3.0)}, {'spread_left': 1.5, 'spread_right': 2.5,
                                'centers': (-1.0, 0.0, 1.0)}])
def test_point_basis_equals_the_batched_basis_to_the_last_bit(kind, kwargs):
    system = fuzzy.FuzzySystem(fuzzy.FuzzySettings(kind=kind, **kwargs))
    rng = np.random.default_rng(7)
    n = system.settings.n_inputs
    points = np.vstack([rng.uniform(-4, 4, (40, n)), rng.uniform(-1e3, 1e3, (5, n)),
                        np.zeros((1, n)), np.ones((1, n))])
    for x in points:
        # One point at a time, as basis() computed it before (a batch of several points
        # may let numpy sum along another axis first).
        expected = system._basis_scaled(system.normalize(x).reshape(1, -1))[0]
        assert np.array_equal(system.basis(x), expected)
    assert np.isnan(system.basis(np.full(n, math.nan))).all()


_SYSTEMS = [{}, {'n_inputs': 4}, {'n_inputs': 5, 'input_scale': (0.5, 1.0, 2.0, 1.0, 3.0)},
            {'spread_left': 1.5, 'spread_right': 2.5, 'centers': (-1.0, 0.0, 1.0)},
            {'alpha_lower': 0.3, 'alpha_upper': 2.0}, {'alpha_lower': 1.0, 'alpha_upper': 1.0},
            {'n_inputs': 8}, {'n_inputs': 1}]


@pytest.mark.parametrize('kind', ['t3', 'it2', 't1'])
@pytest.mark.parametrize('kwargs', _SYSTEMS)
def test_compiled_basis_equals_the_point_basis_to_the_last_bit(kind, kwargs):
    system = fuzzy.FuzzySystem(fuzzy.FuzzySettings(kind=kind, **kwargs))
    n = system.settings.n_inputs
    rng = np.random.default_rng(11)
    points = np.vstack([rng.uniform(-4, 4, (60, n)), rng.uniform(-1e3, 1e3, (5, n)),
                        np.zeros((1, n)), -np.zeros((1, n)), np.ones((1, n)),
                        np.full((1, n), math.inf), np.full((1, n), -math.inf),
                        np.full((1, n), math.nan)])
    for x in points.tolist():
        expected = system._point_basis(x)
        got = system.basis(np.array(x))
        assert np.array_equal(got, expected, equal_nan=True)
        assert np.array_equal(np.signbit(got), np.signbit(expected))


@pytest.mark.parametrize('kind', ['t3', 'it2', 't1'])
@pytest.mark.parametrize('kwargs', _SYSTEMS)
def test_jacobian_equals_the_batched_central_difference_to_the_last_bit(kind, kwargs):
    system = fuzzy.FuzzySystem(fuzzy.FuzzySettings(kind=kind, **kwargs))
    n = system.settings.n_inputs
    # Exponents other than 2, 0.5 and 1 (alphas 0.3 and 2) keep the batched form: pow() may
    # differ from numpy's power in the last bit.
    fast = set(system._exponent_list) <= {2.0, 0.5, 1.0}
    assert (system._compiled_jacobian is None) == (not fast or system.n_rules > 32)
    assert fast or (kind == 't3' and kwargs.get('alpha_lower') == 0.3)
    h = JACOBIAN_STEP * system._scale
    # Random points, signed zeros, centres and points beyond the clip range.
    points = np.vstack([np.random.default_rng(5).uniform(-3, 3, (40, n)), np.zeros((1, n)),
                        -np.zeros((1, n)), np.ones((1, n)), -np.ones((1, n)),
                        np.full((1, n), 5.0), np.full((1, n), -2.95)])
    for x in points:
        both = np.concatenate([x + np.diag(h), x - np.diag(h)])
        beta = system._basis_scaled(system.normalize(both))
        expected = ((beta[:n] - beta[n:]) / (2.0 * h[:, None])).T
        got = system.basis_jacobian(x)
        assert np.array_equal(got, expected)
        # The same memory layout, so that theta @ J sums in the same order.
        assert got.strides == expected.strides
        theta = np.random.default_rng(1).normal(size=system.n_params)
        assert np.array_equal(theta @ got, theta @ expected)


def test_compiled_code_is_shared_by_equal_settings():
    a = fuzzy.FuzzySystem(fuzzy.FuzzySettings(n_inputs=4))
    b = fuzzy.FuzzySystem(fuzzy.FuzzySettings(n_inputs=4))
    c = fuzzy.FuzzySystem(fuzzy.FuzzySettings(n_inputs=4, spread_left=1.5))
    assert a._compiled is b._compiled and a._compiled_jacobian is b._compiled_jacobian
    assert c._compiled is not a._compiled


def test_a_rule_base_too_large_to_compile_uses_the_point_basis():
    system = fuzzy.FuzzySystem(fuzzy.FuzzySettings(n_inputs=6, centers=(-1.0, 0.0, 1.0)))
    assert system.n_rules == 729 and system._compiled is None
    x = np.linspace(-1.5, 1.5, 6)
    expected = system._basis_scaled(system.normalize(x).reshape(1, -1))[0]
    assert np.array_equal(system.basis(x), expected)
    assert system.basis_jacobian(x).shape == (system.n_params, 6)


def test_other_alphas_agree_within_round_off():
    # Not reciprocal levels (four grade exponents): the same values to a few ulp.
    system = fuzzy.FuzzySystem(fuzzy.FuzzySettings(alpha_lower=0.3, alpha_upper=2.0))
    points = np.random.default_rng(3).uniform(-4, 4, (200, 3))
    for x in points:
        expected = system._basis_scaled(system.normalize(x).reshape(1, -1))[0]
        assert np.max(np.abs(system.basis(x) - expected)) <= 1e-15


def _rls_reference(theta, p, b, target, s, delta):
    """One step of the learning law in OnlineEstimator's docstring, written plainly."""
    raw = float(theta @ b)
    pb = p @ b
    k = pb / (s.forgetting + b @ pb)
    theta = np.clip(theta + k * (min(max(target, -s.output_cap), s.output_cap) - raw),
                    -s.theta_cap, s.theta_cap)
    p = (p - np.outer(k, pb)) / s.forgetting
    p = p - delta * (p @ p)
    return theta, 0.5 * (p + p.T)


def test_estimator_steps_equal_the_plain_learning_law_and_the_cache_changes_nothing():
    settings = fuzzy.EstimatorSettings(forgetting=0.98, p0=50.0)
    est = fuzzy.OnlineEstimator(fuzzy.FuzzySettings(), settings)
    fresh = fuzzy.OnlineEstimator(fuzzy.FuzzySettings(), settings)
    theta, p = est.theta, est.covariance
    delta = settings.forgetting * (1.0 - settings.forgetting) / settings.p_max
    rng = np.random.default_rng(0)
    x_prev = None
    for k in range(300):
        x = rng.uniform(-2, 2, 3)
        target = float(np.sin(x[0]) * x[2] + rng.normal(scale=0.01))
        # Closed-loop order (predict, gradient, update at x) on one, node order (update at
        # the previous point, then predict) on the other; the cache must not matter.
        f = est.predict(x)
        grad = est.gradient(x)
        step = est.update(x, None, target)
        assert step.prediction == f
        if x_prev is not None:
            fresh.update(*x_prev)
        fresh._cache_key = None
        assert fresh.predict(x) == f and np.array_equal(fresh.gradient(x), grad)
        x_prev = (x, None, target)
        theta, p = _rls_reference(theta, p, est.system.basis(x), target, settings, delta)
        assert np.array_equal(est.theta, theta) and np.array_equal(est.covariance, p)


def test_compiled_unknown_dynamics_and_disturbance_equal_their_loops():
    rng = np.random.default_rng(5)
    kinds = ('const', 'linear', 'sin', 'cos', 'square', 'prod')
    for _ in range(20):
        terms = tuple(Term(kinds[rng.integers(6)], float(rng.normal()), int(rng.integers(1, 4)),
                           int(rng.integers(1, 4))) for _ in range(rng.integers(0, 6)))
        F = UnknownDynamics(UnknownDynamicsSettings(terms))
        for x in rng.normal(size=(20, 3)) * 3:
            assert F.fast3(*x.tolist()) == F.value3(*x.tolist())
    sines = ((0.5, 0.7, 0.1), (-1.2, 3.0, 2.0))
    d = Disturbance(DisturbanceSettings(constant=0.3, sinusoids=sines))
    for t in rng.uniform(0, 100, 50):
        assert d.fast_smooth(float(t)) == d.smooth(float(t))


def _qp(seed, m=12, n=6):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    P = M @ M.T + np.eye(n)
    A = rng.normal(size=(m, n))
    lo, hi = -rng.uniform(0.1, 1, m), rng.uniform(0.1, 1, m)
    return P, rng.normal(size=n) * 5, A, lo, hi


@pytest.mark.parametrize('case', ['solved', 'primal_infeasible', 'max_iter'])
def test_fast_osqp_returns_what_osqp_returns(case):
    P, q, A, lo, hi = _qp(1)
    settings = {'verbose': False, 'max_iter': 3 if case == 'max_iter' else 4000}
    solvers = []
    for cls in (osqp.OSQP, FastOSQP):
        solver = cls()
        solver.setup(P=sparse.triu(sparse.csc_matrix(P), format='csc'), q=q,
                     A=sparse.csc_matrix(A), l=lo, u=hi, **settings)
        solvers.append(solver)
    assert OSQP_INFTY == solvers[0].constant('OSQP_INFTY')
    if case == 'primal_infeasible':
        lo, hi = lo.copy(), hi.copy()
        lo[0], hi[0] = 5.0, 6.0
        A = A.copy()
        A[1] = A[0]                         # rows 0 and 1 equal, bounds disjoint
        lo[1], hi[1] = -6.0, -5.0
    q2 = q[::-1].copy()
    results = []
    for solver in solvers:
        solver.update(q=q2, l=np.append(lo[:-1], -1e40), u=hi,
                      Ax=sparse.csc_matrix(A).data)
        results.append(solver.solve(raise_error=False))
    old, new = results
    assert new.info.status == old.info.status and new.info.iter == old.info.iter
    assert {'solved': 'solved', 'primal_infeasible': 'primal infeasible',
            'max_iter': 'maximum iterations reached'}[case] == new.info.status
    assert new.info.status_val == old.info.status_val
    if case != 'primal_infeasible':
        assert np.array_equal(new.x, old.x)
    if case != 'solved':
        with pytest.raises(osqp.OSQPException):
            solvers[1].solve(raise_error=True)


@pytest.mark.parametrize('y', ['none', 'hard', 'soft'])
def test_paper_bounds_in_place_equal_the_concatenated_ones(y):
    kwargs = {'u_min': (-2.0, -1.0, -3.0), 'u_max': (2.0, 1.0, math.inf),
              'du_min': (-0.5, -math.inf, -0.2), 'du_max': (0.5, math.inf, 0.3)}
    if y != 'none':
        kwargs.update(y_min=(-10.0, -math.inf, -0.5), y_max=(10.0, 4.0, 0.5),
                      y_soft=y == 'soft')
    mpc = PaperMPC(PaperMPCSettings(ny=6, nu=4, **kwargs))
    rng = np.random.default_rng(2)
    for _ in range(10):
        v_prev, free = rng.normal(size=3), rng.normal(size=18)
        lo, hi = mpc._bounds(v_prev, free)
        lo2, hi2 = mpc._bounds_into(v_prev, free)
        # The in-place rows are clamped to OSQP's infinity by the solver's update.
        lo2, hi2 = np.maximum(lo2, -OSQP_INFTY), np.minimum(hi2, OSQP_INFTY)
        assert np.array_equal(lo, lo2) and np.array_equal(hi, hi2)
        dv = rng.normal(size=3) * (1.0 if _ % 2 else 5.0)      # some moves beyond the boxes
        s = mpc.settings
        expected = np.clip(v_prev + np.clip(dv, s.du_min, s.du_max), s.u_min, s.u_max)
        assert np.array_equal(mpc._project(v_prev, dv), expected)
        # The clip and the active flag of the same pass, against numpy's forms.
        v, clip, active = mpc._project_list(v_prev.tolist(), dv.tolist())
        assert v == expected.tolist()
        assert clip == float(np.max(np.abs(expected - (v_prev + dv))))
        near = [np.abs(expected - np.asarray(b)) < 1e-6 for b in (s.u_min, s.u_max)]
        near += [np.abs(expected - v_prev - np.asarray(b)) < 1e-6 for b in (s.du_min, s.du_max)]
        assert active == bool(np.any(near))


def test_core_at_a_revision_loads_beside_the_current_core():
    old = bench_cores.core_at('HEAD')
    assert old.fuzzy is not fuzzy and old.fuzzy.__name__.startswith('bench_core_')
    x = np.array([0.3, -0.2, 0.5])
    assert np.allclose(old.fuzzy.FuzzySystem(old.fuzzy.FuzzySettings()).basis(x),
                       fuzzy.FuzzySystem(fuzzy.FuzzySettings()).basis(x), rtol=0, atol=1e-15)
    assert bench_compute.main(['--quick', '--against', 'no-such-revision']) == 2


def test_quick_compute_benchmark_writes_every_figure(tmp_path, capsys):
    out_json, out_md = tmp_path / 'compute.json', tmp_path / 'compute.md'
    assert bench_compute.main(['--quick', '--out', str(tmp_path)]) == 0
    res = json.loads(out_json.read_text())
    assert set(res['machine']) == {'python_1e6_additions_ms', 'numpy_matvec_32_us'}
    for group, sizes in (('paper_step', ('ny=10', 'ny=20')), ('robot_step', ('N=25', 'N=50'))):
        for size in sizes:
            new = res[group][size]['new']
            assert new['step']['n'] > 0 and new['step']['median_us'] > 0
            assert new['x_real_time'] > 0
            # The OSQP part of each step, timed from the solver's own calls.
            assert new['osqp']['n'] == new['step']['n'] and 0.0 < new['osqp_share'] < 1.0
    assert set(res['fls_predict_update']['new']) == {'t3', 'it2', 't1'}
    for name in ('chaotic', 'robot_perturbed'):
        run = res['offline_run']['new'][name]
        assert run['steps'] == 150 and run['x_real_time'] > 0
    peers = set(bench_peers.DENSE_SOLVERS)
    for size in ('ny=10', 'ny=20'):
        qp = res['paper_qp_solvers'][size]
        # Every peer solver, measured on every QP: a figure, an error against quadprog and
        # one status per QP (a missing peer is an error, not a gap).
        assert set(qp) == {'variables', 'constraints', 'active_constraint_fraction',
                           'osqp_update_warm (package)', 'osqp_setup_each_step'} | peers
        for name in peers | {'osqp_setup_each_step'}:
            assert qp[name]['n'] == 40 and qp[name]['median_us'] > 0
            assert sum(qp[name]['statuses'].values()) == 40
            assert qp[name]['max_error_vs_quadprog'] is not None
        # The package's OSQP (eps 1e-5) agrees with quadprog's exact solution.
        assert qp['osqp_update_warm (package)']['max_error_vs_quadprog'] < 1e-2
        assert qp['quadprog']['statuses'] == {'solved': 40}
        assert qp['daqp']['statuses'] == {'solved': 40}
        assert qp['daqp']['max_error_vs_quadprog'] < 1e-8
        # The package's statuses are the ones its solver reported, one per step.
        assert sum(qp['osqp_update_warm (package)']['statuses'].values()) == 40
    robot = res['robot_qp_solvers']
    assert set(robot) == {'variables', 'constraints', 'osqp_update_warm (package, sparse form)',
                          'condensing (numpy, before a dense solver)'} | peers
    for name in peers:
        assert robot[name]['n'] == 20 and sum(robot[name]['statuses'].values()) == 20
    assert (robot['variables'], robot['constraints']) == (75, 175)
    assert robot['quadprog']['statuses'] == {'solved': 20}
    assert sum(robot['osqp_update_warm (package, sparse form)']['statuses'].values()) == 20
    assert '| condensing (numpy, before a dense solver) |' in out_md.read_text()
    # do-mpc on the same paper-mode problem, every step: IPOPT's first moves are the exact
    # solution of the package's QP (the same problem, terminal v bound included), the
    # package's are within OSQP's eps 1e-5 (on moves of up to 0.5).
    dm = res['do_mpc']
    assert (dm['do_mpc_make_step']['n'] == dm['package_solve']['n']
            == dm['package_solve_back_to_back']['n'] == 20)
    assert dm['do_mpc_make_step']['median_us'] > 0 and dm['max_first_move_difference'] < 1e-2
    assert dm['max_first_move_error_vs_quadprog']['do_mpc'] < 1e-4
    assert dm['max_first_move_error_vs_quadprog']['package'] < 1e-2
    # pyit2fls on the same rule base: Nie-Tan is the package's IT2 (and, with the same
    # consequents, its T3) to round-off; EIASC and Karnik-Mendel reduce differently.
    fls_peer = res['pyit2fls']
    assert (fls_peer['rules'], fls_peer['inputs']) == (8, 3)
    names = {'package IT2 predict', 'package T3 predict', 'pyit2fls IT2TSK, Nie-Tan',
             'pyit2fls IT2TSK, EIASC (its IT2TSK default)', 'pyit2fls IT2TSK, Karnik-Mendel'}
    assert set(fls_peer) == names | {'rules', 'inputs'}
    for name in names:
        assert fls_peer[name]['n'] == 50 and fls_peer[name]['ratio_to_package_it2'] > 0
    for name in ('package T3 predict', 'pyit2fls IT2TSK, Nie-Tan'):
        assert fls_peer[name]['max_difference_vs_package_it2'] < 1e-12
    for name in ('EIASC (its IT2TSK default)', 'Karnik-Mendel'):
        assert fls_peer['pyit2fls IT2TSK, ' + name]['max_difference_vs_package_it2'] > 1e-3
    for node in bench_compute.NODE_MODULES:
        assert res['node_imports'][node]['import_ms'] > 0
        # No node module imports scipy.sparse, osqp or matplotlib by itself.
        assert not any(res['node_imports'][node]['loads'].values())
    text = out_md.read_text()
    assert text == capsys.readouterr().out
    assert 'T3 FLS predict + RLS update' in text and '| quadprog |' in text
    assert '| do-mpc make_step (CasADi + IPOPT) |' in text and 'do-mpc / package: ' in text
    for name in names:
        assert '| {} |'.format(name) in text
    for name in bench_peers.DENSE_SOLVERS:
        assert text.count('| {} |'.format(name)) == 3      # two paper-mode QPs and robot
    assert '| chaotic (150 samples) |' in text


def test_a_missing_peer_is_an_error_not_a_gap(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, 'piqp', None)       # import piqp now fails
    assert bench_compute.main(['--quick']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('benchmark compute: the peer piqp does not '
                                               'import')


@pytest.mark.parametrize('alpha', [2.0, 3.0])
def test_pyit2fls_on_the_same_rule_base_gives_the_packages_it2_with_nie_tan(alpha):
    import pyit2fls
    settings = fuzzy.FuzzySettings(kind='it2', alpha_upper=alpha, spread_right=2.5)
    system = fuzzy.FuzzySystem(settings)
    rng = np.random.default_rng(3)
    c = rng.uniform(-1.0, 1.0, system.n_rules)
    tsk = bench_peers.pyit2fls_rule_base(settings, c)
    assert len(tsk.rules) == system.n_rules == 8
    est = fuzzy.OnlineEstimator(settings, fuzzy.EstimatorSettings())
    est._theta = np.concatenate([c, c])
    km_differs = 0
    # Inputs in the package's clip range [-2.95, 3.45] (pyit2fls does not clip).
    for x in rng.uniform(-2.95, 3.45, (60, 3)):
        d = {'x1': x[0], 'x2': x[1], 'x3': x[2]}
        tsk.algorithm = bench_peers._nie_tan
        nie_tan = tsk.evaluate(d)['f']
        assert abs(nie_tan - est.predict(x)) < 1e-12
        assert abs(nie_tan - system.output(x, np.concatenate([c, c]))) < 1e-12
        # Karnik-Mendel and EIASC return the centroid interval [y_l, y_r] (its midpoint
        # is the output): the extremes of sum w c / sum w over w_l in {lower_l, upper_l}.
        # The package's basis is [lower, upper] firings over one common factor, which
        # cancels in the ratio.
        beta = system.basis(x)
        lower, upper = beta[:8], beta[8:]
        assert np.all(upper >= lower)
        ys = [float(np.where(pick, upper, lower) @ c / np.where(pick, upper, lower).sum())
              for pick in itertools.product([False, True], repeat=8)]
        midpoint = 0.5 * (min(ys) + max(ys))
        for reducer in (pyit2fls.KM_algorithm, pyit2fls.EIASC_algorithm):
            tsk.algorithm = reducer
            assert abs(tsk.evaluate(d)['f'] - midpoint) < 1e-9
        km_differs += abs(midpoint - nie_tan) > 1e-3
    # The two type reductions differ (by up to about 0.3 on this rule base) at most points.
    assert km_differs > 30
    with pytest.raises(ValueError, match='unit input scales'):
        bench_peers.pyit2fls_rule_base(fuzzy.FuzzySettings(kind='t3'), c)
    with pytest.raises(ValueError, match='7 consequents for 8 rules'):
        bench_peers.pyit2fls_rule_base(settings, c[:7])


def _rollout_reference(x0, ub, f0, g0, T, clip):
    """Return the robot-mode linearization trajectory by array operations (the plain form)."""
    N = ub.shape[0]
    g0 = np.clip(g0, -clip, clip)
    xb = np.empty((N + 1, 3))
    xb[0] = x0
    xb[1:, 0] = x0[0] + T * np.cumsum(ub[:, 0])
    xb[1:, 1] = x0[1] + T * np.cumsum(ub[:, 1])
    base = f0 + g0[0] * (xb[:N, 0] - x0[0]) + g0[1] * (xb[:N, 1] - x0[1])
    fb = np.empty(N)
    x3 = x0[2]
    for i in range(N):
        xb[i, 2] = x3
        fb[i] = base[i] + g0[2] * (x3 - x0[2])
        x3 = x3 + T * fb[i] + T * xb[i, 1] * ub[i, 0] + 0.5 * T * T * ub[i, 0] * ub[i, 1]
    xb[N, 2] = x3
    return xb, fb, np.tile(g0, (N, 1))


@pytest.mark.parametrize('clip', [0.1, math.inf])
def test_robot_rollout_on_floats_equals_the_array_form(clip):
    from t3mpc_ros.core.mpc import RobotMPC, RobotMPCSettings
    mpc = RobotMPC(RobotMPCSettings(horizon=12, gradient_clip=clip))
    rng = np.random.default_rng(4)
    for _ in range(20):
        x0, ub = rng.normal(size=3), rng.normal(size=(12, 2))
        f0, g0 = float(rng.normal()), rng.normal(size=3)
        got = mpc._rollout(x0, ub, ('value', f0, g0, None))
        expected = _rollout_reference(x0, ub, f0, g0, mpc.settings.T, clip)
        for a, b in zip(got, expected):
            assert np.array_equal(a, b)


@pytest.mark.parametrize('model', ['chained', 'paper', 'unicycle'])
@pytest.mark.parametrize('substeps', [1, 4])
def test_compiled_rk4_equals_the_stage_calls(model, substeps):
    from t3mpc_ros.core.plants import make_plant, PlantSettings
    settings = PlantSettings(
        model=model, substeps=substeps, x0=(0.1, -0.2, 0.3),
        F=UnknownDynamicsSettings(terms=(Term('sin', 0.3, 1), Term('prod', 0.2, 1, 3))),
        d=DisturbanceSettings(constant=0.1, sinusoids=((0.2, 0.5, 0.3),)))
    plant = make_plant(settings)
    assert plant._compiled is not None
    rng = np.random.default_rng(6)
    for k in range(200):
        x = tuple(rng.uniform(-1.0, 1.0, 3).tolist())
        u = tuple(rng.normal(size=plant.n_inputs).tolist())
        noise = float(rng.normal())
        assert plant._compiled(k * 0.02, x, u, noise) == plant._integrate_stages(
            k * 0.02, x, u, noise)
    # The same failure where math cannot go on (an infinite state).
    for integrate in (plant._compiled, plant._integrate_stages):
        with pytest.raises((ValueError, OverflowError)):
            integrate(0.0, (math.inf, math.inf, math.inf), (1.0,) * plant.n_inputs, 0.0)


@pytest.mark.parametrize('name', ['chaotic', 'robot_perturbed'])
def test_closed_loop_run_pauses_the_collector_and_makes_no_cycles(name):
    import gc
    from t3mpc_ros.cli.files import load_scenario_mapping
    from t3mpc_ros.core.scenario import ClosedLoop, scenario_from_mapping
    data = load_scenario_mapping(name)
    data['duration'] = 4.0
    loop = ClosedLoop(scenario_from_mapping(data, name))
    gc.collect()
    assert gc.isenabled()
    loop.run()
    # Restored after the run, and nothing the run made needs the cyclic collector.
    assert gc.isenabled() and len(loop.trace.t) == 200
    assert gc.collect() == 0
    gc.disable()
    try:
        loop.run(10)
        assert not gc.isenabled()            # a paused collector stays paused
    finally:
        gc.enable()


def test_robot_qps_condensed_for_the_dense_solvers_have_the_packages_solution():
    # With tight OSQP tolerances the package's first moves are the exact solutions of its
    # sparse QPs; quadprog on the condensed QPs must find the same moves.
    import quadprog
    qps, times, statuses, _, n, m = bench_peers.record_robot_qps(
        8, {'eps_abs': 1e-10, 'eps_rel': 1e-10, 'max_iter': 1000000})
    assert statuses == {'solved': 8} and len(times) == 8 and (n, m) == (75, 175)
    for H, f, G, lo, hi, first in qps:
        C, b = bench_peers._inequalities(G, lo, hi)
        w = quadprog.solve_qp(H, -f, C.T, b)[0]
        assert np.max(np.abs(w[:2] - first)) < 1e-6
