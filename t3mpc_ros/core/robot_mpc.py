"""
Robot mode: linear time-varying MPC on the two-input chained kinematics, with physical limits.

Why.  The paper's MPC treats u1, u2 and V as three independent inputs (ERRATA.md section 2);
a differential-drive robot has two.  Robot mode keeps the two inputs and the true chained
model (1)/(21) with the T3-FLS estimate fhat of the unknown F + d::

    x1' = u1,   x2' = u2,   x3' = fhat(x) + x2 u1,

and puts the limits where they physically are: on the unicycle command (v, omega), on its
accelerations, on the wheel speeds and on the heading theta (ERRATA section 3).  For a
unicycle z = (x, tan theta, y), u1 = v cos theta and u2 = omega / cos^2 theta, so with
c = sqrt(1 + x2^2) = 1 / cos theta::

    v = c u1,   omega = u2 / c^2.

Discretization.  Over one sample with the inputs held (zero-order hold) and fhat frozen at the
start of the sample, x1 and x2 are integrators (exact: x_{1,2}(t) = x_{1,2} + u_{1,2} t), so
x2 is linear in t and x3 integrates exactly::

    x3+ = x3 + T fhat(x) + int_0^T (x2 + u2 t) u1 dt = x3 + T fhat(x) + T x2 u1 + T^2/2 u1 u2.

This is the exact discrete map of the chained kinematics (the same closed form the
'feasible' reference uses, so a feasible reference is reproduced exactly when F = d = 0);
only fhat is first order (Euler, O(T^2) per sample in the variation of fhat).  Its Jacobians
at a point (xb, ub), with g = d fhat / dx::

    dx3+/dx = [T g1,  T g2 + T ub1,  1 + T g3],   dx3+/du = [T xb2 + T^2/2 ub2,  T^2/2 ub1].

Real-time iteration.  Each step the model is linearized along the previous solution's inputs
shifted by one sample (the last one repeated), rolled out through the exact discrete map from
the measured state: that is the shifted previous predicted trajectory, corrected for where the
robot really is, and it makes the affine residuals of the linearization zero at the
linearization point.  One QP is solved (``iterations`` > 1 re-linearizes around the new
solution and solves again, a Gauss-Newton SQP).  With no previous solution (first step, after
:meth:`RobotMPC.reset` or when a standstill manoeuvre starts) the reference inputs are used.
The sign of u1 plays no special role: reversals and cusps of the reference (u1r changing sign)
are linearized like any other point; x3 is controllable through x2 u1 over a horizon that
spans the cusp, and only a plan that stays at u1 = 0 loses x3 (the standstill case below).

QP (sparse, simultaneous formulation).  Variables z = [x_1..x_N (3N), u_0..u_{N-1} (2N),
s_1..s_N (N)], with x_0 the measured state::

    min  sum_{i=1}^{N} (x_i - r_i)' Q_i (x_i - r_i)           (Q_N = terminal_weights)
       + sum_{i=0}^{N-1} (u_i - u_{i-1})' R_du (u_i - u_{i-1}) (u_{-1} = last applied u)
       + sum_{i=0}^{N-1} (u_i - ur_i)' R_u (u_i - ur_i)
       + sum_{i=1}^{N} (w1 s_i + w2 s_i^2)
    s.t. x_{i+1} = A_i x_i + B_i u_i + e_i                    (linearized exact map)
         |u1_i| <= m_i v_max / c_i,  |u2_i| <= m_i omega_max c_i^2    (speed bounds)
         |c_i u1_i - c_{i-1} u1_{i-1}| <= a_max T                  (linear acceleration)
         |u2_i / c_i^2 - u2_{i-1} / c_{i-1}^2| <= alpha_max T      (angular acceleration)
         |c_i u1_i +- (b/2) u2_i / c_i^2| <= m_i wheel_speed_max   (optional wheel speeds)
         |x2_i| <= tan(theta_max) + s_i,  s_i >= 0                (soft heading bound)

with c_i = sqrt(1 + xb2_i^2) at the linearization point, i = 0 using the measured state (the
first stage's speed, acceleration and wheel constraints are therefore exact, not
linearized), and the "previous" v, omega at i = 0 the last applied command.  m_0 = 1 and
m_i = 1 - bound_margin for the predicted stages, whose c_i is only approximate.  The heading
bound is an exact-penalty slack (w1 larger than its multiplier), so the QP is always
feasible when the previous command is within the bounds: keeping the previous (v, omega),
scaled by 1 - bound_margin from stage 1 on, satisfies every input row (the settings require
bound_margin v_max <= a_max T and bound_margin omega_max <= alpha_max T for that).

Weights.  x2 = tan(theta) gets a small weight by default: it is the means by which x3 is
steered, and under a perturbation the heading must deviate from r2 by about (F + d) / u1 to
hold x3 (ERRATA section 2); a large x2 weight trades x3 error for it over the finite horizon.

The estimate.  fhat enters every stage of the prediction, either evaluated along the
linearization trajectory (a callable) or as the first-order model f0 + g . (x - x_0) (a pair
published by the estimator node).  The gradient is clipped to +-``gradient_clip`` per
component before use: an estimator identified online (T3-FLS consequents by RLS) is informed
only along the visited trajectory, its gradient across it is unidentified, and the MPC
exploits a wrong gradient (unclipped FLS gradients made x3 tracking worse than fhat = 0 in
some measured runs).  ``gradient_clip=.inf`` passes an exact model's gradient unchanged.

OSQP is set up once; the sparsity of P and A is fixed (every entry that depends on the
linearization is a structural nonzero, kept even when its value is zero) and each step updates
the values of A (``Ax``) and the vectors q, l, u.  P does not depend on the linearization.

What the applied command guarantees.  After the QP, the first input is mapped to (v, omega)
at the measured state and limited, so that *every returned command*, whatever the status:

* satisfies |v| <= v_max and |omega| <= omega_max exactly, and the wheel limits
  |v +- omega b/2| <= wheel_speed_max when enabled;
* satisfies |v - v_prev| <= a_max T and |omega - omega_prev| <= alpha_max T, where
  (v_prev, omega_prev) is the previously returned command, provided that previous command
  was within the speed bounds (always true for commands this class returned; only
  :meth:`RobotMPC.reset` with an out-of-bounds command can break it, and then the speed
  bounds win) -- except a rejected step with ``reject_stop='zero'``, which returns exactly
  zero by choice;
* keeps |theta| <= theta_max on every future sample of a unicycle (theta' = omega, omega
  held over the sample), by a braking-curve guard on omega (:meth:`RobotMPC._heading_guard`)
  that is invariant under the acceleration limit; this holds from any start within the
  braking curve (e.g. at rest with |theta| <= theta_max).  The exception: with wheel limits
  on, if the guard needs omega to change sign while the wheel diamond is active, the wheel
  limit wins.  In the QP itself the heading bound is soft (slack), so the plan respects it
  whenever it can.  Perturbations act on y, not on theta, in the plants of this package.

The clip amount (how far the QP's first move was outside these limits: solver tolerance
when solved) is reported in the step and in the counters.

Hard cases.
(a) Standstill with a lateral offset (Brockett's condition): with the robot at rest, a
    reference at rest and x3 off the goal's line, the linearization at rest has no coupling
    from u to x3 and the MPC returns u = 0 forever.  This is detected (``standstill_condition``
    in the step, ``counters.standstill``) and a documented manoeuvre replaces the reference
    temporarily: a feasible out-and-back path (see :class:`StandstillManoeuvre`) along x1 that
    reaches the goal's line on the way out (x3 moves through x2 u1 while driving) and returns
    along it to the goal, in a time bounded by the distance, the offset and the limits
    (:func:`manoeuvre_time_bound`).  A goal whose heading is at or beyond theta_max cannot
    be held, so it is refused at once (``unreachable_goal`` in the step, with
    ``goal_heading_deg``; ``counters.unreachable_goal``): the robot does not drive (it may
    still turn in place).
    After ``standstill_max_attempts`` unsuccessful manoeuvres the condition is still
    reported on every step.
(b) Cusps and reversals: nothing special (see above).
(c) Kinematically infeasible references: the residual of r3' = r2 r1' over the preview
    (exact for the sampled kinematics, trapezoidal in r2) is reported as ``infeasibility``
    (m/s) and flags ``infeasible_reference`` above ``infeasible_tolerance``; the QP tracks the
    feasible part in the least-squares sense of its cost.

Input delay (``delay_samples`` = D > 0, issue 23).  Over a radio the command answering the
state of sample k acts from sample k + D: the commands of samples k - D .. k - 1 are still
in flight and act over samples k .. k + D - 1.  The MPC keeps the D commands it returned
last, predicts the state of sample k + D from the measured one through them (the exact
unicycle map with (v, omega) held, x' = v cos theta, y' = v sin theta + fhat, theta' =
omega, chained state (x, tan theta, y); fhat as over the horizon) and plans from there:
the caller passes the reference of samples k + D + 1 .. k + D + N, the speed, rate and
heading limits hold at the predicted state, and the command is the first move of that plan
(``predicted_x[0]`` is the predicted state).  D = 0 is the plain controller, bit for bit.
A chained (not unicycle) plant realizes the chained inputs at the state they answer, so its
prediction is approximate.

Stale or bad inputs.  A non-finite state, reference or estimate is rejected: status
'rejected_nonfinite', counted, and the command goes to zero (at the deceleration limits with
``reject_stop='ramp'``, at once with ``'zero'``).  A QP that OSQP does not solve (any
status but 'solved' and 'solved inaccurate', see USABLE) gives a bounded fallback: the next
input of the last solved plan (shifted) while it lasts, otherwise the last command decayed
by ``fallback_decay``; then the same limits.  Status 'fallback_<osqp status>',
``fallback`` True, counted.
"""

