"""Tests of the paper-mode constrained MPC against (43), an exact QP solver and its bounds."""

import math

import numpy as np
import pytest
import quadprog

from t3mpc_ros.core.mpc import discrete_model, PaperMPC, PaperMPCSettings
from t3mpc_ros.core.settings import SettingsError


def _reference(k0, ny, T=0.02):
    t = (k0 + 1 + np.arange(ny)) * T
    return np.stack([np.sin(t), np.sin(2 * t), np.cos(t)], axis=1)


def test_prediction_matches_simulation_of_augmented_model():
    mpc = PaperMPC(PaperMPCSettings(ny=8, nu=5))
    rng = np.random.default_rng(1)
    x, v_prev, d = rng.normal(size=3), rng.normal(size=3), 0.7
    dv = rng.normal(size=5 * 3)
    Ad, Bd, Dd = discrete_model(mpc.settings)
    xs, v, ys = x.copy(), v_prev.copy(), []
    for i in range(8):
        if i < 5:
            v = v + dv[3 * i:3 * i + 3]
        xs = Ad @ xs + Bd @ v + Dd * d
        ys.append(xs.copy())
    predicted = mpc.Phi @ np.concatenate([x, v_prev]) + mpc.Gamma @ dv + mpc.Psi_unit * d
    np.testing.assert_allclose(predicted, np.concatenate(ys), atol=1e-12)


def test_exact_discretization_integrates_the_model():
    # x' = A x + B v with v constant: x3(T) = x3 + alpha (x1 T + v1 T^2 / 2) + V T.
    s = PaperMPCSettings()
    Ad, Bd, _ = discrete_model(s)
    x, v = np.array([0.3, -0.2, 0.1]), np.array([1.0, 0.5, -0.4])
    T, a = s.T, s.alpha
    expected = np.array([x[0] + v[0] * T, x[1] + v[1] * T,
                         x[2] + a * (x[0] * T + v[0] * T * T / 2) + v[2] * T])
    np.testing.assert_allclose(Ad @ x + Bd @ v, expected, atol=1e-15)
    _, Bd_paper, _ = discrete_model(PaperMPCSettings(discretization='paper'))
    assert abs(Bd_paper[2, 0] - Bd[2, 0]) == pytest.approx(a * T * T / 2)


def test_unconstrained_qp_equals_equation_43():
    s = PaperMPCSettings(ny=10, nu=10, eps_abs=1e-9, eps_rel=1e-9, polish=True)
    mpc = PaperMPC(s)
    rng = np.random.default_rng(2)
    for trial in range(5):
        x = rng.normal(size=3)
        mpc.reset(rng.normal(size=3))
        v_prev = mpc.v_prev.copy()
        w = _reference(trial * 7, s.ny)
        xi = np.concatenate([x, v_prev])
        G, Q, R = mpc.Gamma, mpc.Q, mpc.R
        # (43) written out independently of the class's H and g.
        dv43 = np.linalg.solve(G.T @ Q @ G + R, G.T @ Q @ (w.reshape(-1) - mpc.Phi @ xi))
        np.testing.assert_allclose(mpc.unconstrained(x, v_prev, w), dv43, atol=1e-9)
        result = mpc.solve(x, w)
        assert result.status == 'solved'
        np.testing.assert_allclose(result.v, v_prev + dv43[:3], atol=1e-5)


def _quadprog_solve(mpc, x, v_prev, w):
    """Solve the step's QP exactly with quadprog (dense active set); return dV and slacks."""
    P, g, A, lower, upper = mpc.qp(x, v_prev, w)
    finite_hi, finite_lo = upper < 1e29, lower > -1e29
    # quadprog: min 1/2 z'Gz - a'z s.t. C'z >= b.
    C = np.vstack([-A[finite_hi], A[finite_lo]])
    b = np.concatenate([-upper[finite_hi], lower[finite_lo]])
    z = quadprog.solve_qp(P, -g, C.T, b)[0]
    return z[:mpc.n_dv], z[mpc.n_dv:]


def _plan_violation(s, x, v_prev, plan, d=0.0):
    """
    Return the largest bound excess of a whole plan dV, checked independently of the class.

    The moves, the inputs they add up to and the outputs they predict (simulated with the
    discrete model, as the first test does) against du, u and y bounds.
    """
    Ad, Bd, Dd = discrete_model(s)
    moves = plan.reshape(s.nu, 3)
    excess, xs, v = [], np.asarray(x, float), np.asarray(v_prev, float)
    for i in range(s.ny):
        if i < s.nu:
            excess += [moves[i] - s.du_max, s.du_min - moves[i]]
            v = v + moves[i]
            excess += [v - s.u_max, s.u_min - v]
        xs = Ad @ xs + Bd @ v + Dd * d
        excess += [xs - s.y_max, s.y_min - xs]
    return float(np.max(np.concatenate(excess)))


