"""
What every t3mpc_ros node shares: the canonical main, QoS, conversions, diagnostics, watchdog.

* :func:`run_node` / :func:`run_nodes`: ros2/demos' talker main (init, spin, clean shutdown
  on Ctrl-C, SIGTERM or an external shutdown) on the EventsExecutor of rclpy.experimental
  (measured here: 35.7 k subscription callbacks/s against 4.3 k for the
  SingleThreadedExecutor), where a bad start-up input (parameter, settings, file) becomes
  one logged line and exit code 2.
* QoS profiles of the package's topics (:data:`QOS_DATA`, :data:`QOS_DIAGNOSTICS`).
* (Conversions between arrays and messages: :mod:`t3mpc_ros.nodes.messages`; reading a
  status back: :mod:`t3mpc_ros.nodes.status`, both without rclpy.)
* :class:`Diagnostics` (diagnostic_msgs on the global ``/diagnostics`` topic) and
  :class:`Watchdog` (input staleness measured on the node clock, so it works with sim time).
* :class:`PublishCounts`: messages published per topic, counted at the source, for the
  diagnostics (``published:<topic>`` keys) and :func:`wait_for_acks` for a last status at
  shutdown.
* :class:`Ring`: the last values of a per-step quantity (compute time, latency) in a
  preallocated array, summarised as median / p99 / max only when a status is built.
* The real-time start gate: :data:`READY_TOPIC` with :data:`QOS_READY` (latched).
"""

import faulthandler
import gc
import signal
import sys
import threading
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.core.stats import median_p99
from t3mpc_ros.nodes.params import ParameterError
from t3mpc_ros.nodes.startup import node_name_of
from t3mpc_ros.nodes.status import FINAL_KEY, PUBLISHED_PREFIX, status_values

# FINAL_KEY and status_values: nodes import them from here (their home is nodes.status).
__all__ = ['CountedPublisher', 'Diagnostics', 'DIAGNOSTICS_TOPIC', 'EXIT_BAD_INPUT', 'EXIT_OK',
           'FINAL_KEY', 'FinalStatus', 'LogThrottle', 'PublishCounts', 'QOS_DATA',
           'QOS_DIAGNOSTICS', 'QOS_READY', 'READY_TOPIC', 'Ring', 'run_node', 'run_nodes',
           'SHUTDOWN_ACK_SEC', 'STARTUP_ERRORS', 'status_values', 'wait_for_acks', 'Watchdog']

# --------------------------------------------------------------------------------------------
# QoS
# --------------------------------------------------------------------------------------------

#: Data topics (state, reference, reference_preview, estimate, control, cmd_vel, truth).
#: RELIABLE: in lockstep the plant waits for the command of the current step, so a lost
#: sample would stall the run, and the estimator learns from every (state, control) pair.
#: KEEP_LAST 100 rather than 1 or 10: with KEEP_LAST a reliable writer drops a sample that a
#: slow reader has not acknowledged once depth newer ones were written, and lockstep runs
#: at 100-250 samples/s here, so a recorder that pauses 50 ms to flush a chunk lost samples
#: at depth 10 (measured: 83 of 126 estimates in a bag).  100 samples cover a 0.4 s pause
#: in lockstep and 2 s at 50 Hz, for a few kB per topic.  VOLATILE: a late joiner must not
#: act on old samples.  A RELIABLE publisher also serves BEST_EFFORT subscribers (e.g.
#: sensor-data tools), so this is the most compatible choice.
QOS_DATA = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)

#: /diagnostics: RELIABLE, KEEP_LAST 10, VOLATILE (what diagnostic aggregators subscribe with).
QOS_DIAGNOSTICS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)

#: Absolute name: diagnostics are global by ROS convention, whatever the node namespace.
DIAGNOSTICS_TOPIC = '/diagnostics'

#: The controller's start signal (std_msgs/Bool, relative: one per robot).  True once every
#: input of a real-time controller is fresh and a command was computed from them; False
#: while its watchdog holds the robot.  The reference (``start_on: ready``) holds its first
#: sample until it reads True.
READY_TOPIC = 'controller_ready'

#: Latched (TRANSIENT_LOCAL, KEEP_LAST 1, RELIABLE): a reference started after the
#: controller still gets the controller's current readiness, as with ``ros2 run`` one by one.
QOS_READY = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)

# --------------------------------------------------------------------------------------------
# The canonical main
# --------------------------------------------------------------------------------------------

#: Start-up errors that mean "bad input", not "bug": logged as one line, exit code 2.
STARTUP_ERRORS = (ParameterError, SettingsError, OSError)

