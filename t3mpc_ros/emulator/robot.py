r"""
The robot's end of the radio link, emulated on a serial port (``robot_emulator``).

The emulated robot is what the paper's robot is to the laptop: a microcontroller that
receives COMMAND frames (v, omega) over the 9600-baud link, drives a unicycle, and sends a
frame back every 20 ms: TELEMETRY (x, y, theta, v, omega), and at every tenth tick a SEAL
frame that authenticates the nine before it and carries the robot's epoch (ANNOUNCE) or its
link counters (STATUS pages: commands accepted, CRC, MAC, stale and replay rejections,
watchdog stops, fail-safe trips; docs/protocol.md version 2), so the laptop sees what the
robot rejected.  The protocol is :class:`t3mpc_ros.link.RobotLink` (the firmware's
end: a random epoch per boot, commands fresh within 200 ms of robot time, the fail-safe
latch after repeated MAC failures); the emulator drives a
:class:`t3mpc_ros.core.plants.UnicyclePlant` (with the unknown F and d of a scenario), and
behaves as real firmware must:

* bytes are paced at the baud rate in both directions (8N1: 10 bits per byte, 1.04 ms at
  9600 baud): a frame written by the laptop reaches the decoder one byte time per byte
  later, telemetry leaves no faster than the wire allows, and a sender above the budget
  builds a measurable backlog (``rx_backlog_max``);
* commands are applied at the next 20 ms physics step, clamped to the robot's own limits
  (``v_max``, ``omega_max``), then moved at most ``a_max`` T and ``alpha_max`` T from the
  speeds applied over the step before (the drive's acceleration limits, 0 = none: the
  firmware's t3_drive, :class:`t3mpc_ros.core.plants.DriveLimiter`); a stop ramps down at
  them too, unless ``hard_stop``;
* until its first driving (non-STOP) command the robot is parked: the plant is not
  integrated, so the unknown F and d (which in the chained model push even a robot that
  stands still) do not move it before the experiment starts, and d(t) starts at t = 0 with
  the first command (as the lockstep plant holds sample 0 until its subscribers are up);
  telemetry is sent all the same;
* the robot stops on its own when no valid command has arrived for ``command_timeout``
  (default 0.2 s, as ros2_control's cmd_vel_timeout and PX4's offboard failsafe do), at
  once on a STOP frame, and while the link's fail-safe is latched;
* :meth:`RobotEmulator.reboot` restarts the robot's link (a new epoch), as a power cycle of
  its microcontroller would;
* optional fault injection for tests: each frame, in the chosen direction(s), is dropped
  with probability ``drop_rate`` or else gets one random bit flipped with probability
  ``flip_rate`` (seeded, reproducible); and :meth:`RobotEmulator.inject` hands the robot's
  decoder frames as an attacker's radio would (forged, replayed), past the serial leg.

The command line (``robot_emulator``, its options and a pty example) is
:mod:`t3mpc_ros.cli.robot_emulator`.

Pure Python on the core and pyserial: no rclpy.
"""

import collections
import dataclasses
import math
import random
import threading
import time
from typing import Any, Callable, Deque, List, Optional

from t3mpc_ros import link as protocol
from t3mpc_ros.core.plants import DriveLimiter, PlantSettings, UnicyclePlant
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.emulator.settings import EmulatorSettings, EmulatorStats, FaultInjector
from t3mpc_ros.link import budget
from t3mpc_ros.link.wire import BLOCK_FRAMES

# Longest delimiter-free run the command fault injector holds back as one frame; anything
# longer is garbage and is passed on untouched (the decoder's buffer cap deals with it).
_SEGMENT_MAX = 256
# Telemetry frames waiting for the wire at most, besides the one being sent (newest wins).
# At a baud rate that fits the budget (checked at construction) a frame is on the wire
# before the next one is made, so only a stalled process ever queues.
_TX_QUEUE_MAX = 2
# Bytes waiting to cross the wire towards the robot at most (a UART buffer of 1 s at 9600
# baud); beyond it the oldest are lost, as in a real receive buffer overrun.
_RX_BACKLOG_MAX = 1024
# Physics further behind than this (the process was stalled) restarts the step schedule
# instead of integrating a burst of catch-up steps.
_MAX_LAG = 0.5
# --------------------------------------------------------------------------------------------
# The emulated robot
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Command:
    v: float
    omega: float
    stop: bool
    arrival: float      # clock time at which the decoder accepted it [s]


