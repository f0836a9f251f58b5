"""
A run's figures from its samples as they come, in memory that does not grow with the run.

:class:`RunMetrics` takes the paired samples (:mod:`t3mpc_ros.core.pairing`) one by one and
keeps running sums and maxima only; :meth:`RunMetrics.result` returns what
:func:`t3mpc_ros.core.scenario.metrics` returns for the Trace of the same samples, to the
last bit (the same operations in the same order: RMSE sums in sample order, maxima exact),
without the compute times, statuses and fallbacks a recorded run does not carry.  It also
stops where simulate would stop (:func:`stop_reason`), as the trace is cut there.
"""

import math
from typing import Any, Dict, Optional, Tuple

import numpy as np

from t3mpc_ros.core.pairing import Sample
from t3mpc_ros.core.scenario import (append_sample, divergence, sample_commands, Scenario,
                                     Trace)


def stop_reason(scenario: Scenario, t: float, z, r) -> Tuple[str, str]:
    """
    Return (stop reason, why) if simulate would stop at state z (time t, reference r).

    ('theta_limit', '') when a unicycle's heading atan(z2) is beyond ``theta_limit_deg``
    (where ``Plant.step`` flags the step and the plant node stops); ('diverged', why) for
    :func:`t3mpc_ros.core.scenario.divergence`; else ('', '').
    """
    plant = scenario.plant
    if plant.model == 'unicycle' and np.isfinite(z[1]) and \
            abs(math.atan(z[1])) > math.radians(plant.theta_limit_deg):
        return 'theta_limit', ''
    why = divergence(scenario, t, z, r)
    return ('diverged', why) if why else ('', '')


def _nanmax(a, b):
    """Return the elementwise maximum, NaN where either is NaN (as np.max over both)."""
    return np.maximum(a, b)


class _Violation:
    """The running value of ``core.scenario._violation`` over rows: max(over, under, 0)."""

    def __init__(self):
        self.value = None

    def add(self, values, low, high) -> None:
        over = np.maximum(values - high, 0.0)
        under = np.maximum(low - values, 0.0)
        row = np.maximum(over, under)
        self.value = row if self.value is None else _nanmax(self.value, row)

    def result(self) -> float:
        if self.value is None:
            return 0.0
        return float(np.max(np.concatenate([np.ravel(self.value), [0.0]])))


