"""
``report``: results, plots and a Markdown summary of a recorded run, from its bag alone.

Usage::

    report BAG [--out DIR] [--settle S] [--scenario NAME|FILE] [--no-plots]

BAG is a bag directory written by ``recorder`` (mcap or sqlite3), or the folder of the parts
of a split recording (``NAME_0000``, ``NAME_0001``, ...; a part recovered with
``recorder --recover`` is used in place of the unfinished one).  It is read with rosbags'
Reader and deserialized with the rosbags typestore for Jazzy (``Stores.ROS2_JAZZY``; a
connection whose type hash differs from Jazzy's is refused), not with rclpy.

For each robot namespace with a ``state`` topic, the messages are paired into samples by
bringup's own pairing (:mod:`t3mpc_ros.core.pairing`) and their numbers taken as bringup
takes them (:mod:`t3mpc_ros.core.run_metrics`, the figures of
:func:`t3mpc_ros.core.scenario.metrics`), so they are bringup's for the run recorded and
``simulate``'s for the same lockstep scenario:

* lockstep bags (``/clock`` recorded): messages are paired by sample index, k = round(stamp
  / T) for ``state``, ``reference`` and ``control`` (header stamps) and k from the data of
  ``estimate`` and ``truth``; re-sent samples (the plant re-sends while it waits) count
  once; the trace holds the leading samples for which all of them are recorded, at most
  the scenario's duration / T (as simulate; the command the nodes compute for the plant's
  final state z_N is never applied);
* real-time bags: the patrol from the reference's start t_0 (``reference_preview``): the
  states stamped t >= t_0, each with the input the plant reports having applied after it
  (the next state's ``truth``; without truth, the command stamped like the state), the
  estimate and truth of its stamp and the reference interpolated at its time; at most the
  scenario's duration / T samples, ending where simulate would stop a diverging run.

Reported: per-state RMSE of z - r over the run and for t >= the settling time, control
extremes (min, max, max |u| per channel), the largest bound violation of the constrained
quantities, estimator RMSE of fhat - (F + d) where ``truth`` is recorded (else n/a), and from
the controller's last ``/diagnostics`` status (``<ns>/controller: mpc``, 1 Hz, cumulative
counters): deadline misses (compute > T), QP fallbacks, solver status counts and compute
time.  Beside the messages per topic in the bag, the summary shows how many the nodes
published (their own counts, ``published:<topic>`` in their last ``/diagnostics`` status,
the final one at a clean stop), so that lost messages show.  The bounds, T and the
settling time come from the scenario: the one the recorder stored in the bag
(``scenario_file``; topic ``/t3mpc_ros/scenario``), or ``--scenario``, which wins;
``--settle`` overrides the settling time.

Written to DIR (default ``BAG_report`` beside the bag): ``result.json`` (a list, one entry
per robot, keys as in simulate's result.json), ``report.md`` (tables and the images) and the
plots of ``simulate`` (states versus references, controls, 2-D and 3-D phase portraits and,
with an estimator and truth, the estimate), in ``DIR/<robot>/`` when there are several.

Exit status: 0 on success; 2 for bad input (not a bag, a bag that was not closed, a
truncated or corrupt bag, a bag without the needed topics, no scenario, bad arguments), with
one ``report: ...`` line saying what is wrong, never a traceback.
"""

import argparse
from pathlib import Path
import sys
from typing import List, Optional

from t3mpc_ros.bags.reader import ReportError
from t3mpc_ros.bags.report import report_bag
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.offline.simulate import format_table


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``report``."""
    parser = OneLineParser(prog='report', description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', help='bag directory written by recorder (or its split folder)')
    parser.add_argument('--out', help='output directory (default: BAG_report beside the bag)')
    parser.add_argument('--settle', type=float, help='settling time [s] (default: the '
                        "scenario's)")
    parser.add_argument('--scenario', help='scenario name or YAML (default: the one stored '
                        'in the bag)')
    parser.add_argument('--no-plots', action='store_true', help='write no plots')
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``report``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        out = report_bag(args.bag, args.out, args.scenario, args.settle, not args.no_plots)
    except ReportError as err:
        print('report: {}'.format(err), file=sys.stderr)
        return 2
    except OSError as err:
        print('report: {}: {}'.format(err.filename or args.bag, err.strerror or err),
              file=sys.stderr)
        return 2
    rows = [dict(r, fallbacks=r['fallbacks'] if isinstance(r['fallbacks'], int) else 0)
            for r in out['results']]
    print(format_table(rows))
    if any(not isinstance(r['fallbacks'], int) for r in out['results']):
        print('(fallbk: no controller diagnostics in the bag)')
    for res in out['results']:
        if not res['complete']:
            print('report: robot {}: {} of {} samples recorded (the run was stopped early?)'
                  .format(res['namespace'], res['steps'], res['samples_expected']))
    print('report: {}'.format(Path(out['markdown']).resolve()))
    return 0


if __name__ == '__main__':
    sys.exit(main())
