"""
Fuzzy sliding-mode baselines: the type-1 and interval type-2 controllers of Table 3.

The paper compares its MPC + T3-FLS with a "type-1 fuzzy based SMC [17]" and a "type-2 fuzzy
based SMC [16]" without saying how they were built or tuned (ERRATA section 6).  These are
the baselines of the package's comparison (``compare``): adaptive fuzzy sliding-mode
controllers for the same plants, with the same limits as the MPC and the same online fuzzy
identification of F + d (the package's :class:`~t3mpc_ros.core.fuzzy.OnlineEstimator`, rule
base of Table 2, recursive least squares; ``kind`` t1 or it2), so that the comparison
isolates the control law.

Sliding surfaces
----------------
Per tracked channel i, with e_i = z_i - r_i and the integral sigma_i = sum_j T e_i[j] (an
integral sliding surface: it removes a constant bias of the estimate)::

    s_i = e_i + lam_i sigma_i.

Reaching law
------------
The constant-plus-proportional rate law of Gao and Hung (1993) with a fuzzy switching map
psi in place of sign()::

    s_i' = -eta s_i - k psi(s_i / phi)

phi is the boundary layer.  psi is a one-input fuzzy system on x = s / phi clipped to [-1, 1],
three memberships N, Z, P centred at -1, 0, +1 (spread 1), consequents -1, 0, +1:

* type-1 (``t1``): triangular grades 1 - r; the centre-of-sets output is exactly
  ``psi(x) = clip(x, -1, 1)``, the saturation of the classic boundary-layer SMC (tested);
* interval type-2 (``it2``): upper grades 1 - r**a and lower grades 1 - r**(1/a)
  (a = ``alpha_it2``, the package's IT2 footprint), **Nie-Tan** type reduction (the average of
  the upper and lower firings as the firing, then centre of sets; no Karnik-Mendel
  iterations).  psi is odd, increasing, psi(+-1) = +-1, above x near 0 and below it near
  the edge (sup psi(x) / x = 1.302 for a = 2, measured by :func:`switching_gain`).

Outside the layer (|s| > phi) both give psi = sign(s): the full switching gain k.

Discrete implementation and the chattering bound
------------------------------------------------
The controller runs at T with the inputs held.  It chooses u so that the reaching law holds
exactly in discrete time (the derivation is per plant below)::

    s[k+1] = s[k] - T (eta s[k] + k psi(s[k] / phi)) + T Delta[k]

with Delta the error of the estimate of F + d over the sample (0 in the x1, x2 channels).
With L = sup_{x > 0} psi(x) / x, the settings require **rho = T (eta + k L / phi) <= 1**.  Then
in the unperturbed case (Delta = 0) |s| decreases at every step and s never changes sign:
once inside the layer it stays there, with no chattering at all (a test checks both and the
recursion itself to round-off).  Outside the layer |s| falls by at least T (k + eta phi) per
step, so the layer is reached within (|s0| - phi) / (T (k + eta phi)) steps.  With Delta != 0
the type-1 layer holds |s| ultimately within T max|Delta| / rho (when that is < phi), the
chattering band.  ``eta`` and ``k`` are settings; the comparison's tuning draws them through
rho in (0, 1] and the share of rho taken by eta, so every candidate meets the bound.

Paper mode (three inputs, :class:`PaperFuzzySMC`)
-------------------------------------------------
Plant z1' = u1, z2' = u2, z3' = F + d + u3, the same decision vector v = (u1, u2, V) as the
MPC, with u3 = V + alpha z1 - fhat, and the same bounds (u_min/u_max and du_min/du_max of the
scenario's ``mpc`` section) applied to v by the same projection (clip du, then v); the
saturation is counted, and the integral of a saturated channel is frozen (conditional
integration, against wind-up).  With r' = (r[k+1] - r[k]) / T (one sample of preview)::

    u_i = r_i' - lam e_i - eta s_i - k psi(s_i / phi)            (i = 1, 2)
    V   = r_3' - lam e_3 - eta s_3 - k psi(s_3 / phi) - alpha z1  (so u3 = that + alpha z1 - fhat)

Since z_i[k+1] - r_i[k+1] = e_i + T (u_i - r_i') exactly for held inputs,
s_i[k+1] = s_i + T (u_i - r_i' + lam e_i) = s_i - T (eta s_i + k psi): the reaching law, with
Delta = mean(F + d) - fhat in channel 3.

Robot mode (two inputs, :class:`RobotFuzzySMC`)
-----------------------------------------------
Plant z1' = u1, z2' = u2, z3' = F + d + z2 u1 (the chained robot or a unicycle).  x1 is
steered by u1 as above (surface s1 with lam).  x3 can only be steered through the heading
x2 while the robot moves, so the x3 surface s3 = e3 + lam3 sigma3 defines a desired heading::

    z2_des = (r3' - fhat - lam3 e3 - eta3 s3 - k3 psi(s3 / phi3)) / u1,

which makes s3' follow its reaching law when z2 = z2_des.  This outer loop acts through the
heading and its rate and acceleration limits, so it has its own (slower) eta3, k3, phi3
(nominal rate eta3 + k3 / phi3 = 1 1/s against 25 1/s for the inner surfaces), bounded by
the same rho3 = T (eta3 + k3 L / phi3) <= 1.  1 / u1 is replaced by the damped
inverse u1 / (u1^2 + u1_min^2) (singular at standstill: Brockett's condition, ERRATA
section 2), and z2_des is clamped to |z2| <= tan(theta_max).  z2 follows z2_des through a
first-order filter z2f' = (z2_des - z2f) / tau (dynamic surface control: z2f' is known
exactly, no derivative of a noisy estimate) with the surface s2 = z2 - z2f::

    u2 = z2f' - eta s2 - k psi(s2 / phi).

(u1, u2) are mapped to (v, omega) = (u1 sqrt(1 + z2^2), u2 / (1 + z2^2)) and limited by the
robot-mode MPC's own limiter (:meth:`~t3mpc_ros.core.mpc.robot_qp.RobotQP._limit`): |v|,
|omega|, their accelerations, the wheel speeds and the heading guard, exactly the limits
the MPC's commands satisfy.  The applied chained input is recomputed from the limited
command; how far the limits moved the command is reported as ``saturation``.

Bad input: a non-finite state, reference or estimate gives the zero command in paper mode
and a ramp to rest at the acceleration limits in robot mode, status 'rejected_nonfinite'.
The status of a computed command is 'solved' (no QP is involved; the word keeps the
closed loop's fallback count meaningful).
"""

