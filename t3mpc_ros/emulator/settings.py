"""The emulated robot's settings, its statistics and the fault injector of its link."""

import dataclasses
import math
import numbers
import random
from typing import Any, Dict, Tuple

from t3mpc_ros import link as protocol
from t3mpc_ros.core.settings import fail, require_choice, require_positive, require_range

FAULT_DIRECTIONS = ('both', 'commands', 'telemetry')


@dataclasses.dataclass(frozen=True)
class EmulatorSettings:
    """
    How the emulated robot and its link behave.

    :param baud: serial speed, 8N1 (10 bits per byte on the wire); telemetry at 1/T must stay
        within 80 % of baud / 10 bytes/s (checked by :class:`RobotEmulator`).
    :param command_timeout: the robot stops when the newest accepted command is older than
        this [s]; real firmware uses 0.1-0.25 s.
    :param v_max: the robot's own limit on |v| [m/s], applied on top of the laptop's.
    :param omega_max: the robot's own limit on |omega| [rad/s].
    :param a_max: the drive's limit on |dv/dt| [m/s^2]; 0: none.
    :param alpha_max: the drive's limit on |domega/dt| [rad/s^2]; 0: none.
    :param hard_stop: a stop (STOP frame, timeout, fail-safe) is zero at once instead of a
        ramp down at a_max / alpha_max.
    :param drop_rate: probability that a frame is dropped (fault injection), in [0, 1].
    :param flip_rate: probability that a frame that was not dropped gets one random bit of
        its bytes (between the delimiters) flipped, in [0, 1].
    :param fault_seed: seed of the fault draws (commands and telemetry use separate streams).
    :param faults: which direction the faults act on: 'both', 'commands' (laptop -> robot)
        or 'telemetry' (robot -> laptop).
    """

    baud: int = protocol.BAUD
    command_timeout: float = 0.2
    v_max: float = 1.27
    omega_max: float = 3.175
    a_max: float = 0.0
    alpha_max: float = 0.0
    hard_stop: bool = False
    drop_rate: float = 0.0
    flip_rate: float = 0.0
    fault_seed: int = 0
    faults: str = 'both'

    def __post_init__(self):
        """Validate every field once."""
        if isinstance(self.baud, bool) or not isinstance(self.baud, numbers.Integral) or \
                not 300 <= self.baud <= 4_000_000:
            fail(self, 'baud', self.baud, 'an integer in [300, 4000000]')
        require_range(self, 'command_timeout', self.command_timeout, 0.0, 10.0, low_open=True)
        require_positive(self, 'v_max', self.v_max)
        require_positive(self, 'omega_max', self.omega_max)
        require_range(self, 'a_max', self.a_max, 0.0, 1000.0)
        require_range(self, 'alpha_max', self.alpha_max, 0.0, 1000.0)
        if not isinstance(self.hard_stop, bool):
            fail(self, 'hard_stop', self.hard_stop, 'true or false')
        require_range(self, 'drop_rate', self.drop_rate, 0.0, 1.0)
        require_range(self, 'flip_rate', self.flip_rate, 0.0, 1.0)
        if isinstance(self.fault_seed, bool) or not isinstance(
                self.fault_seed, numbers.Integral) or self.fault_seed < 0:
            fail(self, 'fault_seed', self.fault_seed, 'a non-negative integer')
        require_choice(self, 'faults', self.faults, FAULT_DIRECTIONS)


@dataclasses.dataclass(frozen=True)
class FaultCounts:
    """
    What a :class:`FaultInjector` did.

    :param frames: frames it saw.
    :param dropped: frames it dropped.
    :param flipped: frames it corrupted with one bit flip.
    """

    frames: int = 0
    dropped: int = 0
    flipped: int = 0


