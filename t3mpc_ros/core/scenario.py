"""
Scenarios and the ROS-free closed loop: reference -> T3-FLS + MPC -> plant -> estimator.

A scenario is a mapping (usually a YAML file in ``config/scenarios``) with these keys, each
section filled into the settings dataclass of the matching core module (unknown keys are
errors, missing keys take the documented defaults)::

    name, description        free text
    duration: 25.0           simulated time [s]
    settle_time: 2.0         RMSE "after settling" ignores t < settle_time [s]
    model: paper             'paper' (paper-mode MPC, eqs. 22-54) or 'robot' (robot-mode LTV MPC)
    estimator: t3            't3', 'it2', 't1' fuzzy estimate of F + d, or 'none' (fhat = 0)
    plant: {...}             PlantSettings (model chained | paper | unicycle, x0, F, d, T)
    reference: {...}         ReferenceSettings
    mpc: {...}               PaperMPCSettings (model: paper)
    robot_mpc: {...}         RobotMPCSettings (model: robot)
    fuzzy: {...}             FuzzySettings (kind is set from ``estimator``)
    rls: {...}               EstimatorSettings
    divergence_error: 50.0   the run stops as diverged when |z_i - r_i| exceeds it [m]
    max_fallback_share: 0.1  a run whose share of fallback steps exceeds it is flagged
    delay_samples: 0         the input delay [samples] the controller compensates and the
                             estimator pairs its inputs with (robot mode; 0 = none; the
                             plant's own delay is plant.input_delay, core.delay)

Bounds (docs/errors.md): duration <= MAX_DURATION (one day of simulated time) and at least
one sample after settle_time.  A run *diverges* when the plant state becomes non-finite
(or the plant cannot evaluate its dynamics there), or when a chained state is farther than
``divergence_error`` from the reference; :class:`ClosedLoop` then stops and says why
(``stop_reason`` 'diverged', ``divergence`` the sample, state and value).

:class:`ClosedLoop` runs one sample at a time in exactly the order the ROS graph does
(state k -> estimate k -> command k -> plant step -> estimator update with (x_k, u_k, x_k+1)),
so that a lockstep ROS run can be compared with it number for number.
"""

from collections import deque
from dataclasses import dataclass, field, replace
import gc
import math
import time
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from t3mpc_ros.core.fuzzy import identification_target, OnlineEstimator
from t3mpc_ros.core.mpc import chained_to_command, command_to_chained, PaperMPC, RobotMPC
from t3mpc_ros.core.plants import make_plant, unicycle_to_chained
from t3mpc_ros.core.quantised import quantised_pose, QuantisedState
from t3mpc_ros.core.references import make_reference
# The settings and their parsing live in core.scenario_settings; their names stay importable
# from here (noqa: re-exported, not used in this module).
from t3mpc_ros.core.scenario_settings import (DIVERGENCE_ERROR, DIVERGENCE_ERROR_RANGE,  # noqa
                                              ESTIMATORS, MAX_DURATION, MAX_FALLBACK_SHARE,
                                              MODELS, Scenario, scenario_from_mapping)
from t3mpc_ros.core.stats import median_p99


