"""The ROS-free closed loop and the `simulate` command: numbers, files and bad input."""

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
from t3mpc_ros.cli import simulate
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.scenario import ClosedLoop, metrics, scenario_from_mapping
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.offline.simulate import apply_cli_overrides
from t3mpc_ros.paths import resolve_scenario
import yaml

ROOT = Path(__file__).resolve().parent.parent


def _load(name, **changes):
    data = load_scenario_mapping(name)
    data.update(changes)
    return scenario_from_mapping(data, name)


def test_shipped_scenarios_are_valid():
    for name in ('unconstrained', 'constrained_pulse', 'chaotic'):
        scenario = _load(name)
        assert scenario.model == 'paper' and scenario.steps == 1250


def test_unconstrained_tracking_and_estimator_benefit():
    # Paper mode on the three-input plant: essentially exact tracking after 2 s, and the
    # T3-FLS estimate of F + d reduces the x3 error against fhat = 0 (measured 0.0006 versus
    # 0.022 after settling; the bounds leave a wide margin for round-off across machines).
    with_est = metrics(*_run(_load('unconstrained', duration=10.0)))
    without = metrics(*_run(_load('unconstrained', duration=10.0, estimator='none')))
    assert max(with_est['rmse_after_settle']) < 0.005
    assert with_est['rmse_after_settle'][2] < 0.3 * without['rmse_after_settle'][2]
    assert with_est['estimator_rmse_after_settle'] < 0.1
    assert with_est['fallbacks'] == 0


def _run(scenario):
    loop = ClosedLoop(scenario)
    return scenario, loop.run()


def test_constrained_run_respects_input_bounds():
    scenario, trace = _run(_load('constrained_pulse', duration=10.0))
    result = metrics(scenario, trace)
    assert result['max_bound_violation'] <= 1e-9
    v = np.asarray(trace.v)
    assert np.max(np.abs(v)) <= 2.0 + 1e-9
    assert np.max(np.abs(v)) > 1.9          # the constraint is active somewhere
    # Before the projection that guarantees the applied bounds: the QP's own first move was
    # within them to the solver tolerance (eps_abs), not merely clipped into them.
    assert 0.0 <= result['max_qp_clip'] <= 10 * scenario.mpc.eps_abs
    assert result['max_output_violation'] == 0.0      # no output bounds in this scenario


def _pulse_with_tight_output_bound(y_soft):
    # The pulse (amplitude 1) with |x3| <= 0.5, starting inside: the unknown F + d and the
    # estimate still learning push the plant past the bound where |V| <= 2 cannot bring the
    # next prediction back, so hard output bounds (as printed) make the QP infeasible.
    data = load_scenario_mapping('constrained_pulse')
    data['duration'] = 6.0
    data['mpc'] = dict(data.get('mpc') or {}, y_min=[-10.0, -10.0, -0.5],
                       y_max=[10.0, 10.0, 0.5], y_soft=y_soft)
    data['plant'] = dict(data['plant'], x0=[0.0, 0.0, 0.0])
    loop = ClosedLoop(scenario_from_mapping(data, 'bounded_outputs'))
    trace = loop.run()
    return metrics(loop.scenario, trace), np.asarray(trace.z), loop.controller.counters


def test_soft_output_bounds_stay_feasible_where_hard_ones_fail():
    # Measured (300 steps): hard 186 primal-infeasible steps (their fallback ignores y) and
    # max |x3| 1.02; soft (default) no fallback and max |x3| 0.53.  The README quotes these.
    hard, z_hard, _ = _pulse_with_tight_output_bound(False)
    soft, z_soft, counters = _pulse_with_tight_output_bound(True)
    print('hard: {}, max |x3| {:.3f}; soft: {}, {} softened, max |x3| {:.3f}'.format(
        hard['statuses'], np.abs(z_hard[:, 2]).max(), soft['statuses'], counters.softened,
        np.abs(z_soft[:, 2]).max()))
    assert hard['statuses'].get('fallback_primal_infeasible', 0) > 100
    assert soft['fallbacks'] == 0 and counters.softened > 0
    for result, z in ((hard, z_hard), (soft, z_soft)):
        assert result['max_output_violation'] == pytest.approx(
            max(0.0, np.abs(z[:, 2]).max() - 0.5), abs=1e-12)
    assert soft['max_output_violation'] < 0.1 < 0.4 < hard['max_output_violation']


