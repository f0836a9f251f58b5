"""
Compute benchmark: controller steps, estimator, offline simulation, QP solvers, imports.

Usage::

    benchmark compute [--quick] [--out DIR] [--against REV]

(also ``python -m t3mpc_ros.bench.compute``).  It prints the Markdown tables and
writes them to ``DIR/compute.md``, the results to ``DIR/compute.json`` (``--out``,
default out/benchmark, as the other benchmarks; checked before anything runs).

Every figure is a median and p99 over many repetitions on real closed-loop data (the QPs
have the active sets of a real run), with a machine reference (a Python loop and a numpy
matvec) so that figures from two machines can be compared.  ``--against REV`` also runs
the core of git revision REV (read with ``git show`` into a package of its own in this
process) side by side, step by step interleaved, so that machine noise hits both alike,
and reports the ratio old / new; it needs the git repository this file is in.
``--quick`` (for CI) uses short runs; the full mode (for docs/performance.md) runs the
25 s scenarios.

Figures: paper-mode step (estimate + QP + RLS update) at ny = 10 and 20; robot-mode step
with the estimate at N = 25 and 50 (and the OSQP part of each step); T3 / IT2 / T1 predict
+ update; offline simulation speed as x real time, of the interleaved closed loops and of
whole ``ClosedLoop.run`` calls (what ``simulate`` runs); the paper-mode QP with OSQP set up
once and updated (the package) against set up anew every step, and against DAQP, quadprog,
Clarabel, PIQP and proxsuite (the same QPs; the error of the first move, the one applied,
against quadprog's exact active-set solution, and status counts); the same for the
robot-mode QPs of robot_perturbed at N = 25, condensed for the dense solvers; the import
time of each node's module and whether it loads scipy, osqp or matplotlib; do-mpc (CasADi +
IPOPT) on the same paper-mode problem; pyit2fls's interval type-2 TSK inference on the
package's IT2 rule base against the package's IT2 and T3 predict.  The peers
(requirements-test.txt pins them) are measured in both modes: a peer that does not import
is an error.  Exit status 0, or 2 for bad arguments or a missing peer.
"""

import json
import subprocess
import sys
import time
from typing import Any, Dict, List, Optional

import numpy as np

from t3mpc_ros.bench.cores import core_at, current_core, ROOT, scenario_mapping, scenario_on
from t3mpc_ros.bench.peers import (do_mpc_comparison, pyit2fls_comparison, pyit2fls_table,
                                   require_peers, robot_solver_comparison, solver_comparison)
from t3mpc_ros.bench.stats import machine_reference, stats, time_solver
from t3mpc_ros.cli.errors import InputError, one_line
from t3mpc_ros.cli.files import check_output_dir
from t3mpc_ros.cli.parser import OneLineParser
NODE_MODULES = ('reference', 'estimator', 'controller', 'plant')


def closed_loop(name: str, steps: int, section: str, changes: Dict[str, Any],
                old=None) -> Dict[str, Any]:
    """
    Run a scenario's closed loop (and the old core's, step by step interleaved).

    :returns: the controller step (estimate + command + update, as ``simulate`` reports it)
        and the whole sample (plant and reference included), x real time, and for the
        current core the OSQP part of each step (``osqp``: update + solve, from the
        solver's calls; ``osqp_share``: its median over the step's median).
    """
    cores = {'new': current_core()}
    if old is not None:
        cores['old'] = old
    loops, wall, cpu = {}, {}, {}
    for key, core in cores.items():
        scenario = scenario_on(core, name, steps * 0.02 + 2.5, section, changes)
        loops[key] = core.scenario.ClosedLoop(scenario)
        wall[key], cpu[key] = [], []
    order = list(loops)
    spent, osqp = time_solver(loops['new'].controller), []
    for k in range(steps):
        for key in (order if k % 2 == 0 else order[::-1]):
            start, start_cpu = time.perf_counter(), time.thread_time()
            loops[key].step()
            wall[key].append(time.perf_counter() - start)
            cpu[key].append(time.thread_time() - start_cpu)
        osqp.append(spent[0])
        spent[0] = 0.0
    T = loops['new'].scenario.plant.T
    out = {}
    for key, loop in loops.items():
        # x real time on the wall clock, and on this thread's CPU time (what the run would
        # take on this machine without the other processes sharing its cores).
        out[key] = {'step': stats(loop.trace.compute), 'sample': stats(wall[key]),
                    'sample_cpu': stats(cpu[key]),
                    'x_real_time': float(steps * T / np.sum(wall[key])),
                    'x_real_time_cpu': float(steps * T / np.sum(cpu[key]))}
    out['new']['osqp'] = stats(osqp)
    out['new']['osqp_share'] = out['new']['osqp']['median_us'] / out['new']['step']['median_us']
    if old is not None:
        a, b = np.asarray(loops['old'].trace.z), np.asarray(loops['new'].trace.z)
        out['max_state_difference'] = float(np.max(np.abs(a - b)))
    return out