class RunMetrics:
    """
    Running figures of one robot's run (``metrics`` of its trace, without keeping it).

    :param scenario: the scenario run (bounds, T, settling time, steps).
    :param keep_trace: also build the Trace (``report`` plots it); bringup's monitor does not.

    Samples beyond ``scenario.steps`` are not taken (as simulate runs); a sample j >= 1
    where simulate would stop ends the run before it (``stopped``: (j, reason, why)).
    """

    def __init__(self, scenario: Scenario, keep_trace: bool = False):
        self.scenario = scenario
        self.trace = Trace() if keep_trace else None
        self.count = 0
        self.missed = 0                 # samples without their own command (real time)
        self.stopped: Optional[Tuple[int, str, str]] = None
        self._sq = None                 # sum of (z - r)^2 per state
        self._sq_after = None
        self._after = 0
        self._est = None                # sum of (fhat - truth)^2, as a (1,) array
        self._est_after = None
        self._abs_u = None
        self._theta = None              # max |theta| (robot mode)
        self._previous = None           # the previous sample's decision vector / (v, omega)
        self._checks = {name: _Violation() for name in (
            'v', 'dv', 'z', 'speed', 'omega', 'accel', 'alpha', 'wheel')}

    @property
    def done(self) -> bool:
        """Return whether no more samples are taken (stopped, or the scenario's steps)."""
        return self.stopped is not None or self.count >= self.scenario.steps

    def add(self, sample: Sample) -> None:
        """Take one sample (j = -1: the one before the run; later ones in order)."""
        scenario = self.scenario
        v, u, pose = sample_commands(scenario, sample.z, sample.u, sample.fhat)
        if sample.j < 0:
            self._before(sample, v, u)
            return
        if self.done:
            return
        t = self.count * scenario.plant.T
        if self.count >= 1:
            reason, why = stop_reason(scenario, t, sample.z, sample.r)
            if reason:
                self.stopped = (self.count, reason, why)
                return
        z = np.asarray(sample.z, float)
        r = np.asarray(sample.r, float)
        err = z - r
        sq = err * err
        self._sq = sq if self._sq is None else self._sq + sq
        est = np.array([float(sample.fhat) - float(sample.truth)])
        est = est * est
        self._est = est if self._est is None else self._est + est
        if t >= scenario.settle_time - 1e-9:
            self._after += 1
            self._sq_after = sq if self._sq_after is None else self._sq_after + sq
            self._est_after = est if self._est_after is None else self._est_after + est
        abs_u = np.abs(u)
        self._abs_u = abs_u if self._abs_u is None else _nanmax(self._abs_u, abs_u)
        gap = float(sample.gap)
        if scenario.model == 'paper':
            self._paper(v, z, gap)
        else:
            self._robot(z, u, pose, gap)
        self.missed += 0 if sample.answered else 1
        self.count += 1
        if self.trace is not None:
            self._record(sample, t, v, u, pose)

    def _before(self, sample: Sample, v, u) -> None:
        scenario = self.scenario
        if scenario.model == 'paper':
            self._previous = np.asarray(v, float)
        elif scenario.plant.model == 'unicycle':
            self._previous = np.asarray(u, float)
        else:                                   # chained inputs -> (v, omega)
            c_0 = math.cos(math.atan(np.asarray(sample.z, float)[1]))
            u = np.asarray(u, float)
            self._previous = np.array([u[0] / c_0, u[1] * c_0 * c_0])
        if self.trace is not None:
            self.trace.v_before, self.trace.u_before = v, u
            self.trace.z_before = np.asarray(sample.z, float)

    def _paper(self, v, z, gap) -> None:
        m = self.scenario.mpc
        before = np.zeros(3) if self._previous is None else self._previous
        self._checks['v'].add(v, np.asarray(m.u_min, float), np.asarray(m.u_max, float))
        self._checks['dv'].add((v - before) / gap, np.asarray(m.du_min, float),
                               np.asarray(m.du_max, float))
        self._checks['z'].add(z, np.asarray(m.y_min, float), np.asarray(m.y_max, float))
        self._previous = v

    def _robot(self, z, u, pose, gap) -> None:
        s = self.scenario.robot_mpc
        if self.scenario.plant.model == 'unicycle':
            vw = u
            theta = pose[2]
        else:
            theta = np.arctan(z[1])
            c = np.cos(theta)
            vw = np.array([u[0] / c, u[1] * c * c])
        before = np.zeros(2) if self._previous is None else self._previous
        rates = (vw - before) / (self.scenario.plant.T * gap)
        abs_theta = np.abs(theta)
        self._theta = abs_theta if self._theta is None else _nanmax(self._theta, abs_theta)
        checks = self._checks
        checks['speed'].add(vw[:1], -s.v_max, s.v_max)
        checks['omega'].add(vw[1:], -s.omega_max, s.omega_max)
        checks['accel'].add(rates[:1], -s.a_max, s.a_max)
        checks['alpha'].add(rates[1:], -s.alpha_max, s.alpha_max)
        if s.track_width > 0.0:          # differential drive: wheel speeds v -+ omega b / 2
            half = 0.5 * s.track_width * vw[1:]
            checks['wheel'].add(np.concatenate([vw[:1] - half, vw[:1] + half]),
                                -s.wheel_speed_max, s.wheel_speed_max)
        self._previous = vw

    def _record(self, sample: Sample, t, v, u, pose) -> None:
        trace = self.trace
        append_sample(trace, t, sample.z, sample.r, sample.fhat, sample.truth, v, u, pose)
        if trace.gaps is None:
            trace.gaps = []
        trace.gaps.append(sample.gap)

    def result(self) -> Optional[Dict[str, Any]]:
        """
        Return the figures (keys of ``metrics`` but compute times, statuses and fallbacks).

        :returns: None when no sample was taken.
        """
        n = self.count
        if n == 0:
            return None
        scenario = self.scenario
        T = scenario.plant.T

        def root(total, count):
            return [math.nan] * len(total) if total is None or count == 0 else \
                np.sqrt(total / count).tolist()

        out = {
            'scenario': scenario.name, 'model': scenario.model,
            'plant': scenario.plant.model, 'estimator': scenario.estimator,
            'reference': scenario.reference.kind, 'steps': int(n), 'duration': n * T,
            'rmse': root(self._sq, n),
            'rmse_after_settle': root(self._sq_after if self._after else np.zeros(3),
                                      self._after),
            'settle_time': scenario.settle_time,
            'max_abs_u': self._abs_u.tolist(),
            'estimator_rmse': root(self._est, n)[0],
            'estimator_rmse_after_settle': root(self._est_after if self._after else
                                                np.zeros(1), self._after)[0],
        }
        checks = {name: check.result() for name, check in self._checks.items()}
        if scenario.model == 'paper':
            out['max_bound_violation'] = max(checks['v'], checks['dv'])
            out['max_output_violation'] = checks['z']
        else:
            theta_max = math.radians(scenario.robot_mpc.theta_max_deg)
            out.update({
                'max_speed_violation': checks['speed'],
                'max_omega_violation': checks['omega'],
                'max_accel_violation': checks['accel'],
                'max_alpha_violation': checks['alpha'],
                'max_abs_theta_deg': float(np.degrees(self._theta)),
                'theta_violation_deg': float(max(0.0, np.degrees(self._theta - theta_max))),
                'max_wheel_violation': checks['wheel'],
                'max_bound_violation': max(checks['speed'], checks['omega'], checks['accel'],
                                           checks['alpha'], checks['wheel']),
            })
        out['max_qp_clip'] = None
        return out
