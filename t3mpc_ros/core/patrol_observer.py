"""
An observer without the key, and how far ahead it predicts a keyed chaotic patrol.

The attacker of docs/patrol.md knows everything public: the equations (62), the reference
settings (form, time scale, channels, amplitudes, offsets, T) and, for the keyed horizon,
the schedule (a re-seed of x14 every ``segment_samples``, blended over ``blend_samples``),
but not the key.  It watches the reference r[k] for W seconds with Gaussian noise of
standard deviation sigma on each output, and:

1. **Initial guess.**  x11, x12, x13 follow from r by inverting the affine map; the hidden
   x14 from x12' = c25 x11 - 5 x11 x13 + x12 + x14, with x12' the derivative of a local
   polynomial fitted to the first samples (the fit spans more samples when sigma > 0).
2. **Least squares over the window** (the maximum-likelihood estimate for a deterministic
   orbit seen in white noise): Levenberg-Marquardt on the state at the window's start and on
   the change of x14 at every re-seed inside the window, the model integrated exactly as
   the reference integrates it (RK4, same steps), the Jacobian by forward differences.  It
   fits a growing prefix of the window (1/8, 1/4, ... of it), so that the guess is refined
   where the orbit is still close to it; a re-seed's change starts from 0 and from the
   middle of either sign's range (+-1.5 key_kick), and the best fit wins.
3. **Prediction.**  The fitted orbit is integrated on past the window with no further
   re-seed (their keyed changes are unknown; no change is the centre of their range).  The
   *horizon* is the time from the window's end until the prediction first leaves distance
   d of the true route (Euclidean over the three outputs), capped at ``max_horizon``.

Everything is vectorised over patrols with the same window timing (numpy arrays of shape
(patrols, ...)).  ROS-free.
"""

from dataclasses import dataclass
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from t3mpc_ros.core.references import (ATTRACTOR_CENTRE, CHAOTIC_FORMS, horizon_samples,
                                       make_reference, MAX_CHAOTIC_STEP, MAX_KICK,
                                       ReferenceSettings,
                                       smoothstep)
from t3mpc_ros.core.settings import bounded, require_ranges

#: Starting values of each re-seed's change of x14, in units of key_kick (no change and the
#: centres of the two signs' ranges [key_kick, 2 key_kick]).
KICK_STARTS = (-1.5, 0.0, 1.5)
#: Prefix fractions of the window fitted in turn.
STAGES = (0.125, 0.25, 0.5, 1.0)


@dataclass(frozen=True)
class ObserverSettings:
    """
    Settings of the attacker's observer.

    :param window: W, seconds of observations (robot time), in [0.1, 100].
    :param sigma: standard deviation of the noise on each observed output (m), in [0, 1].
    :param distance: d, the prediction counts while within this distance of the route (m),
        in [1e-4, 10].
    :param max_horizon: the longest prediction checked, s, in [1, 1e4].
    :param iterations: Levenberg-Marquardt iterations per stage, in [1, 1000].
    """

    window: float = bounded(2.0, 0.1, 100.0)
    sigma: float = bounded(0.0, 0.0, 1.0)
    distance: float = bounded(0.1, 1.0e-4, 10.0)
    max_horizon: float = bounded(120.0, 1.0, 1.0e4)
    iterations: int = bounded(12, 1, 1000)

    def __post_init__(self) -> None:
        require_ranges(self)


def _rhs(x: np.ndarray, c25: float) -> np.ndarray:
    """Right-hand side of (62) on an array of states (..., 4)."""
    a, b, c, d = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    return np.stack((35.0 * b * c + 35.0 * (b - a), -5.0 * a * c + c25 * a + b + d,
                     a * b - 4.0 * c, -100.0 * b), axis=-1)


