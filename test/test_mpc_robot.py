"""Tests of the robot-mode MPC: model, limits, tracking, estimator, hard cases, bad inputs."""

import math

import numpy as np
import pytest

from t3mpc_ros.core.fuzzy import identification_target, OnlineEstimator
from t3mpc_ros.core.mpc import (chained_step, chained_to_command, command_to_chained,
                                kinematic_residual, reference_inputs, RobotMPC, RobotMPCSettings,
                                StandstillManoeuvre)
from t3mpc_ros.core.plants import (chained_to_unicycle_inputs, make_plant, PlantSettings,
                                   unicycle_to_chained_inputs)
from t3mpc_ros.core.references import make_reference, ReferenceSettings
from t3mpc_ros.core.settings import from_mapping, SettingsError

T = 0.02
SKIP = 100            # 2 s of transient excluded from the RMSE
# The perturbation of the issue: F(x) = 0.3 sin(x1), d(t) = 0.2 + 0.1 sin(0.5 t).
PERTURBATION_F = ({'kind': 'sin', 'coef': 0.3, 'i': 1},)
PERTURBATION_D = {'constant': 0.2, 'sinusoids': ((0.1, 0.5 / (2.0 * math.pi), 0.0),)}


def _run(mpc, plant, ref, steps, estimate='none', estimator=None):
    """
    Close the loop for `steps` samples; the plant gets (v, omega) or (u1, u2) by its kind.

    estimate: 'none' (fhat = 0), 'value' (estimator's fhat and gradient at the state, as the
    ROS node publishes them), 'oracle' (callable with the true F + d(t_k) and dF/dx).
    """
    N = mpc.settings.horizon
    unicycle = plant.settings.model == 'unicycle'
    errors, cmds, thetas, steps_out = [], [], [], []
    u_prev = np.zeros(2)
    for k in range(steps):
        z = plant.chained_state
        if estimate == 'value':
            est = (estimator.predict(z, u_prev), estimator.gradient(z, u_prev))
        elif estimate == 'oracle':
            d_now = plant.d(plant.t)

            def est(x, d_now=d_now):
                return plant.F(x) + d_now, plant.F.gradient(x)
        else:
            est = None
        res = mpc.step(z, ref.preview(k, N), ref.input_preview(k, N), est)
        plant.step(res.cmd if unicycle else res.u)
        z_next = plant.chained_state
        if estimator is not None:
            estimator.update(z, u_prev, identification_target(z, res.u, z_next, T))
        u_prev = res.u
        errors.append(z_next - ref.value(k + 1))
        cmds.append(res.cmd)
        thetas.append(plant.state[2] if unicycle else math.atan(z_next[1]))
        steps_out.append(res)
    return np.array(errors), np.array(cmds), np.array(thetas), steps_out


def _rmse(errors):
    return np.sqrt(np.mean(errors[SKIP:] ** 2, axis=0))


def _violations(cmds, s, cmd0=(0.0, 0.0)):
    """Largest excess over each bound (<= 0 means respected)."""
    dv = np.diff(np.vstack([cmd0, cmds]), axis=0) / s.T
    out = {'v': np.abs(cmds[:, 0]).max() - s.v_max,
           'omega': np.abs(cmds[:, 1]).max() - s.omega_max,
           'a': np.abs(dv[:, 0]).max() - s.a_max,
           'alpha': np.abs(dv[:, 1]).max() - s.alpha_max}
    if s.track_width > 0.0:
        wheel = np.abs(cmds[:, 0]) + 0.5 * s.track_width * np.abs(cmds[:, 1])
        out['wheel'] = wheel.max() - s.wheel_speed_max
    return out


def _feasible_reference(**kw):
    return make_reference(ReferenceSettings(kind='feasible', **kw))


# ---------------------------------------------------------------------------- settings
@pytest.mark.parametrize('field, value', [
    ('T', 0.0), ('horizon', 1), ('horizon', 2.5), ('q_weights', (1.0, 1.0)),
    ('q_weights', (1.0, -1.0, 1.0)), ('r_du', (0.0, 1.0)), ('r_u', (1.0, math.nan)),
    ('v_max', 0.0), ('omega_max', -1.0), ('a_max', math.inf), ('theta_max_deg', 90.0),
    ('theta_max_deg', 0.0), ('track_width', -0.3), ('bound_margin', 0.5),
    ('gradient_clip', -0.1), ('iterations', 0), ('max_iter', 0), ('reject_stop', 'brake'),
    ('fallback_decay', 1.5), ('standstill_max_attempts', -1), ('polish', 1)])
