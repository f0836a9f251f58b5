"""
``bringup``: start the t3mpc_ros graph without ROS launch, and report the run.

Usage::

    bringup [--scenario NAME|FILE] [--duration S] [--namespace NS] [--robots N]
            [--model paper|robot] [--plant chained|paper|unicycle|radio]
            [--realtime] [--single-process | --per-kind | --per-robot] [--out DIR]
            [--timeout S]

For each robot it starts ``reference``, ``estimator``, ``controller`` and ``plant`` as
separate processes (``python -m t3mpc_ros.nodes.NAME --ros-args -r __ns:=NS --params-file
FILE``), each with a parameter file generated from the scenario (kept under
``DIR/params``), plus a monitor node in this process that records the chained state,
reference, command, estimate and true F + d of every sample, and the controller's
``/diagnostics`` status.  When the run ends it prints the same RMSE table as ``simulate``
and writes ``DIR/result.json``.  Its ``fallbacks`` (the fallbk column) and
``deadline_misses`` are the controller's own counters: from the last status it publishes as
it shuts down (``controller_diagnostics.final`` true; it counts every step the controller
computed, the command for the final state included), which bringup waits for after stopping
the nodes; if that status never came (a controller that died), from the newest 1 Hz status
(``final`` false; ``controller_diagnostics.steps`` says how many steps it covers); null when
none was received.

Lockstep (the default): the plant owns ``/clock`` and advances one sample per command, the
other nodes use sim time; the run is deterministic and faster than real time, and its
numbers equal the offline ``simulate`` run of the same scenario.  Lockstep drives one
robot; ``--robots N`` (N > 1, namespaces ``/robot1`` ... or ``NS1`` ...) needs
``--realtime``.

SIGINT / SIGTERM are forwarded to every child, which shuts down cleanly, and bringup writes
what was run and exits 128 + the signal number (130, 143); children also get SIGTERM if
bringup itself dies (PR_SET_PDEATHSIG), so nothing is left behind.  If a child
exits on its own, bringup stops the others, names the node and exits 1.  Exit 2: bad
arguments or scenario.  Exits 3 and 4 are simulate's (docs/errors.md): a robot whose state
diverges (:class:`DivergenceWatch`, checked as each state arrives) or leaves the plant's
valid range stops there (the run ends when every robot has stopped or completed), exit 3;
a run whose controller fell back in more than ``max_fallback_share`` of the steps it
computed, exit 4; result.json says why (``completed``, ``stop_reason``, ``divergence``,
``fallback_share``, ``exit_code``, ...) and stderr has one line per such robot.

``--single-process`` runs every node in this process on one EventsExecutor instead
(fastest; no process isolation).  ``--per-kind`` (a fleet) starts four processes, one
per node kind, each hosting that node of every robot on one executor, and ``--per-robot``
one process per robot hosting its four nodes (``t3mpc_ros.nodes.fleet``; the robot's
messages stay in one DDS participant: the cheapest composition per robot).

Real time (``--realtime``): each reference holds its first sample until its controller is
ready (``start_on``), and the run is the patrol from that start: ``duration`` seconds of
states, each paired with the command, estimate and truth carrying its stamp and the
reference at its time (:class:`RealtimeMonitor`; the rates are those of the input the
plant reports having applied).  The simulated plant gets the scenario's a_max and
alpha_max as its drive's limits (``drive.*``).  ``result.json`` adds per robot
``missed_commands`` (states whose command never reached the monitor), ``drive_limited``
(samples whose input the drive limited, from the plant's status) and ``cpu``: the
share of one core each node process used over the patrol (from /proc; per-kind and
single-process runs share their processes' use equally among the robots; a per-robot run
gives each robot its process's share).

Radio path (``--plant radio``, robot-mode scenarios such as ``robot_perturbed``): instead of
the plant, each robot gets a ``robot_emulator`` process playing the robot on a pseudo-
terminal (``DIR/radio/<ns>.tty``, the unicycle with the scenario's x0, F and d) and a
``serial_bridge`` node on that port, so the loop is controller -> cmd_vel -> serial_bridge
-> 9600-baud frames -> robot_emulator -> telemetry -> serial_bridge -> state.  The link runs
in real time (9600 baud is real time), so ``--plant radio`` implies ``--realtime``.  A fresh
master key is generated per run (``DIR/radio/link.key``, mode 600, never printed); robot i
(1-based) gets only its own derived key (``DIR/radio/<ns>.key``) and robot id, its bridge
derives the same key from the master (``key_is_master``), and each has its own counter
file.  There is no ``truth`` topic (the robot cannot measure F + d), so est.rmse is NaN;
the emulators' link statistics are written to ``DIR/radio/<ns>_robot_stats.json`` and
summarised in ``result.json`` (key ``radio``).
The emulators are stopped after the nodes, so the bridges' STOP frames reach them.
"""

import argparse
import bisect
import ctypes
import dataclasses
import itertools
import json
import math
import os
from pathlib import Path
import re
import secrets
import signal
import subprocess
import sys
import time
from typing import Dict, List, Optional, Tuple

import numpy as np

from t3mpc_ros.cli.errors import InputError, one_line
from t3mpc_ros.cli.files import check_output_dir, load_scenario_mapping
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.cli.verdict import failure_line, overall_exit, run_outcome
from t3mpc_ros.core.mpc import command_to_chained
from t3mpc_ros.core.scenario import (divergence, metrics, Scenario, scenario_from_mapping, Trace,
                                     trace_from_samples)
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.link import load_key, robot_key
from t3mpc_ros.nodes.scenario_params import node_parameters
from t3mpc_ros.offline.simulate import apply_cli_overrides, duration_error, format_table
from t3mpc_ros.output import json_safe
import yaml

NODES = ('reference', 'estimator', 'controller', 'plant')
# --plant radio: the plant's place is taken by serial_bridge (and a robot_emulator process).
# Start order and the topics the monitor must see before the next stage starts.
RADIO_STAGES = ((('serial_bridge',), ('state',)),
                (('estimator', 'controller'), ('estimate', 'control')),
                (('reference',), ()))
# Wall-clock bound for an emulator to create its pty link [s] (an upper bound only).
RADIO_START_SEC = 30.0
WAITED_SUBSCRIBERS = ('estimator', 'controller', 'bringup_monitor')
# Topics whose publishers the monitor must have discovered before the plant starts.
MONITORED = ('reference', 'estimate', 'control')
#: --delay-samples auto: preview rows beyond the horizon (the delay a controller may then
#: compensate without holding the preview's last row; real time adds preview_lead).
AUTO_PREVIEW_ROWS = 3
STOP_GRACE = 5.0          # [s] after SIGINT before SIGTERM, and again before SIGKILL
# Wall-clock bound for the final controller statuses to arrive once the nodes stopped [s]
# (an upper bound only: the wait ends as soon as they are all in).
FINAL_STATUS_SEC = 5.0
DIAGNOSTICS_DEPTH = 1000  # the monitor's /diagnostics queue (see ControllerStatus)
_PR_SET_PDEATHSIG = 1
FLEET_PREFIX = 'fleet/'   # --per-kind: the label of the process hosting one node kind
ROBOT_PREFIX = 'robot:'   # --per-robot: the label of the process hosting one robot's nodes
CHECK_PERIOD = 0.05       # [s] between checks of the children and of the run's progress
MONITOR_LABEL = '@bringup'  # CpuMeter: this process (the monitor), apart from the robots


