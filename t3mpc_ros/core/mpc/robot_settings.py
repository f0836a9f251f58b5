"""
Robot-mode MPC: its settings, its step result and its counters (module robot for the method).

The method is documented in :mod:`t3mpc_ros.core.mpc.robot`.
"""

from dataclasses import dataclass, field
import math
from typing import Callable, Tuple, Union

import numpy as np

from t3mpc_ros.core.settings import (bounded, fail, MAX_WEIGHT, require_choice, require_finite,
                                     require_ranges)

# OSQP statuses whose solution is used.  'solved inaccurate' (OSQP stopped, by max_iter
# or a time limit, with its residuals within 10 x the tolerances) is used rather than the
# fallback: the command is limited exactly either way, and at a real-time budget of T / 2
# this status came in about 1 step in 20 on a loaded machine.
USABLE = ('solved', 'solved inaccurate')


#: OSQP's Ruiz equilibration iterations (its ``scaling`` setting; its default is 10).  OSQP
#: re-runs the equilibration over P and A on every update of A's values, that is on every
#: step here: with 10 it was about half of the update's cost (79 of 79 + 131 us of update +
#: solve, the QPs of a robot_perturbed run replayed).  4 cut the update to 45 us with the
#: same iteration counts (median 25, p99 525-575) and the same fallbacks under a tight
#: max_iter (docs/performance.md); 3 or fewer let more QPs miss max_iter = 75.
OSQP_SCALING = 4


#: A clip larger than this (in m/s or rad/s) sets the step's ``clipped`` flag.
CLIP_FLAG = 1.0e-6


Estimate = Union[None, Callable[[np.ndarray], Tuple[float, np.ndarray]],
                 Tuple[float, np.ndarray]]


def _weights(obj, name, value, n, positive=False):
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__') or len(value) != n:
        fail(obj, name, value, 'a list of {} numbers'.format(n))
    for item in value:
        require_finite(obj, name, item)
        if item < 0.0 or (positive and item == 0.0) or item > MAX_WEIGHT:
            fail(obj, name, value, 'a list of {} {} numbers <= {:g}'.format(
                n, 'positive' if positive else 'non-negative', MAX_WEIGHT))


@dataclass(frozen=True)
class RobotMPCSettings:
    """
    Settings of the robot-mode MPC.

    Units: x1, x3 in m, x2 = tan(theta) dimensionless, u1 in m/s, u2 in 1/s, v in m/s,
    omega in rad/s.  Weights are per chained state (3) or per chained input (2).

    :param q_weights: Q, state tracking (stages 1..N-1): three numbers in [0, 1e6].
    :param terminal_weights: Q_N, stage N: three numbers in [0, 1e6].
    :param r_du: R_du, on u_i - u_{i-1} per sample: two numbers in (0, 1e6].
    :param r_u: R_u, on u_i - u_ref_i: two numbers in [0, 1e6].
    """

    # Scalar ranges (closed, as ROS parameter ranges are) are declared with bounded(); the
    # limits span decades either side of a small wheeled robot's values.
    T: float = bounded(0.02, 1.0e-4, 1.0)                   #: sample time [s]
    horizon: int = bounded(25, 2, 200)                      #: N, prediction horizon [samples]
    q_weights: tuple = (300.0, 1.0, 300.0)
    terminal_weights: tuple = (600.0, 2.0, 600.0)
    r_du: tuple = (1.0, 0.01)
    r_u: tuple = (0.01, 0.001)
    v_max: float = bounded(0.5, 1.0e-3, 100.0)              #: |v| bound [m/s]
    omega_max: float = bounded(2.0, 1.0e-3, 100.0)          #: |omega| bound [rad/s]
    a_max: float = bounded(1.0, 1.0e-3, 1000.0)             #: |dv/dt| bound [m/s^2]
    alpha_max: float = bounded(5.0, 1.0e-3, 1000.0)         #: |domega/dt| bound [rad/s^2]
    theta_max_deg: float = bounded(60.0, 1.0, 89.0)         #: |theta| bound [deg]
    track_width: float = bounded(0.0, 0.0, 10.0)  #: wheel separation b [m]; 0 = no wheels
    wheel_speed_max: float = bounded(0.0, 0.0, 100.0)  #: |v +- omega b/2| bound [m/s]; 0 = off
    bound_margin: float = bounded(0.02, 0.0, 0.45)  #: tightening of predicted-stage bounds
    theta_slack_l1: float = bounded(1.0e3, 1.0e-6, 1.0e9)  #: w1, linear penalty on heading slack
    theta_slack_l2: float = bounded(1.0e4, 1.0e-6, 1.0e9)  #: w2, quadratic penalty on the slack
    # .inf (no clip) passes an exact model's gradient unchanged: the one infinite end.
    gradient_clip: float = bounded(0.1, 0.0, math.inf)  #: bound on |d fhat / dx_i| used [1/s]
    iterations: int = bounded(1, 1, 100)                    #: linearize + solve per step (RTI: 1)
    eps_abs: float = bounded(1.0e-4, 1.0e-12, 0.1)          #: OSQP absolute tolerance
    eps_rel: float = bounded(1.0e-4, 1.0e-12, 0.1)          #: OSQP relative tolerance
    max_iter: int = bounded(4000, 1, 1000000)               #: OSQP iteration limit
    polish: bool = False                                    #: OSQP solution polishing
    standstill_tolerance: float = bounded(0.02, 1e-6, 10.0)  #: lateral error [m] that is an offset
    standstill_speed: float = bounded(0.01, 1e-6, 10.0)  #: |v| [m/s] (and ref speed) "at rest"
    standstill_min_distance: float = bounded(0.2, 1e-3, 100.0)  #: shortest manoeuvre excursion [m]
    standstill_max_attempts: int = bounded(3, 0, 1000)      #: manoeuvres before only reporting
    standstill_settle: float = bounded(1.0, 1e-3, 3600.0)  #: time at goal ending a manoeuvre [s]
    infeasible_tolerance: float = bounded(0.05, 1.0e-6, 1000.0)  #: kinematic residual flag [m/s]
    fallback_decay: float = bounded(0.8, 0.0, 1.0)          #: hold-and-decay factor per step
    reject_stop: str = 'ramp'                               #: 'ramp' (decelerate) or 'zero'

    def __post_init__(self):
        """Validate every field once."""
        require_ranges(self)
        for name in ('q_weights', 'terminal_weights'):
            _weights(self, name, getattr(self, name), 3)
        _weights(self, 'r_du', self.r_du, 2, positive=True)
        _weights(self, 'r_u', self.r_u, 2)
        if (self.track_width > 0.0) != (self.wheel_speed_max > 0.0):
            fail(self, 'wheel_speed_max', self.wheel_speed_max,
                 'positive together with track_width = {} (both 0 disables the wheel '
                 'limits)'.format(self.track_width))
        # Feasibility of the QP (module docstring): scaling the previous command by
        # 1 - bound_margin must be reachable within one sample of acceleration.
        if self.bound_margin * self.v_max > self.a_max * self.T + 1e-15:
            fail(self, 'bound_margin', self.bound_margin,
                 '<= a_max T / v_max = {:.6g} (so that the tightened bounds are reachable in '
                 'one sample)'.format(self.a_max * self.T / self.v_max))
        if self.bound_margin * self.omega_max > self.alpha_max * self.T + 1e-15:
            fail(self, 'bound_margin', self.bound_margin,
                 '<= alpha_max T / omega_max = {:.6g} (so that the tightened bounds are '
                 'reachable in one sample)'.format(self.alpha_max * self.T / self.omega_max))
        require_choice(self, 'reject_stop', self.reject_stop, ('ramp', 'zero'))
        if not isinstance(self.polish, bool):
            fail(self, 'polish', self.polish, 'true or false')

    @property
    def tan_theta_max(self) -> float:
        """Return the bound on |x2| = |tan(theta)|."""
        return math.tan(math.radians(self.theta_max_deg))


