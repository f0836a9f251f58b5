"""
The laptop's end of the link (docs/protocol.md section 8).

Commands out, the robot's stream in.
"""

import dataclasses
import hmac
import math
from typing import Callable, Dict, List, Optional, Tuple, Union

from t3mpc_ros.core.settings import fail
from t3mpc_ros.link.auth import (check_key, LinkKeys, mac4, seal_mac_input, telemetry_cipher)
from t3mpc_ros.link.codec import (command_codes, command_frame, CommandWire, FrameReader,
                                  parse_payload, SealWire, TelemetryFrame)
from t3mpc_ros.link.framing import SeqTracker
from t3mpc_ros.link.settings import LinkSettings
from t3mpc_ros.link.wire import (ANNOUNCE_STRUCT, BLOCK_FRAMES, CommandKind, COUNTER_MAX,
                                 PAGE_STRUCT, ProtocolError, RATE_HZ, require_robot_id, require_u,
                                 STATUS_PAGES)


#: How far ahead of its own counter the laptop looks for an authentic ANNOUNCE echo (blocks of
#: 256 counters: 64 x 256 = 16384, 5.5 min of commands): a counter file rolled back by up to
#: that much is recovered from the robot's announced high-water mark.
ROLLBACK_SEARCH = 64
#: Counters skipped beyond such an echo: the counters the earlier process may have used after
#: the robot's last authentic HELLO / SYNC (one reservation of the counter file, 60 s).
ROLLBACK_MARGIN = 3000

#: The laptop end's counters (BridgeLink.counts).
BRIDGE_COUNTERS = (
    'bytes_in', 'crc_errors', 'malformed', 'overruns', 'telemetry_frames', 'seal_frames',
    'replays', 'sequence_gaps', 'frames_lost', 'resyncs', 'commands_on_input',
    'blocks_verified', 'blocks_unverified', 'spoof_detected', 'seq_conflicts', 'bad_seals',
    'pose_implausible', 'poses_withheld', 'epochs_adopted', 'epoch_changes',
    'announces_stale', 'hello_sent', 'commands_sent', 'echo_too_old', 'echo_bounded',
    'poses_ahead', 'counter_recoveries')


@dataclasses.dataclass(frozen=True)
class PoseLimits:
    """
    The plausibility check of poses: the largest motion between two frames.

    :param v_max: a position may move by at most v_max x (ticks between the frames) x period,
        plus 2 mm of quantisation [m/s].
    :param omega_max: the heading likewise [rad/s] (plus 2 mrad).
    :param period: robot tick period [s].
    """

    v_max: float = 1.27
    omega_max: float = 3.175
    period: float = 1.0 / RATE_HZ

    def __post_init__(self):
        """Validate the limits."""
        for name in ('v_max', 'omega_max', 'period'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0.0):
                fail(self, name, value, 'a finite number > 0')

    def plausible(self, previous: TelemetryFrame, ticks: int, pose: TelemetryFrame) -> bool:
        """Return whether ``pose``, ``ticks`` after ``previous``, is physically reachable."""
        span = max(ticks, 1) * self.period
        jump = math.hypot(pose.x - previous.x, pose.y - previous.y)
        turn = abs(math.remainder(pose.theta - previous.theta, 2.0 * math.pi))
        return jump <= self.v_max * span + 0.002 and turn <= self.omega_max * span + 0.002


@dataclasses.dataclass(frozen=True)
class StatusPage:
    """
    A verified STATUS page of the robot (its counters in this epoch, as sent: wrapped).

    :param epoch: the epoch the counts belong to.
    :param page: 1, 2 or 3.
    :param values: counter name -> value modulo 2**width.
    :param failsafe: the robot's fail-safe was latched when it sent it.
    """

    epoch: int
    page: int
    values: Dict[str, int]
    failsafe: bool


RobotEvent = Union[TelemetryFrame, StatusPage]

#: Ticks after the last verified tick within which a telemetry frame is published before
#: its block's SEAL verifies: two blocks, so that one lost SEAL costs no pose (8.0).
UNVERIFIED_SPAN = 2 * BLOCK_FRAMES


