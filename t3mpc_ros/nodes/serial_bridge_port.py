"""
The serial bridge's port: opening it, its failures and reconnection, reading and writing.

:class:`BridgePort` is a base of :class:`t3mpc_ros.nodes.serial_bridge.SerialBridgeNode`
(its behaviour is documented there, under *Sending*, *Receiving* and *Unplug/replug*):

* ``_open`` opens the port (non-blocking: ``timeout`` 0, ``write_timeout`` 0 on devices and
  ptys) and resets the link state for a new connection; ``_failed`` closes it on any
  serial.SerialException / OSError, reports ERROR and schedules the next attempt with
  exponential backoff (``reconnect_min`` doubling up to ``reconnect_max``);
* ``_on_send`` (the 50 Hz timer, or paced to the robot's ticks) skips a cycle while the
  port holds more than ``MAX_BACKLOG`` unsent bytes (``_backlog``), and ``_send`` encodes
  and writes one frame, counting short writes and stopping while the command counter
  cannot be persisted;
* ``_on_poll`` (every ``poll_period``) retries the port when it is due, reads what the port
  holds, feeds the link and hands each verified frame on: telemetry to ``_on_telemetry``
  (the node's publishing), STATUS pages to ``_on_status``
  (:mod:`t3mpc_ros.nodes.serial_bridge_status`).
"""

import time

import serial

from t3mpc_ros import link as protocol
from t3mpc_ros.link import budget
from t3mpc_ros.nodes.params import ParameterError

#: Send period: one command per cycle of the link (50 Hz).
SEND_PERIOD = 1.0 / protocol.RATE_HZ
#: Bytes read per poll at most (a pty or adapter never holds more in normal operation).
READ_MAX = 4096
#: Unsent bytes in the port above which a cycle is skipped (one SYNC frame).  Writes are
#: non-blocking (write_timeout 0): pyserial's timed write raises a timeout after a stall
#: even when every byte went out, and its non-blocking write spins on a full buffer, so
#: the bridge writes only when the port has room and counts short writes.
MAX_BACKLOG = budget.wire_length(protocol.FrameType.COMMAND, protocol.CommandKind.SYNC)


