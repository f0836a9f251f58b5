"""
The comparison of Table 3 done fairly: controller variants, seeds and equal tuning effort.

Controllers (:data:`CONTROLLERS`), all on the identical plant, reference, limits and seeds:

* ``mpc-t3``, ``mpc-it2``, ``mpc-t1``: the scenario's MPC (paper or robot mode) with the
  type-3, interval type-2 or type-1 FLS estimate of F + d (the package's estimator);
* ``mpc-none``: the same MPC with fhat = 0;
* ``mpc-oracle``: the same MPC given the true F + d (and, in robot mode, the true gradient
  of F) at every sample: the best any estimator could do;
* ``smc-t1``, ``smc-it2``: the fuzzy sliding-mode baselines of
  :mod:`t3mpc_ros.core.baselines`, with the type-1 or interval type-2 estimator.

Seeds (:func:`seeded_mapping`).  Seed n draws, from ``numpy.random.default_rng((SALT, n))``:
an offset of the initial state (uniform in +-0.5 per chained state in paper mode; +-0.1 m,
+-0.1 m, +-0.1 rad of the unicycle pose in robot mode), a factor in [0.5, 1.5] on the
constant part of d, a phase in [0, 2 pi) for each sinusoid of d, and the seed of a white
sample-held noise added to d (std :data:`NOISE_STD`: 0.05 in paper mode, 0.02 m/s in robot
mode).  Training seeds are ``TRAIN_SEED_BASE + i``, evaluation seeds ``i``: disjoint sets.

Equal tuning (:func:`candidates`, :func:`select`).  Every controller has a box of free
parameters (:func:`search_space`); each gets the same budget of B candidates per scenario,
chosen blind by one rule for all: candidate 0 is the centre of the box (:func:`centre`: the
geometric centre sqrt(low high) of a log-scaled range, the midpoint of a linear one), derived
from the box alone, not from the scenario file nor from any result; candidates 1..B-1 are
drawn log-uniformly (uniformly for share and forgetting) from the box with a generator
seeded by the scenario's name and the box's parameter names, so that controllers with the
same box get the same candidates (common random numbers: mpc-t3, mpc-it2 and mpc-t1 try the
same settings, so the estimator, not the luck of the draw, tells them apart; likewise
mpc-none and mpc-oracle, smc-t1 and smc-it2).  :func:`configure` then writes every tuned
quantity and every weight of the MPC's cost, so a scenario file's weights and forgetting
factor play no part; what stays from the scenario is the plant, the reference, the sample
time, the horizons, alpha and the physical limits, the same for every controller (limits
are never tuned).  Each candidate runs on the training seeds; its cost is the mean over
them of the sum of the per-state RMSE after settling (a run that stops early costs inf);
the cheapest candidate (the first on a tie) is evaluated on the held-out seeds.  Nothing
else is chosen by hand for one controller.
"""

import math
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence
import zlib

import numpy as np

from t3mpc_ros.core.baselines import PaperFuzzySMC, RobotFuzzySMC, SMCSettings
from t3mpc_ros.core.scenario import ClosedLoop, metrics, Scenario, scenario_from_mapping

CONTROLLERS = ('mpc-t3', 'mpc-it2', 'mpc-t1', 'mpc-none', 'mpc-oracle', 'smc-t1', 'smc-it2')
#: The scenario's ``estimator`` key for each controller.
ESTIMATOR_OF = {'mpc-t3': 't3', 'mpc-it2': 'it2', 'mpc-t1': 't1', 'mpc-none': 'none',
                'mpc-oracle': 'none', 'smc-t1': 't1', 'smc-it2': 'it2'}
#: The comparison's scenarios: the paper's three (paper mode) and two robot-mode ones.
SCENARIOS = ('unconstrained', 'constrained_pulse', 'chaotic', 'robot_feasible', 'robot_chaotic')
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
_ZERO3 = np.zeros(3)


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
    out['plant'] = plant
    return out


def train_seeds(n: int) -> List[int]:
    """Return the n training seeds (disjoint from :func:`eval_seeds`)."""
    return [TRAIN_SEED_BASE + i for i in range(n)]


def eval_seeds(n: int) -> List[int]:
    """Return the n held-out evaluation seeds."""
    return list(range(n))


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
    if controller.startswith('smc'):
        space.update(rho=('log', 0.02, 1.0), share=('lin', 0.0, 1.0))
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