def offline_runs(duration: float, old=None) -> Dict[str, Any]:
    """
    Time ``ClosedLoop.run`` (what ``simulate`` runs) on chaotic and robot_perturbed.

    One whole run per core and scenario, the cores in alternating order; x real time is the
    simulated duration over the run's wall time (set-up excluded).
    """
    cores = {'new': current_core()}
    if old is not None:
        cores['old'] = old
    out: Dict[str, Any] = {}
    for n, name in enumerate(('chaotic', 'robot_perturbed')):
        order = list(cores) if n % 2 == 0 else list(cores)[::-1]
        for key in order:
            core = cores[key]
            data = scenario_mapping(name, duration)
            loop = core.scenario.ClosedLoop(core.scenario.scenario_from_mapping(data, name))
            start = time.perf_counter()
            loop.run()
            wall = time.perf_counter() - start
            out.setdefault(key, {})[name] = {'x_real_time': float(duration / wall),
                                             'steps': len(loop.trace.t)}
    return out


def fls(steps: int, old=None) -> Dict[str, Any]:
    """Predict + RLS update of the T3, IT2 and T1 estimators, interleaved (and the old)."""
    cores = {'new': current_core()}
    if old is not None:
        cores['old'] = old
    rng = np.random.default_rng(0)
    ests, times = {}, {}
    for key, core in cores.items():
        for kind in ('t3', 'it2', 't1'):
            ests[key, kind] = core.fuzzy.OnlineEstimator(core.fuzzy.FuzzySettings(kind=kind),
                                                         core.fuzzy.EstimatorSettings())
            times[key, kind] = []
    order = list(ests)
    for k in range(steps):
        x = np.array([np.sin(0.01 * k), np.cos(0.013 * k), np.sin(0.007 * k + 1)])
        target = 0.5 * np.sin(x[0]) * x[2] + 0.2 * x[1] ** 2 + 0.01 * rng.normal()
        for item in (order if k % 2 == 0 else order[::-1]):
            est = ests[item]
            start = time.perf_counter()
            est.predict(x, None)
            est.update(x, None, target)
            times[item].append(time.perf_counter() - start)
    out = {}
    for (key, kind), samples in times.items():
        out.setdefault(key, {})[kind] = stats(samples)
    return out


