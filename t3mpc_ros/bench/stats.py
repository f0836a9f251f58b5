"""The benchmarks' statistics: median and p99, the machine reference, a solver's time."""

import time
from typing import Dict, List

import numpy as np

from t3mpc_ros.core.stats import median_p99


def stats(seconds) -> Dict[str, float]:
    """Return median and p99 in microseconds of a list of durations in seconds."""
    median_us, p99_us = median_p99(seconds, 1e6)
    return {'median_us': median_us, 'p99_us': p99_us, 'n': int(np.size(seconds))}


def machine_reference(repeats: int) -> Dict[str, float]:
    """Return the time of 10^6 Python additions [ms] and of a 32 x 32 matvec [us]."""
    loop, matvec = [], []
    m = np.random.default_rng(0).normal(size=(32, 32))
    v = np.ones(32)
    for _ in range(repeats):
        start = time.perf_counter()
        total = 0.0
        for i in range(1000000):
            total += i
        loop.append(time.perf_counter() - start)
        for _ in range(200):
            start = time.perf_counter()
            m @ v
            matvec.append(time.perf_counter() - start)
    return {'python_1e6_additions_ms': float(np.median(loop) * 1e3),
            'numpy_matvec_32_us': stats(matvec)['median_us']}


def time_solver(controller) -> List[float]:
    """
    Time the QP solver's update and solve calls of a controller; return the running list.

    The instance's ``update`` and ``solve`` are wrapped (the class is untouched); each
    sample's OSQP time (vector and matrix updates, the KKT refactorization an update of A
    implies, and the solve) is appended by :func:`closed_loop` after every step.
    """
    solver = controller._solver
    spent = [0.0]
    for name in ('update', 'solve'):
        inner = getattr(solver, name)

        def timed(*args, _inner=inner, **kwargs):
            start = time.perf_counter()
            try:
                return _inner(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - start
        setattr(solver, name, timed)
    return spent