def _die_with_parent():
    """In the child: get SIGTERM when bringup dies, whatever the way (no orphans)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def namespaces(namespace: str, robots: int) -> List[str]:
    """Namespaces of the robots: '' or NS for one, NS1..NSn (default /robot1..) for more."""
    base = namespace.rstrip('/')
    if base and not base.startswith('/'):
        base = '/' + base
    if robots == 1:
        return [base]
    return ['{}{}'.format(base or '/robot', i + 1) for i in range(robots)]


def drive_limits(scenario: Scenario) -> Optional[Tuple[float, float]]:
    """
    Return the robot drive's (a_max, alpha_max) for a real-time run, or None.

    The robot's drive limits its accelerations, as a real drive does: a command that came
    late must not make the next one a jump of two steps.  Robot mode only (the paper's
    plant has no drive); lockstep needs none (every command is applied over its own sample).
    """
    if scenario.robot_mpc is None or scenario.plant.model == 'paper':
        return None
    return scenario.robot_mpc.a_max, scenario.robot_mpc.alpha_max


def write_params(scenario: Scenario, ns: str, lockstep: bool, directory: Path,
                 recording: bool = False, delay_auto: bool = False) -> Dict[str, Path]:
    """
    Write one parameter file per node for robot namespace ns; return node -> path.

    ``delay_auto``: the controller and the estimator take their delay_samples from the
    link's measurement (-1), and the reference previews AUTO_PREVIEW_ROWS more rows.
    """
    directory.mkdir(parents=True, exist_ok=True)
    params = node_parameters(scenario)
    if delay_auto:
        params['controller']['delay_samples'] = params['estimator']['delay_samples'] = -1
        params['reference']['preview_length'] += AUTO_PREVIEW_ROWS
    params['plant']['lockstep'] = lockstep
    # Hold sample 0 (lockstep) or the plant's clock (real time) until the estimator, the
    # controller and bringup's monitor subscribe to state, so that nobody misses the first
    # samples (in real time the monitor then sees the robot from its first state on).
    params['plant']['wait_subscribers'] = len(WAITED_SUBSCRIBERS) + int(recording)
    # Real time: ... and until a command has come in (those sent before the plant's reader
    # matched the controller's writer hold back the later ones: the plant's wait_command).
    params['plant']['wait_command'] = not lockstep
    if not lockstep:
        params['plant']['duration'] = 0.0       # real time: bringup stops the run
        limits = drive_limits(scenario)
        if limits is not None:
            params['plant']['drive.a_max'], params['plant']['drive.alpha_max'] = limits
    params['reference']['patrol_id'] = ns or '/'
    files = {}
    tag = ns.strip('/').replace('/', '_') or 'root'
    for node in NODES:
        values = dict(params[node])
        if node != 'plant':
            values['use_sim_time'] = lockstep
        path = directory / '{}_{}.yaml'.format(tag, node)
        # '/**/NAME' matches the node in any namespace, so a file can be reused elsewhere.
        with open(path, 'w', encoding='utf-8') as handle:
            yaml.safe_dump({'/**/' + node: {'ros__parameters': values}}, handle,
                           default_flow_style=None, sort_keys=True)
        files[node] = path
    return files


def _plain(value):
    """Return value with tuples turned into lists (recursively), for yaml.safe_dump."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def write_radio_files(scenario: Scenario, ns: str, directory: Path,
                      key_file: Path) -> Dict[str, Path]:
    """
    Write what the radio path of robot ns needs; return name -> path.

    ``serial_bridge``: the bridge's parameter file (port = the emulator's pty link, key
    file); ``robot``: a scenario file holding the plant section, for ``robot_emulator
    --scenario``; ``link``: the pty link path; ``key``: the key file; ``stats``: the
    emulator's statistics file.
    """
    directory.mkdir(parents=True, exist_ok=True)
    tag = ns.strip('/').replace('/', '_') or 'root'
    link = directory / '{}.tty'.format(tag)
    bridge = directory / '{}_serial_bridge.yaml'.format(tag)
    values = {'port': str(link.resolve()), 'key_file': str(key_file.resolve()),
              'command_input': 'cmd_vel', 'use_sim_time': False,
              # A fresh key per run (write_link_key), so its counter starts at 0.
              'counter_file': str((directory / '{}.counter'.format(tag)).resolve()),
              'counter_file_init': True,
              # The emulator reports the pose after its tick's step (core.delay).
              'delay_pose_lead': 1}
    with open(bridge, 'w', encoding='utf-8') as handle:
        yaml.safe_dump({'/**/serial_bridge': {'ros__parameters': values}}, handle,
                       default_flow_style=None, sort_keys=True)
    robot = directory / '{}_robot.yaml'.format(tag)
    with open(robot, 'w', encoding='utf-8') as handle:
        yaml.safe_dump({'plant': _plain(dataclasses.asdict(scenario.plant))}, handle,
                       default_flow_style=None, sort_keys=True)
    return {'serial_bridge': bridge, 'robot': robot, 'link': link, 'key': key_file,
            'stats': directory / '{}_robot_stats.json'.format(tag)}


def write_robot_key(files: Dict[str, Path], master_file: Path, robot_id: int) -> dict:
    """
    Give robot ``robot_id`` its own key (link issue 20); return the new ``files`` entries.

    Writes ``<tag>.key`` = robot_key(master, robot_id) (hex, mode 600) for the emulator, and
    adds ``robot_id`` and ``key_is_master: true`` to the bridge's parameter file (the bridge
    derives the same key from the master).  The counter file is already the robot's own.
    """
    master = load_key(str(master_file), None)
    path = files['serial_bridge'].with_name(files['link'].stem + '.key')
    if path.exists():
        path.unlink()
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, 'w', encoding='ascii') as handle:
        handle.write(robot_key(master, robot_id).hex() + '\n')
    with open(files['serial_bridge'], encoding='utf-8') as handle:
        params = yaml.safe_load(handle)
    params['/**/serial_bridge']['ros__parameters'].update(
        {'robot_id': robot_id, 'key_is_master': True})
    with open(files['serial_bridge'], 'w', encoding='utf-8') as handle:
        yaml.safe_dump(params, handle, default_flow_style=None, sort_keys=True)
    return {'robot_key': path, 'robot_id': robot_id}


def write_link_key(directory: Path) -> Path:
    """Write a fresh random 32-byte link key (hex, mode 600) and return its path."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / 'link.key'
    if path.exists():
        path.unlink()
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, 'w', encoding='ascii') as handle:
        handle.write(secrets.token_hex(32) + '\n')
    return path


def add_patrol_key(files: Dict[str, Dict[str, Path]], key_file: Path) -> None:
    """Set ``key_file`` in every robot's reference parameter file (the keyed horizon)."""
    for node_files in files.values():
        path = node_files['reference']
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
        for section in data.values():
            section['ros__parameters']['key_file'] = str(key_file.resolve())
        with open(path, 'w', encoding='utf-8') as handle:
            yaml.safe_dump(data, handle, default_flow_style=None, sort_keys=True)


def _matched(node, prefix: str, subscriptions, names) -> bool:
    """
    Return whether each named topic has a publisher matched to its subscription.

    Matched is DDS endpoint matching, which delivery needs.  The graph's publisher count
    comes from separate discovery traffic: a writer can be in the graph before it has
    matched this reader, and what it publishes meanwhile is lost to the reader (a volatile
    topic).  A topic without a subscription here falls back to the graph count.
    """
    for name in names:
        subscription = subscriptions.get(name)
        if subscription is None:
            if node.count_publishers(prefix + name) == 0:
                return False
        elif subscription.get_publisher_count() == 0:
            return False
    return True


