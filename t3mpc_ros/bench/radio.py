"""
The radio path's rows of ``benchmark realtime`` (issue 23): over the link, against lockstep.

For each scenario, ``bringup --plant radio`` (serial_bridge and the robot emulator on a pty
at 9600 baud, real time) twice, side by side: the plain controller (``--delay-samples 0
--state-gaps hold``: no delay compensation, and the robot holds its last command over the
samples without a state, as before issue 23) and the compensated one (``--delay-samples
auto``, the bridge's measurement, or a fixed number, with ``--state-gaps plan``: the plan's
next move for those samples).  Each row: the RMSE after settling per chained state and its ratio to
lockstep (the offline run, which a lockstep bringup equals), the state-to-application
delay the bridge measured (core.delay.LinkDelayMeter: median, p90 and the histogram, in
samples), the delay the controller compensated, the QP fallbacks counted by cause (the
OSQP status that made each one: ``run_time_limit_reached`` is the real-time budget,
``solver_time_share`` of T, on a machine too busy to give it), the controller's compute
time p99 and its state-to-command latency.
"""

import json
from pathlib import Path
import sys
from typing import Dict, List, Optional, Tuple

#: The scenarios of the radio rows (robot mode: the link carries cmd_vel).
RADIO_SCENARIOS = ('robot_feasible', 'robot_perturbed', 'robot_chaotic')


def fallback_causes(statuses: str) -> Dict[str, int]:
    """
    Return {cause: count} from the controller's ``statuses`` text (``name=count ...``).

    A fallback's status is ``fallback_<OSQP status>``; the cause is the OSQP status.
    """
    causes: Dict[str, int] = {}
    for item in (statuses or '').split():
        name, _, count = item.rpartition('=')
        if name.startswith('fallback_') and count.isdigit():
            causes[name[len('fallback_'):]] = causes.get(name[len('fallback_'):], 0) + \
                int(count)
    return causes


def radio_run(scenario: str, duration: float, delay: str, out: Path, run,
              state_gaps: str = 'plan') -> Tuple[dict, str]:
    """
    Run ``bringup --plant radio``; return (its result, None or why it failed).

    :param delay: ``--delay-samples`` (a number or 'auto').
    :param run: the benchmark's child runner, ``run(cmd, what, log, check) -> failure``.
    :param state_gaps: ``--state-gaps`` (plan or hold).
    """
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, '-m', 't3mpc_ros.cli.bringup', '--scenario', scenario, '--plant',
           'radio', '--duration', str(duration), '--delay-samples', str(delay),
           '--state-gaps', state_gaps, '--out', str(out), '--timeout',
           str(3.0 * duration + 60.0)]
    failure = run(cmd, 'bringup --plant radio --scenario {} --delay-samples {} --state-gaps '
                  '{}'.format(scenario, delay, state_gaps), out / 'bringup.log', False)
    try:
        with open(out / 'result.json', 'r', encoding='utf-8') as handle:
            results = json.load(handle)
    except (OSError, ValueError):
        results = []
    if not results and failure is None:
        failure = 'no result in {}'.format(out / 'result.json')
    return (results[0] if results else {}), failure


def radio_row(scenario: str, delay: str, result: dict, lockstep: dict,
              failure: Optional[str], state_gaps: str = 'plan') -> dict:
    """Return one radio row: RMSE, ratios, the measured delay, fallbacks by cause."""
    base = lockstep['rmse_after_settle']
    rmse = result.get('rmse_after_settle') or [None] * 3
    status = result.get('controller_diagnostics') or {}
    return {
        'scenario': scenario, 'delay_samples': delay, 'state_gaps': state_gaps,
        'gap_samples': status.get('state_gaps'),
        'compensated': status.get('delay_samples'),
        'lockstep_rmse_after_settle': base, 'rmse_after_settle': rmse,
        'ratio': [None if v is None or not b > 0.0 else v / b for v, b in zip(rmse, base)],
        'excess': [None if v is None else v - b for v, b in zip(rmse, base)],
        'link_delay': result.get('link_delay'),
        'fallbacks': status.get('fallbacks'),
        'fallback_causes': fallback_causes(status.get('statuses', '')),
        'steps': status.get('steps'),
        'compute_p99_us': status.get('compute_p99_us'),
        'latency_median_ms': status.get('latency_median_ms'),
        'latency_p99_ms': status.get('latency_p99_ms'),
        'watchdog_after_start': status.get('watchdog'),
        'commands_accepted': ((result.get('radio') or {}).get('link') or {}).get('accepted'),
        'failure': failure,
    }


def _num(value, digits=4):
    if value is None:
        return 'n/a'
    return '{:.{}f}'.format(value, digits) if isinstance(value, float) else str(value)


def radio_table(rows: List[dict], load: tuple, reference: Optional[float]) -> str:
    """Return the Markdown table of the radio rows, with the machine they ran on."""
    lines = [
        'radio path vs lockstep (bringup --plant radio: serial_bridge + robot_emulator on a '
        'pty at 9600 baud; load average {:.2f} / {:.2f} / {:.2f} at the start{}; delay: '
        "the bridge's measured state-to-application delay [samples], median / p90 "
        "(histogram delay:count); compensated: the controller's delay_samples at the end; "
        'gaps: the samples without a state, and how they were driven (plan: its next move; '
        'hold: the last command); fallbacks by cause (OSQP status))'.format(
            *load, '' if reference is None else
            ', 10^6 Python additions in {:.0f} ms'.format(reference)),
        '',
        '| scenario | delay_samples | compensated | gaps | RMSE after settling x1 / x2 / x3 | '
        'lockstep | ratio | excess over lockstep | delay median / p90 (histogram) | '
        'fallbacks (causes) | compute p99 [ms] | latency median / p99 [ms] |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for row in rows:
        link = row.get('link_delay') or {}
        causes = ', '.join('{} {}'.format(k, v) for k, v in
                           sorted(row['fallback_causes'].items())) or 'none'
        p99 = row.get('compute_p99_us')
        lines.append('| {}{} | {} | {} | {} {} | {} | {} | {} | {} | {} / {} ({}) | {} ({}) | '
                     '{} | {} / {} |'
                     .format(row['scenario'], ' (incomplete)' if row.get('failure') else '',
                             row['delay_samples'], _num(row.get('compensated')),
                             _num(row.get('gap_samples')), row.get('state_gaps', 'plan'),
                             ' / '.join(_num(v) for v in row['rmse_after_settle']),
                             ' / '.join(_num(v) for v in row['lockstep_rmse_after_settle']),
                             ' / '.join(_num(v, 2) for v in row['ratio']),
                             ' / '.join(_num(v) for v in row['excess']),
                             _num(link.get('median')), _num(link.get('p90')),
                             link.get('histogram', ''), _num(row.get('fallbacks')), causes,
                             _num(None if p99 is None else p99 / 1000.0, 1),
                             _num(row.get('latency_median_ms'), 1),
                             _num(row.get('latency_p99_ms'), 1)))
    return '\n'.join(lines)
