"""The online estimator of F + d: a fuzzy system whose consequents are identified by RLS."""

from dataclasses import dataclass, replace
import math
from typing import Optional

import numpy as np

from t3mpc_ros.core.fuzzy.settings import FuzzySettings, INPUT_NAMES, require_scale_tuple
from t3mpc_ros.core.fuzzy.system import FuzzySystem
from t3mpc_ros.core.settings import bounded, fail, require_ranges


@dataclass(frozen=True)
class EstimatorSettings:
    """
    Recursive least squares on the fuzzy consequents.

    :param forgetting: forgetting factor lambda, in [0.5, 1] (the cheap covariance bound
        used here needs lambda >= 0.5; practical values are 0.95-1).
    :param p0: initial covariance P = p0 I, in [1e-6, 1e8] and <= p_max.
    :param p_max: bound on the covariance eigenvalues, in [1e-6, 1e8].
    :param output_cap: |fhat| <= output_cap (targets are clipped to it for learning), in
        [1e-3, 1e6].
    :param theta_cap: |theta_i| <= theta_cap, in [1e-3, 1e9].
    :param inputs: FLS inputs, distinct names among x1 x2 x3 (state at the sample) and
        u1 u2 u3 (input applied over the previous sample).
    :param input_scale: per-input divisors (as FuzzySettings.input_scale), used when the
        FuzzySettings has none; () or one number > 0 per input.
    """

    # Ranges: decades either side of the defaults (finite, so that a node can declare them).
    forgetting: float = bounded(0.995, 0.5, 1.0)
    p0: float = bounded(100.0, 1.0e-6, 1.0e8)
    p_max: float = bounded(1.0e4, 1.0e-6, 1.0e8)
    output_cap: float = bounded(50.0, 1.0e-3, 1.0e6)
    theta_cap: float = bounded(1.0e3, 1.0e-3, 1.0e9)
    inputs: tuple = ('x1', 'x2', 'x3')
    input_scale: tuple = ()

    def __post_init__(self):
        """Validate every field once."""
        require_ranges(self)
        if self.p0 > self.p_max:
            fail(self, 'p0', self.p0, '<= p_max = {}'.format(self.p_max))
        if (not isinstance(self.inputs, tuple) or len(self.inputs) == 0
                or any(name not in INPUT_NAMES for name in self.inputs)
                or len(set(self.inputs)) != len(self.inputs)):
            fail(self, 'inputs', self.inputs,
                 'a non-empty tuple of distinct names among {}'.format(', '.join(INPUT_NAMES)))
        require_scale_tuple(self, 'input_scale', self.input_scale, len(self.inputs))


@dataclass(frozen=True)
class EstimatorStep:
    """
    Result of one :meth:`OnlineEstimator.update`.

    :param accepted: False if the features or the target were non-finite (theta untouched).
    :param target: the target as given.
    :param prediction: fhat before the update (capped; 0.0 for non-finite features).
    :param error: target - prediction (nan if not accepted).
    :param status: 'updated', 'target_clipped' (|target| > output_cap: learned on the
        clipped value), 'covariance_reset' (P lost finiteness/positivity and was reset to
        p0 I) or 'rejected_nonfinite'.
    """

    accepted: bool
    target: float
    prediction: float
    error: float
    status: str