class BridgePort:
    """The port of the serial bridge (a base class of SerialBridgeNode)."""

    def _open(self, startup: bool = False) -> bool:
        """Try to open the port; on success reset the link state (see the module doc)."""
        values = self.params.values
        # Devices and ptys: non-blocking writes (see MAX_BACKLOG).  pyserial's URL handlers
        # read write_timeout their own way (loop:// refuses every write with 0), and their
        # writes do not block on a full device buffer, so they get None.
        write_timeout = None if '://' in self.port_name else 0
        try:
            port = serial.serial_for_url(self.port_name, baudrate=self.baud, timeout=0,
                                         write_timeout=write_timeout, exclusive=True)
        except serial.SerialException as err:
            self._failed(err, opening=True)
            return False
        except ValueError as err:
            # Not a device that is missing but a URL pyserial does not know: bad input.
            if startup:
                raise ParameterError("node '{}': port {!r} is invalid: {}".format(
                    self.get_fully_qualified_name(), self.port_name, err)) from None
            self._failed(err, opening=True)
            return False
        try:
            port.reset_input_buffer()        # bytes from before the connection are stale
        except (serial.SerialException, OSError) as err:
            port.close()
            self._failed(err, opening=True)
            return False
        now = time.monotonic()
        self.port = port
        self._connected_at = now
        self._backoff = values['reconnect_min']
        self._zeros_left = values['zero_frames_after_connect']
        self._reset_commands()
        self._z = None
        self._telemetry_at = None
        self._syncing = True                  # skip to the first delimiter (see _on_poll)
        # The robot may have rebooted meanwhile: learn its epoch again (HELLO / ANNOUNCE).
        self.link.reconnect()
        self.delay_meter.new_clock()
        self._verified_at = None
        self.counts['connections'] += 1
        self._since_connect = (now, self.counts['bytes_out'], self.counts['bytes_in'])
        self._load.reset(now)
        self.get_logger().info('connected to {}'.format(self.port_name))
        if not startup:
            self._report()
        return True

    def _failed(self, err: Exception, opening: bool = False) -> None:
        """Handle a port error: close, report ERROR, schedule a reconnection with backoff."""
        was_open = self.port is not None
        if self.port is not None:
            try:
                self.port.close()
            except (serial.SerialException, OSError):
                pass                          # already gone: the error is reported below
            self.port = None
            self.counts['disconnections'] += 1
        self._last_error = '{}: {}'.format(type(err).__name__, err)
        delay = self._backoff
        self._next_attempt = time.monotonic() + delay
        self._backoff = min(2.0 * self._backoff, self.params.values['reconnect_max'])
        self.throttled.log('port', 5.0, 'error', '{} {}: {}; retrying in {:.2f} s'.format(
            'cannot open' if opening else 'lost', self.port_name, err, delay))
        if was_open:
            self._report()

    @property
    def connected(self) -> bool:
        """Return whether the port is open."""
        return self.port is not None

    # ------------------------------------------------------------------ sending
    def _on_send(self, paced: bool = False) -> None:
        """Send this cycle's frame: from the 50 Hz timer, or paced to the robot's ticks."""
        if self._paced() is not paced:
            return                            # the other scheduler sends now
        self.params.apply_pending()
        if self.port is None:
            return
        if self._backlog() > MAX_BACKLOG:
            self.counts['send_skipped'] += 1
            return
        now = time.monotonic()
        if self._sent_at is not None and now - self._sent_at > 2.5 * SEND_PERIOD:
            # This process stalled: the robot may have dropped our last frames as stale and
            # wait for a SYNC to place the next ones (docs/protocol.md 7.3).
            self.link.resync()
            self.counts['send_stalls'] += 1
        self._sent_at = now
        v, omega, stop, _ = self.command_to_send(now)
        # The STOP frames after a connection count once commands can reach the robot.
        if self._zeros_left > 0 and (self.link.epoch is not None or
                                     not self.link.authenticated):
            self._zeros_left -= 1
        self._send(v, omega, stop)

    def _backlog(self) -> int:
        """Return the bytes the port has not sent yet (0 where the port cannot tell)."""
        try:
            return int(self.port.out_waiting)
        except (NotImplementedError, serial.SerialException, OSError):
            return 0

    def _send(self, v: float, omega: float, stop: bool) -> bool:
        """Encode and write this cycle's frame (if any); return whether one was written."""
        try:
            frame = self.link.command(v, omega, stop=stop, now=time.monotonic())
        except OverflowError as err:
            self._last_error = str(err)
            self.throttled.log('overflow', 10.0, 'fatal', str(err))
            return False
        except OSError as err:
            # The reservation could not be persisted: a counter above the stored mark could
            # be reused after a restart, so nothing is sent (the robot stops on its
            # watchdog) until the file can be written again.
            self.counts['counter_file_errors'] += 1
            if not self._persist_error:
                self._persist_error = 'counter_file {!r} cannot be written ({}): not ' \
                    'sending commands'.format(self._counters.path, err.strerror or err)
                self._report()
            self.throttled.log('counter_file', 5.0, 'error', self._persist_error)
            return False
        if self._persist_error:
            self._persist_error = ''
            self.get_logger().info('counter_file written again: sending commands')
        if frame is None:
            return False                      # no epoch yet: no HELLO this cycle
        written_at = time.monotonic()
        try:
            written = self.port.write(frame)
        except serial.SerialTimeoutException:
            written = 0                       # a URL handler that could not take it now
        except (serial.SerialException, OSError) as err:
            self._failed(err)
            return False
        written = len(frame) if written is None else written
        self.counts['bytes_out'] += written
        if written < len(frame):
            # The frame is cut short; the next frame's leading 0x00 lets the robot recover.
            self.counts['short_writes'] += 1
            return False
        self.counts['frames_sent'] += 1
        if not stop:
            self._carried(written_at)
        if not stop:
            self.delay_meter.sent(written_at, len(frame) * 10.0 / self.baud)
        if stop:
            self.counts['stop_frames_sent'] += 1
        self._sent_stop = stop
        return True

    # ------------------------------------------------------------------ receiving
    def _on_poll(self) -> None:
        self._load.poll(time.monotonic())
        if self._paced():
            tick = self._pace_due(time.monotonic())
            if tick is not None:
                self._paced_tick = tick
                self._on_send(paced=True)
        if self.port is None:
            if time.monotonic() >= self._next_attempt:
                self._open()
            return
        try:
            # At least one byte: with timeout=0 that returns b'' at once when nothing is
            # there, but raises when the device is gone (in_waiting alone may not).
            data = self.port.read(min(max(self.port.in_waiting, 1), READ_MAX))
        except (serial.SerialException, OSError) as err:
            self._failed(err)
            return
        if not data:
            return
        self.counts['bytes_in'] += len(data)
        if self._syncing:
            # The flush at connection time may have cut a frame: start at a delimiter, so
            # that its tail is not counted as a CRC error.  Every frame starts with 0x00,
            # so skipping through the first one loses no complete frame.
            cut = data.find(b'\x00')
            skipped = len(data) if cut < 0 else cut + 1
            self.counts['bytes_skipped_at_connect'] += skipped
            data = data[skipped:]
            self._syncing = cut < 0
        counts = self.link.counts
        before = (counts['spoof_detected'], counts['pose_implausible'],
                  counts['blocks_verified'])
        now = time.monotonic()
        events = self.link.feed(data, now)
        if counts['blocks_verified'] > before[2]:
            self._verified_at = now
        for kind, old in (('spoof_detected', before[0]), ('pose_implausible', before[1])):
            if counts[kind] > old:
                self._alarms.append((now, kind))
                self.throttled.log(
                    kind, 1.0, 'warning',
                    'spoofed telemetry detected (a SEAL that does not fit its block, or two '
                    'frames with one tick): poses withheld until a block verifies'
                    if kind == 'spoof_detected' else
                    'implausible pose (a jump beyond pose_v_max / pose_omega_max) not '
                    'published')
        for event in events:
            if isinstance(event, protocol.TelemetryFrame):
                self._on_telemetry(event)
            else:
                self._on_status(event)