@dataclass
class Trace:
    """Per-sample record of a run; arrays are filled by :class:`ClosedLoop`."""

    t: List[float] = field(default_factory=list)
    z: List[np.ndarray] = field(default_factory=list)         # chained state at k
    r: List[np.ndarray] = field(default_factory=list)         # reference at k
    u: List[np.ndarray] = field(default_factory=list)         # command sent to the plant
    v: List[np.ndarray] = field(default_factory=list)         # MPC decision vector
    fhat: List[float] = field(default_factory=list)           # estimate of F + d at k
    truth: List[float] = field(default_factory=list)          # true F + d at k
    compute: List[float] = field(default_factory=list)        # controller + estimator [s]
    status: List[str] = field(default_factory=list)
    pose: List[np.ndarray] = field(default_factory=list)      # unicycle pose, if any
    # How far the bounds moved the QP's first move (paper: the box projection; robot: the
    # limits on (v, omega)); only a ClosedLoop records it (a bag does not carry it).
    clip: List[float] = field(default_factory=list)
    # The command in force before the first sample (MPC decision vector and command sent,
    # as v and u): None means at rest, as a ClosedLoop starts.  A real-time patrol starts
    # with the robot already moving (it drove to the held first reference sample while
    # the start gate was closed), so the rates of its first sample are taken from these.
    v_before: Optional[np.ndarray] = None
    u_before: Optional[np.ndarray] = None
    z_before: Optional[np.ndarray] = None      # the chained state it answered
    # Samples from each entry's predecessor (the first: from the one before the run); None
    # means 1 for every entry, as a ClosedLoop runs.  A real-time plant that caught up after
    # a late tick integrated several samples but published only the last state: the change
    # between two entries then took that many samples, and the rates are taken over them.
    gaps: Optional[List[int]] = None

    def arrays(self) -> Dict[str, np.ndarray]:
        """Return the trace as numpy arrays."""
        out = {name: np.asarray(getattr(self, name)) for name in
               ('t', 'z', 'r', 'u', 'v', 'fhat', 'truth', 'compute')}
        out['status'] = np.asarray(self.status, dtype=object)
        if self.pose:
            out['pose'] = np.asarray(self.pose)
        return out


def make_estimator(scenario: Scenario) -> Optional[OnlineEstimator]:
    """Return the scenario's online estimator, or None for ``estimator: none``."""
    if scenario.estimator == 'none':
        return None
    return OnlineEstimator(scenario.fuzzy, scenario.rls)


def make_controller(scenario: Scenario):
    """Return the scenario's MPC (PaperMPC or RobotMPC)."""
    if scenario.model == 'paper':
        return PaperMPC(scenario.mpc, scenario.delay_samples)
    return RobotMPC(scenario.robot_mpc, scenario.delay_samples)


def horizon(scenario: Scenario) -> int:
    """Return the reference preview length the controller needs."""
    return scenario.mpc.ny if scenario.model == 'paper' else scenario.robot_mpc.horizon


def target_model(plant_model: str) -> str:
    """Identification-target model for a plant model (see fuzzy.identification_target)."""
    return 'paper' if plant_model == 'paper' else 'chained'


def divergence(scenario: Scenario, t: float, z: Any, r: Any) -> str:
    """
    Return why the chained state z at time t has diverged from the reference r, or ''.

    The definition of a diverged run, shared by ``simulate`` (:class:`ClosedLoop`) and
    ``bringup`` (each state the graph publishes): a non-finite state (the plant also makes
    its state NaN when it cannot evaluate its dynamics, e.g. cos(inf)), or a chained state
    farther than the scenario's ``divergence_error`` from the reference.  Checked for every
    state after the initial one.
    """
    limit = scenario.divergence_error
    # The common case on floats (a check per sample): within the bound and finite.  A NaN
    # or inf fails the comparison and takes the path below, which says why.
    if all(abs(float(a) - float(b)) <= limit for a, b in zip(z, r)):
        return ''
    z = np.asarray(z, float)
    if not np.isfinite(z).all():
        return 'the plant state became non-finite, {}, at t = {:.6g} s'.format(z.tolist(), t)
    error = np.abs(z - np.asarray(r, float))
    worst = int(np.argmax(error))
    if not error[worst] <= limit:      # also True for NaN in r
        return '|x{} - r{}| = {:.6g} > divergence_error = {:.6g} at t = {:.6g} s'.format(
            worst + 1, worst + 1, float(error[worst]), limit, t)
    return ''


def applied_chained(sent, x2: float, plant_model: str) -> np.ndarray:
    """
    Return the chained inputs a command acts with at tan(theta) = x2 (the input delay).

    :param sent: (x2 of the state it answered, its chained inputs there), as the controller
        published them.  A unicycle applies the (v, omega) they stand for, whose chained
        inputs at the heading it has when the command acts differ (u1 = v cos theta, u2 =
        omega / cos^2 theta); a chained plant applies the chained inputs as they are.
    """
    x2_sent, u = sent
    if plant_model != 'unicycle':
        return u
    return command_to_chained(x2, chained_to_command(x2_sent, u))