from collections import deque
from dataclasses import dataclass, field
import math
import time
from typing import Callable, Tuple, Union

import numpy as np

from t3mpc_ros.core.delay import check_delay
from t3mpc_ros.core.mpc_paper import osqp_time_limit
from t3mpc_ros.core.settings import (bounded, fail, MAX_WEIGHT, require_choice, require_finite,
                                     require_ranges)

# OSQP statuses whose solution is used.  'solved inaccurate' (OSQP stopped, by max_iter
# or a time limit, with its residuals within 10 x the tolerances) is used rather than the
# fallback: the command is limited exactly either way, and at a real-time budget of T / 2
# this status came in about 1 step in 20 on a loaded machine.
USABLE = ('solved', 'solved inaccurate')

_OSQP_INF = 1.0e30
#: OSQP's Ruiz equilibration iterations (its ``scaling`` setting; its default is 10).  OSQP
#: re-runs the equilibration over P and A on every update of A's values, that is on every
#: step here: with 10 it was about half of the update's cost (79 of 79 + 131 us of update +
#: solve, the QPs of a robot_perturbed run replayed).  4 cut the update to 45 us with the
#: same iteration counts (median 25, p99 525-575) and the same fallbacks under a tight
#: max_iter (docs/performance.md); 3 or fewer let more QPs miss max_iter = 75.
OSQP_SCALING = 4
#: A clip larger than this (in m/s or rad/s) sets the step's ``clipped`` flag.
CLIP_FLAG = 1.0e-6
#: Fraction of each physical limit a standstill manoeuvre's reference may use.
MANOEUVRE_SHARE = 0.5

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


# ------------------------------------------------------------------------------ kinematics
def chained_step(x, u, T: float, f: float = 0.0) -> np.ndarray:
    """
    Exact discrete chained kinematics over one held sample, with f frozen (module docstring).

    :param x: chained state, shape (3,).
    :param u: chained inputs (u1, u2), shape (2,).
    :param T: sample time [s].
    :param f: the unknown term F + d (or its estimate), held over the sample.
    :returns: the next state, shape (3,).
    """
    x1, x2, x3 = (float(v) for v in x)
    u1, u2 = (float(v) for v in u)
    return np.array([x1 + T * u1, x2 + T * u2,
                     x3 + T * f + T * x2 * u1 + 0.5 * T * T * u1 * u2])