from dataclasses import dataclass
import functools
import math
from typing import Optional

import numpy as np

from t3mpc_ros.core.fuzzy import membership_grades
from t3mpc_ros.core.mpc import (chained_to_command, command_to_chained, PaperMPCSettings, RobotMPC,
                                RobotMPCSettings)
from t3mpc_ros.core.settings import bounded, fail, require_choice, require_ranges

SMC_KINDS = ('t1', 'it2')
_CENTRES = (-1.0, 0.0, 1.0)
_CONSEQUENTS = np.array(_CENTRES)
#: A command moved by more than this by the limits counts as saturated (freezes integrals).
SATURATION_TOL = 1.0e-12


def switching_map(x, kind: str = 't1', alpha: float = 2.0) -> np.ndarray:
    """
    Return the fuzzy switching map psi(x) of the reaching law (module docstring).

    :param x: s / phi, any shape; clipped to [-1, 1] first (outside the layer psi = +-1).
    :param kind: 't1' (triangular grades, psi = clip(x, -1, 1)) or 'it2' (grades 1 - r**a and
        1 - r**(1/a), Nie-Tan type reduction).
    :param alpha: the IT2 exponent a (>= 1: upper grade 1 - r**a).
    :returns: psi(x), same shape as x, in [-1, 1].
    """
    x = np.clip(np.asarray(x, dtype=float), -1.0, 1.0)
    if kind == 't1':
        firing = membership_grades(x, _CENTRES, 1.0, 1.0, 1.0)
    else:
        # Nie-Tan: the firing interval [lower, upper] is replaced by its centre.
        firing = 0.5 * (membership_grades(x, _CENTRES, 1.0, 1.0, alpha)
                        + membership_grades(x, _CENTRES, 1.0, 1.0, 1.0 / alpha))
    # Adjacent supports overlap everywhere in [-1, 1], so the denominator is >= 1/2.
    return (firing @ _CONSEQUENTS) / firing.sum(axis=-1)


@functools.lru_cache(maxsize=32)
def switching_gain(kind: str = 't1', alpha: float = 2.0) -> float:
    """
    Return L = sup_{0 < x <= 1} psi(x) / x, the layer gain of the chattering bound.

    Measured on a grid of 4000 points (and 1 exactly for t1, where psi(x) = x): the bound
    rho = T (eta + k L / phi) <= 1 keeps every step of the unperturbed s on its side of 0.
    A 1 % margin covers the grid.
    """
    if kind == 't1':
        return 1.0
    x = np.linspace(1.0e-4, 1.0, 4000)
    return float(np.max(switching_map(x, kind, alpha) / x)) * 1.01