class ClosedLoop:
    """
    The closed loop of one scenario, one sample at a time.

    :param scenario: a validated :class:`Scenario`.
    :param key: optional secret for a keyed chaotic reference (never stored in YAML).
    :param patrol_id: patrol id for the keyed reference.
    :param state_gap_period: every ``state_gap_period``-th sample (k > 0) has no state, as
        the radio's SEAL ticks (10; docs/protocol.md): nothing answers it, the estimator
        learns from neither sample beside it, and the plant gets the robot-mode plan's next
        move (:meth:`RobotMPC.planned_next`) or, with ``gap_fill`` 'hold' and in paper
        mode, the last command again.  0 (default): a state at every sample.
    :param gap_fill: 'plan' or 'hold', as above.
    :param state_resolution: the quantum of the pose the states come from, as the radio's
        telemetry (0.001: 1 mm, 1 mrad); the controller sees the rounded pose, the estimator
        learns from :class:`~t3mpc_ros.core.quantised.QuantisedState` over the inputs
        applied, as the estimator node with ``state_resolution``.  Unicycle plants only;
        0 (default): the exact state.
    :param filter_states: False: the estimator learns from the rounded states themselves
        (the contrast; as the node with ``state_resolution`` 0 on the radio path).
    """

    def __init__(self, scenario: Scenario, key: Optional[bytes] = None, patrol_id: str = '',
                 state_gap_period: int = 0, gap_fill: str = 'plan',
                 state_resolution: float = 0.0, filter_states: bool = True):
        if isinstance(state_gap_period, bool) or not isinstance(state_gap_period, int) or \
                not 0 <= state_gap_period <= 1000 or state_gap_period == 1:
            raise ValueError('state_gap_period = {!r} is invalid: must be 0 (none) or an '
                             'integer in [2, 1000]'.format(state_gap_period))
        if gap_fill not in ('plan', 'hold'):
            raise ValueError("gap_fill = {!r} is invalid: must be 'plan' or 'hold'".format(
                gap_fill))
        if state_resolution and scenario.plant.model != 'unicycle':
            raise ValueError('state_resolution = {!r} needs a unicycle plant (a pose to '
                             'round), not {!r}'.format(state_resolution, scenario.plant.model))
        self.state_gap_period = state_gap_period
        self.gap_fill = gap_fill
        # The estimator's view of a rounded pose (None: it sees the state as it is).
        self.resolution = float(state_resolution)
        self.quantised = QuantisedState(self.resolution if filter_states else 0.0,
                                        scenario.plant.T) if state_resolution else None
        self._z_estimator: Optional[np.ndarray] = None
        self.gaps = 0                 # samples without a state so far
        self.scenario = scenario
        self.plant = make_plant(scenario.plant)
        self.reference = make_reference(scenario.reference, key=key, patrol_id=patrol_id)
        self.estimator = make_estimator(scenario)
        self.controller = make_controller(scenario)
        self.n = horizon(scenario)
        self.u_prev = np.zeros(self.plant.n_inputs)      # last command applied
        self.u_chained_prev = np.zeros(3 if scenario.plant.model == 'paper' else 2)
        # delay_samples = D: the controller plans for sample k + D, and the estimator pairs
        # the sample [k, k + 1] with the command of sample k - D (the chained commands of
        # the last D + 1 samples, oldest first; at rest before the first), as the nodes do.
        self.delay = scenario.delay_samples
        self._sent = deque([(0.0, self.u_chained_prev.copy())] * (self.delay + 1),
                           maxlen=self.delay + 1)
        self.trace = Trace()
        self.k = 0
        self.ok = True
        self.stop_reason = ''
        self.divergence = ''          # why the run diverged (sample, state, value), if it did
        # Robot mode: (steps, heading [deg] of the last) standstill goals the MPC refused
        # because their heading is beyond theta_max_deg (the controller node WARNs).
        self.refused_goals = (0, None)

    def estimate(self, z: np.ndarray):
        """
        Return (fhat, gradient) of the estimator at z (zeros without an estimator).

        The paper-mode MPC uses fhat only, so its gradient (2 n_inputs more evaluations of
        the basis) is computed for robot mode only; the estimator node still publishes it.
        """
        if self.estimator is None:
            return 0.0, np.zeros(3)
        fhat = self.estimator.predict(z, self.u_chained_prev)
        if self.scenario.model == 'paper':
            return fhat, np.zeros(3)
        return fhat, self.estimator.gradient(z, self.u_chained_prev)

    def command(self, k: int, z: np.ndarray, fhat: float, grad: np.ndarray):
        """
        Return (command for the plant, decision vector, status, clip) for sample k.

        :param z: chained state at k.
        :param fhat: estimate of F + d at z.
        :param grad: its gradient with respect to z.
        """
        k = k + self.delay          # the sample the command will first act over
        preview = self.reference.preview(k, self.n)
        if self.scenario.model == 'paper':
            if self.plant.n_inputs == 3:
                result = self.controller.step(z, preview, fhat)
            else:
                result = self.controller.two_input_command(z, preview, fhat)
            return result.command, result.v, result.status, result.clip
        u_ref = self.reference.input_preview(k, self.n)
        result = self.controller.step(z, preview, u_ref, (fhat, grad))
        if result.unreachable_goal:
            self.refused_goals = (self.refused_goals[0] + 1, float(result.goal_heading_deg))
        if self.scenario.plant.model == 'unicycle':
            return (np.asarray(result.cmd, float), np.asarray(result.u, float), result.status,
                    result.clip_amount)
        return (np.asarray(result.u, float), np.asarray(result.u, float), result.status,
                result.clip_amount)

    def _gap(self, k: int) -> bool:
        """Tell whether sample k has no state (``state_gap_period``)."""
        return bool(self.state_gap_period) and k > 0 and k % self.state_gap_period == 0

    def _gap_command(self, z: np.ndarray):
        """Return (command, decision vector, status, clip) for a sample without a state."""
        self.gaps += 1
        tr = self.trace
        if self.scenario.model == 'robot' and self.gap_fill == 'plan':
            cmd = self.controller.planned_next()
            self.controller.hold(cmd)
            u = cmd if self.scenario.plant.model == 'unicycle' else \
                command_to_chained(float(z[1]), cmd)
            return u, u, 'planned_next', 0.0
        if self.scenario.model == 'robot':
            self.controller.hold()
        return self.u_prev.copy(), tr.v[-1], 'held', 0.0

    def _state(self) -> np.ndarray:
        """Return the plant's chained state as the controller receives it (rounded pose)."""
        if self.quantised is None:
            return self.plant.chained_state
        try:
            return unicycle_to_chained(quantised_pose(self.plant.state, self.resolution))
        except (ValueError, OverflowError):
            # A non-finite pose, or a heading the chained map refuses: the state as it is,
            # so that the run stops as without the rounding (diverged, theta_limit).
            return self.plant.chained_state

    def step(self) -> bool:
        """Advance one sample; return False when the plant refused to go on or it diverged."""
        k = self.k
        z = self._state()
        if self.quantised is None:
            z_est = z
        else:
            if self._z_estimator is None:
                self._z_estimator = self.quantised.update(z, ())
            z_est = self._z_estimator
        start = time.perf_counter()
        gap = self._gap(k)
        if gap:
            fhat = self.trace.fhat[-1]
            u, v, status, clip = self._gap_command(z)
        else:
            fhat, grad = self.estimate(z_est)
            u, v, status, clip = self.command(k, z, fhat, grad)
        compute = time.perf_counter() - start
        tr = self.trace
        tr.t.append(k * self.scenario.plant.T)
        tr.z.append(z)
        tr.r.append(self.reference.value(k))
        tr.u.append(np.asarray(u, float))
        tr.v.append(np.asarray(v, float))
        tr.fhat.append(fhat)
        tr.status.append(status)
        tr.clip.append(float(clip))
        if self.scenario.plant.model == 'unicycle':
            tr.pose.append(self.plant.state)
            # As the controller node does, so that a lockstep ROS run is bit-exact.
            u_chained = command_to_chained(z[1], u)
        else:
            u_chained = np.asarray(u, float)
        u_before = self.u_chained_prev
        if self.delay:
            self._sent.append((float(z[1]), u_chained))
            u_chained = applied_chained(self._sent[0], z[1], self.scenario.plant.model)
        plant_step = self.plant.step(u)
        # F(z_k) + d(t_k), which the plant evaluates for its step (plant.truth() before it).
        tr.truth.append(plant_step.truth)
        start = time.perf_counter()
        z_next = self._state()
        if self.quantised is not None:
            self._z_estimator = self.quantised.update(
                None if self._gap(k + 1) else z_next, (u_chained,))
            z_next = self._z_estimator
        if self.estimator is not None and not gap and not self._gap(k + 1):
            target = identification_target(z_est, u_chained, z_next,
                                           self.scenario.plant.T,
                                           target_model(self.scenario.plant.model))
            self.estimator.update(z_est, u_before, target)
        tr.compute.append(compute + time.perf_counter() - start)
        self.u_prev = np.asarray(u, float)
        self.u_chained_prev = u_chained
        self.k += 1
        if plant_step.ok or plant_step.status == 'non_finite':
            why = divergence(self.scenario, plant_step.t, plant_step.chained,
                             self.reference.value(plant_step.k))
            if why:           # always for a non-finite state
                self.ok = False
                self.stop_reason = 'diverged'
                self.divergence = why
        else:
            self.ok = False
            self.stop_reason = plant_step.status      # e.g. theta_limit
        return self.ok

    def run(self, steps: Optional[int] = None) -> Trace:
        """
        Run ``steps`` samples (default: the scenario's duration) and return the trace.

        The run stops early when the plant refuses a step or the run diverges (``ok`` False,
        ``stop_reason`` and ``divergence`` say why).

        Python's cyclic garbage collector is paused for the run (and restored after): its
        full collections walk every object of numpy, scipy and osqp, 3-4 ms each, and landed
        in about 2 % of the samples (p99 of the paper-mode step 1.5 ms with it, 0.22 ms
        without, chaotic); a step makes no reference cycles (a test checks it), so nothing
        is left for it to collect.
        """
        enabled = gc.isenabled()
        gc.disable()
        try:
            for _ in range(self.scenario.steps if steps is None else steps):
                if not self.step():
                    break
        finally:
            if enabled:
                gc.enable()
        return self.trace


