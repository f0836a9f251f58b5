"""
Paper-mode MPC: its settings, step result, counters and the discrete model (22) it predicts with.

The formulation is documented in :mod:`t3mpc_ros.core.mpc.paper`.
"""

from dataclasses import dataclass, field
import math
from typing import Optional

import numpy as np

from t3mpc_ros.core.settings import bounded, fail, MAX_WEIGHT, require_choice, require_ranges

INF = math.inf


def _vec3(obj, name, value, allow_inf=False):
    if len(value) != 3:
        fail(obj, name, value, 'a list of 3 numbers')
    for item in value:
        if isinstance(item, bool) or not isinstance(item, (int, float)) or math.isnan(item):
            fail(obj, name, value, 'a list of 3 numbers')
        if not allow_inf and not math.isfinite(item):
            fail(obj, name, value, 'a list of 3 finite numbers')


@dataclass(frozen=True)
class PaperMPCSettings:
    """
    Settings of the paper-mode MPC.

    Vectors of three are per input channel (u1, u2, V) or per output (x1, x2, x3).  Bounds
    may be +-inf (``.inf`` in YAML) for "no bound".

    :param q_weights: W_y diagonal per output (tiled over ny): three numbers in [0, 1e6].
    :param r_weights: W_u diagonal on delta-v per input (tiled over nu): three numbers in
        (0, 1e6] (the QP must be strictly convex).
    :param r2_weights: R2 diagonal on v itself (44): three numbers in [0, 1e6].
    :param u_min: lower bound on v = (u1, u2, V): three numbers <= 0 or -.inf, each < u_max.
    :param u_max: upper bound on v: three numbers >= 0 or .inf.
    :param du_min: lower bound on delta-v per sample: three numbers <= 0 or -.inf, each <
        du_max.
    :param du_max: upper bound on delta-v per sample: three numbers >= 0 or .inf.
    :param y_min: lower bound on predicted outputs: three numbers or -.inf, each < y_max.
    :param y_max: upper bound on predicted outputs: three numbers or .inf.
    :param y_soft: output bounds as soft constraints with one slack per output (see the
        module docstring); False gives the printed hard bounds (50)-(54).
    """

    # Scalar ranges (closed, as ROS parameter ranges are) are declared with bounded().
    T: float = bounded(0.02, 1.0e-4, 1.0)          #: sample time [s] (Table 2)
    alpha: float = bounded(2.0, -100.0, 100.0)     #: alpha of (22)-(24) (Table 2) [1/s]
    ny: int = bounded(10, 1, 200)                  #: prediction horizon [samples]
    nu: int = bounded(10, 1, 200)                  #: control horizon [samples], nu <= ny
    q_weights: tuple = (100.0, 100.0, 100.0)
    r_weights: tuple = (0.1, 0.1, 0.1)
    r2_weights: tuple = (0.0, 0.0, 0.0)
    u_min: tuple = (-INF, -INF, -INF)
    u_max: tuple = (INF, INF, INF)
    du_min: tuple = (-INF, -INF, -INF)
    du_max: tuple = (INF, INF, INF)
    y_min: tuple = (-INF, -INF, -INF)
    y_max: tuple = (INF, INF, INF)
    y_soft: bool = True                            #: soft output bounds (False: hard, printed)
    y_slack_l1: float = bounded(1.0e3, 0.0, 1.0e9)  #: L1 weight on the output slacks
    y_slack_l2: float = bounded(1.0e3, 1.0e-6, 1.0e9)  #: L2 weight on the output slacks
    discretization: str = 'exact'                  #: 'exact' or 'paper' (B_d = B T as printed)
    eps_abs: float = bounded(1.0e-5, 1.0e-12, 0.1)  #: OSQP absolute tolerance
    eps_rel: float = bounded(1.0e-5, 1.0e-12, 0.1)  #: OSQP relative tolerance
    max_iter: int = bounded(4000, 1, 1000000)      #: OSQP iteration limit
    polish: bool = False                           #: OSQP solution polishing
    x2_min: float = bounded(0.05, 1.0e-6, 1.0)     #: |x2| below which (22) counts as singular

    def __post_init__(self):
        require_ranges(self)
        if self.nu > self.ny:
            fail(self, 'nu', self.nu, '<= ny ({})'.format(self.ny))
        for name in ('q_weights', 'r_weights', 'r2_weights'):
            _vec3(self, name, getattr(self, name))
            if min(getattr(self, name)) < 0.0 or max(getattr(self, name)) > MAX_WEIGHT:
                fail(self, name, getattr(self, name), 'non-negative weights <= {:g}'.format(
                    MAX_WEIGHT))
        if min(self.r_weights) <= 0.0:
            fail(self, 'r_weights', self.r_weights, 'positive (the QP must be strictly convex)')
        for low, high in (('u_min', 'u_max'), ('du_min', 'du_max'), ('y_min', 'y_max')):
            _vec3(self, low, getattr(self, low), allow_inf=True)
            _vec3(self, high, getattr(self, high), allow_inf=True)
            for a, b in zip(getattr(self, low), getattr(self, high)):
                if not a < b:
                    fail(self, high, getattr(self, high),
                         'greater than {} = {} element by element'.format(low, getattr(self, low)))
        for a, b in zip(self.u_min, self.u_max):
            if not a <= 0.0 <= b:
                fail(self, 'u_min', self.u_min, 'such that u_min <= 0 <= u_max (zero is the '
                     'safe command)')
        for a, b in zip(self.du_min, self.du_max):
            if not a <= 0.0 <= b:
                fail(self, 'du_min', self.du_min, 'such that du_min <= 0 <= du_max')
        require_choice(self, 'discretization', self.discretization, ('exact', 'paper'))