# ------------------------------------------------------------------------------- imports
def imports(repeats: int) -> Dict[str, Any]:
    """Import time of each node module in a fresh interpreter, and what it loads."""
    probe = ('import sys, time; t = time.perf_counter(); import t3mpc_ros.nodes.{}; '
             'print(time.perf_counter() - t, *(m in sys.modules for m in '
             '("scipy.sparse", "osqp", "matplotlib")))')
    out = {}
    # What the lazy imports spare the nodes that set up no QP.
    probe_solver = ('import time; t = time.perf_counter(); import scipy.sparse, osqp; '
                    'print(time.perf_counter() - t)')
    samples = [float(subprocess.run([sys.executable, '-c', probe_solver], capture_output=True,
                                    text=True, check=True).stdout) for _ in range(repeats)]
    out['scipy.sparse + osqp alone'] = {'import_ms': float(np.median(samples) * 1e3),
                                        'loads': {'scipy.sparse': True, 'osqp': True,
                                                  'matplotlib': False}}
    for node in NODE_MODULES:
        samples, loads = [], None
        for _ in range(repeats):
            result = subprocess.run([sys.executable, '-c', probe.format(node)],
                                    capture_output=True, text=True, cwd=str(ROOT))
            if result.returncode != 0:
                out[node] = {'error': result.stderr.strip().splitlines()[-1:]}
                break
            fields = result.stdout.split()
            samples.append(float(fields[0]))
            loads = dict(zip(('scipy.sparse', 'osqp', 'matplotlib'),
                             (f == 'True' for f in fields[1:])))
        else:
            out[node] = {'import_ms': float(np.median(samples) * 1e3), 'loads': loads}
    return out


# ------------------------------------------------------------------------------- reports
def run(quick: bool, against: Optional[str]) -> Dict[str, Any]:
    """Measure every figure; return the results as a JSON-ready mapping."""
    require_peers()
    old = core_at(against) if against else None
    steps_paper, steps_robot, steps_fls, steps_qp = ((40, 20, 200, 40) if quick else
                                                     (1250, 1250, 3000, 2000))
    results: Dict[str, Any] = {
        'mode': 'quick' if quick else 'full', 'against': against,
        'machine': machine_reference(1 if quick else 5)}
    results['paper_step'] = {'ny={}'.format(ny): closed_loop(
        'chaotic', steps_paper, 'mpc', {'ny': ny, 'nu': ny}, old) for ny in (10, 20)}
    results['robot_step'] = {'N={}'.format(n): closed_loop(
        'robot_perturbed', steps_robot, 'robot_mpc', {'horizon': n}, old) for n in (25, 50)}
    results['offline_run'] = offline_runs(3.0 if quick else 25.0, old)
    results['fls_predict_update'] = fls(steps_fls, old)
    results['paper_qp_solvers'] = {'ny={}'.format(ny): solver_comparison(ny, steps_qp)
                                   for ny in (10, 20)}
    results['robot_qp_solvers'] = robot_solver_comparison(steps_robot)
    results['do_mpc'] = do_mpc_comparison(20 if quick else 300)
    results['pyit2fls'] = pyit2fls_comparison(50 if quick else 3000)
    results['node_imports'] = imports(1 if quick else 5)
    return results


def _ratio(old: Optional[dict], new: dict) -> str:
    if not old:
        return ''
    return '{:.2f}'.format(old['median_us'] / new['median_us'])


def _step_rows(results: Dict[str, Any]) -> List[str]:
    """
    Return the table of the step and FLS timings, header included.

    :param results: the results of :func:`run`.
    :returns: the Markdown lines (medians / p99 in microseconds, and the --against columns).
    """
    against = results['against']
    head = '| figure | median [us] | p99 [us] |'
    rule = '|---|---|---|'
    if against:
        head += ' {} median [us] | ratio {} / now |'.format(against, against)
        rule += '---|---|'
    lines = [head, rule]

    def row(label, new, old=None):
        text = '| {} | {:.1f} | {:.1f} |'.format(label, new['median_us'], new['p99_us'])
        if against:
            text += ' {} | {} |'.format('{:.1f}'.format(old['median_us']) if old else '',
                                        _ratio(old, new))
        lines.append(text)

    for group, label in (('paper_step', 'paper-mode step'), ('robot_step', 'robot-mode step')):
        for size, res in results[group].items():
            row('{}, {} (estimate + MPC + RLS update)'.format(label, size), res['new']['step'],
                res.get('old', {}).get('step'))
            row('{}, {}: whole sample (plant, reference)'.format(label, size),
                res['new']['sample'], res.get('old', {}).get('sample'))
            row('{}, {}: whole sample, thread CPU time'.format(label, size),
                res['new']['sample_cpu'], res.get('old', {}).get('sample_cpu'))
            row('{}, {}: of the step, OSQP (update + solve, {:.0f} %)'.format(
                label, size, 100 * res['new']['osqp_share']), res['new']['osqp'])
    for kind, res in results['fls_predict_update']['new'].items():
        row('{} FLS predict + RLS update'.format(kind.upper()), res,
            results['fls_predict_update'].get('old', {}).get(kind))
    return lines


