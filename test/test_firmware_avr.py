"""
The robot's firmware on its chip: a 16 MHz ATmega328P simulated by simavr (issue 19).

* The cycle budgets (``tools/firmware.py cycles``: firmware/avr/cycles.c, the robot loop of
  t3_robot.h over a simulated NRF24L01, run in simavr; cycle counts are exact, so the
  budgets are asserted in cycles, whatever the host's load): one HMAC-SHA256 of a command
  at most 46,000 cycles (the issue's aim of 50,000; its budget 90,000); the loop's CPU
  share at 50 Hz both ways at most 25 % (the issue's budget 35 %); under a
  flood at the radio's full rate of forged SYNC, stale or malformed frames, no tick more
  than 2 ms late over 10 s, and the motors at zero within one tick of the fail-safe.
* The closed loop on the simulated chip: firmware/avr/robot_main.c in firmware/sim/t3sim.c
  (the unicycle on the plant port, UART0 on a pty) against the real serial_bridge node,
  reference, estimator and controller of robot_chaotic, in real time; and the same loop with
  the Python robot_emulator program in the chip's place, at the same send phase: the chip's
  tracking within 1.5 x of the emulator's.

No AVR tool chain or simavr is a test failure naming the apt-get line (tools/dev.py
installs them when it runs as root), never a skip.
"""

import json
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Dict, List

import firmware                  # noqa: I100 (tools/, on the path through conftest)
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from ros_helpers import child_env, fresh_context, spin_until
from t3mpc_ros.core.scenario import ClosedLoop
from t3mpc_ros.link import budget, reference as protocol
from t3mpc_ros.nodes.common import QOS_DATA
from t3mpc_ros.nodes.controller import ControllerNode
from t3mpc_ros.nodes.estimator import EstimatorNode
from t3mpc_ros.nodes.reference import ReferenceNode
from t3mpc_ros.nodes.scenario_params import node_parameters
from t3mpc_ros.nodes.serial_bridge import SEND_PERIOD, SerialBridgeNode
from test_firmware import KEY, loop_priority
import test_serial_bridge as radio   # the radio closed loop's helpers and documented factor

CPU_HZ = 16000000
TICK_CYCLES = 20 * CPU_HZ // 1000
FLOODS = ('forged SYNC flood', 'stale flood', 'malformed flood')


@pytest.fixture(scope='module')
def cycles() -> Dict[str, Dict]:
    """Every scenario of firmware/avr/cycles.c, run once in simavr (side by side)."""
    return firmware.avr_cycles()


def test_the_cycle_counter_is_checked_against_delay_ms(cycles):
    # _delay_ms(10) is 160,000 cycles at 16 MHz; the counter's own reads add a few.
    for values in cycles.values():
        assert 160000 <= values['delay_10ms'] <= 160000 + 400


def test_one_hmac_of_a_command_fits_its_budget(cycles):
    # The budget is 90,000 and its aim 50,000; the assembly compression
    # (t3_sha256_avr.S) measured 44,280 (the C one 65,546), so the aim is the budget here.
    assert cycles['clean']['hmac_command'] <= 46000
    # A genuine command (COBS, CRC, MAC, decryption): 67,982 measured (89,278 with C).
    assert cycles['clean']['genuine_max'] <= 72000


def test_the_link_takes_at_most_35_percent_at_50_hz_both_ways(cycles):
    clean = cycles['clean']
    # 50 commands a second in (all delivered and acted on), a frame a tick out.
    assert clean['genuine_delivered'] == 500 and clean['genuine_lost'] == 0
    assert clean['accepted'] >= 490 and clean['mac_errors'] == clean['dropped'] == 0
    assert clean['ticks'] >= (clean['end_ms'] - clean['loop_start_ms']) // 20 - 1
    # 22.0 % measured with the assembly compression (29.5 % with the C one).
    assert clean['cpu_share'] <= 0.25


@pytest.mark.parametrize('flood', FLOODS)
def test_no_tick_is_late_under_a_flood_at_the_radio_s_full_rate(cycles, flood):
    values = cycles[flood]
    kind = flood.split()[0].lower()
    # The flood did arrive: a payload per 340 us for 10 s, far more than the FIFO holds.
    assert values[kind + '_delivered'] + values[kind + '_lost'] >= 29000
    assert values[kind + '_delivered'] > 10000 or kind == 'forged'
    # 11 s of ticks (1 s clean, then 10 s of flood): every one ran, none over 2 ms late.
    assert values['end_ms'] - values['loop_start_ms'] >= 10900
    assert values['ticks'] >= (values['end_ms'] - values['loop_start_ms']) // 20 - 1
    assert values['late_ticks'] == 0
    assert values['late_over_2ms'] == 0
    assert values['late_max'] <= 2 * CPU_HZ // 1000
    assert values['tick_max'] < TICK_CYCLES