@dataclass(frozen=True)
class SMCSettings:
    """
    Settings of a fuzzy sliding-mode baseline (module docstring for the maths).

    :param kind: 't1' or 'it2': the type of the switching map (the estimator's kind is the
        scenario's ``estimator``; the comparison uses the same kind for both).
    :param T: sample time [s].
    :param lam: surface slope lam of s = e + lam sigma (paper mode: all channels; robot mode:
        x1) [1/s].
    :param lam3: robot mode: slope of the x3 surface [1/s].
    :param eta: proportional reaching rate [1/s].
    :param k: switching gain (units of s per second).
    :param phi: boundary-layer width (units of s).
    :param eta3: robot mode: eta of the x3 surface (the outer loop, slower than the heading).
    :param k3: robot mode: k of the x3 surface.
    :param phi3: robot mode: boundary layer of the x3 surface [m].
    :param alpha_it2: exponent a of the IT2 switching map's footprint (>= 1).
    :param sigma_max: bound on |lam sigma| (integral clamp, units of s).
    :param u1_min: robot mode: damping of 1 / u1 in the desired heading [m/s].
    :param tau: robot mode: time constant of the desired-heading filter [s].
    Cross-field rule: rho = T (eta + k L / phi) <= 1 (no chattering, module docstring).
    """

    kind: str = 't1'
    T: float = bounded(0.02, 1.0e-4, 1.0)
    lam: float = bounded(2.0, 1.0e-3, 1.0e3)
    lam3: float = bounded(1.0, 1.0e-3, 1.0e3)
    eta: float = bounded(12.5, 0.0, 1.0e4)
    k: float = bounded(0.625, 0.0, 1.0e4)
    phi: float = bounded(0.05, 1.0e-4, 100.0)
    eta3: float = bounded(0.5, 0.0, 1.0e4)
    k3: float = bounded(0.025, 0.0, 1.0e4)
    phi3: float = bounded(0.05, 1.0e-4, 100.0)
    alpha_it2: float = bounded(2.0, 1.0, 100.0)
    sigma_max: float = bounded(10.0, 0.0, 1.0e6)
    u1_min: float = bounded(0.05, 1.0e-6, 10.0)
    tau: float = bounded(0.2, 1.0e-3, 10.0)

    def __post_init__(self):
        """Validate every field and the chattering bound."""
        require_ranges(self)
        require_choice(self, 'kind', self.kind, SMC_KINDS)
        for name, rho in (('k', self.rho), ('k3', self.rho3)):
            if rho > 1.0 + 1e-12:
                fail(self, name, getattr(self, name), 'such that rho = T (eta + k L / phi) '
                     '<= 1 (here {:.4g}, L = {:.4g}: the discrete reaching law would '
                     'chatter)'.format(rho, switching_gain(self.kind, self.alpha_it2)))

    def _rate(self, eta: float, k: float, phi: float) -> float:
        return self.T * (eta + k * switching_gain(self.kind, self.alpha_it2) / phi)

    @property
    def rho(self) -> float:
        """Return T (eta + k L / phi), the discrete layer gain (<= 1)."""
        return self._rate(self.eta, self.k, self.phi)

    @property
    def rho3(self) -> float:
        """Return T (eta3 + k3 L / phi3), the layer gain of the robot's x3 surface."""
        return self._rate(self.eta3, self.k3, self.phi3)

    @classmethod
    def from_rate(cls, rho: float, share: float, rho3: Optional[float] = None,
                  **fields) -> 'SMCSettings':
        """
        Build settings with (eta, k) given by rho = T (eta + k L / phi) and eta's share.

        eta = share rho / T and k = (1 - share) rho phi / (T L): every rho in (0, 1] meets the
        chattering bound.  rho3 sets (eta3, k3) in the same way with phi3 and the same share
        (None keeps the defaults).  The other fields (kind, T, phi, ...) are passed on.
        """
        defaults = cls()
        get = fields.get
        L = switching_gain(get('kind', defaults.kind), get('alpha_it2', defaults.alpha_it2))
        T = get('T', defaults.T)
        fields.update(eta=share * rho / T,
                      k=(1.0 - share) * rho * get('phi', defaults.phi) / (T * L))
        if rho3 is not None:
            fields.update(eta3=share * rho3 / T,
                          k3=(1.0 - share) * rho3 * get('phi3', defaults.phi3) / (T * L))
        return cls(**fields)


