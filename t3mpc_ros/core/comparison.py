"""
The comparison of Table 3 done fairly: controller variants, seeds and equal tuning effort.

Controllers (:data:`CONTROLLERS`), all on the identical plant, reference, limits and seeds:

* ``mpc-t3``, ``mpc-it2``, ``mpc-t1``: the scenario's MPC (paper or robot mode) with the
  type-3, interval type-2 or type-1 FLS estimate of F + d (the package's estimator);
* ``mpc-none``: the same MPC with fhat = 0;
* ``mpc-oracle``: the same MPC given the true F + d (and, in robot mode, the true gradient
  of F) at every sample: the best any estimator could do;
* ``mpc-t3-p1``: mpc-t3 seeing what the SMCs see: r[k+1] alone and no feed-forward inputs;
* ``smc-t1``, ``smc-it2``: the strong fuzzy sliding-mode baselines of
  :mod:`t3mpc_ros.core.baselines`, with the type-1 or interval type-2 estimator (one
  sample of preview); ``smc-t1-pv``, ``smc-it2-pv``: the same given the MPC's preview (a
  centred moving average of the reference, :class:`VariantLoop`);
* ``asmc-t1``, ``asmc-it2``: the adaptive fuzzy SMCs as the literature builds them
  (:mod:`t3mpc_ros.core.adaptive_smc`: Lyapunov adaptive law, robust term, boundary layer).

On the uncertainty family (:data:`UNCERTAINTY`: the chaotic scenario with measurement noise,
a slow drift of d or a slow drift of F's coefficients) the estimators run against each
other (:data:`UNCERTAINTY_CONTROLLERS`).

Seeds (:func:`seeded_mapping`).  Seed n draws, from ``numpy.random.default_rng((SALT, n))``:
an offset of the initial state (uniform in +-0.5 per chained state in paper mode; +-0.1 m,
+-0.1 m, +-0.1 rad of the unicycle pose in robot mode), a factor in [0.5, 1.5] on the
constant part of d, a phase in [0, 2 pi) for each sinusoid of d, and the seed of a white
sample-held noise added to d (std :data:`NOISE_STD`: 0.05 in paper mode, 0.02 m/s in robot
mode).  Training seeds are ``TRAIN_SEED_BASE + i``, evaluation seeds ``i``: disjoint sets.

Equal tuning (:func:`candidates`, :func:`select`).  Every controller has a box of free
parameters (:func:`search_space`); in each tuning draw each gets the same budget of B
candidates, chosen blind by one rule for all: in draw 0 candidate 0 is the centre of the
box (:func:`centre`: the geometric centre sqrt(low high) of a log-scaled range, the
midpoint of a linear one), derived from the box alone, not from the scenario file nor from
any result; every other candidate is drawn log-uniformly (uniformly for share and
forgetting) from the box, parameter by parameter, with a generator seeded by the draw, the
candidate's index and the parameter's name, so that controllers sharing a parameter get
the same values of it (common random numbers: mpc-t3, mpc-it2, mpc-t1 and mpc-t3-p1 try
the same settings, and mpc-none the same weights, so the estimator or the preview, not the
luck of the draw, tells them apart; likewise the SMCs among themselves), and the draws are
independent repetitions of the whole tuning.  :func:`configure` then writes every tuned
quantity and every weight of the MPC's cost, so a scenario file's weights and forgetting
factor play no part; what stays from the scenario is the plant, the reference, the sample
time, the horizons, alpha and the physical limits, the same for every controller (limits
are never tuned).  Each candidate runs on the training seeds; its cost is the mean over
them of the sum of the per-state RMSE after settling (a run that stops early costs inf);
the cheapest candidate (the first on a tie) is evaluated on the held-out seeds.  Nothing
else is chosen by hand for one controller.
"""

import json
import math
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence
import zlib

import numpy as np

from t3mpc_ros.core.adaptive_smc import AdaptiveFuzzyApproximator, AdaptiveSettings
from t3mpc_ros.core.baselines import PaperFuzzySMC, RobotFuzzySMC, SMCSettings
from t3mpc_ros.core.mpc import chained_to_command
from t3mpc_ros.core.scenario import (ClosedLoop, horizon, metrics, Scenario,
                                     scenario_from_mapping)

