"""
``fleet``: one process hosting several nodes on one EventsExecutor: a kind or a robot.

Usage (what ``bringup --per-kind`` starts, one process per kind, and ``bringup
--per-robot``, one process per robot)::

    python -m t3mpc_ros.nodes.fleet KIND NS=PARAMS_FILE [NS=PARAMS_FILE ...]
    python -m t3mpc_ros.nodes.fleet robot NS KIND=PARAMS_FILE [KIND=PARAMS_FILE ...]

KIND is ``reference``, ``estimator``, ``controller`` or ``plant``.  In the first form each
``NS=FILE`` adds one node of that kind in namespace NS; in the second each ``KIND=FILE``
adds that node of the robot in namespace NS.  Every node gets its own parameter file
(``--ros-args -r __ns:=NS --params-file FILE``, global arguments not used, as ``bringup
--single-process`` composes them).  The nodes share the process's executor and its clean
shutdown (:func:`run_nodes`: each node's last status at SIGINT / SIGTERM).  Why a robot
in one process: its messages then stay inside one DDS participant (no shared-memory
hand-over and wake-up of another process per message): a robot used 19-28 % of a core
so, against 26-40 % in four processes (docs/realtime.md).  Bad arguments: one line, exit
code 2.
"""

import importlib
import sys
from typing import List, Optional

from t3mpc_ros.cli.errors import EXIT_BAD_INPUT, EXIT_OK

#: The node kinds of one robot, in the order bringup starts them (the plant last), and the
#: one table of their classes (module, class), which bringup's composition uses too.
KINDS = ('reference', 'estimator', 'controller', 'plant')
CLASSES = {'reference': ('t3mpc_ros.nodes.reference', 'ReferenceNode'),
           'estimator': ('t3mpc_ros.nodes.estimator', 'EstimatorNode'),
           'controller': ('t3mpc_ros.nodes.controller', 'ControllerNode'),
           'plant': ('t3mpc_ros.nodes.plant', 'PlantNode'),
           'serial_bridge': ('t3mpc_ros.nodes.serial_bridge', 'SerialBridgeNode')}
ROBOT = 'robot'
USAGE = ('usage: fleet KIND NS=PARAMS_FILE [NS=PARAMS_FILE ...] or fleet robot NS '
         'KIND=PARAMS_FILE [KIND=PARAMS_FILE ...], with KIND one of {}'.format(', '.join(KINDS)))


def node_class(kind: str):
    """Return the node class of a kind (imported on demand: a process needs one kind)."""
    module, name = CLASSES[kind]
    return getattr(importlib.import_module(module), name)


def _factory(cls, kind: str, ns: str, path: str):
    def make():
        return cls(kind, cli_args=['--ros-args', '-r', '__ns:=' + (ns or '/'),
                                   '--params-file', path], use_global_arguments=False)
    return make


def _usage(argv: List[str]) -> int:
    print('fleet: {}; got {}'.format(USAGE, ' '.join(argv) or 'nothing'), file=sys.stderr)
    return EXIT_BAD_INPUT


def main(argv: Optional[List[str]] = None) -> int:
    """Run one kind's nodes for the robots given, or one robot's nodes; return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if '--help' in argv or '-h' in argv:
        print(USAGE)
        return EXIT_OK
    from t3mpc_ros.nodes.common import run_nodes    # rclpy: only for a process that runs
    if len(argv) >= 3 and argv[0] == ROBOT and '=' not in argv[1] and \
            all('=' in item for item in argv[2:]):
        ns, entries = argv[1], [item.split('=', 1) for item in argv[2:]]
        kinds = [kind for kind, _ in entries]
        if any(kind not in KINDS for kind in kinds) or len(set(kinds)) != len(kinds):
            return _usage(argv)
        return run_nodes([_factory(node_class(kind), kind, ns, path)
                          for kind, path in entries], args=['fleet'])
    if not argv or argv[0] not in KINDS or len(argv) < 2 or \
            not all('=' in item for item in argv[1:]):
        return _usage(argv)
    kind, robots = argv[0], [item.split('=', 1) for item in argv[1:]]
    cls = node_class(kind)
    return run_nodes([_factory(cls, kind, ns, path) for ns, path in robots], args=['fleet'])


if __name__ == '__main__':
    raise SystemExit(main())
