"""
Simulated plants: the chained-form robot (1)/(21), the paper's three-input model and a unicycle.

The chained form of the paper, eqs. (1) and (21), is::

    z1' = u1,   z2' = u2,   z3' = F(z) + z2 u1 + d(t)

with an unknown nonlinearity ``F`` (:class:`UnknownDynamics`, a sum of simple terms whose
coefficients may drift, held over each sample) and a perturbation ``d``
(:class:`Disturbance`: constant + sinusoids + sample-held white noise).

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
from typing import Any, Mapping, Optional, Sequence, Tuple

import numpy as np

from t3mpc_ros.core.delay import InputDelay, MAX_DELAY
from t3mpc_ros.core.plants.unknown import (Disturbance, DisturbanceSettings, make_dynamics,
                                           require_vector, UnknownDynamicsSettings)
from t3mpc_ros.core.settings import (bounded, fail, from_mapping, require_choice,
                                     require_magnitude, require_ranges, SettingsError)
#: Caps on magnitudes (docs/errors.md): beyond them a run only overflows.  |x0| [m, or
#: tan(theta)], |coef| of an F term, |amplitude| of a d sinusoid (as d.constant) and its
#: frequency [Hz].
MAX_X0 = 1.0e3
PLANT_MODELS = ('chained', 'paper', 'unicycle')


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
# --------------------------------------------------------------------------------------------
# Perturbation d(t)
# --------------------------------------------------------------------------------------------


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
        object.__setattr__(self, 'x0', require_vector(self, 'x0', self.x0, 3))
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
        self.F = make_dynamics(settings.F)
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
        if self.F.drifting:
            self.F.set_time(t)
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
        if self.F.drifting:
            # F's coefficients of this sample, held over it (the integrator reads them).
            self.F.set_time(t0)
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