CONTROLLERS = ('mpc-t3', 'mpc-it2', 'mpc-t1', 'mpc-none', 'mpc-oracle', 'mpc-t3-p1',
               'smc-t1', 'smc-it2', 'smc-t1-pv', 'smc-it2-pv', 'asmc-t1', 'asmc-it2')
#: The scenario's ``estimator`` key for each controller (asmc-*: their own adaptive law).
ESTIMATOR_OF = {'mpc-t3': 't3', 'mpc-it2': 'it2', 'mpc-t1': 't1', 'mpc-none': 'none',
                'mpc-oracle': 'none', 'mpc-t3-p1': 't3', 'smc-t1': 't1', 'smc-it2': 'it2',
                'smc-t1-pv': 't1', 'smc-it2-pv': 'it2', 'asmc-t1': 'none', 'asmc-it2': 'none'}
#: Controllers that see one reference sample ahead and no feed-forward inputs (the MPC
#: limited to what the SMCs see by default) ...
ONE_STEP = ('mpc-t3-p1',)
#: ... and SMCs given the MPC's preview (a centred moving average of the reference).
PREVIEWED = ('smc-t1-pv', 'smc-it2-pv')
#: The comparison's scenarios: the paper's three (paper mode) and two robot-mode ones.
SCENARIOS = ('unconstrained', 'constrained_pulse', 'chaotic', 'robot_feasible', 'robot_chaotic')
#: The uncertainty family, where the paper's case for type 3 lies: name -> (base scenario,
#: measurement noise std on every chained state, amplitude of a slow drift of d, relative
#: amplitude of a slow drift of F's coefficients).  A drift of d is a sinusoid of period
#: DRIFT_PERIOD_S (a quarter period per 25 s run) whose phase the seed draws, so its
#: direction and shape differ between seeds.  A drift of F moves every term's coefficient
#: c to c (1 + a sin(2 pi t / DRIFT_PERIOD_S + p)), with a phase p per term that the seed
#: draws (:func:`seeded_mapping`): the shape of F changes over a run, not only its scale.
UNCERTAINTY = {'chaotic_noise_0.02': ('chaotic', 0.02, 0.0, 0.0),
               'chaotic_noise_0.1': ('chaotic', 0.1, 0.0, 0.0),
               'chaotic_drift_0.5': ('chaotic', 0.0, 0.5, 0.0),
               'chaotic_drift_2': ('chaotic', 0.0, 2.0, 0.0),
               'chaotic_fdrift_0.25': ('chaotic', 0.0, 0.0, 0.25),
               'chaotic_fdrift_0.5': ('chaotic', 0.0, 0.0, 0.5),
               'chaotic_fdrift_1': ('chaotic', 0.0, 0.0, 1.0)}
DRIFT_PERIOD_S = 100.0
#: What runs on the uncertainty family: the estimators against each other (and none).
UNCERTAINTY_CONTROLLERS = ('mpc-t3', 'mpc-it2', 'mpc-t1', 'mpc-none')
ALL_SCENARIOS = SCENARIOS + tuple(UNCERTAINTY)
SALT = 12
TRAIN_SEED_BASE = 1000
NOISE_STD = {'paper': 0.05, 'robot': 0.02}
#: The box of every MPC weight ratio: from an input (or x2) weight of 1e-4 of the x1
#: weight, almost free, to one equal to it.
WEIGHT_RATIO = ('log', 1.0e-4, 1.0)
#: The scale of the paper-mode MPC's cost: q = Q_SCALE per output, r = r_ratio Q_SCALE per
#: input (the minimiser depends on the ratio only; the scale is the one OSQP's tolerances
#: were set for, PaperMPCSettings' default q).
PAPER_Q_SCALE = 100.0
#: Fixed shape of the robot-mode MPC's cost around its two tuned ratios (RobotMPCSettings'
#: defaults, as the SMC's fixed internals are SMCSettings' defaults): the x1 (= x3) stage
#: weight, the terminal weight's factor on the stage weight, omega's rate weight as a
#: fraction of v's, and the weights on u - u_ref.
ROBOT_Q1 = 300.0
ROBOT_TERMINAL_FACTOR = 2.0
ROBOT_OMEGA_RATE_SHARE = 0.01
ROBOT_R_U = (0.01, 0.001)
#: The box of the adaptive SMCs' adaptation gain gamma (asmc-*).
GAMMA = ('log', 0.1, 100.0)
_ZERO3 = np.zeros(3)
#: The switching map of each sliding-mode controller: the strong baselines' own fuzzy map,
#: the boundary-layer saturation for the adaptive ones (the literature's robust term).
SMC_KIND = {'smc-t1': 't1', 'smc-it2': 'it2', 'smc-t1-pv': 't1', 'smc-it2-pv': 'it2',
            'asmc-t1': 't1', 'asmc-it2': 't1'}