def test_a_forged_flood_stops_the_motors_within_a_tick_of_the_fail_safe(cycles):
    values = cycles['forged SYNC flood']
    # The robot was driving on the genuine stream before the flood; the forgeries' MAC
    # failures latched the fail-safe, and the next tick's outputs were zero.
    assert values['moving_ticks'] >= 40
    assert values['failsafe_seen'] == 1 and values['failsafe_trips'] >= 1
    assert values['failsafe_to_zero_ticks'] is not None
    assert values['failsafe_to_zero_ticks'] <= 1
    # The MAC budget held: forgeries beyond it were dropped unchecked, and counted.
    assert values['dropped'] > 1000
    assert values['mac_errors'] <= 2 * values['ticks']


def test_a_trickle_of_forgeries_latches_holds_and_releases_as_section_7_4_says(cycles):
    """
    docs/protocol.md 7.4 on the chip: a trickle of forgeries, far below the MAC budget.

    cycles.c scenario 4: 7 forgeries a second (never 8 within 50 ticks) do not latch the
    fail-safe; 10 a second do; one per 400 ms (fewer than failsafe_resume = 25 commands
    between two failures) holds it, every held command counted in failsafe_held and the
    motors at zero; when the forgeries stop, 25 authentic commands release it and the robot
    drives again.  So a trickle can hold the robot stopped (a denial of service, as
    jamming), never move it, and every attempt is counted.
    """
    values = cycles['forged trickle']
    tick_ms = 20

    def at_ms(tick: int) -> int:
        return values['loop_start_ms'] + tick_ms * tick

    # Below the limit (1..4 s): driven all along, no latch.
    assert values['failsafe_trips'] == 1 and values['failsafe_seen'] == 1
    assert at_ms(values['failsafe_tick']) >= values['trickle_burst_ms']
    assert values['moving_ticks'] >= (values['trickle_burst_ms'] - 1000) // tick_ms
    # The burst latches it, and the motors are at zero from that tick to the release.
    assert at_ms(values['failsafe_tick']) < values['trickle_hold_ms']
    assert values['zero_tick'] - values['failsafe_tick'] <= 1
    assert values['latched_moving'] == 0
    # Held while the trickle lasts (its last forgery at most 400 ms before it stops), let go
    # 25 commands (500 ms) after the last failure; every command held is counted.
    assert values['release_seen'] == 1
    released = at_ms(values['release_tick'])
    assert values['trickle_stop_ms'] - 400 + 500 <= released
    assert released <= values['trickle_stop_ms'] + 500 + 2 * tick_ms
    assert values['latched_ticks'] == values['release_tick'] - values['failsafe_tick']
    assert values['failsafe_held'] >= values['latched_ticks'] - 2
    assert values['released_moving'] == values['ticks'] - values['release_tick']
    # Every forgery was MAC-checked and counted: the budget was never reached.
    assert values['mac_errors'] == values['forged_delivered'] >= 35
    assert values['dropped'] == 0 and values['forged_lost'] == 0
    assert values['late_over_2ms'] == 0 and values['watchdog_stops'] == 0


def test_the_cycles_command_prints_the_table_and_writes_json(
        cycles, tmp_path, capsys, monkeypatch):
    # The command's own part, on the module's simavr run (running all of it again: 20 s).
    monkeypatch.setattr(firmware, 'avr_cycles', lambda: cycles)
    out = tmp_path / 'cycles.json'
    assert firmware.main(['cycles', '--json', str(out)]) == 0
    printed = capsys.readouterr().out
    assert '| clean |' in printed and '| forged SYNC flood |' in printed
    data = json.loads(out.read_text())
    assert data['cpu_hz'] == CPU_HZ and set(data['scenarios']) == set(firmware.SCENARIOS)
    assert data['scenarios'] == json.loads(json.dumps(cycles))


