"""
Reference signals r[k] (shape (3,), one value per sample t = k T) for the chained outputs.

Kinds (``ReferenceSettings.kind``):

* ``'chaotic'`` -- the paper's chaotic reference, eq. (62).  As printed it is not chaotic
  (the origin is a stable equilibrium, ERRATA section 1); the default ``form='hyperchaotic'``
  flips one sign (``x12' = +25 x11 - 5 x11 x13 + x12 + x14``), which makes the system
  hyperchaotic with a largest Lyapunov exponent of about 2.3 1/s.  The printed system stays
  available as ``form='printed'``.  The chaotic time runs ``time_scale`` times slower than
  the robot's (``time_scale * T`` per sample), and each output is an affine map of one
  chaotic state: ``r_i = offset_i + amplitude_i * (x_{channel_i} - centre)``, where centre is
  the mid-range of that state on the attractor, :data:`ATTRACTOR_CENTRE` = (0, 0, 5.1, 0)
  (ranges x11 [-38, 38], x12 [-8.9, 8.6], x13 [1.5, 8.7], x14 [-83, 82]).  With the default
  amplitudes (0.05, 0.2, 0.2) the reference spans about [-1.9, 1.9] x [-1.8, 1.7] x
  [-0.72, 0.72].  For secure patrol, a secret key and a patrol id select the initial
  condition (:func:`keyed_initial_condition`): the route is reproducible with the key and
  unpredictable without it.  That alone hides only the start: the equations are public, so
  an observer who sees the route for half a second predicts it for minutes (docs/patrol.md).
  With ``key_horizon`` H > 0 (the *keyed horizon*), every H seconds (at t_j = j H, j >= 1)
  the hidden state x14 is re-seeded by a keyed amount (:func:`segment_kick`, from
  HMAC-SHA256(key, patrol id, j)) and the route blends from the old orbit to the new one
  over ``key_blend`` seconds, so the route beyond t + H depends on key material that nothing
  before t reveals.
* ``'pulse'`` -- per channel, ``levels_high`` for the first ``duty`` fraction of each
  ``period`` and ``levels_low`` for the rest.
* ``'sine'`` -- ``sine_offset + sine_amplitude * sin(2 pi sine_frequency_hz t + sine_phase)``.
* ``'constant'`` -- ``constant_value``.
* ``'feasible'`` -- a path the two-input chained robot can follow exactly: reference inputs
  ``u1r = speed + speed_amplitude sin(2 pi speed_frequency_hz t)`` and
  ``u2r = steer_amplitude cos(2 pi steer_frequency_hz t)`` (cosine so that r2 oscillates about
  its start instead of drifting), held over each sample, drive ``r1' = u1r, r2' = u2r,
  r3' = r2 u1r`` from ``feasible_x0``.  With held inputs these equations integrate in closed
  form (``r3`` gains ``T u1 (r2 + T u2 / 2)`` per sample; RK4 gives the same since the
  solution is a quadratic in t), so applying ``inputs(k)`` to the sampled plant with
  F = d = 0 reproduces ``value(k + 1)`` exactly.

Samples are generated lazily in chunks of :data:`CHUNK` and cached (least recently used,
:data:`CACHED_CHUNKS` chunks kept).  The integrating kinds also store the state at the start
of every chunk (a few floats per chunk), so an evicted chunk is regenerated bit for bit:
``value`` and ``preview`` are O(1) amortized for a run of any length.
"""

from collections import OrderedDict
from dataclasses import dataclass
import hashlib
import hmac
import math
import numbers
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np

from t3mpc_ros.core.settings import (bounded, fail, from_mapping, require_choice,
                                     require_magnitude, require_ranges)

REFERENCE_KINDS = ('chaotic', 'pulse', 'sine', 'feasible', 'constant')
CHAOTIC_FORMS = ('hyperchaotic', 'printed')

#: Mid-range of (x11, x12, x13, x14) on the hyperchaotic attractor (ERRATA section 1).
ATTRACTOR_CENTRE = (0.0, 0.0, 5.1, 0.0)
#: Measured ranges of (x11, x12, x13, x14) on the hyperchaotic attractor (ERRATA section 1).
ATTRACTOR_RANGES = ((-38.0, 38.0), (-8.9, 8.6), (1.5, 8.7), (-83.0, 82.0))
#: Box the keyed initial condition is drawn from.  Every one of 800 random starts in
#: [-20, 20]^4 stayed on the attractor (bounded, not decaying) over 30 s of RK4 at 2 ms; the
#: only equilibrium, the origin, is a saddle whose stable set has zero volume.
KEY_BOX = ((-20.0, 20.0), (-8.0, 8.0), (1.5, 8.7), (-40.0, 40.0))

