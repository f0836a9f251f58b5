"""
The input delay of the robot-mode MPC: the commands in flight, and the samples without a state.

:class:`DelayCompensation` is a base of :class:`t3mpc_ros.core.mpc.robot.RobotMPC`, whose
module documents the compensation (*Input delay*).  It has no constructor of its own:
RobotMPC's sets ``settings``, ``delay``, ``_inflight`` and the plan.

Samples without a state (issue 23).  Over the radio every tenth telemetry frame is a SEAL
(the block's MAC, docs/protocol.md), which carries no pose, so nothing answers that sample
and the robot keeps the command it has.  Measured offline (``plant.state_gap_period``: 10,
robot scenarios, 20 s, RMSE after settling) that held command alone costs robot_chaotic x1
1.32 x and robot_perturbed x3 1.86 x of the loop with a state at every sample, and
robot_feasible's x2 goes from 0.0009 to 0.016, whatever the delay and its compensation: a
plan's first move held over two samples is not the plan.  The plan already has the move
for that sample: :meth:`planned_next` returns it (the second move of the last plan, at the
state the plan predicts for it, within the same limits as a first move), the caller sends
it for the sample without a state, and :meth:`hold` records what the robot applied over
that sample, so that the commands in flight, the limits and the warm start stay in step.
"""

from collections import deque
import math

import numpy as np

from t3mpc_ros.core.delay import check_delay
from t3mpc_ros.core.mpc.chained import command_to_chained
from t3mpc_ros.core.mpc.robot_settings import Estimate


class DelayCompensation:
    """The commands in flight of :class:`RobotMPC` and its samples without a state."""

    def set_delay(self, delay_samples: int) -> None:
        """
        Compensate ``delay_samples`` from the next step on (``auto``: the link's measurement).

        The commands in flight are the newest ones returned; a longer delay than before
        assumes the oldest of them was in force before (the robot held it).
        """
        delay = check_delay(delay_samples)
        if delay == self.delay:
            return
        old = list(self._inflight)[-delay:] if delay else []
        pad = [old[0] if old else self.cmd_prev] * (delay - len(old))
        self.delay = delay
        self._inflight = deque(pad + old, maxlen=max(delay, 1))

    def predict_delayed(self, x: np.ndarray, estimate: Estimate = None) -> np.ndarray:
        """
        Return the state D samples after x, through the commands in flight (module docs).

        :param x: measured chained state, shape (3,).
        :param estimate: as for :meth:`step`.
        """
        est = self._parse_estimate(estimate)
        return self._predict(np.asarray(x, float), est)[0]

    def _predict(self, x, est):
        """Return (x_{k+D}, the estimate re-anchored there) from x_k (module docs)."""
        if not self.delay:
            return x, est
        T, clip = self.settings.T, self.settings.gradient_clip
        kind, f0, g0, fn = est
        g = [min(max(v, -clip), clip) for v in g0.tolist()]
        px, pt, py = float(x[0]), math.atan(float(x[1])), float(x[2])
        x10, x20, x30 = x.tolist()
        for v, w in self._inflight:
            x2 = math.tan(pt)
            if kind == 'callable':
                f = float(fn(np.array([px, x2, py]))[0])
            else:
                f = f0 + g[0] * (px - x10) + g[1] * (x2 - x20) + g[2] * (py - x30)
            if not math.isfinite(f):
                return None, est
            # Exact over a sample with (v, omega) held: the chord at the mean heading,
            # sin(a) / a of the half turn a = omega T / 2.
            a = 0.5 * w * T
            chord = v * T * (math.sin(a) / a if abs(a) > 1e-9 else 1.0 - a * a / 6.0)
            mid = pt + a
            px += chord * math.cos(mid)
            py += chord * math.sin(mid) + T * f
            pt += w * T
        if abs(pt) >= 0.5 * math.pi:
            return None, est           # beyond the chained map: rejected as non-finite
        xp = np.array([px, math.tan(pt), py])
        if kind == 'value':
            f0 = f0 + g[0] * (xp[0] - x10) + g[1] * (xp[1] - x20) + g[2] * (xp[2] - x30)
            est = (kind, f0, g0, fn)
        return xp, est

    def planned_next(self) -> np.ndarray:
        """
        Return the (v, omega) the last plan has for the sample after the last step.

        The plan's next move at the state it predicts there, within the limits a first move
        has (speed, acceleration from the last command, heading guard, wheel speeds); the
        last command itself when there is no plan to follow (a fallback without a plan, a
        rejected step, before the first step).  Changes nothing: :meth:`hold` records what
        was applied.
        """
        j = self._plan_shift + 1
        if self._plan_u is None or j >= self.N:
            return np.array(self.cmd_prev, float)
        x2 = float(self._plan_x[j][1])
        c0 = math.sqrt(1.0 + x2 * x2)
        u1, u2 = (float(c) for c in self._plan_u[j])
        v, w, _ = self._limit(c0 * u1, u2 / (c0 * c0), x2)
        return np.array([v, w])

    def hold(self, cmd=None) -> None:
        """
        Record a sample that passed without a state: the robot applied ``cmd`` over it.

        :param cmd: the (v, omega) it applied: :meth:`planned_next` when that was sent, or
            None for the last command held (nothing newer reached the robot).  It becomes
            the last command (the next step's acceleration limits start from it), joins the
            commands in flight, and the plan and a standstill manoeuvre move on one sample.
        :raises ValueError: for a command that is not 2 finite numbers.
        """
        if cmd is not None:
            c = np.asarray(cmd, float).reshape(-1)
            if c.shape != (2,) or not np.isfinite(c).all():
                raise ValueError('RobotMPC.hold: cmd = {!r} must be 2 finite numbers (v, '
                                 'omega)'.format(cmd))
            j = self._plan_shift + 1
            if self._plan_x is not None and j < self.N:
                self._last_x2 = float(self._plan_x[j][1])
            self.cmd_prev = (float(c[0]), float(c[1]))
            self.u_prev = command_to_chained(self._last_x2, c)
        if self.delay:
            self._inflight.append(self.cmd_prev)
        self._plan_shift += 1
        if self._manoeuvre is not None:
            self._manoeuvre_step += 1