# --------------------------------------------------------------------------------------------
# The firmware's boot and its failures, on the simulated chip (no laptop)
# --------------------------------------------------------------------------------------------

def run_chip(tmp_path: Path, defines: List[str], seconds: float) -> Dict:
    """Build robot_main.c with fault defines, run it for `seconds` of chip time, unpaced."""
    key_file = tmp_path / 'link.key'
    key_file.write_text(KEY.hex() + '\n')
    key_file.chmod(0o600)
    built = firmware.sim_build(str(key_file), tmp_path / 'sim', defines)
    stats = tmp_path / 'sim.json'
    result = subprocess.run([str(built['t3sim']), '--elf', str(built['elf']), '--no-pace',
                             '--duration', repr(seconds), '--stats', str(stats)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return json.loads(stats.read_text())


def test_an_erased_eeprom_on_the_simulated_chip_restarts_the_count_and_its_epoch(tmp_path):
    """
    docs/protocol.md 7.2 and the threat model's row 7b, measured on the simulated chip.

    Four boots of one chip (t3sim --eeprom keeps its EEPROM between runs): new (erased,
    0xFF), then twice more, then after an erase.  The two-slot counter gives 1, 2, 3, then 1
    again.  simavr 1.6's watchdog does not run t3_robot_entropy's interrupt-only mode (at
    most 1 of its 32 samples), so every boot's 8 entropy bytes are the same, and the boot
    after the erase repeats the first boot's epoch: in the simulation the epoch rests on
    the boot count alone.  On a chip the watchdog's RC oscillator supplies the jitter that
    tells the two boots apart (32 of 32 samples); simavr cannot show it.
    """
    key_file = tmp_path / 'link.key'
    key_file.write_text(KEY.hex() + '\n')
    key_file.chmod(0o600)
    built = firmware.sim_build(str(key_file), tmp_path / 'sim')
    eeprom, stats = tmp_path / 'eeprom.bin', tmp_path / 'sim.json'
    boots = []
    for erase in (False, False, False, True):
        if erase:
            eeprom.write_bytes(b'\xff' * 1024)
        result = subprocess.run([str(built['t3sim']), '--elf', str(built['elf']), '--no-pace',
                                 '--duration', '1.6', '--eeprom', str(eeprom),
                                 '--stats', str(stats)], capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 0, result.stderr
        boots.append(json.loads(stats.read_text()))
    assert [b['boot_counts'] for b in boots] == [[1], [2], [3], [1]]
    assert all(b['boots'] == 1 and b['port_errors'] == 0 for b in boots)
    epochs = [b['epochs'][0] for b in boots]
    assert len(set(epochs[:3])) == 3
    assert all(b['entropy_samples'][0] <= 1 for b in boots)      # no jitter in simavr
    assert epochs[3] == epochs[0]
    # The first boot wrote slot 2 only ('B', count 1 LE, CRC): slot 1 stayed erased.
    assert eeprom.read_bytes()[:7] == b'\xff' * 7
    assert eeprom.read_bytes()[7:12] == b'B\x01\x00\x00\x00'


PLANT_ERRORS = [
    (['--F', 'cube', '1', '1', '1'],
     "--F = 'cube' is invalid: const, linear, sin, cos, square or prod"),
    (['--F', 'sin', '1', '4', '1'], "--F = '4' is invalid: indices I and J in 1..3"),
    (['--x0', '0', 'north', '0'], "--x0 = 'north' is invalid: a finite number"),
    (['--d-sin', '1', '2'], "--d-sin = '' is invalid: needs more values"),
    (['--substeps', '0'], "--substeps = '0' is invalid: an integer in 1..1000"),
    (['--substeps', '2.5'], "--substeps = '2.5' is invalid: an integer in 1..1000"),
]


def test_t3sim_and_the_host_robot_share_one_plant_and_its_options(tmp_path):
    """
    firmware/plant/t3plant.c: one unicycle and one option parser for both host programs.

    The options tools/firmware.py plant_args writes are read by both (t3sim then stops at
    the missing --elf, t3robot_host at the missing port), and a bad plant option gets the
    same one-line message from each, but for the program's name.
    """
    key_file = tmp_path / 'link.key'
    key_file.write_text(KEY.hex() + '\n')
    key_file.chmod(0o600)
    programs = {'t3sim': firmware.sim_build(str(key_file), tmp_path / 'sim')['t3sim'],
                't3robot_host': firmware.build(tmp_path / 'host', ['t3robot_host'])[
                    't3robot_host']}
    plant = radio.scenario().plant
    stops = {'t3sim': "--elf = '' is invalid", 't3robot_host': "port = '' is invalid"}
    for name, program in programs.items():
        result = subprocess.run([str(program)] + firmware.plant_args(plant),
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and stops[name] in result.stderr, result.stderr
        for args, message in PLANT_ERRORS:
            result = subprocess.run([str(program)] + args, capture_output=True, text=True,
                                    timeout=60)
            assert result.returncode == 2, result.stderr
            assert result.stderr == '{}: {}\n'.format(name, message)


def test_a_failed_init_halts_the_chip_with_the_motors_off(tmp_path):
    # An 8-byte key: t3_link_init refuses it (and leaves a link that accepts nothing); the
    # firmware then halts before its first tick, motors off, blinking.
    chip = run_chip(tmp_path, ['-DT3_SIM_KEY_LEN=8'], 3.0)
    assert chip['boots'] == chip['boots_motors_off'] == 1
    assert chip['halts'] == chip['halts_motors_off'] == 1
    assert chip['steps'] == chip['parked_periods'] == 0 and chip['crashed'] == 0


def test_the_hardware_watchdog_resets_a_hung_firmware_with_the_motors_off(tmp_path):
    # The firmware hangs in its 50th tick: the watchdog (60 ms) resets the chip, which
    # boots again with the motors off first and runs its ticks again.
    chip = run_chip(tmp_path, ['-DT3_SIM_HANG_AT_TICK=50'], 4.0)
    assert chip['boots'] == chip['boots_motors_off'] == 2 and chip['halts'] == 0
    assert chip['parked_periods'] > 50
    assert chip['step_gap_max_cycles'] > 60 * CPU_HZ // 1000     # the hang, then the boot
    # Every tick on its schedule, within the loop's wake-up latency (a UART interrupt just
    # before the clock's: 100 cycles).  The loop used to sleep when the clock's interrupt came
    # after the poll had read the time: that tick ran 1 ms late (gaps of 336,000 then 304,000).
    assert TICK_CYCLES - 400 <= chip['step_gap_min_cycles'] <= TICK_CYCLES


# --------------------------------------------------------------------------------------------
# The closed loop on the simulated chip
# --------------------------------------------------------------------------------------------

class SimulatedRobot:
    """t3sim with the robot firmware (built now, started on enter); SIGTERM on exit, stats."""

    def __init__(self, directory: Path, plant: List[str]):
        self.key_file = directory / 'link.key'
        self.key_file.write_text(KEY.hex() + '\n')
        self.key_file.chmod(0o600)
        built = firmware.sim_build(str(self.key_file), directory / 'sim')
        self._stats_file = directory / 'sim.json'
        self._stderr = directory / 't3sim.err'     # a file: nobody reads a pipe while it runs
        self._command = [str(built['t3sim']), '--elf', str(built['elf']), '--stats',
                         str(self._stats_file)] + list(plant)
        self.path = ''
        self.stats: Dict = {}

    def __enter__(self) -> 'SimulatedRobot':
        with open(self._stderr, 'w') as err:
            self.proc = subprocess.Popen(self._command, stdout=subprocess.PIPE, stderr=err,
                                         text=True)
        for line in self.proc.stdout:
            if line.startswith('ready '):
                self.path = line.split()[1]
                return self
        raise AssertionError('t3sim did not start: ' + self._stderr.read_text())

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=30) == 0, self._stderr.read_text()
        self.stats = json.loads(self._stats_file.read_text())


class EmulatorProcess:
    """The Python robot_emulator program on a pty (started on enter), as bringup starts it."""

    def __init__(self, directory: Path, scenario_name: str):
        self.key_file = directory / 'link.key'
        self.key_file.write_text(KEY.hex() + '\n')
        self.key_file.chmod(0o600)
        self.path = str(directory / 'robot.tty')
        self._stats_file = directory / 'emulator.json'
        self._stderr = directory / 'emulator.err'
        self._command = [sys.executable, '-m', 't3mpc_ros.cli.robot_emulator', '--pty',
                         self.path, '--key-file', str(self.key_file), '--scenario',
                         scenario_name, '--stats-file', str(self._stats_file)]
        self.stats: Dict = {}

    def __enter__(self) -> 'EmulatorProcess':
        with open(self._stderr, 'w') as err:
            self.proc = subprocess.Popen(self._command, stdout=subprocess.PIPE, stderr=err,
                                         text=True, env=child_env())
        line = self.proc.stdout.readline()
        assert line.startswith('robot_emulator: ready'), line + self._stderr.read_text()
        return self

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=30) == 0, self._stderr.read_text()
        self.stats = json.loads(self._stats_file.read_text())


#: Where the bridge's command frames land in the robot's tick, in both loops: this long
#: before a tick [s].  The phase of the bridge's 50 Hz send timer against the robot's ticks
#: is otherwise chance, and it decides the tick a command acts at: the chip verifies a
#: command (one HMAC-SHA256, 2.8 ms) and reads nothing within T3_ROBOT_GUARD_MS of its
#: tick, so a frame must land 5-6 ms before the tick to act at it (the emulator: 1 ms),
#: and one tick more of delay doubles robot_chaotic's x error (offline, input delay 3 -> 4
#: samples: 0.042 -> 0.085).  10 ms is inside both robots' window with room for the
#: executor's jitter.
LANDING_LEAD = 0.010
#: A command frame's air time at 9600 baud (a NORMAL frame; a SYNC is 2 bytes longer).
COMMAND_AIR = budget.wire_length(protocol.FrameType.COMMAND,
                                 protocol.CommandKind.NORMAL) * 10.0 / 9600


class TickClock:
    """The robot's ticks on this process's monotonic clock, from the odometry's arrivals."""

    def __init__(self, node: Node, period: float):
        self.period = period
        self.arrivals: List[float] = []
        node.create_subscription(Odometry, 'odom', lambda m: self.arrivals.append(
            time.monotonic()), QOS_DATA)

    def phase(self) -> float:
        """
        Return the phase [s, mod period] at which telemetry frames arrive, earliest first.

        A frame arrives its air time (and the bridge's poll, the executor) after its tick;
        the earliest arrivals are the least delayed, so the phase is the 5th percentile of
        the newest 250 arrivals' phases, taken around their circular mean (where the
        latencies bunch, wherever that falls in the period).
        """
        phases = np.mod(np.array(self.arrivals[-250:]), self.period)
        # Rotate so that the bunch does not straddle 0: centre it on its circular mean.
        angle = np.angle(np.mean(np.exp(2j * np.pi * phases / self.period)))
        centre = (angle / (2 * np.pi)) * self.period
        rel = np.mod(phases - centre + self.period / 2, self.period) - self.period / 2
        return float(np.mod(centre + np.percentile(rel, 5), self.period))


def send_timer(bridge: SerialBridgeNode):
    """Return the bridge's 50 Hz send timer (its only timer of that period)."""
    return next(t for t in bridge.timers if t.timer_period_ns == round(SEND_PERIOD * 1e9))


def send_lead(bridge: SerialBridgeNode, ticks: TickClock) -> float:
    """Return how long before a tick the bridge's next command frame lands [s]."""
    tick_phase = ticks.phase() - budget.wire_length(protocol.FrameType.TELEMETRY) * 10.0 / 9600
    send = time.monotonic() + send_timer(bridge).time_until_next_call() * 1e-9
    return float(np.mod(tick_phase - (send + COMMAND_AIR), ticks.period))


def pin_send_phase(spinner, bridge: SerialBridgeNode, ticks: TickClock) -> float:
    """
    Reset the bridge's send timer so that its frames land LANDING_LEAD before a tick.

    :returns: the lead achieved [s] (the timer's next call against the ticks).
    """
    timer = send_timer(bridge)
    period = ticks.period
    for _ in range(5):
        achieved = send_lead(bridge, ticks)
        if abs(achieved - LANDING_LEAD) <= 0.002:
            return achieved
        # Send earlier by (LANDING_LEAD - achieved): reset the timer one period before.
        shift = float(np.mod(LANDING_LEAD - achieved, period))
        send = time.monotonic() + timer.time_until_next_call() * 1e-9
        reset_at = send - shift
        while reset_at < time.monotonic() + 0.005:
            reset_at += period
        spin_until(spinner, lambda: time.monotonic() >= reset_at - 0.003, slice_sec=0.001)
        while time.monotonic() < reset_at:
            pass                          # the last 3 ms on the clock, not the executor
        timer.reset()
        spin_until(spinner, lambda: False, timeout_sec=0.5)
    return send_lead(bridge, ticks)


def closed_loop(directory: Path, robot) -> 'radio.Run':
    """
    Run the radio closed loop of robot_chaotic with ``robot`` on the pty the bridge opens.

    As test_firmware's host_robot_run: reference, estimator, controller and the
    serial_bridge node in this process, with the robot, at real-time priority
    (test_firmware.loop_priority); the send phase pinned (pin_send_phase) before the
    controller starts; clean for radio.CLEAN_SEC after the first driving command, then the
    controller is removed and the robot must stop.

    """
    sc = radio.scenario(40.0)
    params = node_parameters(sc)
    params['controller']['input_timeout'] = radio.CONTROLLER_INPUT_TIMEOUT
    run = radio.Run()
    with loop_priority(), robot, fresh_context() as context:
        spinner = EventsExecutor(context=context)
        bridge = SerialBridgeNode(context=context, parameter_overrides=radio._overrides(
            {'port': robot.path, 'key_file': str(robot.key_file),
             'counter_file': str(directory / 'counter'), 'counter_file_init': True,
             'delay_pose_lead': 1}))
        watcher = Node('avr_robot_probe', context=context)
        ticks = TickClock(watcher, sc.plant.T)
        nodes = [bridge, watcher]
        for topic, into in (('state', run.states), ('reference', run.references)):
            watcher.create_subscription(Vector3Stamped, topic, lambda m, into=into: into.append(
                (radio._seconds(m.header.stamp), m.vector.x, m.vector.y, m.vector.z)), QOS_DATA)
        watcher.create_subscription(TwistStamped, 'cmd_vel', lambda m: run.commands.append(
            (radio._seconds(m.header.stamp), m.twist.linear.x, m.twist.angular.z)), QOS_DATA)
        try:
            for node in nodes:
                spinner.add_node(node)
            # The chip boots (entropy, boot counter) before its first frame; 2 s of frames
            # place its ticks.
            assert spin_until(spinner, lambda: len(ticks.arrivals) > 100, timeout_sec=30.0)
            run.marks['lead'] = pin_send_phase(spinner, bridge, ticks)
            for cls, name in ((EstimatorNode, 'estimator'), (ControllerNode, 'controller'),
                              (ReferenceNode, 'reference')):
                node = cls(context=context, parameter_overrides=radio._overrides(params[name]))
                nodes.append(node)
                spinner.add_node(node)
            assert spin_until(spinner, lambda: any(v != 0.0 for _, v, _ in run.commands))
            run.marks['start'] = next(t for t, v, _ in run.commands if v != 0.0)
            elapsed = radio._now(watcher) - run.marks['start']
            radio._spin_for(spinner, radio.CLEAN_SEC - elapsed)
            reported = bridge.counts['status_frames']
            assert spin_until(spinner, lambda: bridge.counts['status_frames'] >= reported + 4)
            run.bridge['clean'] = bridge.link_stats()
            run.bridge['delay'] = bridge.delay_meter.summary()
            run.marks['lead_end'] = send_lead(bridge, ticks)
            spinner.remove_node(nodes[3])                    # the controller
            run.marks['controller_stopped'] = radio._now(watcher)
            radio._spin_for(spinner, 1.0)
        finally:
            for node in nodes:
                spinner.remove_node(node)
            bridge.on_shutdown()
            run.bridge['stopped'] = bridge.link_stats()
            for node in nodes:
                node.destroy_node()
            spinner.shutdown()
    run.robot = robot.stats
    run.offline = ClosedLoop(sc).run(int(round(
        (run.marks['controller_stopped'] - run.marks['start']) / sc.plant.T)) + 1)
    start = run.marks['start']
    run.measured = run.rmse(start + radio.SETTLE_SEC, start + radio.CLEAN_SEC)
    return run


@pytest.fixture(scope='module')
def chip_run(tmp_path_factory) -> 'radio.Run':
    """Run the closed loop with the simulated chip once for the module."""
    directory = tmp_path_factory.mktemp('avr_robot')
    return closed_loop(directory, SimulatedRobot(
        directory, firmware.plant_args(radio.scenario().plant)))


@pytest.fixture(scope='module')
def emulator_run(tmp_path_factory, chip_run) -> 'radio.Run':
    """Run the same loop with the Python robot_emulator program in the chip's place."""
    directory = tmp_path_factory.mktemp('emulated_robot')
    return closed_loop(directory, EmulatorProcess(directory, 'robot_chaotic'))


def test_the_simulated_chip_closes_the_loop_with_serial_bridge(chip_run):
    robot, clean = chip_run.robot, chip_run.bridge['clean']
    offline = radio._offline_rmse(chip_run, radio.SETTLE_SEC, radio.CLEAN_SEC)
    print('closed-loop RMSE (x, tan theta, y): chip', chip_run.measured.tolist(), 'offline',
          offline.tolist(), 'lead', chip_run.marks['lead'], 'delay', chip_run.bridge['delay'],
          'chip', robot)
    # The loop closed: states all through the clean phase, and the robot drove.
    assert np.all(np.isfinite(chip_run.measured)) and np.all(np.isfinite(offline))
    assert robot['steps'] > 500 and robot['parked_periods'] < robot['steps']
    # One boot, no halt, no crash; every tick 20 ms of the chip's clock apart (within 2 ms:
    # the tick's own bound, whatever the laptop's load did to the byte stream).
    assert robot['boots'] == 1 and robot['halts'] == 0 and robot['crashed'] == 0
    assert robot['port_errors'] == 0 and robot['steps'] > 500
    assert abs(robot['step_gap_max_cycles'] - TICK_CYCLES) <= 2 * CPU_HZ // 1000
    assert abs(robot['step_gap_min_cycles'] - TICK_CYCLES) <= 2 * CPU_HZ // 1000
    # The bridge verified the chip's stream and saw it act on commands, with no watchdog
    # stop while the controller ran, and no MAC failure on the clean pty.
    assert clean['crc_errors'] == clean['malformed'] == 0
    assert clean['telemetry_frames'] > 300 and clean['status_frames'] >= 4
    assert clean['robot_commands_accepted'] > 200
    assert clean['robot_mac_errors'] == 0
    assert clean['robot_watchdog_stops'] == 0
    # The chip's own counters (read from its RAM at the end): one epoch, every command the
    # bridge saw accepted and more, no watchdog stop in the whole run (the STOP frames
    # after the controller are stops, not the watchdog's), nothing forged.  A frame beyond
    # the MAC budget of a tick (2) is dropped and counted: the bridge's shutdown writes its
    # STOP frames (stop_frames, 3) at once, and frames queued in the pty while the chip
    # booted or paused come in close together (1 dropped while the controller ran in one
    # of four runs, 1 after it in another).
    counts = robot['counts']
    assert counts['epochs'] == 1 and counts['watchdog_stops'] == 0
    assert counts['accepted'] >= clean['robot_commands_accepted']
    assert counts['mac_errors'] == counts['failsafe_trips'] == 0
    assert clean['robot_dropped'] <= 2 and counts['dropped'] <= 3
    # Every tick of the chip stepped the body or counted it parked; the rest are the steps
    # the body coasted while this machine did not run the simulation.
    assert robot['loop']['ticks'] >= robot['steps'] - robot['coasted_steps'] + \
        robot['parked_periods']
    # Once the controller was gone the bridge streamed STOP and the chip stood still.
    assert robot['applied'] == [0.0, 0.0] and robot['stops'] >= 1


def test_the_chip_tracks_within_1_5_of_the_emulators_loop(chip_run, emulator_run):
    """
    Issue 19: the chip's closed loop tracks robot_chaotic within 1.5 x of the emulator's.

    RMSE after settling per chained state, both loops with the same harness and the same
    landing lead, one after the other in this test (so on the same machine load).
    """
    chip, emulated = chip_run.measured, emulator_run.measured
    print('closed-loop RMSE after settling (x, tan theta, y): chip', chip.tolist(),
          'emulator', emulated.tolist(), 'leads', [(run.marks['lead'], run.marks['lead_end'])
                                                   for run in (chip_run, emulator_run)],
          'delays', chip_run.bridge['delay']['histogram'],
          emulator_run.bridge['delay']['histogram'])
    assert abs(chip_run.marks['lead'] - LANDING_LEAD) <= 0.003
    assert abs(emulator_run.marks['lead'] - LANDING_LEAD) <= 0.003
    assert np.all(np.isfinite(chip)) and np.all(np.isfinite(emulated))
    assert np.all(chip <= 1.5 * emulated), (chip, emulated)
    assert emulator_run.bridge['clean']['robot_watchdog_stops'] == 0
