"""
The plants' unknown part: the nonlinearity F(z) and the perturbation d(t).

F is a sum of simple terms (:class:`UnknownDynamics`) whose coefficients may drift in time
(a sinusoid per term, held over each sample), d a constant, sinusoids and sample-held white
noise (:class:`Disturbance`).
"""

from dataclasses import dataclass
import math
import numbers
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from t3mpc_ros.core.settings import (bounded, fail, from_mapping, require_choice,
                                     require_magnitude, require_ranges, SettingsError)

TERM_KINDS = ('const', 'linear', 'sin', 'cos', 'square', 'prod')


MAX_COEF = 1.0e3


MAX_D_AMPLITUDE = 100.0


MAX_D_FREQUENCY = 1.0e3


#: Largest relative amplitude of a coefficient's drift (10: the coefficient moves within
#: -9 c .. 11 c, far beyond any level the comparison uses).
MAX_DRIFT = 10.0


# Samples of white noise drawn at once per (seed, block) stream; one Generator per block.
_NOISE_BLOCK = 1024


def _require_index(obj: Any, name: str, value: Any) -> None:
    """Fail unless value is an integer state index 1, 2 or 3."""
    if (isinstance(value, bool) or not isinstance(value, numbers.Integral)
            or not 1 <= value <= 3):
        fail(obj, name, value, 'an integer state index 1, 2 or 3')


@dataclass(frozen=True)
class Term:
    """
    One term of the unknown nonlinearity F(x) (x = the chained state, 1-based indices).

    Values: ``const`` c; ``linear`` c x_i; ``sin`` c sin(x_i); ``cos`` c cos(x_i);
    ``square`` c x_i^2; ``prod`` c x_i x_j.

    :param kind: one of 'const', 'linear', 'sin', 'cos', 'square', 'prod'.
    :param coef: coefficient c, |c| <= 1000.
    :param i: state index 1..3 (ignored by 'const').
    :param j: second state index 1..3 for 'prod' (ignored otherwise).
    """

    kind: str
    coef: float
    i: int = 1
    j: int = 1

    def __post_init__(self) -> None:
        require_choice(self, 'kind', self.kind, TERM_KINDS)
        require_magnitude(self, 'coef', self.coef, MAX_COEF)
        _require_index(self, 'i', self.i)
        _require_index(self, 'j', self.j)
        object.__setattr__(self, 'coef', float(self.coef))
        object.__setattr__(self, 'i', int(self.i))
        object.__setattr__(self, 'j', int(self.j))


@dataclass(frozen=True)
class UnknownDynamicsSettings:
    """
    Settings of the unknown nonlinearity F(x) = sum of terms.

    :param terms: tuple of :class:`Term`, or of mappings ``{kind, coef, i, j}`` (from YAML),
        converted on construction.  Empty means F = 0.
    :param drift: empty (the coefficients are constant), or one (relative amplitude a,
        frequency_hz f, phase_rad p) triple per term: term j's coefficient over the sample
        that starts at t is c_j (1 + a_j sin(2 pi f_j t + p_j)), |a| <= 10,
        0 <= f <= 1000.  Offline studies only (the nodes' ``F.terms`` carries no drift).
    """

    terms: tuple = ()
    drift: tuple = ()

    def __post_init__(self) -> None:
        if isinstance(self.terms, (str, bytes, Mapping)) or not isinstance(
                self.terms, (Sequence, np.ndarray)):
            fail(self, 'terms', self.terms, 'a sequence of Term or of {kind, coef, i, j} mappings')
        converted = []
        for n, term in enumerate(self.terms):
            where = 'terms[{}]'.format(n)
            if isinstance(term, Term):
                converted.append(term)
            elif isinstance(term, Mapping):
                if 'kind' not in term or 'coef' not in term:
                    fail(self, where, dict(term), 'a mapping with keys kind and coef '
                         '(and optional i, j)')
                try:
                    converted.append(from_mapping(Term, term))
                except SettingsError as err:
                    raise SettingsError('{}.{}: {}'.format(type(self).__name__, where, err)) \
                        from err
            else:
                fail(self, where, term, 'a Term or a mapping {kind, coef, i, j}')
        object.__setattr__(self, 'terms', tuple(converted))
        if isinstance(self.drift, (str, bytes, Mapping)) or not isinstance(
                self.drift, (Sequence, np.ndarray)) or len(self.drift) not in (
                    0, len(converted)):
            fail(self, 'drift', self.drift, 'empty or one (relative_amplitude, frequency_hz, '
                 'phase_rad) triple per term ({} terms)'.format(len(converted)))
        triples = []
        for n, triple in enumerate(self.drift):
            amp, freq, phase = require_vector(self, 'drift[{}]'.format(n), triple, 3)
            if not (abs(amp) <= MAX_DRIFT and 0.0 <= freq <= MAX_D_FREQUENCY):
                fail(self, 'drift[{}]'.format(n), triple, 'a triple with |relative_amplitude| '
                     '<= {} and frequency_hz in [0, {}]'.format(MAX_DRIFT, MAX_D_FREQUENCY))
            triples.append((amp, freq, phase))
        object.__setattr__(self, 'drift', tuple(triples))


