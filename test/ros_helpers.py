"""
Launch-free test toolkit for rclpy nodes (after ros2/rclpy's own tests).

* Fixtures: ``ros_context`` (a fresh Context per test, always shut down), ``executor``
  (a SingleThreadedExecutor on it) and ``probe`` (a node beside the node under test).
  Import them into a test module to use them.
* :func:`spin_until`: spin until a predicate holds or a generous deadline passes; it returns
  whether the predicate held, so tests assert on outcomes, never on timing.
* :class:`ParamClient`: the node's real parameter services (list, get, set, set atomically,
  describe) through ``rclpy.parameter_client.AsyncParameterClient``.
* :func:`topic_types`: topics and types as ``ros2 topic list -t`` shows them (graph API).
* :func:`spinning`: add a node to the executor for the duration of a with-block (fixtures);
  :func:`spun` the same for the nodes a test builds as it goes.
* Processes: :func:`child_env`, :class:`LineReader` and :func:`inet_sockets` (the UDP/TCP
  sockets a process holds, from /proc); :func:`ros2_run_lookup` finds an executable in an
  install prefix the way ``ros2 run`` does.
"""

import contextlib
import gc
import os
from pathlib import Path
import queue
import re
import socket
import threading
import time
from typing import (Any, Callable, Dict, Iterator, List, Mapping, NamedTuple, Optional,
                    Sequence)

import pytest
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
import rclpy
from rclpy.context import Context
from rclpy.exceptions import InvalidHandle
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.task import Future

ROOT = Path(__file__).resolve().parent.parent
TEST_DIR = Path(__file__).resolve().parent

#: Deadline for anything that needs DDS discovery or a service round trip; generous because
#: the test machine is a shared 2-core VM.  Only an upper bound: nothing waits for it when
#: the condition holds earlier.
DEADLINE_SEC = 20.0
#: ParamClient re-sends a request this many times within DEADLINE_SEC (see _request).
REQUEST_TRIES = 4


@contextlib.contextmanager
def fresh_context(args: Optional[List[str]] = None) -> Iterator[Context]:
    """
    Initialize a new rclpy Context and shut it down afterwards, whatever happens.

    A node still alive on it when the block ends is destroyed and, if the block itself did
    not fail, fails it: shutting the context down does not remove a node from the graph, so
    a forgotten node kept its topics in this process's participant until the garbage
    collector happened to free it, and a later test saw its publishers (seen in CI: an
    estimator left by one test gave the recorder's tests an /estimate writer and a second
    /state reader).
    """
    context = Context()
    rclpy.init(args=args, context=context)
    try:
        yield context
    except BaseException:
        _destroy_nodes(context)
        raise
    else:
        leaked = _destroy_nodes(context)
        assert not leaked, 'the test left nodes alive (destroy them): {}'.format(leaked)
    finally:
        rclpy.try_shutdown(context=context)


def _destroy_nodes(context: Context) -> List[str]:
    """
    Destroy every node on ``context`` not yet destroyed; return their names.

    Unreachable nodes count too: gc.get_referrers sees them until a collection, and until
    then they are on the graph.
    """
    names = []
    for holder in gc.get_referrers(context):
        if not isinstance(holder, dict):
            continue
        for node in gc.get_referrers(holder):
            if not isinstance(node, Node) or getattr(node, '__dict__', None) is not holder:
                continue
            try:
                with node.handle:
                    pass
            except InvalidHandle:
                continue                    # already destroyed
            names.append(node.get_fully_qualified_name())
            node.destroy_node()
    return sorted(names)


@pytest.fixture
def ros_context() -> Iterator[Context]:
    """Yield a fresh Context for one test."""
    with fresh_context() as context:
        yield context


@pytest.fixture
def executor(ros_context: Context) -> Iterator[Executor]:
    """Yield a SingleThreadedExecutor on the test's Context."""
    spinner = SingleThreadedExecutor(context=ros_context)
    try:
        yield spinner
    finally:
        spinner.shutdown()


@pytest.fixture
def probe(ros_context: Context, executor: Executor) -> Iterator[Node]:
    """Yield a probe node (spun by ``executor``) to look at the node under test."""
    with spinning(executor, Node('probe', context=ros_context)) as node:
        yield node