def sample_commands(scenario: Scenario, z: Any, control: Any, fhat: float) -> tuple:
    """
    Return (MPC decision vector, command sent, unicycle pose or None) of one recorded sample.

    :param z: the chained state (3,); :param control: the ``control`` message's (u1, u2, u3);
    :param fhat: the estimate.  Paper mode recovers the decision vector from
        u3 = V + alpha z1 - fhat; a unicycle's (v, omega) and pose come from the chained
        inputs at the state's heading.
    """
    z = np.asarray(z, float)
    n_u = 3 if scenario.plant.model == 'paper' else 2
    u = np.asarray(control, float)[:n_u]
    v = np.array([u[0], u[1], u[2] - scenario.mpc.alpha * z[0] + float(fhat)]) \
        if scenario.model == 'paper' and n_u == 3 else u
    if scenario.plant.model != 'unicycle':
        return v, u, None
    theta = math.atan(z[1])
    c = math.cos(theta)
    return v, np.array([u[0] / c, u[1] * c * c]), np.array([z[0], z[2], theta])


def append_sample(trace: Trace, t: float, z: Any, r: Any, fhat: float, truth: float, v, u,
                  pose) -> None:
    """Append one recorded sample (its :func:`sample_commands` v, u, pose) to a Trace."""
    trace.t.append(t)
    trace.z.append(np.asarray(z, float))
    trace.r.append(np.asarray(r, float))
    trace.fhat.append(float(fhat))
    trace.truth.append(float(truth))
    trace.compute.append(0.0)        # a recorded run carries no compute times
    trace.status.append('solved')
    trace.v.append(v)
    trace.u.append(u)
    if pose is not None:
        trace.pose.append(pose)