class Monitor:
    """
    A node's subscriptions that record every sample of one robot in lockstep.

    Samples are keyed by k = round(stamp / T), so they pair exactly, and the command of
    sample k is the ``control`` message stamped t_k.  (Real time: :class:`RealtimeMonitor`.)
    """

    def __init__(self, node, ns: str, scenario: Scenario, subscribe_state: bool = True):
        from geometry_msgs.msg import Vector3Stamped
        from std_msgs.msg import Float64MultiArray
        from t3mpc_ros.nodes.common import QOS_DATA
        self.scenario = scenario
        self.T = scenario.plant.T
        names = ('state', 'reference', 'control', 'estimate', 'truth')
        self.data = {name: {} for name in names}
        self._complete = 0
        prefix = (ns + '/') if ns else ''
        self._node, self._prefix = node, prefix
        self.subscriptions = {}
        for topic, kind in (('reference', Vector3Stamped), ('control', Vector3Stamped)):
            self.subscriptions[topic] = node.create_subscription(
                kind, prefix + topic, lambda msg, name=topic: self._vector(name, msg), QOS_DATA)
        self.subscriptions['estimate'] = node.create_subscription(
            Float64MultiArray, prefix + 'estimate', self._estimate, QOS_DATA)
        self.subscriptions['truth'] = node.create_subscription(
            Float64MultiArray, prefix + 'truth', self._truth, QOS_DATA)
        if subscribe_state:
            self.subscribe_state()

    def subscribe_state(self) -> None:
        """Subscribe ``state`` (once): a plant that waits for its readers then starts."""
        if 'state' not in self.subscriptions:
            from geometry_msgs.msg import Vector3Stamped
            from t3mpc_ros.nodes.common import QOS_DATA
            self.subscriptions['state'] = self._node.create_subscription(
                Vector3Stamped, self._prefix + 'state',
                lambda msg: self._vector('state', msg), QOS_DATA)

    def matched(self, names) -> bool:
        """Return whether each of these topics has a publisher matched to this monitor."""
        return _matched(self._node, self._prefix, self.subscriptions, names)

    def _put(self, name, k, value):
        self.data[name][k] = value

    def _vector(self, name, msg):
        stamp = msg.header.stamp
        k = int(round((stamp.sec + stamp.nanosec * 1e-9) / self.T))
        self._put(name, k, np.array([msg.vector.x, msg.vector.y, msg.vector.z]))

    def _estimate(self, msg):
        from t3mpc_ros.nodes.layouts import parse_estimate
        k, _, fhat, _ = parse_estimate(msg)
        self._put('estimate', k, fhat)

    def _truth(self, msg):
        from t3mpc_ros.nodes.layouts import parse_truth
        k, _, value, _ = parse_truth(msg)
        self._put('truth', k, value)

    def states_seen(self) -> bool:
        """Return whether a state has come in."""
        return bool(self.data['state'])

    def complete(self) -> int:
        """Return the number of leading samples for which everything was recorded."""
        # Incremental: called after every spin slice, so it must not rescan from k = 0
        # (a rescan made the monitor fall behind and lose samples on long runs).
        k = self._complete
        while all(k in table for table in self.data.values()):
            k += 1
        self._complete = k
        return k

    def trace(self, limit: Optional[int] = None) -> Trace:
        """Build the Trace of the recorded samples (at most ``limit``), as ClosedLoop does."""
        count = self.complete() if limit is None else min(self.complete(), limit)
        return trace_from_samples(self.scenario, self.data, count)


class RealtimeMonitor:
    """
    Record one robot's real-time run, paired by the stamp of each state.

    The run is the patrol: it starts at the reference's t_0 (known from the first preview
    with k >= 1: t_0 = t_k - k T; before it the reference holds its first sample) and its
    samples are the states stamped t >= t_0, in order.  Sample j pairs state j with the
    input the robot got after it, the estimate and the truth carrying its stamp, and the
    reference at its time, interpolated between the reference samples around it (the
    plant's clock and the reference's grid are independent).  The input is the one the
    plant reports having integrated, in the truth of the next state it published: a
    command that came late (the one before held), a watchdog stop (stamped with the
    controller's time, not a state's: the command table never pairs it) and the plant's
    own timeout zero are all what they were, so the rates are those the robot went
    through.  Without that truth (the radio path, or the last sample before the next
    state is in) it is the command stamped like state j, or the one before when there is
    none.  States left without their command (late or lost) are counted in ``missed``.
    The state before the first of the patrol is sample -1: the robot is already moving
    when the patrol starts (it drove to the held first reference sample), so the rates
    of the first sample are measured from the input it had then, not from rest.

    :param node: the monitor node.
    :param ns: the robot namespace.
    :param scenario: the scenario run.
    :param truth: subscribe ``truth`` (False on the radio path: NaN is used).
    :param subscribe_state: subscribe ``state`` now; False: at :meth:`subscribe_state`
        (``--per-robot``: the plants, which wait for this reader, start together once every
        robot's process is up, not while the others still start).
    """

    def __init__(self, node, ns: str, scenario: Scenario, truth: bool = True,
                 subscribe_state: bool = True):
        from geometry_msgs.msg import Vector3Stamped
        from std_msgs.msg import Float64MultiArray
        from t3mpc_ros.nodes.common import QOS_DATA
        self.scenario = scenario
        self.T = scenario.plant.T
        self.truth = truth
        self.t0 = None
        self.states = {}          # stamp [ns] -> z
        self._order = []          # state stamps in arrival order (= stamp order: one writer)
        self._first = None        # index in _order of the first state of the patrol
        self.controls = {}        # stamp [ns] -> u (the stamp of the state it answers)
        self.estimates = {}       # round(t / PAIR) -> fhat
        self.truths = {}          # round(t / PAIR) -> F + d
        self.applied = {}         # round(t / PAIR) -> the input integrated up to t (3,)
        self.references = []      # (t [s], r) in arrival order
        prefix = (ns + '/') if ns else ''
        self._node, self._prefix = node, prefix
        create = node.create_subscription
        self.subscriptions = {}
        if subscribe_state:
            self.subscribe_state()
        for name, kind, callback in (
                ('control', Vector3Stamped, self._control),
                ('reference', Vector3Stamped, self._reference),
                ('reference_preview', Float64MultiArray, self._preview),
                ('estimate', Float64MultiArray, self._estimate),
                ('truth', Float64MultiArray, self._truth)):
            if name != 'truth' or truth:
                self.subscriptions[name] = create(kind, prefix + name, callback, QOS_DATA)
        self.missed = 0

    def subscribe_state(self) -> None:
        """Subscribe ``state`` (once): a plant that waits for its readers then starts."""
        if 'state' not in self.subscriptions:
            from geometry_msgs.msg import Vector3Stamped
            from t3mpc_ros.nodes.common import QOS_DATA
            self.subscriptions['state'] = self._node.create_subscription(
                Vector3Stamped, self._prefix + 'state', self._state, QOS_DATA)

    def matched(self, names) -> bool:
        """Return whether each of these topics has a publisher matched to this monitor."""
        return _matched(self._node, self._prefix, self.subscriptions, names)

    def drop_preview(self) -> None:
        """
        Unsubscribe ``reference_preview`` once t_0 is known (called between spin slices).

        The monitor reads only t_0 from it, and the previews are the largest messages of
        the graph (n rows of 5): a fleet's monitor would otherwise take every one of them.
        """
        if self.t0 is not None and 'reference_preview' in self.subscriptions:
            self._node.destroy_subscription(self.subscriptions.pop('reference_preview'))

    # Estimates and truths carry t as float64 seconds (resolution ~0.4 us today): they are
    # keyed to 10 us, and looked up at the state's key and its neighbours.
    _PAIR = 1e-5

    @staticmethod
    def _ns(stamp) -> int:
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    @staticmethod
    def _xyz(msg) -> np.ndarray:
        return np.array([msg.vector.x, msg.vector.y, msg.vector.z])

    def _state(self, msg):
        stamp = self._ns(msg.header.stamp)
        if stamp not in self.states:
            self._order.append(stamp)
        self.states[stamp] = self._xyz(msg)

    def _control(self, msg):
        self.controls[self._ns(msg.header.stamp)] = self._xyz(msg)

    def _reference(self, msg):
        self.references.append((self._ns(msg.header.stamp) * 1e-9, self._xyz(msg)))

    def _preview(self, msg):
        k, t = msg.data[0], msg.data[1]
        if self.t0 is None and k >= 1:
            self.t0 = t - k * self.T

    # The monitor takes every message of every robot (a fleet of 10: 3000 a second), so it
    # reads t_k and the first value where the layouts put them (docs/graph.md: k, t_k,
    # then the values) instead of checking each layout in full as the nodes do.
    def _estimate(self, msg):
        data = msg.data
        if len(data) >= 3:
            self.estimates[int(round(data[1] / self._PAIR))] = data[2]

    def _truth(self, msg):
        data = msg.data
        if len(data) >= 3:
            key = int(round(data[1] / self._PAIR))
            self.truths[key] = data[2]
            if len(data) >= 6:
                self.applied[key] = np.array(data[3:6])

    def _lookup(self, table, stamp_ns):
        key = int(round(stamp_ns * 1e-9 / self._PAIR))
        for candidate in (key, key - 1, key + 1):
            if candidate in table:
                return table[candidate]
        return None

    def _run_stamps(self) -> List[int]:
        if self.t0 is None:
            return []
        if self._first is None:
            start = int(round(self.t0 * 1e9)) - 1000    # 1 us: t_0 itself is in
            self._first = bisect.bisect_left(self._order, start)
        return self._order[self._first:]

    def states_seen(self) -> bool:
        """Return whether a state has come in."""
        return bool(self._order)

    def _before_patrol(self) -> Optional[int]:
        """Return the stamp of the newest answered state before the patrol, if any."""
        for stamp in reversed(self._order[:self._first or 0]):
            if stamp in self.controls:
                return stamp
        return None

    def _applied_after(self, index: int) -> Optional[np.ndarray]:
        """
        Return the chained input the robot got after state ``_order[index]``, if reported.

        The plant's truth of the next state it published carries the input it integrated
        over the last sample before it (after a late tick, the last of those it caught up;
        they share one command unless its timeout zeroed the rest, and then the zero is what
        came last).  A unicycle's (v, omega) is mapped to the chained inputs at the state's
        heading, as the controller maps its commands (and as the trace maps them back).
        """
        if index + 1 >= len(self._order):
            return None
        applied = self._lookup(self.applied, self._order[index + 1])
        if applied is None:
            return None
        if self.scenario.plant.model != 'unicycle':
            return np.array(applied, float)
        z = self.states[self._order[index]]
        return np.append(command_to_chained(z[1], applied[:2]), 0.0)

    def complete(self) -> int:
        """Return the number of samples of the patrol whose state has been answered or passed."""
        if self.t0 is None or not self._order:
            return 0
        self._run_stamps()
        count = len(self._order) - self._first
        return max(0, count - (0 if self._order[-1] in self.controls else 1))

    def _reference_at(self, t: float, times: np.ndarray, values: np.ndarray) -> np.ndarray:
        i = int(np.searchsorted(times, t, side='right'))
        if i == 0:
            return values[0]
        if i == len(times):
            return values[-1]
        t_a, t_b = times[i - 1], times[i]
        w = (t - t_a) / (t_b - t_a) if t_b > t_a else 0.0
        return values[i - 1] + w * (values[i] - values[i - 1])

    def trace(self, limit: Optional[int] = None) -> Trace:
        """Build the Trace of the patrol's samples (at most ``limit`` and the scenario's steps)."""
        stamps = self._run_stamps()[:self.complete()]
        if limit is not None:
            stamps = stamps[:limit]
        # Reference samples by time (held samples before t_0 are r_0 too); a re-sent stamp
        # keeps its newest value.
        by_time = dict(self.references)
        times = np.array(sorted(by_time))
        values = np.array([by_time[t] for t in times]) if len(times) else np.zeros((1, 3))
        data = {name: {} for name in ('state', 'reference', 'control', 'estimate', 'truth')}
        u_prev, fhat_prev = np.zeros(3), 0.0
        first = self._first or 0
        # Sample -1 is the state before the patrol with the input the plant reports after
        # it; without that report, the newest answered state before the patrol.
        u_before = self._applied_after(first - 1) if first >= 1 and stamps else None
        before = self._order[first - 1] if u_before is not None else self._before_patrol()
        if u_before is None and before is not None:
            u_before = self.controls[before]
        if before is not None:
            # Sample -1: the robot is moving when the patrol starts (it drove to the held
            # first reference sample), so the first rates are measured from this input.
            u_prev = u_before
            fhat = self._lookup(self.estimates, before)
            fhat_prev = 0.0 if fhat is None else fhat
            data['state'][-1] = self.states[before]
            data['control'][-1] = u_prev
            data['estimate'][-1] = fhat_prev
        self.missed = 0
        # Entry j's input is the one reported with the next state; a plant that caught up
        # after a late tick published only the last of the samples it integrated, so the
        # inputs of entries j - 1 and j are that many samples apart, and the rates are taken
        # over them (gaps).
        gaps, period = [], self.T * 1e9
        for j, stamp in enumerate(stamps):
            u = self.controls.get(stamp)
            if u is None:
                self.missed += 1
            applied = self._applied_after(first + j)
            gap = 1
            if applied is not None:
                u = applied
                gap = max(1, int(round((self._order[first + j + 1] - stamp) / period)))
            elif u is None:
                u = u_prev
            gaps.append(gap)
            fhat = self._lookup(self.estimates, stamp)
            fhat = fhat_prev if fhat is None else fhat
            truth = self._lookup(self.truths, stamp) if self.truth else None
            data['state'][j] = self.states[stamp]
            data['reference'][j] = self._reference_at(stamp * 1e-9, times, values)
            data['control'][j] = u
            data['estimate'][j] = fhat
            if truth is not None:
                data['truth'][j] = truth
            u_prev, fhat_prev = u, fhat
        trace = trace_from_samples(self.scenario, data, len(stamps))
        trace.gaps = gaps[:len(trace.t)]
        return trace