@dataclass(frozen=True, eq=False)
class RobotStep:
    """
    Result of one :meth:`RobotMPC.step`.

    ``u`` and ``cmd`` describe the same applied command at the measured state:
    v = u1 sqrt(1 + x2^2), omega = u2 / (1 + x2^2).
    """

    u: np.ndarray                 #: chained inputs (u1 [m/s], u2 [1/s]), shape (2,)
    cmd: np.ndarray               #: unicycle command (v [m/s], omega [rad/s]), shape (2,)
    status: str                   #: 'solved', 'fallback_<osqp status>', 'rejected_nonfinite'
    fallback: bool                #: True when the QP solution was not used
    iterations: int               #: OSQP iterations, summed over the linearizations
    linearizations: int           #: QPs solved this step
    solve_time: float             #: wall time in OSQP [s]
    step_time: float              #: wall time of the whole step [s]
    predicted_x: np.ndarray       #: predicted states x_0..x_N, shape (N + 1, 3)
    predicted_u: np.ndarray       #: planned inputs u_0..u_{N-1}, shape (N, 2)
    standstill_condition: bool = False  #: Brockett standstill detected at this step
    manoeuvre: bool = False       #: a standstill manoeuvre's reference was tracked
    infeasible_reference: bool = False  #: kinematic residual above infeasible_tolerance
    infeasibility: float = 0.0    #: max |r3' - r2 r1'| over the preview [m/s]
    clipped: bool = False         #: clip_amount > CLIP_FLAG
    clip_amount: float = 0.0      #: max change of (v, omega) made by the limits
    unreachable_goal: bool = False  #: standstill goal heading beyond theta_max: refused
    goal_heading_deg: float = 0.0   #: that goal's heading [deg] (when unreachable_goal)


@dataclass
class RobotMPCCounters:
    """Running counts, reported on /diagnostics by the controller node."""

    steps: int = 0
    fallbacks: int = 0
    rejected: int = 0
    standstill: int = 0
    manoeuvres: int = 0
    unreachable_goal: int = 0
    infeasible_reference: int = 0
    clipped: int = 0
    max_clip: float = 0.0
    last_status: str = ''
    statuses: dict = field(default_factory=dict)