def chained_to_command(x2: float, u) -> np.ndarray:
    """
    Unicycle command (v, omega) realizing chained inputs u at heading tan(theta) = x2.

    :param x2: chained state x2 = tan(theta).
    :param u: chained inputs (u1, u2).
    :returns: (v, omega) = (u1 sqrt(1 + x2^2), u2 / (1 + x2^2)).
    """
    c2 = 1.0 + float(x2) * float(x2)
    return np.array([float(u[0]) * math.sqrt(c2), float(u[1]) / c2])


def command_to_chained(x2: float, cmd) -> np.ndarray:
    """
    Chained inputs (u1, u2) of a unicycle command (v, omega) at tan(theta) = x2.

    :param x2: chained state x2 = tan(theta).
    :param cmd: (v, omega).
    :returns: (u1, u2) = (v / sqrt(1 + x2^2), omega (1 + x2^2)).
    """
    c2 = 1.0 + float(x2) * float(x2)
    return np.array([float(cmd[0]) / math.sqrt(c2), float(cmd[1]) * c2])


def reference_inputs(ref_preview: np.ndarray, T: float) -> np.ndarray:
    """
    Estimate the reference inputs of a preview by finite differences.

    :param ref_preview: r_{k+1}..r_{k+N}, shape (N, 3), N >= 2.
    :param T: sample time [s].
    :returns: (u1r, u2r) for the stages 0..N-1, shape (N, 2): stage i >= 1 uses
        (r_{i+1} - r_i) / T, stage 0 (which would need r_k) repeats stage 1.
    """
    d = np.diff(ref_preview[:, :2], axis=0) / T
    return np.vstack([d[:1], d])


def kinematic_residual(ref_preview: np.ndarray, T: float) -> float:
    """
    Largest kinematic residual of a reference preview [m/s].

    For the sampled chained kinematics with x2 linear within a sample, r3 changes by
    (r2_i + r2_{i+1}) / 2 (r1_{i+1} - r1_i) exactly; the residual is the rest, divided by T.
    It is zero (to round-off) for a feasible reference and about jump / T at a step of r3.

    :param ref_preview: shape (N, 3).
    :param T: sample time [s].
    """
    r = ref_preview
    # a[1:] - a[:-1] is np.diff(a) (without its wrapper).
    res = (r[1:, 2] - r[:-1, 2]) - 0.5 * (r[1:, 1] + r[:-1, 1]) * (r[1:, 0] - r[:-1, 0])
    return float(np.maximum.reduce(np.abs(res)) / T) if res.size else 0.0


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