def test_settings_reject_bad_values_naming_the_field(field, value):
    with pytest.raises(SettingsError, match=r'RobotMPCSettings\.{}'.format(field)):
        RobotMPCSettings(**{field: value})


def test_settings_margin_must_be_reachable_within_one_sample():
    # 0.05 * 0.5 m/s > a_max T = 0.01: the tightened bound could not be reached in time.
    with pytest.raises(SettingsError, match='bound_margin'):
        RobotMPCSettings(bound_margin=0.05, a_max=0.5)
    RobotMPCSettings(bound_margin=0.02, a_max=0.5)


def test_settings_from_mapping_and_unknown_keys():
    s = from_mapping(RobotMPCSettings, {'horizon': 10, 'q_weights': [1, 2, 3],
                                        'gradient_clip': math.inf})
    assert s.horizon == 10 and s.q_weights == (1, 2, 3)
    with pytest.raises(SettingsError, match='unknown key'):
        from_mapping(RobotMPCSettings, {'horizn': 10})
    with pytest.raises(SettingsError, match='wheel_speed_max'):
        RobotMPCSettings(track_width=0.3, wheel_speed_max=0.0)


# ------------------------------------------------------------------------------- model
def test_discrete_map_is_exact_for_the_chained_plant():
    # F = const: the chained plant integrates a quadratic in t, which RK4 does exactly.
    plant = make_plant(PlantSettings(model='chained', x0=(0.3, -0.4, 0.2),
                                     F={'terms': ({'kind': 'const', 'coef': 0.7},)}))
    rng = np.random.default_rng(0)
    x = plant.chained_state
    for _ in range(20):
        u = rng.uniform(-1.0, 1.0, size=2)
        plant.step(u)
        x = chained_step(x, u, T, f=0.7)
        np.testing.assert_allclose(plant.chained_state, x, atol=1e-12)


def test_command_maps_agree_with_the_plants_module():
    rng = np.random.default_rng(1)
    for _ in range(20):
        z = np.array([0.0, rng.uniform(-2.0, 2.0), 0.0])
        u = rng.normal(size=2)
        np.testing.assert_allclose(chained_to_command(z[1], u),
                                   chained_to_unicycle_inputs(z, u), rtol=1e-12)
        cmd = rng.normal(size=2)
        pose = (0.0, 0.0, math.atan(z[1]))
        np.testing.assert_allclose(command_to_chained(z[1], cmd),
                                   unicycle_to_chained_inputs(pose, *cmd), rtol=1e-12)


def test_reference_helpers():
    ref = _feasible_reference()
    preview = ref.preview(10, 25)
    # Finite differences of a feasible reference give its held inputs (stages >= 1).
    np.testing.assert_allclose(reference_inputs(preview, T)[1:], ref.input_preview(11, 24),
                               atol=1e-9)
    assert kinematic_residual(preview, T) < 1e-9
    jump = preview.copy()
    jump[12:, 2] += 0.1
    assert kinematic_residual(jump, T) == pytest.approx(0.1 / T, rel=1e-6)


def test_prediction_follows_the_exact_map_with_a_state_dependent_estimate():
    # With iterations > 1 the linearization converges: the predicted states are the exact
    # discrete map applied to the planned inputs, with fhat evaluated along the way.
    s = RobotMPCSettings(iterations=4, eps_abs=1e-8, eps_rel=1e-8, gradient_clip=math.inf)
    mpc = RobotMPC(s)

    def fhat(x):
        return 0.2 + 0.1 * x[0] - 0.05 * x[2], np.array([0.1, 0.0, -0.05])

    ref = _feasible_reference(speed=0.3)
    x = np.array([0.05, 0.1, -0.05])
    res = mpc.step(x, ref.preview(0, s.horizon), ref.input_preview(0, s.horizon), fhat)
    assert res.status == 'solved' and res.linearizations == 4
    xs = [x]
    for u in res.predicted_u:
        xs.append(chained_step(xs[-1], u, T, fhat(xs[-1])[0]))
    np.testing.assert_allclose(res.predicted_x, np.array(xs), atol=1e-5)


