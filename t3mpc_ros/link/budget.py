"""
The link's load budget (docs/protocol.md section 1).

Wire bytes per frame and per cycle, and the byte rates the laptop measures against
80 % of 9600 baud.
"""

from typing import List, Optional

from t3mpc_ros.link.wire import (BLOCK_FRAMES, BUDGET_LIMIT, CMD_BODY, CMD_SYNC_BODY, CommandKind,
                                 CRC_LEN, FrameType, MAC_LEN, ProtocolError, SEAL_BODY, SYNC_EVERY,
                                 TLM_BODY)


def wire_length(frame_type: FrameType, kind: Optional[CommandKind] = None) -> int:
    """
    Bytes one frame occupies on the serial wire: 2 delimiters + COBS(raw).

    :param frame_type: COMMAND (give ``kind``), TELEMETRY or SEAL.
    :param kind: the command layout.
    :returns: the byte count.
    """
    frame_type = FrameType(frame_type)
    if frame_type == FrameType.TELEMETRY:
        raw = TLM_BODY.size + CRC_LEN
    elif frame_type == FrameType.SEAL:
        raw = SEAL_BODY.size + MAC_LEN + CRC_LEN
    elif kind == CommandKind.PLAIN:
        raw = CMD_BODY.size + CRC_LEN
    elif kind == CommandKind.NORMAL:
        raw = CMD_BODY.size + MAC_LEN + CRC_LEN
    elif kind in (CommandKind.SYNC, CommandKind.HELLO):
        raw = CMD_SYNC_BODY.size + MAC_LEN + CRC_LEN
    else:
        raise ProtocolError('wire_length: a COMMAND needs its kind')
    # COBS adds exactly one byte below 254 bytes; the sender writes both delimiters.
    return raw + 1 + 2


def mean_command_bytes(sync_every: int = SYNC_EVERY) -> float:
    """Mean wire bytes per cycle of authenticated commands: one SYNC per sync_every frames."""
    normal = wire_length(FrameType.COMMAND, CommandKind.NORMAL)
    synced = wire_length(FrameType.COMMAND, CommandKind.SYNC)
    return ((sync_every - 1) * normal + synced) / sync_every


def robot_stream_bytes_per_cycle() -> float:
    """Mean wire bytes per cycle of the robot: nine telemetry frames and one SEAL per block."""
    return ((BLOCK_FRAMES - 1) * wire_length(FrameType.TELEMETRY)
            + wire_length(FrameType.SEAL)) / BLOCK_FRAMES


# --------------------------------------------------------------------------------------------
# Link load, as the laptop measures it
# --------------------------------------------------------------------------------------------

class LoadMeter:
    """
    Byte rates each way over a sliding window, and whether the link is above its budget.

    The bridge calls :meth:`poll` at every read of the port and :meth:`sample` at every
    report with its byte counters.  The rates are bytes over the window (up to ``window``
    seconds, the samples' own span).  The budget judgement allows two things that are not
    load: one frame more than the window's duration carries (the frame at its start edge),
    and the bytes that arrived during a stall of the process just before the window start
    (they are read late, so counted in the window; at most a stall's worth at the baud
    rate).

    :param budget: bytes per second of the link (baud / 10).
    :param largest_frame: the largest frame on the wire either way [bytes].
    :param window: longest window [s].
    """

    def __init__(self, budget: float, largest_frame: int, window: float = 10.0):
        self.budget = budget
        self.largest_frame = largest_frame
        self.window = window
        self.rates = (0.0, 0.0)
        self.over_budget = False
        self._samples: List[tuple] = []     # (time, bytes_out, bytes_in, longest poll gap)
        self._last_poll: Optional[float] = None
        self._gap = 0.0

    def reset(self, now: float) -> None:
        """Forget the history (a new connection starts at ``now``)."""
        self._samples = []
        self._last_poll = now
        self._gap = 0.0
        self.rates = (0.0, 0.0)
        self.over_budget = False

    def poll(self, now: float) -> None:
        """Note a read of the port at ``now`` (the gap since the last one may be a stall)."""
        if self._last_poll is not None:
            self._gap = max(self._gap, now - self._last_poll)
        self._last_poll = now

    def sample(self, now: float, bytes_out: int, bytes_in: int) -> None:
        """Add the byte counters at ``now``; update :attr:`rates` and :attr:`over_budget`."""
        self._samples.append((now, bytes_out, bytes_in, self._gap))
        self._gap = 0.0
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window:
            del self._samples[0]
        start, out0, in0, _ = self._samples[0]
        span = now - start
        if span <= 0.5:
            return
        out_bytes, in_bytes = bytes_out - out0, bytes_in - in0
        self.rates = (out_bytes / span, in_bytes / span)
        stall = max(entry[3] for entry in self._samples[1:])
        allowance = self.largest_frame + self.budget * stall
        self.over_budget = max(out_bytes, in_bytes) - allowance > BUDGET_LIMIT * self.budget * span