class RouteModel:
    """
    The public model of a chaotic reference, vectorised: what the attacker can compute.

    :param settings: the reference's (public) settings; kind 'chaotic', channels a
        permutation of (0, 1, 2) (x14 hidden), as in every shipped scenario.
    :raises ValueError: on another kind or other channels.
    """

    def __init__(self, settings: ReferenceSettings) -> None:
        if settings.kind != 'chaotic':
            raise ValueError('RouteModel: reference kind {!r} is not chaotic'.format(
                settings.kind))
        if sorted(settings.channels) != [0, 1, 2]:
            raise ValueError('RouteModel: channels = {!r}; the observer needs x11, x12, x13 '
                             'observed (a permutation of (0, 1, 2))'.format(settings.channels))
        if settings.form not in CHAOTIC_FORMS:
            raise ValueError('RouteModel: form {!r} is invalid'.format(settings.form))
        self.settings = settings
        self.T = settings.T
        self.c25 = 25.0 if settings.form == 'hyperchaotic' else -25.0
        h = settings.time_scale * settings.T
        self.nsub = max(1, int(math.ceil(h / MAX_CHAOTIC_STEP - 1e-9)))
        self.hsub = h / self.nsub
        self.channels = np.array(settings.channels)
        centre = np.array(ATTRACTOR_CENTRE)[self.channels]
        self.gain = np.array(settings.amplitude)
        self.bias = np.array(settings.offset) - self.gain * centre
        # The schedule is public (Kerckhoffs): the same rounding as Reference's.
        self.segment_samples, self.blend_samples = horizon_samples(settings)

    def step(self, x: np.ndarray) -> np.ndarray:
        """Advance states (..., 4) by one sample (the reference's RK4 sub-steps)."""
        h = self.hsub
        for _ in range(self.nsub):
            k1 = _rhs(x, self.c25)
            k2 = _rhs(x + 0.5 * h * k1, self.c25)
            k3 = _rhs(x + 0.5 * h * k2, self.c25)
            k4 = _rhs(x + h * k3, self.c25)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def output(self, x: np.ndarray) -> np.ndarray:
        """Map states (..., 4) to reference outputs (..., 3)."""
        return self.bias + self.gain * x[..., self.channels]

    def events(self, k0: int, k1: int) -> List[int]:
        """Return the re-seed samples k_j in [k0, k1] (k_j >= 1; none without a horizon)."""
        n = self.segment_samples
        if n == 0:
            return []
        first = max(1, -(-k0 // n))
        return [j * n for j in range(first, k1 // n + 1)]

    def in_blend(self, k: int) -> bool:
        """Return True if sample k lies strictly inside a blend (0 < k - k_j < blend)."""
        n = self.segment_samples
        return n > 0 and k >= n and 0 < k % n < self.blend_samples

    def run(self, x0: np.ndarray, kicks: np.ndarray, k0: int, n: int,
            events: Sequence[int]) -> np.ndarray:
        """
        Return the outputs r[k0 .. k0 + n - 1] of orbits started at sample k0.

        :param x0: states at k0, shape (B, 4); k0 is not inside a blend.
        :param kicks: change of x14 at each of ``events``, shape (B, len(events)).
        :param events: re-seed samples in [k0, k0 + n) in increasing order.
        :returns: shape (n, B, 3).
        """
        out = np.empty((n, x0.shape[0], 3))
        x, old, e = x0, None, 0
        k_event = None
        for m in range(n):
            k = k0 + m
            if e < len(events) and k == events[e]:
                old, k_event = x, k
                x = x.copy()
                x[:, 3] += kicks[:, e]
                e += 1
            elif old is not None and k - k_event >= self.blend_samples:
                old = None
            if old is None:
                out[m] = self.output(x)
            else:
                w = float(smoothstep((k - k_event) / self.blend_samples))
                out[m] = self.output(w * x + (1.0 - w) * old)
                old = self.step(old)
            x = self.step(x)
        return out

    def initial_guess(self, obs: np.ndarray, sigma: float) -> np.ndarray:
        """
        Return states at the first observed sample from the observations (n, B, 3).

        x11..x13 from a local polynomial's value, x14 from its x12 derivative.
        """
        n = obs.shape[0]
        h = self.T * self.settings.time_scale                         # chaotic time per sample
        # Noisy: fit over 0.1 s of chaotic time (a sixth of x12's period 2 pi / 10), long
        # enough to average the noise and short enough for a quartic to follow the orbit.
        m = min(n, 9 if sigma == 0.0 else max(15, int(round(0.1 / h))))
        t = np.arange(m) * h
        degree = min(4, m - 1)
        states = (obs[:m] - self.bias) / self.gain                    # (m, B, 3) per channel
        x = np.zeros((obs.shape[1], 4))
        flat = states.reshape(m, -1)
        coef = np.polynomial.polynomial.polyfit(t, flat, degree)     # (degree + 1, B * 3)
        value = coef[0].reshape(-1, 3)
        slope = coef[1].reshape(-1, 3)
        x[:, self.channels] = value
        x12_dot = slope[:, list(self.channels).index(1)]
        a, b, c = x[:, 0], x[:, 1], x[:, 2]
        x[:, 3] = x12_dot - (self.c25 * a - 5.0 * a * c + b)
        return x


def _fit(model: RouteModel, obs: np.ndarray, theta: np.ndarray, k0: int,
         events: Sequence[int], iterations: int, sigma: float
         ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Levenberg-Marquardt on theta = (state at k0, kicks) against obs (n, B, 3).

    :returns: (theta, cost per patrol).
    """
    n = obs.shape[0]
    nb, npar = theta.shape
    obs_probes = np.repeat(obs, npar, axis=1)     # patrol-major, as probes.reshape below
    # The scheme is public, so is the largest re-seed: |change| <= 2 MAX_KICK (a clip).  A
    # weak prior (the change over 2 key_kick, weighted like one observation with noise
    # sigma, or 1e-12 m with exact ones) keeps a change the window hardly sees from running
    # away while the fit moves the state.
    kick_max = 2.0 * MAX_KICK
    prior = (sigma if sigma > 0.0 else 1e-12) / (2.0 * model.settings.key_kick)

    def residual(th: np.ndarray, target: np.ndarray) -> np.ndarray:
        with np.errstate(all='ignore'):
            r = model.run(th[:, :4], th[:, 4:], k0, n, events) - target
        r = np.transpose(r, (1, 0, 2)).reshape(th.shape[0], -1)
        return np.hstack((r, prior * th[:, 4:]))

    def sum_sq(res: np.ndarray) -> np.ndarray:
        with np.errstate(all='ignore'):
            cost = np.sum(res ** 2, axis=1)
        # An orbit that overflows is no fit: infinitely bad, so a finite trial replaces it.
        return np.where(np.isfinite(cost), cost, np.inf)

    lam = np.full(nb, 1e-3)
    res = residual(theta, obs)
    cost = sum_sq(res)
    for _ in range(iterations):
        step = 1e-7 * np.maximum(1.0, np.abs(theta))                 # (B, P)
        probes = np.repeat(theta[:, None, :], npar, axis=1)
        probes[:, np.arange(npar), np.arange(npar)] += step
        res_p = residual(probes.reshape(-1, npar), obs_probes).reshape(nb, npar, -1)
        with np.errstate(all='ignore'):
            jac = np.transpose((res_p - res[:, None, :]) / step[:, :, None], (0, 2, 1))
            jac = np.where(np.isfinite(jac), jac, 0.0)
            jtj = np.einsum('bmi,bmj->bij', jac, jac)
            jtr = np.einsum('bmi,bm->bi', jac, np.where(np.isfinite(res), res, 0.0))
            diag = np.einsum('bii->bi', jtj)
            diag = diag + 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300
            damp = jtj + (lam[:, None] * diag)[:, :, None] * np.eye(npar)
            delta = np.linalg.solve(damp, -jtr[:, :, None])[:, :, 0]
        trial = theta + np.where(np.isfinite(delta), delta, 0.0)
        trial[:, 4:] = np.clip(trial[:, 4:], -kick_max, kick_max)
        res_t = residual(trial, obs)
        cost_t = sum_sq(res_t)
        better = cost_t < cost
        theta = np.where(better[:, None], trial, theta)
        res = np.where(better[:, None], res_t, res)
        cost = np.where(better, cost_t, cost)
        lam = np.where(better, lam * 0.3, lam * 10.0).clip(1e-12, 1e12)
    return theta, cost


def observe(model: RouteModel, obs: np.ndarray, k0: int, settings: ObserverSettings
            ) -> Tuple[np.ndarray, np.ndarray, List[int]]:
    """
    Fit the orbits behind the observations r[k0 .. k0 + n - 1] (n, B, 3).

    :returns: (states at k0 (B, 4), kicks at the re-seeds in the window (B, E), those
        re-seed samples).
    """
    n, nb, _ = obs.shape
    events = model.events(k0, k0 + n - 1)
    x0 = model.initial_guess(obs, settings.sigma)
    starts = [()]
    for _ in events:
        starts = [s + (v * model.settings.key_kick,) for s in starts for v in KICK_STARTS]
    theta = np.concatenate([np.hstack((x0, np.tile(np.array(s, dtype=float), (nb, 1))))
                            for s in starts])
    reps = len(starts)
    for frac in STAGES:
        m = max(5 + len(events), int(round(frac * n)))
        m = min(m, n)
        theta, cost = _fit(model, np.tile(obs[:m], (1, reps, 1)), theta, k0, events,
                           settings.iterations, settings.sigma)
    best = np.argmin(cost.reshape(reps, nb), axis=0)
    theta = theta.reshape(reps, nb, -1)[best, np.arange(nb)]
    return theta[:, :4], theta[:, 4:], events


def predict(model: RouteModel, x0: np.ndarray, kicks: np.ndarray, k0: int,
            events: Sequence[int], n: int) -> np.ndarray:
    """Return the predicted outputs r[k0 .. k0 + n - 1] (no re-seed after the window)."""
    return model.run(x0, kicks, k0, n, list(events))


def horizons(prediction: np.ndarray, truth: np.ndarray, distance: float, T: float
             ) -> np.ndarray:
    """
    Return, per patrol, the time until the prediction first leaves distance of the truth.

    :param prediction: predicted outputs from the window's end on, (n, B, 3).
    :param truth: true outputs over the same samples, (n, B, 3).
    :returns: horizons in s, (B,); n T where the prediction never left (censored).
    """
    with np.errstate(all='ignore'):
        gone = ~(np.linalg.norm(prediction - truth, axis=2) <= distance)    # NaN: gone
    first = np.where(gone.any(axis=0), np.argmax(gone, axis=0), gone.shape[0])
    return first * T


def patrol_routes(settings: ReferenceSettings, key: bytes, ids: Sequence[str], n: int
                  ) -> np.ndarray:
    """Return the true keyed routes r[0 .. n - 1] of patrols ``ids``, shape (n, P, 3)."""
    if n < 1 or not ids:
        raise ValueError('patrol_routes: n = {!r} must be >= 1 and ids non-empty'.format(n))
    routes = []
    for pid in ids:
        ref = make_reference(settings, key=key, patrol_id=pid)
        routes.append(np.vstack((ref.value(0)[None, :], ref.preview(0, n - 1))))
    return np.stack(routes, axis=1)


def measure(settings: ReferenceSettings, observer: ObserverSettings, routes: np.ndarray,
            k_end: int, rng: Optional[np.random.Generator] = None) -> Dict[str, np.ndarray]:
    """
    Play the observer on routes (n, P, 3) with its window ending at sample k_end.

    The window is the W s before k_end (moved back to the start of a blend if it would open
    inside one, so the fit starts from one orbit).

    :returns: ``horizon`` (P,) in s, ``censored`` (P,) True where the prediction never left
        d before max_horizon or the routes' end.
    """
    model = RouteModel(settings)
    T = settings.T
    n_w = max(2, int(round(observer.window / T)))
    k0 = max(0, k_end - n_w + 1)
    while model.in_blend(k0):
        k0 -= 1
    obs = routes[k0:k_end + 1]
    if observer.sigma > 0.0:
        rng = rng if rng is not None else np.random.default_rng(0)
        obs = obs + rng.normal(0.0, observer.sigma, obs.shape)
    x0, kicks, events = observe(model, obs, k0, observer)
    n_pred = min(int(round(observer.max_horizon / T)), routes.shape[0] - k_end)
    if n_pred < 1:
        raise ValueError("measure: the routes end at sample {}, at or before the window's "
                         'end k_end = {}'.format(routes.shape[0] - 1, k_end))
    pred = predict(model, x0, kicks, k0, events, k_end - k0 + n_pred)[k_end - k0:]
    h = horizons(pred, routes[k_end:k_end + n_pred], observer.distance, T)
    return {'horizon': h, 'censored': h >= n_pred * T}


def window_ends(settings: ReferenceSettings, t_first: float, phases: int) -> List[int]:
    """
    Return the samples at which the observation windows end.

    With a keyed horizon, ``phases`` ends spread over one segment from one sample after a
    re-seed (the observer's best case: a whole segment before the next unknown re-seed);
    without, the same times.  The first segment boundary at or after t_first anchors them.

    :raises ValueError: if phases < 1.
    """
    if isinstance(phases, bool) or not isinstance(phases, int) or phases < 1:
        raise ValueError('window_ends: phases = {!r} must be an integer >= 1'.format(phases))
    segment, _ = horizon_samples(settings)
    period = segment if segment else max(2, int(round(3.0 / settings.T)))
    k_first = -(-int(round(t_first / settings.T)) // period) * period
    return [k_first + 1 + (i * period) // phases for i in range(phases)]


def horizon_table(settings: ReferenceSettings, observer: ObserverSettings, key: bytes,
                  patrols: int, sigmas: Sequence[float], phases: int, t_first: float = 10.0,
                  seed: int = 0) -> List[Dict[str, object]]:
    """
    Measure the observer's horizon on ``patrols`` keyed patrols, per noise level.

    For each sigma and each window end of :func:`window_ends`, the observer watches every
    patrol (ids ``patrol-0``, ...) and predicts; the horizons of all patrols and ends are
    pooled.

    :param settings: the reference (its key_horizon decides the form measured).
    :param observer: the observer (its sigma is replaced by each of ``sigmas``).
    :param key: the patrols' key (the observer does not see it).
    :returns: one row per sigma: ``sigma``, ``horizons`` (sorted, s), ``median``, ``p10``,
        ``p90``, ``min``, ``max``, ``censored`` (count that reached max_horizon or the end
        of the routes), ``bound`` (H + key_blend, or None without a keyed horizon),
        ``exceed`` (count above the bound).
    """
    if patrols < 1:
        raise ValueError('horizon_table: patrols = {!r} must be >= 1'.format(patrols))
    ends = window_ends(settings, t_first, phases)
    n = ends[-1] + int(round(observer.max_horizon / settings.T)) + 1
    routes = patrol_routes(settings, key, ['patrol-{}'.format(i) for i in range(patrols)], n)
    segment, blend = horizon_samples(settings)
    bound = (segment + blend) * settings.T if segment else None
    rng = np.random.default_rng(seed)
    rows = []
    for sigma in sigmas:
        obs_settings = ObserverSettings(window=observer.window, sigma=float(sigma),
                                        distance=observer.distance,
                                        max_horizon=observer.max_horizon,
                                        iterations=observer.iterations)
        found, censored = [], 0
        for k_end in ends:
            result = measure(settings, obs_settings, routes, k_end, rng)
            found.extend(result['horizon'].tolist())
            censored += int(np.sum(result['censored']))
        h = np.sort(np.array(found))
        rows.append({'sigma': float(sigma), 'horizons': h.tolist(),
                     'median': float(np.median(h)), 'p10': float(np.percentile(h, 10)),
                     'p90': float(np.percentile(h, 90)), 'min': float(h[0]),
                     'max': float(h[-1]), 'censored': censored, 'bound': bound,
                     'exceed': int(np.sum(h > bound + 1e-9)) if bound else None})
    return rows
