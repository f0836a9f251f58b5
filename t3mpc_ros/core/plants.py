"""
Simulated plants: the chained-form robot (1)/(21), the paper's three-input model and a unicycle.

The chained form of the paper, eqs. (1) and (21), is::

    z1' = u1,   z2' = u2,   z3' = F(z) + z2 u1 + d(t)

with an unknown nonlinearity ``F`` (:class:`UnknownDynamics`, a sum of simple terms) and a
perturbation ``d`` (:class:`Disturbance`: constant + sinusoids + sample-held white noise).

Three plants share that unknown part (ERRATA sections 2 and 3):

* :class:`ChainedPlant` -- the two-input plant (1)/(21) exactly as printed.
* :class:`PaperPlant` -- the three-input model the paper's linear design (24)-(27) implies,
  ``z3' = F(z) + d(t) + u3`` with ``u3`` an independent input (the "u3" of its figures).
* :class:`UnicyclePlant` -- a differential-drive pose ``(x, y, theta)`` driven by ``(v, omega)``
  whose chained coordinates ``z = (x, tan theta, y)`` obey the same equations as
  :class:`ChainedPlant` with ``u1 = v cos theta`` and ``u2 = omega / cos^2 theta``; valid only for
  ``|theta| < 90 deg``, so the plant flags ``theta_limit`` beyond a configured bound.

Each plant advances one sample ``T`` per :meth:`Plant.step` with the input held (zero-order
hold), integrated by classic RK4 with ``substeps`` sub-steps.  The smooth part of ``d`` is
evaluated at the RK4 stage times; its noise part is held over the sample.  The integration
runs on Python floats (no per-stage numpy allocation) because a 3-state RK4 is dominated by
call overhead, and ``step`` runs at 50 Hz or more in every simulation.
"""

from dataclasses import dataclass, field
import math
import numbers
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from t3mpc_ros.core.delay import InputDelay, MAX_DELAY
from t3mpc_ros.core.settings import (bounded, fail, from_mapping, require_choice,
                                     require_magnitude, require_ranges, SettingsError)

TERM_KINDS = ('const', 'linear', 'sin', 'cos', 'square', 'prod')
#: Caps on magnitudes (docs/errors.md): beyond them a run only overflows.  |x0| [m, or
#: tan(theta)], |coef| of an F term, |amplitude| of a d sinusoid (as d.constant) and its
#: frequency [Hz].
MAX_X0 = 1.0e3
MAX_COEF = 1.0e3
MAX_D_AMPLITUDE = 100.0
MAX_D_FREQUENCY = 1.0e3
PLANT_MODELS = ('chained', 'paper', 'unicycle')

# Samples of white noise drawn at once per (seed, block) stream; one Generator per block.
_NOISE_BLOCK = 1024


def _require_index(obj: Any, name: str, value: Any) -> None:
    """Fail unless value is an integer state index 1, 2 or 3."""
    if (isinstance(value, bool) or not isinstance(value, numbers.Integral)
            or not 1 <= value <= 3):
        fail(obj, name, value, 'an integer state index 1, 2 or 3')


def _require_vector(obj: Any, name: str, value: Any, n: int) -> Tuple[float, ...]:
    """Fail unless value is a sequence of n finite numbers; return it as a tuple of floats."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)) \
            or len(value) != n:
        fail(obj, name, value, 'a sequence of {} finite numbers'.format(n))
    for v in value:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            fail(obj, name, value, 'a sequence of {} finite numbers'.format(n))
    return tuple(float(v) for v in value)


def _sub_settings(obj: Any, name: str, value: Any, cls: type) -> Any:
    """Accept an instance of cls, a mapping (converted with from_mapping) or None (defaults)."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        try:
            return from_mapping(cls, value)
        except SettingsError as err:
            raise SettingsError('{}.{}: {}'.format(type(obj).__name__, name, err)) from err
    fail(obj, name, value, 'a {} or a mapping of its fields'.format(cls.__name__))
    return None  # not reached: fail() raises