#: Stream of the measurement noise in default_rng((SALT, NOISE_STREAM, seed)).
NOISE_STREAM = 7
#: Stream of the phases of F's drift in default_rng((SALT, F_DRIFT_STREAM, seed)): its own,
#: so that a scenario without a drift of F draws what it drew before there was one.
F_DRIFT_STREAM = 8


# ------------------------------------------------------------------------------ scenarios
def seeded_mapping(data: Mapping[str, Any], seed: int) -> Dict[str, Any]:
    """
    Return a copy of a scenario mapping with the initial state and d drawn from a seed.

    :param data: a scenario mapping (as read from its YAML file).
    :param seed: integer >= 0 (module docstring for what it draws).
    """
    rng = np.random.default_rng((SALT, int(seed)))
    out = dict(data)
    plant = dict(out.get('plant') or {})
    model = out.get('model', 'paper')
    offset = rng.uniform(-1.0, 1.0, 3)
    factor = rng.uniform(0.5, 1.5)
    scale = np.array([0.1, 0.1, 0.1]) if model == 'robot' else np.full(3, 0.5)
    plant['x0'] = (np.asarray(plant.get('x0', (0.0, 0.0, 0.0)), float) + scale * offset).tolist()
    d = dict(plant.get('d') or {})
    d['constant'] = float(d.get('constant', 0.0)) * factor
    d['sinusoids'] = [[float(a), float(f), float(rng.uniform(0.0, 2.0 * math.pi))]
                      for a, f, _ in d.get('sinusoids', ())]
    d['noise_std'] = NOISE_STD[model]
    d['seed'] = int(seed)
    plant['d'] = d
    f = plant.get('F') or {}
    if f.get('drift'):
        phases = np.random.default_rng((SALT, F_DRIFT_STREAM, int(seed))).uniform(
            0.0, 2.0 * math.pi, len(f['drift']))
        plant['F'] = dict(f, drift=[[float(a), float(fr), float(p)]
                                    for (a, fr, _), p in zip(f['drift'], phases)])
    out['plant'] = plant
    return out


def train_seeds(n: int) -> List[int]:
    """Return the n training seeds (disjoint from :func:`eval_seeds`)."""
    return [TRAIN_SEED_BASE + i for i in range(n)]


def eval_seeds(n: int) -> List[int]:
    """Return the n held-out evaluation seeds."""
    return list(range(n))


def controllers_for(scenario: str) -> tuple:
    """Return the controllers that run on a scenario (all, or the uncertainty family's)."""
    return UNCERTAINTY_CONTROLLERS if scenario in UNCERTAINTY else CONTROLLERS


