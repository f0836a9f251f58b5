"""
``benchmark realtime``: real-time figures against lockstep (the subcommand's library).

What it runs and reports is documented with the executable, :mod:`t3mpc_ros.cli.benchmark`.
"""

import json
import os
from pathlib import Path
import subprocess
import sys
import time
from typing import List, Optional

from t3mpc_ros.bench.radio import radio_row, radio_run, RADIO_SCENARIOS, radio_table
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.core.stats import median
from t3mpc_ros.graph.processes import child_env
from t3mpc_ros.output import cell

STATES = ('x1', 'x2', 'x3')
DEFAULT_SCENARIOS = ('robot_perturbed', 'robot_chaotic', 'chaotic')
QUICK_DURATION = 5.0
# bringup --timeout per run: TIMEOUT_FACTOR x duration + TIMEOUT_SEC [s, wall] (start-up
# of up to 40 processes on 2 cores included); an upper bound only.
TIMEOUT_FACTOR = 3.0
TIMEOUT_SEC = 60.0


class BenchmarkError(ValueError):
    """A bad argument or a run that produced no result (one line, exit code 2)."""


def _robot_counts(text: str) -> List[int]:
    try:
        counts = [int(part) for part in text.split(',') if part.strip()]
    except ValueError:
        counts = []
    if not counts or any(n < 1 for n in counts):
        raise BenchmarkError('--robots {!r} is invalid: a comma-separated list of integers '
                             '>= 1, e.g. 1,2,5,10'.format(text))
    return counts


def _run(cmd: List[str], what: str, log: Path, check: bool = True) -> Optional[str]:
    """
    Run a child to the end, its output to ``log``.

    :returns: None, or (``check`` False) why it failed; with ``check`` a failure raises
        BenchmarkError.
    """
    with open(log, 'w', encoding='utf-8') as handle:
        code = subprocess.run(cmd, env=child_env(), stdout=handle,
                              stderr=subprocess.STDOUT).returncode
    if code == 0:
        return None
    failure = '{} exited with code {} (output: {})'.format(what, code, log)
    if check:
        raise BenchmarkError(failure)
    return failure


def lockstep_result(scenario: str, duration: float, out: Path) -> dict:
    """Return the offline (= lockstep) result of ``scenario`` over ``duration`` seconds."""
    _run([sys.executable, '-m', 't3mpc_ros.cli.simulate', scenario, '--duration', str(duration),
          '--no-plots', '--out', str(out)], 'simulate ' + scenario,
         out.with_name(out.name + '_' + scenario + '.log'))
    with open(out / scenario / 'result.json', 'r', encoding='utf-8') as handle:
        return json.load(handle)


#: --compose choices -> the bringup option (processes: one process per node).
COMPOSE = {'processes': [], 'per-kind': ['--per-kind'], 'per-robot': ['--per-robot'],
           'single': ['--single-process']}
HOG = 'while True:\n    pass\n'     # --cpu-hog: one core kept busy
#: --compose auto: separate processes for one robot, a process per robot for a fleet.
AUTO = 'auto'


def compose_for(compose: str, robots: int) -> str:
    """Return the composition a run uses (``auto``: processes for 1 robot, else per-robot)."""
    if compose == AUTO:
        return 'processes' if robots == 1 else 'per-robot'
    return compose


def realtime_results(scenario: str, robots: int, duration: float, compose: str,
                     out: Path, hog: bool = False):
    """
    Run ``bringup --realtime``; return (its per-robot results, None or why it failed).

    A run that did not complete (a robot whose plant stopped, a timeout) keeps what its
    result.json holds: the row says so, and the benchmark goes on.  ``hog``: a busy loop
    runs beside it (started before, killed after).
    """
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, '-m', 't3mpc_ros.cli.bringup', '--scenario', scenario, '--realtime',
           '--robots', str(robots), '--duration', str(duration), '--out', str(out)]
    cmd += COMPOSE[compose] + ['--timeout', str(TIMEOUT_FACTOR * duration + TIMEOUT_SEC)]
    busy = subprocess.Popen([sys.executable, '-c', HOG]) if hog else None
    try:
        failure = _run(cmd, 'bringup --scenario {} --robots {}'.format(scenario, robots),
                       out / 'bringup.log', check=False)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    try:
        with open(out / 'result.json', 'r', encoding='utf-8') as handle:
            results = json.load(handle)
    except (OSError, ValueError):
        results = []
    if len(results) != robots and failure is None:
        failure = 'bringup --robots {} reported {} robot(s) ({})'.format(
            robots, len(results), out / 'result.json')
    return results, failure