# --------------------------------------------------------------------------------------------
# Unknown dynamics F(z)
# --------------------------------------------------------------------------------------------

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
    """

    terms: tuple = ()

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


_KIND_CODE = {kind: n for n, kind in enumerate(TERM_KINDS)}
_TERM_CODE = {'const': '{c!r}', 'linear': '{c!r} * x{i}', 'sin': '{c!r} * sin(x{i})',
              'cos': '{c!r} * cos(x{i})', 'square': '{c!r} * x{i} * x{i}',
              'prod': '{c!r} * x{i} * x{j}'}


def _compile_sum(args: str, first: str, terms) -> Any:
    """
    Return ``lambda args: (((first + t1) + t2) + ...)``, the terms as Python source.

    The integrators evaluate F and d 16 times per sample; a loop over the terms that
    dispatches on their kind costs several times the arithmetic.  The source is built only
    from validated settings (floats written with repr, which reads back exactly, and
    integer indices), so the compiled sum adds the same products in the same order as the
    loop it replaces: the same value to the last bit.
    """
    body = first
    for term in terms:
        body = '({} + {})'.format(body, term)
    return eval('lambda {}: {}'.format(args, body), {'sin': math.sin, 'cos': math.cos})


class UnknownDynamics:
    """
    The unknown nonlinearity F(x) of the chained form, a sum of :class:`Term`.

    :param settings: :class:`UnknownDynamicsSettings`.
    """

    def __init__(self, settings: UnknownDynamicsSettings = UnknownDynamicsSettings()) -> None:
        self.settings = settings
        # (code, coef, i0, j0) with 0-based indices, for a tight evaluation loop.
        self._terms = [(_KIND_CODE[t.kind], t.coef, t.i - 1, t.j - 1) for t in settings.terms]
        #: F(x1, x2, x3) on floats, compiled from the terms (:func:`_compile_sum`).
        self.fast3 = _compile_sum('x1, x2, x3', '0.0', [
            _TERM_CODE[t.kind].format(c=t.coef, i=t.i, j=t.j) for t in settings.terms])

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


# --------------------------------------------------------------------------------------------
# Perturbation d(t)
# --------------------------------------------------------------------------------------------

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
            amp, freq, phase = _require_vector(self, where, triple, 3)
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


# --------------------------------------------------------------------------------------------
# Plant settings and result
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlantSettings:
    """
    Settings of a simulated plant (filled from the ``plant:`` section of a scenario).

    :param model: 'chained' (two inputs, eq. (1)/(21)), 'paper' (three inputs, ERRATA
        section 2) or 'unicycle' (pose (x, y, theta), inputs (v, omega)).
    :param T: sampling period in seconds, in [1e-4, 1].
    :param substeps: RK4 sub-steps per sample (inputs held), in [1, 1000].
    :param x0: initial chained state z0, or the initial pose (x m, y m, theta rad) for
        'unicycle' (|theta| must be within theta_limit_deg); each |x0_i| <= 1000.
    :param F: :class:`UnknownDynamicsSettings` (or a mapping of its fields).
    :param d: :class:`DisturbanceSettings` (or a mapping of its fields).
    :param theta_limit_deg: unicycle only: |theta| beyond this bound (degrees, in [1, 89])
        flags the step with status 'theta_limit', since the chained map z2 = tan(theta)
        degenerates at 90 degrees (its conversions' default limit is 89).
    :param input_delay: samples from a command to the sample it first acts over, in [0, 50]
        (core.delay.InputDelay: the radio path's delay, reproduced deterministically); 0 =
        the command of sample k acts over sample k.
    :param input_delay_jitter: extra delay per command, drawn uniformly from
        0..input_delay_jitter samples, in [0, 50] (commands stay in order: a late one holds
        back the next, and one overtaken in its sample never acts, as over the radio).
    :param input_delay_seed: seed of the jitter draws, in [0, 2**31 - 1].
    """

    # Closed ranges, declared with bounded() (the plant node's parameters use the same).
    model: str = 'chained'
    T: float = bounded(0.02, 1.0e-4, 1.0)
    substeps: int = bounded(4, 1, 1000)
    x0: tuple = (0.0, 0.0, 0.0)
    F: UnknownDynamicsSettings = field(default_factory=UnknownDynamicsSettings)
    d: DisturbanceSettings = field(default_factory=DisturbanceSettings)
    theta_limit_deg: float = bounded(80.0, 1.0, 89.0)
    input_delay: int = bounded(0, 0, MAX_DELAY)
    input_delay_jitter: int = bounded(0, 0, MAX_DELAY)
    input_delay_seed: int = bounded(0, 0, 2 ** 31 - 1)

    def __post_init__(self) -> None:
        require_ranges(self)
        require_choice(self, 'model', self.model, PLANT_MODELS)
        object.__setattr__(self, 'x0', _require_vector(self, 'x0', self.x0, 3))
        require_magnitude(self, 'x0', self.x0, MAX_X0)
        object.__setattr__(self, 'F', _sub_settings(self, 'F', self.F, UnknownDynamicsSettings))
        object.__setattr__(self, 'd', _sub_settings(self, 'd', self.d, DisturbanceSettings))
        if self.model == 'unicycle' and abs(math.degrees(self.x0[2])) > self.theta_limit_deg:
            fail(self, 'x0', self.x0, 'a pose with |theta| <= theta_limit_deg = {} deg'.format(
                self.theta_limit_deg))


@dataclass(frozen=True, eq=False)
class PlantStep:
    """
    Result of one :meth:`Plant.step`.

    :param k: sample index of the new state (after the step).
    :param t: time of the new state, k T, in seconds.
    :param state: new plant state, shape (3,) (the chained z, or the pose (x, y, theta)).
    :param chained: new chained state z, shape (3,).
    :param truth: F(z) + d(t) at the start of the step (the unknown term that acted on the
        sample just integrated, for scoring an estimator).
    :param ok: True when the new state is valid.
    :param status: 'ok', 'theta_limit' (unicycle |theta| beyond its bound) or 'non_finite'.
    :param applied: the input integrated over the sample (the command given to step, or,
        with an input delay, the one of an earlier sample that acted).
    """

    k: int
    t: float
    state: np.ndarray
    chained: np.ndarray
    truth: float
    ok: bool
    status: str
    applied: Optional[np.ndarray] = None


# --------------------------------------------------------------------------------------------
# Plants
# --------------------------------------------------------------------------------------------

class Plant:
    """
    Base class: sampled plant with held inputs, integrated by RK4.

    Subclasses set :attr:`n_inputs` and implement :meth:`_deriv` (and the chained map).

    :param settings: :class:`PlantSettings`.
    """

    n_inputs: int = 0

    def __init__(self, settings: PlantSettings) -> None:
        self.settings = settings
        self.T = settings.T
        self._substeps = settings.substeps
        self._h = settings.T / settings.substeps
        self.F = UnknownDynamics(settings.F)
        self.d = Disturbance(settings.d, settings.T)
        self._x: Tuple[float, float, float] = settings.x0
        self._k = 0
        # The RK4 sample written out for this plant class (:meth:`_compile_integrator`),
        # where the class states its right-hand side as source (``_rhs_source``).
        self._compiled = (self._compile_integrator()
                          if type(self).__dict__.get('_rhs_source') else None)
        #: The input's delay line (:class:`~t3mpc_ros.core.delay.InputDelay`); inactive, a
        #: pass-through, without ``input_delay`` and ``input_delay_jitter``.
        self.delay = InputDelay(settings.input_delay, settings.input_delay_jitter,
                                settings.input_delay_seed, self.n_inputs)
        self.reset()

    # -- state -------------------------------------------------------------------------------
    @property
    def k(self) -> int:
        """Return the current sample index."""
        return self._k

    @property
    def t(self) -> float:
        """Return the current time k T in seconds."""
        return self._k * self.T

    @property
    def state(self) -> np.ndarray:
        """Copy of the plant state, shape (3,)."""
        return np.array(self._x)

    @property
    def chained_state(self) -> np.ndarray:
        """Copy of the chained state z, shape (3,)."""
        return np.array(self._chained(self._x))

    def _chained(self, x: Tuple[float, float, float]) -> Tuple[float, float, float]:
        """Chained coordinates of a state (identity for chained-form plants)."""
        return x

    def _check_x0(self, x0: Tuple[float, float, float]) -> None:
        """Reject an invalid initial state (subclasses add constraints)."""

    def reset(self, x0: Optional[Sequence[float]] = None) -> None:
        """
        Return to k = 0 with state x0 (default: settings.x0).

        :param x0: initial state, shape (3,), or None.
        :raises ValueError: on a malformed or invalid x0.
        """
        if x0 is None:
            x = self.settings.x0
        else:
            arr = np.asarray(x0, dtype=float)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError('{}.reset: x0 = {!r} must be 3 finite numbers'.format(
                    type(self).__name__, x0))
            x = (float(arr[0]), float(arr[1]), float(arr[2]))
        self._check_x0(x)
        self._x = x
        self._k = 0
        self.delay.reset()

    def truth(self) -> float:
        """F(z) + d(t) at the current state and time."""
        z = self._chained(self._x)
        t = self.t
        return self.F.fast3(*z) + self.d.fast_smooth(t) + self.d.noise(self._k)

    # -- integration -------------------------------------------------------------------------
    def _deriv(self, x: Tuple[float, float, float], u: Tuple[float, ...], smooth: float,
               noise: float) -> Tuple[float, float, float]:
        """Right-hand side at state x with d = smooth + noise (smooth part at the stage)."""
        raise NotImplementedError

    def _status(self, x: Tuple[float, float, float]) -> str:
        if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
            return 'non_finite'
        return 'ok'

    def _inputs(self, u: Any) -> Tuple[float, ...]:
        """Validate u: shape (n_inputs,), all finite; return a tuple of floats."""
        arr = np.asarray(u, dtype=float)
        if arr.shape != (self.n_inputs,):
            raise ValueError('{}.step: u = {!r} must have shape ({},), got {}'.format(
                type(self).__name__, u, self.n_inputs, arr.shape))
        vals = tuple(arr.tolist())               # the float() of each entry
        for n, v in enumerate(vals):
            if not math.isfinite(v):
                raise ValueError('{}.step: u[{}] = {!r} is not finite (u = {!r})'.format(
                    type(self).__name__, n, v, u))
        return vals

    def step(self, u: Sequence[float], delayed: bool = False) -> PlantStep:
        """
        Advance one sample T with u held (zero-order hold), through the input delay.

        :param u: the command of this sample, shape (n_inputs,), finite.
        :param delayed: u has been through :attr:`delay` already (the plant node puts its
            drive limiter between the two, as the radio comes before the robot's drive).
        :returns: :class:`PlantStep` for the new state.
        :raises ValueError: if u has the wrong shape or a non-finite entry.
        """
        uu = self._inputs(u)
        if not delayed and self.delay.active:
            uu = tuple(self.delay(uu).tolist())
        k = self._k
        t0 = k * self.T
        noise = self.d.noise(k)
        x = self._x
        truth = self.F.fast3(*self._chained(x)) + self.d.fast_smooth(t0) + noise
        try:
            x = self._integrate(t0, x, uu, noise)
        except (ValueError, OverflowError):
            # math.sin/cos of an infinite state, or a float overflow: the state has left the
            # finite numbers inside this sample.
            x = (math.nan, math.nan, math.nan)
        self._x = x
        self._k = k + 1
        status = self._status(x)
        return PlantStep(k=self._k, t=self._k * self.T, state=np.array(x),
                         chained=np.array(self._chained(x)), truth=truth,
                         ok=status == 'ok', status=status, applied=np.array(uu))

    #: The right-hand side as source, for :meth:`_compile_integrator`: (lines before,
    #: (x1', x2', x3')) in the stage state y0, y1, y2, the inputs u0, u1 (, u2), the smooth
    #: part sm and the noise nz of d, F as _F; exactly :meth:`_deriv`'s operations.  None:
    #: :meth:`_integrate` calls :meth:`_deriv`.
    _rhs_source: Optional[Tuple[Tuple[str, ...], Tuple[str, str, str]]] = None

    def _compile_integrator(self):
        """
        Return :meth:`_integrate`'s RK4 sample as one generated function (same values).

        The same operations in the same order on the same floats as the loop below with
        :meth:`_deriv` (the stages' states, the shared middle d, the weighted sum), without
        the 16 method calls and tuples per sample; F and d stay the compiled sums.
        """
        prelude, rhs = self._rhs_source
        inputs = ', '.join('u{}'.format(i) for i in range(self.n_inputs))
        lines = ['def integrate(t0, x, uu, nz, _F=_F, _sm=_sm, _h=_h):',
                 '    {}, = uu'.format(inputs),
                 '    x0, x1, x2 = x',
                 '    half = 0.5 * _h',
                 '    for m in range({}):'.format(self._substeps),
                 '        ts = t0 + m * _h',
                 '        s1, s2, s4 = _sm(ts), _sm(ts + half), _sm(ts + _h)']
        stages = (('x0', 'x1', 'x2', 's1'),
                  ('x0 + half * a1', 'x1 + half * b1', 'x2 + half * c1', 's2'),
                  ('x0 + half * a2', 'x1 + half * b2', 'x2 + half * c2', 's2'),
                  ('x0 + _h * a3', 'x1 + _h * b3', 'x2 + _h * c3', 's4'))
        for n, stage in enumerate(stages, 1):
            lines.append('        y0, y1, y2, sm = {}, {}, {}, {}'.format(*stage))
            lines += ['        ' + line for line in prelude]
            lines.append('        a{0}, b{0}, c{0} = {1}, {2}, {3}'.format(n, *rhs))
        lines += ['        s6 = _h / 6.0',
                  '        x0, x1, x2 = (x0 + s6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),',
                  '                      x1 + s6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),',
                  '                      x2 + s6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4))',
                  '    return (x0, x1, x2)']
        namespace = {'_F': self.F.fast3, '_sm': self.d.fast_smooth, '_h': self._h,
                     '_sin': math.sin, '_cos': math.cos, '_tan': math.tan}
        exec(compile('\n'.join(lines), '<{} RK4>'.format(type(self).__name__), 'exec'),
             namespace)
        return namespace['integrate']

    def _integrate(self, t0: float, x: Tuple[float, float, float], uu: Tuple[float, ...],
                   noise: float) -> Tuple[float, float, float]:
        """Return the state after one sample from x at t0 (RK4, ``substeps`` sub-steps)."""
        if self._compiled is not None:
            return self._compiled(t0, x, uu, noise)
        return self._integrate_stages(t0, x, uu, noise)

    def _integrate_stages(self, t0: float, x: Tuple[float, float, float],
                          uu: Tuple[float, ...], noise: float) -> Tuple[float, float, float]:
        """:meth:`_integrate` by calls of :meth:`_deriv` (the plain form)."""
        smooth = self.d.fast_smooth
        h = self._h
        half = 0.5 * h
        deriv = self._deriv
        for m in range(self._substeps):
            ts = t0 + m * h
            # d at the stage times; the two middle stages share theirs.
            s1, s2, s4 = smooth(ts), smooth(ts + half), smooth(ts + h)
            a1, b1, c1 = deriv(x, uu, s1, noise)
            a2, b2, c2 = deriv((x[0] + half * a1, x[1] + half * b1, x[2] + half * c1), uu,
                               s2, noise)
            a3, b3, c3 = deriv((x[0] + half * a2, x[1] + half * b2, x[2] + half * c2), uu,
                               s2, noise)
            a4, b4, c4 = deriv((x[0] + h * a3, x[1] + h * b3, x[2] + h * c3), uu, s4, noise)
            s6 = h / 6.0
            x = (x[0] + s6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
                 x[1] + s6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
                 x[2] + s6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4))
        return x


class ChainedPlant(Plant):
    """
    The two-input chained form (1)/(21): z1' = u1, z2' = u2, z3' = F(z) + z2 u1 + d(t).

    State and chained state are z; ``u = (u1, u2)``.
    """

    n_inputs = 2
    _rhs_source = ((), ('u0', 'u1', '_F(y0, y1, y2) + y1 * u0 + sm + nz'))

    def _deriv(self, x, u, smooth, noise):
        u1, u2 = u
        return (u1, u2, self.F.fast3(x[0], x[1], x[2]) + x[1] * u1 + smooth + noise)


class PaperPlant(Plant):
    """
    The three-input model of the paper's linear design (ERRATA section 2).

    z1' = u1, z2' = u2, z3' = F(z) + d(t) + u3, with ``u = (u1, u2, u3)`` independent (u3 is
    the third input the paper's figures plot).  State and chained state are z.
    """

    n_inputs = 3
    _rhs_source = ((), ('u0', 'u1', '_F(y0, y1, y2) + sm + nz + u2'))

    def _deriv(self, x, u, smooth, noise):
        u1, u2, u3 = u
        return (u1, u2, self.F.fast3(x[0], x[1], x[2]) + smooth + noise + u3)


class UnicyclePlant(Plant):
    """
    Unicycle pose (x, y, theta) driven by u = (v, omega), with the chained unknown part.

    x' = v cos(theta), y' = v sin(theta) + F(z) + d(t), theta' = omega, where
    z = (x, tan(theta), y).  Then z3' = v sin(theta) + F + d = z2 u1 + F + d with
    u1 = v cos(theta) and z2' = omega / cos^2(theta) = u2: the same chained dynamics as
    :class:`ChainedPlant` (ERRATA section 3).  A step that ends with |theta| beyond
    ``theta_limit_deg`` reports status 'theta_limit' and ok False (the state is still
    advanced; theta is not wrapped).
    """

    n_inputs = 2

    def __init__(self, settings: PlantSettings) -> None:
        self._theta_limit = math.radians(settings.theta_limit_deg)
        super().__init__(settings)

    def _chained(self, x):
        return (x[0], math.tan(x[2]), x[1])

    def _check_x0(self, x0):
        if abs(x0[2]) > self._theta_limit:
            raise ValueError('UnicyclePlant: initial theta = {:.6g} deg is beyond '
                             'theta_limit_deg = {:.6g} deg'.format(
                                 math.degrees(x0[2]), self.settings.theta_limit_deg))

    _rhs_source = (('c = _cos(y2)', 's = _sin(y2)', 'f = _F(y0, _tan(y2), y1)'),
                   ('u0 * c', 'u0 * s + f + sm + nz', 'u1'))

    def _deriv(self, x, u, smooth, noise):
        v, omega = u
        th = x[2]
        c = math.cos(th)
        s = math.sin(th)
        f = self.F.fast3(x[0], math.tan(th), x[1])
        return (v * c, v * s + f + smooth + noise, omega)

    def _status(self, x):
        status = super()._status(x)
        if status == 'ok' and abs(x[2]) > self._theta_limit:
            return 'theta_limit'
        return status


# --------------------------------------------------------------------------------------------
# Unicycle <-> chained maps
# --------------------------------------------------------------------------------------------

def _theta_checked(theta: float, theta_limit_deg: float, where: str) -> float:
    """Wrap theta to [-pi, pi) and reject |theta| >= theta_limit_deg."""
    if not 0.0 < theta_limit_deg <= 90.0:
        raise ValueError('{}: theta_limit_deg = {!r} must be in (0, 90]'.format(
            where, theta_limit_deg))
    if not math.isfinite(theta):
        raise ValueError('{}: theta = {!r} is not finite'.format(where, theta))
    wrapped = (theta + math.pi) % (2.0 * math.pi) - math.pi
    if abs(math.degrees(wrapped)) >= theta_limit_deg:
        raise ValueError(
            '{}: |theta| = {:.6g} deg is at or beyond the limit {:.6g} deg; the chained form '
            'z2 = tan(theta) is only valid for |theta| < 90 deg (heading within 90 deg of +x)'
            .format(where, abs(math.degrees(wrapped)), theta_limit_deg))
    return wrapped


def _pose(pose: Any, where: str) -> Tuple[float, float, float]:
    arr = np.asarray(pose, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError('{}: pose = {!r} must be 3 finite numbers (x, y, theta)'.format(
            where, pose))
    return float(arr[0]), float(arr[1]), float(arr[2])


def unicycle_to_chained(pose: Sequence[float], theta_limit_deg: float = 89.0) -> np.ndarray:
    """
    Chained coordinates z = (x, tan(theta), y) of a unicycle pose.

    :param pose: (x m, y m, theta rad), shape (3,); theta is wrapped to [-pi, pi).
    :param theta_limit_deg: reject |theta| >= this bound (degrees, in (0, 90]).
    :returns: z, shape (3,).
    :raises ValueError: on a malformed pose or |theta| at or beyond the limit.
    """
    x, y, theta = _pose(pose, 'unicycle_to_chained')
    th = _theta_checked(theta, theta_limit_deg, 'unicycle_to_chained')
    return np.array([x, math.tan(th), y])


def chained_to_unicycle_inputs(z: Sequence[float], u: Sequence[float],
                               theta_limit_deg: float = 89.0) -> Tuple[float, float]:
    """
    Unicycle inputs (v, omega) realizing chained inputs u = (u1, u2) at chained state z.

    theta = atan(z2); v = u1 / cos(theta); omega = u2 cos^2(theta) (the inverse of
    u1 = v cos(theta), u2 = omega / cos^2(theta)).

    :param z: chained state, shape (3,).
    :param u: chained inputs (u1, u2).
    :param theta_limit_deg: reject |atan(z2)| >= this bound (degrees).
    :returns: (v m/s, omega rad/s).
    :raises ValueError: on malformed arguments or theta at or beyond the limit.
    """
    zz = np.asarray(z, dtype=float)
    uu = np.asarray(u, dtype=float)
    finite = np.all(np.isfinite(zz)) and np.all(np.isfinite(uu))
    if zz.shape != (3,) or uu.shape != (2,) or not finite:
        raise ValueError('chained_to_unicycle_inputs: z = {!r} must be 3 and u = {!r} 2 finite '
                         'numbers'.format(z, u))
    th = _theta_checked(math.atan(float(zz[1])), theta_limit_deg, 'chained_to_unicycle_inputs')
    c = math.cos(th)
    return float(uu[0]) / c, float(uu[1]) * c * c


def unicycle_to_chained_inputs(pose: Sequence[float], v: float, omega: float,
                               theta_limit_deg: float = 89.0) -> np.ndarray:
    """
    Chained inputs (u1, u2) = (v cos(theta), omega / cos^2(theta)) at a unicycle pose.

    :param pose: (x m, y m, theta rad), shape (3,).
    :param v: forward speed, m/s.
    :param omega: turn rate, rad/s.
    :param theta_limit_deg: reject |theta| >= this bound (degrees).
    :returns: (u1, u2), shape (2,).
    :raises ValueError: on malformed arguments or theta at or beyond the limit.
    """
    _, _, theta = _pose(pose, 'unicycle_to_chained_inputs')
    if not (math.isfinite(v) and math.isfinite(omega)):
        raise ValueError('unicycle_to_chained_inputs: v = {!r} and omega = {!r} must be '
                         'finite'.format(v, omega))
    th = _theta_checked(theta, theta_limit_deg, 'unicycle_to_chained_inputs')
    c = math.cos(th)
    return np.array([v * c, omega / (c * c)])


def make_plant(settings: Any) -> Plant:
    """
    Build the plant named by settings.model.

    :param settings: :class:`PlantSettings`, or a mapping of its fields (e.g. the ``plant:``
        section of a scenario).
    :returns: a :class:`ChainedPlant`, :class:`PaperPlant` or :class:`UnicyclePlant`.
    """
    if isinstance(settings, Mapping):
        settings = from_mapping(PlantSettings, settings, 'plant')
    if not isinstance(settings, PlantSettings):
        raise TypeError('make_plant: expected PlantSettings or a mapping, got {!r}'.format(
            settings))
    cls = {'chained': ChainedPlant, 'paper': PaperPlant, 'unicycle': UnicyclePlant}
    return cls[settings.model](settings)


# Drive limits
# --------------------------------------------------------------------------------------------

class DriveLimiter:
    """
    The robot drive's own limits on acceleration, as a drive applies them.

    Each input is moved at most a_max T (v) and alpha_max T (omega) from the one applied
    over the sample before.  A drive does this whatever it is sent (ros2_control's
    diff_drive_controller has the same speed limiter on cmd_vel), and it is the only place
    where the limits can hold in real time: the controller bounds each command's change
    from the command it sent before, but a command that came late leaves the one before it
    applied for one more sample, and the next one then jumps two steps from what the robot
    had (measured: rates of 2 a_max on a loaded machine).  With the limiter that jump is
    spread over two samples, and counted.

    Inputs are mapped to (v, omega) first: the unicycle's are those; the chained plant's
    (u1, u2) are v cos theta and omega / cos^2 theta at the sample's tan theta = z2 (the
    controller's map, core.mpc.robot.command_to_chained), and mapped back after.  A limit
    of 0 is none; with none the input passes unchanged, bit for bit.

    :param T: sample time [s].
    :param a_max: largest |dv/dt| [m/s^2], 0 for none.
    :param alpha_max: largest |domega/dt| [rad/s^2], 0 for none.
    :param chained: inputs are the chained (u1, u2), else the unicycle's (v, omega).
    """

    #: An excess below this [the input's unit] is rounding (the chained map and back),
    #: not a command beyond the limits: the input passes unchanged and is not counted.
    TOLERANCE = 1e-9

    def __init__(self, T: float, a_max: float, alpha_max: float, chained: bool) -> None:
        self.steps = (a_max * T if a_max > 0.0 else math.inf,
                      alpha_max * T if alpha_max > 0.0 else math.inf)
        self.chained = chained
        self.active = a_max > 0.0 or alpha_max > 0.0
        self.prev = [0.0, 0.0]          # (v, omega) applied over the last sample: at rest
        self.limited = 0                # samples whose input was moved
        self.max_excess = [0.0, 0.0]    # the largest change removed [m/s, rad/s]

    def hard_stop(self) -> None:
        """Forget the applied input: the next sample starts from rest (a hard stop)."""
        self.prev = [0.0, 0.0]

    def __call__(self, u: np.ndarray, x2: float) -> np.ndarray:
        """Return the input applied over this sample (``u``: the one commanded)."""
        if self.chained:
            c2 = 1.0 + x2 * x2
            vw = [float(u[0]) * math.sqrt(c2), float(u[1]) / c2]
        else:
            vw = [float(u[0]), float(u[1])]
        moved = False
        for i in (0, 1):
            change = vw[i] - self.prev[i]
            excess = abs(change) - self.steps[i]
            if excess > self.TOLERANCE:
                vw[i] = self.prev[i] + math.copysign(self.steps[i], change)
                self.max_excess[i] = max(self.max_excess[i], excess)
                moved = True
        self.prev = vw
        if not moved:
            return u
        self.limited += 1
        out = np.array(u, float)
        out[:2] = (vw[0] / math.sqrt(c2), vw[1] * c2) if self.chained else vw
        return out
