"""The robot's end of the link (docs/protocol.md section 7): what the firmware implements."""

import collections
import dataclasses
import hmac
import random
from typing import Callable, Deque, Dict, List, Optional

from t3mpc_ros.link.auth import (check_key, command_mac_input, LinkKeys, mac4, telemetry_cipher,
                                 xor)
from t3mpc_ros.link.codec import (announce_payload, CommandWire, FrameReader, seal_frame,
                                  seal_page, status_payload, telemetry_body)
from t3mpc_ros.link.framing import (encode_frame, SeqTracker)
from t3mpc_ros.link.settings import LinkSettings
from t3mpc_ros.link.wire import (BLOCK_FRAMES, CMD_OMEGA_SCALE, CMD_V_SCALE, CommandKind,
                                 COUNTER_MAX, NIBBLE, ProtocolError, require_robot_id, require_u,
                                 STATUS_FIELDS, TICK_LIMIT, VALUES)


#: The robot's link counters: those of :data:`STATUS_FIELDS`, plus what is not on the wire
#: (in the order the C library prints them: pages 1-3, then the rest, ``dropped`` last).
ROBOT_COUNTERS = tuple(name for name, _ in STATUS_FIELDS[:12]) + (
    'bytes_in', 'overruns', 'hello', 'failsafe_held', 'frames_lost', 'largest_gap', 'epochs',
    'dropped')


@dataclasses.dataclass(frozen=True)
class Command:
    """
    A command the robot accepted and acts on.

    :param counter: the verified 32-bit counter (plain: the local extension of seq).
    :param v: linear speed [m/s] (0.0 with STOP).
    :param omega: angular rate [rad/s] (0.0 with STOP).
    :param stop: STOP flag.
    :param echo_tick: the robot tick the laptop echoed (verified; plain: -1).
    :param age_ticks: robot ticks between the echoed tick and the robot's newest frame.
    """

    counter: int
    v: float
    omega: float
    stop: bool
    echo_tick: int
    age_ticks: int


