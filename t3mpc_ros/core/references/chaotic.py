"""
The paper's chaotic system (62), hyperchaotic by default, and its RK4 integration.

The forms, the attractor's centre and ranges and why the printed form is not chaotic are in
:mod:`t3mpc_ros.core.references.reference` (the reference kinds) and ERRATA section 1.
"""

import math
from typing import Any, Sequence, Tuple

import numpy as np

CHAOTIC_FORMS = ('hyperchaotic', 'printed')


#: Mid-range of (x11, x12, x13, x14) on the hyperchaotic attractor (ERRATA section 1).
ATTRACTOR_CENTRE = (0.0, 0.0, 5.1, 0.0)


#: Measured ranges of (x11, x12, x13, x14) on the hyperchaotic attractor (ERRATA section 1).
ATTRACTOR_RANGES = ((-38.0, 38.0), (-8.9, 8.6), (1.5, 8.7), (-83.0, 82.0))


#: Largest RK4 step (s of chaotic time) used for (62); larger steps are sub-divided.
MAX_CHAOTIC_STEP = 0.005


#: Step bound (s) for the warm-up integration.
WARMUP_STEP = 0.002


def form_coefficient(form: str) -> float:
    """Coefficient of x11 in x12' (+25 hyperchaotic, -25 printed)."""
    if form not in CHAOTIC_FORMS:
        raise ValueError('chaotic form {!r} is invalid: must be one of {}'.format(
            form, ', '.join(repr(f) for f in CHAOTIC_FORMS)))
    return 25.0 if form == 'hyperchaotic' else -25.0


def chaotic_rhs(s: Sequence[float], form: str = 'hyperchaotic') -> np.ndarray:
    """
    Right-hand side of the chaotic reference system, eq. (62).

    'printed': x11' = 35 x12 x13 + 35 (x12 - x11); x12' = -5 x11 x13 - 25 x11 + x12 + x14;
    x13' = x11 x12 - 4 x13; x14' = -100 x12.  'hyperchaotic' (ERRATA section 1): the same
    with x12' = +25 x11 - 5 x11 x13 + x12 + x14.

    :param s: state (x11, x12, x13, x14), shape (4,).
    :param form: 'hyperchaotic' or 'printed'.
    :returns: ds/dt, shape (4,).
    """
    c25 = form_coefficient(form)
    a, b, c, d = (float(v) for v in np.asarray(s, dtype=float).reshape(4))
    return np.array([35.0 * b * c + 35.0 * (b - a), -5.0 * a * c + c25 * a + b + d,
                     a * b - 4.0 * c, -100.0 * b])


def rk4(state: Tuple[float, float, float, float], h: float, n: int,
        c25: float) -> Tuple[float, float, float, float]:
    """Advance (62) by n classic RK4 steps of size h, on Python floats (fast for 4 states)."""
    a, b, c, d = state
    half = 0.5 * h
    s6 = h / 6.0
    for _ in range(n):
        a1 = 35.0 * b * c + 35.0 * (b - a)
        b1 = -5.0 * a * c + c25 * a + b + d
        c1 = a * b - 4.0 * c
        d1 = -100.0 * b
        a_, b_, c_, d_ = a + half * a1, b + half * b1, c + half * c1, d + half * d1
        a2 = 35.0 * b_ * c_ + 35.0 * (b_ - a_)
        b2 = -5.0 * a_ * c_ + c25 * a_ + b_ + d_
        c2 = a_ * b_ - 4.0 * c_
        d2 = -100.0 * b_
        a_, b_, c_, d_ = a + half * a2, b + half * b2, c + half * c2, d + half * d2
        a3 = 35.0 * b_ * c_ + 35.0 * (b_ - a_)
        b3 = -5.0 * a_ * c_ + c25 * a_ + b_ + d_
        c3 = a_ * b_ - 4.0 * c_
        d3 = -100.0 * b_
        a_, b_, c_, d_ = a + h * a3, b + h * b3, c + h * c3, d + h * d3
        a4 = 35.0 * b_ * c_ + 35.0 * (b_ - a_)
        b4 = -5.0 * a_ * c_ + c25 * a_ + b_ + d_
        c4 = a_ * b_ - 4.0 * c_
        d4 = -100.0 * b_
        a += s6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        b += s6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        c += s6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        d += s6 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
    return a, b, c, d


