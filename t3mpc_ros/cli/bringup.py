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
``DIR/params``), plus a monitor node in this process that pairs the chained state,
reference, command, estimate and true F + d of every sample as they come and keeps only
running sums of them (``core.pairing``, ``core.run_metrics``: memory does not grow with the
duration; ``report`` of the run's bag pairs it the same way and gives the same numbers),
and the controller's ``/diagnostics`` status.  When the run ends it prints the same RMSE
table as ``simulate`` and writes ``DIR/result.json``.  ``--record DIR``: a recorder beside
the graph writes a bag, then its report; a recording that failed (the recorder died, or its
bag was not closed) fails the run (exit 1, one line naming the bag and
``recorder --recover``).  Its ``fallbacks`` (the fallbk column) and ``deadline_misses`` are
the controller's own counters: from the last status it publishes as it shuts down
(``controller_diagnostics.final`` true; it counts every step the controller computed, the
command for the final state included), which bringup waits for after stopping the nodes; if
that status never came (a controller that died), from the newest 1 Hz status (``final``
false; ``controller_diagnostics.steps`` says how many steps it covers); null when none was
received.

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
import math
from pathlib import Path
import re
import sys
from typing import List, Optional

from t3mpc_ros.cli.errors import InputError, one_line
from t3mpc_ros.cli.files import check_output_dir, load_scenario_mapping
from t3mpc_ros.cli.parser import OneLineParser
from t3mpc_ros.core.scenario import Scenario, scenario_from_mapping
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.graph.params import (add_patrol_key, namespaces, plain, write_link_key,
                                    write_params, write_radio_files, write_robot_key)
from t3mpc_ros.graph.run import run_graph
from t3mpc_ros.link.wire import TLM_RESOLUTION
from t3mpc_ros.offline.simulate import apply_cli_overrides, duration_error
import yaml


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
    parser.add_argument('--state-gaps', choices=('plan', 'hold'), default='plan',
                        help='with --plant radio: a sample without a state (a SEAL tick) '
                        "is driven with the plan's next move (plan, default) or the last "
                        'command held (hold: as before issue 23)')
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
    # The radio's poses come in 1 mm / 1 mrad steps: the estimator learns from what they
    # allow (core.quantised), not from the rounding.
    resolution = TLM_RESOLUTION if radio else 0.0
    files = {ns: write_params(scenario, ns, lockstep, out / 'params', bool(args.record),
                              delay_auto, args.state_gaps, resolution) for ns in spaces}
    if scenario.reference.kind == 'chaotic' and scenario.reference.key_horizon > 0.0:
        # The keyed horizon (docs/patrol.md) needs a patrol key: a fresh one per run.
        add_patrol_key(files, write_link_key(out / 'patrol'))
    if args.record:
        # The scenario as run (after the command-line overrides), stored in the bag so that
        # `report` knows the bounds and the settling time.
        with open(out / 'params' / 'scenario.yaml', 'w', encoding='utf-8') as handle:
            yaml.safe_dump(plain(_scenario_mapping(args)), handle, default_flow_style=None,
                           sort_keys=True)
    if radio:
        # Link keys (issue 20): a master key for the fleet, robot i (1-based) gets only its
        # own derived key and id; each bridge derives the same key from the master.
        key_file = write_link_key(out / 'radio')
        for robot_id, ns in enumerate(spaces, start=1):
            # The bridge holds each command to the delay the controller compensates.
            files[ns].update(write_radio_files(scenario, ns, out / 'radio', key_file,
                                               args.state_gaps == 'plan',
                                               -1 if delay_auto else scenario.delay_samples))
            files[ns].update(write_robot_key(files[ns], key_file, robot_id))
    return run_graph(args, scenario, spaces, files, out, lockstep, radio)


if __name__ == '__main__':
    sys.exit(main())