def summarize(scenario: str, robots: int, results: List[dict], lockstep: dict) -> dict:
    """Return the row of one run: ratios to lockstep, latency, CPU and counts."""
    results = [r for r in results if r.get('rmse_after_settle')]
    base = lockstep['rmse_after_settle']
    # A robot of an incomplete run may have no figure (null in result.json): left out.
    ratios = [[r['rmse_after_settle'][i] / base[i]
               if base[i] > 0.0 and r['rmse_after_settle'][i] is not None else None
               for i in range(3)] for r in results]
    status = [r.get('controller_diagnostics') or {} for r in results]
    samples = sum(int(r.get('steps', 0)) for r in results)     # the patrols' samples
    cpu = [r['cpu']['total'] for r in results if r.get('cpu')]

    def total(key):
        return sum(int(s.get(key, 0)) for s in status)

    # Samples the plants' drives limited (None: no robot had a simulated plant).
    limited = [int(r['drive_limited']) for r in results
               if r.get('drive_limited') is not None]
    return {
        'scenario': scenario, 'robots': robots,
        'lockstep_rmse_after_settle': base,
        'realtime_rmse_after_settle': [r['rmse_after_settle'] for r in results],
        'ratio_median': [median([q[i] for q in ratios if q[i] is not None])
                         for i in range(3)],
        'ratio_worst': [max((q[i] for q in ratios if q[i] is not None), default=None)
                        for i in range(3)],
        'latency_median_ms': median([s['latency_median_ms'] for s in status
                                     if 'latency_median_ms' in s]),
        'latency_p99_ms': max((s['latency_p99_ms'] for s in status if 'latency_p99_ms' in s),
                              default=None),
        'cpu_per_robot': (sum(cpu) / len(cpu)) if cpu else None,
        'cpu_scope': next((r['cpu'].get('scope') for r in results if r.get('cpu')), None),
        'monitor_cpu': next((r['cpu']['monitor'] for r in results
                             if r.get('cpu') and 'monitor' in r['cpu']), None),
        'samples': samples,
        'controller_steps': total('steps'),
        'deadline_misses': total('deadline_misses'),
        'deadline_miss_share': (total('deadline_misses') / samples) if samples else None,
        'watchdog_after_start': total('watchdog'),
        'startup_stale': total('startup_stale'),
        'fallbacks': total('fallbacks'),
        'missed_commands': sum(int(r.get('missed_commands') or 0) for r in results),
        'drive_limited': sum(limited) if limited else None,
        'max_bound_violation': max((r['max_bound_violation'] for r in results
                                    if r.get('max_bound_violation') is not None),
                                   default=None),
        'all_final': all(s.get('final') is True for s in status),
    }


def _cell(value, digits=2):
    return cell(value, digits)


def _percent(share) -> str:
    return _cell(None if share is None else 100.0 * share, 1)


