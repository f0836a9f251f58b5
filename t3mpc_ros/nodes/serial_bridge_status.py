"""
The serial bridge's link statistics and its /diagnostics status (ROS-free).

:class:`BridgeStatus` is a base of :class:`t3mpc_ros.nodes.serial_bridge.SerialBridgeNode`:
it turns the link's counters, the robot's STATUS pages (``_on_status`` takes each verified
page from the port, :mod:`t3mpc_ros.nodes.serial_bridge_port`, and keeps the rejections
and the noise it reports for ``robot_rejection_hold``) and the delay measurement into the
values and the level of the status:

* ``/diagnostics`` at 1 Hz and at every (dis)connection: status ``<node>: link`` with the
  link statistics (frames and bytes each way, bytes/s against the 960 bytes/s budget, CRC
  failures, sequence gaps, age of the last valid telemetry, reconnections) from both ends:

  - laptop side, the link's counters (link.bridge.BRIDGE_COUNTERS): ``crc_errors``,
    ``malformed``, ``overruns``, ``replays`` (duplicate or old robot frames),
    ``sequence_gaps``, ``frames_lost``, ``resyncs``, ``blocks_verified``,
    ``blocks_unverified`` (a frame of the block lost), ``spoof_detected`` (``bad_seals``:
    a SEAL whose MAC does not fit the block received; ``seq_conflicts``: two different
    frames with one tick), ``pose_implausible``, ``poses_withheld``, ``epochs_adopted``,
    ``epoch_changes``, ``announces_stale``, ``hello_sent``, ``commands_on_input``,
    ``echo_too_old`` (cycles not sent after a stall: the newest pose too old to echo);
  - robot side, the counters of the robot's verified STATUS pages (commands are verified
    there, so a forgery or replay attack is only visible there): ``robot_commands_accepted``,
    ``robot_crc_errors``, ``robot_mac_errors``, ``robot_replays``, ``robot_stale``,
    ``robot_auth_mismatch``, ``robot_unsynced``, ``robot_window_rejects``,
    ``robot_malformed``, ``robot_sequence_gaps``, ``robot_watchdog_stops``,
    ``robot_failsafe_trips``, ``robot_dropped`` (candidates beyond its MAC budget),
    ``robot_overruns``, ``robot_failsafe_held``, ``robot_hello``: totals over the robot's
    epochs (link.RobotCounters;
    -1 before the first page), ``robot_epochs``, ``robot_failsafe``, ``robot_status_age_s``
    and ``robot_rejections_recent`` (MAC failures, replays, stale, plain and beyond-window
    commands and fail-safe trips reported within ``robot_rejection_hold``).

  The level is WARN, the message listing every reason, while the robot reports rejected
  commands (a possible forgery or replay attack; a robot reboot causes a few stale ones),
  while its fail-safe is latched, for ``robot_rejection_hold`` after a detected spoof or an
  implausible pose, while no telemetry block has verified for ``telemetry_auth_timeout``,
  when telemetry is older than ``telemetry_timeout``, when a STATUS page (1-4, each sent
  every 1.6 s) has not verified for ``status_page_timeout`` (someone jams the SEAL that
  carries it: its counters would stay hidden), when the robot reports at least
  ``ROBOT_NOISE_WARN`` unsynced, malformed, CRC-failed or dropped (beyond its MAC budget)
  candidates, or authentic commands held by its fail-safe, within ``robot_rejection_hold``
  (junk or a trickle of forgeries on the channel), when STOP is streamed for stale input,
  before the robot's epoch is adopted, and when the load of either direction is above 80 %
  of the budget over the rate window.  It is ERROR when the port is gone or the command
  counter cannot be persisted (then no command is sent at all).
"""

import collections
import time
from typing import Any, Dict, List, Tuple

from t3mpc_ros import link as protocol
from t3mpc_ros.core.delay import link_status_values
from t3mpc_ros.link import budget, wire
from t3mpc_ros.link.bridge import BRIDGE_COUNTERS

# The link's counters on /diagnostics; not bytes_in, which is the port's count (it includes
# bytes_skipped_at_connect), nor commands_sent (frames_sent is the count written).
_STATS_KEYS = tuple(f for f in BRIDGE_COUNTERS
                    if f not in ('bytes_in', 'commands_sent'))


# Robot-side keys: the STATUS field, published as robot_<key>.
_ROBOT_KEYS = tuple(('commands_accepted' if name == 'accepted' else name, name)
                    for name, _ in wire.STATUS_FIELDS)

