"""
``fleet``: one process hosting one node kind for several robots, on one EventsExecutor.

Usage (what ``bringup --per-kind`` starts, one process per kind)::

    python -m t3mpc_ros.nodes.fleet KIND NS=PARAMS_FILE [NS=PARAMS_FILE ...]

KIND is ``reference``, ``estimator``, ``controller`` or ``plant``; each ``NS=FILE`` adds one
node of that kind in namespace NS with its own parameter file (``--ros-args -r __ns:=NS
--params-file FILE``, global arguments not used, as ``bringup --single-process`` composes
them).  The nodes share the process's executor and its clean shutdown (:func:`run_nodes`:
each node's last status at SIGINT / SIGTERM).  Bad arguments: one line, exit code 2.
"""

import sys
from typing import List, Optional

from t3mpc_ros.nodes.common import EXIT_BAD_INPUT, run_nodes

KINDS = ('reference', 'estimator', 'controller', 'plant')


def node_class(kind: str):
    """Return the node class of a kind (imported on demand: a process needs one kind)."""
    if kind == 'reference':
        from t3mpc_ros.nodes.reference import ReferenceNode
        return ReferenceNode
    if kind == 'estimator':
        from t3mpc_ros.nodes.estimator import EstimatorNode
        return EstimatorNode
    if kind == 'controller':
        from t3mpc_ros.nodes.controller import ControllerNode
        return ControllerNode
    from t3mpc_ros.nodes.plant import PlantNode
    return PlantNode


def _factory(cls, kind: str, ns: str, path: str):
    def make():
        return cls(kind, cli_args=['--ros-args', '-r', '__ns:=' + (ns or '/'),
                                   '--params-file', path], use_global_arguments=False)
    return make


def main(argv: Optional[List[str]] = None) -> int:
    """Run the nodes of one kind for the robots given; return the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in KINDS or len(argv) < 2 or \
            not all('=' in item for item in argv[1:]):
        print('fleet: usage: fleet KIND NS=PARAMS_FILE [NS=PARAMS_FILE ...] with KIND one '
              'of {}; got {}'.format(', '.join(KINDS), ' '.join(argv) or 'nothing'),
              file=sys.stderr)
        return EXIT_BAD_INPUT
    kind, robots = argv[0], [item.split('=', 1) for item in argv[1:]]
    cls = node_class(kind)
    return run_nodes([_factory(cls, kind, ns, path) for ns, path in robots], args=['fleet'])


if __name__ == '__main__':
    raise SystemExit(main())