#: Exit codes of run_node.
EXIT_OK = 0
EXIT_BAD_INPUT = 2

# EventsExecutor.spin() in rclpy 7.1.6 keeps busy-looping after SIGINT/SIGTERM shut the
# context down (measured: 100 % CPU, never returns), and spin_once() without a timeout
# busy-loops too (94 % of a core, idle); spin_once(timeout) raises
# ExternalShutdownException instead, so the loop below spins in bounded slices.  A slice
# is a bound, not a delay: spin_once returns as soon as one event is handled, and an event
# arriving during the wait wakes it (measured: a 50 Hz topic from another thread reached
# its callback 0.16-0.26 ms median after publication with 0.5 s, 0.1 s and 0.001 s slices
# alike; bringup --per-kind with 2 robots in real time, 0.1 s slices: state-to-command
# latency median 2.9 ms, as with 0.001 s).  So the slice only sets how often an idle
# process wakes up to look at the stop flag (the signal handler runs between slices, so a
# Ctrl-C is handled within one slice): 1 ms slices cost an idle node 1.6 % of a core and a
# real-time robot's four node processes about 8 % of a core together (36-42 % against
# 31-33 % with 0.1 s, 20 s robot_perturbed runs side by side on the 2-core VM).
SPIN_SLICE_SEC = 0.1
#: [s] bound on a process's shutdown (last statuses, their acknowledgements, destroying the
#: nodes): past it the kernel ends the process (see _BoundedShutdown).
SHUTDOWN_BOUND_SEC = 20.0


class _StopFlag:
    """
    SIGINT / SIGTERM handler that only records the request.

    rclpy's default handling re-raises KeyboardInterrupt at whatever Python line is running,
    which inside a callback was logged as a FATAL "exception in callback" with a traceback
    (seen at every bringup shutdown).  Recording the signal and leaving the spin loop between
    callbacks shuts every node down without that noise.
    """

    def __init__(self):
        self.signal = None
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._record)
        return self

    def _record(self, signum, frame):
        self.signal = signum

    def __exit__(self, *exc):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        return False


