"""
The QP of the robot-mode MPC: its structure (built once), the per-step fill and the limits.

:class:`RobotQP` is the base of :class:`t3mpc_ros.core.mpc.robot.RobotMPC` (whose module
documents the formulation); it holds the parts that build and update the sparse QP and the
limits applied to its first move, so that the MPC's module keeps the step and its cases.
It has no constructor of its own: RobotMPC's sets ``settings``, ``N`` and the solver.
"""

import math
from typing import Tuple

import numpy as np

_OSQP_INF = 1.0e30


class RobotQP:
    """QP structure, per-step values and command limits of :class:`RobotMPC` (a base class)."""

    # --------------------------------------------------------------- QP structure (once)
    def _build_cost(self):
        from scipy import sparse        # only where a QP is built (see paper)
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
        N, T = self.N, self.settings.T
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
        self._set_up_pattern(rows, cols, vals)

    def _set_up_pattern(self, rows, cols, vals):
        """
        Fix the CSC pattern of A from its entries and build A at a generic linearization.

        :param rows: the row indices of the entries, a list of arrays.
        :param cols: their column indices, a list of arrays.
        :param vals: their values, a list of arrays.
        :raises RuntimeError: if two entries share a position.
        """
        from scipy import sparse
        s, N, r0 = self.settings, self.N, self._n_rows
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