def family_mapping(name: str, base: Mapping[str, Any]) -> Dict[str, Any]:
    """
    Return the mapping of an uncertainty scenario (:data:`UNCERTAINTY`) from its base's.

    :param name: a key of :data:`UNCERTAINTY`.
    :param base: the base scenario's mapping (as read from its YAML file).
    :returns: the base with its name, a slow drift sinusoid added to d or a drift of every
        coefficient of F (``plant.F.drift``, its phases drawn by :func:`seeded_mapping`),
        and the key ``measurement_noise`` (read by :func:`run`, not by the scenario loader).
    """
    if name not in UNCERTAINTY:
        raise ValueError('unknown uncertainty scenario {!r}; known: {}'.format(
            name, ', '.join(UNCERTAINTY)))
    _, noise, drift, f_drift = UNCERTAINTY[name]
    out = json_copy(base)
    out['name'] = name
    out['description'] = '{} with measurement noise std {} and a drift of d of {}'.format(
        base.get('name'), noise, drift)
    if drift > 0.0:
        plant = out.setdefault('plant', {})
        d = plant.setdefault('d', {})
        d['sinusoids'] = list(d.get('sinusoids', ())) + [[drift, 1.0 / DRIFT_PERIOD_S, 0.0]]
    if f_drift > 0.0:
        out['description'] += ' and a relative drift of the coefficients of F of {}'.format(
            f_drift)
        f = out.setdefault('plant', {}).setdefault('F', {})
        f['drift'] = [[f_drift, 1.0 / DRIFT_PERIOD_S, 0.0] for _ in f.get('terms', ())]
    out['measurement_noise'] = float(noise)
    return out


def json_copy(data: Mapping[str, Any]) -> Dict[str, Any]:
    """Return a deep copy of a YAML mapping (dicts, lists and scalars only)."""
    return json.loads(json.dumps(data))


# ------------------------------------------------------------------------- search spaces
def search_space(controller: str, model: str) -> Dict[str, tuple]:
    """
    Return the free parameters of a controller: name -> ('log' | 'lin', low, high).

    MPC: the input weight as a ratio to the output weight (paper: r_weights / q_weights;
    robot: v's rate weight r_du / the x1 weight), in robot mode also the x2 weight as a ratio
    to the x1 weight, both in :data:`WEIGHT_RATIO`, and the RLS forgetting factor (not for
    mpc-none and mpc-oracle, which have no estimator).  SMC: the
    surface slopes, the boundary layer, rho and eta's share of it (:class:`SMCSettings`), the
    x3 surface's own layer and rate (robot), the heading filter (robot) and the forgetting
    factor.
    """
    space: Dict[str, tuple] = {}
    if controller not in CONTROLLERS:
        raise ValueError('unknown controller {!r}; known: {}'.format(
            controller, ', '.join(CONTROLLERS)))
    if controller.startswith('mpc'):
        space['r_ratio'] = WEIGHT_RATIO
        if model == 'robot':
            space['q2_ratio'] = WEIGHT_RATIO
    elif model == 'paper':
        space.update(lam=('log', 0.5, 20.0), phi=('log', 0.01, 1.0))
    else:
        space.update(lam=('log', 0.2, 10.0), lam3=('log', 0.05, 5.0), phi=('log', 0.005, 0.5),
                     phi3=('log', 0.005, 0.5), rho3=('log', 0.002, 0.2),
                     tau=('log', 0.02, 0.5))
    if not controller.startswith('mpc'):
        space.update(rho=('log', 0.02, 1.0), share=('lin', 0.0, 1.0))
    if controller.startswith('asmc'):
        space['gamma'] = GAMMA
    if ESTIMATOR_OF[controller] != 'none':
        space['forgetting'] = ('lin', 0.95, 0.999)
    return space


def centre(space: Mapping[str, tuple]) -> Dict[str, float]:
    """Return a box's centre: sqrt(low high) of a log range, (low + high) / 2 of a linear one."""
    return {name: (math.sqrt(low * high) if kind == 'log' else 0.5 * (low + high))
            for name, (kind, low, high) in space.items()}


def nominal(controller: str, model: str) -> Dict[str, float]:
    """Return candidate 0 of a controller in a mode: the centre of its box, nothing else."""
    return centre(search_space(controller, model))


