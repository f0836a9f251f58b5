"""A lockstep graph with an input delay: the same numbers as simulate (issue 23)."""

import json
import subprocess
import sys

import pytest
from ros_helpers import child_env
from t3mpc_ros.cli.files import load_scenario_mapping
import yaml


@pytest.mark.parametrize('name', ['robot_perturbed', 'chaotic'])
def test_a_delayed_lockstep_run_equals_simulate(tmp_path, name):
    """
    Run the graph with a delay: it does what ClosedLoop does, to the last bit.

    The plant's input delay, the controller's prediction and preview rows and the
    estimator's pairing are all in play.
    With a delay of 2 and jitter the plant acts on commands 2 .. 3 samples old; the
    controller compensates 2 (the estimator pairs with the same 2), so a wrong row or a
    wrong pairing anywhere changes the numbers.
    """
    data = load_scenario_mapping(name)
    data['plant'].update(input_delay=2, input_delay_jitter=1, input_delay_seed=3)
    data['delay_samples'] = 2
    data['duration'] = 2.5
    path = tmp_path / 'delayed.yaml'
    path.write_text(yaml.safe_dump(data))
    env = child_env()
    bringup = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.bringup', '--scenario', str(path), '--out',
         str(tmp_path / 'bringup')], env=env, cwd=tmp_path, capture_output=True, text=True,
        timeout=240)
    assert bringup.returncode == 0, bringup.stdout + bringup.stderr
    simulate = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.simulate', str(path), '--no-plots', '--out',
         str(tmp_path / 'simulate')], env=env, cwd=tmp_path, capture_output=True, text=True,
        timeout=120)
    assert simulate.returncode == 0, simulate.stderr
    got = json.loads((tmp_path / 'bringup' / 'result.json').read_text())[0]
    want = json.loads((tmp_path / 'simulate' / name / 'result.json').read_text())
    assert want['steps'] == got['steps'] == 125
    for key in ('rmse', 'rmse_after_settle', 'max_abs_u', 'estimator_rmse'):
        assert got[key] == want[key], key
    assert got['controller_diagnostics']['delay_samples'] == 2
    # The reference previews the delay's rows more.
    params = yaml.safe_load((tmp_path / 'bringup' / 'params' / 'root_reference.yaml')
                            .read_text())
    horizon = 25 if name == 'robot_perturbed' else 10
    assert params['/**/reference']['ros__parameters']['preview_length'] == horizon + 2


def test_the_radio_path_measures_its_delay_and_the_controller_takes_it(tmp_path):
    """
    Run bringup --plant radio with --delay-samples auto: the bridge's measurement arrives.

    The distribution is in result.json (``link_delay``) and the controller compensates what
    the bridge reported (``delay_from`` link).  Loose bounds only (a loaded machine answers
    later): a command cannot act before the sample after its state.
    """
    out = tmp_path / 'radio'
    run = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.bringup', '--plant', 'radio', '--scenario',
         'robot_perturbed', '--duration', '6', '--delay-samples', 'auto', '--out', str(out)],
        env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert (out / 'result.json').exists(), run.stdout + run.stderr
    result = json.loads((out / 'result.json').read_text())[0]
    delay = result['link_delay']
    assert delay is not None, run.stdout + run.stderr
    assert delay['count'] >= 10         # of about 300 states (fewer answered under load)
    assert 1 <= delay['min'] <= delay['median'] <= delay['p75'] <= delay['max']
    assert delay['histogram'].count(':') >= 1
    status = result['controller_diagnostics']
    assert status['delay_from'] == 'link' and status['delay_samples'] >= 1
    params = yaml.safe_load((out / 'params' / 'root_controller.yaml').read_text())
    assert params['/**/controller']['ros__parameters']['delay_samples'] == -1
    # The estimator learns from what the telemetry's 1 mm / 1 mrad poses allow.
    params = yaml.safe_load((out / 'params' / 'root_estimator.yaml').read_text())
    assert params['/**/estimator']['ros__parameters']['state_resolution'] == 0.001
