"""The nodes' parameter files and the radio run's key and scenario files, written per robot."""

import dataclasses
import os
from pathlib import Path
import secrets
from typing import Dict, List, Optional, Tuple

from t3mpc_ros.core.scenario import Scenario
from t3mpc_ros.link import load_key, robot_key
from t3mpc_ros.nodes.fleet import KINDS
from t3mpc_ros.nodes.scenario_params import node_parameters
import yaml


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
                 recording: bool = False, delay_auto: bool = False,
                 state_gaps: str = 'plan', state_resolution: float = 0.0) -> Dict[str, Path]:
    """
    Write one parameter file per node for robot namespace ns; return node -> path.

    ``delay_auto``: the controller and the estimator take their delay_samples from the
    link's measurement (-1), and the reference previews AUTO_PREVIEW_ROWS more rows.
    ``state_gaps``: the controller's (nodes.controller_gaps).  ``state_resolution``: the
    estimator's, the quantum of the poses the states come from (the radio's telemetry).
    """
    directory.mkdir(parents=True, exist_ok=True)
    params = node_parameters(scenario)
    params['controller']['state_gaps'] = state_gaps
    params['estimator']['state_resolution'] = float(state_resolution)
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


def plain(value):
    """Return value with tuples turned into lists (recursively), for yaml.safe_dump."""
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def write_radio_files(scenario: Scenario, ns: str, directory: Path,
                      key_file: Path, fill_state_gaps: bool = True,
                      delay_target: int = 0) -> Dict[str, Path]:
    """
    Write what the radio path of robot ns needs; return name -> path.

    ``fill_state_gaps``, ``delay_target``: the bridge's (nodes.serial_bridge_commands): the
    delay the controller compensates (-1: auto).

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
              'delay_pose_lead': 1, 'fill_state_gaps': fill_state_gaps,
              'delay_target': delay_target}
    with open(bridge, 'w', encoding='utf-8') as handle:
        yaml.safe_dump({'/**/serial_bridge': {'ros__parameters': values}}, handle,
                       default_flow_style=None, sort_keys=True)
    robot = directory / '{}_robot.yaml'.format(tag)
    with open(robot, 'w', encoding='utf-8') as handle:
        yaml.safe_dump({'plant': plain(dataclasses.asdict(scenario.plant))}, handle,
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


NODES = KINDS       # the nodes of one robot, the plant last (nodes/fleet.py's table)


WAITED_SUBSCRIBERS = ('estimator', 'controller', 'bringup_monitor')


#: --delay-samples auto: preview rows beyond the horizon (the delay a controller may then
#: compensate without holding the preview's last row; real time adds preview_lead).
AUTO_PREVIEW_ROWS = 3