@dataclass(frozen=True, eq=False)
class SMCStep:
    """
    One command of a sliding-mode baseline.

    :param command: what goes to the plant: (u1, u2, u3) in paper mode, (v, omega) for a
        unicycle, (u1, u2) for the chained robot.
    :param v: paper mode: the decision vector (u1, u2, V) the bounds apply to; robot mode:
        the applied chained inputs (u1, u2).
    :param s: the sliding variables (s1, s2, s3) before the step.
    :param saturation: max |applied - desired| over the channels (0 when no limit acted).
    :param status: 'solved' or 'rejected_nonfinite'.
    """

    command: np.ndarray
    v: np.ndarray
    s: np.ndarray
    saturation: float
    status: str


class _SlidingMode:
    """Reaching law and integral surfaces shared by both modes."""

    def __init__(self, settings: SMCSettings):
        self.settings = settings
        self.sigma = np.zeros(3)

    def reach(self, s, eta=None, k=None, phi=None) -> np.ndarray:
        """Return eta s + k psi(s / phi), elementwise (default: the settings' eta, k, phi)."""
        st = self.settings
        eta = st.eta if eta is None else eta
        k = st.k if k is None else k
        phi = st.phi if phi is None else phi
        return eta * s + k * switching_map(np.asarray(s, float) / phi, st.kind, st.alpha_it2)

    def _integrate(self, e, lam, frozen) -> None:
        """Add T e to sigma where not frozen, then clamp |lam sigma| <= sigma_max."""
        st = self.settings
        self.sigma = np.where(frozen, self.sigma, self.sigma + st.T * e)
        bound = st.sigma_max / np.maximum(lam, 1e-300)
        self.sigma = np.clip(self.sigma, -bound, bound)

    @staticmethod
    def _finite(*values) -> bool:
        return all(np.all(np.isfinite(np.asarray(v, float))) for v in values)


class PaperFuzzySMC(_SlidingMode):
    """
    Fuzzy SMC of the three-input paper model, bounded like the paper-mode MPC.

    :param settings: :class:`SMCSettings`.
    :param mpc: the scenario's :class:`~t3mpc_ros.core.mpc.PaperMPCSettings` (alpha and
        the bounds on v and delta-v).
    """

    def __init__(self, settings: SMCSettings, mpc: PaperMPCSettings):
        super().__init__(settings)
        if abs(settings.T - mpc.T) > 1e-12:
            fail(settings, 'T', settings.T, 'equal to the MPC sample time {}'.format(mpc.T))
        self.mpc = mpc
        self.v_prev = np.zeros(3)

    def step(self, z, r_now, r_next, fhat: float) -> SMCStep:
        """
        Return the command for state z, reference r[k] = r_now and r[k+1] = r_next.

        :param z: chained state, shape (3,).
        :param r_now: r[k], shape (3,).
        :param r_next: r[k+1], shape (3,).
        :param fhat: estimate of F + d at z.
        """
        st, m = self.settings, self.mpc
        if not self._finite(z, r_now, r_next, fhat):
            self.v_prev = np.zeros(3)
            zero = np.zeros(3)
            return SMCStep(zero, zero.copy(), np.full(3, math.nan), 0.0, 'rejected_nonfinite')
        z, r_now = np.asarray(z, float), np.asarray(r_now, float)
        e = z - r_now
        rdot = (np.asarray(r_next, float) - r_now) / st.T
        s = e + st.lam * self.sigma
        v_des = rdot - st.lam * e - self.reach(s)
        v_des[2] -= m.alpha * z[0]
        # The MPC's projection (PaperMPC._project): the du box first, then the v box.
        v = np.clip(self.v_prev + np.clip(v_des - self.v_prev, m.du_min, m.du_max),
                    m.u_min, m.u_max)
        moved = np.abs(v - v_des)
        self._integrate(e, st.lam, moved > SATURATION_TOL)
        self.v_prev = v
        command = np.array([v[0], v[1], v[2] + m.alpha * z[0] - fhat])
        return SMCStep(command, v.copy(), s, float(np.max(moved)), 'solved')


