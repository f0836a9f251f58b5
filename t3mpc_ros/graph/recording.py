"""Launching the recorder from bringup: its command line, its readiness, the bags it wrote."""

from pathlib import Path
import re
import sys
from typing import Callable, List, Optional, Sequence

from rclpy.node import Node

from t3mpc_ros.bags.topics import expected_topics, state_namespace


def _yaml_string(text: str) -> str:
    """Return text as a single-quoted YAML scalar (``-p name:=value`` parses YAML)."""
    return "'{}'".format(str(text).replace("'", "''"))


def recorder_command(out_dir, namespaces: Sequence[str], params_file=None, *,
                     use_sim_time: bool = False, scenario_file=None,
                     storage: Optional[str] = None, node_name: str = 'recorder',
                     state_last: bool = False, python: str = sys.executable) -> List[str]:
    """
    Return the argv that starts the recorder as a child process.

    ``python -m t3mpc_ros.nodes.recorder --ros-args -r __node:=NAME [--params-file FILE]
    -p output_dir:=DIR -p namespaces:=[...] [-p use_sim_time:=true] ...``; ``-p`` values
    win over the parameter file.  Start it before the graph and wait for
    :func:`recorder_ready` before starting the nodes (see the module docstring).

    :param out_dir: directory under which the bag directory is created.
    :param namespaces: robot namespaces (``''`` or ``'/'`` for the root namespace).
    :param params_file: optional parameter file (keyed ``/**/recorder`` or the node name).
    :param use_sim_time: stamp with sim time (lockstep runs).
    :param scenario_file: scenario YAML to store in the bag for ``report``.
    :param storage: ``'mcap'`` (default) or ``'sqlite3'``.
    :param node_name: node name (two recorders need two names).
    :param state_last: set the ``state_last`` parameter (see the module docstring).
    :param python: interpreter to run.
    """
    spaces = [ns if ns not in ('', '/') else '/' for ns in namespaces] or ['/']
    cmd = [python, '-m', 't3mpc_ros.nodes.recorder', '--ros-args', '-r',
           '__node:=' + node_name]
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    cmd += ['-p', 'output_dir:=' + _yaml_string(out_dir),
            '-p', 'namespaces:=[{}]'.format(', '.join(_yaml_string(ns) for ns in spaces))]
    if use_sim_time:
        cmd += ['-p', 'use_sim_time:=true']
    if state_last:
        cmd += ['-p', 'state_last:=true']
    if scenario_file is not None:
        cmd += ['-p', 'scenario_file:=' + _yaml_string(scenario_file)]
    if storage is not None:
        cmd += ['-p', 'storage:=' + _yaml_string(storage)]
    return cmd


def recorder_ready(node: Node, namespaces: Sequence[str], node_name: str = 'recorder',
                   selected: Optional[Callable[[str], bool]] = None,
                   state_last: bool = False) -> bool:
    """
    Return whether the recorder's start-up subscriptions are visible in the graph.

    Call it from any node (e.g. bringup's monitor) in a spin loop after starting the
    recorder and before starting the graph's nodes.  It checks every (topic, type) of
    :func:`expected_topics` for a subscription of the node named ``node_name``.

    :param node: a node of the caller's context (its graph cache is used).
    :param namespaces: the namespaces given to :func:`recorder_command`.
    :param node_name: the recorder's node name.
    :param selected: the recorder's :class:`TopicFilter` if it was started with other
        ``topics`` / ``regex`` than the defaults.
    :param state_last: the recorder runs with ``state_last``: its ``state`` subscriptions
        come later, so they are not waited for.
    """
    for topic, _ in expected_topics(namespaces, selected):
        if state_last and state_namespace(topic) is not None:
            continue
        if not any(info.node_name == node_name
                   for info in node.get_subscriptions_info_by_topic(topic)):
            return False
    return True


def recordings(out_dir) -> List[Path]:
    """Return the recording directories under out_dir, oldest first (by their time stamp)."""
    out = Path(out_dir)
    if not out.is_dir():
        return []
    pattern = re.compile(r'.+_\d{8}_\d{6}_\d{6}(_\d+)?$')
    return sorted((p for p in out.iterdir() if p.is_dir() and pattern.match(p.name)),
                  key=lambda p: re.sub(r'^.*?_(\d{8}_\d{6}_\d{6})', r'\1', p.name))


class Recording:
    """
    A run's requested recording: its recorder child and the bag it writes, and their fate.

    A recording that failed fails the run: a recorder that exits while the run goes on, or
    one whose bag is not closed when it stopped (killed, crashed), leaves a bag that
    ``report`` refuses until ``recorder --recover`` rewrites it.

    :param supervisor: the Supervisor that started (or will start) the recorder.
    :param out_dir: the directory the recorder writes its bag under (``--record``).
    :param label: the recorder's label in ``supervisor``.
    """

    def __init__(self, supervisor, out_dir, label: str = 'recorder'):
        self.supervisor = supervisor
        self.out_dir = Path(out_dir)
        self.label = label
        self._before = set(recordings(self.out_dir))     # earlier runs' bags

    def bag(self) -> Optional[Path]:
        """Return the bag this run's recorder created, or None (not yet)."""
        new = [p for p in recordings(self.out_dir) if p not in self._before]
        return new[-1] if new else None

    def _unclosed(self) -> str:
        from t3mpc_ros.bags.reader import bag_parts, ReportError
        bag = self.bag()
        if bag is None:
            return 'it created no bag under {}'.format(self.out_dir)
        try:
            bag_parts(bag)
        except ReportError as err:
            return str(err)
        return ''

    def failed(self) -> Optional[str]:
        """Return why the recording failed if its recorder exited during the run, else None."""
        if self.supervisor.stopping:
            return None
        for label, proc in self.supervisor.children:
            code = proc.poll()
            if label == self.label and code is not None:
                return 'the recording failed: the recorder (pid {}) exited with code {} ' \
                    'during the run; {}'.format(proc.pid, code, self._unclosed() or
                                                'its bag {} is closed'.format(self.bag()))
        return None

    def closed_failure(self) -> Optional[str]:
        """After the recorder was stopped: why the recording failed (exit code, bag), or None."""
        codes = [proc.poll() for label, proc in self.supervisor.children if label == self.label]
        unclosed = self._unclosed()
        if unclosed:
            return 'the recording failed: {}'.format(unclosed)
        if codes and codes[-1] != 0:
            return 'the recording failed: the recorder exited with code {} (bag {})'.format(
                codes[-1], self.bag())
        return None
