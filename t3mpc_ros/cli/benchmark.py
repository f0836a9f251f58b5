"""
``benchmark``: measured figures of the package, one subcommand per kind.

Usage::

    benchmark realtime [--quick] [--out DIR] [--robots 1,2,5,10,20] [--duration S]
                       [--scenarios NAME,...]
                       [--compose auto|processes|per-kind|per-robot|single] [--cpu-hog]
                       [--no-floor] [--radio NAME,...] [--no-radio | --only-radio]
                       [--radio-delay N|auto]
    benchmark compute [--quick] [--out DIR] [--against REV]
    benchmark graph [--quick] [--out DIR]

``realtime`` runs ``bringup --realtime`` for each robot count (``--compose``: ``processes``
one per node, ``per-kind`` one per node kind hosting every robot, ``per-robot`` one per
robot hosting its nodes, ``single`` one for everything; ``auto``, the default: processes
for one robot, per-robot for a fleet)
and, for the same scenarios, the lockstep figures (the offline ``simulate`` run, which a
lockstep bringup equals to 1e-9, test_bringup), and reports per robot count: the RMSE
after settling per chained state as a ratio to lockstep (median and worst robot), the
state-to-command latency (median of the robots' medians, worst p99; from the
controllers' final /diagnostics), CPU per robot (share of one core over the patrol,
from /proc: bringup's ``cpu``), deadline misses (commands later than T after their state,
or never computed, as a share of the patrols' samples), watchdog trips after the start (start-up
waiting is counted apart, ``startup_stale``), QP fallbacks and commands the monitor never
received, the largest violation of an input bound (speed, turn rate, their
accelerations, wheel speeds) in what the robots got (the simulated plant reports the input
it applied) and the samples whose input the plant's drive limited (``drive_limited``; n/a
without a simulated plant).  ``--cpu-hog`` runs a busy loop
(one Python process, one core) beside every real-time run, as the acceptance's loaded
case.  The first robot count also runs every scenario of ``--scenarios``; the others
the first scenario only.  It writes ``DIR/realtime.json`` and prints a Markdown table with
the machine's load average at the start (the figures are only as quiet as the machine).
Then, unless ``--no-floor``, the transport floor (:mod:`t3mpc_ros.bench.floor`: the
graph's shape with nothing computed) in separate processes and in one, for the same
duration: the latency and CPU that the messages and wake-ups alone cost, side by side.
Then the radio path's rows (:mod:`t3mpc_ros.bench.radio`; ``--radio``, default
robot_feasible, robot_perturbed and robot_chaotic; ``--no-radio`` skips them): each
scenario over serial_bridge and the robot emulator without delay compensation and with it
(``--radio-delay``, default auto: the bridge's measurement), side by side, against
lockstep, with the measured delay, the fallbacks by cause and the compute p99
(``--only-radio``: these rows alone).
``--quick``: one robot, the first scenario, 5 s, no radio rows.  A run that did not
complete (a plant that stopped at its theta limit, a timeout) is kept with what it
measured, marked
``(incomplete)``, and the command exits 1 once everything is written.

``compute`` (t3mpc_ros.bench.compute): the core's step times, solvers and imports; writes
``DIR/compute.json`` and ``DIR/compute.md``.
``graph`` (t3mpc_ros.bench.graph): lockstep bringup of ``chaotic`` per composition (one
process per node, per robot, single process): wall time, time to the first sample and
steady-state speed, and the resident size of every node process over a 1-hour soak
(``--quick``: 3 s runs, a 10 s soak); writes ``DIR/graph.json`` and ``DIR/graph.md``.

Subcommands are entries of :data:`SUBCOMMANDS` (name -> ``main(argv) -> exit code``), so a
new kind of benchmark is one more entry.  Bad arguments: one line, exit code 2.
"""

import sys
from typing import Callable, Dict, List, Optional

from t3mpc_ros.bench.realtime import realtime_main


#: name -> main(argv) -> exit status.
def compute_main(argv: List[str]) -> int:
    """``benchmark compute``: the core's step times and solvers (t3mpc_ros.bench.compute)."""
    # Imported here: the real-time benchmark needs none of it.
    from t3mpc_ros.bench import compute
    return compute.main(argv)


def graph_main(argv: List[str]) -> int:
    """``benchmark graph``: lockstep bringup speed, start-up, memory (t3mpc_ros.bench.graph)."""
    from t3mpc_ros.bench import graph
    return graph.main(argv)


SUBCOMMANDS: Dict[str, Callable[[List[str]], int]] = {
    'realtime': realtime_main,
    'compute': compute_main,
    'graph': graph_main,
}


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``benchmark``: dispatch to a subcommand."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ('-h', '--help'):
        print('usage: benchmark {{{}}} [options] (benchmark SUBCOMMAND --help: its options)\n\n'
              '{}'.format(','.join(SUBCOMMANDS), __doc__.split('\n\n')[0].strip()))
        return 0
    if not argv or argv[0] not in SUBCOMMANDS:
        given = 'no subcommand' if not argv else 'unknown subcommand {!r}'.format(argv[0])
        print('benchmark: {}; choose one of: {}'.format(given, ', '.join(SUBCOMMANDS)),
              file=sys.stderr)
        return 2
    return SUBCOMMANDS[argv[0]](argv[1:])


if __name__ == '__main__':
    sys.exit(main())
