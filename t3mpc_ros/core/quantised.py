"""
The chained state a quantised pose allows, predicted over the inputs the robot applied.

Why (issue 23).  The radio's telemetry carries the pose in 1 mm / 1 mrad steps
(docs/protocol.md 5.4).  The identification target of F + d is a difference over one
sample, (z3_{k+1} - z3_k) / T - ..., so the rounding of y alone puts up to 1 mm / 20 ms =
0.05 into every target (0.02 rms), and the T3-FLS learnt it as F + d: on robot_feasible
(F = d = 0) its estimate went from 1.4e-4 rms in lockstep to 2.2e-3 over the radio, and
x2's RMSE after settling from 0.0007 to 0.008 (offline: ClosedLoop with state_resolution,
a 2-sample delay and a gap every 10 samples, OSQP at 1e-6; 0.0017 with no estimator).

What.  Each received coordinate c was rounded to the nearest multiple of the quantum q, so
the true one lies in [c - q/2, c + q/2] (x and y; theta likewise, hence
z2 = tan(theta) in [tan(theta_c - q/2), tan(theta_c + q/2)]).  Over a sample the robot
moved by the inputs it applied: with the chained inputs (u1, u2) held,

    z1' = z1 + T u1,   z2' = z2 + T u2,   z3' = z3 + T u1 (z2 + z2') / 2

(z2 is linear in t over the sample, so the integral of z2 u1 is exact; the unicycle's
(v, omega) held instead differ by O(T^2), 1e-5 here, far below q).  The estimate is that
prediction from the previous estimate, clipped into the box of the new measurement:

    z_k = clip(predict(z_{k-1}, u_{k-1}), box(measured_k))

It is never further than the box from the measurement, so it is as consistent with the
wire as the measurement itself; where the prediction is right (no unknown drift) it drops
the rounding altogether, and where F + d moves the robot by more than q/2 per sample the
prediction falls outside the box and the estimate follows the measurement at the box's
edge, whose differences are the measurement's (nothing is lost).  A smaller drift shows
up, averaged: the estimate's displacement over N samples equals the true one to within q,
so the mean target over them is F + d to within q / (N T) (0.001 over the 1 s memory of
forgetting 0.98).  The prediction leaves F + d out on purpose: with fhat in it, the
estimate confirms fhat inside the box and the estimator learns from its own output
(measured offline: x2 0.0030 against 0.0017 without).

Numpy only; no ROS.
"""

import math
from typing import Iterable, Optional, Sequence

import numpy as np

from t3mpc_ros.core.mpc.chained import chained_step


def quantised_pose(pose: Sequence[float], resolution: float) -> np.ndarray:
    """
    Return the pose (x, y, theta) rounded to multiples of ``resolution``, as the wire does.

    :param pose: (x m, y m, theta rad), shape (3,).
    :param resolution: the quantum (m for x, y; rad for theta), > 0.
    """
    return np.array([round(float(c) / resolution) * resolution for c in pose])


class QuantisedState:
    """
    The estimate z_k = clip(predict(z_{k-1}, u_{k-1}), box(measured_k)) (module docs).

    :param resolution: the pose's quantum q (m for x and y, rad for theta), >= 0; 0 passes
        the measurements through.
    :param T: sample time [s], > 0.
    """

    def __init__(self, resolution: float, T: float):
        for name, value, low in (('resolution', resolution, 0.0), ('T', T, None)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not math.isfinite(value) or (value < 0.0 if low is not None else
                                                 value <= 0.0):
                raise ValueError('QuantisedState: {} = {!r} must be a finite number {}'.format(
                    name, value, '>= 0' if low is not None else '> 0'))
        self.resolution = float(resolution)
        self.T = float(T)
        self.reset()

    def reset(self) -> None:
        """Forget the estimate (the next measurement is taken as it is)."""
        self.z: Optional[np.ndarray] = None
        #: Measurements taken (with an estimate before them), and the coordinates of those
        #: whose prediction was outside the measurement's box (clipped).
        self.measured = 0
        self.clipped = 0

    def box(self, z: Sequence[float]):
        """
        Return (low, high) of the chained states whose pose rounds to that of z.

        z2 = tan(theta) is increasing on (-pi/2, pi/2); a heading within q/2 of +-pi/2 has
        no upper (lower) bound on z2 there.
        """
        half = 0.5 * self.resolution
        theta = math.atan(float(z[1]))
        low = math.tan(theta - half) if theta - half > -0.5 * math.pi else -math.inf
        high = math.tan(theta + half) if theta + half < 0.5 * math.pi else math.inf
        return (np.array([z[0] - half, low, z[2] - half]),
                np.array([z[0] + half, high, z[2] + half]))

    def predict(self, z: np.ndarray, inputs: Iterable[Sequence[float]]) -> np.ndarray:
        """Return z moved over one sample per entry of ``inputs`` (chained (u1, u2) each)."""
        z = np.asarray(z, float)
        for u in inputs:
            z = chained_step(z, u, self.T)        # the MPC's exact held-input map, f = 0
        return z

    def update(self, measured: Optional[Sequence[float]],
               inputs: Sequence[Sequence[float]]) -> Optional[np.ndarray]:
        """
        Return the estimate of the new sample.

        :param measured: the chained state received (from the quantised pose), shape (3,),
            or None for a sample without one (the estimate is the prediction).
        :param inputs: the chained inputs applied over each sample since the last update,
            oldest first (one for consecutive samples).
        :returns: the estimate, shape (3,); the measurement itself without a resolution,
            without an earlier estimate, or when an input or the measurement is not
            finite (a non-finite measurement also forgets the estimate); None when neither
            an estimate nor a measurement exists.
        """
        z_meas = None if measured is None else np.asarray(measured, float)
        inputs = [np.asarray(u, float)[:2] for u in inputs]
        if z_meas is not None and not np.isfinite(z_meas).all():
            self.z = None            # nothing is predicted from it
            return z_meas.copy()
        usable = self.z is not None and self.resolution > 0.0 and \
            all(np.isfinite(u).all() for u in inputs)
        if not usable:
            self.z = None if z_meas is None else z_meas.copy()
            return None if self.z is None else self.z.copy()
        predicted = self.predict(self.z, inputs)
        if z_meas is None:
            self.z = predicted
        else:
            low, high = self.box(z_meas)
            self.z = np.minimum(np.maximum(predicted, low), high)
            self.measured += 1
            self.clipped += int(np.count_nonzero(self.z != predicted))
        return self.z.copy()