def test_run_is_deterministic():
    a = metrics(*_run(_load('chaotic', duration=4.0)))
    b = metrics(*_run(_load('chaotic', duration=4.0)))
    assert a['rmse'] == b['rmse'] and a['estimator_rmse'] == b['estimator_rmse']


def test_cli_writes_result_and_plots(tmp_path):
    code = simulate.main(['chaotic', '--duration', '3', '--out', str(tmp_path)])
    assert code == 0
    result = json.loads((tmp_path / 'chaotic' / 'result.json').read_text())
    for key in ('rmse', 'rmse_after_settle', 'max_abs_u', 'max_bound_violation', 'fallbacks',
                'estimator_rmse', 'compute_median_us', 'compute_p99_us'):
        assert key in result
    assert result['steps'] == 150
    for name in ('states', 'controls', 'phase2d', 'phase3d', 'estimate'):
        assert (tmp_path / 'chaotic' / (name + '.png')).stat().st_size > 1000


@pytest.mark.parametrize('change, message', [
    ({'model': 'fast'}, 'model'),
    ({'estimator': 't4'}, 'estimator'),
    ({'bogus': 1}, 'bogus'),
    ({'mpc': {'ny': 0}}, 'ny'),
    ({'plant': {'model': 'unicycle', 'x0': [0.0, 0.0, 0.0]}}, 'unicycle'),
    ({'duration': 1.0, 'settle_time': 2.0}, 'settle_time'),
    ({'reference': {'kind': 'spiral'}}, 'kind'),
])
def test_bad_scenarios_are_rejected_with_the_key(change, message):
    data = load_scenario_mapping('unconstrained')
    data.update(change)
    with pytest.raises(SettingsError, match=message):
        scenario_from_mapping(data, 'test')


def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, '-m', 't3mpc_ros.cli.simulate', *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=120)


def test_cli_bad_input_exits_2_with_a_clear_message(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump({'model': 'paper', 'mpc': {'nu': 20, 'ny': 10}}))
    cases = [
        (['no_such_scenario'], 'no scenario named'),
        ([str(tmp_path / 'missing.yaml')], 'does not exist'),
        ([str(bad)], 'nu'),
        (['chaotic', '--duration', '-1'], 'duration'),
    ]
    broken = tmp_path / 'broken.yaml'
    broken.write_text('model: [paper\n')
    cases.append(([str(broken)], 'not valid YAML'))
    for args, message in cases:
        result = _cli(*args, '--out', str(tmp_path / 'o'), cwd=tmp_path)
        assert result.returncode == 2, (args, result.stderr)
        assert message in result.stderr, (args, result.stderr)
        assert 'Traceback' not in result.stderr


def test_resolve_scenario_by_name_and_path():
    assert resolve_scenario('chaotic') == ROOT / 'config' / 'scenarios' / 'chaotic.yaml'
    assert resolve_scenario(str(ROOT / 'config' / 'scenarios' / 'chaotic.yaml')).is_file()


def test_robot_mode_tracks_feasible_reference_within_bounds():
    # Issue 3 acceptance: F = d = 0, RMSE after 2 s <= 0.03 per chained state (measured
    # 0.0002 / 0.0019 / 0.0005 over 25 s), and the unicycle never exceeds its limits.
    scenario, trace = _run(_load('robot_feasible', duration=12.0))
    result = metrics(scenario, trace)
    assert max(result['rmse_after_settle']) <= 0.03
    assert result['max_bound_violation'] <= 1e-9
    assert result['theta_violation_deg'] == 0.0
    assert result['max_qp_clip'] <= 10 * scenario.robot_mpc.eps_abs   # the QP's own excess
    v = np.asarray(trace.u)
    assert np.max(np.abs(v[:, 0])) <= scenario.robot_mpc.v_max + 1e-12
    assert np.max(np.abs(v[:, 1])) <= scenario.robot_mpc.omega_max + 1e-12


