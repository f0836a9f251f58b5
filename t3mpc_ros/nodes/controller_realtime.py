"""
The controller's real-time answer path: pairing, the preview at the state's time, stops.

:class:`ControllerRealtime` is a base of :class:`t3mpc_ros.nodes.controller.ControllerNode`
(its behaviour is documented there, under *Real time*):

* ``_answer_if_paired``: the waiting state is answered once the estimate carrying its
  stamp (to within ``PAIR_TOLERANCE``) is in;
* ``_preview_at``: the reference at the state's time (+ D T) from the newest preview that
  reaches it, interpolated between its rows (``_interpolate``);
* ``_answer``: the command for the waiting state, or a stop for an old state or a missing
  preview; the state-to-command latency and the deadline misses are counted;
* ``_on_timer`` (at 1/T): the deadline and the watchdog, answering a state whose estimate
  is later than ``estimate_wait`` with the newest estimate;
* ``_stop``: the start-up wait or the watchdog's stop (a ramp down or zero), and
  ``_set_ready`` the latched ``controller_ready``.
"""

import time

import numpy as np
from rclpy.time import Time
from std_msgs.msg import Bool

# [s] an estimate answers the state whose stamp it carries; the layout holds t as float64
# seconds (~0.4 us resolution at today's epoch), so equality is to within this.
PAIR_TOLERANCE = 1e-4


def _interpolate(rows, base, n, frac):
    """
    Return rows base..base+n-1 moved ``frac`` (in [0, 1)) of a row on, linearly.

    Rows past the end of the preview repeat its last row (a preview that is late by more
    than its lead: the horizon's tail is held).
    """
    part = rows[base:base + n + 1]
    if part.shape[0] < n + 1:
        part = np.vstack([part, np.repeat(part[-1:], n + 1 - part.shape[0], axis=0)])
    if not frac:
        return part[:n]
    return part[:n] + frac * (part[1:] - part[:n])


class ControllerRealtime:
    """The real-time answer path of the controller (a base class of ControllerNode)."""

    def _answer_if_paired(self):
        """Answer the waiting state once the estimate carrying its stamp is in."""
        if self.waiting is None:
            return
        t = self.waiting[2]
        for t_est, estimate in reversed(self.estimates):
            if abs(t_est - t) <= PAIR_TOLERANCE:
                self._answer(estimate)
                return

    def _preview_at(self, t):
        """
        Return (r_{t+T..t+nT} (n, 3), inputs (n, 2) or None) from the newest fitting preview.

        The preview of sample k (stamp t_k) holds r at t_k + (i + 1) T, i = 0, 1, ...; a
        state at t needs r at t + j T, j = 1..n: rows s + j - 1 with s = (t - t_k) / T,
        interpolated linearly between neighbouring rows (s is fractional: the plant's clock
        and the reference's grid are independent).  The newest preview with t_k <= t is
        used; None when the state time is past its last row (the reference is more than
        its whole preview late); rows missing at the end are held (``preview_short``).
        """
        for t_k, rows, inputs in reversed(self.previews):
            shift = (t - t_k) / self.T
            if shift < -PAIR_TOLERANCE / self.T:
                continue                   # published ahead: for a later state
            shift = max(shift, 0.0)
            base = int(shift)
            frac = shift - base
            if frac < PAIR_TOLERANCE / self.T:
                frac = 0.0
            if base >= rows.shape[0]:
                return None
            if base + self.n + (frac > 0.0) > rows.shape[0]:
                self.counts['preview_short'] += 1
            return (_interpolate(rows, base, self.n, frac),
                    None if inputs is None else _interpolate(inputs, base, self.n, frac))
        return None

    def _answer(self, estimate):
        """Compute and publish the command for the waiting state (real time)."""
        z, stamp, t, _ = self.waiting
        self.waiting = None
        self._apply_changes()
        if self.watchdog.stale():
            return                       # the deadline timer stops the robot
        age = time.time_ns() - Time.from_msg(stamp).nanoseconds
        if age > self.params.values['input_timeout'] * 1e9:
            # Arrived in time order but late (a backlog behind a stalled process): a command
            # for it would act on where the robot was, not where it is.
            self.counts['old_states'] += 1
            self.counts['deadline_misses'] += 1
            self._stop(stamp, 'state {:.0f} ms old'.format(age * 1e-6))
            return
        preview = self._preview_at(t + self.delay * self.T)
        if preview is None:
            self.counts['preview_gaps'] += 1
            self._stop(stamp, 'no reference preview reaches the state time')
            return
        if self.watchdog_tripped:
            self.get_logger().info('inputs fresh again; control resumes')
            self.watchdog_tripped = False
        self._account_gap(t)
        self._step(z, preview, estimate, stamp)
        self._publish_next(stamp)
        latency = time.time_ns() - Time.from_msg(stamp).nanoseconds
        self.latency.add(latency)
        if latency > self.T * 1e9:
            self.counts['deadline_misses'] += 1
        self.ever_ready = True
        self._set_ready(True)

    def _set_ready(self, ready):
        if self.ready is not ready and self.context.ok() and not self.shut_down:
            self.ready = ready
            self.ready_pub.publish(Bool(data=ready))

    def _on_timer(self):
        """Deadline and watchdog (real time): the commands themselves are event-driven."""
        # The step boundary: apply staged changes here too, so that a change to
        # input_timeout also reaches a controller whose watchdog holds the command.
        self._apply_changes()
        stale = self.watchdog.stale()
        if stale:
            self._stop(self.get_clock().now().to_msg(), 'stale input: ' + ', '.join(stale))
            return
        waiting = self.waiting
        if waiting is not None and self.estimates and \
                time.monotonic() - waiting[3] > self.params.values['estimate_wait']:
            self.counts['late_estimates'] += 1
            self._answer(self.estimates[-1][1])

    def _stop(self, stamp, reason):
        """
        Stop for stale inputs: zero, or a ramp down at the acceleration limits (robot mode).

        Before the controller was first ready this is the start-up wait (zero commands,
        counted as ``startup_stale``); afterwards a watchdog trip (counted, WARN, logged).
        """
        self._set_ready(False)
        self._forget_gaps()
        if not self.ever_ready:
            self.counts['startup_stale'] += 1
            self.last_status = 'waiting for inputs: ' + reason
            self.mpc.reset()
            self._publish(np.zeros(3), np.zeros(2), stamp)
            return
        self.counts['watchdog'] += 1
        ramp = self.model == 'robot' and self.params.values['watchdog_stop'] == 'ramp'
        if not self.watchdog_tripped:
            self.get_logger().warning('watchdog: {}; {}'.format(
                reason, 'ramping down at the acceleration limits' if ramp
                else 'publishing zero commands'))
        self.watchdog_tripped = True
        self.last_status = 'watchdog: ' + reason
        # The stop forgets any manoeuvre: the last step's hard cases no longer hold.
        self.hard_case = dict(self.hard_case, standstill=False, manoeuvre=False,
                              infeasible=False)
        if ramp:
            cmd = self.mpc.ramp_down()
            self._publish(np.append(self.mpc.u_prev, 0.0), cmd, stamp)
            return
        self.mpc.reset()
        self._publish(np.zeros(3), np.zeros(2), stamp)
