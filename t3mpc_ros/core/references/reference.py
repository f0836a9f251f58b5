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
import math
import numbers
from typing import Any, Mapping, Optional, Tuple

import numpy as np

from t3mpc_ros.core.references.chaotic import (ATTRACTOR_CENTRE, form_coefficient,
                                               MAX_CHAOTIC_STEP, rk4, WARMUP_STEP)
from t3mpc_ros.core.references.keyed import (KEY_PACE, keyed_initial_condition, KICK_ATTEMPTS,
                                             KICK_GROWTH, MAX_KICK, segment_kick)
from t3mpc_ros.core.references.settings import ReferenceSettings
from t3mpc_ros.core.settings import from_mapping

#: Samples per generated chunk.
CHUNK = 1000
#: Chunks kept in the cache.
CACHED_CHUNKS = 8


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


def _pace(route: np.ndarray) -> np.ndarray:
    """Return the largest |r[k+1] - r[k]| and |r[k+1] - 2 r[k] + r[k-1]| of route (n, 3)."""
    return np.array([np.max(np.linalg.norm(np.diff(route, order, axis=0), axis=1))
                     for order in (1, 2)])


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
            self._c25 = form_coefficient(settings.form)
            x0 = keyed_initial_condition(key, patrol_id) if self.keyed else settings.x0
            h = settings.time_scale * settings.T
            self._nsub = max(1, int(math.ceil(h / MAX_CHAOTIC_STEP - 1e-9)))
            self._hsub = h / self._nsub
            n_warm = int(math.ceil(settings.warmup / WARMUP_STEP - 1e-9))
            s = tuple(float(v) for v in x0)
            if n_warm > 0:
                s = rk4(s, settings.warmup / n_warm, n_warm, self._c25)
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
                s = rk4(s, self._hsub, self._nsub, self._c25)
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
            s = rk4(s, self._hsub, self._nsub, self._c25)
        return self._gain * out[:, self._channels]

    def _reseed(self, segment: int, s: Tuple[float, ...]) -> Tuple[float, ...]:
        """
        Return the re-seeded state of ``segment`` from the state s at its start.

        The first keyed candidate that moves the route by key_spread within the blend and
        keeps its largest rate and acceleration within :data:`KEY_PACE` times those of the
        route without the re-seed over the segment; else, of those that move it by
        key_spread, the one that exceeds them least; else the farthest.
        """
        st = self.settings
        n_blend, n_seg = self.blend_samples, self.segment_samples
        old = self._orbit(s, n_seg + 1)
        pace = KEY_PACE * _pace(old)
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
            fast = _pace(route)
            seen = moved >= st.key_spread
            if seen and np.all(fast <= pace):
                return start
            found.append((seen, -float(np.max(fast / pace)) if seen else moved, attempt,
                          start))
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
                s_old = rk4(s_old, self._hsub, self._nsub, self._c25)
                self._check_finite(s_old, k + 1)
            s = rk4(s, self._hsub, self._nsub, self._c25)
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