class DivergenceWatch:
    """
    Every robot's states checked as they come, so that a diverging run stops at once.

    The check is simulate's (:func:`_stop`): a non-finite state (the plant then holds it,
    and the run would only end at its timeout), a chained state farther than
    ``divergence_error`` from the reference, or a unicycle beyond ``theta_limit_deg`` (the
    plant stops there too).  :meth:`poll` checks the states the monitors recorded since its
    last call; it has no subscription of its own (the plant starts once it counts its
    expected subscribers on ``state``).  Lockstep: state k (k >= 1) against reference k,
    exactly as simulate checks it.  Real time: each state against the newest reference
    received (the monitor's ``states`` and ``references``); the recorded patrol is checked
    again after the run (:func:`_stopped_at`), with the reference at each state's time.

    :param monitors: ns -> the robot's :class:`Monitor` or :class:`RealtimeMonitor`.
    :param scenario: the scenario run.
    :param lockstep: the mode.
    """

    def __init__(self, monitors: Dict[str, object], scenario: Scenario, lockstep: bool):
        self.scenario = scenario
        self.monitors = monitors
        self.lockstep = lockstep
        #: ns -> (sample k in lockstep, else None; stop reason; why) of its first state
        #: that stops the run.
        self.found: Dict[str, tuple] = {}
        # Lockstep: the next sample to check; real time: the states checked so far.
        self._next = dict.fromkeys(monitors, 1 if lockstep else 0)

    def poll(self) -> None:
        """Check the states the monitors recorded since the last call."""
        for ns, monitor in self.monitors.items():
            if ns not in self.found:
                (self._poll_lockstep if self.lockstep else self._poll_realtime)(ns, monitor)

    def _poll_lockstep(self, ns: str, monitor) -> None:
        states, references = monitor.data['state'], monitor.data['reference']
        k = self._next[ns]
        while ns not in self.found and k in states and k in references:
            reason, why = _stop(self.scenario, k * self.scenario.plant.T, states[k],
                                references[k])
            if reason:
                self.found[ns] = (k, reason, why)
            k += 1
        self._next[ns] = k

    def _poll_realtime(self, ns: str, monitor) -> None:
        states = monitor.states               # stamp [ns] -> z, in arrival order
        new = len(states) - self._next[ns]
        if new <= 0 or not monitor.references:
            return
        self._next[ns] = len(states)
        r = monitor.references[-1][1]
        first = next(iter(states))
        # The newest `new` states, oldest first (reversed() of a dict does not copy it).
        for stamp, z in reversed(list(itertools.islice(reversed(states.items()), new))):
            reason, why = _stop(self.scenario, (stamp - first) * 1e-9, z, r)
            if reason:
                self.found[ns] = (None, reason,
                                  why and why + ' (of the states received, t from the first)')
                return


def _head(trace: Trace, count: int) -> Trace:
    """Return the first ``count`` samples of a trace."""
    return dataclasses.replace(trace, **{
        f.name: getattr(trace, f.name)[:count] for f in dataclasses.fields(Trace)
        if isinstance(getattr(trace, f.name), list)})      # the per-sample lists