def _real_time_rows(results: Dict[str, Any]) -> List[str]:
    """
    Return the tables of the offline closed loop and of ClosedLoop.run as x real time.

    :param results: the results of :func:`run`.
    :returns: the Markdown lines, each table after an empty line.
    """
    against = results['against']
    lines = ['', '| offline closed loop | x real time (wall) | x real time (CPU) | {} |'.format(
        'at {}: wall / CPU'.format(against) if against else ''), '|---|---|---|---|']
    for group in ('paper_step', 'robot_step'):
        for size, res in results[group].items():
            new = res['new']
            lines.append('| {} {} | {:.0f} | {:.0f} | {} |'.format(
                group.split('_')[0], size, new['x_real_time'], new['x_real_time_cpu'],
                '{:.0f} / {:.0f}'.format(res['old']['x_real_time'], res['old']['x_real_time_cpu'])
                if 'old' in res else ''))
    runs = results['offline_run']
    lines += ['', '| ClosedLoop.run (as simulate runs it), whole scenario | x real time | '
              '{} |'.format('at {}'.format(against) if against else ''), '|---|---|---|']
    for name, res in runs['new'].items():
        lines.append('| {} ({} samples) | {:.0f} | {} |'.format(
            name, res['steps'], res['x_real_time'],
            '{:.0f}'.format(runs['old'][name]['x_real_time']) if 'old' in runs else ''))
    return lines


def _solver_table(caption: str, res: Dict[str, Any]) -> List[str]:
    """
    Return one table of QP solvers under its caption.

    :param caption: the sentence above the table.
    :param res: one entry of ``paper_qp_solvers`` or ``robot_qp_solvers``; its dict values
        are the solvers' rows.
    :returns: the Markdown lines, after an empty line.
    """
    lines = ['', caption, '',
             '| solver | median [us] | p99 [us] | first move: max error vs quadprog '
             '| statuses |',
             '|---|---|---|---|---|']
    for name, value in res.items():
        if isinstance(value, dict):
            err = value['max_error_vs_quadprog']
            lines.append('| {} | {:.1f} | {:.1f} | {} | {} |'.format(
                name, value['median_us'], value['p99_us'],
                '' if err is None else '{:.1e}'.format(err),
                ', '.join('{} {}'.format(k, v) for k, v in value['statuses'].items())))
    return lines


def _solver_tables(results: Dict[str, Any]) -> List[str]:
    """
    Return the tables of the paper-mode and robot-mode QP solvers.

    :param results: the results of :func:`run`.
    :returns: the Markdown lines.
    """
    lines = []
    for size, res in results['paper_qp_solvers'].items():
        lines += _solver_table(
            'Paper-mode QP, {}: {} variables, {} constraints, {:.0f} % of steps with '
            'an active bound at the first move.'.format(
                size, res['variables'], res['constraints'],
                100 * res['active_constraint_fraction']), res)
    res = results['robot_qp_solvers']
    lines += _solver_table(
        'Robot-mode QP, N = 25, robot_perturbed: condensed onto the inputs and heading '
        'slacks for the dense solvers, {} variables, {} constraints (the package '
        'solves the sparse form).'.format(res['variables'], res['constraints']), res)
    return lines