class BridgeLink:
    """
    The laptop's end of the link: produce commands, verify the robot's stream.

    Call :meth:`command` once per send period (it returns the frame to write, or None when
    nothing is to be sent this cycle) and :meth:`feed` with received bytes (it returns the
    poses to publish and the verified STATUS pages).  Without an epoch (at start, after a
    robot reboot) it sends HELLO frames until an authenticated, fresh ANNOUNCE arrives.

    :param key: link key, or None together with authenticate=False.
    :param authenticate: False must be explicit.
    :param settings: link settings (the robot's).
    :param counter_start: every counter <= this may have been used with the key.
    :param before_use: called with a counter before it is used (persist a reservation; an
        exception stops the frame and propagates, the counter stays unused).
    :param limits: the pose plausibility limits.
    """

    def __init__(self, key: Optional[bytes], authenticate: bool = True,
                 settings: LinkSettings = LinkSettings(), counter_start: int = 0,
                 before_use: Optional[Callable[[int], None]] = None,
                 limits: PoseLimits = PoseLimits(), robot_id: int = 0):
        self._key = check_key(key, authenticate, 'BridgeLink')
        self._keys = LinkKeys(self._key) if self._key is not None else None
        self.robot_id = require_robot_id(robot_id)
        if not isinstance(settings, LinkSettings):
            raise ProtocolError('BridgeLink: settings must be a LinkSettings')
        self.settings = settings
        self.counter = require_u('counter_start', counter_start, 0, COUNTER_MAX - 1)
        self._before_use = before_use
        self.limits = limits
        self.counts: Dict[str, int] = dict.fromkeys(BRIDGE_COUNTERS, 0)
        self._reader = FrameReader(settings.buffer_cap, self.counts)
        self.epoch: Optional[int] = None
        self._cycle = 0                 # cycles since the epoch was set or lost
        self._tracker = SeqTracker(settings.seq_window, settings.resync_frames)
        self._offset: Optional[int] = None    # full tick = extended + offset (once known)
        self._bodies: Dict[int, bytes] = {}   # extended index -> telemetry body
        self._latest: Optional[int] = None    # extended index of the newest robot frame
        self._latest_at: Optional[float] = None  # caller's clock when it arrived [s]
        self.trusted = True             # False from a detected spoof to the next verified block
        # Plausibility base: (extended index or None after a resync, pose, laptop cycle).
        self._reference: Optional[Tuple[Optional[int], TelemetryFrame, int]] = None
        self.robot_failsafe = False
        # The invariant (docs/protocol.md 8.0): what the laptop echoes is bounded by the last
        # *verified* tick plus the periods its own clock counted since.
        self._cycles = 0                        # command() calls, the laptop's own clock
        self._now: Optional[float] = None       # newest caller's clock [s]
        self._verified_tick: Optional[int] = None
        self._verified_cycle = 0
        self._verified_at: Optional[float] = None
        #: Laptop clock [s] of the last verified STATUS page, per page (1..4).
        self.page_verified_at: Dict[int, float] = {}

    # -- state ---------------------------------------------------------------------------
    @property
    def authenticated(self) -> bool:
        """Return whether the link runs with a key."""
        return self._key is not None

    def _tick_bound(self) -> Optional[int]:
        """Return the highest robot tick the laptop's clock allows since the last verification."""
        if self._verified_tick is None:
            return None
        elapsed = self._cycles - self._verified_cycle
        if self._now is not None and self._verified_at is not None:
            elapsed = max(elapsed, int((self._now - self._verified_at) / self.limits.period))
        return self._verified_tick + elapsed + 1

    @property
    def latest_tick(self) -> Optional[int]:
        """
        Return the full tick of the newest robot frame (None until the tick is known).

        Authenticated link: at most the last verified tick plus the periods counted by the
        laptop (its :meth:`command` calls, or the ``now`` clock) since, plus one, so that
        CRC-only frames cannot move the echo ahead (pre-play).
        """
        if self._offset is None or self._latest is None:
            return None
        tick = self._latest + self._offset
        if self._key is None:
            return tick
        bound = self._tick_bound()
        if bound is None:
            return None
        return min(tick, bound)

    def lose_epoch(self) -> None:
        """Forget the epoch (a new connection, or a robot that announced another one)."""
        self.epoch = None
        self._cycle = 0

    def resync(self) -> None:
        """Make the next command a SYNC frame (after a stall of the sender, for instance)."""
        if self.epoch is not None:
            self._cycle = 0

    def reconnect(self) -> None:
        """
        Start over on a new connection: no epoch, no tick, an empty receive buffer.

        The counter and the counts carry on (the counter never goes back for a key).
        """
        self.lose_epoch()
        self._reader = FrameReader(self.settings.buffer_cap, self.counts)
        self._tracker = SeqTracker(self.settings.seq_window, self.settings.resync_frames)
        self._offset = None
        self._bodies.clear()
        self._latest = None
        self._latest_at = None
        self._reference = None
        self.trusted = True
        self.robot_failsafe = False
        self._verified_tick = None
        self._verified_at = None

    # -- commands ------------------------------------------------------------------------
    def command(self, v: float, omega: float, stop: bool = False,
                now: Optional[float] = None) -> Optional[bytes]:
        """
        Return the frame to send this cycle (None: nothing to send).

        Without an epoch: a HELLO every ``hello_every`` cycles.  With one: a NORMAL frame,
        or a SYNC frame first and every ``sync_every`` frames, echoing the newest robot tick.

        With ``now`` (the clock :meth:`feed` was given), nothing is sent while the newest robot
        frame is more than ``freshness_ticks`` periods old (counted as ``echo_too_old``): the
        robot would reject such a command as stale, and once the echo is 16 or more ticks old
        its 4 bits alias to a recent tick, which the robot verifies with the wrong tick and
        counts as a MAC failure (a stall of this process would push the robot towards its
        fail-safe).  The robot's watchdog stops it meanwhile.

        :raises ProtocolError: on non-finite values (no counter is used).
        :raises OverflowError: when the 32-bit counter is exhausted (rotate the key).
        :raises OSError: from ``before_use`` (the counter could not be persisted).
        """
        command_codes(v, omega, stop)       # validate before using up anything
        if now is not None:
            self._now = now
        self._cycles += 1
        cycle = self._cycle
        self._cycle += 1
        if self._key is None:
            return self._send(CommandKind.PLAIN, v, omega, stop)
        if self.epoch is None or self.latest_tick is None:
            if cycle % self.settings.hello_every:
                return None
            self.counts['hello_sent'] += 1
            return self._send(CommandKind.HELLO, 0.0, 0.0, True)
        if now is not None and self._latest_at is not None and \
                now - self._latest_at > self.settings.freshness_ticks * self.limits.period:
            self.counts['echo_too_old'] += 1
            self._cycle = 0          # the next frame is a SYNC: the robot may need one to place
            return None
        if self._latest + self._offset > self.latest_tick:
            self.counts['echo_bounded'] += 1  # newer frames than the clock allows: not echoed
        kind = CommandKind.SYNC if cycle % self.settings.sync_every == 0 else CommandKind.NORMAL
        return self._send(kind, v, omega, stop)

    def _send(self, kind: CommandKind, v: float, omega: float, stop: bool) -> bytes:
        if self.counter >= COUNTER_MAX:
            raise OverflowError('BridgeLink: 32-bit counter exhausted; rotate the key')
        counter = self.counter + 1
        if self._before_use is not None:
            self._before_use(counter)
        frame = command_frame(kind, v, omega, counter=counter, key=self._keys,
                              epoch=self.epoch or 0, echo_tick=self.latest_tick or 0,
                              stop=stop, robot_id=self.robot_id)
        self.counter = counter
        self.counts['commands_sent'] += 1
        return frame

    # -- the robot's stream --------------------------------------------------------------
    def feed(self, data: bytes, now: Optional[float] = None) -> List[RobotEvent]:
        """
        Consume received bytes; return poses to publish and verified STATUS pages.

        :param now: the caller's clock [s] (monotonic), for the echo age in :meth:`command`.
        """
        out: List[RobotEvent] = []
        if now is not None:
            self._now = now
        latest = self._latest
        for frame in self._reader.feed(data):
            if isinstance(frame, CommandWire):
                self.counts['commands_on_input'] += 1    # e.g. an echoing loop://
                continue
            event = self._robot_frame(frame)
            if event is not None:
                out.append(event)
        if now is not None and self._latest != latest:
            self._latest_at = now
        return out

    def _robot_frame(self, frame) -> Optional[RobotEvent]:
        verdict = self._tracker.check(frame.seq)
        if verdict == SeqTracker.DUPLICATE:
            previous = self._bodies.get(self._tracker.extended)
            if isinstance(frame, TelemetryFrame) and previous is not None \
                    and previous != frame.body:
                # Two different frames with one tick: someone else transmits.
                self.counts['seq_conflicts'] += 1
                self._spoof()
            else:
                self.counts['replays'] += 1
            return None
        if verdict == SeqTracker.OLD:
            self.counts['replays'] += 1
            return None
        if verdict == SeqTracker.RESYNC:
            self.counts['resyncs'] += 1
            self._offset = None              # the tick must be learned again (fresh ANNOUNCE)
            self._bodies.clear()
            if self._reference is not None:
                # Kept (a resync must not open the door to a teleport), but its index is
                # meaningless now: the distance is bounded by the laptop's clock instead.
                self._reference = (None,) + self._reference[1:]
        elif self._tracker.delta > 1:
            self.counts['sequence_gaps'] += 1
            self.counts['frames_lost'] += self._tracker.delta - 1
        index = self._tracker.extended
        self._latest = index
        for old in [k for k in self._bodies if k < index - 2 * BLOCK_FRAMES]:
            del self._bodies[old]
        if isinstance(frame, TelemetryFrame):
            self._bodies[index] = frame.body
            return self._telemetry(frame, index)
        self.counts['seal_frames'] += 1
        return self._seal(frame, index)

    def _decrypted(self, body: bytes, index: int) -> Optional[TelemetryFrame]:
        """Return the pose of a stored body (decrypted with its full tick), None if unknown."""
        if self._keys is None:
            frame = parse_payload(body)
        elif self._offset is None or self.epoch is None:
            return None                      # without the tick the pose cannot be read
        else:
            frame = parse_payload(telemetry_cipher(body, self._keys, self.epoch,
                                                   index + self._offset))
        if not isinstance(frame, TelemetryFrame):
            return None
        return dataclasses.replace(frame, body=body)

    def _telemetry(self, wire: TelemetryFrame, index: int) -> Optional[TelemetryFrame]:
        self.counts['telemetry_frames'] += 1
        if not self.trusted:
            self.counts['poses_withheld'] += 1
            return None
        frame = self._decrypted(wire.body, index)
        if frame is None:
            self.counts['poses_withheld'] += 1
            return None
        if self._key is not None and (self._verified_tick is None or index + self._offset
                                      - self._verified_tick > UNVERIFIED_SPAN):
            # A CRC-only frame is published before its SEAL only close behind a verified
            # one: the plausibility bound grows with the ticks since the last accepted pose,
            # and after a long jam it is wide enough for a forged frame's noise to pass.
            self.counts['poses_withheld'] += 1
            return None
        bound = self._tick_bound()
        if self._key is not None and (bound is None or index + self._offset > bound):
            self.counts['poses_ahead'] += 1     # a tick the laptop's clock does not allow yet
            return None
        if self._reference is not None and not frame.saturated:
            ref_index, ref_frame, ref_cycle = self._reference
            # After a resync the index distance is unknown: the laptop's clock bounds it.
            ticks = index - ref_index if ref_index is not None else \
                self._cycles - ref_cycle + 1
            if not self.limits.plausible(ref_frame, ticks, frame):
                self.counts['pose_implausible'] += 1
                return None
        if not frame.saturated:
            self._reference = (index, frame, self._cycles)
        tick = index + self._offset if self._offset is not None else 0
        return dataclasses.replace(frame, tick=tick)

    def _spoof(self) -> None:
        self.counts['spoof_detected'] += 1
        self.trusted = False

    def _seal(self, seal: SealWire, index: int) -> Optional[StatusPage]:
        self.robot_failsafe = seal.failsafe
        bodies = [self._bodies.get(k) for k in range(index - BLOCK_FRAMES + 1, index)]
        complete = all(body is not None for body in bodies)
        if seal.page == 0:
            return self._announce(seal, index, bodies if complete else None)
        if self.epoch is None or self._offset is None or not complete:
            self.counts['blocks_unverified'] += 1
            return None
        tick = index + self._offset
        if self._key is not None and not self._seal_ok(seal, self.epoch, tick, bodies, None):
            self.counts['bad_seals'] += 1
            self._spoof()
            return None
        self._verified(index)
        if self._now is not None:
            self.page_verified_at[seal.page] = self._now
        page = STATUS_PAGES[seal.page - 1]
        values = PAGE_STRUCT.unpack(seal.payload)
        return StatusPage(epoch=self.epoch, page=seal.page, failsafe=seal.failsafe,
                          values={name: ~value & ((1 << width) - 1)
                                  for (name, width), value in zip(page, values)})

    def _seal_ok(self, seal: SealWire, epoch: int, tick: int, bodies: List[bytes],
                 echo_counter: Optional[int]) -> bool:
        message = seal_mac_input(self.robot_id, epoch, tick, bodies, seal.body, echo_counter)
        return hmac.compare_digest(mac4(self._key, message), seal.mac)

    def _announce(self, seal: SealWire, index: int,
                  bodies: Optional[List[bytes]]) -> None:
        epoch, tick_hi, echo = ANNOUNCE_STRUCT.unpack(seal.payload)
        tick = tick_hi << 8 | seal.seq
        if tick == 0:
            bodies = []
        if bodies is None or epoch == 0 or tick % BLOCK_FRAMES:
            self.counts['blocks_unverified'] += 1
            return None
        fresh = False
        if self._key is None:
            fresh = True
        else:
            # The echo is the robot's highest authentic HELLO / SYNC counter; its full value
            # is in the MAC.  Candidates: the most recent of our counters with that low byte,
            # then up to 7 x 256 older ones (an old echo after a long outage is authentic
            # but not fresh: no adoption, and no false alarm).
            newest = self.counter - ((self.counter - echo) & 0xFF)
            match = next((c for c in (newest - 256 * j for j in range(8))
                          if c >= 0 and self._seal_ok(seal, epoch, tick, bodies, c)), None)
            if match is None:
                # An authentic echo *ahead* of our counter: the robot saw counters of ours
                # that this process does not know, so the counter file was rolled back.
                match = next((c for c in (newest + 256 * j
                                          for j in range(1, ROLLBACK_SEARCH + 1))
                              if c <= COUNTER_MAX and
                              self._seal_ok(seal, epoch, tick, bodies, c)), None)
                if match is not None:
                    self._recover_counter(match)
                    return None
            if match is None:
                self.counts['bad_seals'] += 1
                self._spoof()
                return None
            fresh = match >= 1 and self.counter - match < self.settings.echo_window
        if epoch == self.epoch and self._offset is None and not (
                fresh and (self._verified_tick is None or tick > self._verified_tick)):
            # After a resync only a fresh ANNOUNCE, newer than the last verified tick, sets
            # the tick again: a recorded block of this boot replayed after a forced resync
            # echoes an old counter (same-boot replay).
            self.counts['announces_stale'] += 1
            return None
        if epoch == self.epoch:
            if self._offset is not None and self._offset != tick - index:
                # An authentic ANNOUNCE of this epoch at another tick: a recorded block
                # played back ahead of the genuine frames.
                self.counts['bad_seals'] += 1
                self._spoof()
                return None
            self._offset = tick - index
        elif fresh:
            self.epoch = epoch
            self._offset = tick - index
            self._cycle = 0                   # the next command is a SYNC frame
            self.counts['epochs_adopted'] += 1
        else:
            self.counts['announces_stale'] += 1
            if self.epoch is not None:
                # The robot runs another epoch (a reboot), or this is a recorded ANNOUNCE:
                # ask with HELLO frames; only a fresh ANNOUNCE sets the epoch again.
                self.counts['epoch_changes'] += 1
                self.lose_epoch()
            return None
        self._verified(index)
        return None

    def _recover_counter(self, seen: int) -> None:
        """
        Move the counter past ``seen``, an authentic echo ahead of it (a rolled-back file).

        The counter goes to ``seen + ROLLBACK_MARGIN`` (persisted through ``before_use``
        first) and the epoch is dropped: HELLO frames with the new counter make the robot's
        next ANNOUNCE fresh again, within a few hundred ms instead of (seen - counter) / 25 s.
        """
        target = min(seen + ROLLBACK_MARGIN, COUNTER_MAX - 1)
        if self._before_use is not None:
            self._before_use(target)
        self.counter = target
        self.counts['counter_recoveries'] += 1
        self.lose_epoch()

    def _verified(self, index: int) -> None:
        self.counts['blocks_verified'] += 1
        self.trusted = True
        self._verified_tick = index + self._offset
        self._verified_cycle = self._cycles
        self._verified_at = self._now
        last = self._bodies.get(index - 1)
        if last is not None:
            frame = self._decrypted(last, index - 1)
            if frame is not None and not frame.saturated:
                self._reference = (index - 1, frame, self._cycles)   # verified: the new base