def _stop(scenario: Scenario, t: float, z, r) -> Tuple[str, str]:
    """
    Return (stop reason, why) if simulate would stop at state z (time t, reference r).

    ('theta_limit', '') when a unicycle's heading atan(z2) is beyond ``theta_limit_deg``
    (where ``Plant.step`` flags the step and the plant node stops); ('diverged', why) for
    :func:`t3mpc_ros.core.scenario.divergence`; else ('', '').
    """
    plant = scenario.plant
    if plant.model == 'unicycle' and np.isfinite(z[1]) and \
            abs(math.atan(z[1])) > math.radians(plant.theta_limit_deg):
        return 'theta_limit', ''
    why = divergence(scenario, t, z, r)
    return ('diverged', why) if why else ('', '')


def _stopped_at(scenario: Scenario, trace: Trace) -> tuple:
    """
    Return (j, reason, why) of the first sample j >= 1 of a trace that stops the run.

    That is, where simulate would have stopped (:func:`_stop`); (None, '', '') if none.
    simulate's run of the same scenario then has j samples.
    """
    for j in range(1, len(trace.t)):
        reason, why = _stop(scenario, trace.t[j], trace.z[j], trace.r[j])
        if reason:
            return j, reason, why
    return None, '', ''


class ControllerStatus:
    """
    The newest ``<ns>/controller: mpc`` status of every robot, as the monitor receives it.

    :param node: the monitor node (subscribes ``/diagnostics``).
    :param spaces: the robot namespaces.
    """

    def __init__(self, node, spaces: List[str]):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile
        from t3mpc_ros.nodes.common import DIAGNOSTICS_TOPIC, QOS_DIAGNOSTICS
        self.names = {_topic(ns, 'controller') + ': mpc': ns for ns in spaces}
        self.plant_names = {_topic(ns, 'plant') + ': simulation': ns for ns in spaces}
        self.link_names = {_topic(ns, 'serial_bridge') + ': link': ns for ns in spaces}
        #: ns -> the newest status of its serial bridge (the radio path's delay, issue 23).
        self.links: Dict[str, dict] = {}
        self.latest: Dict[str, dict] = {}
        #: ns -> the newest status of its simulated plant (the drive limiter's counts).
        self.plants: Dict[str, dict] = {}
        # Deeper than the publishers' 10: while bringup stops the nodes it does not spin,
        # and every node's last status (and the recorder's) arrives then; a KEEP_LAST 10
        # reader could drop a controller's final status under 10 newer arrays.
        qos = QoSProfile(history=QOS_DIAGNOSTICS.history, depth=DIAGNOSTICS_DEPTH,
                         reliability=QOS_DIAGNOSTICS.reliability,
                         durability=QOS_DIAGNOSTICS.durability)
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, qos)

    def _on_diagnostics(self, msg):
        from t3mpc_ros.nodes.common import status_values
        for status in msg.status:
            ns = self.names.get(status.name)
            if ns is not None:
                self.latest[ns] = status_values(status)
            elif status.name in self.plant_names:
                self.plants[self.plant_names[status.name]] = status_values(status)
            elif status.name in self.link_names:
                self.links[self.link_names[status.name]] = status_values(status)

    def final(self, ns: str) -> bool:
        """Return whether the controller's last status (published at shutdown) is in."""
        from t3mpc_ros.nodes.common import FINAL_KEY
        return self.latest.get(ns, {}).get(FINAL_KEY) is True

    def wait_final(self, node, executor, spaces) -> None:
        """
        Spin ``node`` alone until the final status of every namespace given is in (bounded).

        The node moves from ``executor`` to an executor of its own for the wait: the shared
        EventsExecutor still holds queued events of the composed nodes that were just
        removed (``--single-process``), and spinning it would run their callbacks on
        destroyed nodes.
        """
        from rclpy.executors import SingleThreadedExecutor
        executor.remove_node(node)
        alone = SingleThreadedExecutor(context=node.context)
        alone.add_node(node)
        try:
            deadline = time.monotonic() + FINAL_STATUS_SEC
            while not all(self.final(ns) for ns in spaces) and time.monotonic() < deadline:
                alone.spin_once(timeout_sec=0.05)
        finally:
            alone.shutdown()


def _child_env():
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    paths = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    if root not in paths and (Path(root) / 't3mpc_ros').is_dir():
        env['PYTHONPATH'] = os.pathsep.join([root] + paths)
    return env


def _stat_fields(pid) -> Optional[List[str]]:
    """Return the fields of /proc/PID/stat after the command name (field 3 of stat(5) on)."""
    try:
        with open('/proc/{}/stat'.format(pid), 'r', encoding='ascii') as handle:
            return handle.read().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None


def process_cpu_seconds(pid: int) -> Optional[float]:
    """Return the CPU time (user + system) process ``pid`` used so far [s], from /proc."""
    fields = _stat_fields(pid)
    if fields is None:
        return None
    # utime is field 14 of stat(5), stime 15.
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


class CpuMeter:
    """
    CPU used by the node processes over the measured window of a real-time run.

    The window opens when every patrol has started (start-up and imports are not counted)
    and closes when the run is complete.  Per child process (label ``<ns>/<node>``) the
    share of one core; with ``--single-process`` the whole bringup process (the monitor
    included), shared equally among the robots.

    :param supervisor: the node processes' :class:`Supervisor`.
    :param single: the nodes run in this process.
    """

    def __init__(self, supervisor: 'Supervisor', single: bool):
        self.supervisor = supervisor
        self.single = single
        self.started = None
        self._first: Dict[str, float] = {}
        self.shares: Dict[str, float] = {}

    def _sample(self) -> Dict[str, float]:
        if self.single:
            return {'': time.process_time()}
        # This process too (bringup's monitor takes every message of every robot): reported
        # apart (``monitor``), never in a robot's share.
        found = {MONITOR_LABEL: time.process_time()}
        for label, proc in self.supervisor.children:
            seconds = process_cpu_seconds(proc.pid)
            if seconds is not None:
                found[label] = seconds
        return found

    def start(self) -> None:
        """Open the window."""
        self.started = time.monotonic()
        self._first = self._sample()

    def stop(self) -> None:
        """Close the window and keep each process's share of one core."""
        if self.started is None or self.shares:
            return
        wall = time.monotonic() - self.started
        last = self._sample()
        self.shares = {label: (last[label] - self._first[label]) / wall
                       for label in last if label in self._first and wall > 0.0}

    def share(self, ns: str, robots: int) -> Optional[dict]:
        """
        Return {'per_node': {node: share}, 'total': share, ...} of one robot, or None.

        ``monitor``: the share of bringup's own process (its monitor), for the whole run
        (all robots), except with ``--single-process`` (the nodes are in it too).
        """
        found = self._share(ns, robots)
        if found is not None and MONITOR_LABEL in self.shares:
            found['monitor'] = round(self.shares[MONITOR_LABEL], 4)
        return found

    def _share(self, ns: str, robots: int) -> Optional[dict]:
        if not self.shares:
            return None
        if self.single:
            return {'per_node': {}, 'total': round(self.shares[''] / robots, 4),
                    'scope': 'single process / robots'}
        if any(label.startswith(FLEET_PREFIX) for label in self.shares):
            mine = {label[len(FLEET_PREFIX):]: round(value / robots, 4)
                    for label, value in self.shares.items()
                    if label.startswith(FLEET_PREFIX)}
            return {'per_node': mine, 'total': round(sum(mine.values()), 4),
                    'scope': 'per-kind processes / robots'}
        if ROBOT_PREFIX + ns in self.shares:
            return {'per_node': {}, 'total': round(self.shares[ROBOT_PREFIX + ns], 4),
                    'scope': 'robot process'}
        prefix = '{}/'.format(ns)
        mine = {label[len(prefix):]: round(value, 4) for label, value in self.shares.items()
                if label.startswith(prefix) and '/' not in label[len(prefix):]}
        return {'per_node': mine, 'total': round(sum(mine.values()), 4),
                'scope': 'node processes'}