def candidates(controller: str, data: Mapping[str, Any], budget: int,
               draw: int = 0) -> List[Dict[str, float]]:
    """
    Return the controller's ``budget`` candidates of tuning draw ``draw`` (module docstring).

    Draw 0 starts with the box's centre; the other draws are all random.  The uniform
    number behind parameter p of candidate i in draw d comes from
    ``default_rng((SALT, d, i, crc32(p)))``: it depends on the draw, the candidate and the
    parameter alone, not on the box's other parameters nor on the controller or scenario,
    so two controllers sharing a parameter get the same values of it (common random
    numbers), every scenario of a mode gets the same candidates, and every draw is
    independent of the others.

    :param data: the scenario mapping (its ``model`` picks the box).
    :param budget: number of candidates (>= 1).
    :param draw: tuning draw index (>= 0).
    """
    if not (isinstance(draw, int) and draw >= 0):
        raise ValueError('candidates: draw must be an integer >= 0, got {!r}'.format(draw))
    space = search_space(controller, data.get('model', 'paper'))
    out = [nominal(controller, data.get('model', 'paper'))] if draw == 0 else []
    i = len(out)
    while len(out) < max(1, budget):
        cand = {}
        for name, (kind, low, high) in space.items():
            u = np.random.default_rng((SALT, draw, i, zlib.crc32(name.encode()))).uniform()
            cand[name] = (math.exp(math.log(low) + u * (math.log(high) - math.log(low)))
                          if kind == 'log' else low + u * (high - low))
        out.append(cand)
        i += 1
    return out


def tuning_cost(rows: Sequence[Mapping[str, Any]]) -> float:
    """Mean over runs of the sum of per-state RMSE after settling (inf if a run failed)."""
    costs = []
    for row in rows:
        values = row.get('rmse_after_settle') or []
        if not row.get('completed') or not values or not all(
                v is not None and math.isfinite(v) for v in values):
            return math.inf
        costs.append(sum(values))
    return float(np.mean(costs)) if costs else math.inf


def select(costs: Sequence[float]) -> int:
    """Return the index of the cheapest candidate (the first one on a tie)."""
    best, index = math.inf, 0
    for i, cost in enumerate(costs):
        if cost < best:
            best, index = cost, i
    return index


# ------------------------------------------------------------------------------- loops
def configure(controller: str, data: Mapping[str, Any],
              params: Mapping[str, float]) -> Dict[str, Any]:
    """Return the scenario mapping of a controller with its parameters applied."""
    if controller not in CONTROLLERS:
        raise ValueError('unknown controller {!r}; known: {}'.format(
            controller, ', '.join(CONTROLLERS)))
    out = dict(data)
    out['estimator'] = ESTIMATOR_OF[controller]
    if 'forgetting' in params:
        out['rls'] = dict(out.get('rls') or {}, forgetting=float(params['forgetting']))
    if 'r_ratio' in params:
        ratio = float(params['r_ratio'])
        if out.get('model', 'paper') == 'paper':
            out['mpc'] = dict(out.get('mpc') or {}, q_weights=[PAPER_Q_SCALE] * 3,
                              r_weights=[ratio * PAPER_Q_SCALE] * 3, r2_weights=[0.0] * 3)
        else:
            q = [ROBOT_Q1, float(params['q2_ratio']) * ROBOT_Q1, ROBOT_Q1]
            out['robot_mpc'] = dict(
                out.get('robot_mpc') or {}, q_weights=q,
                terminal_weights=[ROBOT_TERMINAL_FACTOR * v for v in q],
                r_du=[ratio * ROBOT_Q1, ratio * ROBOT_Q1 * ROBOT_OMEGA_RATE_SHARE],
                r_u=list(ROBOT_R_U))
    return out


def smc_settings(controller: str, scenario: Scenario,
                 params: Mapping[str, float]) -> SMCSettings:
    """Return the SMC settings of an smc-* or asmc-* controller from its parameters."""
    fields = {name: float(params[name]) for name in ('lam', 'lam3', 'phi', 'phi3', 'tau')
              if name in params}
    rho3 = params.get('rho3')
    return SMCSettings.from_rate(float(params.get('rho', SMCSettings().rho)),
                                 float(params.get('share', 0.5)),
                                 None if rho3 is None else float(rho3),
                                 kind=SMC_KIND[controller], T=scenario.plant.T, **fields)


