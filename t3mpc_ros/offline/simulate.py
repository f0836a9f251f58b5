"""
Offline runs of scenarios (no ROS), as ``simulate`` makes them: checks, the run, the table.

:func:`prepare` checks every input before anything runs and builds the closed loops;
:func:`run_one` runs one and writes its result.json and plots; :func:`format_table` is the
table printed at the end.  The executable is :mod:`t3mpc_ros.cli.simulate`.
"""

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional

from t3mpc_ros.cli.errors import InputError, one_line
from t3mpc_ros.cli.files import check_output_dir, check_run_name, load_scenario_mapping
from t3mpc_ros.cli.verdict import run_outcome
from t3mpc_ros.core.scenario import ClosedLoop, metrics, Scenario, scenario_from_mapping
from t3mpc_ros.link import load_key, ProtocolError
from t3mpc_ros.output import json_safe


#: Re-exported: bringup and report import it from here.
def apply_cli_overrides(data: Dict[str, Any], model: Optional[str], plant: Optional[str],
                        estimator: Optional[str], duration: Optional[float]) -> Dict[str, Any]:
    """
    Apply --model/--plant/--estimator/--duration to a scenario mapping.

    ``--model robot`` on a scenario written for the three-input paper plant switches the
    plant to the two-input chained robot (same F, d and initial state), since robot mode
    drives two inputs; ``--plant`` chooses the plant explicitly.
    """
    data = dict(data)
    if model is not None:
        if model != data.get('model', 'paper'):
            data.pop('robot_mpc', None) if model == 'paper' else data.pop('mpc', None)
        data['model'] = model
        plant_data = dict(data.get('plant') or {})
        if model == 'robot' and plant_data.get('model', 'chained') == 'paper':
            plant_data['model'] = 'chained'
        data['plant'] = plant_data
    if plant is not None:
        data['plant'] = dict(data.get('plant') or {}, model=plant)
    if estimator is not None:
        data['estimator'] = estimator
    if duration is not None:
        data['duration'] = duration
    return data


def duration_error(prog: str, duration: Optional[float]) -> Optional[str]:
    """Return the message for a bad --duration (None or a positive finite number is fine)."""
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        return '{}: --duration must be a positive number of seconds, got {}'.format(
            prog, duration)
    return None


def run_one(scenario: Scenario, out_dir: Optional[Path], plots: bool = True,
            key: Optional[bytes] = None, patrol_id: str = '',
            loop: Optional[ClosedLoop] = None) -> Dict[str, Any]:
    """
    Run a scenario; write result.json and plots under out_dir/NAME; return the metrics.

    Besides :func:`~t3mpc_ros.core.scenario.metrics`: ``completed``, ``stop_reason``,
    ``diverged`` and ``divergence`` (why), ``fallback_share`` and ``excessive_fallbacks``
    (share above the scenario's ``max_fallback_share``), and ``exit_code`` (docs/errors.md):
    :func:`t3mpc_ros.cli.verdict.run_outcome`.

    :param loop: the ClosedLoop to run (built by the caller to check the inputs first), or
        None to build it here.
    """
    if loop is None:
        loop = ClosedLoop(scenario, key=key, patrol_id=patrol_id)
    trace = loop.run()
    result = metrics(scenario, trace)
    result.update(run_outcome(scenario.max_fallback_share, loop.stop_reason,
                              loop.divergence, result['fallbacks'], result['steps']))
    if scenario.model == 'robot':
        steps, heading = loop.refused_goals
        result['refused_goals'] = {'steps': steps, 'heading_deg': heading,
                                   'theta_max_deg': scenario.robot_mpc.theta_max_deg}
    if out_dir is not None:
        target = Path(out_dir) / scenario.name
        target.mkdir(parents=True, exist_ok=True)
        if plots:
            from t3mpc_ros.plots import plot_run
            a = trace.arrays()
            labels = {'paper': ['u1', 'u2', 'u3'], 'chained': ['u1', 'u2'],
                      'unicycle': ['v [m/s]', 'omega [rad/s]']}[scenario.plant.model]
            result['plots'] = plot_run(
                target, a['t'], a['z'], a['r'], a['u'], scenario.name, labels,
                None if scenario.estimator == 'none' else a['fhat'], a['truth'])
        with open(target / 'result.json', 'w', encoding='utf-8') as handle:
            json.dump(json_safe(result), handle, indent=2, sort_keys=True, allow_nan=False)
        result['result_file'] = str(target / 'result.json')
    return result


