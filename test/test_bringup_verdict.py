"""
``bringup``'s verdict on a graph run: simulate's divergence and fallback exit codes.

Each case runs ``python -m t3mpc_ros.bringup`` as a child (conftest's DDS settings) on a
scenario of issue 10 written to a temporary file, a few seconds of simulated time, and the
same scenario through ``simulate`` in this process.  A lockstep run computes what simulate
computes, so a diverging lockstep run stops at the same sample with the same numbers, and a
run with too many QP fallbacks exits 4 as simulate does (docs/errors.md).
"""

import json
import math
from pathlib import Path
import subprocess
import sys

from ros_helpers import child_env
from t3mpc_ros.cli import simulate
from t3mpc_ros.cli.errors import EXIT_DIVERGED, EXIT_FALLBACKS, EXIT_OK
from t3mpc_ros.cli.files import load_scenario_mapping
import yaml

# Wall-clock bound for one bringup child [s] (an upper bound only, never waited in full).
RUN_SEC = 240.0

# The destabilised pulse of issue 10: |v| <= 1, |dv| <= 0.05, F = x2 x3 + 0.5 x3, no
# estimator.  simulate stops it after 147 steps (|x3 - r3| = 50.2 at t = 2.94 s, measured).
PULSE_RUNAWAY = {
    'estimator': 'none',
    'plant': {'F': {'terms': [{'kind': 'prod', 'coef': 1.0, 'i': 2, 'j': 3},
                              {'kind': 'linear', 'coef': 0.5, 'i': 3}]}},
    'mpc': {'u_min': [-1.0] * 3, 'u_max': [1.0] * 3, 'du_min': [-0.05] * 3,
            'du_max': [0.05] * 3}}
# Hard output bounds |x3| <= 0.5 that the bounded inputs cannot keep from the pulse's start:
# every step of the first 3 s is a primal-infeasible fallback (simulate: 150 of 150).
HARD_BOUNDS = {'mpc': {'y_soft': False, 'y_min': [-math.inf, -math.inf, -0.5],
                       'y_max': [math.inf, math.inf, 0.5]}}


def _scenario(tmp_path: Path, base: str, name: str, sections: dict) -> Path:
    data = load_scenario_mapping(base)
    for key, value in sections.items():
        data[key] = dict(data[key], **value) if isinstance(value, dict) else value
    data['name'] = name
    path = tmp_path / (name + '.yaml')
    path.write_text(yaml.safe_dump(data))
    return path


def _bringup(tmp_path: Path, scenario: Path, *args: str):
    """Run bringup on scenario; return (exit code, its own stderr lines, the results)."""
    out = tmp_path / 'bringup'
    proc = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.bringup', '--scenario', str(scenario), *args,
         '--out', str(out)], env=child_env(), cwd=tmp_path, capture_output=True, text=True,
        timeout=RUN_SEC)
    assert 'Traceback' not in proc.stderr, proc.stderr
    # The nodes' log lines share stderr; bringup's own lines start with 'bringup: '.
    own = [line for line in proc.stderr.splitlines() if line.startswith('bringup: ')]
    return proc.returncode, own, json.loads((out / 'result.json').read_text())


def _simulate(tmp_path: Path, scenario: Path, duration: str):
    code = simulate.main([str(scenario), '--duration', duration, '--no-plots', '--out',
                          str(tmp_path / 'simulate')])
    name = scenario.stem
    return code, json.loads((tmp_path / 'simulate' / name / 'result.json').read_text())


def test_a_diverging_lockstep_run_exits_3_where_simulate_stops(tmp_path):
    # Before: the graph ran on (exit 0, 'completed'); a non-finite state even stalled the
    # plant until the timeout.  Node processes: the path a user runs.
    path = _scenario(tmp_path, 'constrained_pulse', 'pulse_runaway', PULSE_RUNAWAY)
    code, lines, (got,) = _bringup(tmp_path, path, '--duration', '4')
    want_code, want = _simulate(tmp_path, path, '4')
    assert code == want_code == EXIT_DIVERGED, lines
    assert want['steps'] == 147
    assert lines == ['bringup: pulse_runaway stopped after 147 steps: {} (exit 3)'.format(
        want['divergence'])]
    for key in ('steps', 'completed', 'stop_reason', 'diverged', 'divergence', 'exit_code'):
        assert got[key] == want[key], key
    for key in ('rmse', 'rmse_after_settle', 'max_abs_u'):
        assert all(math.isclose(a, b, rel_tol=1e-9) for a, b in zip(got[key], want[key])), key
    assert got['controller_diagnostics']['final'] is True