class RobotEmulator:
    """
    The robot's end of the link: decode commands, drive a unicycle, send telemetry at 1/T.

    Call :meth:`poll` often (every millisecond or two; :meth:`run` does, sleeping in
    between): it reads the port, releases received bytes to the decoder at the baud rate,
    runs the physics steps that are due (one per T, on the clock's schedule) and writes
    telemetry bytes as the wire would carry them.  Everything is a function of the clock
    values passed in, so a test can drive it with a fake clock and a fake port.

    :param plant: settings of the unicycle (model must be 'unicycle'; T is the physics and
        telemetry period, x0 the initial pose, F and d the unknown dynamics).
    :param settings: link and robot behaviour.
    :param key: the link key (16..64 bytes), or None together with authenticate=False.
    :param authenticate: accept only authenticated commands (False must be explicit).
    :param epoch_rng: source of the link's epochs (default: the system's random source).
    :param robot_id: the robot's id (0..65535), bound into every MAC of its link.
    :param port: an object with ``read() -> bytes``, ``write(bytes) -> int`` and
        ``close()``, or None (attach one later).
    :param clock: monotonic time source [s].
    :raises SettingsError: on a plant that is not a unicycle or telemetry over the budget.
    :raises t3mpc_ros.link.ProtocolError: on an invalid key / authenticate pair.
    """

    def __init__(self, plant: PlantSettings, settings: EmulatorSettings = EmulatorSettings(),
                 key: Optional[bytes] = None, authenticate: bool = True, port: Any = None,
                 clock: Callable[[], float] = time.monotonic,
                 epoch_rng: Optional[random.Random] = None, robot_id: int = 0):
        if not isinstance(plant, PlantSettings) or plant.model != 'unicycle':
            raise SettingsError('RobotEmulator: plant.model = {!r} is invalid: the emulated '
                                'robot is a unicycle (model: unicycle)'.format(
                                    getattr(plant, 'model', plant)))
        if not isinstance(settings, EmulatorSettings):
            raise SettingsError('RobotEmulator: settings must be an EmulatorSettings')
        # A frame every T: nine telemetry frames and one SEAL per block.
        per_frame = budget.robot_stream_bytes_per_cycle()
        need = per_frame / plant.T
        limit = budget.BUDGET_LIMIT * settings.baud / 10.0
        if need > limit:
            raise SettingsError(
                'RobotEmulator: telemetry every T = {} s needs {:.1f} bytes/s, above 80 % of '
                'the {} baud link ({:.1f} bytes/s); use T >= {:.4f} s or a faster '
                'link'.format(plant.T, need, settings.baud, limit, per_frame / limit))
        self.plant_settings = plant
        self.plant = UnicyclePlant(plant)
        self.T = plant.T
        self._link = protocol.RobotLink(key, authenticate, rng=epoch_rng, robot_id=robot_id)
        self._clock = clock
        self._lock = threading.Lock()
        self._port = port
        self._settings = settings
        self._byte_time = 10.0 / settings.baud
        self._cmd_faults = FaultInjector(0.0, 0.0, 0)
        self._tlm_faults = FaultInjector(0.0, 0.0, 0)
        self._configure_faults(settings)
        self._t0: Optional[float] = None
        self._next_step = 0.0
        self._command: Optional[_Command] = None
        self._applied = (0.0, 0.0)
        self._drive = DriveLimiter(plant.T, settings.a_max, settings.alpha_max, chained=False)
        self._driving = False
        self._parked = True           # until the first driving command (see the module doc)
        self._stop_reason = 'no command'
        self._rx = bytearray()        # received, not yet through the wire model
        self._rx_clock = 0.0          # time the last released byte finished arriving
        self._segment = bytearray()   # partial command frame (fault injection)
        self._tx = bytearray()        # the telemetry frame on the wire (rest of it)
        self._tx_queue: Deque[bytes] = collections.deque()   # frames not started yet
        self._tx_clock = 0.0          # time the last sent byte finished
        self._injected: List[bytes] = []  # frames for the decoder from inject()
        self._counts = dict.fromkeys(
            ('steps', 'parked_periods', 'late_resyncs', 'commands', 'stop_frames', 'limited',
             'stops', 'watchdog_stops', 'telemetry_frames', 'status_frames', 'injected_frames',
             'reboots', 'failsafe_stops',
             'bytes_in', 'bytes_out', 'tx_lost', 'tx_frames_dropped', 'rx_backlog_max',
             'rx_lost', 'port_errors'), 0)
        self._stop_delay = math.nan
        self._stop_at = math.nan
        self._stop_cause = ''
        self._drive_arrival = 0.0     # arrival of the command the robot last drove with
        self._last_port_error = ''

    # -- configuration ---------------------------------------------------------------------
    @property
    def settings(self) -> EmulatorSettings:
        """Return the settings in force."""
        return self._settings

    def _configure_faults(self, settings: EmulatorSettings) -> None:
        """Start fresh fault streams for the settings (counts carry over)."""
        old_cmd, old_tlm = self._cmd_faults, self._tlm_faults
        on_cmd = settings.faults in ('both', 'commands')
        on_tlm = settings.faults in ('both', 'telemetry')
        # Separate, reproducible streams per direction: seed 2s for commands, 2s+1 telemetry.
        self._cmd_faults = FaultInjector(settings.drop_rate if on_cmd else 0.0,
                                         settings.flip_rate if on_cmd else 0.0,
                                         2 * settings.fault_seed)
        self._tlm_faults = FaultInjector(settings.drop_rate if on_tlm else 0.0,
                                         settings.flip_rate if on_tlm else 0.0,
                                         2 * settings.fault_seed + 1)
        for new, old in ((self._cmd_faults, old_cmd), (self._tlm_faults, old_tlm)):
            new.frames, new.dropped, new.flipped = old.frames, old.dropped, old.flipped

    def set_faults(self, drop_rate: float, flip_rate: float, seed: int = 0,
                   faults: str = 'both') -> None:
        """
        Change the fault injection from now on (thread-safe; validated as the settings are).

        :param drop_rate: probability of dropping a frame.
        :param flip_rate: probability of flipping one bit of a frame.
        :param seed: seed of the new fault streams.
        :param faults: 'both', 'commands' or 'telemetry'.
        """
        settings = dataclasses.replace(self._settings, drop_rate=drop_rate,
                                       flip_rate=flip_rate, fault_seed=seed, faults=faults)
        with self._lock:
            self._settings = settings
            self._configure_faults(settings)

    def inject(self, frames: List[bytes]) -> None:
        """
        Hand frames to the robot's decoder at the next poll, as an attacker's radio would.

        They arrive over the air, not through the serial leg: no pacing, no fault injection,
        and never inside a genuine frame (the decoder is fed whole frames only, see
        ``_with_command_faults``).  Thread-safe; for tests of forgery and replay.

        :param frames: wire frames (``00 COBS 00`` each), e.g. forged or recorded commands.
        """
        with self._lock:
            self._injected.extend(bytes(frame) for frame in frames)

    def attach(self, port: Any) -> None:
        """Use ``port`` from the next poll on (thread-safe); pending bytes are discarded."""
        with self._lock:
            self._port = port
            self._rx.clear()
            self._segment.clear()
            self._tx.clear()
            self._tx_queue.clear()

    def detach(self) -> Any:
        """Stop using the port (the robot keeps running); return it, not closed."""
        with self._lock:
            port, self._port = self._port, None
            return port

    # -- statistics --------------------------------------------------------------------------
    @property
    def stats(self) -> EmulatorStats:
        """Return a snapshot of the counters (thread-safe)."""
        with self._lock:
            now = self._clock()
            return EmulatorStats(
                uptime_s=0.0 if self._t0 is None else now - self._t0,
                steps=self._counts['steps'], parked_periods=self._counts['parked_periods'],
                late_resyncs=self._counts['late_resyncs'],
                pose=tuple(float(v) for v in self.plant.state),
                applied=self._applied, stop_reason=self._stop_reason,
                commands=self._counts['commands'], stop_frames=self._counts['stop_frames'],
                limited=self._counts['limited'], drive_limited=self._drive.limited,
                stops=self._counts['stops'],
                watchdog_stops=self._counts['watchdog_stops'],
                last_stop_cause=self._stop_cause, last_stop_delay_s=self._stop_delay,
                last_stop_at=self._stop_at,
                telemetry_frames=self._counts['telemetry_frames'],
                status_frames=self._counts['status_frames'],
                reboots=self._counts['reboots'], failsafe_stops=self._counts['failsafe_stops'],
                injected_frames=self._counts['injected_frames'],
                bytes_in=self._counts['bytes_in'], bytes_out=self._counts['bytes_out'],
                tx_lost=self._counts['tx_lost'],
                tx_frames_dropped=self._counts['tx_frames_dropped'],
                rx_backlog_max=self._counts['rx_backlog_max'], rx_lost=self._counts['rx_lost'],
                port_errors=self._counts['port_errors'],
                last_port_error=self._last_port_error, link=dict(self._link.counts),
                epoch=self._link.epoch, tick=self._link.tick, failsafe=self._link.failsafe,
                command_faults=self._cmd_faults.counts,
                telemetry_faults=self._tlm_faults.counts)

    # -- the loop ----------------------------------------------------------------------------
    def poll(self, now: Optional[float] = None) -> float:
        """
        Do everything that is due at time ``now``: read, receive, step, transmit.

        :param now: clock time [s]; None reads the clock.
        :returns: the clock time of the next scheduled event (a byte to release or send,
            or a physics step); the caller may sleep until then, or less.
        """
        with self._lock:
            if now is None:
                now = self._clock()
            if self._t0 is None:
                self._t0 = now
                self._next_step = now + self.T
                self._send_telemetry(now)      # the pose at t0, before any command
            self._read(now)
            self._release_rx(now)
            self._receive_injected(now)
            self._transmit(now)
            self._physics(now)
            self._transmit(now)
            due = self._next_step
            if self._rx:
                due = min(due, self._rx_clock + self._byte_time)
            if self._tx or self._tx_queue:
                due = min(due, self._tx_clock + self._byte_time)
            return due

    def run(self, stop: threading.Event, max_sleep: float = 0.002,
            sleep: Callable[[float], None] = time.sleep) -> None:
        """
        Poll until ``stop`` is set, sleeping up to ``max_sleep`` [s] between polls.

        The sleep is bounded so that bytes written by the laptop are seen within
        ``max_sleep``; byte release itself follows the baud rate whatever the sleep.
        """
        while not stop.is_set():
            due = self.poll()
            wait = min(max(due - self._clock(), 0.0), max_sleep)
            if wait > 0.0:
                sleep(wait)

    # -- receive -----------------------------------------------------------------------------
    def _port_error(self, err: OSError) -> None:
        self._counts['port_errors'] += 1
        self._last_port_error = str(err)

    def _read(self, now: float) -> None:
        if self._port is None:
            return
        try:
            data = self._port.read()
        except OSError as err:       # serial.SerialException is an OSError
            self._port_error(err)
            return
        if not data:
            return
        self._counts['bytes_in'] += len(data)
        if not self._rx:
            # An idle wire: the first byte starts arriving now.
            self._rx_clock = max(self._rx_clock, now)
        self._rx += data
        if len(self._rx) > _RX_BACKLOG_MAX:
            excess = len(self._rx) - _RX_BACKLOG_MAX
            del self._rx[:excess]
            self._counts['rx_lost'] += excess
        self._counts['rx_backlog_max'] = max(self._counts['rx_backlog_max'], len(self._rx))

    def _release_rx(self, now: float) -> None:
        """Hand the decoder the bytes that have finished crossing the wire by ``now``."""
        if not self._rx:
            return
        count = min(len(self._rx), int((now - self._rx_clock) / self._byte_time + 1e-9))
        if count <= 0:
            return
        chunk = bytes(self._rx[:count])
        del self._rx[:count]
        self._rx_clock += count * self._byte_time
        self._receive(self._with_command_faults(chunk), now)

    def _with_command_faults(self, chunk: bytes) -> bytes:
        """Apply per-frame faults to complete delimited frames; hold back a partial one."""
        injector = self._cmd_faults
        out = bytearray()
        pieces = chunk.split(b'\x00')
        for piece in pieces[:-1]:
            self._segment += piece
            if self._segment:
                out += injector.apply(bytes(self._segment))
                self._segment.clear()
            out += b'\x00'
        self._segment += pieces[-1]
        if len(self._segment) > _SEGMENT_MAX:
            out += self._segment        # garbage, not a frame: pass it on
            self._segment.clear()
        return bytes(out)

    def _receive_injected(self, now: float) -> None:
        """
        Feed the frames of inject() to the decoder.

        Each starts with a delimiter, and the serial path feeds the decoder whole frames only
        (``_with_command_faults`` holds a partial one back), so an injected frame never lands
        inside a genuine one and destroys nothing but itself.
        """
        if not self._injected:
            return
        frames, self._injected = self._injected, []
        self._counts['injected_frames'] += len(frames)
        self._receive(b''.join(frames), now)

    def _receive(self, data: bytes, now: float) -> None:
        for frame in self._link.feed(data):
            self._command = _Command(frame.v, frame.omega, frame.stop, now)
            self._counts['commands'] += 1
            if frame.stop:
                self._counts['stop_frames'] += 1

    def reboot(self) -> None:
        """
        Restart the robot's microcontroller (thread-safe): a new epoch, no command.

        The robot stands where it is (the plant is physical); its link starts over as at a
        boot (tick 0, counters 0, a new random epoch), so commands of the earlier boot are
        never valid again.
        """
        with self._lock:
            self._link.new_epoch()
            self._command = None
            self._counts['reboots'] += 1

    # -- physics -----------------------------------------------------------------------------
    def _physics(self, now: float) -> None:
        if now - self._next_step > _MAX_LAG:
            self._counts['late_resyncs'] += 1
            self._next_step = now
        while self._next_step <= now:
            self._step(self._next_step)
            self._next_step += self.T

    def _step(self, t: float) -> None:
        """One physics step at schedule time t, then its telemetry."""
        settings = self._settings
        command = self._command
        v = omega = 0.0
        if self._link.failsafe:
            reason = 'failsafe'         # the link latched it after repeated MAC failures
            self._command = None        # a released fail-safe waits for a new command
        elif command is None:
            reason = 'no command'
        elif command.stop:
            reason = 'stop frame'
        elif t - command.arrival > settings.command_timeout:
            reason = 'timeout'          # the watchdog, not the laptop, stops the robot
        else:
            reason = ''
            self._drive_arrival = command.arrival
            v = min(max(command.v, -settings.v_max), settings.v_max)
            omega = min(max(command.omega, -settings.omega_max), settings.omega_max)
            if v != command.v or omega != command.omega:
                self._counts['limited'] += 1
        if self._driving and reason:
            self._counts['stops'] += 1
            self._counts['watchdog_stops'] += reason == 'timeout'
            self._counts['failsafe_stops'] += reason == 'failsafe'
            if reason == 'timeout':
                self._link.count('watchdog_stops')
            self._stop_cause = reason
            self._stop_delay = t - self._drive_arrival
            self._stop_at = t
        self._driving = reason == ''
        self._stop_reason = reason
        if reason and settings.hard_stop:
            self._drive.hard_stop()
        v, omega = (float(u) for u in self._drive((v, omega), 0.0))
        self._applied = (v, omega)
        if self._driving:
            self._parked = False
        if self._parked:
            self._counts['parked_periods'] += 1
        else:
            self.plant.step((v, omega))
            self._counts['steps'] += 1
        self._send_telemetry(t)

    # -- transmit ----------------------------------------------------------------------------
    def _send_telemetry(self, t: float) -> None:
        """Queue this period's frame: telemetry, or the SEAL frame when it is due."""
        seal = self._link.tick % BLOCK_FRAMES == 0
        x, y, theta = (float(c) for c in self.plant.state)
        v, omega = self._applied
        wire = self._link.next_frame(x, y, theta, v, omega)
        self._counts['status_frames' if seal else 'telemetry_frames'] += 1
        body = self._tlm_faults.apply(wire[1:-1])
        if not body:
            return
        if not self._tx and not self._tx_queue:
            self._tx_clock = max(self._tx_clock, t)      # an idle wire starts now
        self._tx_queue.append(b'\x00' + body + b'\x00')
        if len(self._tx_queue) > _TX_QUEUE_MAX:
            self._tx_queue.popleft()
            self._counts['tx_frames_dropped'] += 1

    def _transmit(self, now: float) -> None:
        """Write the telemetry bytes whose transmission has ended by ``now``."""
        count = int((now - self._tx_clock) / self._byte_time + 1e-9)
        chunk = bytearray()
        while count > 0 and (self._tx or self._tx_queue):
            if not self._tx:
                self._tx += self._tx_queue.popleft()
            take = min(count, len(self._tx))
            chunk += self._tx[:take]
            del self._tx[:take]
            count -= take
            self._tx_clock += take * self._byte_time
        if not chunk:
            return
        if self._port is None:
            self._counts['tx_lost'] += len(chunk)
            return
        try:
            written = self._port.write(bytes(chunk))
        except OSError as err:
            self._port_error(err)
            written = 0
        self._counts['bytes_out'] += written
        self._counts['tx_lost'] += len(chunk) - written


class EmulatorThread:
    """
    Run a :class:`RobotEmulator` on a background thread (for tests and embedding).

    Use as a context manager, or call :meth:`start` and :meth:`stop`.

    :param emulator: the emulator to run.
    """

    def __init__(self, emulator: RobotEmulator):
        self.emulator = emulator
        self._stop = threading.Event()
        self._thread = threading.Thread(target=emulator.run, args=(self._stop,),
                                        name='robot_emulator', daemon=True)

    def start(self) -> 'EmulatorThread':
        """Start polling."""
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop polling and wait for the thread."""
        self._stop.set()
        self._thread.join(timeout)

    def __enter__(self) -> 'EmulatorThread':
        """Start the thread."""
        return self.start()

    def __exit__(self, *exc) -> bool:
        """Stop the thread."""
        self.stop()
        return False
# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