def refused_goal_line(result: Dict[str, Any]) -> Optional[str]:
    """Return the warning of a robot-mode run whose MPC refused a standstill goal, or None."""
    refused = result.get('refused_goals')
    if not refused or not refused['steps']:
        return None
    return ('warning: {}: standstill goal refused in {} steps: its heading {:.1f} deg is '
            'beyond robot_mpc.theta_max_deg = {:g} deg, so no manoeuvre can end there; the '
            'robot does not drive to it'.format(result['scenario'], refused['steps'],
                                                refused['heading_deg'],
                                                refused['theta_max_deg']))


def format_table(results: List[Dict[str, Any]]) -> str:
    """Format the RMSE table printed at the end of a run."""
    head = ('{:<24} {:<6} {:<9} {:<4} {:>8} {:>8} {:>8}   {:>8} {:>8} {:>8} {:>6} {:>9}'
            .format('scenario', 'model', 'plant', 'est', 'x1', 'x2', 'x3',
                    'x1@set', 'x2@set', 'x3@set', 'fallbk', 'est.rmse'))
    lines = [head, '-' * len(head)]
    for res in results:
        a, b = res['rmse'], res['rmse_after_settle']
        lines.append('{:<24} {:<6} {:<9} {:<4} {:>8.4f} {:>8.4f} {:>8.4f}   {:>8.4f} {:>8.4f} '
                     '{:>8.4f} {:>6d} {:>9.4f}'.format(
                         res['scenario'][:24], res['model'], res['plant'], res['estimator'],
                         a[0], a[1], a[2], b[0], b[1], b[2], res['fallbacks'],
                         res['estimator_rmse'] if res['estimator'] != 'none' else math.nan))
    lines.append('RMSE of z - r per chained state over the whole run and after the settling '
                 'time (@set); fallbk = QP fallbacks; est.rmse = RMSE of fhat - (F + d).')
    return '\n'.join(lines)


def read_key(path: Optional[str]) -> Optional[bytes]:
    # The nodes' format and checks (link.load_key: hex digits, a regular file of mode 600),
    # so one key file gives the same patrol offline and in the ROS graph.
    if path is None:
        return None
    try:
        return load_key(path, None)
    except ProtocolError as err:
        raise InputError('--key-file: {}'.format(err)) from None


def check_key_use(scenario: Scenario, source: str, key: Optional[bytes], option: str) -> None:
    """Refuse a key for a scenario whose reference is not chaotic (InputError)."""
    if key is not None and scenario.reference.kind != 'chaotic':
        raise InputError('{}: {} applies only to a chaotic reference, but reference.kind = '
                         '{!r}'.format(source, option, scenario.reference.kind))


def patrol_key(scenario: Scenario, key: Optional[bytes]) -> Optional[bytes]:
    """
    Return key, or a fresh random key for a keyed-horizon scenario given none.

    The keyed horizon (docs/patrol.md) needs a key; a run without --key-file gets a fresh
    one (32 random bytes, never printed or saved), so its route is new each run.
    """
    reference = scenario.reference
    if key is None and reference.kind == 'chaotic' and reference.key_horizon > 0.0:
        import secrets
        return secrets.token_bytes(32)
    return key


def prepare(args) -> List[ClosedLoop]:
    """
    Check every input before anything runs; return the closed loops to run.

    :raises InputError: on a bad scenario, key, run name or output directory.
    :raises SettingsError: on a bad key or value in a scenario.
    """
    key = read_key(args.key_file)
    loops, names = [], set()
    for name in args.scenarios:
        data = apply_cli_overrides(load_scenario_mapping(name), args.model, args.plant,
                                   args.estimator, args.duration)
        scenario = scenario_from_mapping(data, name)
        check_run_name(scenario.name, name)
        if scenario.name in names:
            raise InputError('{}: name = {!r} is used by another scenario of this run (both '
                             'would write OUT/{})'.format(name, scenario.name, scenario.name))
        names.add(scenario.name)
        check_key_use(scenario, name, key, '--key-file')
        try:
            loops.append(ClosedLoop(scenario, key=patrol_key(scenario, key),
                                    patrol_id=args.patrol_id))
        except ValueError as err:        # SettingsError included
            raise InputError('{}: {}'.format(name, one_line(err))) from None
    out = check_output_dir(args.out)
    for loop in loops:
        check_output_dir(out / loop.scenario.name, '--out/NAME')
    return loops
