"""
Constrained MPC in the paper's form: feedback linearization (22) and the delta-u QP (31)-(54).

Model.  With the T3-FLS estimate fhat of F + d, the paper applies (22) so that the third
chained state obeys x3' = V + alpha x1 (23), and writes the closed loop as the linear model
(24)-(27)::

    x' = A x + B v,   A = [[0, 0, 0], [0, 0, 0], [alpha, 0, 0]],   B = I,   v = (u1, u2, V).

As ERRATA.md section 2 explains, this treats u1, u2 and V as three independent inputs.  On
the three-input plant (:class:`~t3mpc_ros.core.plants.PaperPlant`, x3' = F + d + u3) the
input applied to the third channel is u3 = V + alpha x1 - fhat, which reproduces (23) exactly
when fhat = F + d; that is the model the paper's figures show ("u1, u2, u3").  On the real
two-input plant, (22) has to turn V into u1 = (-fhat + V + alpha x1) / x2, which overrides the
MPC's own u1 and is singular at x2 = 0; :meth:`PaperMPC.two_input_command` does that with an
explicit guard (see its docstring) for comparison only.  Robot mode (``robot_mpc``) is the
controller for a real robot.

Discretization (28)-(30).  A is nilpotent (A @ A = 0), so e^{AT} = I + AT exactly, and the
exact input matrix is int_0^T e^{A tau} B dtau = T I + A T^2 / 2; the paper's (29) drops the
second term (B_d ~ B T).  ``discretization='exact'`` (default) uses the exact matrix,
``'paper'`` the printed approximation; they differ by alpha T^2 / 2 = 4e-4 in one entry.
The disturbance enters as D_d = [0, 0, d]^T T (30); ERRATA section 5 notes that (35) and (41)
need it, so the prediction carries it (``d_hat``, default 0 because fhat already cancels F + d).

Delta-u form (31)-(33).  With the augmented state xi_k = [x_k; v_{k-1}] (n + p = 6)::

    xi_{k+1} = At xi_k + Bt dv_k + Dt,   y_k = Ct xi_k,
    At = [[Ad, Bd], [0, I]],   Bt = [Bd; I],   Ct = [C, 0],   Dt = [Dd; 0].

Stacking ny predictions with nu moves (moves beyond nu are zero, i.e. v is held) gives (35)::

    Y = Phi xi + Gamma dV + Psi,

where Phi, Gamma (34)-(41) are built once in the constructor (the model is time invariant)
and Psi is the response to Dt.  The cost (44) with Q = W_y, R = W_u and R2 the weight on v::

    J = (Y - W)^T Q (Y - W) + dV^T R dV + V^T R2 V,   V = S dV + c v_{k-1}   (55)-(56)

is a QP in dV: 1/2 dV^T H dV + g^T dV with H = 2 (Gamma^T Q Gamma + R + S^T R2 S) and
g = 2 (Gamma^T Q (Phi xi + Psi - W) + S^T R2 c v_{k-1}).  The constraints (46)-(54) become
l <= A_c dV <= u with A_c = [I; S; Gamma] (bounds on dv, on v and on y).  H and A_c do not
change between steps, so OSQP is set up once and each step only updates q, l and u (and warm
starts from the previous solution).  With R2 = 0 and no active constraint the minimizer is
(43): dV = (Gamma^T Q Gamma + R)^-1 Gamma^T Q (W - Phi xi - Psi).

Output bounds, soft by default.  Hard bounds on the predicted y, as printed (50)-(54), make
the QP infeasible as soon as the plant is where the bounded inputs cannot bring the next
prediction back inside: an unknown disturbance, an estimate still learning, or bounds
tighter than the input limits allow.  Then no solution exists and only the fallback (which
ignores y) is left; measured on the pulse scenario with |x3| <= 0.5 (test_simulate), 186 of
300 steps were primal infeasible and |x3| reached 1.02.  With ``y_soft`` (default: no
fallback, |x3| <= 0.53 in the same run) each output channel j gets
a slack s_j >= 0 over the whole horizon, the rows become y - s <= y_max and y + s >= y_min,
and the cost adds y_slack_l1 sum(s) + y_slack_l2 s^T s.  The L1 term is an exact penalty:
for y_slack_l1 above the bound rows' multipliers the soft QP returns the hard solution (and
s = 0) whenever that exists (the default 1e3 did on every random instance of the tests, and
larger weights slowed OSQP down: median step 2.5 ms at 1e5), so nothing changes while the
bounds can be met; when they
cannot, the QP stays feasible, keeps the u and du bounds, and violates y as little as the
penalty allows.  ``y_soft: false`` keeps the printed hard form for comparison.
"""