#: Largest RK4 step (s of chaotic time) used for (62); larger steps are sub-divided.
MAX_CHAOTIC_STEP = 0.005
#: Step bound (s) for the warm-up integration.
WARMUP_STEP = 0.002
#: Samples per generated chunk.
CHUNK = 1000
#: Caps on magnitudes (docs/errors.md): |levels, amplitudes, offsets, values| [m, or
#: tan(theta)]; sine frequencies [Hz]; |chaotic x0|: from every corner of [-20, 20]^4 both
#: forms stay finite without warm-up at the largest integration step (measured; from corners
#: of [-40, 40]^4, 72 of 162 runs overflowed, and x0 = 1e10 gives NaN at once).
MAX_VALUE = 1.0e3
MAX_FREQUENCY = 100.0
MAX_CHAOTIC_X0 = 20.0
#: Chunks kept in the cache.
CACHED_CHUNKS = 8
#: Keyed horizon: largest key_kick; the keyed |change| of x14 at a re-seed is in
#: [key_kick, 2 key_kick] and x14's attractor range is [-83, 82], so one of the two signs
#: always keeps x14 inside it.
MAX_KICK = 40.0
#: Keyed horizon: keyed candidates tried per re-seed before the farthest-moving one is taken.
KICK_ATTEMPTS = 16
#: Keyed horizon: growth of the smallest |change| from one candidate to the next.
KICK_GROWTH = 1.25
#: Keyed horizon: a candidate is taken only if the route with it is no faster (largest
#: |r[k+1] - r[k]| over the segment) than this times the route without the re-seed.  Measured
#: (docs/patrol.md): without the rule a re-seed made the robot-mode route exceed v_max 5.1 %
#: of the time against 4.0 % without re-seeds, and its x1 tracking error 1.4 x.
KEY_PACE = 1.0


def _coefficient(form: str) -> float:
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
    c25 = _coefficient(form)
    a, b, c, d = (float(v) for v in np.asarray(s, dtype=float).reshape(4))
    return np.array([35.0 * b * c + 35.0 * (b - a), -5.0 * a * c + c25 * a + b + d,
                     a * b - 4.0 * c, -100.0 * b])


