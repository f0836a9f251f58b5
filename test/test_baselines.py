"""The fuzzy sliding-mode baselines and the comparison's controller variants (issue 12)."""

import math

import numpy as np
import pytest
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.core.baselines import (PaperFuzzySMC, RobotFuzzySMC, SMCSettings, switching_gain,
                                      switching_map)
from t3mpc_ros.core.mpc import PaperMPCSettings, RobotMPCSettings
from t3mpc_ros.core.scenario import metrics, scenario_from_mapping
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.offline.simulate import run_one


def _nominal(name, duration, x0=None, **changes):
    """Scenario mapping with F = d = 0 (the nominal plant), no noise."""
    data = load_scenario_mapping(name)
    plant = dict(data['plant'], F={'terms': []}, d={})
    if x0 is not None:
        plant['x0'] = x0
    data.update(plant=plant, duration=duration, **changes)
    return data


def _loop(controller, data, **smc_fields):
    mapping = cmp.configure(controller, data, cmp.nominal(controller, data['model']))
    scenario = scenario_from_mapping(mapping, data['name'])
    smc = None
    if controller.startswith('smc'):
        smc = cmp.smc_settings(controller, scenario, cmp.nominal(controller, data['model']))
        if smc_fields:
            smc = SMCSettings(**dict(smc.__dict__, **smc_fields))
    loop = cmp.VariantLoop(scenario, controller, smc)
    trace = loop.run()
    return loop, trace, metrics(scenario, trace)


def test_type1_switching_map_is_the_boundary_layer_saturation():
    x = np.linspace(-3.0, 3.0, 601)
    assert np.max(np.abs(switching_map(x, 't1') - np.clip(x, -1.0, 1.0))) < 1e-15
    assert switching_gain('t1') == 1.0


def test_it2_switching_map_is_the_nie_tan_average_computed_by_hand():
    # x = 0.3: Z has r = 0.3, P has r = 0.7, N is outside its support.  Nie-Tan: each
    # firing is the mean of the upper (1 - r**2) and lower (1 - r**0.5) grades.
    z = 0.5 * ((1 - 0.3 ** 2) + (1 - 0.3 ** 0.5))
    p = 0.5 * ((1 - 0.7 ** 2) + (1 - 0.7 ** 0.5))
    assert switching_map(0.3, 'it2', 2.0) == pytest.approx(p / (z + p), abs=1e-14)
    x = np.linspace(-1.0, 1.0, 2001)
    psi = switching_map(x, 'it2', 2.0)
    assert np.max(np.abs(psi + psi[::-1])) < 1e-14               # odd
    assert np.all(np.diff(psi) > 0.0)                             # increasing
    assert psi[0] == pytest.approx(-1.0) and psi[-1] == pytest.approx(1.0)
    assert np.all(switching_map(np.array([1.5, 7.0]), 'it2') == 1.0)
    # L bounds psi(x) / x everywhere in the layer (it is sup psi / x plus 1 %).
    pos = x[x > 0]
    ratio = switching_map(pos, 'it2') / pos
    assert np.max(ratio) <= switching_gain('it2') <= 1.02 * np.max(ratio)


def test_settings_enforce_the_chattering_bound():
    with pytest.raises(SettingsError, match='rho'):
        SMCSettings(eta=40.0, k=1.0, phi=0.05)                   # T (40 + 20) = 1.2
    with pytest.raises(SettingsError, match='k3'):
        SMCSettings(eta3=60.0)
    s = SMCSettings.from_rate(1.0, 0.3, 0.5, kind='it2', phi=0.2)
    assert s.rho == pytest.approx(1.0) and s.rho3 == pytest.approx(0.5)
    assert s.eta == pytest.approx(0.3 / 0.02)
    # Any layer width: a thin one (where the default k alone would chatter) too.
    for phi in (1e-3, 0.0142, 5.0):
        assert SMCSettings.from_rate(0.7, 0.99, 0.1, phi=phi, phi3=phi).rho == \
            pytest.approx(0.7)
    with pytest.raises(SettingsError, match='kind'):
        SMCSettings(kind='t3')


@pytest.mark.parametrize('controller', ['smc-t1', 'smc-it2'])
def test_unperturbed_surface_follows_the_reaching_law_into_the_layer(controller):
    # Nominal three-input plant (F = d = 0), sine reference, an initial error outside the
    # layer.  Derivation (baselines docstring): s[k+1] = s[k] - T (eta s + k psi(s / phi))
    # exactly in x1, x2, and in x3 up to the estimate (~0 here).  rho <= 1: |s| never grows
    # and never changes sign, so once in the layer it stays (no chattering).
    data = _nominal('unconstrained', 4.0, x0=[0.5, -0.5, 1.5])
    loop, trace, result = _loop(controller, data)
    st = loop.smc.settings
    s = np.asarray(loop.surface)
    predicted = s[:-1] - st.T * loop.smc.reach(s[:-1])
    assert np.max(np.abs(s[1:] - predicted)) < 1e-9
    assert np.max(np.abs(np.asarray(trace.fhat))) < 1e-9
    assert np.all(np.abs(s[1:]) <= np.abs(s[:-1]) + 1e-12)
    assert np.all(s[1:] * s[:-1] >= -1e-18)                       # no sign change
    outside = np.abs(s) > st.phi
    assert outside[0].any()                                       # it started outside
    # Reached within (|s0| - phi) / (T (k + eta phi)) steps, then stays inside.
    bound = int(np.ceil(np.max((np.abs(s[0]) - st.phi) / (st.T * (st.k + st.eta * st.phi)))))
    assert not outside[bound + 1:].any()
    # It stabilises the nominal plant: on the surface e' = -lam e, so the error vanishes.
    err = np.abs(np.asarray(trace.z) - np.asarray(trace.r))
    assert np.max(err[-1]) < 1e-4 < np.max(err[0])
    assert max(result['rmse_after_settle']) < 0.01
    assert result['max_bound_violation'] == 0.0