class VariantLoop(ClosedLoop):
    """
    :class:`~t3mpc_ros.core.scenario.ClosedLoop` of one comparison controller.

    The MPC variants differ from the package's closed loop only in the estimate (the oracle
    reads the plant's true F + d; paper mode skips the gradient, which the paper-mode MPC
    does not use) and, for :data:`ONE_STEP`, in the preview: r[k+1] held over the horizon
    and no feed-forward inputs.  The SMC variants replace the command; :data:`PREVIEWED`
    ones track the centred moving average of the reference over the samples k - h .. k + h
    (h = half the MPC's horizon, so they look no further ahead than the MPC), which leads a
    step by h samples and leaves a ramp unchanged.  The asmc-* variants estimate F + d with
    their own adaptive law (:mod:`t3mpc_ros.core.adaptive_smc`).  ``surface`` records the
    sliding variables of an SMC at every sample.  With ``measurement_noise`` > 0 the
    controller and the estimator see z plus white noise (seeded), the plant and the RMSE
    the true z.

    :param scenario: the scenario configured by :func:`configure`.
    :param controller: one of :data:`CONTROLLERS`.
    :param smc: settings of an smc-* controller (default: :func:`smc_settings` of {}).
    :param params: the candidate (asmc-*: its gamma).
    :param measurement_noise: std of the measurement noise on every chained state.
    :param seed: seed of the measurement noise.
    """

    def __init__(self, scenario: Scenario, controller: str,
                 smc: Optional[SMCSettings] = None, params: Optional[Mapping] = None,
                 measurement_noise: float = 0.0, seed: Optional[int] = None):
        super().__init__(scenario)
        self.variant = controller
        self.surface: List[np.ndarray] = []
        self.smc = None
        self.adaptive = None
        self.half_window = horizon(scenario) // 2
        self.noise = None
        if measurement_noise > 0.0:
            rng = np.random.default_rng((SALT, NOISE_STREAM, 0 if seed is None else seed))
            self.noise = rng.normal(0.0, measurement_noise, (scenario.steps + 2, 3))
            if self.estimator is not None:
                self.estimator = NoisyUpdates(self.estimator, self)
        if not controller.startswith('mpc'):
            self._make_smc(scenario, smc or smc_settings(controller, scenario, {}))
        if controller.startswith('asmc'):
            gamma = float((params or {}).get('gamma', centre({'g': GAMMA})['g']))
            self.adaptive = AdaptiveFuzzyApproximator(
                AdaptiveSettings(kind=controller.rsplit('-', 1)[1], gamma=gamma),
                scenario.fuzzy)

    def _make_smc(self, scenario: Scenario, settings: SMCSettings) -> None:
        if scenario.model == 'paper':
            if scenario.plant.model != 'paper':
                raise ValueError('{}: the paper-mode SMC needs the three-input plant '
                                 '(plant.model: paper)'.format(scenario.name))
            self.smc = PaperFuzzySMC(settings, scenario.mpc)
        else:
            self.smc = RobotFuzzySMC(settings, scenario.robot_mpc,
                                     scenario.plant.model == 'unicycle')

    def measured(self, k: int, z: np.ndarray) -> np.ndarray:
        """Return what the controller measures of z at sample k (z plus its noise)."""
        return z if self.noise is None else z + self.noise[k]

    def estimate(self, z: np.ndarray):
        """Return (fhat, gradient): the oracle's truth, or the estimator's value."""
        if self.variant == 'mpc-oracle':
            return self.plant.truth(), self.plant.F.gradient(z)
        z = self.measured(self.k, z)
        if self.adaptive is not None:
            return self.adaptive.predict(z), _ZERO3
        if self.estimator is not None and (self.scenario.model == 'paper' or self.smc):
            return self.estimator.predict(z, self.u_chained_prev), _ZERO3
        return super().estimate(z)

    def command(self, k: int, z: np.ndarray, fhat: float, grad: np.ndarray):
        """Return (command, decision vector, status, saturation) for sample k."""
        z = self.measured(k, z)
        if self.smc is None:
            if self.variant in ONE_STEP:
                return self._one_step_command(k, z, fhat, grad)
            return super().command(k, z, fhat, grad)
        if self.variant in PREVIEWED:
            h = self.half_window
            window = np.vstack([self.reference.value(max(j, 0)) for j in range(k - h, k + 1)]
                               + [self.reference.preview(k, h + 1)])
            r_now, r_next = window[:-1].mean(axis=0), window[1:].mean(axis=0)
        else:
            r_now, r_next = self.reference.value(k), self.reference.preview(k, 1)[0]
        result = self.smc.step(z, r_now, r_next, fhat)
        self.surface.append(result.s)
        if self.adaptive is not None:
            self.adaptive.update(z, result.s[2], self.scenario.plant.T)
        return result.command, result.v, result.status, result.saturation

    def _one_step_command(self, k: int, z: np.ndarray, fhat: float, grad: np.ndarray):
        """Return the MPC's command seeing r[k+1] alone (held) and no feed-forward inputs."""
        k = k + self.delay
        preview = np.repeat(self.reference.preview(k, 1), self.n, axis=0)
        if self.scenario.model == 'paper':
            result = self.controller.step(z, preview, fhat)
            return result.command, result.v, result.status, result.clip
        result = self.controller.step(z, preview, None, (fhat, grad))
        out = result.cmd if self.scenario.plant.model == 'unicycle' else result.u
        return (np.asarray(out, float), np.asarray(result.u, float), result.status,
                result.clip_amount)