def test_a_non_finite_state_and_the_theta_limit_stop_a_lockstep_run_too(tmp_path):
    # x3' = 1000 x3^2 from x2 = 5: the state is NaN after one sample (divergence_error at its
    # cap); a unicycle with theta_limit_deg = 2 leaves its valid range after a few samples.
    blowup = _scenario(tmp_path, 'robot_perturbed', 'blowup', {
        'estimator': 'none', 'divergence_error': 1e6, 'plant': {
            'x0': [0.0, 5.0, 0.0], 'F': {'terms': [{'kind': 'square', 'coef': 1000.0, 'i': 3},
                                                   {'kind': 'cos', 'coef': 0.5, 'i': 3}]}}})
    theta = _scenario(tmp_path, 'robot_perturbed', 'theta',
                      {'plant': {'model': 'unicycle', 'theta_limit_deg': 2.0}})
    for path, reason, fragment in ((blowup, 'diverged', 'non-finite'),
                                   (theta, 'theta_limit', 'the plant stopped: theta_limit')):
        code, lines, (got,) = _bringup(tmp_path, path, '--duration', '3', '--single-process')
        want_code, want = _simulate(tmp_path, path, '3')
        assert code == want_code == EXIT_DIVERGED, (path, lines)
        assert got['stop_reason'] == want['stop_reason'] == reason
        assert got['steps'] == want['steps'] < 150
        assert len(lines) == 1 and fragment in lines[0], lines


def test_excessive_fallbacks_exit_4_and_a_healthy_run_0(tmp_path):
    hard = _scenario(tmp_path, 'constrained_pulse', 'hard_bounds', HARD_BOUNDS)
    code, lines, (got,) = _bringup(tmp_path, hard, '--duration', '3', '--single-process')
    assert code == EXIT_FALLBACKS, lines
    steps = got['controller_diagnostics']['steps']
    # The controller's counters: its fallbacks over the steps it computed.
    assert got['fallbacks'] == steps and got['fallback_steps'] == steps
    assert got['fallback_share'] == 1.0 and got['excessive_fallbacks'] is True
    assert got['completed'] is True and got['exit_code'] == EXIT_FALLBACKS
    assert lines == ['bringup: hard_bounds: {0} of {0} steps (100.0%) were QP fallbacks, '
                     'more than max_fallback_share = 0.1 (exit 4)'.format(steps)]
    relaxed = _scenario(tmp_path, 'constrained_pulse', 'relaxed',
                        dict(HARD_BOUNDS, max_fallback_share=1.0))
    code, lines, (got,) = _bringup(tmp_path, relaxed, '--duration', '3', '--single-process')
    assert code == EXIT_OK and lines == []
    assert got['completed'] is True and got['excessive_fallbacks'] is False
    assert got['fallbacks'] > 0 and got['exit_code'] == EXIT_OK and got['steps'] == 150


def test_a_diverging_real_time_run_exits_3(tmp_path):
    # Real time: the plant runs on its own timer, so where it diverges depends on the start;
    # the run stops once it has, well before its 250 samples.
    path = _scenario(tmp_path, 'constrained_pulse', 'pulse_runaway', PULSE_RUNAWAY)
    code, lines, (got,) = _bringup(tmp_path, path, '--duration', '5', '--realtime')
    assert code == EXIT_DIVERGED, lines
    assert got['mode'] == 'realtime' and got['diverged'] is True
    assert got['completed'] is False and 0 < got['steps'] < 250
    assert '|x3 - r3|' in got['divergence'] and 'divergence_error = 50' in got['divergence']
    assert len(lines) == 1 and lines[0].startswith('bringup: pulse_runaway stopped after')