def test_perturbed_surface_stays_in_the_boundary_layer():
    # F + d of the paper scenario, learned online: the band T max|Delta| / rho is inside phi.
    data = load_scenario_mapping('unconstrained')
    data['duration'] = 6.0
    loop, trace, result = _loop('smc-t1', data)
    s = np.asarray(loop.surface)[np.asarray(trace.t) >= 2.0]
    assert np.max(np.abs(s)) <= loop.smc.settings.phi
    assert result['fallbacks'] == 0


@pytest.mark.parametrize('controller', ['smc-t1', 'smc-it2'])
def test_paper_mode_baselines_respect_the_mpc_bounds(controller):
    # The pulse scenario's |v| <= 2, plus |delta v| <= 0.5: the steps saturate both.
    data = load_scenario_mapping('constrained_pulse')
    data['duration'] = 6.0
    data['mpc'] = dict(data['mpc'], du_min=[-0.5] * 3, du_max=[0.5] * 3)
    loop, trace, result = _loop(controller, data)
    v = np.asarray(trace.v)
    assert result['max_bound_violation'] <= 1e-12           # round-off of v - v_prev
    assert np.max(np.abs(v)) == pytest.approx(2.0)                # a bound is active
    assert np.max(np.abs(np.diff(v, axis=0))) <= 0.5 + 1e-12
    assert result['max_qp_clip'] > 1.0                            # saturation is reported
    # The applied u3 realizes V: u3 = V + alpha x1 - fhat.
    u, z = np.asarray(trace.u), np.asarray(trace.z)
    u3 = v[:, 2] + 2.0 * z[:, 0] - np.asarray(trace.fhat)
    assert np.max(np.abs(u[:, 2] - u3)) < 1e-12


@pytest.mark.parametrize('controller', ['smc-t1', 'smc-it2'])
def test_robot_mode_baselines_stabilise_the_robot_within_its_limits(controller):
    # Unicycle, F = d = 0, feasible reference from an offset start; with the wheel limits of
    # a differential drive on top of the MPC's limits.
    data = _nominal('robot_feasible', 10.0)
    data['robot_mpc'] = dict(data['robot_mpc'], track_width=0.3, wheel_speed_max=0.6)
    loop, trace, result = _loop(controller, data)
    assert result['max_bound_violation'] <= 1e-9
    assert result['theta_violation_deg'] == 0.0
    assert result['max_wheel_violation'] <= 1e-9
    assert max(result['rmse_after_settle'][0], result['rmse_after_settle'][2]) < 0.05
    assert loop.ok


def test_nonfinite_inputs_give_a_bounded_stop():
    paper = PaperFuzzySMC(SMCSettings(), PaperMPCSettings())
    paper.step(np.zeros(3), np.zeros(3), np.full(3, 0.1), 0.0)
    step = paper.step(np.array([math.nan, 0, 0]), np.zeros(3), np.zeros(3), 0.0)
    assert step.status == 'rejected_nonfinite' and np.all(step.command == 0.0)
    robot_settings = RobotMPCSettings()
    robot = RobotFuzzySMC(SMCSettings(), robot_settings)
    for _ in range(20):
        cmd = robot.step(np.zeros(3), np.zeros(3), np.array([0.01, 0.0, 0.0]), 0.0).command
    assert cmd[0] > 0.2
    stop = robot.step(np.zeros(3), np.zeros(3), np.zeros(3), math.inf)
    assert stop.status == 'rejected_nonfinite'
    # Ramps down at the acceleration limit, never jumps.
    assert stop.command[0] == pytest.approx(cmd[0] - robot_settings.a_max * 0.02)
    assert np.all(np.isfinite(stop.command))


def test_oracle_gets_the_true_f_plus_d_and_none_gets_zero():
    data = load_scenario_mapping('chaotic')
    data['duration'] = 2.5
    _, oracle, _ = _loop('mpc-oracle', data)
    assert np.array_equal(np.asarray(oracle.fhat), np.asarray(oracle.truth))
    _, none, _ = _loop('mpc-none', data)
    assert np.all(np.asarray(none.fhat) == 0.0)
    robot = load_scenario_mapping('robot_chaotic')
    robot['duration'] = 2.5
    loop, trace, _ = _loop('mpc-oracle', robot)
    assert np.array_equal(np.asarray(trace.fhat), np.asarray(trace.truth))
    assert np.any(np.asarray(trace.truth) != 0.0)


def test_mpc_t3_variant_equals_the_package_closed_loop():
    # The comparison's mpc-t3 is the package's own loop (paper mode only drops the unused
    # gradient): identical numbers to simulate's.
    data = load_scenario_mapping('constrained_pulse')
    data['duration'] = 3.0
    _, trace, _ = _loop('mpc-t3', data)
    configured = cmp.configure('mpc-t3', data, cmp.nominal('mpc-t3', 'paper'))
    reference = run_one(scenario_from_mapping(configured, 'constrained_pulse'), None)
    ours = metrics(scenario_from_mapping(configured, 'constrained_pulse'), trace)
    assert ours['rmse'] == reference['rmse']