def trace_from_samples(scenario: Scenario, tables: Mapping[str, Mapping[int, Any]],
                       count: int) -> Trace:
    """
    Build the Trace of samples recorded from the ROS graph (bringup's monitor, a bag).

    :param tables: {'state', 'reference', 'control', 'estimate', 'truth'} -> {k: value};
        vectors for the first three (control = (u1, u2, u3) as on the ``control`` topic),
        floats for the others (truth may be missing: NaN is used).
    :param count: number of leading complete samples (k = 0..count-1); at most
        ``scenario.steps`` are used, as simulate runs (after its last step the plant still
        publishes z_N, and the nodes answer it with an estimate and a command that is never
        applied).  A sample k = -1 in the state, control and estimate tables is the one
        before the run: its command becomes ``v_before`` / ``u_before`` (rates of sample 0).

    The MPC's decision vector of paper mode is recovered from u3 = V + alpha z1 - fhat, and a
    unicycle's (v, omega) from the chained inputs, so that :func:`metrics` computes what it
    computes for a ClosedLoop trace.
    """
    trace = Trace()
    T = scenario.plant.T
    truth = tables.get('truth', {})

    def commands(k):
        return sample_commands(scenario, tables['state'][k], tables['control'][k],
                               tables['estimate'][k])

    for k in range(min(count, scenario.steps)):
        append_sample(trace, k * T, tables['state'][k], tables['reference'][k],
                      tables['estimate'][k], truth[k] if k in truth else math.nan,
                      *commands(k))
    if all(-1 in tables[name] for name in ('state', 'control', 'estimate')):
        trace.v_before, trace.u_before, _ = commands(-1)
        trace.z_before = np.asarray(tables['state'][-1], float)
    return trace


