"""
``benchmark graph``: the lockstep graph's speed, start-up and memory.

Usage::

    benchmark graph [--quick] [--out DIR]

Runs lockstep ``bringup`` of the ``chaotic`` scenario, each run a process of its own, in
three compositions: ``processes`` (one process per node, bringup's default), ``per-robot``
(the four nodes in one process, ``--per-robot``) and ``single`` (every node in bringup's
process, ``--single-process``).  Per composition it reports the medians over the
repetitions of

* the wall time of the whole ``bringup`` command (interpreter start-up to exit, as a user
  sees it);
* the time to the first sample (``first_sample_s`` of bringup's result.json: from the start
  of bringup's process to the first state at its monitor);
* the steady-state speed, in x real time, from the monitor's sample times: the simulated
  time between the first and the last sample, ``(steps - 1) T``, over the wall time
  between their arrivals at the monitor (``last_sample_s - first_sample_s``, each to
  within bringup's 50 ms check period).  Start-up (interpreters, imports, discovery,
  bringup's waits) ends at the first sample and shutdown (stopping the nodes, the final
  status) begins after the last, so neither is in it: it is the stepping alone;
* CPU per sample: the CPU time (user + system, /proc) of bringup's process and of every
  node process between the first and the last sample (sampled every 0.1 s, interpolated
  at the two), per sample: what the shared machine's load does not inflate as it does
  the wall time;
* shutdown: the wall time from the last sample to the exit.

The repetitions interleave the compositions (one run of each in turn), so that the shared
machine's noise hits them alike.  Then a soak (one process per node): ``bringup`` of
``chaotic`` over ``soak`` simulated seconds, sampling the resident size (VmRSS of
/proc/PID/status) of bringup's process and of every node process it started; per process
the size at the first sample, at the end (the last sampling before the nodes stop), and
the growth per simulated hour over the whole run and over its second half (the start-up's
allocations are in the first).  What a run keeps by design is reported beside it: the
monitor in bringup's process keeps running figures, not the samples (measured here, in
bytes per sample, by feeding the real :class:`t3mpc_ros.graph.monitors.Monitor`
messages), the controller's rings are
preallocated (``Ring``, 4096 values each) and its pairing queues bounded, so a node
process's growth beyond its start-up is not by design.

Full mode: 5 repetitions of the 25 s scenario, a 3600 s soak (about 15-20 minutes on a
2-core VM).  ``--quick``: 1 run of 3 s per composition, a 10 s soak.  Writes
``DIR/graph.json`` and ``DIR/graph.md`` (the tables, with the machine reference of
``bench.compute.machine_reference`` and the load average) and prints the tables.  Exit 0;
1 when a run failed (one line naming it and its log); 2 for bad arguments.
"""

import json
import os
from pathlib import Path
import subprocess
import sys
import time
from typing import Dict, List, Optional

from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.core.stats import median
from t3mpc_ros.output import cell

SCENARIO = 'chaotic'
#: composition -> bringup's options.
COMPOSITIONS = {'processes': [], 'per-robot': ['--per-robot'],
                'single': ['--single-process']}
#: mode -> run length [s simulated], repetitions, soak [s simulated] and the period of its
#: RSS sampling [s wall].  (A run must exceed the scenario's settle_time, 2 s.)
MODES = {
    'full': {'duration': 25.0, 'repeats': 5, 'soak': 3600.0, 'rss_period': 5.0},
    'quick': {'duration': 3.0, 'repeats': 1, 'soak': 10.0, 'rss_period': 0.5},
}
# bringup --timeout: TIMEOUT_FACTOR x duration + TIMEOUT_SEC [s, wall]; an upper bound only.
TIMEOUT_FACTOR = 2.0
TIMEOUT_SEC = 120.0
CPU_PERIOD = 0.1            # [s, wall] CPU sampling of a run that samples no RSS


class RunFailed(RuntimeError):
    """A bringup run that did not complete (exit code 1 of the benchmark)."""


def _label(pid: int) -> Optional[str]:
    """Return the node module a child runs (``t3mpc_ros.nodes.NAME``: NAME), or None."""
    from t3mpc_ros.graph.proc import command_line
    argv = command_line(pid) or []
    for i, arg in enumerate(argv):
        if arg.startswith('t3mpc_ros.nodes.'):
            name = arg[len('t3mpc_ros.nodes.'):]
            # fleet robot NS: the per-robot process of one robot.
            return 'fleet ' + ' '.join(argv[i + 1:i + 3]) if name == 'fleet' else name
    return None