def _state4(x0: Any, where: str) -> Tuple[float, float, float, float]:
    arr = np.asarray(x0, dtype=float)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise ValueError('{}: x0 = {!r} must be 4 finite numbers'.format(where, x0))
    return float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3])


def chaotic_trajectory(x0: Sequence[float], dt: float, n_steps: int,
                       form: str = 'hyperchaotic') -> np.ndarray:
    """
    Integrate (62) with fixed-step RK4.

    :param x0: initial state, shape (4,).
    :param dt: step in seconds (> 0).
    :param n_steps: number of steps (>= 0).
    :param form: 'hyperchaotic' or 'printed'.
    :returns: states at t = 0, dt, ..., n_steps dt, shape (n_steps + 1, 4).
    """
    c25 = form_coefficient(form)
    if not (math.isfinite(dt) and dt > 0.0) or n_steps < 0:
        raise ValueError('chaotic_trajectory: dt = {!r} must be > 0 and n_steps = {!r} >= 0'
                         .format(dt, n_steps))
    s = _state4(x0, 'chaotic_trajectory')
    out = np.empty((int(n_steps) + 1, 4))
    out[0] = s
    for n in range(1, int(n_steps) + 1):
        s = rk4(s, dt, 1, c25)
        out[n] = s
    return out


def lyapunov_exponent(form: str = 'hyperchaotic', x0: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
                      dt: float = 0.002, t_total: float = 200.0,
                      t_transient: float = 20.0) -> float:
    """
    Largest Lyapunov exponent of (62) (1/s), by Benettin's two-trajectory method.

    After ``t_transient`` seconds (discarded), a companion trajectory starts 1e-8 away; both
    advance by RK4 with step dt, and after every step the separation is measured and rescaled
    back to 1e-8 along its current direction.  The exponent is the mean log growth per
    second over ``t_total`` seconds.

    :param form: 'hyperchaotic' or 'printed'.
    :param x0: initial state, shape (4,).
    :param dt: RK4 step, s.
    :param t_total: averaging time after the transient, s.
    :param t_transient: discarded initial time, s (>= 0).
    :returns: the exponent estimate, 1/s.
    """
    c25 = form_coefficient(form)
    if not (math.isfinite(dt) and dt > 0.0 and math.isfinite(t_total) and t_total > 0.0
            and math.isfinite(t_transient) and t_transient >= 0.0):
        raise ValueError('lyapunov_exponent: dt = {!r} and t_total = {!r} must be > 0 and '
                         't_transient = {!r} >= 0'.format(dt, t_total, t_transient))
    s = rk4(_state4(x0, 'lyapunov_exponent'), dt, int(round(t_transient / dt)), c25)
    d0 = 1e-8
    e = d0 / 2.0  # initial separation d0 along (1, 1, 1, 1) / 2
    y = (s[0] + e, s[1] + e, s[2] + e, s[3] + e)
    n = max(1, int(round(t_total / dt)))
    total = 0.0
    for _ in range(n):
        s = rk4(s, dt, 1, c25)
        y = rk4(y, dt, 1, c25)
        diff = (y[0] - s[0], y[1] - s[1], y[2] - s[2], y[3] - s[3])
        dist = math.sqrt(diff[0] ** 2 + diff[1] ** 2 + diff[2] ** 2 + diff[3] ** 2)
        if not math.isfinite(dist) or dist == 0.0:
            raise RuntimeError('lyapunov_exponent: separation became {!r}; the orbit diverged '
                               'or collapsed (try a smaller dt)'.format(dist))
        total += math.log(dist / d0)
        g = d0 / dist
        y = (s[0] + g * diff[0], s[1] + g * diff[1], s[2] + g * diff[2], s[3] + g * diff[3])
    return total / (n * dt)