def rmse(err: np.ndarray) -> List[float]:
    """Root-mean-square over axis 0, as a list."""
    err = np.asarray(err, float)
    if err.size == 0:
        return [math.nan] * (err.shape[1] if err.ndim == 2 else 1)
    # Summed in sample order (np.mean sums one column pairwise), so that a running sum over
    # the samples as they come (core.run_metrics, bringup's monitor) gives the same bits.
    return np.sqrt(np.add.accumulate(err * err, axis=0)[-1] / len(err)).tolist()


def _violation(values: np.ndarray, low, high) -> float:
    low, high = np.asarray(low, float), np.asarray(high, float)
    over = np.maximum(values - high, 0.0)
    under = np.maximum(low - values, 0.0)
    return float(np.max(np.concatenate([over.ravel(), under.ravel(), [0.0]])))


def metrics(scenario: Scenario, trace: Trace) -> Dict[str, Any]:
    """
    Compute the result table of a run.

    RMSE of z - r per chained state over the whole run and for t >= settle_time; max |u| per
    command channel; the largest bound violation of the constrained quantities (the MPC
    decision vector and its increments in paper mode; v, omega, their rates and the wheel
    speeds in robot mode) in what was applied, and, before that, how far the bounds had to
    move the QP's own first move (``max_qp_clip``, about the solver tolerance when the QP
    solution is feasible); in paper mode also how far the plant left the output bounds
    (``max_output_violation``); QP fallbacks; estimator RMSE (fhat - (F + d)); compute time
    per step (median and p99).
    """
    a = trace.arrays()
    T = scenario.plant.T
    n = len(a['t'])
    after = a['t'] >= scenario.settle_time - 1e-9
    err = a['z'] - a['r'] if n else np.zeros((0, 3))
    out = {
        'scenario': scenario.name,
        'model': scenario.model,
        'plant': scenario.plant.model,
        'estimator': scenario.estimator,
        'reference': scenario.reference.kind,
        'steps': int(n),
        'duration': n * T,
        'rmse': rmse(err),
        'rmse_after_settle': rmse(err[after]),
        'settle_time': scenario.settle_time,
        'max_abs_u': np.max(np.abs(a['u']), axis=0).tolist() if n else [],
        # The controllers' own count (``counters.fallbacks``, the controller node's
        # ``fallbacks``): a robot-mode 'solved inaccurate' solution is used, not a fallback.
        'fallbacks': int(sum(1 for s in trace.status if s.startswith('fallback'))),
        'estimator_rmse': rmse((a['fhat'] - a['truth'])[:, None])[0] if n else math.nan,
        'estimator_rmse_after_settle':
            rmse((a['fhat'] - a['truth'])[after][:, None])[0] if n else math.nan,
    }
    out['compute_median_us'], out['compute_p99_us'] = median_p99(a['compute'], 1e6)
    statuses: Dict[str, int] = {}
    for s in trace.status:
        statuses[s] = statuses.get(s, 0) + 1
    out['statuses'] = statuses
    if scenario.model == 'paper' and n:
        m = scenario.mpc
        v = a['v']
        before = np.zeros(3) if trace.v_before is None else trace.v_before
        dv = np.diff(np.vstack([before, v]), axis=0) / _gaps(trace, n)
        out['max_bound_violation'] = max(_violation(v, m.u_min, m.u_max),
                                         _violation(dv, m.du_min, m.du_max))
        # The y bounds hold for the QP's prediction; the true plant (unknown F + d, an
        # imperfect estimate) may still leave them, and this is by how much.
        out['max_output_violation'] = _violation(a['z'], m.y_min, m.y_max)
    elif n:
        out.update(robot_violations(scenario, trace))
    out['max_qp_clip'] = float(max(trace.clip)) if trace.clip and n else None
    return out