# ------------------------------------------------------------------------------ the MPC
class RobotMPC:
    """
    Linear time-varying MPC of the two-input chained robot, solved with OSQP (module docs).

    :param settings: validated :class:`RobotMPCSettings`.
    :param delay_samples: the input delay D it compensates [samples], 0..50 (module docs,
        *Input delay*); 0 = none.
    """

    def __init__(self, settings: RobotMPCSettings = RobotMPCSettings(),
                 delay_samples: int = 0):
        self.settings = s = settings
        self.delay = check_delay(delay_samples)
        # The (v, omega) returned by the last D steps, oldest first: the commands in flight.
        self._inflight = deque(maxlen=max(self.delay, 1))
        N = s.horizon
        self.N = N
        self._wheels = s.track_width > 0.0
        nz = 6 * N
        self.n_variables = nz
        self._build_cost()
        self._build_constraints()
        self.n_constraints = self._n_rows
        # Rows of the previous plan's inputs shifted by j samples, the last one repeated:
        # minimum(arange(N) + j, N - 1) for each j < N, built once.
        self._shift_index = [np.minimum(np.arange(N) + j, N - 1) for j in range(N)]
        from t3mpc_ros.core.qp import FastOSQP     # noqa: I100 (imported where it is used)
        self._solver = FastOSQP()
        self._solver.setup(
            P=self._P, q=np.zeros(nz), A=self._A, l=self._l.copy(), u=self._u.copy(),
            eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter, polishing=s.polish,
            warm_starting=True, verbose=False, scaling=OSQP_SCALING)
        self.counters = RobotMPCCounters()
        self.reset()

    # --------------------------------------------------------------- QP structure (once)
    def _build_cost(self):
        from scipy import sparse        # only where a QP is built (see mpc_paper)
        s, N = self.settings, self.N
        q = np.tile(np.asarray(s.q_weights, float), N)
        q[-3:] = s.terminal_weights
        rd = np.asarray(s.r_du, float)
        ru = np.asarray(s.r_u, float)
        # u_i appears in the rate terms i and i + 1 (u_{N-1} only in its own).
        count = np.full((N, 1), 2.0)
        count[-1] = 1.0
        du_diag = (count * rd + ru).reshape(-1)
        diag = np.concatenate([2.0 * q, 2.0 * du_diag, np.full(N, 2.0 * s.theta_slack_l2)])
        off_rows = 3 * N + np.arange(2 * (N - 1))
        off_vals = -2.0 * np.tile(rd, N - 1)
        rows = np.concatenate([np.arange(6 * N), off_rows])
        cols = np.concatenate([np.arange(6 * N), off_rows + 2])
        vals = np.concatenate([diag, off_vals])
        self._P = sparse.csc_matrix((vals, (rows, cols)), shape=(6 * N, 6 * N))
        self._q_state = 2.0 * q                   # times -r
        self._q_ru = 2.0 * np.tile(ru, N)         # times -u_ref
        self._q_rd0 = 2.0 * rd                    # times -u_prev (stage 0)
        self._q = np.zeros(6 * N)
        self._q[5 * N:] = s.theta_slack_l1

    def _build_constraints(self):
        from scipy import sparse
        s, N, T = self.settings, self.N, self.settings.T
        i_all = np.arange(N)
        i_pos = np.arange(1, N)

        def ix(i, j):                 # x_i, i = 1..N
            return 3 * (i - 1) + j

        def iu(i, j):                 # u_i, i = 0..N-1
            return 3 * N + 2 * i + j

        def isl(i):                   # s_i, i = 1..N
            return 5 * N + i - 1

        rows, cols, vals = [], [], []
        self._pos = {}
        count = [0]

        def add(name, r, c, v):
            r = np.asarray(r)
            n = r.size
            rows.append(r)
            cols.append(np.asarray(c))
            vals.append(np.broadcast_to(np.asarray(v, float), (n,)).copy())
            if name:
                # Contiguous positions: a slice writes them without fancy indexing.
                self._pos[name] = slice(count[0], count[0] + n)
            count[0] += n

        # Dynamics rows 3i + j define x_{i+1}.
        for j in range(3):
            add(None, 3 * i_all + j, ix(i_all + 1, j), 1.0)
        for j in range(2):
            add(None, 3 * i_all + j, iu(i_all, j), -T)
            add(None, 3 * i_pos + j, ix(i_pos, j), -1.0)
        add('b31', 3 * i_all + 2, iu(i_all, 0), 0.0)
        add('b32', 3 * i_all + 2, iu(i_all, 1), 0.0)
        add('a31', 3 * i_pos + 2, ix(i_pos, 0), 0.0)
        add('a32', 3 * i_pos + 2, ix(i_pos, 1), 0.0)
        add('a33', 3 * i_pos + 2, ix(i_pos, 2), 0.0)
        r0 = 3 * N
        self._r_ub = r0                           # input bounds, rows r0 + 2i + j
        for j in range(2):
            add(None, r0 + 2 * i_all + j, iu(i_all, j), 1.0)
        r0 += 2 * N
        self._r_acc = r0                          # accelerations, rows r0 + 2i + j
        add('acc_v', r0 + 2 * i_all, iu(i_all, 0), 0.0)
        add('acc_v_prev', r0 + 2 * i_pos, iu(i_pos - 1, 0), 0.0)
        add('acc_w', r0 + 2 * i_all + 1, iu(i_all, 1), 0.0)
        add('acc_w_prev', r0 + 2 * i_pos + 1, iu(i_pos - 1, 1), 0.0)
        r0 += 2 * N
        if self._wheels:
            self._r_wh = r0                       # wheels, rows r0 + 2i (+), r0 + 2i + 1 (-)
            add('wh_pv', r0 + 2 * i_all, iu(i_all, 0), 0.0)
            add('wh_pw', r0 + 2 * i_all, iu(i_all, 1), 0.0)
            add('wh_mv', r0 + 2 * i_all + 1, iu(i_all, 0), 0.0)
            add('wh_mw', r0 + 2 * i_all + 1, iu(i_all, 1), 0.0)
            r0 += 2 * N
        self._r_th = r0                           # heading, rows r0 + 2(i-1) (+ 1)
        i_st = np.arange(1, N + 1)
        add(None, r0 + 2 * (i_st - 1), ix(i_st, 1), 1.0)
        add(None, r0 + 2 * (i_st - 1), isl(i_st), -1.0)
        add(None, r0 + 2 * (i_st - 1) + 1, ix(i_st, 1), 1.0)
        add(None, r0 + 2 * (i_st - 1) + 1, isl(i_st), 1.0)
        r0 += 2 * N
        add(None, r0 + i_st - 1, isl(i_st), 1.0)   # s_i >= 0
        r0 += N
        self._n_rows = r0
        rows = np.concatenate(rows)
        cols = np.concatenate(cols)
        self._vals = np.concatenate(vals)
        nnz = rows.size
        # Fix the CSC pattern once: tag every entry with its position, convert, read back
        # the permutation.  Entries are unique (checked), so nothing is summed or dropped,
        # and a linearization value of exactly zero stays a structural nonzero.
        tags = sparse.coo_matrix((np.arange(1.0, nnz + 1.0), (rows, cols)),
                                 shape=(r0, 6 * N)).tocsc()
        if tags.nnz != nnz:
            raise RuntimeError('RobotMPC: duplicate constraint entries ({} of {})'.format(
                nnz - tags.nnz, nnz))
        tags.sort_indices()
        self._perm = (tags.data - 1.0).astype(np.intp)
        self._A_indices = tags.indices.copy()
        self._A_indptr = tags.indptr.copy()
        # Set-up values: a generic linearization (every varying entry nonzero) so that
        # OSQP's scaling sees representative magnitudes.
        nominal_x = np.tile([0.0, 0.1, 0.0], (N + 1, 1))
        nominal_u = np.tile([0.5 * s.v_max, 0.1], (N, 1))
        nominal_g = np.full((N, 3), 0.01)
        self._l = np.zeros(r0)
        self._u = np.zeros(r0)
        # m_0 = 1 (measured first stage), m_i = 1 - bound_margin (module docstring).
        self._margins = np.full(N, 1.0 - s.bound_margin)
        self._margins[0] = 1.0
        self._margin_v = self._margins * s.v_max
        self._margin_w = self._margins * s.omega_max
        self._constant_rows = False
        self._fill(nominal_x, nominal_u, np.zeros(N), nominal_g, np.zeros(2))
        self._A = sparse.csc_matrix((self._vals[self._perm], self._A_indices, self._A_indptr),
                                    shape=(r0, 6 * N))
        self.nnz_A = nnz

    # ------------------------------------------------------------------- per-step update
    def _fill(self, xb, ub, fb, gb, cmd_prev):
        """
        Write the linearization at (xb, ub) into the A values and the bounds l, u.

        :param xb: linearization states xb_0..xb_N, shape (N + 1, 3) (xb_0 measured).
        :param ub: linearization inputs, shape (N, 2).
        :param fb: fhat at xb_0..xb_{N-1}, shape (N,).
        :param gb: d fhat / dx at xb_0..xb_{N-1}, shape (N, 3).
        :param cmd_prev: last applied (v, omega).
        """
        s, N, T = self.settings, self.N, self.settings.T
        vals, pos, lo, hi = self._vals, self._pos, self._l, self._u
        x2 = xb[:N, 1]
        u1, u2 = ub[:, 0], ub[:, 1]
        tg = T * gb                               # T g, the three columns at once
        a31 = tg[:, 0]
        a32 = tg[:, 1] + T * u1
        a33 = 1.0 + tg[:, 2]
        tx2 = T * x2
        b31 = tx2 + 0.5 * T * T * u2
        b32 = 0.5 * T * T * u1
        # vals[...] = -b written in place (np.negative into the slice, no temporary).
        np.negative(b31, out=vals[pos['b31']])
        np.negative(b32, out=vals[pos['b32']])
        np.negative(a31[1:], out=vals[pos['a31']])
        np.negative(a32[1:], out=vals[pos['a32']])
        np.negative(a33[1:], out=vals[pos['a33']])
        # Affine term e_i = g3(xb_i, ub_i) - a_i . xb_i - b_i . ub_i, g3 the exact map.
        # The products T x2 u1 and (T^2 / 2) u1 u2 are (T x2) u1 and b32 u2: computed once.
        bend = b32 * u2
        g3 = xb[:N, 2] + T * fb + tx2 * u1 + bend
        e = g3 - a31 * xb[:N, 0] - a32 * x2 - a33 * xb[:N, 2] - b31 * u1 - bend
        # Dynamics rows: (x0_1, x0_2, e_0 + a_0 . x0) for stage 0, (0, 0, e_i) after it (the
        # zeros are written once, by _fill_constant_rows).
        x0 = xb[0]
        lo[2:3 * N:3] = e
        hi[2:3 * N:3] = e
        lo[0] = hi[0] = x0[0]
        lo[1] = hi[1] = x0[1]
        lo[2] = hi[2] = e[0] + a31[0] * x0[0] + a32[0] * x0[1] + a33[0] * x0[2]
        c = np.sqrt(1.0 + x2 * x2)
        ic2 = 1.0 / (c * c)
        r = self._r_ub
        hi[r:r + 2 * N:2] = self._margin_v / c              # m v_max / c
        hi[r + 1:r + 2 * N:2] = self._margin_w * c * c      # m omega_max c^2
        np.negative(hi[r:r + 2 * N], out=lo[r:r + 2 * N])
        vals[pos['acc_v']] = c
        np.negative(c[:-1], out=vals[pos['acc_v_prev']])
        vals[pos['acc_w']] = ic2
        np.negative(ic2[:-1], out=vals[pos['acc_w_prev']])
        r = self._r_acc
        # Only the first stage's acceleration rows move with the previous command.
        hi[r], lo[r] = s.a_max * T + cmd_prev[0], -(s.a_max * T) + cmd_prev[0]
        hi[r + 1], lo[r + 1] = s.alpha_max * T + cmd_prev[1], -(s.alpha_max * T) + cmd_prev[1]
        if self._wheels:
            half = 0.5 * s.track_width
            vals[pos['wh_pv']] = c
            vals[pos['wh_pw']] = half * ic2
            vals[pos['wh_mv']] = c
            vals[pos['wh_mw']] = -half * ic2
        if not self._constant_rows:
            self._fill_constant_rows()

    def _fill_constant_rows(self):
        """Write the rows of l, u that no linearization changes (once, at set-up)."""
        s, N, T = self.settings, self.N, self.settings.T
        lo, hi = self._l, self._u
        for j in range(2):                       # x1, x2 rows of the dynamics after stage 0
            lo[3 + j:3 * N:3] = 0.0
            hi[3 + j:3 * N:3] = 0.0
        r = self._r_acc
        hi[r + 2:r + 2 * N:2] = s.a_max * T
        hi[r + 3:r + 2 * N:2] = s.alpha_max * T
        lo[r + 2:r + 2 * N] = -hi[r + 2:r + 2 * N]
        if self._wheels:
            r = self._r_wh
            hi[r:r + 2 * N] = np.repeat(self._margins * s.wheel_speed_max, 2)
            lo[r:r + 2 * N] = -hi[r:r + 2 * N]
        r = self._r_th
        tmax = s.tan_theta_max
        lo[r:r + 2 * N:2] = -_OSQP_INF
        hi[r:r + 2 * N:2] = tmax
        lo[r + 1:r + 2 * N:2] = -tmax
        hi[r + 1:r + 2 * N:2] = _OSQP_INF
        r += 2 * N
        lo[r:r + N] = 0.0
        hi[r:r + N] = _OSQP_INF
        self._constant_rows = True

    def _rollout(self, x0, ub, estimate):
        """
        Linearization trajectory: ub applied to the exact discrete map from x0.

        :returns: (xb (N + 1, 3), fb (N,), gb (N, 3)), or None if the estimate returned a
            non-finite value somewhere.
        """
        N, T = self.N, self.settings.T
        clip = self.settings.gradient_clip
        kind, f0, g0, fn = estimate
        xb = np.empty((N + 1, 3))
        xb[0] = x0
        fb = np.empty(N)
        if kind == 'callable':
            # x1 and x2 are integrators: cumulative sums, no loop.
            xb[1:, 0] = x0[0] + T * ub[:, 0].cumsum()
            xb[1:, 1] = x0[1] + T * ub[:, 1].cumsum()
            x3 = float(x0[2])
            u1 = ub[:, 0].tolist()
            u2 = ub[:, 1].tolist()
            x2 = xb[:, 1].tolist()
            gb = np.empty((N, 3))
            for i in range(N):
                xb[i, 2] = x3
                value, grad = fn(xb[i].copy())
                value = float(value)
                grad = np.asarray(grad, float).reshape(3)
                if not (math.isfinite(value) and np.isfinite(grad).all()):
                    return None
                grad = np.clip(grad, -clip, clip)
                fb[i] = value
                gb[i] = grad
                x3 = x3 + T * value + T * x2[i] * u1[i] + 0.5 * T * T * u1[i] * u2[i]
            xb[N, 2] = x3
            return xb, fb, gb
        # First-order model about x0: f = f0 + g0 . (x - x0).  On Python floats, stage by
        # stage, the operations the array form does elementwise (numpy's cumsum adds in
        # order from the first entry): the same values, without ~30 numpy calls on 25
        # numbers.
        x10, x20, x30 = x0.tolist()
        # np.clip(g0, -clip, clip) on the three floats.
        g0 = [min(max(g, -clip), clip) for g in g0.tolist()]
        g1, g2, g3 = g0
        half_t2 = 0.5 * T * T
        x1s, x2s, x3s, values = [x10], [x20], [x30], []
        s1 = s2 = None
        x1, x2, x3 = x10, x20, x30
        for u1, u2 in ub.tolist():
            value = f0 + g1 * (x1 - x10) + g2 * (x2 - x20) + g3 * (x3 - x30)
            values.append(value)
            x3 = x3 + T * value + T * x2 * u1 + half_t2 * u1 * u2
            s1 = u1 if s1 is None else s1 + u1
            s2 = u2 if s2 is None else s2 + u2
            x1, x2 = x10 + T * s1, x20 + T * s2
            x1s.append(x1)
            x2s.append(x2)
            x3s.append(x3)
        xb[1:, 0] = x1s[1:]
        xb[1:, 1] = x2s[1:]
        xb[1:, 2] = x3s[1:]
        fb[:] = values
        gb = np.empty((N, 3))
        gb[:] = g0
        return xb, fb, gb

    def _linear_term(self, ref, uref, u_prev):
        N = self.N
        q = self._q
        q[:3 * N] = -self._q_state * ref.reshape(-1)
        q[3 * N:5 * N] = -self._q_ru * uref.reshape(-1)
        q[3 * N:3 * N + 2] -= self._q_rd0 * u_prev
        return q

    # --------------------------------------------------------------------- limits
    def _heading_guard(self, theta: float) -> Tuple[float, float]:
        """
        Interval of omega from which the heading can still be stopped within +-theta_max.

        Braking at the largest rate from omega > 0 gives omega - j alpha T on the following
        samples, so theta_max is respected on every future sample iff
        theta + B(omega) <= theta_max with B(omega) = T sum_{j >= 0} max(omega - j alpha T, 0)
        (theta' = omega with omega held over each sample, exact for the unicycle).  B is
        convex, increasing and piecewise linear: with m = floor(omega / (alpha T)),
        B = T (m + 1) omega - alpha T^2 m (m + 1) / 2, and B(m alpha T) = alpha T^2 m (m+1) / 2,
        which inverts in closed form.  If the previous command satisfied the guard, so does
        omega_prev - alpha T at the new heading (B(w) = T w + B(w - alpha T)): the guard and the
        acceleration box always intersect, which makes |theta| <= theta_max invariant.
        """
        s, T = self.settings, self.settings.T
        tmax = math.radians(s.theta_max_deg)
        a_t2 = s.alpha_max * T * T

        def largest(budget):
            if budget < 0.0:
                return budget / T                  # must turn back at once
            m = math.floor((math.sqrt(1.0 + 8.0 * budget / a_t2) - 1.0) / 2.0)
            return (budget + 0.5 * a_t2 * m * (m + 1)) / (T * (m + 1))

        return -largest(tmax + theta), largest(tmax - theta)

    def _limit(self, v, w, x2):
        """
        Apply the physical limits to a candidate (v, omega) at the measured heading.

        1. The acceleration box around the previous command intersected with the speed box
           (if they are disjoint, which only an out-of-bounds previous command can cause,
           the speed bound wins).
        2. The heading guard (:meth:`_heading_guard`) intersected with the omega interval;
           if they are disjoint (the heading was already beyond its braking curve), the
           interval's end nearest to the guard (brake as hard as allowed).
        3. The wheel diamond |v +- omega b/2| <= wheel_speed_max, by moving back along the
           segment towards an anchor inside every limit (the previous v with the omega of
           step 2 nearest to the previous omega, else the previous command, else zero); the
           boxes of steps 1-2 are convex, so the segment stays inside them.
        """
        s, T = self.settings, self.settings.T
        vp, wp = self.cmd_prev
        lo_v, hi_v = max(-s.v_max, vp - s.a_max * T), min(s.v_max, vp + s.a_max * T)
        if lo_v > hi_v:
            lo_v = hi_v = min(max(vp, -s.v_max), s.v_max)
        lo_w, hi_w = (max(-s.omega_max, wp - s.alpha_max * T),
                      min(s.omega_max, wp + s.alpha_max * T))
        if lo_w > hi_w:
            lo_w = hi_w = min(max(wp, -s.omega_max), s.omega_max)
        g_lo, g_hi = self._heading_guard(math.atan(x2))
        if max(lo_w, g_lo) <= min(hi_w, g_hi):
            lo_w, hi_w = max(lo_w, g_lo), min(hi_w, g_hi)
        elif g_hi < lo_w:
            hi_w = lo_w
        else:
            lo_w = hi_w
        v1 = min(max(v, lo_v), hi_v)
        w1 = min(max(w, lo_w), hi_w)
        if self._wheels:
            half = 0.5 * s.track_width
            wmax = s.wheel_speed_max
            tol = 1e-9 * (1.0 + wmax)             # round-off of the previous projection

            def inside(a, b):
                return abs(a) + half * abs(b) <= wmax + tol

            anchor = (0.0, 0.0)
            for a, b in ((vp, min(max(wp, lo_w), hi_w)), (vp, wp)):
                if lo_v <= a <= hi_v and inside(a, b):
                    anchor = (a, b)
                    break
            va, wa = anchor
            t = 1.0
            for sv, sw in ((1.0, half), (1.0, -half), (-1.0, -half), (-1.0, half)):
                ga = sv * va + sw * wa
                gc = sv * v1 + sw * w1
                if gc > wmax:
                    # The anchor is inside to within tol, so gc > ga unless both sit on the
                    # limit up to round-off (gc == ga then): go back to the anchor.
                    t = min(t, max(0.0, wmax - ga) / (gc - ga)) if gc > ga else 0.0
            if t < 1.0:
                t = max(0.0, t * (1.0 - 1e-12))
                v1, w1 = va + t * (v1 - va), wa + t * (w1 - wa)
        return float(v1), float(w1), float(max(abs(v1 - v), abs(w1 - w)))

    # ----------------------------------------------------------------------- public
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

    def set_time_limit(self, seconds: float) -> None:
        """Bound each QP's solve time [s, wall] (0: no bound); see :func:`osqp_time_limit`."""
        osqp_time_limit(self._solver, seconds)

    def ramp_down(self) -> np.ndarray:
        """
        Return the next command of a stop at the acceleration limits; forget the plan.

        (v, omega) move towards zero by at most a_max T and alpha_max T per call from the
        last command, so a stop ordered from outside (a watchdog) keeps the limits the QP
        keeps; the command is stored as the last one, and the next step linearizes afresh.
        """
        v, w = self._ramped()
        self.cmd_prev = (v, w)
        self.u_prev = command_to_chained(self._last_x2, np.array([v, w]))
        if self.delay:
            self._inflight.append(self.cmd_prev)
        self._plan_x = self._plan_u = None
        self._manoeuvre = None
        return np.array([v, w])

    def _ramped(self) -> Tuple[float, float]:
        """Return the last command moved towards zero by one sample at the acceleration limits."""
        s, T = self.settings, self.settings.T
        vp, wp = self.cmd_prev
        v = vp - min(max(vp, -s.a_max * T), s.a_max * T)
        w = wp - min(max(wp, -s.alpha_max * T), s.alpha_max * T)
        return min(max(v, -s.v_max), s.v_max), min(max(w, -s.omega_max), s.omega_max)

    def reset(self, cmd_prev=(0.0, 0.0)) -> None:
        """
        Forget the plan, the manoeuvre and the warm start; set the last applied command.

        :param cmd_prev: the (v, omega) the robot is executing now (default: at rest).  A
            command outside the speed bounds is accepted (e.g. from odometry) but then the
            next command cannot respect the acceleration bounds.
        """
        cmd = np.asarray(cmd_prev, float).reshape(2)
        if not np.isfinite(cmd).all():
            raise ValueError('RobotMPC.reset: cmd_prev = {!r} must be 2 finite numbers'.format(
                cmd_prev))
        self.cmd_prev = (float(cmd[0]), float(cmd[1]))
        self.u_prev = command_to_chained(0.0, cmd)
        self._inflight.clear()
        self._inflight.extend([self.cmd_prev] * self.delay)
        self._last_x2 = 0.0
        self._plan_x = None
        self._plan_u = None
        self._plan_shift = 0
        self._manoeuvre = None
        self._unreachable = (False, 0.0)     # (flag, goal heading) of the last step
        self._manoeuvre_step = 0
        self._attempts = 0
        self._solver.warm_start(x=np.zeros(self.n_variables))

    @staticmethod
    def _parse_estimate(estimate):
        """Return (kind, f0, g0, fn); kind 'value' or 'callable'."""
        if estimate is None:
            return 'value', 0.0, np.zeros(3), None
        if callable(estimate):
            return 'callable', 0.0, np.zeros(3), estimate
        if isinstance(estimate, (tuple, list)) and len(estimate) == 2:
            f0 = float(estimate[0])
            g0 = np.asarray(estimate[1], float)
            if g0.shape != (3,):
                raise ValueError('RobotMPC.step: the gradient of the estimate must have shape '
                                 '(3,), got {}'.format(g0.shape))
            return 'value', f0, g0, None
        raise ValueError('RobotMPC.step: estimate must be None, a callable x -> (fhat, grad) '
                         'or a pair (fhat, grad), got {!r}'.format(estimate))

    def step(self, x, ref_preview, u_ref_preview=None, estimate: Estimate = None) -> RobotStep:
        """
        Compute the command for the measured chained state x.

        The estimate of F + d is given in one of two ways:

        * a callable ``x -> (fhat, grad)`` (offline use, e.g. wrapping an
          :class:`~t3mpc_ros.core.fuzzy.OnlineEstimator`): evaluated at every stage of the
          linearization trajectory;
        * a pair ``(fhat, grad)`` at the current state (ROS use: the estimator node publishes
          both): the first-order model fhat + grad . (x - x_now) is used over the horizon.

        None means fhat = 0.

        :param x: chained state (x1 [m], x2 = tan theta, x3 [m]), shape (3,).
        :param ref_preview: references r_{k+1}..r_{k+N}, shape (N, 3).
        :param u_ref_preview: reference inputs (u1r, u2r) at stages k..k+N-1, shape (N, 2), or
            None to estimate them from the preview by finite differences
            (:func:`reference_inputs`).
        :param estimate: None, callable or (fhat, grad) as above; grad has shape (3,).
        :returns: a :class:`RobotStep`; the command is also stored as the previous command
            for the acceleration limits of the next step.
        :raises ValueError: on wrong shapes or an estimate of the wrong type.
        """
        t_start = time.perf_counter()
        s, N = self.settings, self.N
        x = np.asarray(x, float)
        ref = np.asarray(ref_preview, float)
        if x.shape != (3,):
            raise ValueError('RobotMPC.step: x has shape {}, expected (3,)'.format(x.shape))
        if ref.shape != (N, 3):
            raise ValueError('RobotMPC.step: ref_preview has shape {}, expected ({}, 3)'.format(
                ref.shape, N))
        uref = None
        if u_ref_preview is not None:
            uref = np.asarray(u_ref_preview, float)
            if uref.shape != (N, 2):
                raise ValueError('RobotMPC.step: u_ref_preview has shape {}, expected '
                                 '({}, 2)'.format(uref.shape, N))
        est = self._parse_estimate(estimate)
        self.counters.steps += 1
        self._plan_shift += 1
        # np.isfinite(...).all() on floats (the same test, without numpy's reductions).
        isfinite = math.isfinite
        finite = (all(map(isfinite, x.tolist())) and all(map(isfinite, ref.ravel().tolist()))
                  and (uref is None or all(map(isfinite, uref.ravel().tolist())))
                  and isfinite(est[1]) and all(map(isfinite, est[2].tolist())))
        if not finite:
            return self._reject(t_start)
        if self.delay:
            x, est = self._predict(x, est)
            if x is None:
                return self._reject(t_start)
            self.u_prev = command_to_chained(x[1], self.cmd_prev)
        self._last_x2 = float(x[1])
        if uref is None:
            uref = reference_inputs(ref, s.T)
        infeasibility = kinematic_residual(ref, s.T)
        infeasible = infeasibility > s.infeasible_tolerance
        if infeasible:
            self.counters.infeasible_reference += 1
        standstill, manoeuvre, ref, uref = self._standstill(x, ref, uref)
        if manoeuvre:
            infeasible_m = kinematic_residual(ref, s.T)
            infeasibility = max(infeasibility, infeasible_m)

        # Linearization inputs: the shifted previous plan, or the reference inputs.
        if self._plan_u is not None and self._plan_shift < N:
            ub = self._plan_u[self._shift_index[self._plan_shift]]
        else:
            ub = uref.copy()
        iterations, solve_time, solved, status = 0, 0.0, None, 'solved'
        lin = 0
        xb = None
        for _ in range(s.iterations):
            rolled = self._rollout(x, ub, est)
            if rolled is None:
                return self._reject(t_start)
            xb, fb, gb = rolled
            self._fill(xb, ub, fb, gb, self.cmd_prev)
            q = self._linear_term(ref, uref, self.u_prev)
            self._solver.update(q=q, l=self._l, u=self._u, Ax=self._vals[self._perm])
            t0 = time.perf_counter()
            result = self._solver.solve(raise_error=False)
            solve_time += time.perf_counter() - t0
            lin += 1
            iterations += int(result.info.iter)
            status = str(result.info.status)
            z = result.x
            if status not in USABLE or z is None or not np.isfinite(z).all():
                solved = None
                break
            solved = z
            ub = z[3 * N:5 * N].reshape(N, 2)
        c0 = math.sqrt(1.0 + x[1] * x[1])
        if solved is not None:
            plan_x = np.empty((N + 1, 3))             # vstack([x, states]) in place
            plan_x[0] = x
            plan_x[1:] = solved[:3 * N].reshape(N, 3)
            plan_u = solved[3 * N:5 * N].reshape(N, 2).copy()
            v_raw, w_raw = c0 * plan_u[0, 0], plan_u[0, 1] / (c0 * c0)
            fallback = False
            self._plan_x, self._plan_u, self._plan_shift = plan_x, plan_u, 0
            pred_x, pred_u = plan_x, plan_u
        else:
            fallback = True
            status = 'fallback_' + status.replace(' ', '_')
            self.counters.fallbacks += 1
            if self._plan_u is not None and self._plan_shift < N:
                u_next = self._plan_u[self._plan_shift]
                v_raw, w_raw = c0 * u_next[0], u_next[1] / (c0 * c0)
            else:
                v_raw = s.fallback_decay * self.cmd_prev[0]
                w_raw = s.fallback_decay * self.cmd_prev[1]
            pred_x = xb if xb is not None else np.tile(x, (N + 1, 1))
            pred_u = ub
        v, w, clip = self._limit(v_raw, w_raw, float(x[1]))
        return self._finish(v, w, float(x[1]), status, fallback, iterations, lin, solve_time,
                            t_start, pred_x, pred_u, standstill, manoeuvre, infeasible,
                            infeasibility, clip)

    # ------------------------------------------------------------------ internals
    def _finish(self, v, w, x2, status, fallback, iterations, lin, solve_time, t_start,
                pred_x, pred_u, standstill=False, manoeuvre=False, infeasible=False,
                infeasibility=0.0, clip=0.0):
        cmd = np.array([v, w])
        u = command_to_chained(x2, cmd)
        self.cmd_prev = (float(v), float(w))
        self.u_prev = u.copy()
        if self.delay:
            self._inflight.append(self.cmd_prev)
        clipped = bool(clip > CLIP_FLAG)
        c = self.counters
        if clipped:
            c.clipped += 1
        c.max_clip = max(c.max_clip, clip)
        c.last_status = status
        c.statuses[status] = c.statuses.get(status, 0) + 1
        return RobotStep(u, cmd, status, fallback, iterations, lin, solve_time,
                         time.perf_counter() - t_start, np.array(pred_x, float),
                         np.array(pred_u, float), standstill, manoeuvre, infeasible,
                         float(infeasibility), clipped, float(clip), *self._unreachable)

    def _reject(self, t_start):
        s, N = self.settings, self.N
        self.counters.rejected += 1
        self._unreachable = (False, 0.0)
        v, w = (0.0, 0.0) if s.reject_stop == 'zero' else self._ramped()
        nan_x = np.full((N + 1, 3), math.nan)
        nan_u = np.full((N, 2), math.nan)
        return self._finish(v, w, self._last_x2, 'rejected_nonfinite', True, 0, 0, 0.0,
                            t_start, nan_x, nan_u)

    def _standstill(self, x, ref, uref):
        """
        Detect the Brockett standstill case and run the manoeuvre (module docstring, (a)).

        :returns: (condition detected, manoeuvre active, reference, reference inputs).
        """
        s, N, T = self.settings, self.N, self.settings.T
        self._unreachable = (False, 0.0)
        # np.ptp (max - min) and np.max through the ufuncs' reductions (no Python wrappers).
        span = np.maximum.reduce(ref, axis=0) - np.minimum.reduce(ref, axis=0)
        ref_at_rest = (float(np.maximum.reduce(span)) <= s.standstill_speed * N * T
                       and float(np.maximum.reduce(np.abs(uref), axis=None))
                       <= s.standstill_speed)
        goal = ref[-1]
        if self._manoeuvre is not None:
            moved = float(np.max(np.abs(goal - self._manoeuvre.goal)))
            if (not ref_at_rest or moved > s.standstill_tolerance
                    or self._manoeuvre_step >= self._manoeuvre.steps):
                self._manoeuvre = None
            else:
                r, u = self._manoeuvre.preview(self._manoeuvre_step, N)
                self._manoeuvre_step += 1
                return False, True, r, u
        lateral = (x[2] - goal[2]) - goal[1] * (x[0] - goal[0])
        # Turning in place does not move x3: only the speed decides "at rest".
        at_rest = abs(self.cmd_prev[0]) <= s.standstill_speed
        condition = ref_at_rest and at_rest and abs(lateral) > s.standstill_tolerance
        if not condition:
            if not ref_at_rest or abs(lateral) <= s.standstill_tolerance:
                self._attempts = 0
            return False, False, ref, uref
        self.counters.standstill += 1
        if not goal_reachable(goal, s):
            # A robot may not hold this heading: no manoeuvre can end there, so none is
            # planned (the node warns, naming the heading).
            self.counters.unreachable_goal += 1
            self._unreachable = (True, goal_heading_deg(goal))
            return True, False, ref, uref
        if self._attempts >= s.standstill_max_attempts:
            return True, False, ref, uref
        self._attempts += 1
        self.counters.manoeuvres += 1
        self._manoeuvre = StandstillManoeuvre(x, goal, s)
        self._manoeuvre_step = 1
        self._plan_u = None            # linearize along the manoeuvre's inputs
        r, u = self._manoeuvre.preview(0, N)
        return True, True, r, u