def _do_mpc_rows(dm: Dict[str, Any]) -> List[str]:
    """
    Return the table and the summary sentence of the do-mpc comparison.

    :param dm: the ``do_mpc`` entry of the results (:func:`do_mpc_comparison`).
    :returns: the Markdown lines, after an empty line.
    """
    return ['', '| paper-mode QP, ny = 10, pulse run | median [us] | p99 [us] |',
            '|---|---|---|',
            '| do-mpc make_step (CasADi + IPOPT) | {:.0f} | {:.0f} |'.format(
                dm['do_mpc_make_step']['median_us'], dm['do_mpc_make_step']['p99_us']),
            '| the package (OSQP updated, warm start), after each do-mpc step | {:.0f} | '
            '{:.0f} |'.format(dm['package_solve']['median_us'], dm['package_solve']['p99_us']),
            '| the package on the same states, back to back | {:.0f} | {:.0f} |'.format(
                dm['package_solve_back_to_back']['median_us'],
                dm['package_solve_back_to_back']['p99_us']), '',
            'do-mpc / package: {:.0f} x interleaved, {:.0f} x back to back ({} steps); '
            'largest difference of the first moves {:.1e}; against the exact solution of '
            'the package QP (quadprog): do-mpc {:.1e}, the package {:.1e}.'.format(
                dm['do_mpc_make_step']['median_us'] / dm['package_solve']['median_us'],
                dm['do_mpc_make_step']['median_us']
                / dm['package_solve_back_to_back']['median_us'],
                dm['do_mpc_make_step']['n'], dm['max_first_move_difference'],
                dm['max_first_move_error_vs_quadprog']['do_mpc'],
                dm['max_first_move_error_vs_quadprog']['package'])]


def _import_rows(node_imports: Dict[str, Any]) -> List[str]:
    """
    Return the table of the node modules' import times.

    :param node_imports: the ``node_imports`` entry of the results (:func:`imports`).
    :returns: the Markdown lines, after an empty line.
    """
    lines = ['', '| node module | import [ms] | loads scipy.sparse / osqp / matplotlib |',
             '|---|---|---|']
    for node, res in node_imports.items():
        if 'error' in res:
            lines.append('| {} | error: {} | |'.format(node, ' '.join(res['error'])))
        else:
            lines.append('| {} | {:.0f} | {} |'.format(node, res['import_ms'], ' / '.join(
                'yes' if v else 'no' for v in res['loads'].values())))
    return lines


def markdown(results: Dict[str, Any]) -> str:
    """Format the results as Markdown tables (medians / p99 in microseconds)."""
    m = results['machine']
    lines = ['Machine reference: 10^6 Python additions {:.1f} ms, numpy 32 x 32 matvec '
             '{:.2f} us. Mode: {}.'.format(m['python_1e6_additions_ms'],
                                           m['numpy_matvec_32_us'], results['mode']), '']
    lines += _step_rows(results)
    lines += _real_time_rows(results)
    lines += _solver_tables(results)
    lines += _do_mpc_rows(results['do_mpc'])
    lines += pyit2fls_table(results['pyit2fls'])
    lines += _import_rows(results['node_imports'])
    return '\n'.join(lines) + '\n'


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``benchmark compute``; returns the exit status."""
    parser = OneLineParser(prog='benchmark compute',
                           description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='short runs (CI)')
    parser.add_argument('--out', default='out/benchmark',
                        help='output directory: compute.json and compute.md')
    parser.add_argument('--against', metavar='REV',
                        help='also time the core of this git revision, side by side')
    args = parser.parse_args(argv)
    try:
        out = check_output_dir(args.out)
        results = run(args.quick, args.against)
    except (InputError, RuntimeError) as err:
        print('benchmark compute: {}'.format(one_line(err)), file=sys.stderr)
        return 2
    text = markdown(results)
    print(text, end='')
    (out / 'compute.json').write_text(json.dumps(results, indent=2) + '\n', encoding='utf-8')
    (out / 'compute.md').write_text(text, encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