def _rk4(state: Tuple[float, float, float, float], h: float, n: int,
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
    c25 = _coefficient(form)
    if not (math.isfinite(dt) and dt > 0.0) or n_steps < 0:
        raise ValueError('chaotic_trajectory: dt = {!r} must be > 0 and n_steps = {!r} >= 0'
                         .format(dt, n_steps))
    s = _state4(x0, 'chaotic_trajectory')
    out = np.empty((int(n_steps) + 1, 4))
    out[0] = s
    for n in range(1, int(n_steps) + 1):
        s = _rk4(s, dt, 1, c25)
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
    c25 = _coefficient(form)
    if not (math.isfinite(dt) and dt > 0.0 and math.isfinite(t_total) and t_total > 0.0
            and math.isfinite(t_transient) and t_transient >= 0.0):
        raise ValueError('lyapunov_exponent: dt = {!r} and t_total = {!r} must be > 0 and '
                         't_transient = {!r} >= 0'.format(dt, t_total, t_transient))
    s = _rk4(_state4(x0, 'lyapunov_exponent'), dt, int(round(t_transient / dt)), c25)
    d0 = 1e-8
    e = d0 / 2.0  # initial separation d0 along (1, 1, 1, 1) / 2
    y = (s[0] + e, s[1] + e, s[2] + e, s[3] + e)
    n = max(1, int(round(t_total / dt)))
    total = 0.0
    for _ in range(n):
        s = _rk4(s, dt, 1, c25)
        y = _rk4(y, dt, 1, c25)
        diff = (y[0] - s[0], y[1] - s[1], y[2] - s[2], y[3] - s[3])
        dist = math.sqrt(diff[0] ** 2 + diff[1] ** 2 + diff[2] ** 2 + diff[3] ** 2)
        if not math.isfinite(dist) or dist == 0.0:
            raise RuntimeError('lyapunov_exponent: separation became {!r}; the orbit diverged '
                               'or collapsed (try a smaller dt)'.format(dist))
        total += math.log(dist / d0)
        g = d0 / dist
        y = (s[0] + g * diff[0], s[1] + g * diff[1], s[2] + g * diff[2], s[3] + g * diff[3])
    return total / (n * dt)


def keyed_initial_condition(key: bytes, patrol_id: str) -> np.ndarray:
    """
    Derive the initial condition of (62) from a secret key and a patrol id.

    The 32 bytes of HMAC-SHA256(key, patrol_id as UTF-8) are read as four big-endian 64-bit
    integers u_i, and x0_i = lo_i + (u_i / 2^64) (hi_i - lo_i) in :data:`KEY_BOX`.  The
    reference's warm-up then carries the orbit onto the attractor, where sensitivity to the
    initial condition makes the route unpredictable without the key.

    :param key: secret key, non-empty bytes.
    :param patrol_id: patrol identifier (any string; different ids give different routes).
    :returns: x0, shape (4,).
    :raises ValueError: if key is not non-empty bytes or patrol_id is not a string.
    """
    _check_key(key, patrol_id, 'keyed_initial_condition')
    digest = hmac.new(bytes(key), patrol_id.encode('utf-8'), hashlib.sha256).digest()
    x0 = np.empty(4)
    for i, (lo, hi) in enumerate(KEY_BOX):
        u = int.from_bytes(digest[8 * i:8 * i + 8], 'big') / 2.0 ** 64
        x0[i] = lo + u * (hi - lo)
    return x0


def _check_key(key: Any, patrol_id: Any, where: str) -> None:
    if not isinstance(key, (bytes, bytearray)) or len(key) == 0:
        raise ValueError('{}: key must be non-empty bytes, got {}'.format(where, type(
            key).__name__ if not isinstance(key, (bytes, bytearray)) else 'empty bytes'))
    if not isinstance(patrol_id, str):
        raise ValueError('{}: patrol_id = {!r} must be a string'.format(where, patrol_id))


def segment_kick(key: bytes, patrol_id: str, segment: int, x14: float,
                 low: float = 20.0, attempt: int = 0) -> float:
    """
    Return the keyed change of x14 at the re-seed that starts segment ``segment``.

    The message is the patrol id (UTF-8), a zero byte, the ASCII tag ``segment``, the
    segment index as 8 big-endian bytes and the attempt as one byte, so that it never equals
    a bare patrol id (the initial condition's message).  Of HMAC-SHA256(key, message),
    bytes 0-7 give the magnitude ``low (1 + u)`` in [low, 2 low] (u uniform in [0, 1)) and
    the low bit of byte 8 the sign; the sign is flipped when it would carry x14 out of its
    attractor range (one of the two signs always stays inside, since |x14| <= 83 and the
    magnitude <= 2 :data:`MAX_KICK` = 80), so the re-seeded orbit starts inside the region
    the orbits visit.

    :param key: secret key, non-empty bytes.
    :param patrol_id: patrol identifier.
    :param segment: index j >= 1 of the segment (it starts at t = j key_horizon).
    :param x14: the state x14 at the re-seed.
    :param low: the smallest |change| (key_kick), in (0, MAX_KICK].
    :param attempt: candidate number, 0..255 (:class:`Reference` takes the first candidate
        that moves the route by key_spread).
    :returns: the change of x14.
    """
    _check_key(key, patrol_id, 'segment_kick')
    if isinstance(segment, bool) or not isinstance(segment, numbers.Integral) or segment < 1:
        raise ValueError('segment_kick: segment = {!r} must be an integer >= 1'.format(segment))
    if not 0.0 < low <= MAX_KICK:
        raise ValueError('segment_kick: low = {!r} must be in (0, {}]'.format(low, MAX_KICK))
    if not 0 <= attempt <= 255:
        raise ValueError('segment_kick: attempt = {!r} must be in 0..255'.format(attempt))
    message = patrol_id.encode('utf-8') + b'\x00segment' + int(segment).to_bytes(
        8, 'big') + bytes((attempt,))
    digest = hmac.new(bytes(key), message, hashlib.sha256).digest()
    kick = low * (1.0 + int.from_bytes(digest[:8], 'big') / 2.0 ** 64)
    if digest[8] & 1:
        kick = -kick
    x_lo, x_hi = ATTRACTOR_RANGES[3]
    if not x_lo <= x14 + kick <= x_hi:
        kick = -kick
    return kick


def smoothstep(tau: Any) -> Any:
    """
    Return the quintic blend weight 10 tau^3 - 15 tau^4 + 6 tau^5 (tau clipped to [0, 1]).

    Its first and second derivatives vanish at both ends, so a blend with it keeps the
    route's velocity and acceleration continuous.
    """
    tau = np.clip(tau, 0.0, 1.0)
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


def horizon_samples(settings: 'ReferenceSettings') -> Tuple[int, int]:
    """
    Return the keyed horizon's (samples per segment, samples per blend); (0, 0) when off.

    H and key_blend are rounded to whole samples (a segment at least 2, a blend 1 to a
    segment).  The schedule is public: only the re-seeds' changes are keyed.
    """
    if settings.kind != 'chaotic' or settings.key_horizon <= 0.0:
        return 0, 0
    segment = max(2, int(round(settings.key_horizon / settings.T)))
    return segment, max(1, min(segment, int(round(settings.key_blend / settings.T))))


def _vector(obj: Any, name: str, value: Any, n: int) -> Tuple[float, ...]:
    """Fail unless value is a sequence of n finite numbers; return it as a tuple of floats."""
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(
            value, (Sequence, np.ndarray)) or len(value) != n:
        fail(obj, name, value, 'a sequence of {} finite numbers'.format(n))
    for v in value:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            fail(obj, name, value, 'a sequence of {} finite numbers'.format(n))
    return tuple(float(v) for v in value)


@dataclass(frozen=True)
class ReferenceSettings:
    """
    Settings of a reference signal (filled from the ``reference:`` section of a scenario).

    Fields not used by the selected kind are validated but ignored.  Every level, amplitude,
    offset and value below is capped at |.| <= 1000 (docs/errors.md).

    :param kind: 'chaotic', 'pulse', 'sine', 'feasible' or 'constant'.
    :param T: sampling period, s, in [1e-4, 1].
    :param form: chaotic: 'hyperchaotic' (sign-corrected (62), default) or 'printed'.
    :param x0: chaotic: initial (x11, x12, x13, x14), four numbers with |x0_i| <= 20;
        ignored when a key is given.
    :param time_scale: chaotic: seconds of chaotic time per second of robot time, in
        [1e-4, 10]; the
        system advances time_scale * T per sample.  The reference rates scale with it: at
        0.1 with the default amplitudes, |r'| has median (0.76, 0.57, 0.31) and 99th
        percentile (4.4, 4.9, 1.9) per second (peaks 11, 16, 5.6), so a robot limited to
        |u| <= 2 needs about 0.03 to follow it closely.
    :param warmup: chaotic: seconds of (unscaled) chaotic time integrated and discarded first
        so the orbit is on the attractor, in [0, 1000].
    :param channels: chaotic: three indices in 0..3 of the chaotic states feeding r1, r2, r3
        (paper: x11, x12, x13 = (0, 1, 2)).
    :param amplitude: chaotic: per-output gain on (state - ATTRACTOR_CENTRE), three finite
        numbers.
    :param offset: chaotic: per-output offset, three finite numbers.
    :param key_horizon: chaotic, keyed: the keyed horizon H, s of robot time, in [0, 1e4];
        0 = off (only the initial condition is keyed).  Every H s the hidden state x14 is
        re-seeded by a keyed amount, so that no observer predicts the route more than H +
        key_blend s ahead (docs/patrol.md); needs a key, and H >= key_blend.
    :param key_blend: chaotic, keyed horizon: s over which the route blends from the old
        orbit to the re-seeded one (quintic weight, so velocity and acceleration stay
        continuous), in [0.02, 100].
    :param key_kick: chaotic, keyed horizon: smallest keyed |change| of the hidden x14 at a
        re-seed (the change is in [key_kick, 2 key_kick], x14 spans [-83, 82]), in [1, 40];
        larger leaves an observer's prediction sooner but makes the route livelier
        (docs/patrol.md).
    :param key_spread: chaotic, keyed horizon: distance (m, over the three outputs) by which
        each re-seed must move the route from where it would be without it, within the
        blend, in [0, 10]: the re-seed takes the first of up to 16 keyed candidates that does
        (the later ones larger, key_kick x 1.25 each up to 40; else the one that moves it
        farthest), so that no re-seed is too small to notice.
    :param levels_low: pulse: per-output low level, three finite numbers.
    :param levels_high: pulse: per-output high level, three finite numbers.
    :param period: pulse: period, s, in [1e-3, 1e4].
    :param duty: pulse: fraction of the period at the high level, in [0.01, 0.99].
    :param sine_amplitude: sine: per-output amplitude, three finite numbers.
    :param sine_frequency_hz: sine: per-output frequency, Hz, three numbers in [0, 100].
    :param sine_phase: sine: per-output phase, rad, three finite numbers.
    :param sine_offset: sine: per-output offset, three finite numbers.
    :param constant_value: constant: the value of (r1, r2, r3), three finite numbers.
    :param speed: feasible: mean reference input u1r (m/s along z1), in [-10, 10].
    :param speed_amplitude: feasible: amplitude of the u1r oscillation (m/s), in [-10, 10].
    :param speed_frequency_hz: feasible: frequency of the u1r oscillation, Hz, in [0, 100].
    :param steer_amplitude: feasible: amplitude of u2r (1/s), in [-10, 10]; r2 swings by
        steer_amplitude / (2 pi steer_frequency_hz) about its start.
    :param steer_frequency_hz: feasible: frequency of u2r, Hz, in [1e-4, 100].
    :param feasible_x0: feasible: r at k = 0, three finite numbers.
    """

    # Scalar ranges (closed, as ROS parameter ranges are) are declared with bounded().
    kind: str = 'chaotic'
    T: float = bounded(0.02, 1.0e-4, 1.0)
    form: str = 'hyperchaotic'
    x0: tuple = (1.0, 1.0, 1.0, 1.0)
    time_scale: float = bounded(0.1, 1.0e-4, 10.0)
    warmup: float = bounded(5.0, 0.0, 1000.0)
    channels: tuple = (0, 1, 2)
    amplitude: tuple = (0.05, 0.2, 0.2)
    offset: tuple = (0.0, 0.0, 0.0)
    key_horizon: float = bounded(0.0, 0.0, 1.0e4)
    key_blend: float = bounded(2.0, 0.02, 100.0)
    key_kick: float = bounded(20.0, 1.0, MAX_KICK)
    key_spread: float = bounded(0.3, 0.0, 10.0)
    levels_low: tuple = (0.0, 0.0, 0.0)
    levels_high: tuple = (1.0, 1.0, 1.0)
    period: float = bounded(8.0, 1.0e-3, 1.0e4)
    duty: float = bounded(0.5, 0.01, 0.99)
    sine_amplitude: tuple = (1.0, 1.0, 1.0)
    sine_frequency_hz: tuple = (0.1, 0.2, 0.1)
    sine_phase: tuple = (0.0, 0.0, 1.5707963267948966)
    sine_offset: tuple = (0.0, 0.0, 0.0)
    constant_value: tuple = (0.0, 0.0, 0.0)
    speed: float = bounded(0.3, -10.0, 10.0)
    speed_amplitude: float = bounded(0.0, -10.0, 10.0)
    speed_frequency_hz: float = bounded(0.05, 0.0, 100.0)
    steer_amplitude: float = bounded(0.4, -10.0, 10.0)
    steer_frequency_hz: float = bounded(0.1, 1.0e-4, 100.0)
    feasible_x0: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        require_ranges(self)
        require_choice(self, 'kind', self.kind, REFERENCE_KINDS)
        require_choice(self, 'form', self.form, CHAOTIC_FORMS)
        object.__setattr__(self, 'x0', _vector(self, 'x0', self.x0, 4))
        ch = self.channels
        if isinstance(ch, (str, bytes, Mapping)) or not isinstance(ch, (Sequence, np.ndarray)) \
                or len(ch) != 3 or any(isinstance(c, bool) or not isinstance(c, numbers.Integral)
                                       or not 0 <= c <= 3 for c in ch):
            fail(self, 'channels', ch, 'three integer state indices in 0..3')
        object.__setattr__(self, 'channels', tuple(int(c) for c in ch))
        for name in ('amplitude', 'offset', 'levels_low', 'levels_high', 'sine_amplitude',
                     'sine_frequency_hz', 'sine_phase', 'sine_offset', 'constant_value',
                     'feasible_x0'):
            object.__setattr__(self, name, _vector(self, name, getattr(self, name), 3))
            require_magnitude(self, name, getattr(self, name), MAX_VALUE)
        if not all(0.0 <= f <= MAX_FREQUENCY for f in self.sine_frequency_hz):
            fail(self, 'sine_frequency_hz', self.sine_frequency_hz,
                 'three frequencies in [0, {}]'.format(MAX_FREQUENCY))
        require_magnitude(self, 'x0', self.x0, MAX_CHAOTIC_X0)
        if 0.0 < self.key_horizon < self.key_blend:
            fail(self, 'key_horizon', self.key_horizon,
                 '0 (off) or at least key_blend = {!r}, so that blends do not overlap'.format(
                     self.key_blend))
        if self.key_horizon > 0.0 and self.key_horizon < 2.0 * self.T:
            fail(self, 'key_horizon', self.key_horizon, '0 (off) or at least 2 T')


class Reference:
    """
    A reference signal sampled at t = k T, generated lazily in cached chunks.

    :param settings: :class:`ReferenceSettings`.
    :param key: optional secret key (bytes) for the keyed chaotic reference (secure patrol);
        only valid with kind 'chaotic'.  Keys are never part of the settings (never in YAML).
    :param patrol_id: patrol identifier combined with the key.
    :raises ValueError: on a key with a non-chaotic kind, a malformed key, a keyed horizon
        without a key, or a chaotic orbit that leaves the finite numbers.

    With ``key_horizon`` > 0, H and key_blend are rounded to whole samples
    (:attr:`segment_samples`, :attr:`blend_samples`): the re-seed of segment j happens at
    sample k_j = j segment_samples, and r[k_j + i] = (1 - w) map(old) + w map(new) with
    w = smoothstep(i / blend_samples), both orbits integrated on from k_j.
    """

    def __init__(self, settings: ReferenceSettings, key: Optional[bytes] = None,
                 patrol_id: str = '') -> None:
        self.settings = settings
        self.T = settings.T
        self.keyed = key is not None
        kind = settings.kind
        if self.keyed and kind != 'chaotic':
            raise ValueError('Reference: a key applies only to kind chaotic, not {!r}'
                             .format(kind))
        self._cache: 'OrderedDict[int, Tuple[np.ndarray, Optional[np.ndarray]]]' = OrderedDict()
        self._checkpoints: list = []
        self._stateful = kind in ('chaotic', 'feasible')
        self.horizon = kind == 'chaotic' and settings.key_horizon > 0.0
        if self.horizon and not self.keyed:
            raise ValueError('Reference: key_horizon = {!r} needs a key (the re-seeds are '
                             'keyed); give a key or set key_horizon to 0'.format(
                                 settings.key_horizon))
        self._key, self._patrol_id = key, patrol_id
        #: Keyed horizon: samples per segment and per blend (0 when off).
        self.segment_samples, self.blend_samples = horizon_samples(settings)
        if kind == 'chaotic':
            self.name = 'chaotic/{}{}{}'.format(settings.form, '/keyed' if self.keyed else '',
                                                '/horizon' if self.horizon else '')
            self._c25 = _coefficient(settings.form)
            x0 = keyed_initial_condition(key, patrol_id) if self.keyed else settings.x0
            h = settings.time_scale * settings.T
            self._nsub = max(1, int(math.ceil(h / MAX_CHAOTIC_STEP - 1e-9)))
            self._hsub = h / self._nsub
            n_warm = int(math.ceil(settings.warmup / WARMUP_STEP - 1e-9))
            s = tuple(float(v) for v in x0)
            if n_warm > 0:
                s = _rk4(s, settings.warmup / n_warm, n_warm, self._c25)
            self._check_finite(s, 0)
            # Keyed horizon: the checkpoint also holds the old orbit of a blend under way.
            self._checkpoints.append((s, None) if self.horizon else s)
            self._channels = np.array(settings.channels)
            centre = np.array(ATTRACTOR_CENTRE)[self._channels]
            self._gain = np.array(settings.amplitude)
            self._bias = np.array(settings.offset) - self._gain * centre
        else:
            self.name = kind
            if kind == 'feasible':
                self._checkpoints.append(settings.feasible_x0)

    def _check_finite(self, s: Tuple[float, ...], k: int) -> None:
        if not all(math.isfinite(v) for v in s):
            raise ValueError('Reference {}: the chaotic state became {!r} at sample {}; reduce '
                             'time_scale * T'.format(self.name, s, k))

    # -- chunk generation --------------------------------------------------------------------
    def _generate(self, c: int) -> Tuple[np.ndarray, Optional[np.ndarray], Any]:
        """Generate chunk c: (values (CHUNK, 3), inputs (CHUNK, 2) or None, end state)."""
        st = self.settings
        kind = st.kind
        k = np.arange(c * CHUNK, (c + 1) * CHUNK)
        t = k * st.T
        if kind == 'chaotic' and self.horizon:
            return self._generate_horizon(c)
        if kind == 'chaotic':
            states = np.empty((CHUNK, 4))
            s = self._checkpoints[c]
            for m in range(CHUNK):
                states[m] = s
                s = _rk4(s, self._hsub, self._nsub, self._c25)
            self._check_finite(s, (c + 1) * CHUNK)
            values = self._bias + self._gain * states[:, self._channels]
            return values, None, s
        if kind == 'feasible':
            u1 = st.speed + st.speed_amplitude * np.sin(2.0 * math.pi * st.speed_frequency_hz * t)
            u2 = st.steer_amplitude * np.cos(2.0 * math.pi * st.steer_frequency_hz * t)
            r10, r20, r30 = self._checkpoints[c]
            inc1 = st.T * u1
            inc2 = st.T * u2
            r1 = r10 + np.concatenate(([0.0], np.cumsum(inc1)))
            r2 = r20 + np.concatenate(([0.0], np.cumsum(inc2)))
            # Exact over a held sample: r2(t) = r2[k] + u2 t, so r3 gains
            # int_0^T u1 (r2[k] + u2 s) ds = T u1 (r2[k] + u2 T / 2).
            inc3 = st.T * u1 * (r2[:-1] + 0.5 * inc2)
            r3 = r30 + np.concatenate(([0.0], np.cumsum(inc3)))
            values = np.column_stack((r1[:-1], r2[:-1], r3[:-1]))
            end = (float(r1[-1]), float(r2[-1]), float(r3[-1]))
            return values, np.column_stack((u1, u2)), end
        if kind == 'pulse':
            frac = np.mod(t / st.period + 1e-9, 1.0)
            high = (frac < st.duty)[:, None]
            values = np.where(high, np.array(st.levels_high), np.array(st.levels_low))
            return values, None, None
        if kind == 'sine':
            omega = 2.0 * math.pi * np.array(st.sine_frequency_hz)
            values = np.array(st.sine_offset) + np.array(st.sine_amplitude) * np.sin(
                t[:, None] * omega + np.array(st.sine_phase))
            return values, None, None
        return np.tile(np.array(st.constant_value), (CHUNK, 1)), None, None

    def _orbit(self, s: Tuple[float, ...], n: int) -> np.ndarray:
        """Return gain * (mapped states) of the orbit from s over n samples, shape (n, 3)."""
        out = np.empty((n, 4))
        for i in range(n):
            out[i] = s
            s = _rk4(s, self._hsub, self._nsub, self._c25)
        return self._gain * out[:, self._channels]

    def _reseed(self, segment: int, s: Tuple[float, ...]) -> Tuple[float, ...]:
        """
        Return the re-seeded state of ``segment`` from the state s at its start.

        The first keyed candidate that moves the route by key_spread within the blend and
        keeps it no faster than the route without the re-seed (:data:`KEY_PACE`) over the
        segment; else the slowest of those that move it by key_spread; else the farthest.
        """
        st = self.settings
        n_blend, n_seg = self.blend_samples, self.segment_samples
        old = self._orbit(s, n_seg + 1)
        pace = KEY_PACE * float(np.max(np.linalg.norm(np.diff(old, axis=0), axis=1)))
        weight = smoothstep(np.arange(n_seg + 1) / n_blend)[:, None]
        found = []
        for attempt in range(KICK_ATTEMPTS):
            # Where the orbit hardly answers a change of x14, later candidates are larger
            # (x KICK_GROWTH each, up to MAX_KICK), so that the route still moves.
            low = min(MAX_KICK, st.key_kick * KICK_GROWTH ** attempt)
            kick = segment_kick(self._key, self._patrol_id, segment, s[3], low, attempt)
            start = (s[0], s[1], s[2], s[3] + kick)
            route = old + weight * (self._orbit(start, n_seg + 1) - old)
            moved = float(np.max(np.linalg.norm(route[:n_blend + 1] - old[:n_blend + 1],
                                                axis=1)))
            fast = float(np.max(np.linalg.norm(np.diff(route, axis=0), axis=1)))
            seen = moved >= st.key_spread
            if seen and fast <= pace:
                return start
            found.append((seen, -fast if seen else moved, attempt, start))
        return max(found)[3]

    def _generate_horizon(self, c: int) -> Tuple[np.ndarray, None, Any]:
        """Generate chunk c of the keyed-horizon chaotic reference (see the class doc)."""
        new = np.empty((CHUNK, 4))
        old = np.empty((CHUNK, 4))
        weight = np.ones(CHUNK)
        s, s_old = self._checkpoints[c]
        n_seg, n_blend = self.segment_samples, self.blend_samples
        for m in range(CHUNK):
            k = c * CHUNK + m
            i = k % n_seg                       # samples since the last re-seed
            if k > 0 and i == 0:
                s_old = s
                s = self._reseed(k // n_seg, s)
            elif s_old is not None and i >= n_blend:
                s_old = None
            new[m] = s
            if s_old is None:
                old[m] = s
            else:
                old[m] = s_old
                weight[m] = float(smoothstep(i / n_blend))
                s_old = _rk4(s_old, self._hsub, self._nsub, self._c25)
                self._check_finite(s_old, k + 1)
            s = _rk4(s, self._hsub, self._nsub, self._c25)
        self._check_finite(s, (c + 1) * CHUNK)
        w = weight[:, None]
        states = w * new[:, self._channels] + (1.0 - w) * old[:, self._channels]
        return self._bias + self._gain * states, None, (s, s_old)

    def _build(self, c: int) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        values, inputs, end = self._generate(c)
        if self._stateful and c + 1 == len(self._checkpoints):
            self._checkpoints.append(end)
        entry = (values, inputs)
        self._cache[c] = entry
        if len(self._cache) > CACHED_CHUNKS:
            self._cache.popitem(last=False)
        return entry

    def _chunk(self, c: int) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        entry = self._cache.get(c)
        if entry is not None:
            self._cache.move_to_end(c)
            return entry
        if self._stateful:
            # Chunk c needs the state at its start: build the chunks before it first.
            for m in range(len(self._checkpoints) - 1, c):
                self._build(m)
        return self._build(c)

    def _rows(self, start: int, stop: int, which: int) -> np.ndarray:
        """Rows start..stop-1 of the values (which=0) or inputs (which=1), copied."""
        c0, m0 = divmod(start, CHUNK)
        c1, m1 = divmod(stop - 1, CHUNK)
        if c0 == c1:
            return self._chunk(c0)[which][m0:m1 + 1].copy()
        parts = [self._chunk(c0)[which][m0:]]
        parts += [self._chunk(c)[which] for c in range(c0 + 1, c1)]
        parts.append(self._chunk(c1)[which][:m1 + 1])
        return np.concatenate(parts)

    @staticmethod
    def _index(k: Any, name: str) -> int:
        if type(k) is int and k >= 0:       # the common case, without the ABC check
            return k
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0:
            raise ValueError('Reference: {} = {!r} must be an integer >= 0'.format(name, k))
        return int(k)

    # -- public ------------------------------------------------------------------------------
    def value(self, k: int) -> np.ndarray:
        """
        Return the reference at sample k (t = k T).

        :param k: sample index, >= 0.
        :returns: r[k], shape (3,).
        """
        k = self._index(k, 'k')
        c, m = divmod(k, CHUNK)
        return self._chunk(c)[0][m].copy()

    def preview(self, k: int, n: int) -> np.ndarray:
        """
        Return the next n reference samples after k.

        :param k: current sample index, >= 0.
        :param n: horizon length, >= 0.
        :returns: r[k+1 .. k+n], shape (n, 3) (equal to value(k+1) .. value(k+n)).
        """
        k = self._index(k, 'k')
        n = self._index(n, 'n')
        if n == 0:
            return np.empty((0, 3))
        return self._rows(k + 1, k + n + 1, 0)

    def inputs(self, k: int) -> Optional[np.ndarray]:
        """
        Return the reference inputs u1r, u2r held over sample k (kind 'feasible').

        :param k: sample index, >= 0.
        :returns: shape (2,), or None for the other kinds.
        """
        k = self._index(k, 'k')
        if self.settings.kind != 'feasible':
            return None
        c, m = divmod(k, CHUNK)
        return self._chunk(c)[1][m].copy()

    def input_preview(self, k: int, n: int) -> Optional[np.ndarray]:
        """
        Return the reference inputs over the next n samples (kind 'feasible').

        :param k: current sample index, >= 0.
        :param n: horizon length, >= 0.
        :returns: u_r[k .. k+n-1], shape (n, 2), or None for the other kinds.
        """
        k = self._index(k, 'k')
        n = self._index(n, 'n')
        if self.settings.kind != 'feasible':
            return None
        if n == 0:
            return np.empty((0, 2))
        return self._rows(k, k + n, 1)


def make_reference(settings: Any, key: Optional[bytes] = None,
                   patrol_id: str = '') -> Reference:
    """
    Build a :class:`Reference`.

    :param settings: :class:`ReferenceSettings`, or a mapping of its fields (the
        ``reference:`` section of a scenario).
    :param key: optional secret key (bytes) for the keyed chaotic reference.
    :param patrol_id: patrol identifier combined with the key.
    :returns: the reference.
    """
    if isinstance(settings, Mapping):
        settings = from_mapping(ReferenceSettings, settings, 'reference')
    if not isinstance(settings, ReferenceSettings):
        raise TypeError('make_reference: expected ReferenceSettings or a mapping, got {!r}'
                        .format(settings))
    return Reference(settings, key=key, patrol_id=patrol_id)
