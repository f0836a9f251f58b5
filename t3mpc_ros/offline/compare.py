"""
The comparison study behind ``compare``: tuning draws, the held-out runs.

:func:`tune` and :func:`evaluate` run :mod:`t3mpc_ros.core.comparison`'s jobs (in worker
processes with ``jobs`` > 1); :mod:`t3mpc_ros.offline.compare_table` makes the tables and
:mod:`t3mpc_ros.offline.compare_plots` the figures.  The executable is
:mod:`t3mpc_ros.cli.compare`.
"""

import math
from typing import Any, Dict, List, Optional

import numpy as np
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.offline.workers import map_jobs

FULL = {'draws': 5, 'seeds': 5, 'budget': 6, 'train_seeds': 2, 'train_duration': 8.0,
        'duration': None}
QUICK = {'draws': 1, 'seeds': 1, 'budget': 2, 'train_seeds': 1, 'train_duration': 2.5,
         'duration': 3.0}
#: Keep every controller's trace of held-out seed 0, draw 0, on these (the paper's figures).
FIGURE_SCENARIOS = ('unconstrained', 'constrained_pulse', 'chaotic')


def _run_job(job: Dict[str, Any]) -> Dict[str, Any]:
    """Run one job; a run that raises becomes a failed row (a candidate then costs inf)."""
    try:
        return cmp.run(**job)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
        nan3 = [math.nan] * 3
        return {'controller': job['controller'], 'scenario': job['data'].get('name'),
                'seed': job['seed'], 'draw': job.get('draw', 0),
                'params': dict(job['params']), 'completed': False,
                'error': '{}: {}'.format(type(err).__name__, err),
                'rmse_after_settle': nan3, 'rmse': nan3, 'max_abs_u': [math.nan],
                'mean_abs_du': [math.nan], 'share_at_bound': math.nan, 'preview': None,
                'max_bound_violation': None, 'compute_median_us': math.nan}


def run_jobs(jobs: List[Dict[str, Any]], workers: int) -> List[Dict[str, Any]]:
    """Run comparison jobs (keyword arguments of comparison.run), in order, on J processes."""
    return map_jobs(_run_job, jobs, workers)


def load_scenarios(names: List[str]) -> Dict[str, Dict[str, Any]]:
    """Return name -> mapping of the named scenarios (the uncertainty family from its base)."""
    out = {}
    for name in names:
        if name in cmp.UNCERTAINTY:
            out[name] = cmp.family_mapping(
                name, load_scenario_mapping(cmp.UNCERTAINTY[name][0]))
        else:
            out[name] = load_scenario_mapping(name)
    return out


def tune(scenarios: Dict[str, Dict[str, Any]], budget: int, seeds: List[int],
         duration: Optional[float], workers: int, runner=None,
         draws: int = 1) -> Dict[str, Dict[str, Any]]:
    """
    Run the equal tuning of every draw: every controller's candidates on the training seeds.

    With a budget of 1 candidate 0 is chosen without running it (cost None).

    :param runner: function (jobs, workers) -> rows (default :func:`run_jobs`).
    :param draws: number of independent tuning draws.
    :returns: 'controller/scenario' -> {'draws': [{'candidates': [{params, cost, seeds}],
        'chosen': i, 'params': the chosen candidate}, one per draw]}.
    """
    plan = [(name, controller, draw, i, params)
            for name, data in scenarios.items() for controller in cmp.controllers_for(name)
            for draw in range(draws)
            for i, params in enumerate(cmp.candidates(controller, data, budget, draw))]
    jobs, where = [], []
    for name, controller, draw, i, params in plan:
        for seed in (seeds if budget > 1 else ()):
            jobs.append({'controller': controller, 'data': scenarios[name], 'params': params,
                         'seed': seed, 'duration': duration, 'draw': draw})
            where.append((controller, name, draw, i))
    grouped: Dict[tuple, List[Dict[str, Any]]] = {}
    for key, row in zip(where, (runner or run_jobs)(jobs, workers)):
        grouped.setdefault(key, []).append(row)
    out: Dict[str, Dict[str, Any]] = {}
    for name, controller, draw, i, params in plan:
        runs = grouped.get((controller, name, draw, i), [])
        entry = out.setdefault('{}/{}'.format(controller, name), {'draws': []})
        if i == 0:
            entry['draws'].append({'candidates': []})
        entry['draws'][draw]['candidates'].append({
            'params': params, 'cost': cmp.tuning_cost(runs) if runs else None,
            'seeds': [r['seed'] for r in runs],
            'errors': [r['error'] for r in runs if 'error' in r]})
    for entry in out.values():
        for result in entry['draws']:
            cands = result['candidates']
            result['chosen'] = cmp.select([math.inf if c['cost'] is None else c['cost']
                                           for c in cands])
            result['params'] = cands[result['chosen']]['params']
    return out


def evaluate(scenarios: Dict[str, Dict[str, Any]], tuning: Dict[str, Dict[str, Any]],
             seeds: List[int], duration: Optional[float], workers: int, runner=None):
    """
    Run each draw's chosen candidate on the held-out seeds.

    :returns: (runs, traces): traces[scenario]['all'][controller] (draw 0, seed seeds[0]) and
        traces[scenario]['seeds'][seed] (mpc-t3, draw 0) for :data:`FIGURE_SCENARIOS`.
    """
    jobs = []
    for name, data in scenarios.items():
        for controller in cmp.controllers_for(name):
            for draw, result in enumerate(tuning['{}/{}'.format(controller, name)]['draws']):
                for seed in seeds:
                    keep = draw == 0 and name in FIGURE_SCENARIOS and (
                        seed == seeds[0] or controller == 'mpc-t3')
                    jobs.append({'controller': controller, 'data': data, 'draw': draw,
                                 'params': result['params'], 'seed': seed,
                                 'duration': duration, 'keep_trace': keep})
    runs = (runner or run_jobs)(jobs, workers)
    traces: Dict[str, Dict[str, Dict[Any, Any]]] = {}
    for row in runs:
        if 'trace' not in row:
            continue
        trace = row.pop('trace')
        kept = traces.setdefault(row['scenario'], {'all': {}, 'seeds': {}})
        if row['seed'] == seeds[0]:
            kept['all'][row['controller']] = trace
        if row['controller'] == 'mpc-t3':
            kept['seeds'][row['seed']] = trace
    return runs, traces


__all__ = ('FULL', 'QUICK', 'evaluate', 'load_scenarios', 'run_jobs', 'tune')
