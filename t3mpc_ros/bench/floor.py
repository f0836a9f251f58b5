"""
The transport floor of the real-time graph: its shape with no computation in it.

Usage::

    python -m t3mpc_ros.bench.floor [--compose processes|one] [--duration S] [--out FILE]

Three nodes stand for the plant, the estimator and the controller of one robot, with the
package's QoS (``QOS_DATA``), executor (EventsExecutor) and spin loop
(:func:`~t3mpc_ros.nodes.common.run_nodes`): ``source`` publishes a Vector3Stamped
``state`` at 50 Hz on a wall-clock timer, stamped on the timer's grid as the plant
stamps its states (a late tick is in the latency); ``relay``
answers each state at once with an ``estimate`` carrying its stamp; ``sink`` takes both
and answers with a ``control`` carrying the stamp, as soon as the estimate of a state it
has is in, and records the latency (now - the state's stamp); ``source`` reads
``control``, as the plant does.  Nothing is computed, so what the sink measures is what
the messages, the executors and the wake-ups of the processes cost: the floor under the
state-to-command latency of ``benchmark realtime`` (whose controller also solves a QP and
whose estimator runs the T3-FLS).  ``--compose processes`` runs each node in a process
of its own (the graph's default), ``one`` all three in one process (``bringup
--per-robot``).  The result (latency median / p99 / max in ms over the samples, the
samples answered, and the CPU time of the processes as a share of one core) is printed
as one JSON line and written to ``--out``.  Bad arguments: exit code 2.
"""

import json
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import List, Optional

from t3mpc_ros.cli.parser import OneLineParser

PERIOD = 0.02              # [s] 50 Hz, the package's T
START_TIMEOUT_SEC = 60.0   # [s] bound for the three nodes to match (an upper bound only)
ROLES = ('source', 'relay', 'sink')


def _stamped(stamp_ns: int, msg):
    """
    Set the header stamp of a message and return the message.

    :param stamp_ns: the stamp [ns since the epoch].
    :param msg: a message with a header (Vector3Stamped here).
    :returns: ``msg``, stamped.
    """
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return msg


