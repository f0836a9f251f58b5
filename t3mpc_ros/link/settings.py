"""The link's tunables (docs/protocol.md sections 7-9): both ends use the same values."""

import dataclasses

from t3mpc_ros.core.settings import fail
from t3mpc_ros.link.budget import mean_command_bytes
from t3mpc_ros.link.wire import (BUDGET_BYTES_PER_CYCLE, BUDGET_LIMIT, COUNTER_MAX, COUNTER_WINDOW,
                                 MAX_ENCODED_LEN, NIBBLE)


def _require_int(obj, field: str, value, low: int, high: int) -> None:
    """Fail unless value is an int (not bool) in [low, high]."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        fail(obj, field, value, 'an integer in [{}, {}]'.format(low, high))


@dataclasses.dataclass(frozen=True)
class LinkSettings:
    """
    Tunables of the link; both ends must use the same values (the defaults are the protocol).

    :param freshness_ticks: the robot rejects a command whose echoed tick is older than this
        many of its frames (10: 200 ms); at most 15, the reach of the 4-bit echo.
    :param placement_ticks: the robot places a normal (4-bit counter) command only while
        the ticks since its last accepted command plus the authenticated frames it has
        received since (stale or rejected ones) are at most this many; otherwise the
        bridge may have used more than 15 counters since, and it waits for a SYNC frame.
    :param sync_every: the bridge sends a SYNC frame (full counter) first and then every
        ``sync_every`` frames; >= 12 keeps the mean command load <= 80 % of the budget.
    :param sync_window: a SYNC counter is accepted only within (last, last + sync_window].
    :param stuck_limit: this many authentic, fresh SYNC frames rejected in a row (old or
        beyond the window: the counters of robot and bridge no longer meet) make the robot
        start a new epoch, so that the bridge re-synchronises (only a key holder can cause it).
    :param hello_every: without an epoch the bridge sends a HELLO frame every this many
        cycles (and nothing in between).
    :param echo_window: the bridge adopts an epoch only from an ANNOUNCE that echoes one of
        its last ``echo_window`` counters (100: 2 s).
    :param failsafe_limit: MAC failures within ``failsafe_window_ticks`` that latch the
        robot's fail-safe stop.
    :param failsafe_window_ticks: window of the MAC failure count [robot ticks] (50: 1 s).
    :param failsafe_resume: consecutive accepted commands, with no MAC failure in between,
        that release the fail-safe (25: 0.5 s of the genuine stream).
    :param buffer_cap: bytes a receiver buffers without a delimiter before it discards them.
    :param resync_frames: an unauthenticated sequence re-bases after this many consecutive
        frames outside its window whose numbers follow each other (a restarted sender).
    :param seq_window: forward window of the 8-bit sequences (robot stream, plain commands).
    :param mac_budget: MAC computations (HELLO, SYNC, NORMAL alike) the robot makes per tick
        (between two :meth:`RobotLink.next_frame` calls); a candidate that passes the cheap
        checks when they are spent is dropped unchecked (``dropped``), so a flood of
        forgeries cannot take more of the robot's CPU than this.
    """

    freshness_ticks: int = 10
    placement_ticks: int = 12
    sync_every: int = 16
    sync_window: int = 1 << 16
    stuck_limit: int = 3
    hello_every: int = 2
    echo_window: int = 100
    failsafe_limit: int = 8
    failsafe_window_ticks: int = 50
    failsafe_resume: int = 25
    buffer_cap: int = 64
    resync_frames: int = 4
    seq_window: int = 128
    mac_budget: int = 2

    def __post_init__(self):
        """Validate every field once."""
        _require_int(self, 'freshness_ticks', self.freshness_ticks, 1, NIBBLE)
        _require_int(self, 'placement_ticks', self.placement_ticks, 1, COUNTER_WINDOW - 1)
        _require_int(self, 'sync_every', self.sync_every, 1, COUNTER_WINDOW + 1)
        if mean_command_bytes(self.sync_every) > BUDGET_LIMIT * BUDGET_BYTES_PER_CYCLE:
            fail(self, 'sync_every', self.sync_every,
                 '>= 12 so that the mean command load stays <= 80 % of the budget')
        _require_int(self, 'sync_window', self.sync_window, 1, COUNTER_MAX)
        _require_int(self, 'stuck_limit', self.stuck_limit, 1, 255)
        _require_int(self, 'hello_every', self.hello_every, 2, 1000)
        _require_int(self, 'echo_window', self.echo_window, 1, 255)
        _require_int(self, 'failsafe_limit', self.failsafe_limit, 1, 255)
        _require_int(self, 'failsafe_window_ticks', self.failsafe_window_ticks, 1, 65535)
        _require_int(self, 'failsafe_resume', self.failsafe_resume, 1, 65535)
        _require_int(self, 'buffer_cap', self.buffer_cap, MAX_ENCODED_LEN, 4096)
        _require_int(self, 'resync_frames', self.resync_frames, 1, 255)
        _require_int(self, 'seq_window', self.seq_window, 1, 255)
        _require_int(self, 'mac_budget', self.mac_budget, 1, 16)