@dataclass(frozen=True)
class MPCStep:
    """
    Result of one MPC step.

    ``v`` is the decision vector (u1, u2, V) after the step (what the bounds apply to);
    ``command`` is what goes to the plant: (u1, u2, u3) for the three-input plant
    (:meth:`PaperMPC.step`) or (u1, u2) from :meth:`PaperMPC.two_input_command`.
    ``plan`` is the QP's whole solution dV as the solver returned it (None when it was not
    used); ``v`` is its first move projected onto the du and u boxes, and ``clip`` says how
    far that projection moved it (max abs change; solver round-off for a solved QP).
    """

    v: np.ndarray
    command: np.ndarray
    status: str            #: 'solved', or the reason of a fallback / rejection
    fallback: bool         #: True when the QP was not solved and a bounded fallback was used
    iterations: int
    solve_time: float      #: wall time of the QP solve [s]
    active: bool = False   #: some bound active (within 1e-6) at the first move
    singular: bool = False  #: (22) near its x2 = 0 singularity (two-input command only)
    plan: Optional[np.ndarray] = None  #: QP solution dV, shape (nu * 3,), before projection
    clip: float = 0.0      #: max |v - (v_prev + first move)| made by the projection
    slack: float = 0.0     #: largest output slack (soft y bounds): how far y may be exceeded


@dataclass
class MPCCounters:
    """Running counts, reported on /diagnostics by the controller node."""

    steps: int = 0
    fallbacks: int = 0
    rejected: int = 0
    singular: int = 0
    max_clip: float = 0.0  #: largest MPCStep.clip so far
    softened: int = 0      #: steps whose plan exceeds the output bounds (slack > 1e-6)
    last_status: str = ''
    statuses: dict = field(default_factory=dict)


def discrete_model(settings: PaperMPCSettings):
    """
    Return (Ad, Bd, Dd_unit) of (28)-(30) for the linear model (24).

    Dd_unit is the response of the state to a unit disturbance d over one sample.
    """
    T, alpha = settings.T, settings.alpha
    A = np.zeros((3, 3))
    A[2, 0] = alpha
    Ad = np.eye(3) + A * T                       # exact: A is nilpotent
    if settings.discretization == 'exact':
        Bd = np.eye(3) * T + A * T * T / 2.0     # int_0^T (I + A tau) dtau
    else:
        Bd = np.eye(3) * T                       # (29) as printed
    Dd_unit = np.array([0.0, 0.0, T])            # (30): D_d = [0, 0, d]^T T
    return Ad, Bd, Dd_unit