from collections import deque
import math
import time
from typing import Optional

import numpy as np

from t3mpc_ros.core.delay import check_delay
from t3mpc_ros.core.mpc.paper_settings import (discrete_model, MPCCounters, MPCStep,
                                               PaperMPCSettings)
from t3mpc_ros.core.mpc.solver_limits import osqp_time_limit

_OSQP_INF = 1.0e30


class PaperMPC:
    """
    The paper's constrained MPC on the linearized model (24), solved with OSQP.

    :param settings: validated :class:`PaperMPCSettings`.
    """

    n = 3  #: states
    p = 3  #: inputs (u1, u2, V)
    q = 3  #: outputs

    def __init__(self, settings: PaperMPCSettings = PaperMPCSettings(),
                 delay_samples: int = 0):
        self.settings = settings
        s = settings
        #: The input delay compensated on the three-input plant (:meth:`step`), samples.
        self.delay = check_delay(delay_samples)
        self._inflight = deque([(0.0, 0.0, 0.0)] * self.delay, maxlen=max(self.delay, 1))
        n, p, q, ny, nu = self.n, self.p, self.q, s.ny, s.nu
        self._build_prediction()
        self.Q = np.diag(np.tile(np.asarray(s.q_weights, float), ny))
        self.R = np.diag(np.tile(np.asarray(s.r_weights, float), nu))
        self.R2 = np.diag(np.tile(np.asarray(s.r2_weights, float), nu))
        # (56): V = S dV + c v_prev.
        self.S = np.kron(np.tril(np.ones((nu, nu))), np.eye(p))
        self.c = np.kron(np.ones((nu, 1)), np.eye(p))
        self.H = 2.0 * (self.Gamma.T @ self.Q @ self.Gamma + self.R + self.S.T @ self.R2 @ self.S)
        self.H = 0.5 * (self.H + self.H.T)
        # Linear term pieces: g = G_res @ (Phi xi + Psi - W) + G_prev @ v_prev.
        self._G_res = 2.0 * self.Gamma.T @ self.Q
        self._G_prev = 2.0 * self.S.T @ self.R2 @ self.c
        # Unconstrained gain (43) generalized with R2: dV = -H^-1 g.
        self._H_inv = np.linalg.inv(self.H)
        self._has_y = bool(np.isfinite(s.y_min).any() or np.isfinite(s.y_max).any())
        self._soft = self._has_y and s.y_soft
        self.n_slack = q if self._soft else 0
        self.n_dv = nu * p
        # The QP's variables z = [dV; s]: H_qp, g_qp and A_c are those of the problem OSQP
        # solves (dV only, unless the output bounds are soft).
        if self._soft:
            E = np.tile(np.eye(q), (ny, 1))          # slack j relaxes output j at every row
            Z = np.zeros((nu * p, q))
            self.A_c = np.block([[np.eye(nu * p), Z], [self.S, Z], [self.Gamma, -E],
                                 [self.Gamma, E], [np.zeros((q, nu * p)), np.eye(q)]])
            self.H_qp = np.block([[self.H, Z], [Z.T, 2.0 * s.y_slack_l2 * np.eye(q)]])
            self._g_slack = np.full(q, s.y_slack_l1)
        else:
            blocks = [np.eye(nu * p), self.S] + ([self.Gamma] if self._has_y else [])
            self.A_c = np.vstack(blocks)
            self.H_qp = self.H
            self._g_slack = np.zeros(0)
        self._du_lo = np.tile(np.maximum(np.asarray(s.du_min, float), -_OSQP_INF), nu)
        self._du_hi = np.tile(np.minimum(np.asarray(s.du_max, float), _OSQP_INF), nu)
        self._u_lo = np.tile(np.maximum(np.asarray(s.u_min, float), -_OSQP_INF), nu)
        self._u_hi = np.tile(np.minimum(np.asarray(s.u_max, float), _OSQP_INF), nu)
        self._y_lo = np.tile(np.maximum(np.asarray(s.y_min, float), -_OSQP_INF), ny)
        self._y_hi = np.tile(np.minimum(np.asarray(s.y_max, float), _OSQP_INF), ny)
        # Constant parts of the step's vectors, built once (_terms fills the rest in place).
        self._tile = np.tile(np.arange(p), nu)               # v_prev[_tile] = tile(v_prev, nu)
        self._q_buf = np.concatenate([np.zeros(nu * p), self._g_slack])
        lower0, upper0 = self._bounds_lists(np.zeros(p), np.zeros(ny * q))
        self._l_buf = np.concatenate(lower0)
        self._u_buf = np.concatenate(upper0)
        self._has_prev_term = bool(np.any(self._G_prev))
        self._xi = np.empty(n + p)                           # [x; v_prev], written per step
        self._box = tuple(np.asarray(b, float).tolist() for b in (s.du_min, s.du_max,
                                                                  s.u_min, s.u_max))
        # scipy and the solver only where a QP is set up: the other nodes import this module
        # for its settings and need neither (scipy.sparse is most of the import time).
        from scipy import sparse
        from t3mpc_ros.core.mpc.qp import FastOSQP
        self._solver = FastOSQP()
        l0, u0 = self._bounds(np.zeros(p), np.zeros(ny * q))
        self._solver.setup(
            P=sparse.triu(sparse.csc_matrix(self.H_qp), format='csc'),
            q=np.zeros(self.n_dv + self.n_slack), A=sparse.csc_matrix(self.A_c), l=l0, u=u0,
            eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter, polishing=s.polish,
            warm_starting=True, verbose=False)
        self.counters = MPCCounters()
        self.v_prev = np.zeros(p)

    # ---------------------------------------------------------------- helpers
    def _build_prediction(self):
        """
        Build the augmented model (32) and the prediction matrices Phi, Gamma and Psi_unit.

        Sets ``Phi``, ``Gamma`` and ``Psi_unit`` (the output response to a unit d) from
        :func:`discrete_model` of the settings.
        """
        s = self.settings
        n, p, q, ny, nu = self.n, self.p, self.q, s.ny, s.nu
        Ad, Bd, Dd_unit = discrete_model(s)
        # Augmented model (32).
        At = np.block([[Ad, Bd], [np.zeros((p, n)), np.eye(p)]])
        Bt = np.vstack([Bd, np.eye(p)])
        Ct = np.hstack([np.eye(q), np.zeros((q, p))])
        Dt = np.concatenate([Dd_unit, np.zeros(p)])
        # Prediction matrices (39)-(41): Phi = [Ct At; ...; Ct At^ny], Gamma lower
        # block-triangular with blocks Ct At^(i-j) Bt, moves beyond nu held at zero.
        self.Phi = np.zeros((ny * q, n + p))
        self.Gamma = np.zeros((ny * q, nu * p))
        self.Psi_unit = np.zeros(ny * q)   # response of Y to a unit d over the horizon
        power = np.eye(n + p)
        markov = []                        # Ct At^i Bt, i = 0..ny-1
        dist = np.zeros(n + p)
        for i in range(ny):
            markov.append(Ct @ power @ Bt)
            dist = At @ dist + Dt
            power = At @ power
            self.Phi[i * q:(i + 1) * q] = Ct @ power
            self.Psi_unit[i * q:(i + 1) * q] = Ct @ dist
        for i in range(ny):
            for j in range(min(i + 1, nu)):
                self.Gamma[i * q:(i + 1) * q, j * p:(j + 1) * p] = markov[i - j]

    def _free_response(self, x, v_prev, d_hat):
        if x.shape != (self.n,) or v_prev.shape != (self.p,):
            raise ValueError('PaperMPC: x and v_prev must have shape (3,), got {} and {}'.format(
                x.shape, v_prev.shape))
        xi = self._xi                     # concatenate([x, v_prev]) in place
        xi[:self.n] = x
        xi[self.n:] = v_prev
        free = self.Phi @ xi
        if d_hat != 0.0:                  # + Psi 0 would only turn a -0.0 into +0.0
            free += self.Psi_unit * d_hat
        return free

    def _bounds(self, v_prev, free):
        lower, upper = self._bounds_lists(v_prev, free)
        return (np.maximum(np.concatenate(lower), -_OSQP_INF),
                np.minimum(np.concatenate(upper), _OSQP_INF))

    def _bounds_into(self, v_prev, free):
        """
        Write the bounds of :meth:`_bounds` into the preallocated l and u; return them.

        Only the rows that depend on the step change: u - c v_prev and, with output bounds,
        y - free (the du rows, the infinite sides and the slack rows stay as built).  The
        rows are not clamped to +-OSQP_INFTY as :meth:`_bounds` clamps them: the solver's
        ``update`` clamps them (:class:`~t3mpc_ros.core.mpc.qp.FastOSQP`, as osqp's own does),
        and clamping twice gives what clamping once does.
        """
        nu, p = self.settings.nu, self.p
        lo, hi = self._l_buf, self._u_buf
        cv = v_prev[self._tile]
        r = nu * p
        np.subtract(self._u_lo, cv, out=lo[r:2 * r])
        np.subtract(self._u_hi, cv, out=hi[r:2 * r])
        if self._has_y:
            n = free.size
            r = 2 * r
            if self._soft:
                # Rows [r, r + n): y - s <= y_max; rows [r + n, r + 2n): y + s >= y_min.
                np.subtract(self._y_hi, free, out=hi[r:r + n])
                np.subtract(self._y_lo, free, out=lo[r + n:r + 2 * n])
            else:
                np.subtract(self._y_lo, free, out=lo[r:r + n])
                np.subtract(self._y_hi, free, out=hi[r:r + n])
        return lo, hi

    def _bounds_lists(self, v_prev, free):
        cv = np.tile(v_prev, self.settings.nu)
        lower = [self._du_lo, self._u_lo - cv]
        upper = [self._du_hi, self._u_hi - cv]
        if self._soft:
            # y - s <= y_max and y + s >= y_min (one-sided rows), s >= 0.
            big = np.full_like(free, _OSQP_INF)
            lower += [-big, self._y_lo - free, np.zeros(self.n_slack)]
            upper += [self._y_hi - free, big, np.full(self.n_slack, _OSQP_INF)]
        elif self._has_y:
            lower.append(self._y_lo - free)
            upper.append(self._y_hi - free)
        return lower, upper

    def linear_term(self, x, v_prev, w, d_hat=0.0):
        """
        Return the QP's linear term g for state x, previous input v_prev and reference w.

        :param x: chained state, shape (3,).
        :param v_prev: previous decision vector (u1, u2, V), shape (3,).
        :param w: reference over the horizon, shape (ny, 3) (r_{k+1} .. r_{k+ny}).
        :param d_hat: disturbance estimate for the prediction (30).
        """
        return self._terms(x, v_prev, w, d_hat)[0]

    def _terms(self, x, v_prev, w, d_hat, into=False):
        """
        Return (g of dV, lower, upper): the step's linear term and constraint bounds.

        With ``into`` the bounds are the preallocated arrays that the next call overwrites
        (the solver copies them); otherwise fresh arrays.
        """
        x, v_prev = np.asarray(x, float), np.asarray(v_prev, float)
        free = self._free_response(x, v_prev, d_hat)
        g = self._G_res @ (free - np.asarray(w, float).reshape(-1))
        if self._has_prev_term:           # G_prev is zero without R2: + 0 changes nothing
            g += self._G_prev @ v_prev
        lower, upper = (self._bounds_into if into else self._bounds)(v_prev, free)
        return g, lower, upper

    def qp(self, x, v_prev, w, d_hat=0.0):
        """
        Return the QP solved for this step: (P, q, A, l, u) of min 1/2 z'Pz + q'z, l <= Az <= u.

        z = dV (shape (nu * 3,)), followed by the three output slacks when the output bounds
        are soft.  Dense arrays, for checking against another solver.
        """
        g, lower, upper = self._terms(x, v_prev, w, d_hat)
        return self.H_qp, np.concatenate([g, self._g_slack]), self.A_c, lower, upper

    def unconstrained(self, x, v_prev, w, d_hat=0.0) -> np.ndarray:
        """
        Return the unconstrained minimizer dV of the cost, (43) when R2 = 0.

        :returns: stacked moves, shape (nu * 3,).
        """
        return -self._H_inv @ self.linear_term(x, v_prev, w, d_hat)

    def _project(self, v_prev, dv):
        """Clip the first move to the dv box, then v to its box (always feasible)."""
        return np.array(self._project_list(v_prev.tolist(), dv.tolist())[0])

    def _project_list(self, v_prev, dv):
        """
        Return :meth:`_project` on lists of three floats, with the step's clip and active flag.

        One pass over the channels on floats: v = clip(v_prev + clip(dv, du box), u box)
        (np.clip's min(max())), the clip max |v - (v_prev + dv)| and whether v or v - v_prev
        is within 1e-6 of a bound.

        :returns: (v as a list, clip, active).
        """
        vl, clips, active = [], [], False
        for b, d, dlo, dhi, lo, hi in zip(v_prev, dv, *self._box):
            a = min(max(b + min(max(d, dlo), dhi), lo), hi)
            vl.append(a)
            clips.append(abs(a - (b + d)))
            active = active or (abs(a - lo) < 1e-6 or abs(a - hi) < 1e-6
                                or abs(a - b - dlo) < 1e-6 or abs(a - b - dhi) < 1e-6)
        return vl, max(clips), active

    # ------------------------------------------------------------------- step
    def set_time_limit(self, seconds: float) -> None:
        """Bound the QP's solve time [s, wall] (0: no bound); see :func:`osqp_time_limit`."""
        osqp_time_limit(self._solver, seconds)

    def reset(self, v_prev: Optional[np.ndarray] = None) -> None:
        """Forget the previous input (default: zero) and the warm start."""
        self.v_prev = np.zeros(self.p) if v_prev is None else np.asarray(v_prev, float).copy()
        self._solver.warm_start(x=np.zeros(self.n_dv + self.n_slack))
        if self.delay:
            # The three-input plant holds (u1, u2, u3) = (v1, v2, V + alpha x1 - fhat); at
            # rest (the default) all zero, else the v given with its u3 unknown: V.
            self._inflight.extend([tuple(self.v_prev.tolist())] * self.delay)

    def solve(self, x, w, d_hat: float = 0.0) -> MPCStep:
        """
        Solve the QP for state x and reference preview w; update v_prev.

        Non-finite x, w or d_hat are rejected: the decision vector becomes zero (the safe
        command) and the step reports ``rejected_nonfinite``.  Any OSQP status other than
        ``solved`` gives the fallback: the first move of the unconstrained solution projected
        onto the dv and v boxes, which is bounded by construction.

        :param x: chained state (x1, x2, x3), shape (3,).
        :param w: references r_{k+1} .. r_{k+ny}, shape (ny, 3).
        :param d_hat: disturbance for the prediction (30).
        :returns: an :class:`MPCStep` whose ``command`` equals ``v``.
        """
        parts = self._solve(x, w, d_hat)
        return MPCStep(parts[0], parts[0].copy(), *parts[1:])

    def _solve(self, x, w, d_hat):
        """Return the fields of :meth:`solve`'s MPCStep but the command, as a tuple."""
        s = self.settings
        x = np.asarray(x, float)
        w = np.asarray(w, float)
        self.counters.steps += 1
        if w.shape != (s.ny, 3):
            raise ValueError('reference preview has shape {}, expected ({}, 3)'.format(
                w.shape, s.ny))
        # np.isfinite(...).all() on floats (the same test, without numpy's reductions).
        isfinite = math.isfinite
        if not (all(map(isfinite, x.tolist())) and all(map(isfinite, w.ravel().tolist()))
                and isfinite(d_hat)):
            self.counters.rejected += 1
            self._count('rejected_nonfinite')
            self.v_prev = np.zeros(self.p)
            return np.zeros(self.p), 'rejected_nonfinite', True, 0, 0.0
        g, lower, upper = self._terms(x, self.v_prev, w, d_hat, into=True)
        self._q_buf[:self.n_dv] = g
        self._solver.update(q=self._q_buf, l=lower, u=upper)
        start = time.perf_counter()
        result = self._solver.solve(raise_error=False)
        elapsed = time.perf_counter() - start
        status = str(result.info.status)
        plan, slack = None, 0.0
        z = result.x
        if status == 'solved' and z is not None:
            zl = z.tolist()
            if all(map(isfinite, zl)):
                plan = np.array(z[:self.n_dv], float)
                dvl = zl[:self.p]
                if self.n_slack:
                    slack = max(0.0, max(zl[self.n_dv:]))
                    if slack > 1e-6:
                        self.counters.softened += 1
        fallback = plan is None
        if fallback:
            self.counters.fallbacks += 1
            dvl = (-self._H_inv @ g)[:self.p].tolist()
            status = 'fallback_' + status.replace(' ', '_')
        vl, clip, active = self._project_list(self.v_prev.tolist(), dvl)
        self.counters.max_clip = max(self.counters.max_clip, clip)
        v = np.array(vl)
        self.v_prev = v
        self._count(status)
        return (v, status, fallback, int(result.info.iter), elapsed, active, False, plan, clip,
                slack)

    def step(self, x, w, fhat: float, d_hat: float = 0.0) -> MPCStep:
        """
        One step for the three-input plant: command (u1, u2, u3) with u3 = V + alpha x1 - fhat.

        A non-finite fhat is treated as 0 (no compensation) and counted as rejected.

        :param x: chained state, shape (3,).
        :param w: references r_{k+1} .. r_{k+ny}, shape (ny, 3).
        :param fhat: estimate of F + d at x (T3-FLS).
        """
        if not math.isfinite(fhat):
            self.counters.rejected += 1
            fhat = 0.0
        if self.delay:
            x = self.predict_delayed(x, fhat)
        parts = self._solve(x, w, d_hat)
        v = parts[0]
        if parts[1] == 'rejected_nonfinite':
            if self.delay:
                self._inflight.append((0.0, 0.0, 0.0))
            return MPCStep(v, v.copy(), *parts[1:])
        u1, u2, V = v.tolist()
        u3 = V + self.settings.alpha * float(x[0]) - fhat
        if self.delay:
            self._inflight.append((u1, u2, u3))
        return MPCStep(v, np.array([u1, u2, u3]), *parts[1:])

    def set_delay(self, delay_samples: int) -> None:
        """Compensate ``delay_samples`` from the next step on (the newest commands kept)."""
        delay = check_delay(delay_samples)
        old = list(self._inflight)[-delay:] if delay and self.delay else []
        pad = [old[0] if old else (0.0, 0.0, 0.0)] * (delay - len(old))
        self.delay = delay
        self._inflight = deque(pad + old, maxlen=max(delay, 1))

    def predict_delayed(self, x, fhat: float) -> np.ndarray:
        """
        Return the state ``delay`` samples after x, through the commands in flight.

        The three-input plant's x1' = u1, x2' = u2, x3' = fhat + u3 with the inputs held and
        fhat frozen: exact when fhat = F + d is constant over the delay.

        With ``delay_samples`` = D the caller passes the reference of samples k + D + 1 ..
        to :meth:`step`, which plans from this state (core.mpc.robot, *Input delay*).
        """
        x1, x2, x3 = (float(v) for v in x)
        T = self.settings.T
        for u1, u2, u3 in list(self._inflight)[-self.delay:] if self.delay else ():
            x1, x2, x3 = x1 + T * u1, x2 + T * u2, x3 + T * (fhat + u3)
        return np.array([x1, x2, x3])

    def two_input_command(self, x, w, fhat: float, d_hat: float = 0.0) -> MPCStep:
        """
        One step for the real two-input plant with the paper's (22), for comparison.

        u1 = (-fhat + V + alpha x1) / x2 is singular at x2 = 0.  The guard replaces 1 / x2 by
        the damped inverse x2 / (x2^2 + x2_min^2), which equals 1 / x2 to within 1 % for
        |x2| > 10 x2_min and goes to zero (instead of infinity) as x2 -> 0, and then clips u1
        to [u_min, u_max] of channel 1.  Steps with |x2| < x2_min are counted as singular.
        ERRATA section 2 measured why this cannot work well: x1 is no longer controlled
        (the MPC's u1 is overridden).  Use robot mode on a real robot.
        """
        s = self.settings
        result = self.step(x, w, fhat, d_hat)
        if result.status == 'rejected_nonfinite':
            return MPCStep(result.v, np.zeros(2), result.status, True, 0, 0.0)
        x2 = float(x[1])
        numerator = result.command[2]             # -fhat + V + alpha x1
        u1 = numerator * x2 / (x2 * x2 + s.x2_min * s.x2_min)
        u1 = float(min(max(u1, s.u_min[0]), s.u_max[0]))     # np.clip on one float
        singular = abs(x2) < s.x2_min
        if singular:
            self.counters.singular += 1
        return MPCStep(result.v, np.array([u1, result.v[1]]), result.status, result.fallback,
                       result.iterations, result.solve_time, result.active, singular,
                       plan=result.plan, clip=result.clip, slack=result.slack)

    def _count(self, status):
        self.counters.last_status = status
        self.counters.statuses[status] = self.counters.statuses.get(status, 0) + 1