# Robot counters that mean someone sent the robot commands it rejected (an attack, a wrong
# key, a replay).  Stale commands are reported apart: a stall of the laptop makes them too.
_REJECTIONS = ('mac_errors', 'replays', 'auth_mismatch', 'window_rejects', 'failsafe_trips')
# Robot counters of junk that costs the link frames without a MAC failure (13 three-byte
# payloads a cycle made genuine NORMAL frames "unsynced"; a flood beyond the MAC budget is
# "dropped"), and of authentic commands a latched fail-safe held.
_NOISE = ('unsynced', 'malformed', 'crc_errors', 'dropped', 'failsafe_held')

#: WARN when the robot reports at least this many of _NOISE within robot_rejection_hold
#: (genuine traffic: a few unsynced frames after an outage, a CRC error per bit flip).
ROBOT_NOISE_WARN = 10


class BridgeStatus:
    """Link statistics and status of the serial bridge (a base class of SerialBridgeNode)."""

    def link_stats(self) -> Dict[str, Any]:
        """
        Return the link statistics (what /diagnostics carries), as a dict.

        Byte rates: ``bytes_*_per_s`` over the last 10 s (since the connection if shorter)
        and ``bytes_*_per_s_mean`` since the last connection, against ``budget_bytes_per_s``
        (baud / 10) and its 80 % ``limit_bytes_per_s``.  Laptop-side decoder counters (the
        robot's stream: crc_errors, malformed, sequence_gaps, frames_lost, ...) accumulate
        over connections; ``robot_*`` are the robot's own counters from its STATUS pages
        (-1 before the first), see the module documentation.
        """
        now = time.monotonic()
        rates = self._load.rates
        stats: Dict[str, Any] = {'port': self.port_name, 'connected': self.connected}
        stats.update(self.counts)
        stats.update({key: self.link.counts[key] for key in _STATS_KEYS})
        totals = self.robot.totals
        stats.update({'robot_' + key: -1 if totals is None else totals[name]
                      for key, name in _ROBOT_KEYS})
        stats['robot_epochs'] = self.robot.epochs
        stats['robot_failsafe'] = self.link.robot_failsafe
        stats['robot_id'] = self.link.robot_id
        for page in range(1, len(wire.STATUS_PAGES) + 1):
            at = self.link.page_verified_at.get(page)
            stats['status_page{}_age_s'.format(page)] = -1.0 if at is None else now - at
        stats['epoch_adopted'] = self.link.epoch is not None
        stats['telemetry_trusted'] = self.link.trusted
        stats['robot_status_age_s'] = (now - self._status_at) if self._status_at is not None \
            else -1.0
        stats['verified_age_s'] = (now - self._verified_at) if self._verified_at is not None \
            else -1.0
        stats['robot_rejections_recent'] = sum(self._recent(now)[0].values())
        since, out0, in0 = self._since_connect
        elapsed = now - since
        stats.update({
            'budget_bytes_per_s': self.budget,
            'limit_bytes_per_s': budget.BUDGET_LIMIT * self.budget,
            'bytes_out_per_s': rates[0], 'bytes_in_per_s': rates[1],
            'load_out_pct': 100.0 * rates[0] / self.budget,
            'load_in_pct': 100.0 * rates[1] / self.budget,
            'bytes_out_per_s_mean': (self.counts['bytes_out'] - out0) / elapsed
            if self.connected and elapsed > 0.0 else 0.0,
            'bytes_in_per_s_mean': (self.counts['bytes_in'] - in0) / elapsed
            if self.connected and elapsed > 0.0 else 0.0,
            'telemetry_age_s': (now - self._telemetry_at) if self._telemetry_at is not None
            else -1.0,
            'command_counter': self.link.counter,
            'sending_stop': self._sent_stop,
            'last_error': self._last_error,
        })
        stats.update(link_status_values(self.delay_meter.summary()))   # delay_* (issue 23)
        return stats

    def _report(self) -> None:
        if not self.context.ok():
            return
        now = time.monotonic()
        if self.connected:
            self._load.sample(now, self.counts['bytes_out'], self.counts['bytes_in'])
        else:
            self._load.reset(now)
        stats = self.link_stats()
        age = stats['telemetry_age_s']
        timeout = self.params.values['telemetry_timeout']
        warnings: List[str] = []
        rejections, alarms = self._recent(now)
        hold = self.params.values['robot_rejection_hold']
        stale = rejections.pop('stale', 0)
        if rejections:
            # First: of all the warnings these are the ones that may mean an attacker.
            warnings.append(
                'the robot rejected {} commands in the last {:g} s ({}): possible forgery '
                'or replay attack'.format(sum(rejections.values()), hold, ', '.join(
                    '{} {}'.format(n, key) for key, n in sorted(rejections.items()))))
        if stale:
            warnings.append('the robot dropped {} stale commands in the last {:g} s (late '
                            'laptop, or a replay after a jam)'.format(stale, hold))
        if alarms.get('spoof_detected'):
            warnings.append('spoofed telemetry detected {} times in the last {:g} s'.format(
                alarms['spoof_detected'], hold))
        if alarms.get('pose_implausible'):
            warnings.append('{} implausible poses in the last {:g} s'.format(
                alarms['pose_implausible'], hold))
        if self.link.robot_failsafe:
            warnings.append('the fail-safe of the robot is latched (repeated MAC failures)')
        noise: Dict[str, int] = collections.Counter()
        for _, item in self._noise:
            noise.update(item)
        if sum(noise.values()) >= ROBOT_NOISE_WARN:
            warnings.append('the robot reports {} in the last {:g} s (junk or forgeries on '
                            'the channel)'.format(', '.join(
                                '{} {}'.format(n, key) for key, n in sorted(noise.items())),
                                hold))
        missing = self._missing_pages(now)
        if missing:
            warnings.append('robot STATUS page {} not verified for {:g} s (a jammed SEAL '
                            'hides its counters)'.format(
                                ', '.join(str(page) for page in missing),
                                self.params.values['status_page_timeout']))
        if self.link.authenticated and self.connected:
            verified = stats['verified_age_s']
            if self.link.epoch is None:
                warnings.append('waiting for the epoch of the robot (HELLO)')
            elif verified < 0.0 or verified > self.params.values['telemetry_auth_timeout']:
                warnings.append('no authenticated telemetry block' + (
                    ' for {:.2f} s'.format(verified) if verified >= 0.0 else ' yet'))
        if age < 0.0 or age > timeout:
            warnings.append('no valid telemetry' + (
                ' for {:.2f} s'.format(age) if age >= 0.0 else ' yet'))
        if self._load.over_budget:
            warnings.append('link load above 80 % of the budget')
        if self._sent_stop:
            warnings.append('command input stale: streaming STOP')
        if not self.connected:
            level, message = 'ERROR', 'port error: {}'.format(self._last_error)
        elif self._persist_error:
            level, message = 'ERROR', '; '.join([self._persist_error] + warnings)
        elif warnings:
            level, message = 'WARN', '; '.join(warnings)
        else:
            level, message = 'OK', 'link up'
        self.diagnostics.publish('link', level, message, stats)

    def _missing_pages(self, now: float) -> List[int]:
        """Return the STATUS pages not verified within status_page_timeout (connected)."""
        timeout = self.params.values['status_page_timeout']
        if not (self.link.authenticated and self.connected and self.link.epoch is not None) \
                or self._connected_at is None:
            return []
        since = self._connected_at
        return [page for page in range(1, len(wire.STATUS_PAGES) + 1)
                if now - max(self.link.page_verified_at.get(page, since), since) > timeout]

    def _on_status(self, page: protocol.StatusPage) -> None:
        """Take a verified page of the robot's counters; remember new rejections."""
        self.counts['status_frames'] += 1
        now = time.monotonic()
        self._status_at = now
        new = self.robot.update(page)
        noise = {key: new[key] for key in _NOISE if new.get(key)}
        if noise:
            self._noise.append((now, noise))
        rejected = {key: new[key] for key in _REJECTIONS + ('stale',) if new.get(key)}
        if rejected:
            self._rejections.append((now, rejected))
            self.throttled.log(
                'robot_rejections', 5.0, 'warning',
                'the robot rejected commands ({}): possible forgery or replay attack'.format(
                    ', '.join('{} {}'.format(n, key) for key, n in rejected.items())))

    def _recent(self, now: float) -> Tuple[Dict[str, int], Dict[str, int]]:
        """Return the rejections and the alarms (by kind) within robot_rejection_hold."""
        hold = self.params.values['robot_rejection_hold']
        while self._rejections and now - self._rejections[0][0] > hold:
            self._rejections.popleft()
        while self._alarms and now - self._alarms[0][0] > hold:
            self._alarms.popleft()
        while self._noise and now - self._noise[0][0] > hold:
            self._noise.popleft()
        rejections: Dict[str, int] = collections.Counter()
        for _, item in self._rejections:
            rejections.update(item)
        return dict(rejections), dict(collections.Counter(kind for _, kind in self._alarms))
