"""
The standstill manoeuvre of the robot-mode MPC (hard case (a) of :mod:`t3mpc_ros.core.mpc.robot`).

At rest with a lateral offset from a goal at rest, the linearized chained model has no input
that moves x3 (Brockett's condition); a feasible out-and-back reference replaces the goal for
a time bounded by :func:`manoeuvre_time_bound`.
"""

import math
from typing import Tuple

import numpy as np

from t3mpc_ros.core.mpc.robot_settings import RobotMPCSettings

#: Fraction of each physical limit a standstill manoeuvre's reference may use.
MANOEUVRE_SHARE = 0.5


# ------------------------------------------------------------------- standstill manoeuvre
class StandstillManoeuvre:
    """
    Auxiliary reference that moves a robot at rest onto a goal it cannot reach by a smooth MPC.

    Path.  From the start (x1s, x2s, x3s) to the goal g = (g1, g2, g3), with the goal's line
    r3 = g3 + g2 (r1 - g1) and the lateral offset L = x3s - g3 - g2 (x1s - g1) from it:

    * turn: at rest, the heading turns from atan(x2s) to atan(g2) (half-cosine in theta,
      r1 and r3 held; feasible since r3' = r2 r1' = 0);
    * out: along x1 to x1e, past both x1s and g1 by the excursion D in the direction d (+1
      or -1), on r3 = g3 + g2 (r1 - g1) + L H(tau), H(tau) = 2 tau^3 - 3 tau^2 + 1,
      tau = (r1 - x1s) / h, h = x1e - x1s: it starts at the robot and ends on the goal's
      line, with slope g2 at both ends; r2 = dr3/dr1, u2r = (d^2 r3 / dr1^2) u1r, so it is
      kinematically feasible by construction;
    * back: along the goal's line to the goal, r2 = g2 (a reversal of u1 at x1e);
    * settle: the goal is held for ``standstill_settle`` seconds.

    r1 follows a half-cosine on each leg, so the speed is zero at both ends of each leg.

    Slope.  On the out leg dr3/dr1 = g2 + (L / h)(6 tau^2 - 6 tau) lies between g2 and
    g2 - 1.5 L / h.  It stays within S = tan((theta_max + |theta_g|) / 2) (theta_g =
    atan(g2), so S > |g2| for every reachable goal, and S >= tan(theta_max / 2)) when
    |h| >= 1.5 |L| / (S + |g2|) if L d g2 > 0 (the path bends back towards zero slope) and
    1.5 |L| / (S - |g2|) otherwise; D is the smallest excursion (at least
    ``standstill_min_distance``) that gives that |h|, and of the two directions the one with
    the shorter duration is taken.  A goal with |theta_g| >= theta_max is unreachable (the
    robot may not hold that heading) and :func:`goal_reachable` says so; the MPC refuses it
    at once rather than planning an endless manoeuvre.

    Time.  Each leg's duration keeps the reference within MANOEUVRE_SHARE of v_max, a_max
    and omega_max (and the turn of omega_max and alpha_max); :func:`manoeuvre_time_bound`
    is the closed-form bound on the total, stated there, and the tests check it.

    :param x: chained state at the start, shape (3,).
    :param goal: goal (r1, r2, r3), shape (3,), reachable (:func:`goal_reachable`).
    :param settings: the MPC settings (limits, T).
    :raises ValueError: if the goal is not reachable.
    """

    def __init__(self, x: np.ndarray, goal: np.ndarray, settings: RobotMPCSettings):
        s = settings
        self.T = s.T
        self.start = np.asarray(x, float).copy()
        self.goal = np.asarray(goal, float).copy()
        if not goal_reachable(self.goal, s):
            raise ValueError('StandstillManoeuvre: goal heading {:.3f} deg is beyond '
                             'theta_max_deg = {}'.format(goal_heading_deg(self.goal),
                                                         s.theta_max_deg))
        x1s, x2s, _ = self.start
        g1, g2, _ = self.goal
        self.lateral = _lateral(self.start, self.goal)
        self.theta0, self.theta_goal = math.atan(x2s), math.atan(g2)
        self.T0 = _turn_time(abs(self.theta_goal - self.theta0), s)
        best = None
        for d in (1.0, -1.0):
            x1e = (max(x1s, g1) if d > 0 else min(x1s, g1)) + d * _excursion(
                self.lateral, g2, d, d * (g1 - x1s), s)
            h = x1e - x1s
            slope = max(abs(g2), abs(g2 - 1.5 * self.lateral / h))
            T1 = _leg_time(abs(h), slope, 6.0 * abs(self.lateral) / (h * h), s)
            T2 = _leg_time(abs(g1 - x1e), abs(g2), 0.0, s)
            if best is None or T1 + T2 < best[0] + best[1] - 1e-12:
                best = (T1, T2, x1e, h, slope)
        self.T1, self.T2, self.x1e, self._h, self.max_slope = best
        self.duration = self.T0 + self.T1 + self.T2 + s.standstill_settle
        self.steps = int(math.ceil(self.duration / s.T - 1e-9))

    def _at(self, t: np.ndarray):
        """Return reference values (n, 3) and inputs (n, 2) at times t (s since the start)."""
        g1, g2, g3 = self.goal
        x1s, _, x3s = self.start
        r = np.tile(self.goal, (t.size, 1))
        u = np.zeros((t.size, 2))
        turn = t < self.T0
        if turn.any():
            ph = math.pi * t[turn] / self.T0
            dth = self.theta_goal - self.theta0
            theta = self.theta0 + dth * 0.5 * (1.0 - np.cos(ph))
            omega = dth * math.pi / (2.0 * self.T0) * np.sin(ph)
            r[turn] = np.column_stack([np.full(theta.size, x1s), np.tan(theta),
                                       np.full(theta.size, x3s)])
            u[turn, 1] = omega / np.cos(theta) ** 2          # u2 = omega / cos^2 theta
        out = (t >= self.T0) & (t < self.T0 + self.T1)
        if out.any():
            ph = math.pi * (t[out] - self.T0) / self.T1
            tau = 0.5 * (1.0 - np.cos(ph))
            h, lat = self._h, self.lateral
            r1dot = h * math.pi / (2.0 * self.T1) * np.sin(ph)
            r[out, 0] = x1s + h * tau
            r[out, 1] = g2 + lat / h * (6.0 * tau * tau - 6.0 * tau)
            r[out, 2] = (g3 + g2 * (r[out, 0] - g1)
                         + lat * (2.0 * tau ** 3 - 3.0 * tau * tau + 1.0))
            u[out, 0] = r1dot
            u[out, 1] = lat / (h * h) * (12.0 * tau - 6.0) * r1dot
        back = (t >= self.T0 + self.T1) & (t < self.T0 + self.T1 + self.T2)
        if back.any():
            ph = math.pi * (t[back] - self.T0 - self.T1) / self.T2
            length = g1 - self.x1e
            r[back, 0] = self.x1e + length * 0.5 * (1.0 - np.cos(ph))
            r[back, 1] = g2
            r[back, 2] = g3 + g2 * (r[back, 0] - g1)
            u[back, 0] = length * math.pi / (2.0 * self.T2) * np.sin(ph)
        return r, u

    def preview(self, j: int, n: int) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return the reference and inputs for the MPC at step j (j = 0 at the start).

        :returns: (r_{j+1}..r_{j+n} shape (n, 3), u_r at j..j+n-1 shape (n, 2)).
        """
        idx = j + np.arange(n + 1, dtype=float)
        r, u = self._at(idx * self.T)
        return r[1:], u[:-1]


def goal_heading_deg(goal) -> float:
    """Return the heading of a chained goal (r1, r2 = tan theta, r3) in degrees."""
    return math.degrees(math.atan(float(goal[1])))


def goal_reachable(goal, settings: RobotMPCSettings) -> bool:
    """Return whether a robot may hold the goal's heading: |theta_g| < theta_max."""
    # 1e-9 deg: tan and atan round, and a goal written as tan(theta_max) is at the bound.
    return abs(goal_heading_deg(goal)) < settings.theta_max_deg - 1e-9