def test_wheel_speed_limits_are_reported_and_respected():
    data = load_scenario_mapping('robot_feasible')
    data['duration'] = 6.0
    data['robot_mpc'] = dict(data.get('robot_mpc') or {}, track_width=0.4,
                             wheel_speed_max=0.45)
    scenario, trace = _run(scenario_from_mapping(data, 'wheels'))
    result = metrics(scenario, trace)
    vw = np.asarray(trace.u)
    wheels = np.abs(vw[:, 0:1]) + 0.2 * np.abs(vw[:, 1:2])
    assert np.max(wheels) > 0.44                    # the wheel bound is active
    assert result['max_wheel_violation'] <= 1e-9
    assert result['max_wheel_violation'] == pytest.approx(
        max(0.0, float(np.max(wheels)) - 0.45), abs=1e-12)
    assert result['max_bound_violation'] >= result['max_wheel_violation']


def test_robot_mode_estimator_improves_x3_under_drift():
    # Measured over 25 s: x3 RMSE after settling 0.020 with the T3-FLS versus 0.107 with
    # fhat = 0; the bound below leaves room for run-to-run differences of the solver.
    with_est = metrics(*_run(_load('robot_perturbed', duration=15.0)))
    without = metrics(*_run(_load('robot_perturbed', duration=15.0, estimator='none')))
    assert with_est['rmse_after_settle'][2] < 0.5 * without['rmse_after_settle'][2]


def test_model_robot_override_switches_three_input_plant_to_chained(tmp_path):
    data = apply_cli_overrides(load_scenario_mapping('chaotic'), 'robot', None, None, 3.0)
    scenario = scenario_from_mapping(data, 'chaotic')
    assert scenario.model == 'robot' and scenario.plant.model == 'chained'
    assert simulate.main(['chaotic', '--model', 'robot', '--duration', '3', '--no-plots',
                          '--out', str(tmp_path)]) == 0


def test_rates_of_a_recorded_run_start_from_the_command_before_it():
    """
    A run recorded from the graph may start with the robot moving (a real-time patrol).

    trace_from_samples takes the command of a sample k = -1 as the one in force before
    sample 0, so the first sample's acceleration is measured from it; without it the run is
    taken to start at rest, and a robot moving at 0.5 m/s shows a jump of 25 m/s^2.
    """
    from t3mpc_ros.core.scenario import trace_from_samples
    scenario = _load('robot_perturbed')
    assert scenario.plant.model == 'unicycle' and scenario.robot_mpc.a_max < 5.0
    T = scenario.plant.T
    steps = 5
    # The robot drives straight along x (theta = 0: chained u1 = v, u2 = omega) at 0.5 m/s,
    # speeding up by half the acceleration limit per sample.
    v = 0.5 + 0.5 * scenario.robot_mpc.a_max * T * np.arange(-1, steps)
    tables = {name: {} for name in ('state', 'reference', 'control', 'estimate', 'truth')}
    for k in range(-1, steps):
        tables['state'][k] = np.array([0.5 * k * T, 0.0, 0.0])
        tables['reference'][k] = tables['state'][k]
        tables['control'][k] = np.array([v[k + 1], 0.0, 0.0])
        tables['estimate'][k] = 0.0
    moving = metrics(scenario, trace_from_samples(scenario, tables, steps))
    assert moving['max_accel_violation'] == 0.0
    for table in tables.values():
        table.pop(-1, None)
    at_rest = metrics(scenario, trace_from_samples(scenario, tables, steps))
    assert at_rest['max_accel_violation'] > 20.0