def run_nodes(node_factories: Sequence[Callable[[], Node]],
              args: Optional[List[str]] = None) -> int:
    """
    Initialize rclpy, build the nodes, spin them on one EventsExecutor, shut down cleanly.

    The nodes use the global arguments (``--ros-args --params-file ...`` in ``args``).  A
    node may define ``on_shutdown()``; it is called once spinning has stopped, before the
    node is destroyed.  SIGINT / SIGTERM only end the spin loop (see :class:`_StopFlag`), so
    the context is still valid then and ``on_shutdown`` may publish a last message or send a
    stop frame on a serial port; after an external shutdown it is not.

    :param node_factories: callables returning a node each (e.g. the node classes).
    :param args: command-line arguments; None means ``sys.argv``.
    :returns: 0 after a clean shutdown (Ctrl-C, SIGTERM, external shutdown); 2 if a node could
        not start because of a bad input (:data:`STARTUP_ERRORS`), after logging the reason.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes: List[Node] = []
    executor = None
    stop = _StopFlag().__enter__()
    try:
        try:
            for factory in node_factories:
                nodes.append(factory())
        except STARTUP_ERRORS as err:
            get_logger(node_name_of(factory)).fatal('cannot start: {}'.format(err))
            return EXIT_BAD_INPUT
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        # Everything built so far (numpy, scipy, osqp, rclpy, the nodes) lives as long as
        # the process: moved out of the collector's reach, so that a full collection, which
        # otherwise walks all of it (3-4 ms here, in about 2 % of the samples of an offline
        # run: core.scenario.ClosedLoop.run), scans only what the run allocates.
        gc.collect()
        gc.freeze()
        context = rclpy.get_default_context()
        while context.ok() and stop.signal is None:
            executor.spin_once(timeout_sec=SPIN_SLICE_SEC)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        with _BoundedShutdown(SHUTDOWN_BOUND_SEC):
            if executor is not None:
                executor.shutdown()
            for node in reversed(nodes):
                on_shutdown = getattr(node, 'on_shutdown', None)
                if on_shutdown is not None:
                    on_shutdown()
                node.destroy_node()
            rclpy.try_shutdown()
        stop.__exit__()
    return EXIT_OK


class _BoundedShutdown:
    """
    End the process (SIGALRM's default action) if shutting down takes longer than ``seconds``.

    Seen once in a test run: after SIGINT a node process spun at 95 % of a core for 20
    minutes inside Fast DDS (``DomainParticipant::set_listener`` under ``destroy_node``,
    holding the GIL), so neither Python code nor a Python thread could end it; a kernel
    alarm can.  The last status and the acknowledgements come before (``on_shutdown``,
    bounded per publisher), so a process ended this way has sent what it had to; its exit
    status says it was killed, and its stderr has every thread's Python stack at that moment
    (faulthandler, chained to the default action), to say where it hung.  A timer set by
    someone else in this process (pytest-timeout uses the same ITIMER_REAL) is paused and
    restored.  Only in the main thread, where signals are handled.
    """

    def __init__(self, seconds: float):
        self.seconds = seconds
        self._saved = None

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        remaining, _ = signal.setitimer(signal.ITIMER_REAL, 0.0)
        self._saved = (signal.signal(signal.SIGALRM, signal.SIG_DFL), remaining,
                       time.monotonic())
        # Written from the signal handler in C, so it works while a thread holds the GIL.
        faulthandler.register(signal.SIGALRM, file=sys.stderr, all_threads=True, chain=True)
        signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            faulthandler.unregister(signal.SIGALRM)
            handler, remaining, started = self._saved
            signal.signal(signal.SIGALRM, handler)
            if remaining > 0.0:
                left = remaining - (time.monotonic() - started)
                signal.setitimer(signal.ITIMER_REAL, max(left, 1e-3))
        return False


def run_node(node_factory: Callable[[], Node], args: Optional[List[str]] = None) -> int:
    """
    Run one node as :func:`run_nodes` does; the body of every node's ``main``.

    Usage (setuptools' console script calls ``sys.exit(main())``)::

        def main(args=None):
            return run_node(ControllerNode, args)

    :param node_factory: callable returning the node (e.g. the node class).
    :param args: command-line arguments; None means ``sys.argv``.
    :returns: 0 after a clean shutdown, 2 after a bad start-up input.
    """
    return run_nodes([node_factory], args)


# --------------------------------------------------------------------------------------------
# Diagnostics
# --------------------------------------------------------------------------------------------

#: DiagnosticStatus levels by name (the message's constants are single bytes).
LEVELS: Mapping[str, bytes] = {
    'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
    'ERROR': DiagnosticStatus.ERROR, 'STALE': DiagnosticStatus.STALE}


def _value_text(value: Any) -> str:
    """Format a KeyValue value: floats with 6 significant digits, the rest with str()."""
    if isinstance(value, float):
        return format(value, '.6g')
    return str(value)


class Diagnostics:
    """
    Build and publish diagnostic_msgs/DiagnosticArray on the global ``/diagnostics`` topic.

    Status names follow diagnostic_updater: ``'<node fully qualified name>: <what>'``, so
    namespaced robots stay apart.

    :param node: the publishing node (its clock stamps the arrays, so sim time works).
    :param hardware_id: the DiagnosticStatus hardware_id (e.g. the robot or port).
    """

    def __init__(self, node: Node, hardware_id: str):
        self.node = node
        self.hardware_id = hardware_id
        self.publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                               QOS_DIAGNOSTICS)

    def status(self, what: str, level: str, message: str,
               values: Optional[Mapping[str, Any]] = None) -> DiagnosticStatus:
        """
        Return one DiagnosticStatus.

        :param what: the checked function, e.g. ``'mpc'`` (prefixed with the node name).
        :param level: ``'OK'``, ``'WARN'``, ``'ERROR'`` or ``'STALE'``.
        :param message: one-line summary.
        :param values: key/value pairs (values formatted by :func:`_value_text`).
        """
        if level not in LEVELS:
            raise ValueError('diagnostic level {!r} is not one of {}'.format(
                level, ', '.join(LEVELS)))
        return DiagnosticStatus(
            level=LEVELS[level], name='{}: {}'.format(self.node.get_fully_qualified_name(), what),
            message=message, hardware_id=self.hardware_id,
            values=[KeyValue(key=str(k), value=_value_text(v))
                    for k, v in (values or {}).items()])

    def array(self, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
        """Return the statuses as a DiagnosticArray stamped with the node clock."""
        msg = DiagnosticArray(status=list(statuses))
        msg.header.stamp = self.node.get_clock().now().to_msg()
        return msg

    def publish_all(self, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
        """Publish several statuses in one array; return the array published."""
        msg = self.array(statuses)
        self.publisher.publish(msg)
        return msg

    def publish(self, what: str, level: str, message: str,
                values: Optional[Mapping[str, Any]] = None) -> DiagnosticArray:
        """Publish one status now (see :meth:`status`); return the array published."""
        return self.publish_all([self.status(what, level, message, values)])


#: [s] per publisher: how long a node waits at shutdown for its last messages to be
#: acknowledged (bounded, so that a reader that never acknowledges cannot hold it up).
SHUTDOWN_ACK_SEC = 0.5


class CountedPublisher:
    """
    A publisher that counts what it publishes (see :class:`PublishCounts`).

    :param publisher: the rclpy publisher.
    :param counts: the dict the count lives in, keyed by the resolved topic name.
    """

    def __init__(self, publisher: Publisher, counts: Dict[str, int]):
        self.publisher = publisher
        self.topic_name = publisher.topic_name
        self._counts = counts
        counts.setdefault(self.topic_name, 0)

    def publish(self, msg: Any) -> None:
        """Publish ``msg`` and count it (not counted if rclpy raised)."""
        self.publisher.publish(msg)
        self._counts[self.topic_name] += 1

    def get_subscription_count(self) -> int:
        """Return the number of matched subscriptions (rclpy Publisher's)."""
        return self.publisher.get_subscription_count()

    def wait_for_all_acked(self, timeout: Duration) -> bool:
        """Wait until the matched readers acknowledged every sample (rclpy Publisher's)."""
        return self.publisher.wait_for_all_acked(timeout)


class PublishCounts:
    """
    The messages a node published, per resolved topic name, counted at the source.

    Every publish goes through a :class:`CountedPublisher`, so re-sends (the lockstep plant
    re-sends a held sample, the reference and estimator answer it again) are counted too:
    the number of steps does not give these numbers, the publish path does.  A recorded run
    can then be checked against what was really sent.

    :param node: the node that owns the publishers.
    """

    def __init__(self, node: Node):
        self.node = node
        self.counts: Dict[str, int] = {}
        self.publishers: List[CountedPublisher] = []

    def create_publisher(self, msg_type: Any, topic: str, qos: Any) -> CountedPublisher:
        """Create a counted publisher (arguments as ``Node.create_publisher``)."""
        publisher = CountedPublisher(self.node.create_publisher(msg_type, topic, qos),
                                     self.counts)
        self.publishers.append(publisher)
        return publisher

    def values(self) -> Dict[str, int]:
        """Return ``{'published:<topic>': count}`` for a diagnostic status."""
        return {PUBLISHED_PREFIX + topic: count for topic, count in sorted(self.counts.items())}


def wait_for_acks(publishers: Sequence[Any], timeout_sec: float = SHUTDOWN_ACK_SEC) -> None:
    """
    Wait (bounded, per publisher) until every matched reader acknowledged what was sent.

    Used at shutdown, after the last status: a reliable sample still in the writer when the
    process exits is lost to a reader that had not yet acknowledged it.

    :param publishers: rclpy publishers or :class:`CountedPublisher` s.
    :param timeout_sec: bound per publisher [s, wall].
    """
    for publisher in publishers:
        publisher.wait_for_all_acked(Duration(seconds=timeout_sec))


class FinalStatus:
    """
    Mixin for a node whose ``_report(final=...)`` publishes its status: a last one at shutdown.

    The 1 Hz status would otherwise leave the last second's counts unreported (messages per
    topic, steps, fallbacks).  :func:`run_nodes` calls ``on_shutdown`` once spinning has
    stopped; the node needs ``self.diagnostics`` and ``self.publish_counts``.  The waits for
    acknowledgements are bounded per publisher (:func:`wait_for_acks`).
    """

    def on_shutdown(self) -> None:
        """Publish a last status with the final counts (``final: True``); wait for acks."""
        if not self.context.ok():
            return
        self._report(final=True)
        wait_for_acks([self.diagnostics.publisher] + self.publish_counts.publishers)


class Ring:
    """
    The newest ``size`` values of a per-step quantity, in a preallocated float array.

    Adding is one store (no allocation on the control path); :meth:`summary` sorts a copy,
    and is called only when a status is built (1 Hz).

    :param size: how many values are kept.
    """

    def __init__(self, size: int = 4096):
        self._data = np.zeros(int(size))
        self.count = 0          # values added since the start (may exceed size)

    def add(self, value: float) -> None:
        """Add one value (the oldest is overwritten once the ring is full)."""
        self._data[self.count % self._data.size] = value
        self.count += 1

    def values(self) -> np.ndarray:
        """Return a copy of what is kept, in ring order rather than by age."""
        return self._data[:min(self.count, self._data.size)].copy()

    def summary(self, name: str, unit: str, scale: float, digits: int = 1) -> Dict[str, float]:
        """
        Return ``{name_median_unit, name_p99_unit, name_max_unit}`` of the values x ``scale``.

        Empty when nothing was added yet.
        """
        kept = self.values()
        if not kept.size:
            return {}
        kept *= scale
        stats = tuple(zip(('median', 'p99'), median_p99(kept))) + (('max', kept.max()),)
        return {'{}_{}_{}'.format(name, what, unit): round(float(value), digits)
                for what, value in stats}


# --------------------------------------------------------------------------------------------
# Watchdog
# --------------------------------------------------------------------------------------------

class LogThrottle:
    """
    Throttle log messages in Python, per key, before they reach rclpy's logger.

    rclpy decides its own ``throttle_duration_sec`` only after the logger has identified
    the call site (rcutils_logger.CallerId: inspect.getframeinfo, which reads the source
    file): measured 2.1 ms per suppressed call on the 2-core VM (27 ms for the first), so a
    warning throttled at every step cost a real-time controller about a tenth of its
    period.  Here the check is a dict lookup and a monotonic clock read, and rclpy is
    called (unthrottled) only when a message is due.

    :param logger: the node's logger (``node.get_logger()``).
    """

    def __init__(self, logger: Any):
        self.logger = logger
        self._last: Dict[str, float] = {}

    def due(self, key: str, period_sec: float) -> bool:
        """Return whether a message under ``key`` may be logged now (and note it if so)."""
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < period_sec:
            return False
        self._last[key] = now
        return True

    def log(self, key: str, period_sec: float, level: str, message: str) -> None:
        """Log ``message`` at ``level`` (info, warning, error, fatal) at most once a period."""
        if self.due(key, period_sec):
            getattr(self.logger, level)(message)


class Watchdog:
    """
    Tell which inputs are stale: last received longer ago than a timeout, or never.

    Arrival times are read from the node clock (``node.get_clock()``), so with use_sim_time
    the timeout is in simulated seconds, and a paused simulation never makes inputs stale.
    If the clock runs backwards (a simulation restarted, /clock reset), inputs received "in
    the future" count as stale until they arrive again: the safe reading.

    :param clock: the node clock.
    :param timeout_sec: age (s) beyond which an input is stale; > 0.
    :param inputs: names of the watched inputs.
    """

    def __init__(self, clock: Clock, timeout_sec: float, inputs: Sequence[str]):
        if not inputs or len(set(inputs)) != len(inputs):
            raise ValueError('Watchdog needs distinct input names, got {!r}'.format(inputs))
        self.clock = clock
        self.timeout_sec = timeout_sec
        self.inputs = tuple(inputs)
        self._last: Dict[str, Optional[int]] = dict.fromkeys(self.inputs)   # [ns]

    @property
    def timeout_sec(self) -> float:
        """Return the timeout (s)."""
        return self._timeout_sec

    @timeout_sec.setter
    def timeout_sec(self, value: float) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0.0:
            raise ValueError('Watchdog timeout must be > 0 s, got {!r}'.format(value))
        self._timeout_sec = float(value)

    def _now_ns(self) -> int:
        # rclpy's Clock.now() costs about 15 us here (a Time object per call); without
        # simulated time the node clock is the system clock, which time.time_ns() reads
        # directly.  With use_sim_time (or a clock of another type) the clock is asked.
        clock = self.clock
        if clock.clock_type == ClockType.ROS_TIME and \
                getattr(clock, 'ros_time_is_active', True) is False:
            return time.time_ns()
        return clock.now().nanoseconds

    def feed(self, name: str) -> None:
        """Record that input ``name`` arrived now."""
        if name not in self._last:
            raise KeyError('Watchdog has no input {!r}; inputs: {}'.format(
                name, ', '.join(self.inputs)))
        self._last[name] = self._now_ns()

    def reset(self) -> None:
        """Forget every arrival (all inputs stale until fed again)."""
        for name in self.inputs:
            self._last[name] = None

    def _age(self, name: str, now_ns: int) -> Optional[float]:
        last = self._last[name]
        return None if last is None else (now_ns - last) * 1e-9

    def age(self, name: str) -> Optional[float]:
        """Return seconds since input ``name`` arrived (negative if the clock ran back)."""
        return self._age(name, self._now_ns())

    def _stale_at(self, name: str, now_ns: int) -> bool:
        age = self._age(name, now_ns)
        return age is None or age < 0.0 or age > self._timeout_sec

    def is_stale(self, name: str) -> bool:
        """Return whether input ``name`` is missing, older than the timeout, or in the future."""
        return self._stale_at(name, self._now_ns())

    def stale(self) -> Tuple[str, ...]:
        """Return the names of the stale inputs, in the order given (empty: all fresh)."""
        now_ns = self._now_ns()
        return tuple(name for name in self.inputs if self._stale_at(name, now_ns))