_KIND_CODE = {kind: n for n, kind in enumerate(TERM_KINDS)}


_TERM_CODE = {'const': '{c!r}', 'linear': '{c!r} * x{i}', 'sin': '{c!r} * sin(x{i})',
              'cos': '{c!r} * cos(x{i})', 'square': '{c!r} * x{i} * x{i}',
              'prod': '{c!r} * x{i} * x{j}'}


def _compile_sum(args: str, first: str, terms, names: Optional[Dict[str, Any]] = None) -> Any:
    """
    Return ``lambda args: (((first + t1) + t2) + ...)``, the terms as Python source.

    The integrators evaluate F and d 16 times per sample; a loop over the terms that
    dispatches on their kind costs several times the arithmetic.  The source is built only
    from validated settings (floats written with repr, which reads back exactly, and
    integer indices), so the compiled sum adds the same products in the same order as the
    loop it replaces: the same value to the last bit.  ``names``: further globals of the
    lambda (a drifting F's list of coefficients).
    """
    body = first
    for term in terms:
        body = '({} + {})'.format(body, term)
    return eval('lambda {}: {}'.format(args, body),
                dict(names or {}, sin=math.sin, cos=math.cos))


class UnknownDynamics:
    """
    The unknown nonlinearity F(x) of the chained form, a sum of :class:`Term`.

    Its coefficients are fixed; :class:`DriftingDynamics` is F with ``settings.drift``
    (:func:`make_dynamics` picks the one the settings need).

    :param settings: :class:`UnknownDynamicsSettings`.
    """

    #: True when the coefficients drift (the plants then call :meth:`set_time`).
    drifting = False

    def __init__(self, settings: UnknownDynamicsSettings = UnknownDynamicsSettings()) -> None:
        self.settings = settings
        # (code, coef, i0, j0) with 0-based indices, for a tight evaluation loop.
        self._terms = [(_KIND_CODE[t.kind], t.coef, t.i - 1, t.j - 1) for t in settings.terms]
        #: F(x1, x2, x3) on floats, compiled from the terms (:func:`_compile_sum`).
        self.fast3 = _compile_sum('x1, x2, x3', '0.0', [
            _TERM_CODE[t.kind].format(c=t.coef, i=t.i, j=t.j) for t in settings.terms])

    def coefficients(self) -> Tuple[float, ...]:
        """Return the coefficients in force, one per term."""
        return tuple(c for _, c, _, _ in self._terms)

    def set_time(self, t: float) -> None:
        """
        Put the coefficients of time t in force (fixed coefficients: nothing to do).

        :param t: time in seconds.
        """

    def value3(self, x1: float, x2: float, x3: float) -> float:
        """F at (x1, x2, x3) given as floats (the fast path used by the integrators)."""
        x = (x1, x2, x3)
        total = 0.0
        for code, c, i, j in self._terms:
            if code == 0:
                total += c
            elif code == 1:
                total += c * x[i]
            elif code == 2:
                total += c * math.sin(x[i])
            elif code == 3:
                total += c * math.cos(x[i])
            elif code == 4:
                total += c * x[i] * x[i]
            else:
                total += c * x[i] * x[j]
        return total

    def __call__(self, x: np.ndarray) -> float:
        """
        Evaluate F.

        :param x: chained state, shape (3,).
        :returns: F(x), a float.
        """
        x1, x2, x3 = (float(v) for v in np.asarray(x, dtype=float).reshape(3))
        return self.value3(x1, x2, x3)

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """
        Analytic gradient dF/dx.

        :param x: chained state, shape (3,).
        :returns: array of shape (3,).
        """
        xv = np.asarray(x, dtype=float).reshape(3)
        g = np.zeros(3)
        for code, c, i, j in self._terms:
            if code == 1:
                g[i] += c
            elif code == 2:
                g[i] += c * math.cos(xv[i])
            elif code == 3:
                g[i] -= c * math.sin(xv[i])
            elif code == 4:
                g[i] += 2.0 * c * xv[i]
            elif code == 5:
                # d(c x_i x_j) = c x_j dx_i + c x_i dx_j (gives 2 c x_i when i == j).
                g[i] += c * xv[j]
                g[j] += c * xv[i]
        return g


