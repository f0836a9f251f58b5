#!/usr/bin/env python3
"""
Benchmarks of the engine's hot paths, each against a peer measured in the same run.

Usage: ``python3 tools/dev.py shell python tools/bench.py [--steps N] [--json FILE]``

Every figure is the median and p99 over N closed-loop steps (default 2000) of a real run,
so the QPs have the active sets of a real run.  Peers, interleaved step by step so that
machine noise hits both alike:

- paper-mode QP: OSQP set up once with ``update(q, l, u)`` + warm start (what the package
  does) against OSQP set up anew every step, against quadprog (exact dense active set),
  and against the unconstrained precomputed gain (43) (a lower bound, not a solution of
  the constrained problem);
- T3-FLS: predict + RLS update against the same for type-1 and interval type-2;
- robot-mode step (N = 25, linearization included) with and without the estimate.
"""

import argparse
import json
from pathlib import Path
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from t3mpc_ros.core.fuzzy import EstimatorSettings, FuzzySettings, OnlineEstimator  # noqa: E402
from t3mpc_ros.core.mpc import discrete_model, PaperMPC, PaperMPCSettings  # noqa: E402


def _stats(samples):
    a = np.asarray(samples) * 1e6
    return {'median_us': float(np.median(a)), 'p99_us': float(np.percentile(a, 99)),
            'n': int(a.size)}


def bench_paper_qp(steps: int):
    """Paper-mode QP on a constrained pulse-tracking run (|u| <= 2, |du| <= 0.5)."""
    import osqp
    import quadprog
    from scipy import sparse
    s = PaperMPCSettings(ny=10, nu=10, u_min=(-2.0,) * 3, u_max=(2.0,) * 3,
                         du_min=(-0.5,) * 3, du_max=(0.5,) * 3, eps_abs=1e-3, eps_rel=1e-3)
    mpc = PaperMPC(s)
    Ad, Bd, _ = discrete_model(s)
    x = np.array([0.5, -0.5, 1.5])
    times = {'osqp_update_warm': [], 'osqp_setup_each_step': [], 'quadprog': [],
             'unconstrained_gain': []}
    active = 0
    for k in range(steps):
        t = (k + 1 + np.arange(s.ny)) * s.T
        w = np.stack([np.sign(np.sin(0.8 * t)), np.sign(np.sin(0.8 * t + 1)),
                      np.sign(np.sin(0.8 * t + 2))], axis=1)
        v_prev = mpc.v_prev.copy()
        g = mpc.linear_term(x, v_prev, w)
        lower, upper = mpc._bounds(v_prev, mpc.Phi @ np.concatenate([x, v_prev]))
        start = time.perf_counter()
        fresh = osqp.OSQP()
        fresh.setup(P=sparse.triu(sparse.csc_matrix(mpc.H), format='csc'), q=g,
                    A=sparse.csc_matrix(mpc.A_c), l=lower, u=upper, eps_abs=s.eps_abs,
                    eps_rel=s.eps_rel, verbose=False)
        fresh.solve(raise_error=False)
        times['osqp_setup_each_step'].append(time.perf_counter() - start)
        finite_hi, finite_lo = upper < 1e29, lower > -1e29
        C = np.vstack([-mpc.A_c[finite_hi], mpc.A_c[finite_lo]])
        b = np.concatenate([-upper[finite_hi], lower[finite_lo]])
        start = time.perf_counter()
        quadprog.solve_qp(mpc.H, -g, C.T, b)
        times['quadprog'].append(time.perf_counter() - start)
        start = time.perf_counter()
        mpc.unconstrained(x, v_prev, w)
        times['unconstrained_gain'].append(time.perf_counter() - start)
        start = time.perf_counter()
        result = mpc.solve(x, w)
        times['osqp_update_warm'].append(time.perf_counter() - start)
        active += result.active
        x = Ad @ x + Bd @ result.v
    out = {name: _stats(v) for name, v in times.items()}
    out['active_constraint_fraction'] = active / steps
    return out


def bench_fuzzy(steps: int):
    """Predict + update of the estimator, three kinds side by side."""
    rng = np.random.default_rng(0)
    estimators = {kind: OnlineEstimator(FuzzySettings(kind=kind), EstimatorSettings())
                  for kind in ('t3', 'it2', 't1')}
    times = {kind: [] for kind in estimators}
    for k in range(steps):
        x = np.array([np.sin(0.01 * k), np.cos(0.013 * k), np.sin(0.007 * k + 1)])
        target = 0.5 * np.sin(x[0]) * x[2] + 0.2 * x[1] ** 2 + 0.01 * rng.normal()
        for kind, est in estimators.items():
            start = time.perf_counter()
            est.predict(x, None)
            est.update(x, None, target)
            times[kind].append(time.perf_counter() - start)
    return {kind: _stats(v) for kind, v in times.items()}


def bench_robot(steps: int):
    """Robot-mode step on the robot_perturbed scenario, with and without the estimate."""
    from t3mpc_ros.cli.files import load_scenario_mapping
    from t3mpc_ros.core.scenario import ClosedLoop, scenario_from_mapping
    out = {}
    for estimator in ('t3', 'none'):
        data = load_scenario_mapping('robot_perturbed')
        data.update(estimator=estimator, duration=steps * 0.02)
        loop = ClosedLoop(scenario_from_mapping(data, 'robot_perturbed'))
        trace = loop.run()
        out['estimator_' + estimator] = _stats(trace.compute)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--steps', type=int, default=2000)
    parser.add_argument('--json', help='write the results to this file')
    args = parser.parse_args(argv)
    results = {'paper_qp': bench_paper_qp(args.steps), 'fuzzy': bench_fuzzy(args.steps),
               'robot_step': bench_robot(args.steps)}
    for group, items in results.items():
        print('==', group)
        for name, value in items.items():
            if isinstance(value, dict):
                print('  {:<24} median {:8.1f} us   p99 {:8.1f} us'.format(
                    name, value['median_us'], value['p99_us']))
            else:
                print('  {:<24} {:.3f}'.format(name, value))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