def run_bringup(duration: float, compose: str, out: Path, rss_period: Optional[float] = None
                ) -> dict:
    """
    Run lockstep bringup of the scenario once; return its figures.

    :param duration: simulated seconds.
    :param compose: a key of :data:`COMPOSITIONS`.
    :param out: bringup's --out (its log goes beside it).
    :param rss_period: sample the processes' resident sizes every this many wall seconds
        (None: none); their CPU times are sampled every CPU_PERIOD.
    :returns: ``wall_s``, ``first_sample_s``, ``last_sample_s``, ``steps``,
        ``steady_x_real_time``, ``ms_per_sample``, ``cpu_ms_per_sample``, ``shutdown_s``
        and, sampling RSS, ``rss``: label -> list of [wall seconds since the start, KiB].
    :raises RunFailed: bringup exited non-zero or wrote no result.
    """
    from t3mpc_ros.graph.proc import child_pids, process_cpu_seconds, rss_kib
    from t3mpc_ros.graph.processes import child_env
    cmd = [sys.executable, '-m', 't3mpc_ros.cli.bringup', '--scenario', SCENARIO,
           '--duration', str(duration), '--out', str(out),
           '--timeout', str(TIMEOUT_FACTOR * duration + TIMEOUT_SEC)] + COMPOSITIONS[compose]
    log = out.with_name(out.name + '.log')
    out.parent.mkdir(parents=True, exist_ok=True)
    rss: Dict[str, List[List[float]]] = {}
    cpu: List[List[float]] = []         # [wall seconds since the start, CPU seconds]
    next_rss = 0.0
    with open(log, 'w', encoding='utf-8') as handle:
        start = time.monotonic()
        proc = subprocess.Popen(cmd, env=child_env(), stdout=handle,
                                stderr=subprocess.STDOUT)
        while True:
            try:
                proc.wait(timeout=CPU_PERIOD)
                break
            except subprocess.TimeoutExpired:
                now = time.monotonic() - start
                used = 0.0
                sample_rss = rss_period is not None and now >= next_rss
                if sample_rss:
                    next_rss = now + rss_period
                for pid, label in [(proc.pid, 'bringup')] + [
                        (c, _label(c)) for c in child_pids(proc.pid)]:
                    if label is None:
                        continue
                    used += process_cpu_seconds(pid) or 0.0
                    size = rss_kib(pid) if sample_rss else None
                    if size is not None:
                        rss.setdefault(label, []).append([round(now, 2), size])
                cpu.append([now, used])
        wall = time.monotonic() - start
    if proc.returncode != 0:
        raise RunFailed('bringup {} --duration {} exited with code {} (log: {})'.format(
            compose, duration, proc.returncode, log))
    try:
        with open(out / 'result.json', 'r', encoding='utf-8') as handle:
            result = json.load(handle)[0]
    except (OSError, ValueError, IndexError, KeyError) as err:
        raise RunFailed('bringup {} --duration {} wrote no result ({}; log: {})'.format(
            compose, duration, err, log)) from None
    figures = {'wall_s': round(wall, 3), 'first_sample_s': result.get('first_sample_s'),
               'last_sample_s': result.get('last_sample_s'), 'steps': result.get('steps')}
    figures.update(steady_state(duration, figures))
    figures['cpu_ms_per_sample'] = cpu_per_sample(cpu, figures)
    if rss_period is not None:
        figures['rss'] = rss
    return figures


def steady_state(duration: float, run: dict) -> Dict[str, Optional[float]]:
    """
    Return the steady state of a run from its first and last sample (see above).

    :param duration: the run's simulated seconds (``steps`` samples of T = duration / steps).
    :param run: ``first_sample_s``, ``last_sample_s``, ``steps`` and ``wall_s``.
    :returns: ``steady_x_real_time``, ``ms_per_sample`` and ``shutdown_s`` (None where a
        figure is missing).
    """
    first, last, steps = run['first_sample_s'], run['last_sample_s'], run['steps']
    if first is None or last is None or not steps or steps < 2 or last <= first:
        return {'steady_x_real_time': None, 'ms_per_sample': None,
                'shutdown_s': None if last is None else round(run['wall_s'] - last, 3)}
    simulated = duration * (steps - 1) / steps
    return {'steady_x_real_time': round(simulated / (last - first), 2),
            'ms_per_sample': round(1e3 * (last - first) / (steps - 1), 3),
            'shutdown_s': round(run['wall_s'] - last, 3)}