@contextlib.contextmanager
def spun(executor: Executor, shut_down: bool = False) -> Iterator[Callable[[Node], Node]]:
    """
    Yield add(node): spin ``node`` on ``executor`` (returns it) until the block ends.

    Then every node added is removed and destroyed, newest first; with ``shut_down`` its
    ``on_shutdown`` (last status, as run_node sends it) runs before.
    """
    nodes: List[Node] = []

    def add(node: Node) -> Node:
        executor.add_node(node)
        nodes.append(node)
        return node

    try:
        yield add
    finally:
        for node in reversed(nodes):
            executor.remove_node(node)
            if shut_down:
                node.on_shutdown()
            node.destroy_node()


@contextlib.contextmanager
def spinning(executor: Executor, node: Node) -> Iterator[Node]:
    """Add ``node`` to ``executor``; remove and destroy it when the block ends."""
    executor.add_node(node)
    try:
        yield node
    finally:
        executor.remove_node(node)
        node.destroy_node()


def ros2_run_lookup(prefixes: Sequence[str], package: str, executable: str) -> Path:
    """Find an executable as ``ros2 run`` does: ament index marker, then prefix/lib/package."""
    for prefix in prefixes:
        marker = Path(prefix) / 'share' / 'ament_index' / 'resource_index' / 'packages'
        if (marker / package).is_file():
            candidate = Path(prefix) / 'lib' / package / executable
            if candidate.is_file() and os.access(candidate, os.X_OK):
                return candidate
    raise LookupError('{} {} not found under {}'.format(package, executable, list(prefixes)))


def spin_until(executor: Executor, predicate: Callable[[], bool],
               timeout_sec: float = DEADLINE_SEC, slice_sec: float = 0.05) -> bool:
    """
    Spin ``executor`` until ``predicate()`` is true or ``timeout_sec`` has passed.

    :returns: whether the predicate held (checked once more at the deadline).
    """
    deadline = time.monotonic() + timeout_sec
    while not predicate():
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return bool(predicate())
        executor.spin_once(timeout_sec=min(slice_sec, remaining))
    return True


def wait_for_future(executor: Executor, future: Future,
                    timeout_sec: float = DEADLINE_SEC) -> Any:
    """Spin until ``future`` is done and return its result; TimeoutError if it is not."""
    executor.spin_until_future_complete(future, timeout_sec=timeout_sec)
    if not future.done():
        raise TimeoutError('no response within {} s'.format(timeout_sec))
    return future.result()


class ParamClient:
    """
    Synchronous access to a node's real parameter services, spinning ``executor``.

    :param probe: the node that owns the service clients.
    :param executor: spins the probe (and the node under test, if in-process).
    :param remote_node: the target node's fully qualified name, e.g. ``'/demo'``.
    """

    def __init__(self, probe: Node, executor: Executor, remote_node: str):
        self.executor = executor
        self.client = AsyncParameterClient(probe, remote_node)
        if not spin_until(executor, self.client.services_are_ready):
            raise TimeoutError('parameter services of {} not available'.format(remote_node))

    def _request(self, send: Callable[[], Future]) -> Any:
        """
        Send a request and wait for its response, re-sending up to REQUEST_TRIES times.

        A service response can be lost when the server answers before its response writer has
        matched the new client's reader (a DDS discovery race across processes, seen once in a
        fresh-clone run as a 20 s time-out right after services_are_ready).  Every request
        made here is idempotent (a get, or a set of the same value), so re-sending is safe.
        """
        for attempt in range(REQUEST_TRIES):
            try:
                return wait_for_future(self.executor, send(), DEADLINE_SEC / REQUEST_TRIES)
            except TimeoutError:
                if attempt == REQUEST_TRIES - 1:
                    raise
        raise AssertionError('unreachable')

    def names(self) -> List[str]:
        """Return the names of every declared parameter (list_parameters)."""
        return list(self._request(self.client.list_parameters).result.names)

    def get(self, names: Sequence[str]) -> Dict[str, Any]:
        """Return name -> value (get_parameters); arrays come back as Python lists."""
        response = self._request(lambda: self.client.get_parameters(list(names)))
        return {name: _plain(parameter_value_to_python(value))
                for name, value in zip(names, response.values)}

    def describe(self, names: Sequence[str]) -> Dict[str, ParameterDescriptor]:
        """Return name -> ParameterDescriptor (describe_parameters)."""
        response = self._request(lambda: self.client.describe_parameters(list(names)))
        return {d.name: d for d in response.descriptors}

    def set_parameters(self, **values: Any) -> Dict[str, SetParametersResult]:
        """Set parameters one by one (set_parameters); return name -> result."""
        parameters = [Parameter(name, value=value) for name, value in values.items()]
        response = self._request(lambda: self.client.set_parameters(parameters))
        return dict(zip(values, response.results))

    def set_one(self, name: str, value: Any) -> SetParametersResult:
        """Set one parameter (``ros2 param set``); return its result."""
        return self.set_parameters(**{name: value})[name]

    def set_atomically(self, **values: Any) -> SetParametersResult:
        """Set parameters all or none (set_parameters_atomically); return the result."""
        parameters = [Parameter(name, value=value) for name, value in values.items()]
        response = self._request(lambda: self.client.set_parameters_atomically(parameters))
        return response.result


