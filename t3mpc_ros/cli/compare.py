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

import json
from pathlib import Path
import sys
import time
from typing import List, Optional

from t3mpc_ros.cli.errors import InputError
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.offline.compare import (evaluate, format_table, FULL, QUICK, tune,
                                       write_bar_plot, write_figures)
from t3mpc_ros.output import json_safe


def build_parser() -> OneLineParser:
    """Return the argument parser of ``compare``."""
    parser = OneLineParser(prog='compare', description=__doc__.split('\n\n')[0])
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
        json.dump(json_safe({'settings': settings, 'rows': rows, 'tuning': tuning,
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