def test_structural_zeros_at_rest_keep_the_sparsity_pattern():
    # From rest with zero reference inputs, the linearization has exact zeros in the x3 rows
    # (x2 = u1 = u2 = 0); they stay structural nonzeros so later updates still fit.
    s = RobotMPCSettings()
    mpc = RobotMPC(s)
    N = s.horizon
    ref = np.column_stack([0.004 * np.arange(1, N + 1), np.zeros(N), np.zeros(N)])
    res = mpc.step(np.zeros(3), ref, np.zeros((N, 2)))
    assert res.status == 'solved'
    vals = mpc._vals[mpc._perm]
    assert vals.size == mpc.nnz_A and np.count_nonzero(vals == 0.0) >= 3 * N
    x = np.zeros(3)
    for k in range(30):
        res = mpc.step(x, ref + 0.004 * (k + 1) * np.array([1.0, 0.0, 0.0]))
        assert res.status == 'solved'
        x = chained_step(x, res.u, T)
    assert res.predicted_u[:, 0].min() > 0.0     # driving forward along x1


# ----------------------------------------------------------------------------- tracking
def test_feasible_reference_is_tracked_within_0_03_after_2_s():
    # A feasible snake path (the chained form cannot turn beyond 90 deg, so this is the
    # "figure-eight-like" reference it can follow): u1r = 0.3, u2r = 0.4 cos(0.2 pi t).
    s = RobotMPCSettings()
    ref = _feasible_reference()
    plant = make_plant(PlantSettings(model='chained', x0=(0.0, 0.1, 0.05)))
    errors, cmds, _, steps = _run(RobotMPC(s), plant, ref, 1000)
    rmse = _rmse(errors)
    print('feasible reference, chained plant: RMSE after 2 s', rmse)
    assert np.all(rmse <= 0.03)
    assert all(st.status == 'solved' for st in steps)
    assert not any(st.infeasible_reference or st.standstill_condition for st in steps)
    assert max(_violations(cmds, s).values()) <= 1e-9


def test_reference_with_reversals_is_tracked():
    # u1r = 0.05 + 0.3 sin(0.2 pi t) changes sign: cusps of the path.
    s = RobotMPCSettings()
    ref = _feasible_reference(speed=0.05, speed_amplitude=0.3, speed_frequency_hz=0.1)
    u1r = np.array([ref.inputs(k)[0] for k in range(1000)])
    assert np.count_nonzero(np.diff(np.sign(u1r))) >= 4
    plant = make_plant(PlantSettings(model='unicycle'))
    errors, cmds, _, steps = _run(RobotMPC(s), plant, ref, 1000)
    rmse = _rmse(errors)
    print('reference with reversals, unicycle: RMSE after 2 s', rmse)
    assert np.all(rmse <= 0.03)
    assert all(st.status == 'solved' for st in steps)


@pytest.mark.parametrize('wheels', [False, True])
def test_unicycle_never_exceeds_its_bounds(wheels):
    # The reference asks for up to 67 deg of heading (beyond theta_max = 60) and the start
    # is off the path, so the speed, turn-rate, acceleration and heading limits all bind.
    kw = {'track_width': 0.3, 'wheel_speed_max': 0.45} if wheels else {}
    s = RobotMPCSettings(**kw)
    ref = _feasible_reference(speed=0.4, speed_amplitude=0.1, steer_amplitude=1.5)
    assert math.degrees(math.atan(np.abs(ref.preview(0, 1000)[:, 1]).max())) > 65.0
    plant = make_plant(PlantSettings(model='unicycle', x0=(0.0, 0.3, 0.5)))
    mpc = RobotMPC(s)
    _, cmds, thetas, _ = _run(mpc, plant, ref, 1000)
    viol = _violations(cmds, s)
    print('unicycle bounds (wheels={}): max excess {}, max |theta| {:.6f} deg, max clip {:.2e}'
          .format(wheels, viol, math.degrees(np.abs(thetas).max()), mpc.counters.max_clip))
    assert max(viol.values()) <= 1e-9
    # The limits are reached (the test would not show anything otherwise).
    assert viol['wheel' if wheels else 'v'] > -1e-6
    assert viol['a'] > -1e-6 and viol['alpha'] > -1e-6
    assert np.abs(thetas).max() <= math.radians(s.theta_max_deg) + 1e-9
    assert np.abs(thetas).max() >= math.radians(s.theta_max_deg) - 1e-3


