"""
``compare``: the paper's Table 3 done fairly, with every controller tuned the same way.

Usage::

    compare [--quick] [--out DIR] [--seeds N] [--budget B] [--train-seeds M] [--jobs J]
            [--scenarios NAME ...] [--render]

Runs every controller of :data:`~t3mpc_ros.core.comparison.CONTROLLERS` (MPC with the T3,
IT2 and T1 FLS, with no estimator and with the true F + d; the type-1 and interval type-2
fuzzy sliding-mode baselines) on every scenario of
:data:`~t3mpc_ros.core.comparison.SCENARIOS`: first the equal tuning (B candidates each on
M training seeds, :mod:`t3mpc_ros.core.comparison`), then the chosen candidate on N
held-out seeds.  Writes:

* ``DIR/compare.json``: ``rows`` (one per controller, scenario and held-out seed: per-state
  RMSE after settling, max |u|, max bound violation, compute median, ...), ``tuning`` (every
  candidate with its training cost, and the chosen one) and ``settings`` (seeds, budget,
  durations, wall time);
* ``DIR/table.md``: per-state RMSE after settling, mean and spread over the seeds, in the
  form of Table 3, with the paper's published numbers beside it, and the ablation ratios;
* ``DIR/figures/``: Figs. 4-10 of the paper for mpc-t3 (held-out seed 0) and
  ``DIR/figures/comparison.png``, a bar plot of the table.

``--quick`` is a smoke run (1 seed, budget 2 on 1 training seed of 2.5 s, 3 s evaluation
runs); the full run has 5 held-out seeds, a budget of 6 on 2 training seeds of 8 s and 25 s
evaluation runs (times measured in docs/compare.md).
Exit status 0, 2 for bad arguments, 1 if a run stopped early.
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import json
import math
import multiprocessing
from pathlib import Path
import sys
import time
from typing import Any, Dict, List, Optional

import numpy as np
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.simulate import _json_safe, InputError, load_scenario_mapping

#: Table 3 of the paper (RMSE of x1, x2, x3); the paper does not say on which scenario.
PUBLISHED = {'smc-t1': (1.3157, 1.0981, 1.5175), 'smc-it2': (1.2871, 0.2107, 0.1289),
             'mpc-t3': (0.0124, 0.0257, 0.0791)}
PUBLISHED_NAMES = {'smc-t1': 'Type-1 fuzzy based SMC [17]',
                   'smc-it2': 'Type-2 fuzzy based SMC [16]', 'mpc-t3': 'Proposed Method'}
#: The paper's figures: number -> (scenario, plot kind of plots.plot_run).
FIGURES = {4: ('unconstrained', 'states'), 5: ('unconstrained', 'controls'),
           6: ('constrained_pulse', 'states'), 7: ('constrained_pulse', 'controls'),
           8: ('chaotic', 'states'), 9: ('chaotic', 'phase2d'), 10: ('chaotic', 'controls')}
FULL = {'seeds': 5, 'budget': 6, 'train_seeds': 2, 'train_duration': 8.0, 'duration': None}
QUICK = {'seeds': 1, 'budget': 2, 'train_seeds': 1, 'train_duration': 2.5, 'duration': 3.0}


def _run_job(job: Dict[str, Any]) -> Dict[str, Any]:
    """Run one job; a run that raises becomes a failed row (a candidate then costs inf)."""
    try:
        return cmp.run(**job)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
        return {'controller': job['controller'], 'scenario': job['data'].get('name'),
                'seed': job['seed'], 'params': dict(job['params']), 'completed': False,
                'error': '{}: {}'.format(type(err).__name__, err),
                'rmse_after_settle': [math.nan] * 3, 'max_bound_violation': None,
                'compute_median_us': math.nan}


def run_jobs(jobs: List[Dict[str, Any]], workers: int) -> List[Dict[str, Any]]:
    """Run comparison jobs (keyword arguments of comparison.run), in order, on J processes."""
    if workers <= 1:
        return [_run_job(job) for job in jobs]
    # spawn: a fresh interpreter per worker, nothing inherited from the caller (tests may
    # have ROS threads running).
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context('spawn')) as pool:
        return list(pool.map(_run_job, jobs, chunksize=1))


def tune(scenarios: Dict[str, Dict[str, Any]], budget: int, seeds: List[int],
         duration: Optional[float], workers: int, runner=None) -> Dict[str, Dict[str, Any]]:
    """
    Run the equal tuning: every controller's candidates on the training seeds only.

    With a budget of 1 candidate 0 (the box's centre) is chosen without running it (cost None).

    :param runner: function (jobs, workers) -> rows (default :func:`run_jobs`).
    :returns: 'controller/scenario' -> {'candidates': [{params, cost, seeds}], 'chosen': i,
        'params': the chosen candidate}.
    """
    jobs, where = [], []
    for name, data in scenarios.items():
        for controller in cmp.CONTROLLERS:
            for i, params in enumerate(cmp.candidates(controller, name, data, budget)):
                for seed in (seeds if budget > 1 else ()):
                    jobs.append({'controller': controller, 'data': data, 'params': params,
                                 'seed': seed, 'duration': duration})
                    where.append((controller, name, i))
    rows = (runner or run_jobs)(jobs, workers)
    grouped: Dict[tuple, List[Dict[str, Any]]] = {}
    for key, row in zip(where, rows):
        grouped.setdefault(key, []).append(row)
    out = {}
    for name, data in scenarios.items():
        for controller in cmp.CONTROLLERS:
            cands = []
            for i, params in enumerate(cmp.candidates(controller, name, data, budget)):
                runs = grouped.get((controller, name, i), [])
                cands.append({'params': params,
                              'cost': cmp.tuning_cost(runs) if runs else None,
                              'seeds': [r['seed'] for r in runs],
                              'errors': [r['error'] for r in runs if 'error' in r]})
            chosen = cmp.select([math.inf if c['cost'] is None else c['cost'] for c in cands])
            out['{}/{}'.format(controller, name)] = {
                'candidates': cands, 'chosen': chosen, 'params': cands[chosen]['params']}
    return out


def evaluate(scenarios: Dict[str, Dict[str, Any]], tuning: Dict[str, Dict[str, Any]],
             seeds: List[int], duration: Optional[float], workers: int, runner=None):
    """Run each chosen candidate on the held-out seeds; return (rows, mpc-t3 traces)."""
    jobs = []
    for name, data in scenarios.items():
        for controller in cmp.CONTROLLERS:
            params = tuning['{}/{}'.format(controller, name)]['params']
            for seed in seeds:
                keep = controller == 'mpc-t3' and seed == seeds[0] and data.get(
                    'model', 'paper') == 'paper'
                jobs.append({'controller': controller, 'data': data, 'params': params,
                             'seed': seed, 'duration': duration, 'keep_trace': keep})
    rows = (runner or run_jobs)(jobs, workers)
    traces = {row['scenario']: row.pop('trace') for row in rows if 'trace' in row}
    return rows, traces


# ------------------------------------------------------------------------------ the table
def summary(rows: List[Dict[str, Any]]) -> Dict[tuple, Dict[str, Any]]:
    """Return (controller, scenario) -> mean and std over seeds of the per-state RMSE."""
    cells: Dict[tuple, List[Dict[str, Any]]] = {}
    for row in rows:
        cells.setdefault((row['controller'], row['scenario']), []).append(row)
    out = {}
    for key, group in cells.items():
        rmse = np.array([[math.nan if v is None else v for v in r['rmse_after_settle']]
                         for r in group], float)
        out[key] = {'mean': np.mean(rmse, axis=0).tolist(), 'std': np.std(rmse, axis=0).tolist(),
                    'n': len(group),
                    'violation': max(r['max_bound_violation'] or 0.0 for r in group),
                    'compute_us': float(np.median([r['compute_median_us'] for r in group])),
                    'completed': all(r['completed'] for r in group)}
    return out


def _num(value: float) -> str:
    """Four decimals as in Table 3, or two significant digits below 1e-3."""
    if value != 0.0 and abs(value) < 1e-3:
        return '{:.1e}'.format(value)
    return '{:.4f}'.format(value)


def _cell(stats, i):
    return '{} ± {:.1g}'.format(_num(stats['mean'][i]), stats['std'][i])


def format_table(rows: List[Dict[str, Any]], settings: Dict[str, Any]) -> str:
    """Return table.md: Table 3's form per scenario, the paper's numbers, the ablation."""
    stats = summary(rows)
    scenarios = [s for s in cmp.SCENARIOS if any(k[1] == s for k in stats)]
    lines = ['# Table 3, measured', '',
             'RMSE of z - r per chained state after the settling time, mean ± std over {} '
             'held-out seed(s) ({}); every controller tuned with the same budget of {} '
             'candidate(s) on {} training seed(s) (docs/compare.md). `sum` is x1 + x2 + x3, '
             'what the tuning minimises (on the training seeds), `viol.` the largest '
             'bound violation of any applied command, `step` the median compute time per '
             'step (us, this run, shared machine).'.format(
                 settings['seeds'], ', '.join(str(s) for s in settings['eval_seeds']),
                 settings['budget'], settings['train_seeds']), '']
    for name in scenarios:
        lines += ['## {}'.format(name), '',
                  '| controller | x1 | x2 | x3 | sum | viol. | step [us] |',
                  '|---|---|---|---|---|---|---|']
        for controller in cmp.CONTROLLERS:
            st = stats.get((controller, name))
            if st is None:
                continue
            flag = '' if st['completed'] else ' (stopped early)'
            lines.append('| {}{} | {} | {} | {} | {} | {:.1e} | {:.0f} |'.format(
                controller, flag, _cell(st, 0), _cell(st, 1), _cell(st, 2),
                _num(sum(st['mean'])), st['violation'], st['compute_us']))
        lines.append('')
    lines += ['## Beside the published Table 3', '',
              'The paper prints one RMSE per method and does not say for which scenario, '
              'reference, F, d or initial state (ERRATA section 5); its table appears in the '
              'constrained-case section.', '',
              '| method | paper x1 | paper x2 | paper x3 | scenario | measured x1 | x2 | x3 |',
              '|---|---|---|---|---|---|---|---|']
    for controller in ('smc-t1', 'smc-it2', 'mpc-t3'):
        pub = PUBLISHED[controller]
        for name in scenarios[:3]:
            st = stats.get((controller, name))
            if st is None:
                continue
            lines.append('| {} (`{}`) | {} | {} | {} | {} | {} | {} | {} |'.format(
                PUBLISHED_NAMES[controller], controller, *pub, name,
                *(_num(v) for v in st['mean'])))
    lines += ['', '## Ablation: x3 RMSE relative to mpc-t3', '',
              'Mean x3 RMSE of each controller divided by that of mpc-t3 on the same scenario '
              '(> 1: worse than mpc-t3).', '',
              '| scenario | ' + ' | '.join(cmp.CONTROLLERS) + ' |',
              '|---|' + '---|' * len(cmp.CONTROLLERS)]
    for name in scenarios:
        base = stats.get(('mpc-t3', name))
        if base is None:
            continue
        ratios = []
        for controller in cmp.CONTROLLERS:
            st = stats.get((controller, name))
            ratios.append('{:.2f}'.format(st['mean'][2] / base['mean'][2])
                          if st and base['mean'][2] > 0 else 'n/a')
        lines.append('| {} | {} |'.format(name, ' | '.join(ratios)))
    lines.append('')
    return '\n'.join(lines)


# ---------------------------------------------------------------------------- the figures
def write_figures(out: Path, rows: List[Dict[str, Any]],
                  traces: Dict[str, Dict[str, Any]]) -> Dict[str, str]:
    """Write Figs. 4-10 (mpc-t3) and the bar plot; return figure name -> file."""
    from t3mpc_ros.plots import plot_run
    figures: Dict[str, str] = {}
    files: Dict[str, Dict[str, str]] = {}
    for name, a in traces.items():
        files[name] = plot_run(out / name, a['t'], a['z'], a['r'], a['u'],
                               'mpc-t3, ' + name, ['u1', 'u2', 'u3'], a['fhat'], a['truth'])
    for number, (name, kind) in FIGURES.items():
        if name in files:
            figures['fig{}'.format(number)] = files[name][kind]
            if number == 9:
                figures['fig9_3d'] = files[name]['phase3d']
    figures.update(write_bar_plot(out, rows))
    return figures


def write_bar_plot(out: Path, rows: List[Dict[str, Any]]) -> Dict[str, str]:
    """Write out/comparison.png, the table as bars; return {'comparison': file}."""
    from t3mpc_ros.plots import _save, plt
    figures: Dict[str, str] = {}
    stats = summary(rows)
    scenarios = [s for s in cmp.SCENARIOS if any(k[1] == s for k in stats)]
    if scenarios:
        fig, axes = plt.subplots(len(scenarios), 1, figsize=(10, 2.6 * len(scenarios)),
                                 squeeze=False)
        width = 0.8 / len(cmp.CONTROLLERS)
        for ax, name in zip(axes[:, 0], scenarios):
            for j, controller in enumerate(cmp.CONTROLLERS):
                st = stats.get((controller, name))
                if st is None:
                    continue
                x = np.arange(3) + (j - len(cmp.CONTROLLERS) / 2 + 0.5) * width
                ax.bar(x, st['mean'], width, yerr=st['std'], label=controller, capsize=2)
            ax.set_yscale('log')
            ax.set_xticks(range(3))
            ax.set_xticklabels(['x1', 'x2', 'x3'])
            ax.set_ylabel('RMSE')
            ax.set_title(name, fontsize=9)
            ax.grid(True, axis='y', alpha=0.3)
        axes[0, 0].legend(fontsize=7, ncol=len(cmp.CONTROLLERS))
        fig.suptitle('RMSE after settling, mean and std over held-out seeds')
        figures['comparison'] = _save(fig, out / 'comparison.png')
    return figures


# ---------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``compare``."""
    parser = argparse.ArgumentParser(prog='compare', description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true',
                        help='smoke run: 1 seed, budget 2, 1 training seed, 3 s runs')
    parser.add_argument('--out', default='out/compare', help='output directory')
    parser.add_argument('--seeds', type=int, help='held-out seeds per cell (full: 5)')
    parser.add_argument('--budget', type=int, help='tuning candidates per controller (full: 6)')
    parser.add_argument('--train-seeds', type=int, help='training seeds (full: 2)')
    parser.add_argument('--jobs', type=int, default=1, help='worker processes (default 1)')
    parser.add_argument('--scenarios', nargs='+', choices=cmp.SCENARIOS,
                        help='a subset of the scenarios (default: all five)')
    parser.add_argument('--render', action='store_true',
                        help='only rewrite DIR/table.md and the bar plot from DIR/compare.json')
    return parser


def render(out: Path) -> int:
    """Rewrite table.md and the bar plot of an earlier run from its compare.json."""
    try:
        result = json.loads((out / 'compare.json').read_text(encoding='utf-8'))
        rows, settings = result['rows'], result['settings']
    except (OSError, ValueError, KeyError, TypeError) as err:
        print('compare: --render needs {}: {}'.format(out / 'compare.json', err),
              file=sys.stderr)
        return 2
    write_bar_plot(out / 'figures', rows)
    (out / 'table.md').write_text(format_table(rows, settings), encoding='utf-8')
    print((out / 'table.md').read_text(encoding='utf-8'))
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``compare``; returns the exit status."""
    args = build_parser().parse_args(argv)
    if args.render:
        return render(Path(args.out))
    plan = dict(QUICK if args.quick else FULL)
    for key, value in (('seeds', args.seeds), ('budget', args.budget),
                       ('train_seeds', args.train_seeds), ('jobs', args.jobs)):
        if value is not None and value < 1:
            print('compare: --{} = {} is invalid: must be an integer >= 1'.format(
                key.replace('_', '-'), value), file=sys.stderr)
            return 2
        if value is not None:
            plan[key] = value
    try:
        scenarios = {name: load_scenario_mapping(name)
                     for name in (args.scenarios or cmp.SCENARIOS)}
    except InputError as err:
        print('compare: {}'.format(err), file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    training, held_out = cmp.train_seeds(plan['train_seeds']), cmp.eval_seeds(plan['seeds'])
    tuning = tune(scenarios, plan['budget'], training, plan['train_duration'], plan['jobs'])
    print('compare: tuning done in {:.0f} s'.format(time.perf_counter() - start),
          file=sys.stderr, flush=True)
    rows, traces = evaluate(scenarios, tuning, held_out, plan['duration'], plan['jobs'])
    print('compare: evaluation done in {:.0f} s'.format(time.perf_counter() - start),
          file=sys.stderr, flush=True)
    settings = {'quick': args.quick, 'seeds': plan['seeds'], 'eval_seeds': held_out,
                'budget': plan['budget'], 'train_seeds': plan['train_seeds'],
                'train_seed_list': training, 'train_duration': plan['train_duration'],
                'duration': plan['duration'], 'jobs': plan['jobs'],
                'controllers': list(cmp.CONTROLLERS), 'scenarios': list(scenarios),
                'noise_std': cmp.NOISE_STD}
    figures = write_figures(out / 'figures', rows, traces)
    settings['wall_s'] = time.perf_counter() - start
    (out / 'table.md').write_text(format_table(rows, settings), encoding='utf-8')
    with open(out / 'compare.json', 'w', encoding='utf-8') as handle:
        json.dump(_json_safe({'settings': settings, 'rows': rows, 'tuning': tuning,
                              'figures': figures}), handle, indent=1, sort_keys=True)
    print((out / 'table.md').read_text(encoding='utf-8'))
    errors = [row for row in rows if 'error' in row] + [
        c for t in tuning.values() for c in t['candidates'] if c['errors']]
    if errors:
        print('compare: {} run(s) raised an error (see compare.json)'.format(len(errors)),
              file=sys.stderr)
    print('compare: {} rows in {:.0f} s; results in {}'.format(
        len(rows), settings['wall_s'], out.resolve()))
    return 0 if all(row['completed'] for row in rows) else 1


if __name__ == '__main__':
    sys.exit(main())