@dataclasses.dataclass(frozen=True)
class EmulatorStats:
    """
    A snapshot of the emulator's counters.

    :param uptime_s: seconds since the first poll.
    :param steps: physics steps done (one per T, parked ones excluded).
    :param parked_periods: periods spent parked, before the first driving command.
    :param late_resyncs: times the step schedule was restarted after a stall > 0.5 s.
    :param pose: (x m, y m, theta rad) now.
    :param applied: (v m/s, omega rad/s) applied in the last step.
    :param stop_reason: why the robot stands still ('' while it drives): 'no command',
        'stop frame', 'timeout' or 'failsafe'.
    :param commands: accepted command frames.
    :param stop_frames: accepted command frames with the STOP flag.
    :param limited: steps whose command was clamped to v_max / omega_max.
    :param drive_limited: steps whose speeds the drive's acceleration limits moved.
    :param stops: times the robot went from driving to standing still.
    :param watchdog_stops: those of them the robot made on its own (the newest command
        older than the timeout).
    :param last_stop_cause: the stop_reason of the latest stop ('' if none yet).
    :param last_stop_delay_s: for the latest stop, the time from the arrival of the last
        command it drove with to the physics step that stopped it (NaN if none): below the
        timeout for a STOP frame, in (timeout, timeout + T] for the watchdog.
    :param last_stop_at: clock time of that physics step [s] (NaN if none).
    :param telemetry_frames: telemetry frames produced (before fault injection).
    :param status_frames: SEAL frames produced (before fault injection), one every tenth
        tick.
    :param reboots: calls of :meth:`RobotEmulator.reboot`.
    :param failsafe_stops: times the robot stopped because the link's fail-safe latched.
    :param injected_frames: frames handed to the decoder by :meth:`RobotEmulator.inject`.
    :param bytes_in: bytes read from the port.
    :param bytes_out: bytes written to the port.
    :param tx_lost: telemetry bytes the port would not take (nobody reading, no port).
    :param tx_frames_dropped: telemetry frames dropped unsent because newer ones queued
        behind them (only after a stall of the process: newest wins).
    :param rx_backlog_max: most bytes ever waiting for the wire towards the robot (a sender
        above the budget makes it grow).
    :param rx_lost: received bytes lost because the backlog exceeded 1024 bytes.
    :param port_errors: read/write errors of the port (the emulator keeps running).
    :param link: the robot link's counters in its current epoch
        (:data:`t3mpc_ros.link.robot.ROBOT_COUNTERS`).
    :param epoch: the link's current epoch.
    :param tick: the tick of the link's next frame.
    :param failsafe: whether the link's fail-safe is latched.
    :param command_faults: faults injected on commands.
    :param telemetry_faults: faults injected on telemetry.
    """

    uptime_s: float
    steps: int
    parked_periods: int
    late_resyncs: int
    pose: Tuple[float, float, float]
    applied: Tuple[float, float]
    stop_reason: str
    commands: int
    stop_frames: int
    limited: int
    drive_limited: int
    stops: int
    watchdog_stops: int
    last_stop_cause: str
    last_stop_delay_s: float
    last_stop_at: float
    telemetry_frames: int
    status_frames: int
    reboots: int
    failsafe_stops: int
    injected_frames: int
    bytes_in: int
    bytes_out: int
    tx_lost: int
    tx_frames_dropped: int
    rx_backlog_max: int
    rx_lost: int
    port_errors: int
    last_port_error: str
    link: Dict[str, int]
    epoch: int
    tick: int
    failsafe: bool
    command_faults: FaultCounts
    telemetry_faults: FaultCounts

    def as_dict(self) -> Dict[str, Any]:
        """Return the snapshot as plain JSON-ready data (NaN becomes None)."""
        data = dataclasses.asdict(self)
        for key in ('last_stop_delay_s', 'last_stop_at'):
            if math.isnan(data[key]):
                data[key] = None
        data['pose'] = list(self.pose)
        data['applied'] = list(self.applied)
        return data


class FaultInjector:
    """
    Per-frame faults: drop a frame with ``drop_rate``, else flip one bit with ``flip_rate``.

    A frame here is the bytes between two delimiters (the COBS form).  The flipped bit is
    drawn uniformly among the frame's bits; the delimiters are left alone, so every injected
    fault destroys exactly one frame (the receiver sees a CRC error, or a malformed
    candidate when the flip made a zero byte and split the frame, and a gap in the sequence).

    :param drop_rate: probability of dropping a frame.
    :param flip_rate: probability of flipping one bit of a frame that was not dropped.
    :param seed: seed of the draws.
    """

    def __init__(self, drop_rate: float, flip_rate: float, seed: int):
        self.drop_rate = drop_rate
        self.flip_rate = flip_rate
        self._rng = random.Random(seed)
        self.frames = 0
        self.dropped = 0
        self.flipped = 0

    @property
    def counts(self) -> FaultCounts:
        """Return what was injected so far."""
        return FaultCounts(self.frames, self.dropped, self.flipped)

    def apply(self, frame: bytes) -> bytes:
        """
        Return the frame as it arrives: unchanged, empty (dropped) or with one bit flipped.

        :param frame: the bytes between two delimiters (non-empty).
        """
        self.frames += 1
        # Two draws per frame whatever the rates, so one seed gives one fault pattern.
        drop_draw, flip_draw = self._rng.random(), self._rng.random()
        position = self._rng.randrange(8 * len(frame))
        if drop_draw < self.drop_rate:
            self.dropped += 1
            return b''
        if flip_draw < self.flip_rate:
            self.flipped += 1
            corrupted = bytearray(frame)
            corrupted[position // 8] ^= 1 << (position % 8)
            return bytes(corrupted)
        return frame
