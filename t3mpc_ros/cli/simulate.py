"""
``simulate``: run scenarios offline (no ROS) and write their results and plots.

Usage::

    simulate SCENARIO [SCENARIO ...] [--out DIR] [--duration S] [--model paper|robot]
             [--plant chained|paper|unicycle] [--estimator t3|it2|t1|none] [--no-plots]
             [--key-file PATH --patrol-id ID]

SCENARIO is a YAML file or the name of a shipped scenario (``simulate --list``).  For each
scenario, ``DIR/NAME/result.json`` holds the metrics (per-state RMSE over the run and after
the settling time, max |u|, max bound violation, QP fallbacks, estimator RMSE, compute time
median and p99) and ``DIR/NAME/*.png`` the plots.  Exit status (docs/errors.md): 0 on
success; 2 for bad input, found before anything runs (one line naming the file, key and
value); 3 if a run stopped early (diverged: a non-finite state or an error beyond the
scenario's ``divergence_error``; or the plant left its valid range); 4 if a run completed
but more than ``max_fallback_share`` of its steps were QP fallbacks.
"""

from pathlib import Path
import sys
from typing import List, Optional

from t3mpc_ros.cli.errors import EXIT_BAD_INPUT, EXIT_OK, InputError, one_line
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.cli.verdict import failure_line, overall_exit
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.offline.simulate import (duration_error, format_table, prepare,
                                        refused_goal_line, run_one)
from t3mpc_ros.paths import scenario_names


def build_parser() -> OneLineParser:
    parser = OneLineParser(prog='simulate', description=__doc__.split('\n\n')[0])
    parser.add_argument('scenarios', nargs='*', help='scenario YAML files or shipped names')
    parser.add_argument('--list', action='store_true', help='list the shipped scenarios')
    parser.add_argument('--out', default='out/simulate', help='output directory')
    parser.add_argument('--duration', type=float, help='override the duration [s]')
    parser.add_argument('--model', choices=('paper', 'robot'), help='controller model')
    parser.add_argument('--plant', choices=('chained', 'paper', 'unicycle'), help='plant')
    parser.add_argument('--estimator', choices=('t3', 'it2', 't1', 'none'),
                        help='fuzzy estimator of F + d')
    parser.add_argument('--no-plots', action='store_true', help='write result.json only')
    parser.add_argument('--key-file', help='secret for a keyed chaotic reference')
    parser.add_argument('--patrol-id', default='', help='patrol id for the keyed reference')
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``simulate``; returns the exit status (docs/errors.md)."""
    args = build_parser().parse_args(argv)
    if args.list:
        print('\n'.join(scenario_names()))
        return EXIT_OK
    if not args.scenarios:
        print('simulate: give at least one scenario (shipped: {})'.format(
            ', '.join(scenario_names())), file=sys.stderr)
        return EXIT_BAD_INPUT
    if duration_error('simulate', args.duration):
        print(duration_error('simulate', args.duration), file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        loops = prepare(args)
    except (InputError, SettingsError) as err:
        print(one_line(err, 'simulate'), file=sys.stderr)
        return EXIT_BAD_INPUT
    results = []
    for loop in loops:
        results.append(run_one(loop.scenario, Path(args.out), not args.no_plots, loop=loop))
        for line in (refused_goal_line(results[-1]), failure_line(results[-1])):
            if line:
                print('simulate: ' + line, file=sys.stderr)
    print(format_table(results))
    print('results and plots: {}'.format(Path(args.out).resolve()))
    return overall_exit(r['exit_code'] for r in results)


if __name__ == '__main__':
    sys.exit(main())