class RobotLink:
    """
    The robot's end of the link: verify commands, produce the telemetry / SEAL stream.

    This is what the firmware implements (docs/protocol.md section 7); the emulator runs it.
    Call :meth:`next_frame` once per period with the pose (it returns a TELEMETRY frame, or
    the block's SEAL frame when due), and :meth:`feed` with received bytes (it returns the
    commands to act on).  :attr:`failsafe` is true while the fail-safe is latched: the robot
    must stand still.

    :param key: link key (16..64 bytes), or None together with authenticate=False.
    :param authenticate: accept only authenticated commands (False must be explicit).
    :param settings: link settings.
    :param epoch: the first epoch (1..2**32-1); None takes one from ``epoch_fn`` or ``rng``.
    :param rng: source of epochs when there is no ``epoch_fn`` (``random.SystemRandom()`` by
        default).
    :param robot_id: this robot's id (0..65535), bound into every MAC.
    :param epoch_fn: ``epoch_fn(sub)`` returns the epoch to start, ``sub`` the number of
        epochs started before it since this link was made (the firmware: :func:`derive_epoch`
        of the EEPROM boot count, ``sub`` and the boot's entropy).
    """

    def __init__(self, key: Optional[bytes], authenticate: bool = True,
                 settings: LinkSettings = LinkSettings(), epoch: Optional[int] = None,
                 rng: Optional[random.Random] = None, robot_id: int = 0,
                 epoch_fn: Optional[Callable[[int], int]] = None):
        key = check_key(key, authenticate, 'RobotLink')
        self._keys = LinkKeys(key) if key is not None else None
        self._key = key
        if not isinstance(settings, LinkSettings):
            raise ProtocolError('RobotLink: settings must be a LinkSettings')
        self.settings = settings
        self.robot_id = require_robot_id(robot_id)
        self._rng = rng if rng is not None else random.SystemRandom()
        self._epoch_fn = epoch_fn
        self._sub = 0                   # epochs started so far (the epoch function's sub)
        self.counts: Dict[str, int] = dict.fromkeys(ROBOT_COUNTERS, 0)
        self._reader = FrameReader(settings.buffer_cap, self.counts)
        self._plain = SeqTracker(settings.seq_window, settings.resync_frames)
        self._macs_left = settings.mac_budget   # restored by next_frame only
        self.new_epoch(epoch)

    # -- epoch ---------------------------------------------------------------------------
    def new_epoch(self, epoch: Optional[int] = None) -> None:
        """
        Start a new epoch: what a boot does (counters from 0, tick 0, no counter accepted).

        :param epoch: the new epoch, or None to take one from the epoch function or draw one
            (never 0).
        """
        if epoch is None:
            if self._epoch_fn is not None:
                epoch = self._epoch_fn(self._sub)
            else:
                epoch = self._rng.randrange(1, COUNTER_MAX + 1)
        self._sub += 1
        self.epoch = require_u('epoch', epoch, 1, COUNTER_MAX)
        epochs = self.counts['epochs'] + 1
        for name in ROBOT_COUNTERS:
            if name != 'bytes_in':
                self.counts[name] = 0
        self.counts['epochs'] = epochs
        self.tick = 0                   # tick of the next frame
        self._last: Optional[int] = None
        self._last_tick = 0
        self._since_accept = 0          # authenticated frames received since the last accept
        self._bad_at_accept = 0         # crc_errors + malformed at the last accept
        self.echo_counter = 0           # highest authentic HELLO / SYNC counter seen
        self._failures: Deque[int] = collections.deque()
        self.failsafe = False
        self._fresh_run = 0
        self._stuck = 0
        self._bodies: List[bytes] = []

    @property
    def last_counter(self) -> Optional[int]:
        """Return the highest command counter accepted in this epoch (None before one)."""
        return self._last

    # -- transmit ------------------------------------------------------------------------
    def next_frame(self, x: float, y: float, theta: float, v: float, omega: float) -> bytes:
        """
        Return the robot's frame for this period: telemetry, or the SEAL when due.

        :raises ProtocolError: on non-finite values (the tick is not used up).
        """
        tick = self.tick
        if tick % BLOCK_FRAMES == 0:
            page = seal_page(tick)
            payload = (announce_payload(self.epoch, tick, self.echo_counter) if page == 0
                       else status_payload(page, self.counts))
            frame = seal_frame(tick, payload, self._bodies, key=self._key, epoch=self.epoch,
                               echo_counter=self.echo_counter, failsafe=self.failsafe,
                               robot_id=self.robot_id)
            self._bodies = []
        else:
            body = telemetry_body(tick & 0xFF, x, y, theta, v, omega)
            if self._keys is not None:
                body = telemetry_cipher(body, self._keys, self.epoch, tick)
            self._bodies.append(body)
            frame = encode_frame(body)
        self._macs_left = self.settings.mac_budget     # a new tick: a new MAC budget
        self.tick += 1
        if self.tick >= TICK_LIMIT:
            self.new_epoch()
        return frame

    def count(self, name: str, increment: int = 1) -> None:
        """Add to one of the robot's counters (e.g. ``watchdog_stops``, kept by the robot)."""
        self.counts[name] += increment

    # -- receive -------------------------------------------------------------------------
    def feed(self, data: bytes) -> List[Command]:
        """Consume received bytes; return the commands to act on, in order."""
        out = []
        # Each frame is judged before the next is parsed (section 7.3 counts the bad
        # candidates received before a command, whatever the chunking: the C library's way).
        for frame in self._reader.frames(data):
            if not isinstance(frame, CommandWire):
                self.counts['malformed'] += 1       # a robot frame on the command input
                continue
            command = self._command(frame)
            if command is not None:
                out.append(command)
        return out

    def _command(self, frame: CommandWire) -> Optional[Command]:
        if (frame.kind == CommandKind.PLAIN) != (self._key is None):
            self.counts['auth_mismatch'] += 1
            return None
        if frame.kind == CommandKind.PLAIN:
            return self._plain_command(frame)
        if frame.kind == CommandKind.HELLO:
            if not self._spend_mac():
                return None
            if self._mac_ok(0, frame.counter, 0, frame):
                self.counts['hello'] += 1
                self.echo_counter = max(self.echo_counter, frame.counter)
            return None
        now = self.tick - 1                  # the robot's newest frame
        echo_tick = now - ((now - frame.echo) & NIBBLE)
        # Candidates that failed the CRC or the layout may have been frames with counters too.
        received = self._since_accept + self.counts['crc_errors'] + self.counts['malformed'] \
            - self._bad_at_accept
        placeable = self._last is not None and \
            now - self._last_tick + received <= self.settings.placement_ticks
        if now < 0 or echo_tick < 0 or now - echo_tick > self.settings.freshness_ticks:
            self._since_accept += 1
            self.counts['stale'] += 1        # no MAC is computed for a stale frame
            return None
        if frame.kind == CommandKind.SYNC:
            counter = frame.counter
        elif not placeable:
            self._since_accept += 1
            self.counts['unsynced'] += 1     # waiting for a SYNC frame; no MAC computed
            return None
        else:
            counter = self._last + ((frame.nibble - self._last) & NIBBLE)
        if counter > COUNTER_MAX:
            self._since_accept += 1          # beyond the counter's range: cannot be placed
            return None
        if not self._spend_mac():
            return None                      # dropped: no state changes, not "received"
        self._since_accept += 1
        if not self._mac_ok(self.epoch, counter, echo_tick, frame):
            return None
        sync = frame.kind == CommandKind.SYNC
        if sync:
            self.echo_counter = max(self.echo_counter, counter)
        if self._last is not None and counter <= self._last:
            self.counts['replays'] += 1
            return self._stuck_sync() if sync else None
        if sync and self._last is not None and counter - self._last > self.settings.sync_window:
            self.counts['window_rejects'] += 1
            return self._stuck_sync()
        if sync:
            self._stuck = 0
        if self._last is not None and counter - self._last > 1:
            self._gap(counter - self._last - 1)
        self._last, self._last_tick, self._since_accept = counter, now, 0
        self._bad_at_accept = self.counts['crc_errors'] + self.counts['malformed']
        self.counts['accepted'] += 1
        if self.failsafe:
            self._fresh_run += 1
            if self._fresh_run < self.settings.failsafe_resume:
                self.counts['failsafe_held'] += 1
                return None
            self.failsafe = False
        v_code, w_code = (0, 0) if frame.stop else VALUES.unpack(
            xor(frame.values, self._keys.command_stream(counter)))
        return Command(counter=counter, v=v_code / CMD_V_SCALE,
                       omega=w_code / CMD_OMEGA_SCALE, stop=frame.stop,
                       echo_tick=echo_tick, age_ticks=now - echo_tick)

    def _spend_mac(self) -> bool:
        """Take one MAC computation from this tick's budget; count a drop when it is spent."""
        if self._macs_left <= 0:
            self.counts['dropped'] += 1
            return False
        self._macs_left -= 1
        return True

    def _plain_command(self, frame: CommandWire) -> Optional[Command]:
        verdict = self._plain.check(frame.nibble)
        if verdict in (SeqTracker.DUPLICATE, SeqTracker.OLD):
            self.counts['replays'] += 1
            return None
        if self._plain.delta > 1:
            self._gap(self._plain.delta - 1)
        self.counts['accepted'] += 1
        return Command(counter=self._plain.extended, v=frame.v_code / CMD_V_SCALE,
                       omega=frame.omega_code / CMD_OMEGA_SCALE, stop=frame.stop,
                       echo_tick=-1, age_ticks=0)

    def _gap(self, skipped: int) -> None:
        self.counts['sequence_gaps'] += 1
        self.counts['frames_lost'] += skipped
        self.counts['largest_gap'] = max(self.counts['largest_gap'], skipped)

    def _mac_ok(self, epoch: int, counter: int, echo_tick: int, frame: CommandWire) -> bool:
        """Check a command MAC (constant time); count a failure towards the fail-safe."""
        expected = mac4(self._key, command_mac_input(self.robot_id, epoch, counter, echo_tick,
                                                     frame.body))
        if hmac.compare_digest(expected, frame.mac):
            return True
        self._mac_failure()
        return False

    def _mac_failure(self) -> None:
        self.counts['mac_errors'] += 1
        now = self.tick - 1
        self._failures.append(now)
        while self._failures and now - self._failures[0] >= self.settings.failsafe_window_ticks:
            self._failures.popleft()
        self._fresh_run = 0
        if not self.failsafe and len(self._failures) >= self.settings.failsafe_limit:
            self.failsafe = True
            self.counts['failsafe_trips'] += 1

    def _stuck_sync(self) -> None:
        """Count an authentic fresh SYNC that was rejected; renew the epoch at the limit."""
        self._stuck += 1
        if self._stuck >= self.settings.stuck_limit:
            self.new_epoch()
        return None
