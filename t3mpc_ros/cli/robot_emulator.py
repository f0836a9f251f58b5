"""
``robot_emulator``: the robot's end of the radio link, emulated on a serial port.

The emulated robot itself is :class:`t3mpc_ros.emulator.RobotEmulator` (what it does is
documented in :mod:`t3mpc_ros.emulator.robot`).

Usage::

    robot_emulator (--pty LINK | --port PATH|URL) (--key-file F | --key-env VAR | --no-auth)
                   [--scenario NAME|FILE] [--x0 X Y THETA] [--F-terms TEXT]
                   [--d-constant C] [--d-sinusoids TEXT] [--d-noise-std S] [--d-seed N]
                   [--baud 9600] [--timeout 0.2] [--v-max 1.27] [--omega-max 3.175]
                   [--a-max 0] [--alpha-max 0] [--hard-stop]
                   [--drop-rate P] [--flip-rate P] [--fault-seed N]
                   [--faults both|commands|telemetry]
                   [--stats-file FILE] [--report-period S] [--duration S]

``--pty LINK`` creates a pseudo-terminal pair, keeps the master and points the symlink
LINK at the slave (like ``/dev/serial/by-id/...``); the bridge opens LINK::

    robot_emulator --pty /tmp/robot.tty --key-file link.key --scenario robot_perturbed &
    ros2 run t3mpc_ros serial_bridge --ros-args -p port:=/tmp/robot.tty \
        -p key_file:=link.key

``--port`` opens an existing port with ``serial.serial_for_url`` (a USB adapter wired to
the laptop's, a socat pty, ``socket://host:port``).  The scenario's ``plant`` section (model
unicycle) gives the initial pose, F, d and T; the options override it.  The key comes from
a file or an environment variable (never from a scenario); authentication is off only with
``--no-auth``.  It runs until SIGINT/SIGTERM (or ``--duration``), then writes its
statistics (JSON) to ``--stats-file`` and prints a summary.  Exit 0 after a clean stop,
2 on bad input (the message says what and where).

Pure Python on the core and pyserial: no rclpy.
"""

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from typing import Any, Dict, List, Optional, Tuple

import serial

from t3mpc_ros import link as protocol
from t3mpc_ros.cli.errors import EXIT_BAD_INPUT, EXIT_OK, InputError
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.core.plants import DisturbanceSettings, PlantSettings, UnknownDynamicsSettings
from t3mpc_ros.core.settings import from_mapping, SettingsError
from t3mpc_ros.emulator.robot import RobotEmulator
from t3mpc_ros.emulator.settings import EmulatorSettings, EmulatorStats, FAULT_DIRECTIONS
from t3mpc_ros.link.ports import PtyLink, SerialPort
import yaml