class RobotFuzzySMC(_SlidingMode):
    """
    Fuzzy SMC of the two-input chained robot, limited like the robot-mode MPC.

    :param settings: :class:`SMCSettings`.
    :param robot: the scenario's :class:`~t3mpc_ros.core.mpc.RobotMPCSettings` (the
        physical limits).
    :param unicycle: True to return (v, omega) (unicycle plant), False for (u1, u2).
    """

    def __init__(self, settings: SMCSettings, robot: RobotMPCSettings, unicycle: bool = True):
        super().__init__(settings)
        if abs(settings.T - robot.T) > 1e-12:
            fail(settings, 'T', settings.T, 'equal to the robot sample time {}'.format(robot.T))
        self.robot = robot
        self.unicycle = unicycle
        # The MPC object is used only for its limiter (_limit and cmd_prev), so that the
        # baseline's commands meet exactly the limits the MPC's commands meet.
        self._limiter = RobotMPC(robot)
        self.z2f: Optional[float] = None

    def _u1_available(self, u1_des: float, c: float) -> float:
        """u1 within the speed and acceleration boxes (what the limiter will allow)."""
        r, T = self.robot, self.robot.T
        vp = self._limiter.cmd_prev[0]
        lo, hi = max(-r.v_max, vp - r.a_max * T), min(r.v_max, vp + r.a_max * T)
        return min(max(c * u1_des, lo), max(lo, hi)) / c

    def step(self, z, r_now, r_next, fhat: float) -> SMCStep:
        """
        Return the command for state z, reference r[k] = r_now and r[k+1] = r_next.

        :param z: chained state (x1, tan theta, x3), shape (3,).
        :param r_now: r[k], shape (3,).
        :param r_next: r[k+1], shape (3,).
        :param fhat: estimate of F + d at z.
        """
        st, r = self.settings, self.robot
        if not self._finite(z, r_now, r_next, fhat):
            return self._reject()
        z, r_now = np.asarray(z, float), np.asarray(r_now, float)
        z2 = float(z[1])
        c = math.sqrt(1.0 + z2 * z2)
        e = z - r_now
        rdot = (np.asarray(r_next, float) - r_now) / st.T
        lam = np.array([st.lam, 0.0, st.lam3])
        s = e + lam * self.sigma
        if self.z2f is None:
            self.z2f = z2
        s[1] = z2 - self.z2f
        # x3 is the outer loop (through the heading): its own, slower, reaching law.
        reach = self.reach(s, np.array([st.eta, st.eta, st.eta3]), np.array([st.k, st.k, st.k3]),
                           np.array([st.phi, st.phi, st.phi3]))
        u1_des = rdot[0] - st.lam * e[0] - reach[0]
        u1 = self._u1_available(u1_des, c)
        z2_des = (rdot[2] - fhat - st.lam3 * e[2] - reach[2]) * u1 / (u1 * u1 + st.u1_min ** 2)
        bound = r.tan_theta_max
        clamped = abs(z2_des) > bound
        z2_des = min(max(z2_des, -bound), bound)
        z2f_dot = (z2_des - self.z2f) / st.tau
        u2_des = z2f_dot - reach[1]
        self.z2f += st.T * z2f_dot
        v_des, w_des = chained_to_command(z2, (u1_des, u2_des))
        v, w, moved = self._limiter._limit(v_des, w_des, z2)
        self._limiter.cmd_prev = (v, w)
        u = command_to_chained(z2, (v, w))
        frozen = np.array([abs(u[0] - u1_des) > SATURATION_TOL, True,
                           clamped or moved > SATURATION_TOL])
        self._integrate(e, lam, frozen)
        cmd = np.array([v, w]) if self.unicycle else u.copy()
        return SMCStep(cmd, u, s, float(moved), 'solved')

    def _reject(self) -> SMCStep:
        """Ramp to rest at the acceleration limits (as RobotMPC with reject_stop 'ramp')."""
        r, T = self.robot, self.robot.T
        vp, wp = self._limiter.cmd_prev
        v = vp - min(max(vp, -r.a_max * T), r.a_max * T)
        w = wp - min(max(wp, -r.alpha_max * T), r.alpha_max * T)
        self._limiter.cmd_prev = (v, w)
        x2 = 0.0 if self.z2f is None else self.z2f
        u = command_to_chained(x2, (v, w))
        cmd = np.array([v, w]) if self.unicycle else u.copy()
        return SMCStep(cmd, u, np.full(3, math.nan), 0.0, 'rejected_nonfinite')


__all__ = ('PaperFuzzySMC', 'RobotFuzzySMC', 'SMCSettings', 'SMCStep', 'SMC_KINDS',
           'switching_gain', 'switching_map')