def table(rows: List[dict], load: tuple, hog: bool = False) -> str:
    """Return the Markdown table of the rows, with the machine it was measured on."""
    beside = ', a CPU hog beside each run' if hog else ''
    lines = [
        'real time vs lockstep ({} cores, load average {:.2f} / {:.2f} / {:.2f} at the '
        'start{}; processes: one per node, per-kind: one per node kind hosting every '
        "robot, per-robot: one per robot, single: one for all; monitor: bringup's own "
        'process, which takes every message of every robot; violation: the largest of '
        "an input bound in what the robot got; drive limited: samples the plant's drive "
        'limited)'.format(os.cpu_count(), *load, beside),
        '',
        '| scenario | robots | processes | RMSE ratio x1 / x2 / x3 (median) | worst robot | '
        'latency median / p99 [ms] | CPU per robot (monitor) [% of a core] | '
        'deadline misses | '
        'watchdog after start | fallbacks | violation | drive limited |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for row in rows:
        share = row['deadline_miss_share']
        robots = str(row['robots']) + (' (incomplete)' if row.get('failure') else '')
        lines.append(('| {} | {} | {} | {} | {} | {} / {} | {} | {} ({}) | {} | {} | {} | '
                      '{} |').format(
            row['scenario'], robots, row['compose'],
            ' / '.join(_cell(v) for v in row['ratio_median']),
            ' / '.join(_cell(v) for v in row['ratio_worst']),
            _cell(row['latency_median_ms']), _cell(row['latency_p99_ms']),
            _percent(row['cpu_per_robot']) + (
                '' if row.get('monitor_cpu') is None else
                ' ({})'.format(_percent(row['monitor_cpu']))),
            row['deadline_misses'], 'n/a' if share is None else '{:.1%}'.format(share),
            row['watchdog_after_start'], row['fallbacks'],
            _cell(row.get('max_bound_violation'), 3), _cell(row.get('drive_limited'))))
    return '\n'.join(lines)


#: The transport floor's compositions (t3mpc_ros.bench.floor): one process per node, one.
FLOOR_COMPOSE = ('processes', 'one')


def floor_table(floors: List[dict]) -> str:
    """Return the Markdown table of the transport floor (t3mpc_ros.bench.floor)."""
    lines = ["transport floor: the graph's shape with no computation (state -> estimate -> "
             'command, 50 Hz; the same QoS, executor and spin loop; t3mpc_ros.bench.floor)',
             '', '| processes | samples | latency median / p99 / max [ms] | CPU [% of a core] |',
             '|---|---|---|---|']
    for row in floors:
        lines.append('| {} | {} | {} / {} / {} | {} |'.format(
            row['processes'], row['samples'], _cell(row.get('latency_median_ms')),
            _cell(row.get('latency_p99_ms')), _cell(row.get('latency_max_ms')),
            _percent(row.get('cpu_share'))))
    return '\n'.join(lines)


def _realtime_parser() -> OneLineParser:
    """
    Return the argument parser of ``benchmark realtime``.

    :returns: the parser (not yet run on any argv).
    """
    parser = OneLineParser(prog='benchmark realtime',
                           description='real-time figures against lockstep')
    parser.add_argument('--quick', action='store_true',
                        help='one robot, the first scenario, {:.0f} s'.format(QUICK_DURATION))
    parser.add_argument('--out', default='out/benchmark', help='output directory')
    parser.add_argument('--robots', default='1,2,5,10,20',
                        help='robot counts (default 1,2,5,10,20)')
    parser.add_argument('--duration', type=float, default=20.0, help='patrol length [s]')
    parser.add_argument('--scenarios', default=','.join(DEFAULT_SCENARIOS),
                        help='scenarios of the first robot count (the others: the first)')
    parser.add_argument('--compose', choices=(AUTO,) + tuple(COMPOSE), default=AUTO,
                        help='processes (one per node), per-kind (one per node kind, '
                        'hosting every robot), per-robot (one per robot), single (one for '
                        'everything) or auto (default: processes for one robot, per-robot '
                        'for more)')
    parser.add_argument('--cpu-hog', action='store_true',
                        help='run a busy loop on one core beside every real-time run')
    parser.add_argument('--no-floor', action='store_true',
                        help='skip the transport floor (the graph with no computation)')
    parser.add_argument('--radio', default=','.join(RADIO_SCENARIOS),
                        help='scenarios of the radio rows (default: the three robot ones)')
    parser.add_argument('--no-radio', action='store_true', help='skip the radio rows')
    parser.add_argument('--only-radio', action='store_true',
                        help='the radio rows alone (no simulated-plant rows, no floor)')
    parser.add_argument('--radio-delay', default='auto',
                        help='delay_samples of the compensated radio runs (N or auto)')
    return parser


def realtime_main(argv: Optional[List[str]] = None) -> int:
    """Run ``benchmark realtime``; return the exit status."""
    args = _realtime_parser().parse_args(argv)
    try:
        counts = _robot_counts(args.robots)
        scenarios = [s for s in args.scenarios.split(',') if s.strip()]
        if not scenarios:
            raise BenchmarkError('--scenarios is empty: name at least one scenario')
        duration = QUICK_DURATION if args.quick else args.duration
        if not duration > 0.0:
            raise BenchmarkError('--duration must be > 0 s, got {}'.format(duration))
        if args.quick:
            counts, scenarios = [1], scenarios[:1]
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        load = os.getloadavg()
        started = time.monotonic()
        if args.only_radio and args.no_radio:
            raise BenchmarkError('--only-radio and --no-radio exclude each other')
        if args.only_radio:
            counts = []
        lockstep = {s: lockstep_result(s, duration, out / 'lockstep') for s in scenarios
                    if counts}
        rows = []
        for i, robots in enumerate(counts):
            for scenario in (scenarios if i == 0 else scenarios[:1]):
                compose = compose_for(args.compose, robots)
                results, failure = realtime_results(
                    scenario, robots, duration, compose,
                    out / 'realtime_{}_{}'.format(scenario, robots), hog=args.cpu_hog)
                rows.append(dict(summarize(scenario, robots, results, lockstep[scenario]),
                                 compose=compose, failure=failure))
                print(table(rows[-1:], os.getloadavg(), args.cpu_hog).splitlines()[-1],
                      flush=True)
        floors = []
        if not (args.no_floor or args.only_radio):
            from t3mpc_ros.bench.floor import floor
            floors = [floor(compose, duration, out / 'floor') for compose in FLOOR_COMPOSE]
        radio_rows, radio_load = _radio_rows(args, duration, out)
    except BenchmarkError as err:
        print('benchmark realtime: {}'.format(err), file=sys.stderr)
        return 2
    report = {'machine': {'cpus': os.cpu_count(), 'load_average_at_start': list(load),
                          'load_average_at_end': list(os.getloadavg())},
              'duration_s': duration, 'compose': args.compose, 'cpu_hog': args.cpu_hog,
              'wall_s': round(time.monotonic() - started, 1), 'rows': rows,
              'floor': floors, 'radio': radio_rows, 'radio_load_average_at_start': radio_load,
              'python_1e6_additions_ms': _reference()}
    with open(out / 'realtime.json', 'w', encoding='utf-8') as handle:
        json.dump(report, handle, indent=2, sort_keys=True)
    _print_tables(report, load, radio_load)
    print('\nwritten: {} ({:.0f} s)'.format((out / 'realtime.json').resolve(),
                                            report['wall_s']))
    return 1 if any(row.get('failure') for row in rows + radio_rows) else 0


def _print_tables(report: dict, load, radio_load) -> None:
    """
    Print the tables of a ``benchmark realtime`` report and the runs left incomplete.

    :param report: the report written to ``realtime.json`` (rows, floor, radio, cpu_hog).
    :param load: the load average at the start (three floats).
    :param radio_load: the load average before the radio rows.
    """
    rows, floors, radio_rows = report['rows'], report['floor'], report['radio']
    print()
    if rows:
        print(table(rows, load, report['cpu_hog']))
    if floors:
        print()
        print(floor_table(floors))
    if radio_rows:
        print()
        print(radio_table(radio_rows, radio_load, report['python_1e6_additions_ms']))
    for row in rows + radio_rows:
        if row.get('failure'):
            print('incomplete: {} robots {}: {}'.format(
                row['scenario'], row.get('robots', '1 (radio)'), row['failure']))


def _radio_rows(args, duration: float, out: Path):
    """Return (the radio rows, the load average before them); none with --quick."""
    if args.no_radio or args.quick:
        return [], None
    scenarios = [s.strip() for s in args.radio.split(',') if s.strip()]
    if not scenarios:
        raise BenchmarkError('--radio is empty: name a robot scenario, or --no-radio')
    delay = args.radio_delay
    if delay != 'auto' and not delay.isdigit():
        raise BenchmarkError('--radio-delay {!r} is invalid: an integer >= 0 or '
                             'auto'.format(delay))
    load = list(os.getloadavg())
    rows = []
    for scenario in scenarios:
        lockstep = lockstep_result(scenario, duration, out / 'lockstep')
        for samples, gaps in (('0', 'hold'), (delay, 'plan')):
            result, failure = radio_run(scenario, duration, samples,
                                        out / 'radio_{}_{}'.format(scenario, samples), _run,
                                        gaps)
            rows.append(radio_row(scenario, samples, result, lockstep, failure, gaps))
            print(radio_table(rows[-1:], os.getloadavg(), None).splitlines()[-1], flush=True)
    return rows, load


def _reference() -> float:
    """Return the machine reference: 10^6 Python additions [ms] (bench_compute)."""
    from t3mpc_ros.bench.stats import machine_reference
    return round(machine_reference(5)['python_1e6_additions_ms'], 1)