def test_every_returned_command_is_feasible_from_random_situations():
    s = RobotMPCSettings(track_width=0.3, wheel_speed_max=0.6)
    mpc = RobotMPC(s)
    rng = np.random.default_rng(7)
    N = s.horizon
    for trial in range(150):
        v0 = rng.uniform(-s.v_max, s.v_max)
        w0 = rng.uniform(-1.0, 1.0) * min(s.omega_max,
                                          (s.wheel_speed_max - abs(v0)) / 0.15)
        mpc.reset((v0, w0))
        x = np.array([rng.normal(), rng.uniform(-0.5, 0.5), rng.normal()])
        ref = x + np.cumsum(rng.normal(scale=0.05, size=(N, 3)), axis=0)
        estimate = (rng.normal(scale=0.3), rng.normal(scale=0.2, size=3))
        res = mpc.step(x, ref, None, estimate)
        v, w = res.cmd
        assert abs(v) <= s.v_max and abs(w) <= s.omega_max
        assert abs(v) + 0.15 * abs(w) <= s.wheel_speed_max + 1e-12
        assert abs(v - v0) <= s.a_max * T + 1e-12
        assert abs(w - w0) <= s.alpha_max * T + 1e-12
        np.testing.assert_allclose(res.u, command_to_chained(x[1], res.cmd))


def test_a_command_on_the_wheel_limit_again_is_kept_not_a_division_by_zero():
    # Found by simulate with wheel limits (test_simulate): the previous command sat on the
    # wheel diamond up to round-off and the candidate was the same point, so the back-off
    # along the segment divided 0 by 0 and the step raised ZeroDivisionError.
    s = RobotMPCSettings(track_width=0.4, wheel_speed_max=0.45)
    mpc = RobotMPC(s)
    w = 0.5
    v = 0.45 - 0.2 * w + 1e-12            # on the limit, 1e-12 over (inside round-off)
    mpc.reset((v, w))
    v1, w1, clip = mpc._limit(v, w, 0.0)
    assert (v1, w1) == (v, w) and clip == 0.0
    assert abs(v1) + 0.2 * abs(w1) <= 0.45 + 1e-9


# ---------------------------------------------------------------------------- estimator
def _perturbed_runs(v_max: float):
    """
    Track a feasible snake at u1r = 0.5 m/s under F = 0.3 sin(x1), d = 0.2 + 0.1 sin(0.5 t).

    Three estimates of F + d: none (fhat = 0), the online T3-FLS, and the exact value
    (oracle), given as value + gradient at the state as the estimator node publishes it.
    Returns {mode: RMSE after 2 s per chained state} and {mode: fallback count}.
    """
    s = RobotMPCSettings(v_max=v_max)
    results, fallbacks = {}, {}
    for mode in ('none', 'value', 'oracle'):
        plant = make_plant(PlantSettings(model='chained', x0=(0.0, 0.1, 0.05),
                                         F={'terms': PERTURBATION_F}, d=PERTURBATION_D))
        estimator = OnlineEstimator() if mode == 'value' else None
        errors, _, _, steps = _run(RobotMPC(s), plant, _feasible_reference(speed=0.5), 1500,
                                   mode, estimator)
        results[mode] = _rmse(errors)
        fallbacks[mode] = sum(st.fallback for st in steps)
    print('v_max {}, RMSE after 2 s: fhat = 0 {}, T3-FLS {}, exact F + d {}'.format(
        v_max, results['none'], results['value'], results['oracle']))
    return results, fallbacks


def test_t3fls_estimate_improves_x3_tracking_under_the_perturbation():
    # v_max = 1 m/s: the drift reaches 0.6 m/s sideways, so a slower robot cannot
    # compensate it at all (next test).  x2 must deviate by about (F + d) / u1 to hold x3,
    # so the x2 error is structural.
    results, fallbacks = _perturbed_runs(1.0)
    assert max(fallbacks.values()) <= 15
    assert results['value'][2] < 0.5 * results['none'][2]
    assert results['value'][0] < results['none'][0]
    assert results['oracle'][2] < 0.5 * results['none'][2]


