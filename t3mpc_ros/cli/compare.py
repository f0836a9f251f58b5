"""
``compare``: the paper's Table 3 as a reviewer would accept it.

Usage::

    compare [--quick] [--out DIR] [--draws D] [--seeds N] [--budget B] [--train-seeds M]
            [--jobs J] [--scenarios NAME ...] [--render]

Runs every controller of :data:`~t3mpc_ros.core.comparison.CONTROLLERS` (MPC with the T3,
IT2 and T1 FLS, with no estimator, with the true F + d and with a one-step preview; the
strong fuzzy sliding-mode baselines with and without the MPC's preview; the cited adaptive
fuzzy SMCs) on every scenario of :data:`~t3mpc_ros.core.comparison.SCENARIOS`, and the
estimators on the uncertainty family :data:`~t3mpc_ros.core.comparison.UNCERTAINTY`.  For
each of D independent tuning draws: the equal tuning (B candidates each on M training
seeds, :mod:`t3mpc_ros.core.comparison`), then the chosen candidate on N held-out seeds.
Writes:

* ``DIR/compare.json``: ``runs`` (one per controller, scenario, draw and held-out seed),
  ``rows`` (one per controller, scenario and draw: per-state RMSE after settling and over
  the run, max |u|, mean |delta u|, share at a bound, the preview used, the seed interval
  of the draw, the cell's interval over draws and seeds, the paired tests against mpc-t3),
  ``tuning`` (every draw's candidates with their training cost, and the chosen one) and
  ``settings``;
* ``DIR/table.md``: medians over draws with 95 % intervals, effort, the preview-matched
  pairs, the paper's numbers beside them, the ablation ratios (docs/compare.md);
* ``DIR/figures/``: Figs. 4-10 of the paper with every controller (draw 0, held-out seed 0),
  mpc-t3 from every seed's initial state, and ``comparison.png``.

``--quick`` is a smoke run (1 draw, 1 seed, budget 2 on 1 training seed of 2.5 s, 3 s
evaluation runs); the full run has 5 draws, 5 held-out seeds, a budget of 6 on 2 training
seeds of 8 s and 25 s evaluation runs (times measured in docs/compare.md).
Exit status 0, 2 for bad arguments, 1 if a run stopped early.
"""

import json
from pathlib import Path
import sys
import time
from typing import Any, Dict, List, Optional

from t3mpc_ros.cli.errors import InputError
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.offline.compare import evaluate, FULL, load_scenarios, QUICK, tune
from t3mpc_ros.offline.compare_plots import write_bar_plot, write_figures
from t3mpc_ros.offline.compare_table import cells, draw_rows, format_table
from t3mpc_ros.output import json_safe


# ---------------------------------------------------------------------------------- main
def build_parser() -> OneLineParser:
    """Return the argument parser of ``compare``."""
    parser = OneLineParser(prog='compare', description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true',
                        help='smoke run: 1 draw, 1 seed, budget 2, 1 training seed, 3 s runs')
    parser.add_argument('--out', default='out/compare', help='output directory')
    parser.add_argument('--draws', type=int, help='independent tuning draws (full: 5)')
    parser.add_argument('--seeds', type=int, help='held-out seeds per cell (full: 5)')
    parser.add_argument('--budget', type=int, help='tuning candidates per controller (full: 6)')
    parser.add_argument('--train-seeds', type=int, help='training seeds (full: 2)')
    parser.add_argument('--jobs', type=int, default=1, help='worker processes (default 1)')
    parser.add_argument('--scenarios', nargs='+', choices=cmp.ALL_SCENARIOS,
                        help='a subset of the scenarios (default: all)')
    parser.add_argument('--render', action='store_true',
                        help='only rewrite DIR/table.md, the bar plot and the rows from '
                        'DIR/compare.json')
    return parser


def render(out: Path) -> int:
    """Rewrite table.md, the bar plot and the per-draw rows of a run from its compare.json."""
    try:
        result = json.loads((out / 'compare.json').read_text(encoding='utf-8'))
        runs, settings = result['runs'], result['settings']
    except (OSError, ValueError, KeyError, TypeError) as err:
        print('compare: --render needs {}: {}'.format(out / 'compare.json', err),
              file=sys.stderr)
        return 2
    write_bar_plot(out / 'figures', runs)
    (out / 'table.md').write_text(format_table(runs, settings), encoding='utf-8')
    result['rows'] = draw_rows(cells(runs))
    with open(out / 'compare.json', 'w', encoding='utf-8') as handle:
        json.dump(json_safe(result), handle, indent=1, sort_keys=True)
    print((out / 'table.md').read_text(encoding='utf-8'))
    return 0


def _plan(args) -> Optional[Dict[str, Any]]:
    """Return the run's plan from the arguments, or None after printing what is wrong."""
    plan = dict(QUICK if args.quick else FULL)
    for key in ('draws', 'seeds', 'budget', 'train_seeds', 'jobs'):
        value = getattr(args, key)
        if value is not None and value < 1:
            print('compare: --{} = {} is invalid: must be an integer >= 1'.format(
                key.replace('_', '-'), value), file=sys.stderr)
            return None
        if value is not None:
            plan[key] = value
    return plan


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``compare``; returns the exit status."""
    args = build_parser().parse_args(argv)
    if args.render:
        return render(Path(args.out))
    plan = _plan(args)
    if plan is None:
        return 2
    try:
        scenarios = load_scenarios(list(args.scenarios or cmp.ALL_SCENARIOS))
    except InputError as err:
        print('compare: {}'.format(err), file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    training, held_out = cmp.train_seeds(plan['train_seeds']), cmp.eval_seeds(plan['seeds'])
    tuning = tune(scenarios, plan['budget'], training, plan['train_duration'], plan['jobs'],
                  draws=plan['draws'])
    print('compare: tuning done in {:.0f} s'.format(time.perf_counter() - start),
          file=sys.stderr, flush=True)
    runs, traces = evaluate(scenarios, tuning, held_out, plan['duration'], plan['jobs'])
    print('compare: evaluation done in {:.0f} s'.format(time.perf_counter() - start),
          file=sys.stderr, flush=True)
    settings = dict(plan, quick=args.quick, eval_seeds=held_out, train_seed_list=training,
                    controllers=list(cmp.CONTROLLERS), scenarios=list(scenarios),
                    noise_std=cmp.NOISE_STD, uncertainty=cmp.UNCERTAINTY)
    figures = write_figures(out / 'figures', runs, traces, scenarios)
    settings['wall_s'] = time.perf_counter() - start
    (out / 'table.md').write_text(format_table(runs, settings), encoding='utf-8')
    with open(out / 'compare.json', 'w', encoding='utf-8') as handle:
        json.dump(json_safe({'settings': settings, 'rows': draw_rows(cells(runs)),
                             'runs': runs, 'tuning': tuning, 'figures': figures}),
                  handle, indent=1, sort_keys=True)
    print((out / 'table.md').read_text(encoding='utf-8'))
    errors = [row for row in runs if 'error' in row] + [
        c for t in tuning.values() for d in t['draws'] for c in d['candidates'] if c['errors']]
    if errors:
        print('compare: {} run(s) raised an error (see compare.json)'.format(len(errors)),
              file=sys.stderr)
    print('compare: {} runs in {:.0f} s; results in {}'.format(
        len(runs), settings['wall_s'], out.resolve()))
    return 0 if all(row['completed'] for row in runs) else 1


if __name__ == '__main__':
    sys.exit(main())