def _at(samples: List[List[float]], t: float) -> Optional[float]:
    """Return the value of [t, value] samples at t (linear between neighbours), or None."""
    for (t0, v0), (t1, v1) in zip(samples, samples[1:]):
        if t0 <= t <= t1:
            return v0 if t1 == t0 else v0 + (v1 - v0) * (t - t0) / (t1 - t0)
    return None


def cpu_per_sample(cpu: List[List[float]], run: dict) -> Optional[float]:
    """
    Return the CPU time of the run's processes per sample in the steady state [ms].

    :param cpu: [wall seconds since the start, CPU seconds of bringup and its node
        processes], in time order.
    :param run: ``first_sample_s``, ``last_sample_s`` and ``steps``.
    :returns: the CPU time between the first and the last sample over ``steps - 1``, or
        None when the samplings do not span them.
    """
    first, last, steps = run['first_sample_s'], run['last_sample_s'], run['steps']
    if first is None or last is None or not steps or steps < 2:
        return None
    used = [_at(cpu, first), _at(cpu, last)]
    if None in used:
        return None
    return round(1e3 * (used[1] - used[0]) / (steps - 1), 3)


def summarize_rss(samples: List[List[float]], first_sample_s: Optional[float],
                  last_sample_s: Optional[float], simulated_s: float) -> Optional[dict]:
    """
    Return start, end and growth of one process's resident size over a soak.

    :param samples: [wall seconds since the start, KiB], in time order.
    :param first_sample_s: when the run's first sample arrived (start: the first sampling
        from then on; None: the first sampling).
    :param last_sample_s: when its last sample arrived (end: the last sampling before, as
        the nodes stop after it; None: the last sampling).
    :param simulated_s: the soak's simulated seconds (growth is per simulated hour).
    :returns: ``start_mib``, ``end_mib``, ``peak_mib``, ``growth_mib_per_h`` (end - start)
        and ``late_growth_mib_per_h`` (the second half's, end - middle, doubled).
    """
    running = [s for s in samples if (first_sample_s is None or s[0] >= first_sample_s) and
               (last_sample_s is None or s[0] <= last_sample_s)]
    if len(running) < 2:
        return None
    first, last = running[0], running[-1]
    middle = min(running, key=lambda s: abs(s[0] - 0.5 * (first[0] + last[0])))
    per_hour = 3600.0 / simulated_s / 1024.0
    return {'start_mib': round(first[1] / 1024.0, 1), 'end_mib': round(last[1] / 1024.0, 1),
            'peak_mib': round(max(s[1] for s in running) / 1024.0, 1),
            'growth_mib_per_h': round((last[1] - first[1]) * per_hour, 2),
            'late_growth_mib_per_h': round(2.0 * (last[1] - middle[1]) * per_hour, 2),
            'samplings': len(running)}


class _Subscriber:
    """Stands for the monitor's node: subscriptions are not needed to feed it messages."""

    def create_subscription(self, *args):
        return None


def monitor_bytes_per_sample(samples: int) -> float:
    """
    Return what bringup's lockstep Monitor keeps per sample [bytes] (tracemalloc).

    The real Monitor is fed ``samples`` samples as its callbacks store them: state,
    reference and control messages (Vector3Stamped, through its own handler), the estimate
    and the truth (the floats their parsers return).  Measured at the run's own count:
    its five dicts grow in steps (each resize doubles a table), so the bytes per sample
    depend on it.
    """
    import tracemalloc
    from geometry_msgs.msg import Vector3Stamped
    from t3mpc_ros.cli.files import load_scenario_mapping
    from t3mpc_ros.core.scenario import scenario_from_mapping
    from t3mpc_ros.graph.monitors import Monitor
    scenario = scenario_from_mapping(load_scenario_mapping(SCENARIO), SCENARIO)
    monitor = Monitor(_Subscriber(), '', scenario, subscribe_state=False)
    msg = Vector3Stamped()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for k in range(samples):
        t = k * scenario.plant.T
        msg.header.stamp.sec = int(t)
        msg.header.stamp.nanosec = int(round((t - int(t)) * 1e9))
        msg.vector.x, msg.vector.y, msg.vector.z = 0.1 * k, 0.2, 0.3
        for name in ('state', 'reference', 'control'):
            monitor._vector(name, msg)
        monitor._put('estimate', k, 0.5 + k)
        monitor._put('truth', k, 0.25 + k)
    kept = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    return kept / samples