def test_where_the_estimate_cannot_help_a_drift_faster_than_the_robot():
    # v_max = 0.5 m/s against a drift of up to 0.6 m/s: no controller holds the reference,
    # not even one given the exact F + d.  The README quotes these numbers (x1 RMSE after
    # 2 s: 2.74 with fhat = 0, 2.80 with the T3-FLS, 2.79 exact; x3: 0.34, 0.25, 0.24): the
    # estimate still lowers the x3 error but costs x1.
    results, _ = _perturbed_runs(0.5)
    assert min(r[0] for r in results.values()) > 1.0       # nobody holds x1
    assert results['value'][0] >= results['none'][0]      # the estimate does not rescue it
    assert results['value'][2] < results['none'][2]       # but x3 still improves


# --------------------------------------------------------------------------- hard cases
def test_standstill_lateral_offset_is_detected_and_the_robot_reaches_the_goal():
    s = RobotMPCSettings()
    mpc = RobotMPC(s)
    N = s.horizon
    plant = make_plant(PlantSettings(model='unicycle', x0=(0.0, 0.3, 0.0)))   # z = (0, 0, .3)
    goal = np.zeros((N, 3))
    cmds, flags, manoeuvre, thetas = [], [], [], []
    for _ in range(800):
        res = mpc.step(plant.chained_state, goal)
        plant.step(res.cmd)
        cmds.append(res.cmd)
        flags.append(res.standstill_condition)
        manoeuvre.append(res.manoeuvre)
        thetas.append(plant.state[2])
    z = plant.chained_state
    print('standstill (0, 0, 0.3) -> goal 0: final state {}, manoeuvre steps {}'.format(
        z, sum(manoeuvre)))
    assert flags[0] and manoeuvre[0] and mpc.counters.manoeuvres == 1
    assert np.all(np.abs(z) <= 0.01)
    assert abs(cmds[-1][0]) < 1e-3 and not manoeuvre[-1]
    assert max(_violations(np.array(cmds), s).values()) <= 1e-9
    assert np.abs(thetas).max() <= math.radians(s.theta_max_deg)


def test_standstill_without_manoeuvre_is_reported_on_every_step_at_rest():
    # Brockett: linearized at rest, x3 is not controllable and the QP returns u = 0 (to
    # round-off).  Without the manoeuvre the condition must be reported on every step at
    # rest, never silently.  (The RTI amplifies the solver's round-off through the shifted
    # plan and eventually leaves the rest point on its own, uncontrolled; the flag then
    # clears because the robot moves.)
    s = RobotMPCSettings(standstill_max_attempts=0)
    mpc = RobotMPC(s)
    x = np.array([0.0, 0.0, 0.3])
    flags, expected = [], []
    for k in range(100):
        at_rest = abs(mpc.cmd_prev[0]) <= s.standstill_speed
        res = mpc.step(x, np.zeros((s.horizon, 3)))
        expected.append(at_rest and abs(x[2]) > s.standstill_tolerance)
        flags.append(res.standstill_condition)
        assert not res.manoeuvre
        if k < 10:
            assert np.abs(res.cmd).max() < 1e-9       # u = 0 while linearized at rest
        x = chained_step(x, res.u, T)
    assert flags == expected and all(flags[:10])
    assert mpc.counters.standstill == sum(flags) and mpc.counters.manoeuvres == 0


def test_standstill_manoeuvre_reference_is_feasible_and_within_limits():
    s = RobotMPCSettings()
    m = StandstillManoeuvre(np.array([0.1, 0.2, 0.4]), np.array([0.0, 0.1, 0.0]), s)
    r, u = m.preview(-1, m.steps + 1)        # r at steps 0..steps, u at -1..steps-1
    assert kinematic_residual(r, T) < 1e-3
    np.testing.assert_allclose(r[0], [0.1, 0.2, 0.4], atol=1e-12)
    np.testing.assert_allclose(r[-1], [0.0, 0.1, 0.0], atol=1e-12)
    c = np.sqrt(1.0 + r[1:, 1] ** 2)
    assert np.abs(u[1:, 0] * c).max() <= 0.5 * s.v_max + 1e-9
    assert np.abs(np.arctan(r[:, 1])).max() < math.radians(s.theta_max_deg)