class Supervisor:
    """Start, watch and stop the child processes."""

    def __init__(self):
        self.children: List[tuple] = []          # (label, Popen)
        self.stopping = False

    def start(self, label: str, cmd: List[str]):
        proc = subprocess.Popen(cmd, env=_child_env(), preexec_fn=_die_with_parent)
        self.children.append((label, proc))

    def exit_code(self, label: str) -> Optional[int]:
        """Return the exit code of the child ``label`` (None: not started or still running)."""
        for name, proc in self.children:
            if name == label:
                return proc.poll()
        return None

    def failed(self) -> Optional[str]:
        """Return a message naming the first child that exited on its own, or None."""
        for label, proc in self.children:
            code = proc.poll()
            if code is not None and not self.stopping:
                return 'node {} (pid {}) exited with code {}'.format(label, proc.pid, code)
        return None

    def stop(self):
        """SIGINT every child, then SIGTERM, then SIGKILL stragglers; wait for all."""
        self.stopping = True
        for sig, grace in ((signal.SIGINT, STOP_GRACE), (signal.SIGTERM, STOP_GRACE),
                           (signal.SIGKILL, 1.0)):
            alive = [p for _, p in self.children if p.poll() is None]
            if not alive:
                return
            for proc in alive:
                proc.send_signal(sig)
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                time.sleep(0.05)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog='bringup', description=__doc__.split('\n\n')[0])
    parser.add_argument('--scenario', default='chaotic',
                        help='scenario YAML or shipped name (default: chaotic)')
    parser.add_argument('--duration', type=float, help='override the duration [s]')
    parser.add_argument('--namespace', default='', help='robot namespace (prefix if N > 1)')
    parser.add_argument('--robots', type=int, default=1, help='number of robots')
    parser.add_argument('--model', choices=('paper', 'robot'), help='controller model')
    parser.add_argument('--plant', choices=('chained', 'paper', 'unicycle', 'radio'),
                        help='simulated plant model, or radio: a robot_emulator behind a '
                        'serial_bridge over a 9600-baud pty (robot mode, real time)')
    parser.add_argument('--robot', choices=('emulator', 'avr'), default='emulator',
                        help='with --plant radio: the Python robot_emulator, or avr: the '
                        'robot firmware on a simulated ATmega328P (simavr, firmware/sim)')
    parser.add_argument('--realtime', action='store_true',
                        help='every node on its own 50 Hz timer (no lockstep)')
    parser.add_argument('--single-process', action='store_true',
                        help='all nodes in this process on one EventsExecutor')
    parser.add_argument('--per-kind', action='store_true',
                        help='one process per node kind, hosting that node of every robot '
                        'on one EventsExecutor (nodes/fleet.py)')
    parser.add_argument('--per-robot', action='store_true',
                        help='one process per robot, hosting its four nodes on one '
                        'EventsExecutor (nodes/fleet.py)')
    parser.add_argument('--delay-samples', metavar='N|auto',
                        help='the input delay the controller compensates (and the estimator '
                        "pairs with): N samples (the scenario's delay_samples), or auto: "
                        "the serial bridge's measurement (--plant radio)")
    parser.add_argument('--out', default='out/bringup', help='output directory')
    parser.add_argument('--record', metavar='DIR',
                        help='record the run to a bag under DIR and write its report')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='bag storage with --record (default mcap)')
    parser.add_argument('--timeout', type=float, default=0.0,
                        help='give up after this wall time [s] (0: 10 x duration + 30)')
    return parser


def _scenario_mapping(args) -> dict:
    plant = 'unicycle' if args.plant == 'radio' else args.plant
    data = apply_cli_overrides(load_scenario_mapping(args.scenario), args.model, plant,
                               None, args.duration)
    delay = getattr(args, 'delay_samples', None)
    if delay not in (None, 'auto'):
        try:
            data['delay_samples'] = int(delay)
        except ValueError:
            raise InputError('--delay-samples {!r} is invalid: must be an integer >= 0 or '
                             'auto'.format(delay)) from None
    return data


#: A ROS namespace: tokens of letters, digits and underscores, not starting with a digit.
_NAMESPACE = re.compile(r'^/?([A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*)?$')


def _check_arguments(args) -> None:
    """Refuse a --timeout or --namespace that the run could not use (InputError)."""
    if not (math.isfinite(args.timeout) and args.timeout >= 0.0):
        raise InputError('--timeout must be a number of seconds >= 0 (0: 10 x duration + 30), '
                         'got {}'.format(args.timeout))
    if not _NAMESPACE.match(args.namespace):
        raise InputError('--namespace {!r} is not a ROS namespace: tokens of letters, digits '
                         'and _, separated by /, none starting with a digit'.format(
                             args.namespace))


def _load(args) -> Scenario:
    scenario = scenario_from_mapping(_scenario_mapping(args), args.scenario)
    if args.plant == 'radio' and scenario.model != 'robot':
        raise InputError('--plant radio drives a unicycle robot with cmd_vel, which needs '
                         'model: robot; the scenario {} has model: {} (use e.g. --scenario '
                         'robot_perturbed, or --model robot)'.format(args.scenario,
                                                                     scenario.model))
    if args.robot == 'avr' and args.plant != 'radio':
        raise InputError('--robot avr is the robot behind the radio link: it needs --plant '
                         'radio (got --plant {})'.format(args.plant))
    return scenario


def _since_process_start() -> Optional[float]:
    """Return the wall seconds since this process started (interpreter start-up included)."""
    fields = _stat_fields('self')
    if fields is None:
        return None
    # starttime is field 22 of stat(5), in clock ticks since boot.
    return time.clock_gettime(time.CLOCK_BOOTTIME) - int(fields[19]) / os.sysconf('SC_CLK_TCK')


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``bringup``; returns the exit status."""
    args = build_parser().parse_args(argv)
    if args.robots < 1:
        print('bringup: --robots must be >= 1, got {}'.format(args.robots), file=sys.stderr)
        return 2
    if args.robots > 1 and not args.realtime:
        print('bringup: --robots {} needs --realtime (lockstep has one /clock owner, so it '
              'drives one robot)'.format(args.robots), file=sys.stderr)
        return 2
    composes = [flag for flag, on in (('--single-process', args.single_process),
                                      ('--per-kind', args.per_kind),
                                      ('--per-robot', args.per_robot)) if on]
    if len(composes) > 1:
        print('bringup: {} are different compositions of the graph; choose one'.format(
            ' and '.join(composes)), file=sys.stderr)
        return 2
    if composes in (['--per-kind'], ['--per-robot']) and args.plant == 'radio':
        print('bringup: {} composes the simulated graph; it does not combine with --plant '
              'radio'.format(composes[0]), file=sys.stderr)
        return 2
    if duration_error('bringup', args.duration):
        print(duration_error('bringup', args.duration), file=sys.stderr)
        return 2
    try:
        _check_arguments(args)
        scenario = _load(args)
        check_output_dir(args.out)
        if args.record:
            check_output_dir(args.record, '--record')
    except (InputError, SettingsError) as err:
        print(one_line(err, 'bringup'), file=sys.stderr)
        return 2
    out = Path(args.out)
    radio = args.plant == 'radio'
    if radio and not args.realtime:
        print('bringup: --plant radio runs in real time (the 9600-baud link is not '
              'lockstep)', flush=True)
    lockstep = not (args.realtime or radio)
    spaces = namespaces(args.namespace, args.robots)
    delay_auto = args.delay_samples == 'auto'
    if delay_auto and not radio:
        print('bringup: --delay-samples auto needs --plant radio (the serial bridge measures '
              'the delay)', file=sys.stderr)
        return 2
    files = {ns: write_params(scenario, ns, lockstep, out / 'params', bool(args.record),
                              delay_auto) for ns in spaces}
    if scenario.reference.kind == 'chaotic' and scenario.reference.key_horizon > 0.0:
        # The keyed horizon (docs/patrol.md) needs a patrol key: a fresh one per run.
        add_patrol_key(files, write_link_key(out / 'patrol'))
    if args.record:
        # The scenario as run (after the command-line overrides), stored in the bag so that
        # `report` knows the bounds and the settling time.
        with open(out / 'params' / 'scenario.yaml', 'w', encoding='utf-8') as handle:
            yaml.safe_dump(_plain(_scenario_mapping(args)), handle, default_flow_style=None,
                           sort_keys=True)
    if radio:
        # Link keys (issue 20): a master key for the fleet, robot i (1-based) gets only its
        # own derived key and id; each bridge derives the same key from the master.
        key_file = write_link_key(out / 'radio')
        for robot_id, ns in enumerate(spaces, start=1):
            files[ns].update(write_radio_files(scenario, ns, out / 'radio', key_file))
            files[ns].update(write_robot_key(files[ns], key_file, robot_id))
    return _run(args, scenario, spaces, files, out, lockstep, radio)


def _avr_robot(scenario: Scenario, files: Dict[str, Path]) -> List[str]:
    """
    Return the --robot avr command line: the firmware on a simulated ATmega328P.

    Built by the source checkout's tools/firmware.py (avr-gcc, simavr, libsimavr-dev;
    firmware/sim).
    """
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / 'tools'))
    import firmware
    return firmware.sim_robot_command(scenario.plant, str(files['robot_key']),
                                      files['link'].parent / 'avr_{}'.format(files['robot_id']),
                                      files['link'], files['stats'], drive_limits(scenario),
                                      files['robot_id'])


def _start_radio(robots: 'Supervisor', scenario: Scenario, spaces, files,
                 robot: str = 'emulator') -> Optional[str]:
    """Start one robot per robot ns; return a failure message or None when ready."""
    # The emulated robot's drive keeps the limits the simulated plant's has in real time.
    limits = drive_limits(scenario)
    drive = [] if limits is None else ['--a-max', repr(limits[0]), '--alpha-max',
                                       repr(limits[1])]
    for ns in spaces:
        link = files[ns]['link']
        if os.path.lexists(link):
            link.unlink()
        if robot == 'avr':
            try:
                robots.start('{}/t3sim'.format(ns), _avr_robot(scenario, files[ns]))
            except RuntimeError as err:       # firmware.FirmwareError: a tool or build
                return '--robot avr: {}'.format(err)
            continue
        robots.start('{}/robot_emulator'.format(ns), [
            sys.executable, '-m', 't3mpc_ros.cli.robot_emulator', '--pty', str(link),
            '--key-file', str(files[ns]['robot_key']), '--robot-id',
            str(files[ns]['robot_id']), '--scenario', str(files[ns]['robot']),
            '--stats-file', str(files[ns]['stats'])] + drive)
    deadline = time.monotonic() + RADIO_START_SEC
    while not all(os.path.exists(files[ns]['link']) for ns in spaces):
        failure = robots.failed()
        if failure:
            return failure
        if time.monotonic() > deadline:
            return 'robot_emulator did not create its pty link within {:.0f} s'.format(
                RADIO_START_SEC)
        time.sleep(0.05)
    return None


def _radio_summary(spaces, files) -> Dict[str, dict]:
    """Return ns -> the emulator's final statistics (those it wrote), for result.json."""
    summary = {}
    for ns in spaces:
        try:
            with open(files[ns]['stats'], 'r', encoding='utf-8') as handle:
                summary[ns or '/'] = json.load(handle)
        except (OSError, ValueError):
            summary[ns or '/'] = None
    return summary


