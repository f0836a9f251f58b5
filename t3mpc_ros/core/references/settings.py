"""The settings of a reference signal (:class:`ReferenceSettings`), validated once."""

from dataclasses import dataclass
import math
import numbers
from typing import Any, Mapping, Sequence, Tuple

import numpy as np

from t3mpc_ros.core.references.chaotic import CHAOTIC_FORMS
from t3mpc_ros.core.references.keyed import MAX_KICK
from t3mpc_ros.core.settings import (bounded, fail, require_choice, require_magnitude,
                                     require_ranges)

REFERENCE_KINDS = ('chaotic', 'pulse', 'sine', 'feasible', 'constant')


#: Caps on magnitudes (docs/errors.md): |levels, amplitudes, offsets, values| [m, or
#: tan(theta)]; sine frequencies [Hz]; |chaotic x0|: from every corner of [-20, 20]^4 both
#: forms stay finite without warm-up at the largest integration step (measured; from corners
#: of [-40, 40]^4, 72 of 162 runs overflowed, and x0 = 1e10 gives NaN at once).
MAX_VALUE = 1.0e3


MAX_FREQUENCY = 100.0


MAX_CHAOTIC_X0 = 20.0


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
        and keeps the route's largest rate and acceleration within those it would have
        without it (the later ones larger, key_kick x 1.25 each up to 40; else the one that
        moves it farthest), so that no re-seed is too small to notice.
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