def test_infeasible_reference_is_flagged_and_its_feasible_part_tracked():
    # r1 moves at 0.3 m/s, r2 = 0, and r3 jumps by 0.1 m every 2 s: not kinematically
    # feasible (r3' != r2 r1' at the jumps).
    s = RobotMPCSettings()
    N = s.horizon
    mpc = RobotMPC(s)
    plant = make_plant(PlantSettings(model='unicycle'))

    def ref_at(k):
        return np.array([0.3 * k * T, 0.0, 0.1 * ((k * T) // 2.0 % 2)])

    flags, errors_after_jump, cmds = [], [], []
    for k in range(500):
        preview = np.array([ref_at(k + i) for i in range(1, N + 1)])
        res = mpc.step(plant.chained_state, preview)
        plant.step(res.cmd)
        flags.append(res.infeasible_reference)
        cmds.append(res.cmd)
        if (k + 1) % 100 == 70:      # 1.4 s after a jump, before the next is previewed
            errors_after_jump.append(abs(plant.chained_state[2] - ref_at(k + 1)[2]))
        assert res.status == 'solved' and np.isfinite(res.cmd).all()
    flags = np.array(flags)
    # Flagged exactly while a jump lies between two rows of the preview r_{k+1}..r_{k+N}.
    expected = np.array([any((k + i) % 100 == 0 for i in range(2, N + 1)) for k in range(500)])
    np.testing.assert_array_equal(flags, expected)
    assert mpc.counters.infeasible_reference == expected.sum()
    print('infeasible reference: |x3 error| 1.4 s after each jump', errors_after_jump)
    assert max(errors_after_jump) < 0.01
    assert max(_violations(np.array(cmds), s).values()) <= 1e-9


# ----------------------------------------------------------------------- bad inputs
def test_failed_qp_falls_back_to_a_bounded_decaying_command():
    s = RobotMPCSettings(max_iter=1)
    mpc = RobotMPC(s)
    mpc.reset((0.4, 0.5))
    ref = _feasible_reference()
    prev = np.array([0.4, 0.5])
    for k in range(40):
        res = mpc.step(np.array([0.0, 0.1, 0.0]), ref.preview(k, s.horizon))
        assert res.fallback and res.status == 'fallback_maximum_iterations_reached'
        assert np.all(np.abs(res.cmd - prev) <= [s.a_max * T + 1e-12, s.alpha_max * T + 1e-12])
        assert np.all(np.abs(res.cmd) <= np.abs(prev) + 1e-12)       # decays
        prev = res.cmd
    assert np.abs(prev).max() < 1e-2
    assert mpc.counters.fallbacks == 40
    assert mpc.counters.statuses == {'fallback_maximum_iterations_reached': 40}


def test_fallbacks_in_a_run_use_the_shifted_plan_and_stay_bounded():
    # With 75 OSQP iterations some QPs fail; they use the previous plan's next input.
    s = RobotMPCSettings(max_iter=75)
    mpc = RobotMPC(s)
    plant = make_plant(PlantSettings(model='unicycle', x0=(0.0, 0.05, 0.1)))
    errors, cmds, _, steps = _run(mpc, plant, _feasible_reference(), 600)
    n_fallback = sum(st.fallback for st in steps)
    assert 0 < n_fallback < 100
    assert max(_violations(cmds, s).values()) <= 1e-9
    assert np.all(_rmse(errors) <= 0.03)


def test_the_reduced_equilibration_misses_a_tight_iteration_limit_no_more_than_osqps(
        monkeypatch):
    # OSQP_SCALING (4 Ruiz iterations, OSQP re-runs them on every update of A) against
    # OSQP's default of 10, on the same closed loop with 75 iterations per QP: no more QPs
    # may end at the limit (with 2 or 3 iterations about 4-6x as many did).
    from t3mpc_ros.core.mpc import robot as robot_mpc
    counts = {}
    for scaling in (10, robot_mpc.OSQP_SCALING):
        monkeypatch.setattr(robot_mpc, 'OSQP_SCALING', scaling)
        mpc = RobotMPC(RobotMPCSettings(max_iter=75))
        plant = make_plant(PlantSettings(model='unicycle', x0=(0.0, 0.05, 0.1)))
        steps = _run(mpc, plant, _feasible_reference(), 600)[3]
        counts[scaling] = sum(st.fallback for st in steps)
        assert mpc._solver._solver.get_settings().scaling == scaling
    assert robot_mpc.OSQP_SCALING < 10
    assert counts[robot_mpc.OSQP_SCALING] <= counts[10]


def test_infeasible_qp_falls_back_and_the_speed_bound_wins():
    # A previous command of 2 m/s (e.g. from odometry) cannot slow to 0.5 m/s in one
    # sample: the QP is primal infeasible; the command is bounded anyway.
    s = RobotMPCSettings()
    mpc = RobotMPC(s)
    mpc.reset((2.0, 0.0))
    ref = _feasible_reference()
    res = mpc.step(np.array([0.0, 0.0, 0.0]), ref.preview(0, s.horizon))
    assert res.fallback and res.status.startswith('fallback_primal_infeasible')
    assert abs(res.cmd[0]) <= s.v_max and abs(res.cmd[1]) <= s.omega_max
    res = mpc.step(np.array([0.01, 0.0, 0.0]), ref.preview(1, s.horizon))
    assert res.status == 'solved' and abs(res.cmd[0] - s.v_max) <= s.a_max * T + 1e-12


@pytest.mark.parametrize('bad', ['state', 'reference', 'u_ref', 'fhat', 'gradient',
                                 'callable'])
def test_nonfinite_inputs_are_rejected_with_a_safe_ramp(bad):
    s = RobotMPCSettings()
    mpc = RobotMPC(s)
    N = s.horizon
    mpc.reset((0.3, -0.4))
    x = np.array([0.0, 0.1, 0.0])
    ref = _feasible_reference().preview(0, N)
    u_ref, est = None, (0.1, np.zeros(3))
    if bad == 'state':
        x = np.array([0.0, math.nan, 0.0])
    elif bad == 'reference':
        ref = ref.copy()
        ref[3, 2] = math.inf
    elif bad == 'u_ref':
        u_ref = np.full((N, 2), math.nan)
    elif bad == 'fhat':
        est = (math.nan, np.zeros(3))
    elif bad == 'gradient':
        est = (0.0, np.array([0.0, math.inf, 0.0]))
    else:
        def est(z):
            return (math.nan if z[0] > 0.0 else 0.0), np.zeros(3)
    res = mpc.step(x, ref, u_ref, est)
    assert res.status == 'rejected_nonfinite' and res.fallback
    assert mpc.counters.rejected == 1 and mpc.counters.statuses == {'rejected_nonfinite': 1}
    # Decelerating towards zero at the limits: 0.3 - a_max T and -0.4 + alpha_max T.
    np.testing.assert_allclose(res.cmd, [0.3 - s.a_max * T, -0.4 + s.alpha_max * T])
    res = mpc.step(np.array([0.0, 0.1, 0.0]), _feasible_reference().preview(0, N))
    assert res.status == 'solved'


def test_nonfinite_state_with_zero_stop_returns_exactly_zero():
    mpc = RobotMPC(RobotMPCSettings(reject_stop='zero'))
    mpc.reset((0.3, 0.2))
    res = mpc.step(np.array([math.inf, 0.0, 0.0]), np.zeros((25, 3)))
    assert res.status == 'rejected_nonfinite'
    np.testing.assert_array_equal(res.cmd, [0.0, 0.0])
    np.testing.assert_array_equal(res.u, [0.0, 0.0])


def test_malformed_arguments_raise():
    mpc = RobotMPC(RobotMPCSettings(horizon=5))
    with pytest.raises(ValueError, match='ref_preview'):
        mpc.step(np.zeros(3), np.zeros((4, 3)))
    with pytest.raises(ValueError, match='u_ref_preview'):
        mpc.step(np.zeros(3), np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match='gradient'):
        mpc.step(np.zeros(3), np.zeros((5, 3)), None, (0.0, np.zeros(2)))
    with pytest.raises(ValueError, match='estimate'):
        mpc.step(np.zeros(3), np.zeros((5, 3)), None, 0.5)
    with pytest.raises(ValueError, match='cmd_prev'):
        mpc.reset((math.nan, 0.0))