def build_parser() -> OneLineParser:
    """Return the argument parser of ``robot_emulator``."""
    parser = OneLineParser(
        prog='robot_emulator', description='Emulate the robot end of the 9600-baud radio '
        'link on a serial port (see the module documentation).')
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument('--pty', metavar='LINK', help='create a pty pair, keep the master and '
                       'point the symlink LINK at the slave (the bridge opens LINK)')
    where.add_argument('--port', metavar='PATH|URL',
                       help='open this port with serial.serial_for_url')
    auth = parser.add_mutually_exclusive_group()
    auth.add_argument('--key-file', help='file holding the link key (32-128 hex digits, mode 600)')
    auth.add_argument('--key-env', help='environment variable holding the key in hex')
    parser.add_argument('--robot-id', type=int, default=0,
                        help='the robot id bound into every MAC (0..65535; a fleet uses 1..N, '
                             'each robot with its own key)')
    auth.add_argument('--no-auth', action='store_true',
                      help='accept unauthenticated commands (bench work only)')
    parser.add_argument('--scenario', help='scenario YAML or shipped name; its plant section '
                        '(model unicycle) gives x0, F, d and T')
    parser.add_argument('--x0', nargs=3, type=float, metavar=('X', 'Y', 'THETA'),
                        help='initial pose [m, m, rad]')
    parser.add_argument('--F-terms', dest='f_terms',
                        help='unknown F(z) as "kind coef i [j]; ..." (e.g. "sin 0.3 1")')
    parser.add_argument('--d-constant', type=float, help='constant part of d(t)')
    parser.add_argument('--d-sinusoids', help='sinusoids of d(t): "amplitude freq_hz phase; ..."')
    parser.add_argument('--d-noise-std', type=float, help='white noise std of d, held per step')
    parser.add_argument('--d-seed', type=int, help='seed of the noise of d')
    defaults = EmulatorSettings()
    parser.add_argument('--baud', type=int, default=defaults.baud, help='baud rate (8N1)')
    parser.add_argument('--timeout', type=float, default=defaults.command_timeout,
                        help='stop when no valid command for this long [s] (default 0.2)')
    parser.add_argument('--v-max', type=float, default=defaults.v_max,
                        help='robot limit on |v| [m/s]')
    parser.add_argument('--omega-max', type=float, default=defaults.omega_max,
                        help='robot limit on |omega| [rad/s]')
    parser.add_argument('--a-max', type=float, default=defaults.a_max,
                        help='drive limit on |dv/dt| [m/s^2]; 0: none')
    parser.add_argument('--alpha-max', type=float, default=defaults.alpha_max,
                        help='drive limit on |domega/dt| [rad/s^2]; 0: none')
    parser.add_argument('--hard-stop', action='store_true',
                        help='stop at once (default: ramp down at the drive limits)')
    parser.add_argument('--drop-rate', type=float, default=0.0,
                        help='fault injection: probability of dropping a frame')
    parser.add_argument('--flip-rate', type=float, default=0.0,
                        help='fault injection: probability of flipping one bit of a frame')
    parser.add_argument('--fault-seed', type=int, default=0, help='seed of the faults')
    parser.add_argument('--faults', choices=FAULT_DIRECTIONS, default='both',
                        help='direction(s) the faults act on')
    parser.add_argument('--stats-file', help='write the final statistics (JSON) here')
    parser.add_argument('--report-period', type=float, default=0.0,
                        help='print the statistics (one JSON line) this often [s]; 0: never')
    parser.add_argument('--duration', type=float, default=0.0,
                        help='stop after this many seconds; 0: run until SIGINT/SIGTERM')
    return parser


def _plant_mapping(scenario: Optional[str]) -> Dict[str, Any]:
    """Return the plant section of a scenario (or a default unicycle)."""
    if scenario is None:
        return {'model': 'unicycle'}
    from t3mpc_ros.paths import resolve_scenario
    try:
        path = resolve_scenario(scenario)
        with open(path, 'r', encoding='utf-8') as handle:
            data = yaml.safe_load(handle)
    except (OSError, yaml.YAMLError) as err:
        raise InputError('--scenario {}: {}'.format(scenario, err)) from None
    if not isinstance(data, dict) or not isinstance(data.get('plant', {}), dict):
        raise InputError('--scenario {}: expected a mapping with a plant section'.format(
            scenario))
    return dict(data.get('plant') or {})


def plant_from_args(args: argparse.Namespace) -> PlantSettings:
    """
    Build the robot's PlantSettings: the scenario's plant section, then the options.

    :raises InputError: on a missing/invalid scenario or option (the message names it).
    """
    from t3mpc_ros.nodes.scenario_params import parse_sinusoids, parse_terms
    mapping = _plant_mapping(args.scenario)
    if mapping.get('model', 'chained') != 'unicycle':
        raise InputError('--scenario {}: plant.model = {!r}, but the emulated robot is a '
                         'unicycle (use a robot-mode scenario such as robot_feasible)'.format(
                             args.scenario, mapping.get('model', 'chained')))
    try:
        plant = from_mapping(PlantSettings, mapping, 'plant')
        changes: Dict[str, Any] = {}
        if args.x0 is not None:
            changes['x0'] = tuple(args.x0)
        if args.f_terms is not None:
            changes['F'] = UnknownDynamicsSettings(terms=parse_terms(args.f_terms))
        d_changes: Dict[str, Any] = {}
        if args.d_constant is not None:
            d_changes['constant'] = args.d_constant
        if args.d_sinusoids is not None:
            d_changes['sinusoids'] = parse_sinusoids(args.d_sinusoids)
        if args.d_noise_std is not None:
            d_changes['noise_std'] = args.d_noise_std
        if args.d_seed is not None:
            d_changes['seed'] = args.d_seed
        if d_changes:
            changes['d'] = dataclasses.replace(plant.d, **d_changes) if isinstance(
                plant.d, DisturbanceSettings) else DisturbanceSettings(**d_changes)
        return dataclasses.replace(plant, **changes) if changes else plant
    except SettingsError as err:
        raise InputError(str(err)) from None