class DriftingDynamics(UnknownDynamics):
    """
    F whose coefficients drift: term j's is c_j (1 + a_j sin(2 pi f_j t + p_j)).

    The coefficients are those of the last :meth:`set_time` (the plants call it at the
    start of every sample, so a coefficient is held over the sample, like the noise of d);
    before any call they are the values at t = 0.

    :param settings: :class:`UnknownDynamicsSettings` with a non-empty ``drift``.
    """

    drifting = True

    def __init__(self, settings: UnknownDynamicsSettings) -> None:
        super().__init__(settings)
        if not settings.drift:
            raise ValueError('DriftingDynamics: settings.drift is empty (use UnknownDynamics)')
        self._base = [t.coef for t in settings.terms]
        self._drift = [(a, 2.0 * math.pi * f, p) for a, f, p in settings.drift]
        # The coefficients live in one list that set_time rewrites in place, so the
        # compiled sum (and the plant's integrator, which binds it once) reads the current
        # ones.
        self._coef = list(self._base)
        self.fast3 = _compile_sum('x1, x2, x3, _c=_c', '0.0', [
            _TERM_CODE[t.kind].replace('{c!r}', '_c[{n}]').format(n=n, i=t.i, j=t.j)
            for n, t in enumerate(settings.terms)], {'_c': self._coef})
        self.set_time(0.0)

    def set_time(self, t: float) -> None:
        """
        Put the coefficients of time t in force.

        :param t: time in seconds.
        """
        for n, ((a, w, p), c) in enumerate(zip(self._drift, self._base)):
            self._coef[n] = c * (1.0 + a * math.sin(w * t + p))
        self._terms = [(code, self._coef[n], i, j)
                       for n, (code, _, i, j) in enumerate(self._terms)]


def make_dynamics(settings: UnknownDynamicsSettings) -> UnknownDynamics:
    """Return F for its settings: :class:`DriftingDynamics` with a drift, else fixed."""
    return DriftingDynamics(settings) if settings.drift else UnknownDynamics(settings)


@dataclass(frozen=True)
class DisturbanceSettings:
    """
    Settings of the perturbation d(t) = constant + sum of sinusoids + held white noise.

    :param constant: constant part, in [-100, 100].
    :param sinusoids: tuple of (amplitude, frequency_hz, phase_rad) triples; each adds
        ``amplitude * sin(2 pi frequency_hz t + phase_rad)``; |amplitude| <= 100,
        0 <= frequency_hz <= 1000.
    :param noise_std: standard deviation of the white-noise part, drawn once per sample
        (held over the sample, zero-order hold); in [0, 100].
    :param seed: integer seed of the noise, in [0, 2**31 - 1]; sample k's draw depends on
        (seed, k) only.
    """

    # Closed ranges, declared with bounded() (the plant node's parameters use the same).
    constant: float = bounded(0.0, -100.0, 100.0)
    sinusoids: tuple = ()
    noise_std: float = bounded(0.0, 0.0, 100.0)
    seed: int = bounded(0, 0, 2 ** 31 - 1)

    def __post_init__(self) -> None:
        require_ranges(self)
        if isinstance(self.sinusoids, (str, bytes, Mapping)) or not isinstance(
                self.sinusoids, (Sequence, np.ndarray)):
            fail(self, 'sinusoids', self.sinusoids,
                 'a sequence of (amplitude, frequency_hz, phase_rad) triples')
        triples = []
        for n, triple in enumerate(self.sinusoids):
            where = 'sinusoids[{}]'.format(n)
            amp, freq, phase = require_vector(self, where, triple, 3)
            if not (abs(amp) <= MAX_D_AMPLITUDE and 0.0 <= freq <= MAX_D_FREQUENCY):
                fail(self, where, triple, 'a triple with |amplitude| <= {} and frequency_hz in '
                     '[0, {}]'.format(MAX_D_AMPLITUDE, MAX_D_FREQUENCY))
            triples.append((amp, freq, phase))
        object.__setattr__(self, 'sinusoids', tuple(triples))