def measure(mode: str, out: Path, log=print) -> dict:
    """Run every figure of ``mode``; return the report (what graph.json holds)."""
    from t3mpc_ros.bench.stats import machine_reference
    m = MODES[mode]
    report = {'mode': mode, 'scenario': SCENARIO,
              'machine': dict(machine_reference(3 if mode == 'full' else 1),
                              cpus=os.cpu_count(), load_average_at_start=list(os.getloadavg())),
              'duration_s': m['duration'], 'repeats': m['repeats']}
    runs = {c: [] for c in COMPOSITIONS}
    started = time.monotonic()
    for rep in range(m['repeats']):
        for compose in COMPOSITIONS:
            figures = run_bringup(m['duration'], compose,
                                  out / 'runs' / '{}_{}'.format(compose, rep))
            runs[compose].append(figures)
            log('{} (repetition {}): wall {:.2f} s, first sample {} s, steady state {} x '
                'real time'.format(compose, rep + 1, figures['wall_s'],
                                   figures['first_sample_s'],
                                   figures['steady_x_real_time']), flush=True)
    rows = []
    for compose, each in runs.items():
        row = {'composition': compose, 'options': COMPOSITIONS[compose], 'runs': each}
        for key in ('wall_s', 'first_sample_s', 'steady_x_real_time', 'ms_per_sample',
                    'cpu_ms_per_sample', 'shutdown_s'):
            row[key] = median(r[key] for r in each)
            row[key + '_range'] = [min(r[key] for r in each), max(r[key] for r in each)] \
                if all(r[key] is not None for r in each) else None
        rows.append(row)
    report['rows'] = rows
    log('soak: {:.0f} s simulated, one process per node'.format(m['soak']), flush=True)
    soak = run_bringup(m['soak'], 'processes', out / 'runs' / 'soak', m['rss_period'])
    processes = {label: summarize_rss(samples, soak['first_sample_s'],
                                      soak['last_sample_s'], m['soak'])
                 for label, samples in sorted(soak['rss'].items())}
    per_sample = monitor_bytes_per_sample(max(int(soak['steps'] or 0), 1))
    report['soak'] = {
        'simulated_s': m['soak'], 'wall_s': soak['wall_s'],
        'first_sample_s': soak['first_sample_s'], 'steps': soak['steps'],
        'cpu_ms_per_sample': soak['cpu_ms_per_sample'],
        'rss_period_s': m['rss_period'], 'processes': processes, 'samples': soak['rss'],
        'monitor_bytes_per_sample': round(per_sample, 1),
        'monitor_kept_mib': round(per_sample * (soak['steps'] or 0) / 2 ** 20, 1),
        'monitor_kept_mib_per_h': round(
            per_sample * (soak['steps'] or 0) / m['soak'] * 3600.0 / 2 ** 20, 1),
        'controller_rings': 'preallocated: Ring(4096) per figure (compute, latency), the '
                            'pairing queues bounded (deque maxlen 8)'}
    report['soak'].update(steady_state(m['soak'], soak))
    report['machine']['load_average_at_end'] = list(os.getloadavg())
    report['wall_s'] = round(time.monotonic() - started, 1)
    return report


def _cell(value, digits=2):
    return cell(value, digits)