class OnlineEstimator:
    """
    Online identification of ``F + d`` by RLS on the consequents of a fuzzy system.

    Learning law (the paper gives none).  f is linear in theta, so recursive least squares
    with exponential forgetting minimizes sum_k lambda^(N-k) (y_k - theta^T b_k)^2::

        e = y - theta^T b,  K = P b / (lambda + b^T P b),  theta += K e
        P' = (P - K b^T P) / lambda

    Covariance bound.  In directions the data never excite (half of them for the t3 basis,
    whose rank is 16 of 32, and all but one for a constant input), P' grows by 1/lambda each
    step without limit.  Clipping eigenvalues needs an eigendecomposition (about 75 us for
    32 x 32 here, as much as the whole step budget), and trace rescaling bounds the mean
    eigenvalue only.  We use the -delta P^2 term of Salgado, Goodwin and Middleton's EFRA
    (exponential forgetting and resetting, 1988)::

        P = P' - delta P'^2,   delta = lambda (1 - lambda) / p_max

    P' and P share eigenvectors; an eigenvalue q of P' becomes h(q) = q - delta q^2.  h is
    increasing on [0, 1/(2 delta)], and the measurement update never increases eigenvalues,
    so if lambda_max(P) <= p_max then lambda_max(P') <= p_max / lambda <= 1/(2 delta) (this is
    where lambda >= 1/2 is needed) and lambda_max(P_next) <= h(p_max / lambda) = p_max
    exactly.  Also h(q) >= q/2 > 0, so P stays positive definite.  In excited directions
    (q << p_max) the term changes q by the relative amount delta q ~ 5e-7 q: negligible.
    Cost: one 32 x 32 matrix product.  P is then symmetrized, (P + P^T) / 2.  If P ever
    loses finiteness or a positive diagonal (round-off), it is reset to p0 I and the step
    reports 'covariance_reset'.

    :param fuzzy: structure of the fuzzy system (None: Table 2 defaults); its n_inputs must
        equal ``len(settings.inputs)``.
    :param settings: estimator settings (None: defaults).
    """

    def __init__(self, fuzzy: Optional[FuzzySettings] = None,
                 settings: Optional[EstimatorSettings] = None):
        fuzzy = FuzzySettings() if fuzzy is None else fuzzy
        settings = EstimatorSettings() if settings is None else settings
        if fuzzy.n_inputs != len(settings.inputs):
            fail(settings, 'inputs', settings.inputs,
                 'of length FuzzySettings.n_inputs = {}'.format(fuzzy.n_inputs))
        if fuzzy.input_scale == () and settings.input_scale != ():
            fuzzy = replace(fuzzy, input_scale=settings.input_scale)
        self.settings = settings
        self.system = FuzzySystem(fuzzy)
        # Feature picking: index into concatenate([x (3), u_prev padded to 3]).
        self._pick = np.array([INPUT_NAMES.index(name) for name in settings.inputs],
                              dtype=np.intp)
        self._needs_u = max(0, int(self._pick.max()) - 2)   # how many u entries are needed
        self._delta = settings.forgetting * (1.0 - settings.forgetting) / settings.p_max
        self._identity_pick = self._pick.tolist() == [0, 1, 2]
        # (feature index, state index) of the features that are states (x1, x2, x3).
        self._state_features = [(k, idx) for k, idx in enumerate(self._pick.tolist()) if idx < 3]
        self.reset()

    # -- state -------------------------------------------------------------------------
    def with_settings(self, settings: EstimatorSettings) -> 'OnlineEstimator':
        """
        Return an estimator with new learning settings that keeps what this one has learnt.

        theta, P (clipped to the new p_max) and the counters carry over; the inputs must not
        change, since theta belongs to the rule base they define.  Used by the estimator
        node to apply a parameter change at a sample boundary without forgetting.
        """
        if tuple(settings.inputs) != tuple(self.settings.inputs):
            fail(settings, 'inputs', settings.inputs,
                 'unchanged at run time ({})'.format(self.settings.inputs))
        other = OnlineEstimator(self.system.settings, settings)
        other._theta = np.clip(self._theta, -settings.theta_cap, settings.theta_cap)
        scale = max(1.0, float(np.max(np.abs(np.linalg.eigvalsh(self._p)))) / settings.p_max)
        other._p = self._p / scale
        other.n_updates, other.n_rejected = self.n_updates, self.n_rejected
        return other

    def reset(self) -> None:
        """Set theta = 0, P = p0 I and the update/rejection counters to 0."""
        n = self.system.n_params
        self._theta = np.zeros(n)
        self._p = self.settings.p0 * np.eye(n)
        self.n_updates = 0
        self.n_rejected = 0
        # Work arrays of the RLS step (it writes into them instead of allocating), and the
        # basis at the last features seen: predict, gradient and update at one sample share
        # it (the closed loop predicts and then updates at z_k; the estimator node updates at
        # z_k-1, which it predicted at one sample before).  A pure function of the features,
        # so the cache changes no value.
        self._work = (np.empty((n, n)), np.empty((n, n)))
        self._cache_key = None
        self._cache_basis = None

    @property
    def theta(self) -> np.ndarray:
        """Copy of the consequents, shape (n_params,)."""
        return self._theta.copy()

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the RLS covariance P, shape (n_params, n_params)."""
        return self._p.copy()

    # -- features ----------------------------------------------------------------------
    def _feature_tuple(self, x, u_prev):
        """Return the features as a tuple of floats, or None if one is not finite."""
        if self._identity_pick:
            x = np.asarray(x, dtype=float)
            if x.shape != (3,):
                raise ValueError('OnlineEstimator: x must have shape (3,), got {}'.format(
                    x.shape))
            z = tuple(x.tolist())
        else:
            z = tuple(self.features(x, u_prev).tolist())
        for v in z:
            if not math.isfinite(v):
                return None
        return z

    def _basis_at(self, z) -> np.ndarray:
        """Return the basis at the feature tuple z (finite), from the one-entry cache."""
        if z != self._cache_key:
            self._cache_basis = self.system._basis_list(z)
            self._cache_key = z
        return self._cache_basis

    def features(self, x, u_prev) -> np.ndarray:
        """
        Pick the FLS inputs named in settings.inputs.

        :param x: state at the sample, shape (3,).
        :param u_prev: input applied over the previous sample, shape (2,) or (3,); may be
            None when no u-input is used.
        :returns: shape (n_inputs,), physical units.
        :raises ValueError: on wrong shapes, or u_prev too short / None when needed.
        """
        x = np.asarray(x, dtype=float)
        if x.shape != (3,):
            raise ValueError('OnlineEstimator: x must have shape (3,), got {}'.format(x.shape))
        if self._needs_u == 0:
            return x[self._pick]
        if u_prev is None:
            raise ValueError('OnlineEstimator: inputs {} need u_prev'.format(
                self.settings.inputs))
        u = np.asarray(u_prev, dtype=float)
        if u.shape not in ((2,), (3,)) or u.shape[0] < self._needs_u:
            raise ValueError('OnlineEstimator: u_prev must have shape (2,) or (3,) and at '
                             'least {} entries for inputs {}, got {}'.format(
                                 self._needs_u, self.settings.inputs, u.shape))
        return np.concatenate([x, u, np.zeros(3 - u.shape[0])])[self._pick]

    def _cap(self, value: float) -> float:
        cap = self.settings.output_cap
        return min(max(value, -cap), cap)

    # -- use ---------------------------------------------------------------------------
    def predict(self, x, u_prev=None) -> float:
        """
        Estimate fhat of F + d at (x, u_prev).

        :param x: state, shape (3,).
        :param u_prev: previous input, shape (2,) or (3,), or None if unused.
        :returns: fhat, capped to +-output_cap; 0.0 if the features are non-finite.
        """
        z = self._feature_tuple(x, u_prev)
        if z is None:
            return 0.0
        return self._cap(float(self._theta @ self._basis_at(z)))

    def gradient(self, x, u_prev=None) -> np.ndarray:
        """
        Gradient of :meth:`predict` with respect to the state x only.

        :param x: state, shape (3,).
        :param u_prev: previous input, shape (2,) or (3,), or None if unused.
        :returns: d fhat / d x, shape (3,); zero for states not used as inputs, where the
            output cap is active, and for non-finite features.
        """
        z = self._feature_tuple(x, u_prev)
        grad = np.zeros(3)
        if z is None:
            return grad
        f = float(self._theta @ self._basis_at(z))
        if abs(f) >= self.settings.output_cap:
            return grad
        g = (self._theta @ self.system.basis_jacobian(np.array(z))).tolist()   # d f / d z
        # grad[idx] += g[k] for the features that are states, on floats (0.0 + g as above).
        out = [0.0, 0.0, 0.0]
        for k, idx in self._state_features:
            out[idx] += g[k]
        return np.array(out)

    def update(self, x, u_prev, target: float) -> EstimatorStep:
        """
        One RLS step on (features(x, u_prev), target).

        :param x: state at the sample, shape (3,).
        :param u_prev: previous input, shape (2,) or (3,), or None if unused.
        :param target: measured F + d (see :func:`identification_target`).
        :returns: the step result; theta and P are untouched unless accepted.
        """
        z = self._feature_tuple(x, u_prev)
        target = float(target)
        if z is None or not math.isfinite(target):
            self.n_rejected += 1
            prediction = self.predict(x, u_prev)
            return EstimatorStep(False, target, prediction, math.nan, 'rejected_nonfinite')
        s = self.settings
        b = self._basis_at(z)
        raw = float(self._theta @ b)
        prediction = self._cap(raw)
        status = 'updated'
        learn = target
        if abs(target) > s.output_cap:
            learn = self._cap(target)
            status = 'target_clipped'
        lam = s.forgetting
        p = self._p
        pb = p @ b
        k = pb / (lam + b @ pb)
        theta = self._theta + k * (learn - raw)
        # np.clip(theta, -cap, cap) is minimum(maximum()), here without its Python wrapper.
        np.minimum(np.maximum(theta, -s.theta_cap, out=theta), s.theta_cap, out=theta)
        # The operations of  p = (p - outer(k, pb)) / lam;  p -= delta (p @ p);
        # p = (p + p.T) / 2, in place in the work arrays (the same values, no allocation).
        work, square = self._work
        # k[:, None] * pb is np.outer's product (the ufunc's outer method costs more); it is
        # written into the square's array, which the matmul overwrites after the subtraction
        # has used it (three 32 x 32 arrays in play instead of four: fewer cache misses).
        outer = np.multiply(k[:, None], pb, out=square)
        np.subtract(p, outer, out=work)
        work /= lam
        np.matmul(work, work, out=square)
        square *= self._delta
        work -= square
        # One symmetrization per step: the asymmetry of the two lines above is round-off
        # only (P is symmetric on entry), and without removing it it accumulates (ERRATA 4).
        np.add(work, work.T, out=square)
        square *= 0.5
        new_p = square
        # A non-finite entry P_ij reaches the diagonal through the P^2 term ((P^2)_ii sums
        # P_ik^2), so checking the diagonal catches any loss of finiteness or positivity.
        # min > 0 and max < inf through the ufuncs' reductions (what ndarray.min and max
        # call, without their Python wrappers; a NaN propagates and fails both).
        diag = new_p.diagonal()
        if np.minimum.reduce(diag) > 0.0 and np.maximum.reduce(diag) < math.inf:
            self._work = (work, p)              # the old P is the next step's work array
        else:
            new_p = s.p0 * np.eye(self.system.n_params)
            status = 'covariance_reset'
        self._theta = theta
        self._p = new_p
        self.n_updates += 1
        return EstimatorStep(True, target, prediction, target - prediction, status)


def identification_target(x, u, x_next, T: float, model: str = 'chained') -> float:
    """
    Measured value of F + d over one sample, the RLS target.

    'chained' (plant x1' = u1, x2' = u2, x3' = F + x2 u1 + d, u = (u1, u2) held over the
    step): x2 is linear in t during the step, so the integral of x2 u1 over it is exactly
    u1 T (x2 + x2_next) / 2 and::

        target = (x3_next - x3) / T - u1 (x2 + x2_next) / 2

    'paper' (three-input model x3' = F + d + u3 of (23)-(27), u = (u1, u2, u3))::

        target = (x3_next - x3) / T - u3

    Either way the target is the mean of F + d over the step (exact if F + d is constant).

    :param x: state at the start of the step, shape (3,).
    :param u: input held over the step, shape (2,) or (3,) ('paper': (3,)).
    :param x_next: state at the end of the step, shape (3,).
    :param T: sample time in s, > 0.
    :param model: 'chained' or 'paper'.
    :returns: the target (non-finite if the data are).
    :raises ValueError: for an unknown model, T <= 0 or wrong shapes.
    """
    if model not in ('chained', 'paper'):
        raise ValueError("identification_target: model must be 'chained' or 'paper', "
                         'got {!r}'.format(model))
    if not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0.0):
        raise ValueError('identification_target: T must be finite and > 0, got {!r}'.format(T))
    x = np.asarray(x, dtype=float)
    x_next = np.asarray(x_next, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.shape != (3,) or x_next.shape != (3,):
        raise ValueError('identification_target: x and x_next must have shape (3,)')
    if model == 'chained':
        if u.shape not in ((2,), (3,)):
            raise ValueError('identification_target: chained u must have shape (2,) or (3,)')
    elif u.shape != (3,):
        raise ValueError('identification_target: paper u must have shape (3,)')
    # On Python floats: the same IEEE operations as on numpy's scalars, without their cost.
    (_, x2, x3), (_, x2n, x3n), u = x.tolist(), x_next.tolist(), u.tolist()
    rate = (x3n - x3) / T
    if model == 'chained':
        return float(rate - u[0] * 0.5 * (x2 + x2n))
    return float(rate - u[2])