class NoisyUpdates:
    """An estimator whose identification data carry the loop's measurement noise."""

    def __init__(self, estimator, loop: VariantLoop):
        self.inner = estimator
        self.loop = loop

    def predict(self, x, u_prev=None) -> float:
        """Return the estimate at x (already measured by the loop)."""
        return self.inner.predict(x, u_prev)

    def gradient(self, x, u_prev=None) -> np.ndarray:
        """Return the gradient at x (already measured by the loop)."""
        return self.inner.gradient(x, u_prev)

    def update(self, x, u_prev, target: float):
        """
        Update with the measured x and the target the measurements give.

        The target is (x3[k+1] - x3[k]) / T minus known terms, so the noise enters it as
        (n3[k+1] - n3[k]) / T.
        """
        loop = self.loop
        k, n = loop.k, loop.noise
        target = target + (n[k + 1, 2] - n[k, 2]) / loop.scenario.plant.T
        return self.inner.update(x + n[k], u_prev, target)


def preview_of(controller: str, scenario: Scenario) -> Dict[str, Any]:
    """
    Return what a controller sees of the reference: samples ahead and feed-forward inputs.

    :returns: {'samples': reference samples ahead of k, 'feedforward': True when it is
        given the reference's inputs (robot-mode MPC on a feasible reference),
        'kind': 'horizon' | 'one-step' | 'centred-mean'}.
    """
    n = horizon(scenario)
    if controller in ONE_STEP:
        return {'samples': 1, 'feedforward': False, 'kind': 'one-step'}
    if controller in PREVIEWED:
        return {'samples': n // 2 + 1, 'feedforward': False, 'kind': 'centred-mean'}
    if controller.startswith('mpc'):
        return {'samples': n, 'kind': 'horizon',
                'feedforward': scenario.model == 'robot'
                and scenario.reference.kind == 'feasible'}
    return {'samples': 1, 'feedforward': False, 'kind': 'one-step'}


def effort(scenario: Scenario, trace) -> Dict[str, Any]:
    """
    Return the effort of a run: mean |delta u| per channel and the share at a bound.

    ``share_at_bound``: the share of samples on which some bounded quantity is at its bound
    (within 1e-6 relative): paper mode v = (u1, u2, V) and its increments; robot mode v,
    omega and their increments against v_max, omega_max, a_max T and alpha_max T.
    """
    a = trace.arrays()
    u = np.asarray(a['u'], float)
    out = {'mean_abs_du': (np.mean(np.abs(np.diff(u, axis=0)), axis=0).tolist()
                           if len(u) > 1 else [])}
    if len(u) == 0:
        out['share_at_bound'] = math.nan
        return out
    if scenario.model == 'paper':
        m = scenario.mpc
        values = np.asarray(a['v'], float)
        highs = [np.asarray(m.u_max, float), np.asarray(m.du_max, float)]
        lows = [np.asarray(m.u_min, float), np.asarray(m.du_min, float)]
    else:
        r = scenario.robot_mpc
        if scenario.plant.model == 'unicycle':
            values = u
        else:
            values = np.array([chained_to_command(z[1], c) for z, c in zip(a['z'], u)])
        highs = [np.array([r.v_max, r.omega_max]), np.array([r.a_max, r.alpha_max]) * r.T]
        lows = [-highs[0], -highs[1]]
    steps = np.diff(np.vstack([np.zeros((1, values.shape[1])), values]), axis=0)
    hit = np.zeros(len(values), bool)
    for x, low, high in zip((values, steps), lows, highs):
        tol = 1e-6 * np.maximum(1.0, np.abs(np.where(np.isfinite(high), high, 1.0)))
        hit |= np.any((x >= high - tol) | (x <= low + tol), axis=1)
    out['share_at_bound'] = float(np.mean(hit))
    return out


def run(controller: str, data: Mapping[str, Any], params: Mapping[str, float],
        seed: Optional[int], duration: Optional[float] = None,
        keep_trace: bool = False, draw: int = 0) -> Dict[str, Any]:
    """
    Run one controller on one scenario and seed; return its row of results.

    :param data: the scenario mapping (unseeded; an uncertainty scenario's carries
        ``measurement_noise``).
    :param params: the controller's parameters (a candidate).
    :param seed: the seed (None: the scenario as written).
    :param duration: override of the scenario's duration [s].
    :param keep_trace: also return the trace arrays (for the figures) under 'trace'.
    :param draw: the tuning draw the parameters come from (recorded in the row).
    :returns: controller, scenario, draw, seed, the preview used, the per-state RMSE (after
        settling and over the run), max |u|, mean |delta u| and the share at a bound, max
        bound violation, max saturation, compute median and p99 [us], completed,
        fallbacks, estimator RMSE.
    """
    mapping = configure(controller, data if seed is None else seeded_mapping(data, seed),
                        params)
    noise = float(mapping.pop('measurement_noise', 0.0))
    if duration is not None:
        mapping['duration'] = float(duration)
    scenario = scenario_from_mapping(mapping, str(data.get('name', 'scenario')))
    smc = None if controller.startswith('mpc') else smc_settings(controller, scenario, params)
    start = time.perf_counter()
    loop = VariantLoop(scenario, controller, smc, params, noise, seed)
    trace = loop.run()
    wall = time.perf_counter() - start
    result = metrics(scenario, trace)
    row = {
        'controller': controller, 'scenario': scenario.name, 'seed': seed, 'draw': draw,
        'model': scenario.model, 'params': dict(params), 'completed': loop.ok,
        'stop_reason': loop.stop_reason, 'wall_s': wall,
        'preview': preview_of(controller, scenario), 'measurement_noise': noise,
    }
    row.update(effort(scenario, trace))
    for key in ('rmse_after_settle', 'rmse', 'max_abs_u', 'max_bound_violation', 'fallbacks',
                'estimator_rmse_after_settle', 'compute_median_us', 'compute_p99_us',
                'steps', 'duration', 'settle_time'):
        row[key] = result.get(key)
    row['max_saturation'] = result.get('max_qp_clip')
    if controller == 'mpc-none':
        row['estimator_rmse_after_settle'] = None
    if loop.surface:
        s = np.asarray(loop.surface)[np.asarray(trace.t) >= scenario.settle_time - 1e-9]
        row['in_layer_after_settle'] = float(np.mean(np.all(np.abs(s) <= smc.phi, axis=1)))
    if keep_trace:
        row['trace'] = trace.arrays()
    return row


__all__ = ('ALL_SCENARIOS', 'CONTROLLERS', 'ESTIMATOR_OF', 'ONE_STEP', 'PREVIEWED',
           'SCENARIOS', 'UNCERTAINTY', 'VariantLoop', 'candidates', 'centre', 'configure',
           'controllers_for', 'effort', 'eval_seeds', 'family_mapping', 'nominal',
           'preview_of', 'run', 'search_space', 'seeded_mapping', 'select', 'smc_settings',
           'train_seeds', 'tuning_cost')
