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
import math
import time
from typing import Tuple

import numpy as np

from t3mpc_ros.core.delay import check_delay
from t3mpc_ros.core.mpc.chained import command_to_chained, kinematic_residual, reference_inputs
from t3mpc_ros.core.mpc.robot_delay import DelayCompensation
from t3mpc_ros.core.mpc.robot_qp import RobotQP
from t3mpc_ros.core.mpc.robot_settings import (CLIP_FLAG, Estimate, OSQP_SCALING, RobotMPCCounters,
                                               RobotMPCSettings, RobotStep, USABLE)
from t3mpc_ros.core.mpc.solver_limits import osqp_time_limit
from t3mpc_ros.core.mpc.standstill import goal_heading_deg, goal_reachable, StandstillManoeuvre


# ------------------------------------------------------------------------------ the MPC
class RobotMPC(DelayCompensation, RobotQP):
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
        from t3mpc_ros.core.mpc.qp import FastOSQP     # noqa: I100 (imported where it is used)
        self._solver = FastOSQP()
        self._solver.setup(
            P=self._P, q=np.zeros(nz), A=self._A, l=self._l.copy(), u=self._u.copy(),
            eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter, polishing=s.polish,
            warm_starting=True, verbose=False, scaling=OSQP_SCALING)
        self.counters = RobotMPCCounters()
        self.reset()

    # ----------------------------------------------------------------------- public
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
        s = self.settings
        x, ref, uref, est = self._checked(x, ref_preview, u_ref_preview, estimate)
        self.counters.steps += 1
        self._plan_shift += 1
        if not self._finite(x, ref, uref, est):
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
        solution = self._solve(x, ref, uref, est)
        if solution is None:
            return self._reject(t_start)
        xb, ub, solved, status, iterations, lin, solve_time = solution
        v_raw, w_raw, fallback, status, pred_x, pred_u = self._command(x, xb, ub, solved,
                                                                       status)
        v, w, clip = self._limit(v_raw, w_raw, float(x[1]))
        return self._finish(v, w, float(x[1]), status, fallback, iterations, lin, solve_time,
                            t_start, pred_x, pred_u, standstill, manoeuvre, infeasible,
                            infeasibility, clip)

    def _checked(self, x, ref_preview, u_ref_preview, estimate):
        """
        Check the shapes of :meth:`step`'s inputs and parse its estimate.

        :param x: chained state, shape (3,).
        :param ref_preview: references, shape (N, 3).
        :param u_ref_preview: reference inputs, shape (N, 2), or None.
        :param estimate: None, callable or (fhat, grad), as in :meth:`step`.
        :returns: (x, ref, uref, est) as float arrays (uref None if not given) and the parsed
            estimate (:meth:`_parse_estimate`).
        :raises ValueError: on wrong shapes or an estimate of the wrong type.
        """
        N = self.N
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
        return x, ref, uref, self._parse_estimate(estimate)

    @staticmethod
    def _finite(x, ref, uref, est):
        """Tell whether the checked inputs of a step (:meth:`_checked`) are all finite."""
        # np.isfinite(...).all() on floats (the same test, without numpy's reductions).
        isfinite = math.isfinite
        return (all(map(isfinite, x.tolist())) and all(map(isfinite, ref.ravel().tolist()))
                and (uref is None or all(map(isfinite, uref.ravel().tolist())))
                and isfinite(est[1]) and all(map(isfinite, est[2].tolist())))

    def _solve(self, x, ref, uref, est):
        """
        Linearize about a trajectory and solve the QP, settings.iterations times.

        :param x: chained state at the start of the horizon, shape (3,).
        :param ref: references r_{k+1}..r_{k+N}, shape (N, 3).
        :param uref: reference inputs, shape (N, 2).
        :param est: the parsed estimate (:meth:`_parse_estimate`).
        :returns: None if a rollout failed, else (xb, ub, solved, status, iterations, lin,
            solve_time): the last linearization (xb None if there was none), the QP's
            solution (None if the last solve was not usable), the solver status, the OSQP
            iterations summed, the linearizations done and the time in the solver [s].
        """
        s, N = self.settings, self.N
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
                return None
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
        return xb, ub, solved, status, iterations, lin, solve_time

    def _command(self, x, xb, ub, solved, status):
        """
        Turn the QP's solution, or its failure, into the raw command and the prediction.

        :param x: chained state at the start of the horizon, shape (3,).
        :param xb: the last linearization states, shape (N + 1, 3), or None.
        :param ub: the last linearization inputs, shape (N, 2).
        :param solved: the QP's solution, or None to fall back.
        :param status: the solver status of the last solve.
        :returns: (v_raw, w_raw, fallback, status, pred_x, pred_u): the command before the
            limits, whether it is a fallback, the status reported and the predicted
            states and inputs.  A solution becomes the new plan.
        """
        s, N = self.settings, self.N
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
        return v_raw, w_raw, fallback, status, pred_x, pred_u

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
