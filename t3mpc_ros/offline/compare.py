"""
The comparison study behind ``compare``: equal tuning, the held-out runs, Table 3, figures.

:func:`tune` and :func:`evaluate` run :mod:`t3mpc_ros.core.comparison`'s jobs (in worker
processes with ``jobs`` > 1); :func:`format_table` writes table.md, :func:`write_figures`
and :func:`write_bar_plot` the figures.  The executable is :mod:`t3mpc_ros.cli.compare`.
"""

from concurrent.futures import ProcessPoolExecutor
import math
import multiprocessing
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
from t3mpc_ros.core import comparison as cmp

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
    from t3mpc_ros.plots import plt, save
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
        figures['comparison'] = save(fig, out / 'comparison.png')
    return figures