def candidates(controller: str, scenario: str, data: Mapping[str, Any],
               budget: int) -> List[Dict[str, float]]:
    """
    Return the controller's ``budget`` candidates for a scenario (module docstring).

    Deterministic: the generator is seeded by crc32 of the scenario's name and the box's
    parameter names (the same box gives the same candidates).
    """
    space = search_space(controller, data.get('model', 'paper'))
    rng = np.random.default_rng((SALT, zlib.crc32('{}/{}'.format(scenario, ','.join(space))
                                                  .encode())))
    out = [nominal(controller, data.get('model', 'paper'))]
    for _ in range(max(0, budget - 1)):
        cand = {}
        for name, (kind, low, high) in space.items():
            u = rng.uniform()
            cand[name] = (math.exp(math.log(low) + u * (math.log(high) - math.log(low)))
                          if kind == 'log' else low + u * (high - low))
        out.append(cand)
    return out[:max(1, budget)]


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
    """Return the SMC settings of an smc-* controller from its parameters."""
    fields = {name: float(params[name]) for name in ('lam', 'lam3', 'phi', 'phi3', 'tau')
              if name in params}
    rho3 = params.get('rho3')
    return SMCSettings.from_rate(float(params.get('rho', SMCSettings().rho)),
                                 float(params.get('share', 0.5)),
                                 None if rho3 is None else float(rho3),
                                 kind=ESTIMATOR_OF[controller], T=scenario.plant.T, **fields)


class VariantLoop(ClosedLoop):
    """
    :class:`~t3mpc_ros.core.scenario.ClosedLoop` of one comparison controller.

    The MPC variants differ from the package's closed loop only in the estimate (the oracle
    reads the plant's true F + d; paper mode skips the gradient, which the paper-mode MPC
    does not use); the SMC variants replace the command.  ``surface`` records the sliding
    variables of an SMC at every sample.

    :param scenario: the scenario configured by :func:`configure`.
    :param controller: one of :data:`CONTROLLERS`.
    :param smc: settings of an smc-* controller (default: :func:`smc_settings` of {}).
    """

    def __init__(self, scenario: Scenario, controller: str,
                 smc: Optional[SMCSettings] = None):
        super().__init__(scenario)
        self.variant = controller
        self.surface: List[np.ndarray] = []
        self.smc = None
        if controller.startswith('smc'):
            settings = smc if smc is not None else smc_settings(controller, scenario, {})
            if scenario.model == 'paper':
                if scenario.plant.model != 'paper':
                    raise ValueError('{}: the paper-mode SMC needs the three-input plant '
                                     '(plant.model: paper)'.format(scenario.name))
                self.smc = PaperFuzzySMC(settings, scenario.mpc)
            else:
                self.smc = RobotFuzzySMC(settings, scenario.robot_mpc,
                                         scenario.plant.model == 'unicycle')

    def estimate(self, z: np.ndarray):
        """Return (fhat, gradient): the oracle's truth, or the estimator's value."""
        if self.variant == 'mpc-oracle':
            return self.plant.truth(), self.plant.F.gradient(z)
        if self.estimator is not None and (self.scenario.model == 'paper' or self.smc):
            return self.estimator.predict(z, self.u_chained_prev), _ZERO3
        return super().estimate(z)

    def command(self, k: int, z: np.ndarray, fhat: float, grad: np.ndarray):
        """Return (command, decision vector, status, saturation) for sample k."""
        if self.smc is None:
            return super().command(k, z, fhat, grad)
        result = self.smc.step(z, self.reference.value(k), self.reference.preview(k, 1)[0],
                               fhat)
        self.surface.append(result.s)
        return result.command, result.v, result.status, result.saturation


def run(controller: str, data: Mapping[str, Any], params: Mapping[str, float],
        seed: Optional[int], duration: Optional[float] = None,
        keep_trace: bool = False) -> Dict[str, Any]:
    """
    Run one controller on one scenario and seed; return its row of results.

    :param data: the scenario mapping (unseeded).
    :param params: the controller's parameters (a candidate).
    :param seed: the seed (None: the scenario as written).
    :param duration: override of the scenario's duration [s].
    :param keep_trace: also return the trace arrays (for the figures) under 'trace'.
    :returns: controller, scenario, seed, the per-state RMSE (after settling and over the
        run), max |u|, max bound violation, max saturation, compute median and p99 [us],
        completed, fallbacks, estimator RMSE, mean |delta u| per channel.
    """
    mapping = configure(controller, data if seed is None else seeded_mapping(data, seed),
                        params)
    if duration is not None:
        mapping['duration'] = float(duration)
    scenario = scenario_from_mapping(mapping, str(data.get('name', 'scenario')))
    smc = smc_settings(controller, scenario, params) if controller.startswith('smc') else None
    start = time.perf_counter()
    loop = VariantLoop(scenario, controller, smc)
    trace = loop.run()
    wall = time.perf_counter() - start
    result = metrics(scenario, trace)
    u = np.asarray(trace.u, float)
    row = {
        'controller': controller, 'scenario': scenario.name, 'seed': seed,
        'model': scenario.model, 'params': dict(params), 'completed': loop.ok,
        'stop_reason': loop.stop_reason, 'wall_s': wall,
        'u_variation': (np.mean(np.abs(np.diff(u, axis=0)), axis=0).tolist()
                        if len(u) > 1 else []),
    }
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


__all__ = ('CONTROLLERS', 'ESTIMATOR_OF', 'SCENARIOS', 'VariantLoop', 'candidates', 'centre',
           'configure', 'eval_seeds', 'nominal', 'run', 'search_space', 'seeded_mapping',
           'select', 'smc_settings', 'train_seeds', 'tuning_cost')