def _run(args, scenario, spaces, files, out, lockstep, radio=False) -> int:
    import rclpy
    from rclpy.experimental.events_executor import EventsExecutor
    interrupted = []

    def on_signal(signum, frame):
        interrupted.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', '-p', 'use_sim_time:=false'], context=context,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    executor = EventsExecutor(context=context)
    monitor_node = rclpy.create_node('bringup_monitor', context=context)
    if lockstep:
        monitors = {ns: Monitor(monitor_node, ns, scenario, subscribe_state=not args.per_robot)
                    for ns in spaces}
    else:
        monitors = {ns: RealtimeMonitor(monitor_node, ns, scenario, truth=not radio,
                                        subscribe_state=not args.per_robot)
                    for ns in spaces}

    controller_status = ControllerStatus(monitor_node, spaces)
    watch = DivergenceWatch(monitors, scenario, lockstep)
    executor.add_node(monitor_node)
    supervisor = Supervisor()
    cpu = CpuMeter(supervisor, args.single_process)
    robots = Supervisor()                     # the radio path's emulators, stopped last
    recorder = Supervisor()                   # stopped after the nodes: it gets every message
    composed = []
    first_sample = last_sample = None
    failure = None
    try:
        limit = args.timeout or (10.0 * scenario.duration + 30.0)
        start = time.monotonic()
        # The plant starts last, once the other nodes' publishers have matched the monitor
        # (and, recording, the recorder: it subscribes state only then, and the plant waits
        # for that reader), so that both record every sample from k = 0.  The radio
        # robots start first instead (emulator and bridge take seconds to come up, and in
        # real time the reference runs from its own start): the others follow once the
        # monitor sees the bridges' state.
        # The reference comes last there: it counts samples from its own start, and a
        # reference running ahead of a robot that is not yet driven is a start-up error
        # that the RMSE would charge to the controller.
        stages = RADIO_STAGES if radio else ((NODES[:-1], MONITORED), (NODES[-1:], ()))
        if args.record:
            failure = _start_recorder(args, recorder, monitor_node, executor, spaces, out,
                                      lockstep, limit, start, interrupted)
            if failure:
                stages = ()
        for stage, waited in stages:
            if radio and stage == ('serial_bridge',):
                failure = _start_radio(robots, scenario, spaces, files, args.robot)
                if failure:
                    break
            if args.single_process:
                composed += _compose(context, executor, spaces, files, stage)
            elif args.per_robot:
                # The whole robot in one process, started with the first stage: its
                # plant then waits for the readers as in four processes (lockstep), and
                # in real time its reference holds until the controller is ready.
                for ns in spaces if stage == stages[0][0] else ():
                    supervisor.start(ROBOT_PREFIX + ns, [
                        sys.executable, '-m', 't3mpc_ros.nodes.fleet', 'robot', ns or '/'] + [
                        '{}={}'.format(node, files[ns][node]) for node in NODES])
            elif args.per_kind:
                for node in stage:
                    supervisor.start(FLEET_PREFIX + node, [
                        sys.executable, '-m', 't3mpc_ros.nodes.fleet', node] + [
                        '{}={}'.format(ns or '/', files[ns][node]) for ns in spaces])
            else:
                for ns in spaces:
                    for node in stage:
                        supervisor.start('{}/{}'.format(ns, node), [
                            sys.executable, '-m', 't3mpc_ros.nodes.' + node, '--ros-args',
                            '-r', '__ns:=' + (ns or '/'), '--params-file',
                            str(files[ns][node])])
            if args.per_robot:
                waited = MONITORED
            while waited and not interrupted and not supervisor.failed() and \
                    time.monotonic() - start < limit and not all(
                        monitors[ns].matched(waited) for ns in spaces):
                executor.spin_once(timeout_sec=0.05)
            if args.per_robot:
                # Every robot's process is up: now the plants get their last reader.
                for monitor in monitors.values():
                    monitor.subscribe_state()
        steps = scenario.steps
        print('bringup: {} robot(s), {} mode, scenario {}, {:.1f} s simulated'.format(
            len(spaces), 'lockstep' if lockstep else 'real-time', scenario.name,
            scenario.duration), flush=True)
        while not interrupted and not failure:
            _spin_for(executor, CHECK_PERIOD)
            if first_sample is None and all(m.states_seen() for m in monitors.values()):
                first_sample = _since_process_start()
            watch.poll()
            # A robot that diverged is done (the others run on); checked before the
            # children, since a node may die of the diverged state it was sent.
            if watch.found and all(ns in watch.found or monitors[ns].complete() >= steps
                                   for ns in spaces):
                cpu.stop()
                break
            failure = supervisor.failed() or robots.failed()
            if failure:
                break
            elapsed = time.monotonic() - start
            if not lockstep:
                for monitor in monitors.values():
                    monitor.drop_preview()
            if not lockstep and cpu.started is None and \
                    all(m.t0 is not None for m in monitors.values()):
                cpu.start()         # every patrol has started: the measured window opens
            # Real time: the run is the patrol, counted from each reference's start.
            if all(m.complete() >= steps for m in monitors.values()):
                cpu.stop()
                last_sample = _since_process_start()
                break
            if elapsed > limit:
                failure = 'timed out after {:.0f} s of wall time'.format(elapsed)
                break
    finally:
        supervisor.stop()
        # A controller that shut down cleanly published a last status with its final
        # counters (and waited for the monitor to acknowledge it): wait for those.
        clean = [ns for ns in spaces
                 if 0 in (supervisor.exit_code('{}/controller'.format(ns)),
                          supervisor.exit_code(FLEET_PREFIX + 'controller'),
                          supervisor.exit_code(ROBOT_PREFIX + ns))]
        for node in composed:
            executor.remove_node(node)
            if node.get_name() == 'controller':
                clean += [ns for ns in spaces if (ns or '/') == node.get_namespace()]
            on_shutdown = getattr(node, 'on_shutdown', None)
            if on_shutdown is not None:
                on_shutdown()    # the serial bridge's STOP frames, the final statuses
            node.destroy_node()
        controller_status.wait_final(monitor_node, executor, clean)
        robots.stop()
        recorder.stop()
        executor.shutdown()
        monitor_node.destroy_node()
        rclpy.shutdown(context=context)
        for s, handler in old.items():
            signal.signal(s, handler)
    results = []
    for ns, monitor in monitors.items():
        # Radio: samples keep coming while the nodes stop; the run is its first `steps`.
        trace = monitor.trace(None if lockstep else scenario.steps)
        at, reason, why = _stopped_at(scenario, trace)
        if at is not None:
            trace = _head(trace, at)
        elif ns in watch.found:           # its stopping state came after the recorded ones
            at, reason, why = watch.found[ns]
            trace = trace if at is None else _head(trace, at)
        if not trace.t:
            continue
        result = metrics(scenario, trace)
        result['scenario'] = (ns or scenario.name) if len(spaces) > 1 else scenario.name
        result['namespace'] = ns or '/'
        result['mode'] = 'lockstep' if lockstep else 'realtime'
        for key in ('compute_median_us', 'compute_p99_us', 'statuses', 'fallbacks'):
            result.pop(key, None)
        status = controller_status.latest.get(ns)
        result['controller_diagnostics'] = status
        result['fallbacks'] = status.get('fallbacks') if status else None
        result['deadline_misses'] = status.get('deadline_misses') if status else None
        # The controller's fallbacks over the steps it computed (its own counters).
        result.update(run_outcome(scenario.max_fallback_share, reason, why,
                                  result['fallbacks'],
                                  status.get('steps') if status else None))
        # Wall seconds from the start of bringup's process to the first state of every
        # robot at the monitor (imports, discovery and the waits included; to within
        # CHECK_PERIOD).
        result['first_sample_s'] = None if first_sample is None else round(first_sample, 2)
        # ... and to the last sample of the run: the steady state lies between the two.
        result['last_sample_s'] = None if last_sample is None else round(last_sample, 2)
        if not lockstep:
            result['missed_commands'] = monitor.missed
            # Samples whose input the robot's drive limited (a late command's jump; a
            # stop ramped), from the plant's newest status: null without a simulated plant.
            plant_status = controller_status.plants.get(ns)
            result['plant_diagnostics'] = plant_status
            result['drive_limited'] = (plant_status or {}).get('drive_limited')
            result['cpu'] = cpu.share(ns, len(spaces))
        results.append(result)
    if radio:
        link_stats = _radio_summary(spaces, files)
        for result in results:
            result['radio'] = link_stats.get(result['namespace'])
            # The state-to-application delay [samples] the bridge measured (core.delay).
            link = controller_status.links.get('' if result['namespace'] == '/'
                                               else result['namespace']) or {}
            result['link_delay'] = {key[len('delay_'):]: value for key, value in link.items()
                                    if key.startswith('delay_')} or None
    out.mkdir(parents=True, exist_ok=True)
    with open(out / 'result.json', 'w', encoding='utf-8') as handle:
        json.dump(json_safe(results), handle, indent=2, sort_keys=True)
    if results:
        print(format_table([dict(r, fallbacks=r['fallbacks'] or 0) for r in results]))
        for result in results:
            print(_fallbacks_note(result))
    print('results: {}'.format((out / 'result.json').resolve()))
    if args.record and not failure:
        report_failure = _report(args)
        failure = failure or report_failure
    if interrupted:
        print('bringup: stopped by {}'.format(signal.Signals(interrupted[0]).name),
              file=sys.stderr)
        return 128 + interrupted[0]
    if failure:
        print('bringup: {}'.format(failure), file=sys.stderr)
        return 1
    for result in results:
        line = failure_line(result)
        if line:
            print('bringup: ' + line, file=sys.stderr)
    return overall_exit(r['exit_code'] for r in results)