def _key_from_args(args: argparse.Namespace) -> Tuple[Optional[bytes], bool]:
    if args.no_auth:
        return None, False
    if args.key_file is None and args.key_env is None:
        raise InputError('give --key-file or --key-env (the link key), or --no-auth to run '
                         'without authentication explicitly')
    try:
        return protocol.load_key(args.key_file, args.key_env), True
    except protocol.ProtocolError as err:
        raise InputError(str(err)) from None


def _open_port(args: argparse.Namespace, baud: int):
    """Return (port, PtyLink or None) for --pty / --port."""
    if args.pty is not None:
        try:
            link = PtyLink(args.pty)
        except OSError as err:
            raise InputError('--pty {}: cannot create the link: {}'.format(
                args.pty, err.strerror or err)) from None
        return link.port, link
    try:
        return SerialPort(args.port, baud), None
    except (serial.SerialException, ValueError) as err:
        raise InputError('--port {}: {}'.format(args.port, err)) from None


def _setup(args: argparse.Namespace):
    """Validate everything; return (emulator, PtyLink or None)."""
    for name in ('report_period', 'duration'):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0.0):
            raise InputError('--{} must be a number of seconds >= 0, got {}'.format(
                name.replace('_', '-'), value))
    try:
        settings = EmulatorSettings(
            baud=args.baud, command_timeout=args.timeout, v_max=args.v_max,
            omega_max=args.omega_max, a_max=args.a_max, alpha_max=args.alpha_max,
            hard_stop=args.hard_stop, drop_rate=args.drop_rate, flip_rate=args.flip_rate,
            fault_seed=args.fault_seed, faults=args.faults)
    except SettingsError as err:
        raise InputError(str(err)) from None
    plant = plant_from_args(args)
    key, authenticate = _key_from_args(args)
    try:
        emulator = RobotEmulator(plant, settings, key, authenticate, robot_id=args.robot_id)
    except (SettingsError, protocol.ProtocolError) as err:
        raise InputError(str(err)) from None
    port, link = _open_port(args, settings.baud)
    emulator.attach(port)
    return emulator, link


def _write_stats(path: Optional[str], stats: EmulatorStats) -> None:
    if path is None:
        return
    temporary = '{}.tmp'.format(path)
    with open(temporary, 'w', encoding='utf-8') as handle:
        json.dump(stats.as_dict(), handle, indent=2, sort_keys=True)
    os.replace(temporary, path)


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``robot_emulator``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        emulator, link = _setup(args)
    except InputError as err:
        print('robot_emulator: {}'.format(err), file=sys.stderr)
        return EXIT_BAD_INPUT
    stop = threading.Event()
    old = {s: signal.signal(s, lambda signum, frame: stop.set())
           for s in (signal.SIGINT, signal.SIGTERM)}
    where = args.port if link is None else '{} -> {}'.format(link.path, link.slave_name)
    print('robot_emulator: ready on {} ({} baud, telemetry every {} s, command timeout {} s, '
          'authentication {})'.format(where, emulator.settings.baud, emulator.T,
                                      emulator.settings.command_timeout,
                                      'off' if args.no_auth else 'on'), flush=True)
    start = time.monotonic()
    next_report = start + args.report_period
    try:
        while not stop.is_set():
            due = emulator.poll()
            now = time.monotonic()
            if args.duration and now - start >= args.duration:
                break
            if args.report_period and now >= next_report:
                next_report += args.report_period
                print(json.dumps(emulator.stats.as_dict(), sort_keys=True), flush=True)
            wait = min(max(due - time.monotonic(), 0.0), 0.002)
            if wait > 0.0:
                time.sleep(wait)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        port = emulator.detach()
        if link is not None:
            link.close()
        elif port is not None:
            port.close()
        stats = emulator.stats
        _write_stats(args.stats_file, stats)
    print('robot_emulator: stopped after {:.1f} s: {} steps, {} commands accepted, {} '
          'watchdog stops, link {}'.format(
              stats.uptime_s, stats.steps, stats.commands, stats.watchdog_stops,
              stats.link), flush=True)
    return EXIT_OK


if __name__ == '__main__':
    sys.exit(main())