def _plain(value: Any) -> Any:
    """Return arrays (array.array, tuples) as lists."""
    if isinstance(value, (list, tuple)) or type(value).__name__ == 'array':
        return list(value)
    return value


def topic_types(node: Node) -> Dict[str, List[str]]:
    """Return topic -> types as ``ros2 topic list -t`` sees them (hidden topics included)."""
    return {name: list(types) for name, types in node.get_topic_names_and_types()}


def has_topics(node: Node, expected: Mapping[str, str]) -> bool:
    """Return whether every topic in ``expected`` (name -> type) is in the graph with it."""
    graph = topic_types(node)
    return all(kind in graph.get(name, ()) for name, kind in expected.items())


# --------------------------------------------------------------------------------------------
# Processes
# --------------------------------------------------------------------------------------------

def child_env(**overrides: str) -> Dict[str, str]:
    """
    Return the environment for a child process, with ``overrides``.

    It is this process's environment (conftest's DDS settings) with the package root and the
    test directory on PYTHONPATH, and unbuffered output.
    """
    from t3mpc_ros.graph.processes import child_env as package_child_env
    return package_child_env([str(TEST_DIR)], **dict({'PYTHONUNBUFFERED': '1'}, **overrides))


class LineReader:
    """
    Collect the lines of a child's text stream on a thread, so waiting on them is bounded.

    :param stream: e.g. ``proc.stdout`` of a ``subprocess.Popen(..., text=True)``.
    """

    def __init__(self, stream):
        self.lines: List[str] = []
        self._queue: 'queue.Queue[Optional[str]]' = queue.Queue()
        self._thread = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self._thread.start()

    def _pump(self, stream) -> None:
        for line in stream:
            self._queue.put(line.rstrip('\n'))
        self._queue.put(None)

    def wait_for(self, pattern: str, timeout_sec: float = DEADLINE_SEC) -> Optional[str]:
        """Return the first line (also among earlier ones) matching regex ``pattern``, or None."""
        regex = re.compile(pattern)
        for line in self.lines:
            if regex.search(line):
                return line
        deadline = time.monotonic() + timeout_sec
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            try:
                line = self._queue.get(timeout=remaining)
            except queue.Empty:
                return None
            if line is None:        # end of stream: put the marker back for later calls
                self._queue.put(None)
                return None
            self.lines.append(line)
            if regex.search(line):
                return line


class InetSocket(NamedTuple):
    """One UDP or TCP socket held by a process."""

    proto: str          # 'udp', 'udp6', 'tcp' or 'tcp6'
    address: str        # local address, e.g. '127.0.0.1'
    port: int           # local port
    state: str          # TCP state code in hex ('0A' = LISTEN); '07' for unconnected UDP


def _proc_address(hex_address: str) -> str:
    """Return the text form of a /proc/net address (host byte order per 32-bit word)."""
    raw = bytes.fromhex(hex_address)
    words = b''.join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    family = socket.AF_INET if len(words) == 4 else socket.AF_INET6
    return socket.inet_ntop(family, words)


def inet_sockets(pid: int) -> List[InetSocket]:
    """
    Return every UDP/TCP socket (IPv4 and IPv6) that process ``pid`` holds open.

    Reads the socket inodes of /proc/<pid>/fd and looks them up in the process's network
    namespace tables /proc/<pid>/net/{udp,udp6,tcp,tcp6}.
    """
    inodes = set()
    fd_dir = Path('/proc/{}/fd'.format(pid))
    for fd in fd_dir.iterdir():
        with contextlib.suppress(FileNotFoundError):   # fds come and go while we look
            target = os.readlink(fd)
            if target.startswith('socket:['):
                inodes.add(target[len('socket:['):-1])
    found = []
    for proto in ('udp', 'udp6', 'tcp', 'tcp6'):
        table = Path('/proc/{}/net/{}'.format(pid, proto))
        for line in table.read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if inode in inodes:
                address, port = local.split(':')
                found.append(InetSocket(proto, _proc_address(address), int(port, 16), state))
    return found