@pytest.mark.parametrize('y_soft', [True, False])
@pytest.mark.parametrize('seed', range(6))
def test_constrained_solution_matches_exact_solver(seed, y_soft):
    rng = np.random.default_rng(100 + seed)
    s = PaperMPCSettings(ny=8, nu=4, u_min=(-2.0, -2.0, -2.0), u_max=(2.0, 2.0, 2.0),
                         du_min=(-0.5, -0.5, -0.5), du_max=(0.5, 0.5, 0.5),
                         y_min=(-3.0, -3.0, -3.0), y_max=(3.0, 3.0, 3.0),
                         r2_weights=(0.01, 0.01, 0.01), y_soft=y_soft,
                         eps_abs=1e-9, eps_rel=1e-9, polish=True, max_iter=20000)
    mpc = PaperMPC(s)
    x = rng.uniform(-1.5, 1.5, size=3)
    v_prev = rng.uniform(-1.5, 1.5, size=3)
    w = rng.uniform(-4.0, 4.0, size=(s.ny, 3))   # far references: constraints active
    mpc.reset(v_prev)
    exact, slack = _quadprog_solve(mpc, x, v_prev, w)
    result = mpc.solve(x, w)
    assert result.status == 'solved'
    # Feasible instances: the soft bounds' exact penalty gives the hard solution, s = 0.
    assert slack.size == (3 if y_soft else 0) and np.all(np.abs(slack) <= 1e-7)
    assert result.slack <= 1e-6
    # The whole plan, as OSQP returned it (before any projection), is the exact optimum,
    # and it respects every du, u and y bound over the horizon.
    np.testing.assert_allclose(result.plan, exact, atol=1e-5)
    assert _plan_violation(s, x, v_prev, result.plan) <= 1e-6
    # ... and some bound is active at the optimum (largest excess ~ 0, not negative), or
    # this would not test the constraints.
    assert -1e-6 < _plan_violation(s, x, v_prev, exact) <= 1e-9
    # What is applied is the plan's first move, moved by at most the solver tolerance.
    np.testing.assert_allclose(result.v, v_prev + result.plan[:3], atol=1e-6)
    assert result.clip <= 1e-6


def test_closed_loop_respects_every_bound():
    s = PaperMPCSettings(ny=10, nu=5, u_min=(-2.0, -2.0, -2.0), u_max=(2.0, 2.0, 2.0),
                         du_min=(-0.2, -0.2, -0.2), du_max=(0.2, 0.2, 0.2))
    mpc = PaperMPC(s)
    x = np.array([2.0, -1.0, 1.5])
    Ad, Bd, _ = discrete_model(s)
    v_prev = np.zeros(3)
    n_active, max_clip = 0, 0.0
    for k in range(500):
        w = 3.0 * np.sign(np.sin(0.01 * (k + 1 + np.arange(s.ny))))[:, None] * np.ones(3)
        result = mpc.solve(x, w)
        assert not result.fallback
        assert np.all(result.v <= 2.0 + 1e-12) and np.all(result.v >= -2.0 - 1e-12)
        dv = result.v - v_prev
        assert np.all(np.abs(dv) <= 0.2 + 1e-12)
        # The QP's own solution already respects the bounds (to OSQP's tolerance): the
        # projection that guarantees the applied bounds only removes round-off.
        assert _plan_violation(s, x, v_prev, result.plan) <= 10 * s.eps_abs
        assert result.clip <= 10 * s.eps_abs
        max_clip = max(max_clip, result.clip)
        n_active += result.active
        v_prev = result.v
        x = Ad @ x + Bd @ result.v
    assert n_active > 50      # the test exercises active constraints
    assert mpc.counters.max_clip == max_clip


def test_solver_failure_gives_counted_bounded_fallback():
    s = PaperMPCSettings(max_iter=1, u_min=(-2.0, -2.0, -2.0), u_max=(2.0, 2.0, 2.0),
                         du_min=(-0.5, -0.5, -0.5), du_max=(0.5, 0.5, 0.5))
    mpc = PaperMPC(s)
    result = mpc.solve(np.array([5.0, -5.0, 5.0]), 10.0 * np.ones((s.ny, 3)))
    assert result.fallback and result.status.startswith('fallback_')
    assert mpc.counters.fallbacks == 1
    assert np.all(np.abs(result.v) <= 0.5 + 1e-12)   # |dv| bound from v_prev = 0


def test_nonfinite_inputs_give_zero_command():
    mpc = PaperMPC(PaperMPCSettings())
    w = np.zeros((10, 3))
    for x, ref, fhat in (([math.nan, 0, 0], w, 0.0), ([0, 0, 0], np.full_like(w, math.inf), 0.0)):
        result = mpc.step(np.array(x, float), ref, fhat)
        assert result.status == 'rejected_nonfinite'
        assert np.all(result.command == 0.0)
    assert mpc.counters.rejected == 2
    result = mpc.two_input_command(np.zeros(3), w, math.nan)
    assert np.isfinite(result.command).all()


def test_three_input_command_cancels_estimate():
    s = PaperMPCSettings()
    mpc = PaperMPC(s)
    x = np.array([0.4, 0.2, -0.1])
    result = mpc.step(x, _reference(0, s.ny), fhat=1.25)
    assert result.command[2] == pytest.approx(result.v[2] + s.alpha * x[0] - 1.25)


def test_two_input_guard_is_bounded_near_singularity():
    s = PaperMPCSettings(u_min=(-2.0, -2.0, -2.0), u_max=(2.0, 2.0, 2.0))
    mpc = PaperMPC(s)
    for x2 in (1e-12, -1e-6, 0.01, 0.2):
        result = mpc.two_input_command(np.array([0.0, x2, 1.0]), np.ones((s.ny, 3)), 3.0)
        assert np.isfinite(result.command).all() and abs(result.command[0]) <= 2.0
        assert result.singular == (abs(x2) < s.x2_min)


@pytest.mark.parametrize('kwargs, name', [
    ({'nu': 12, 'ny': 10}, 'nu'), ({'T': 0.0}, 'T'), ({'r_weights': (0.0, 1.0, 1.0)}, 'r_weights'),
    ({'u_min': (1.0, -1.0, -1.0)}, 'u_min'), ({'u_max': (-3.0, 1.0, 1.0)}, 'u_max'),
    ({'discretization': 'euler'}, 'discretization'), ({'q_weights': (1.0, 1.0)}, 'q_weights'),
])
def test_bad_settings_name_the_field(kwargs, name):
    with pytest.raises(SettingsError, match=name):
        PaperMPCSettings(**kwargs)
