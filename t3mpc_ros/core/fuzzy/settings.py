"""The settings of a fuzzy system (:class:`FuzzySettings`): kind, inputs, rule base, scales."""

from dataclasses import dataclass
import math

from t3mpc_ros.core.settings import bounded, fail, require_choice, require_finite, require_ranges

KINDS = ('t3', 'it2', 't1')


INPUT_NAMES = ('x1', 'x2', 'x3', 'u1', 'u2', 'u3')


def require_scale_tuple(obj, field: str, value, length: int) -> None:
    """Fail unless value is () or a tuple of ``length`` finite numbers > 0."""
    if not isinstance(value, tuple):
        fail(obj, field, value, 'a tuple (empty for all 1.0)')
    if value == ():
        return
    if len(value) != length:
        fail(obj, field, value, 'empty or of length {}'.format(length))
    for v in value:
        if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                or v <= 0.0):
            fail(obj, field, value, 'a tuple of finite numbers > 0')


@dataclass(frozen=True)
class FuzzySettings:
    """
    Structure of the fuzzy system (defaults: Table 2 of the paper).

    :param n_inputs: number of inputs n (rules: ``len(centers)**n_inputs``), in [1, 8].
    :param kind: 't3' (type-3, eqs. 3-16), 'it2' (interval type-2) or 't1' (type-1).
    :param centers: membership centres, strictly increasing, in scaled input units
        (Table 2: -1 and +1, i.e. two memberships per input).
    :param spread_left: left spread s of every membership (Table 2: 2), in [1e-3, 1e3].
    :param spread_right: right spread s-bar of every membership (Table 2: 2), in [1e-3, 1e3].
        Consecutive supports must overlap: ``c[j+1] - c[j] < spread_left + spread_right``.
    :param alpha_lower: lower alpha level (Table 2: 0.5), in [0.01, 100] and <= alpha_upper.
    :param alpha_upper: upper alpha level (Table 2: 2), in [0.01, 100].
    :param input_scale: per-input divisor applied before the memberships (physical units
        per scaled unit); () means all 1.0; otherwise n_inputs numbers > 0.
    :param clip_margin: scaled inputs are clipped to
        ``[min(c) - spread_left + m, max(c) + spread_right - m]`` so that at least one
        membership is > 0; in [1e-6, 10] and < min(spread_left, spread_right).
    """

    # Ranges: 8 inputs are already 2**8 = 256 rules (1024 t3 consequents) with two centres;
    # spreads and alphas span decades either side of Table 2's values.
    n_inputs: int = bounded(3, 1, 8)
    kind: str = 't3'
    centers: tuple = (-1.0, 1.0)
    spread_left: float = bounded(2.0, 1.0e-3, 1.0e3)
    spread_right: float = bounded(2.0, 1.0e-3, 1.0e3)
    alpha_lower: float = bounded(0.5, 1.0e-2, 1.0e2)
    alpha_upper: float = bounded(2.0, 1.0e-2, 1.0e2)
    input_scale: tuple = ()
    clip_margin: float = bounded(0.05, 1.0e-6, 10.0)

    def __post_init__(self):
        """Validate every field once."""
        require_ranges(self)
        require_choice(self, 'kind', self.kind, KINDS)
        if not isinstance(self.centers, tuple) or len(self.centers) < 1:
            fail(self, 'centers', self.centers, 'a non-empty tuple of numbers')
        for c in self.centers:
            require_finite(self, 'centers', c)
        for a, b in zip(self.centers[:-1], self.centers[1:]):
            if not b > a:
                fail(self, 'centers', self.centers, 'strictly increasing')
            if b - a >= self.spread_left + self.spread_right:
                fail(self, 'centers', self.centers,
                     'spaced by less than spread_left + spread_right = {} (overlapping '
                     'supports, so that some membership is > 0 everywhere)'.format(
                         self.spread_left + self.spread_right))
        if self.alpha_lower > self.alpha_upper:
            fail(self, 'alpha_lower', self.alpha_lower,
                 '<= alpha_upper = {}'.format(self.alpha_upper))
        require_scale_tuple(self, 'input_scale', self.input_scale, self.n_inputs)
        if not self.clip_margin < min(self.spread_left, self.spread_right):
            fail(self, 'clip_margin', self.clip_margin, '< min(spread_left, spread_right) = '
                 '{}'.format(min(self.spread_left, self.spread_right)))