def _gaps(trace: Trace, n: int) -> np.ndarray:
    """Return the samples between each entry and the one before it, shape (n, 1)."""
    if trace.gaps is None:
        return np.ones((n, 1))
    return np.asarray(trace.gaps[:n], float).reshape(n, 1)


def robot_violations(scenario: Scenario, trace: Trace) -> Dict[str, float]:
    """Largest violation of the robot-mode physical bounds over a run."""
    s = scenario.robot_mpc
    a = trace.arrays()
    T = scenario.plant.T
    if scenario.plant.model == 'unicycle':
        vw = a['u']
        theta = a['pose'][:, 2]
    else:
        theta = np.arctan(a['z'][:, 1])
        c = np.cos(theta)
        vw = np.stack([a['u'][:, 0] / c, a['u'][:, 1] * c * c], axis=1)
    before = np.zeros(2)
    if trace.u_before is not None:
        before = np.asarray(trace.u_before, float)
        if scenario.plant.model != 'unicycle':      # chained inputs -> (v, omega)
            c_0 = math.cos(math.atan(trace.z_before[1]))
            before = np.array([before[0] / c_0, before[1] * c_0 * c_0])
    rates = np.diff(np.vstack([before, vw]), axis=0) / (T * _gaps(trace, len(vw)))
    theta_max = math.radians(s.theta_max_deg)
    wheel = 0.0
    if s.track_width > 0.0:          # differential drive: wheel speeds v -+ omega b / 2
        half = 0.5 * s.track_width * vw[:, 1:]
        wheels = np.hstack([vw[:, :1] - half, vw[:, :1] + half])
        wheel = _violation(wheels, [-s.wheel_speed_max] * 2, [s.wheel_speed_max] * 2)
    return {
        'max_speed_violation': _violation(vw[:, :1], [-s.v_max], [s.v_max]),
        'max_omega_violation': _violation(vw[:, 1:], [-s.omega_max], [s.omega_max]),
        'max_accel_violation': _violation(rates[:, :1], [-s.a_max], [s.a_max]),
        'max_alpha_violation': _violation(rates[:, 1:], [-s.alpha_max], [s.alpha_max]),
        'max_abs_theta_deg': float(np.degrees(np.max(np.abs(theta)))),
        'theta_violation_deg': float(max(0.0, np.degrees(np.max(np.abs(theta)) - theta_max))),
        'max_wheel_violation': wheel,
        'max_bound_violation': max(
            _violation(vw[:, :1], [-s.v_max], [s.v_max]),
            _violation(vw[:, 1:], [-s.omega_max], [s.omega_max]),
            _violation(rates[:, :1], [-s.a_max], [s.a_max]),
            _violation(rates[:, 1:], [-s.alpha_max], [s.alpha_max]), wheel),
    }


def with_overrides(scenario: Scenario, **changes) -> Scenario:
    """Return a copy of the scenario with top-level fields replaced (e.g. duration)."""
    return replace(scenario, **changes)