def _lateral(x, goal) -> float:
    """Offset of x3 from the goal's line r3 = g3 + g2 (r1 - g1) at x1 [m]."""
    return float((x[2] - goal[2]) - goal[1] * (x[0] - goal[0]))


def _slope_cap(g2: float, s: RobotMPCSettings) -> float:
    """S = tan((theta_max + |theta_g|) / 2): between |g2| and tan(theta_max)."""
    return math.tan(0.5 * (math.radians(s.theta_max_deg) + abs(math.atan(g2))))


def _excursion(lateral: float, g2: float, d: float, ahead: float, s: RobotMPCSettings):
    """
    Excursion D past the start and goal in direction d (class docstring, Slope).

    :param ahead: d (g1 - x1s), how far the goal lies ahead in that direction.
    """
    cap = _slope_cap(g2, s)
    bends_back = lateral * d * g2 > 0.0
    need = 1.5 * abs(lateral) / (cap + abs(g2) if bends_back else cap - abs(g2))
    return max(s.standstill_min_distance, need - max(0.0, ahead))


def _leg_time(length, slope, curvature, s):
    """Duration of a half-cosine leg of this length within the share of the limits."""
    if length <= 0.0:
        return 0.0
    c = math.sqrt(1.0 + slope * slope)        # v = c u1 on this leg, at most
    k = MANOEUVRE_SHARE
    t_speed = math.pi * length / (2.0 * k * s.v_max / c)
    t_accel = math.pi * math.sqrt(length / (2.0 * k * s.a_max / c))
    t_turn = math.pi * length * curvature / (2.0 * k * s.omega_max)
    return max(t_speed, t_accel, t_turn, 0.5)


