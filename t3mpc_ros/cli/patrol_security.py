"""
``patrol_security``: how far ahead an observer without the key predicts a keyed patrol.

Usage::

    patrol_security [--quick] [--out DIR] [--scenarios NAME ...] [--patrols N]
                    [--phases M] [--window W] [--sigmas S ...] [--distance D]
                    [--max-horizon S] [--seed N] [--tracking K] [--jobs J]

For each scenario (default ``chaotic_keyed`` and ``robot_chaotic_keyed``) the observer of
:mod:`t3mpc_ros.core.patrol_observer` watches N keyed patrols for W seconds with noise sigma
and predicts; the horizon is the time until its prediction leaves distance D of the route.
Two forms of the same reference are measured: the initial condition keyed only
(``key_horizon`` 0, the package's keyed patrol before the keyed horizon) and the keyed
horizon of the scenario (the bound is H + key_blend).  M window ends per patrol are spread
over one segment.  Writes ``DIR/patrol_security.json`` (every horizon), ``DIR/table.md``
and ``DIR/horizon.png``; prints the table.  The key is derived from ``--seed`` and is
nothing but a test key.  ``--quick``: 4 patrols, 2 window ends, sigma 0 and 0.01, a 30 s
cap.  ``--tracking K`` also runs each scenario's closed loop (simulate's) on K keys in both
forms and tabulates the RMSE after settling (the median over the keys), on J worker
processes with ``--jobs J`` (the same rows for any J).  Exit status
0; 2 for bad arguments; 1 if a keyed-horizon horizon exceeded its bound.
"""

import json
from pathlib import Path
import sys
from typing import List, Optional

from t3mpc_ros.cli.errors import InputError, one_line
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.offline.patrol import format_table, format_tracking, plot, run, SCENARIOS
from t3mpc_ros.output import json_safe


def build_parser() -> OneLineParser:
    """Return the command-line parser."""
    parser = OneLineParser(prog='patrol_security', description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true',
                        help='a smoke run (4 patrols, 2 window ends, sigma 0 and 0.01, 30 s cap)')
    parser.add_argument('--out', default='out/patrol_security', help='output directory')
    parser.add_argument('--scenarios', nargs='+', default=list(SCENARIOS),
                        help='scenarios with a chaotic reference')
    parser.add_argument('--patrols', type=int, help='keyed patrols per scenario')
    parser.add_argument('--phases', type=int, help='window ends per patrol')
    parser.add_argument('--window', type=float, default=2.0, help='observed seconds W')
    parser.add_argument('--sigmas', type=float, nargs='+', help='noise levels [m]')
    parser.add_argument('--distance', type=float, default=0.1, help='distance d [m]')
    parser.add_argument('--max-horizon', type=float, help='longest prediction checked [s]')
    parser.add_argument('--seed', type=int, default=0, help='seed of the test key and noise')
    parser.add_argument('--tracking', type=int, default=0, metavar='N',
                        help='also run the closed loop on N keys per form (tracking table)')
    parser.add_argument('--jobs', type=int, default=1, metavar='J',
                        help='worker processes for the --tracking runs (default 1)')
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``patrol_security``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        result = run(args)
    except (InputError, SettingsError) as err:
        print(one_line(err, 'patrol_security'), file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = format_table(result)
    if result['tracking']:
        table += '\n\n' + format_tracking(result['tracking'])
    (out / 'table.md').write_text(table + '\n', encoding='utf-8')
    result['plot'] = plot(result, out / 'horizon.png')
    with open(out / 'patrol_security.json', 'w', encoding='utf-8') as handle:
        json.dump(json_safe(result), handle, indent=2, sort_keys=True)
    print(table)
    print('results: {}'.format(out.resolve()))
    exceeded = sum(r['exceed'] or 0 for r in result['rows'])
    if exceeded:
        print('patrol_security: {} horizons exceeded H + key_blend'.format(exceeded),
              file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