class Disturbance:
    """
    The perturbation d(t), deterministic in t.

    The noise of sample ``k = floor(t / T + 1e-9)`` is ``noise_std * N(0, 1)`` taken from a
    PCG64 stream keyed by ``(seed, k // 1024)``, so the same t gives the same d whatever the
    order of calls (the last two blocks are cached; a block costs one Generator).

    :param settings: :class:`DisturbanceSettings`.
    :param T: sampling period in seconds (the hold interval of the noise).
    """

    def __init__(self, settings: DisturbanceSettings = DisturbanceSettings(),
                 T: float = 0.02) -> None:
        if isinstance(T, bool) or not isinstance(T, numbers.Real) or not T > 0.0 \
                or not math.isfinite(T):
            raise ValueError('Disturbance: T = {!r} must be a finite number > 0'.format(T))
        self.settings = settings
        self.T = float(T)
        self._constant = settings.constant
        self._sines = [(a, 2.0 * math.pi * f, p) for a, f, p in settings.sinusoids]
        self._std = settings.noise_std
        self._blocks: Dict[int, np.ndarray] = {}
        #: smooth(t), compiled from the constant and the sinusoids (plants._compile_sum).
        self.fast_smooth = _compile_sum('t', repr(float(self._constant)), [
            '{!r} * sin({!r} * t + {!r})'.format(a, w, p) for a, w, p in self._sines])

    def smooth(self, t: float) -> float:
        """Deterministic part (constant + sinusoids) at time t (s)."""
        total = self._constant
        for amp, omega, phase in self._sines:
            total += amp * math.sin(omega * t + phase)
        return total

    def index(self, t: float) -> int:
        """Sample index floor(t / T + 1e-9) whose noise is held at time t."""
        return int(math.floor(t / self.T + 1e-9))

    def noise(self, k: int) -> float:
        """
        Noise part held over sample k (k >= 0).

        :raises ValueError: if k < 0.
        """
        if self._std == 0.0:
            return 0.0
        if k < 0:
            raise ValueError('Disturbance.noise: sample index k = {} must be >= 0 (t >= 0)'
                             .format(k))
        block, offset = divmod(k, _NOISE_BLOCK)
        draws = self._blocks.get(block)
        if draws is None:
            seq = np.random.SeedSequence(self.settings.seed, spawn_key=(block,))
            draws = np.random.Generator(np.random.PCG64(seq)).standard_normal(_NOISE_BLOCK)
            if len(self._blocks) >= 2:
                self._blocks.pop(next(iter(self._blocks)))
            self._blocks[block] = draws
        return self._std * float(draws[offset])

    def __call__(self, t: float) -> float:
        """
        Evaluate d(t).

        :param t: time in seconds, >= 0 when noise is enabled.
        :returns: d(t), a float.
        """
        return self.smooth(t) + self.noise(self.index(t))


def require_vector(obj: Any, name: str, value: Any, n: int) -> Tuple[float, ...]:
    """Fail unless value is a sequence of n finite numbers; return it as a tuple of floats."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)) \
            or len(value) != n:
        fail(obj, name, value, 'a sequence of {} finite numbers'.format(n))
    for v in value:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            fail(obj, name, value, 'a sequence of {} finite numbers'.format(n))
    return tuple(float(v) for v in value)