def _turn_time(angle: float, s: RobotMPCSettings) -> float:
    """Duration of a half-cosine turn in place by angle [rad] within the share of the limits."""
    if angle <= 1e-12:
        return 0.0
    k = MANOEUVRE_SHARE
    return max(math.pi * angle / (2.0 * k * s.omega_max),
               math.pi * math.sqrt(angle / (2.0 * k * s.alpha_max)), 0.5)


def manoeuvre_time_bound(x, goal, settings: RobotMPCSettings) -> float:
    """
    Return the stated bound on a standstill manoeuvre's duration [s] (reachable goal).

    With Dx = |g1 - x1s|, L the lateral offset, S the slope cap (class docstring),
    D* = max(standstill_min_distance, 1.5 |L| / (S + |g2|)), c = sqrt(1 + S^2) and
    k = MANOEUVRE_SHARE::

        duration <= T_turn(|atan x2s - atan g2|) + 2 T_leg + standstill_settle,
        T_leg = max(pi (Dx + D*) c / (2 k v_max), pi sqrt((Dx + D*) c / (2 k a_max)),
                    6 pi |L| / (2 k omega_max D*), 0.5 s)

    since in the direction with L d g2 >= 0 the out leg is at least D* and both legs at
    most Dx + D* long, with slopes <= S, and a leg's turn-rate time pi |h| curvature /
    (2 k omega_max), curvature <= 6 |L| / h^2, falls with its length |h|.  It grows
    linearly with the distance and the offset (and as 1 / v_max), and stays finite as the
    goal heading nears theta_max.

    :raises ValueError: if the goal is not reachable.
    """
    s = settings
    if not goal_reachable(goal, s):
        raise ValueError('manoeuvre_time_bound: goal heading {:.3f} deg is beyond '
                         'theta_max_deg = {}'.format(goal_heading_deg(goal), s.theta_max_deg))
    g2 = float(goal[1])
    lateral = abs(_lateral(x, goal))
    cap = _slope_cap(g2, s)
    best = max(s.standstill_min_distance, 1.5 * lateral / (cap + abs(g2)))
    length = abs(float(goal[0]) - float(x[0])) + best
    leg = max(_leg_time(length, cap, 0.0, s),
              math.pi * 6.0 * lateral / (2.0 * MANOEUVRE_SHARE * s.omega_max * best))
    return (_turn_time(abs(math.atan(float(x[1])) - math.atan(g2)), s) + 2.0 * leg
            + s.standstill_settle)