def markdown(report: dict) -> str:
    """Return the Markdown tables of a report."""
    machine = report['machine']
    lines = [
        'Machine reference: 10^6 Python additions {:.1f} ms, numpy 32 x 32 matvec {:.2f} us; '
        '{} cores, load average {} at the start, {} at the end. Mode: {}.'.format(
            machine['python_1e6_additions_ms'], machine['numpy_matvec_32_us'],
            machine['cpus'], ' / '.join('{:.2f}'.format(v) for v in
                                        machine['load_average_at_start']),
            ' / '.join('{:.2f}'.format(v) for v in machine['load_average_at_end']),
            report['mode']),
        '',
        'Lockstep bringup of `{}` ({:.0f} s simulated), medians of {} run(s) per '
        'composition (range in brackets): wall = the whole command; first sample = from '
        "bringup's process start to the first state at the monitor; steady state = the "
        'simulated time between the first and the last sample over the wall time between '
        'them; CPU per sample = of every process of the run between them; shutdown = from '
        'the last sample to the exit.'.format(
            report['scenario'], report['duration_s'], report['repeats']),
        '',
        '| composition | wall [s] | first sample [s] | steady state [x real time] | '
        'per sample [ms] | CPU per sample [ms] | shutdown [s] |',
        '|---|---|---|---|---|---|---|']

    def figure(row, key, digits=2):
        span = row[key + '_range']
        if span is None or len(row['runs']) < 2:
            return _cell(row[key], digits)
        return '{} ({}-{})'.format(_cell(row[key], digits), _cell(span[0], digits),
                                   _cell(span[1], digits))

    for row in report['rows']:
        lines.append('| {} | {} | {} | {} | {} | {} | {} |'.format(
            row['composition'], figure(row, 'wall_s'), figure(row, 'first_sample_s'),
            figure(row, 'steady_x_real_time', 1), figure(row, 'ms_per_sample'),
            figure(row, 'cpu_ms_per_sample'), figure(row, 'shutdown_s')))
    soak = report['soak']
    lines += [
        '',
        'Soak: {:.0f} s simulated ({} samples), one process per node, {:.1f} s wall, steady '
        'state {} x real time, CPU {} ms per sample; resident size (VmRSS) sampled every '
        '{} s, start = the first sampling after the first sample, end = the last before '
        'the last sample; growth per simulated hour.'.format(
            soak['simulated_s'], soak['steps'], soak['wall_s'],
            _cell(soak.get('steady_x_real_time'), 1), _cell(soak.get('cpu_ms_per_sample')),
            soak['rss_period_s']),
        '',
        '| process | start [MiB] | end [MiB] | peak [MiB] | growth [MiB/h] | '
        'second half [MiB/h] | kept by design |',
        '|---|---|---|---|---|---|---|']
    design = {'bringup': "the monitor's trace: {:.0f} bytes per sample at {} samples = "
                         '{:.1f} MiB per simulated hour'.format(
                             soak['monitor_bytes_per_sample'], soak['steps'],
                             soak['monitor_kept_mib_per_h']),
              'controller': 'nothing that grows (rings preallocated, queues bounded)'}
    for label, figures in soak['processes'].items():
        if figures is None:
            lines.append('| {} | n/a | n/a | n/a | n/a | n/a | too few samplings |'.format(
                label))
            continue
        lines.append('| {} | {:.1f} | {:.1f} | {:.1f} | {:.2f} | {:.2f} | {} |'.format(
            label, figures['start_mib'], figures['end_mib'], figures['peak_mib'],
            figures['growth_mib_per_h'], figures['late_growth_mib_per_h'],
            design.get(label, 'nothing that grows')))
    return '\n'.join(lines) + '\n'


def main(argv: Optional[List[str]] = None) -> int:
    """Run ``benchmark graph``; return the exit status."""
    parser = OneLineParser(prog='benchmark graph',
                           description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true',
                        help='1 run of 3 s per composition, a 10 s soak (CI)')
    parser.add_argument('--out', default='out/benchmark', help='output directory')
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print('benchmark graph: --out {} cannot be created: {}'.format(
            args.out, err.strerror or err), file=sys.stderr)
        return 2
    try:
        report = measure('quick' if args.quick else 'full', out)
    except RunFailed as err:
        print('benchmark graph: {}'.format(err), file=sys.stderr)
        return 1
    text = markdown(report)
    with open(out / 'graph.json', 'w', encoding='utf-8') as handle:
        json.dump(report, handle, indent=2, sort_keys=True)
    (out / 'graph.md').write_text(text, encoding='utf-8')
    print(text, end='')
    print('written: {} ({:.0f} s)'.format((out / 'graph.json').resolve(), report['wall_s']))
    return 0


if __name__ == '__main__':
    sys.exit(main())