def _fallbacks_note(result) -> str:
    """Say where a result's fallbk number comes from (the controller, which status)."""
    status = result['controller_diagnostics']
    if not status:
        return ('({}: fallbk n/a, no controller status on /diagnostics was received; 0 '
                'printed)'.format(result['namespace']))
    return ("({}: fallbk = the controller's QP fallbacks over the {} steps it computed, "
            'from its {} /diagnostics status)'.format(
                result['namespace'], status.get('steps', '?'),
                'final' if status.get('final') is True else 'newest (not final)'))


def _start_recorder(args, recorder, monitor_node, executor, spaces, out, lockstep, limit,
                    start, interrupted) -> Optional[str]:
    """Start the recorder and wait until it has subscribed; return a failure or None."""
    from t3mpc_ros.nodes.recorder import recorder_command, recorder_ready
    recorder.start('recorder', recorder_command(
        Path(args.record), spaces, use_sim_time=lockstep, storage=args.storage,
        scenario_file=out / 'params' / 'scenario.yaml', state_last=True))
    while not recorder_ready(monitor_node, spaces, state_last=True):
        failure = recorder.failed()
        if failure or interrupted:
            return failure
        if time.monotonic() - start > limit:
            return 'the recorder did not subscribe within {:.0f} s'.format(limit)
        executor.spin_once(timeout_sec=0.05)
    return None


def _report(args) -> Optional[str]:
    """Write the report of the newest recording under --record; return a failure or None."""
    from t3mpc_ros.nodes.recorder import recordings
    from t3mpc_ros.report import report_bag, ReportError
    bags = recordings(Path(args.record))
    if not bags:
        return 'no recording found under {}'.format(args.record)
    try:
        written = report_bag(bags[-1])
    except ReportError as err:
        return 'report of {} failed: {}'.format(bags[-1], err)
    print('bag: {}'.format(bags[-1].resolve()))
    print('report: {}'.format(Path(written['markdown']).resolve()))
    return None


def _spin_for(executor, seconds: float) -> None:
    """
    Spin ``executor`` for about ``seconds`` in slices of at most common.SPIN_SLICE_SEC.

    ``--single-process`` nodes share this executor; events are handled as they come (a
    slice only bounds the wait), and the children are polled between calls.
    """
    from t3mpc_ros.nodes.common import SPIN_SLICE_SEC
    deadline = time.monotonic() + seconds
    while True:
        left = deadline - time.monotonic()
        if left <= 0.0:
            return
        executor.spin_once(timeout_sec=min(SPIN_SLICE_SEC, left))


def _topic(ns: str, name: str) -> str:
    return '{}/{}'.format(ns, name) if ns else '/' + name


def _compose(context, executor, spaces, files, names=NODES):
    """Create the given nodes of every robot in this process (``--single-process``)."""
    from t3mpc_ros.nodes.controller import ControllerNode
    from t3mpc_ros.nodes.estimator import EstimatorNode
    from t3mpc_ros.nodes.plant import PlantNode
    from t3mpc_ros.nodes.reference import ReferenceNode
    from t3mpc_ros.nodes.serial_bridge import SerialBridgeNode
    classes = {'reference': ReferenceNode, 'estimator': EstimatorNode,
               'controller': ControllerNode, 'plant': PlantNode,
               'serial_bridge': SerialBridgeNode}
    nodes = []
    for ns in spaces:
        for name in names:
            node = classes[name](name, context=context, cli_args=[
                '--ros-args', '-r', '__ns:=' + (ns or '/'), '--params-file',
                str(files[ns][name])], use_global_arguments=False)
            executor.add_node(node)
            nodes.append(node)
    return nodes


if __name__ == '__main__':
    sys.exit(main())