def _ns_of(msg) -> int:
    """
    Return the header stamp of a message.

    :param msg: a message with a header.
    :returns: the stamp [ns since the epoch].
    """
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _source_class(duration: float):
    """
    Return the class of the ``source`` node (rclpy imported here, in the child).

    :param duration: how long it publishes states [s] (``duration / PERIOD`` samples).
    :returns: the Node subclass, built without arguments.
    """
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.node import Node
    from t3mpc_ros.nodes.common import QOS_DATA

    class Source(Node):
        def __init__(self):
            super().__init__('floor_source')
            self.pub = self.create_publisher(Vector3Stamped, 'floor/state', QOS_DATA)
            self.create_subscription(Vector3Stamped, 'floor/control', self._on_control,
                                     QOS_DATA)
            self.msg = Vector3Stamped()
            self.sent, self.answered, self.limit = 0, 0, int(round(duration / PERIOD))
            self.grid_t0 = None
            self.timer = self.create_timer(PERIOD, self._tick)

        def _tick(self):
            if self.pub.get_subscription_count() < 2:
                return                            # relay and sink not matched yet
            # Stamped on the timer's grid, as the plant stamps its states: a tick that
            # comes late is in the latency too (the earliest tick sets the grid's phase;
            # a tick missed altogether is a sample skipped, not a shift of the grid).
            period = int(PERIOD * 1e9)
            now = time.time_ns()
            if self.grid_t0 is None:
                self.grid_t0 = now
            stamp = self.grid_t0 + (now - self.grid_t0 + period // 2) // period * period
            if stamp > now:
                self.grid_t0 -= stamp - now
                stamp = now
            if self.sent < self.limit:
                self.pub.publish(_stamped(stamp, self.msg))
                self.sent += 1

        def _on_control(self, msg):
            self.answered += 1

    return Source


def _relay_class():
    """
    Return the class of the ``relay`` node (rclpy imported here, in the child).

    :returns: the Node subclass, built without arguments.
    """
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.node import Node
    from t3mpc_ros.nodes.common import QOS_DATA

    class Relay(Node):
        def __init__(self):
            super().__init__('floor_relay')
            self.pub = self.create_publisher(Vector3Stamped, 'floor/estimate', QOS_DATA)
            self.create_subscription(Vector3Stamped, 'floor/state', self._on_state, QOS_DATA)
            self.msg = Vector3Stamped()

        def _on_state(self, msg):
            self.pub.publish(_stamped(_ns_of(msg), self.msg))

    return Relay


def _sink_class(out: Optional[Path]):
    """
    Return the class of the ``sink`` node (rclpy imported here, in the child).

    :param out: the file of the result (JSON) written on shutdown, or None for none.
    :returns: the Node subclass, built without arguments.
    """
    from geometry_msgs.msg import Vector3Stamped
    import numpy as np
    from rclpy.node import Node
    from t3mpc_ros.core.stats import median_p99
    from t3mpc_ros.nodes.common import QOS_DATA

    class Sink(Node):
        def __init__(self):
            super().__init__('floor_sink')
            self.pub = self.create_publisher(Vector3Stamped, 'floor/control', QOS_DATA)
            self.create_subscription(Vector3Stamped, 'floor/state', self._on_state, QOS_DATA)
            self.create_subscription(Vector3Stamped, 'floor/estimate', self._on_estimate,
                                     QOS_DATA)
            self.msg = Vector3Stamped()
            self.waiting = None
            self.latencies: List[int] = []
            self.cpu_start = None

        def _on_state(self, msg):
            if self.cpu_start is None:
                self.cpu_start = (time.process_time(), time.monotonic())
                if out is not None:
                    out.with_suffix('.started').touch()   # the parent's CPU window opens
            self.waiting = _ns_of(msg)

        def _on_estimate(self, msg):
            stamp = _ns_of(msg)
            if stamp == self.waiting:
                self.waiting = None
                self.pub.publish(_stamped(stamp, self.msg))
                self.latencies.append(time.time_ns() - stamp)

        def on_shutdown(self):
            if out is None:
                return
            lat = np.asarray(self.latencies, float) * 1e-6
            cpu, wall = time.process_time(), time.monotonic()
            if self.cpu_start is not None:
                cpu, wall = cpu - self.cpu_start[0], wall - self.cpu_start[1]
            result = {'samples': int(lat.size), 'sink_cpu_share': cpu / wall if wall else 0.0}
            if lat.size:
                med, p99 = median_p99(lat)
                result.update(latency_median_ms=round(med, 3), latency_p99_ms=round(p99, 3),
                              latency_max_ms=round(float(lat.max()), 3))
            out.write_text(json.dumps(result), encoding='utf-8')

    return Sink


def _nodes(roles: List[str], duration: float, out: Optional[Path]):
    """Return factories of the nodes of these roles (rclpy imported here, in the child)."""
    kinds = {'source': _source_class(duration), 'relay': _relay_class(),
             'sink': _sink_class(out)}
    return [kinds[role] for role in roles]


def child_main(argv: List[str]) -> int:
    """Run the nodes of the roles given (``--roles a,b``) until SIGINT; return the exit code."""
    parser = OneLineParser(prog='bench_floor child')
    parser.add_argument('--roles', required=True)
    parser.add_argument('--duration', type=float, required=True)
    parser.add_argument('--out', default=None)
    args = parser.parse_args(argv)
    from t3mpc_ros.nodes.common import run_nodes
    return run_nodes(_nodes(args.roles.split(','), args.duration,
                            Path(args.out) if args.out else None), args=['bench_floor'])


def _cpu_seconds(pid: int) -> float:
    from t3mpc_ros.graph.proc import process_cpu_seconds
    return process_cpu_seconds(pid) or 0.0


def floor(compose: str, duration: float, out: Path) -> dict:
    """
    Run the floor graph for ``duration`` seconds of samples; return its result.

    :param compose: ``processes`` (one per node) or ``one`` (all three in one process).
    :param duration: seconds of 50 Hz samples.
    :param out: directory for the sink's result and the children's output.
    """
    out.mkdir(parents=True, exist_ok=True)
    groups = [[role] for role in ROLES] if compose == 'processes' else [list(ROLES)]
    sink_file = out / 'floor_sink_{}.json'.format(compose)
    for stale in (sink_file, sink_file.with_suffix('.started')):
        if stale.exists():
            stale.unlink()
    from t3mpc_ros.graph.processes import child_env      # the one child environment
    env = child_env()
    procs = []
    with open(out / 'floor_{}.log'.format(compose), 'w', encoding='utf-8') as log:
        for group in groups:
            cmd = [sys.executable, '-m', 't3mpc_ros.bench.floor', '--child', '--roles',
                   ','.join(group), '--duration', str(duration)]
            if 'sink' in group:
                cmd += ['--out', str(sink_file)]
            procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
        try:
            # The CPU window is the samples' (start-up excluded): from the first state the
            # sink saw, for all but the last second of them.
            started_file = sink_file.with_suffix('.started')
            deadline = time.monotonic() + START_TIMEOUT_SEC
            while not started_file.exists() and time.monotonic() < deadline and \
                    all(p.poll() is None for p in procs):
                time.sleep(0.05)
            first = {p.pid: _cpu_seconds(p.pid) for p in procs}
            started = time.monotonic()
            time.sleep(max(duration - 1.0, 0.5 * duration))
            cpu = sum(_cpu_seconds(p.pid) - first[p.pid] for p in procs)
            wall = time.monotonic() - started
            time.sleep(2.0)                       # the last samples and their answers
        finally:
            for proc in procs:
                proc.send_signal(signal.SIGINT)
            for proc in procs:
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    try:
        result = json.loads(sink_file.read_text(encoding='utf-8'))
    except (OSError, ValueError):
        result = {'samples': 0}
    result.update(compose=compose, processes=len(groups),
                  cpu_share=round(cpu / wall, 4) if wall > 0 else None)
    return result


def main(argv: Optional[List[str]] = None) -> int:
    """Run the floor graph once and print its result; return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ['--child']:
        return child_main(argv[1:])
    parser = OneLineParser(prog='bench_floor', description=__doc__.split('\n\n')[0])
    parser.add_argument('--compose', choices=('processes', 'one'), default='processes')
    parser.add_argument('--duration', type=float, default=20.0)
    parser.add_argument('--out', default=None, help='result JSON file')
    args = parser.parse_args(argv)
    if not 0.0 < args.duration <= 3600.0:
        parser.error('--duration must be in (0, 3600] s, got {}'.format(args.duration))
    out = Path(args.out) if args.out else None
    result = floor(args.compose, args.duration,
                   out.parent if out else Path('out') / 'bench_floor')
    text = json.dumps(result, sort_keys=True)
    if out:
        out.write_text(text + '\n', encoding='utf-8')
    print(text)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
