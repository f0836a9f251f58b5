"""Unicycle <-> chained maps, z = (x, tan theta, y), and the drive's acceleration limits."""

import math
from typing import Any, Sequence, Tuple

import numpy as np


def _theta_checked(theta: float, theta_limit_deg: float, where: str) -> float:
    """Wrap theta to [-pi, pi) and reject |theta| >= theta_limit_deg."""
    if not 0.0 < theta_limit_deg <= 90.0:
        raise ValueError('{}: theta_limit_deg = {!r} must be in (0, 90]'.format(
            where, theta_limit_deg))
    if not math.isfinite(theta):
        raise ValueError('{}: theta = {!r} is not finite'.format(where, theta))
    wrapped = (theta + math.pi) % (2.0 * math.pi) - math.pi
    if abs(math.degrees(wrapped)) >= theta_limit_deg:
        raise ValueError(
            '{}: |theta| = {:.6g} deg is at or beyond the limit {:.6g} deg; the chained form '
            'z2 = tan(theta) is only valid for |theta| < 90 deg (heading within 90 deg of +x)'
            .format(where, abs(math.degrees(wrapped)), theta_limit_deg))
    return wrapped


def _pose(pose: Any, where: str) -> Tuple[float, float, float]:
    arr = np.asarray(pose, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError('{}: pose = {!r} must be 3 finite numbers (x, y, theta)'.format(
            where, pose))
    return float(arr[0]), float(arr[1]), float(arr[2])


def unicycle_to_chained(pose: Sequence[float], theta_limit_deg: float = 89.0) -> np.ndarray:
    """
    Chained coordinates z = (x, tan(theta), y) of a unicycle pose.

    :param pose: (x m, y m, theta rad), shape (3,); theta is wrapped to [-pi, pi).
    :param theta_limit_deg: reject |theta| >= this bound (degrees, in (0, 90]).
    :returns: z, shape (3,).
    :raises ValueError: on a malformed pose or |theta| at or beyond the limit.
    """
    x, y, theta = _pose(pose, 'unicycle_to_chained')
    th = _theta_checked(theta, theta_limit_deg, 'unicycle_to_chained')
    return np.array([x, math.tan(th), y])


def chained_to_unicycle_inputs(z: Sequence[float], u: Sequence[float],
                               theta_limit_deg: float = 89.0) -> Tuple[float, float]:
    """
    Unicycle inputs (v, omega) realizing chained inputs u = (u1, u2) at chained state z.

    theta = atan(z2); v = u1 / cos(theta); omega = u2 cos^2(theta) (the inverse of
    u1 = v cos(theta), u2 = omega / cos^2(theta)).

    :param z: chained state, shape (3,).
    :param u: chained inputs (u1, u2).
    :param theta_limit_deg: reject |atan(z2)| >= this bound (degrees).
    :returns: (v m/s, omega rad/s).
    :raises ValueError: on malformed arguments or theta at or beyond the limit.
    """
    zz = np.asarray(z, dtype=float)
    uu = np.asarray(u, dtype=float)
    finite = np.all(np.isfinite(zz)) and np.all(np.isfinite(uu))
    if zz.shape != (3,) or uu.shape != (2,) or not finite:
        raise ValueError('chained_to_unicycle_inputs: z = {!r} must be 3 and u = {!r} 2 finite '
                         'numbers'.format(z, u))
    th = _theta_checked(math.atan(float(zz[1])), theta_limit_deg, 'chained_to_unicycle_inputs')
    c = math.cos(th)
    return float(uu[0]) / c, float(uu[1]) * c * c


def unicycle_to_chained_inputs(pose: Sequence[float], v: float, omega: float,
                               theta_limit_deg: float = 89.0) -> np.ndarray:
    """
    Chained inputs (u1, u2) = (v cos(theta), omega / cos^2(theta)) at a unicycle pose.

    :param pose: (x m, y m, theta rad), shape (3,).
    :param v: forward speed, m/s.
    :param omega: turn rate, rad/s.
    :param theta_limit_deg: reject |theta| >= this bound (degrees).
    :returns: (u1, u2), shape (2,).
    :raises ValueError: on malformed arguments or theta at or beyond the limit.
    """
    _, _, theta = _pose(pose, 'unicycle_to_chained_inputs')
    if not (math.isfinite(v) and math.isfinite(omega)):
        raise ValueError('unicycle_to_chained_inputs: v = {!r} and omega = {!r} must be '
                         'finite'.format(v, omega))
    th = _theta_checked(theta, theta_limit_deg, 'unicycle_to_chained_inputs')
    c = math.cos(th)
    return np.array([v * c, omega / (c * c)])


class DriveLimiter:
    """
    The robot drive's own limits on acceleration, as a drive applies them.

    Each input is moved at most a_max T (v) and alpha_max T (omega) from the one applied
    over the sample before.  A drive does this whatever it is sent (ros2_control's
    diff_drive_controller has the same speed limiter on cmd_vel), and it is the only place
    where the limits can hold in real time: the controller bounds each command's change
    from the command it sent before, but a command that came late leaves the one before it
    applied for one more sample, and the next one then jumps two steps from what the robot
    had (measured: rates of 2 a_max on a loaded machine).  With the limiter that jump is
    spread over two samples, and counted.

    Inputs are mapped to (v, omega) first: the unicycle's are those; the chained plant's
    (u1, u2) are v cos theta and omega / cos^2 theta at the sample's tan theta = z2 (the
    controller's map, core.mpc.robot.command_to_chained), and mapped back after.  A limit
    of 0 is none; with none the input passes unchanged, bit for bit.

    :param T: sample time [s].
    :param a_max: largest |dv/dt| [m/s^2], 0 for none.
    :param alpha_max: largest |domega/dt| [rad/s^2], 0 for none.
    :param chained: inputs are the chained (u1, u2), else the unicycle's (v, omega).
    """

    #: An excess below this [the input's unit] is rounding (the chained map and back),
    #: not a command beyond the limits: the input passes unchanged and is not counted.
    TOLERANCE = 1e-9

    def __init__(self, T: float, a_max: float, alpha_max: float, chained: bool) -> None:
        self.steps = (a_max * T if a_max > 0.0 else math.inf,
                      alpha_max * T if alpha_max > 0.0 else math.inf)
        self.chained = chained
        self.active = a_max > 0.0 or alpha_max > 0.0
        self.prev = [0.0, 0.0]          # (v, omega) applied over the last sample: at rest
        self.limited = 0                # samples whose input was moved
        self.max_excess = [0.0, 0.0]    # the largest change removed [m/s, rad/s]

    def hard_stop(self) -> None:
        """Forget the applied input: the next sample starts from rest (a hard stop)."""
        self.prev = [0.0, 0.0]

    def __call__(self, u: np.ndarray, x2: float) -> np.ndarray:
        """Return the input applied over this sample (``u``: the one commanded)."""
        if self.chained:
            c2 = 1.0 + x2 * x2
            vw = [float(u[0]) * math.sqrt(c2), float(u[1]) / c2]
        else:
            vw = [float(u[0]), float(u[1])]
        moved = False
        for i in (0, 1):
            change = vw[i] - self.prev[i]
            excess = abs(change) - self.steps[i]
            if excess > self.TOLERANCE:
                vw[i] = self.prev[i] + math.copysign(self.steps[i], change)
                self.max_excess[i] = max(self.max_excess[i], excess)
                moved = True
        self.prev = vw
        if not moved:
            return u
        self.limited += 1
        out = np.array(u, float)
        out[:2] = (vw[0] / math.sqrt(c2), vw[1] * c2) if self.chained else vw
        return out
