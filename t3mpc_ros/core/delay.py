"""
Input delay: the simulated one (a delay line) and the one measured on the radio link.

Why.  Over the 9600-baud radio a command frame takes about 16 ms on the wire, the
telemetry frame as long the other way, and the robot applies a command at its next tick:
the command that answers the state of sample k starts acting one to three samples later.
A controller that plans as if it acted at once answers an old state (issue 23).  The
delay-compensated controller (core.mpc.robot, ``delay_samples``) needs to know that delay;
this module gives it in both worlds, in samples of the plant's period T:

* :class:`InputDelay`: the simulated plant's input delay.  The input commanded at sample k
  arrives at sample ``a_k = max(a_{k-1}, k + delay + j_k)``, with ``j_k`` drawn uniformly
  from 0..jitter (seeded: the same run twice is the same run), and the plant integrates over
  each sample the newest input that has arrived (at rest before the first).  The max keeps
  the arrivals in order, as on a serial link: a frame never overtakes the one before it.
  So a command may also never act (a newer one arrived in the same sample), as over the
  radio, where the bridge sends the newest command of each 20 ms cycle.
* :class:`LinkDelayMeter`: the state-to-application delay of the radio path, estimated
  from what the link already gives, without a byte more on the wire: the robot's tick of
  every telemetry frame, the tick of the state each command answers (the command carries
  the state's stamp), the bridge's send times and the frames' air times.  The robot's
  ticks are placed on the laptop's clock by the earliest arrivals (the tick offset: a
  telemetry frame of tick n cannot arrive before tick n's time plus its air time); a
  command written at s arrives at s plus its own air time and acts from the first tick at
  or after that.

Delay of a command, in samples: the sample over which it first acts minus the sample of
the state it answers.  0 is the undelayed loop (:class:`~t3mpc_ros.core.scenario.ClosedLoop`
without delay: z_k, then u_k over [t_k, t_k+1]).  On the emulated robot
(t3mpc_ros.emulator) the telemetry of tick n carries the pose after the step of tick
n, which integrated the command applied at that tick: a command applied at tick m answering
the pose of tick n has delay m - 1 - n (``pose_lead`` = 1).  The t3robot firmware reports
the pose its odometry measured at the tick, before the tick's command acts: delay m - n
(``pose_lead`` = 0, serial_bridge's default).

Numpy only; no ROS.
"""

import collections
import math
from typing import Any, Deque, Dict, Optional, Sequence, Tuple

import numpy as np

#: Largest delay [samples] (and jitter) accepted anywhere: 1 s at T = 0.02 s.
MAX_DELAY = 50
#: Delays measured before the meter recommends one (1 s of commands): the first commands
#: answer the states the graph queued while it started, up to 20 samples late, and the
#: upper quantiles of a handful of them held a whole patrol's start to 11 samples (measured).
MIN_DELAYS = 50


def _count(name: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or \
            not low <= value <= high:
        raise ValueError('{} = {!r} is invalid: must be an integer in [{}, {}]'.format(
            name, value, low, high))
    return int(value)


def check_delay(delay_samples) -> int:
    """Return delay_samples as an int, or raise ValueError naming it and what is allowed."""
    if isinstance(delay_samples, bool) or not isinstance(delay_samples, (int, np.integer)) \
            or not 0 <= delay_samples <= MAX_DELAY:
        raise ValueError('delay_samples = {!r} is invalid: must be an integer in [0, {}] '
                         '(0: no delay compensation)'.format(delay_samples, MAX_DELAY))
    return int(delay_samples)


class InputDelay:
    """
    The delay line of a plant's input (module docstring).

    :param delay: samples from command to application, 0..MAX_DELAY.
    :param jitter: extra samples drawn uniformly from 0..jitter per command, 0..MAX_DELAY.
    :param seed: seed of the jitter draws (an integer >= 0).
    :param n_inputs: the input's length (the rest state is zeros of it).
    """

    def __init__(self, delay: int = 0, jitter: int = 0, seed: int = 0, n_inputs: int = 2):
        self.delay = _count('input_delay', delay, 0, MAX_DELAY)
        self.jitter = _count('input_delay_jitter', jitter, 0, MAX_DELAY)
        self.seed = _count('input_delay_seed', seed, 0, 2 ** 31 - 1)
        self.n_inputs = _count('n_inputs', n_inputs, 1, 16)
        self.active = self.delay > 0 or self.jitter > 0
        self.reset()

    def reset(self) -> None:
        """Forget every command: at rest, the jitter's draws from their start."""
        self._k = 0
        self._last_arrival = -1
        self._queue: Deque[Tuple[int, np.ndarray]] = collections.deque()
        self._applied = np.zeros(self.n_inputs)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        #: delays [samples] of the commands that acted, from the one commanded to the first
        #: sample it acted over (a command superseded before it acted is not in it).
        self.histogram: Dict[int, int] = {}
        self.never_applied = 0

    def __call__(self, u: Sequence[float]) -> np.ndarray:
        """
        Take the command of this sample; return the input that acts over it.

        With no delay and no jitter ``u`` itself is returned (bit for bit).
        """
        if not self.active:
            self._k += 1
            return u
        k = self._k
        self._k += 1
        extra = int(self._rng.integers(0, self.jitter + 1)) if self.jitter else 0
        arrival = max(self._last_arrival, k + self.delay + extra)
        self._last_arrival = arrival
        self._queue.append((arrival, k, np.array(u, float)))
        newest = None
        while self._queue and self._queue[0][0] <= k:
            if newest is not None:
                self.never_applied += 1
            newest = self._queue.popleft()
        if newest is not None:
            _, sent, value = newest
            self._applied = value
            self.histogram[k - sent] = self.histogram.get(k - sent, 0) + 1
        return self._applied.copy()


def histogram_summary(histogram: Dict[int, int]) -> Dict[str, Any]:
    """
    Return the distribution of delays {samples: count} as plain values.

    ``count``, ``min``, ``median``, ``p75``, ``p90``, ``max`` [samples] (None without any) and
    ``histogram``, a text ``'delay:count ...'`` in increasing delay.
    """
    total = sum(histogram.values())
    out: Dict[str, Any] = {'count': total}
    if not total:
        out.update(dict.fromkeys(('min', 'median', 'p75', 'p90', 'max', 'mean')))
        out['histogram'] = ''
        return out
    keys = sorted(histogram)

    def quantile(q):
        seen = 0
        for key in keys:
            seen += histogram[key]
            if seen >= q * total:
                return key
        return keys[-1]

    out.update({'min': keys[0], 'median': quantile(0.5), 'p75': quantile(0.75),
                'p90': quantile(0.9),
                'max': keys[-1],
                'mean': round(sum(k * n for k, n in histogram.items()) / total, 3),
                'histogram': ' '.join('{}:{}'.format(k, histogram[k]) for k in keys)})
    return out


class LinkDelayMeter:
    """
    The state-to-application delay of a radio link, from the link's own facts.

    Feed it, on the laptop's monotonic clock [s]: every telemetry frame (:meth:`telemetry`),
    every state published with the stamp it got (:meth:`state`), every command received
    with the stamp of the state it answers (:meth:`command`) and every command frame
    written (:meth:`sent`).  :meth:`summary` gives the distribution of the delays in
    samples (module docstring), :attr:`recommended` the 75th percentile of the ``recent``
    newest, what a controller with ``delay_samples: auto`` compensates (the start-up, while
    the graph waits for its inputs and answers late, leaves it within ``recent`` commands).
    Why above the median: commands keep their order on the link, so a late one holds back
    the next; with delays drawn from 2..3 (or 1..3) samples, compensating 3 gave lower
    errors than compensating the median on all three robot scenarios (simulate, 25 s,
    core.delay.InputDelay with that jitter: robot_perturbed's x3 after settling 0.0208
    against 0.0278, robot_feasible's x2 0.0038 against 0.0114).

    :param T: the robot's tick period [s].
    :param telemetry_air: air time of a telemetry frame [s] (its bytes at the baud rate).
    :param pose_lead: 1 when the telemetry of tick n carries the pose after tick n's step
        (the emulator), 0 when the pose measured before it.
    :param window: telemetry frames over which the tick offset is the earliest arrival
        (a sliding minimum follows a slow drift between the two clocks); also the number
        of stamps remembered.
    :param recent: the newest delays whose median is :attr:`recommended` (250: 5 s).
    """

    def __init__(self, T: float, telemetry_air: float, pose_lead: int = 1,
                 window: int = 500, recent: int = 250):
        if not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0.0):
            raise ValueError('LinkDelayMeter: T = {!r} must be a finite number > 0'.format(T))
        if not (isinstance(telemetry_air, (int, float)) and
                math.isfinite(telemetry_air) and telemetry_air >= 0.0):
            raise ValueError('LinkDelayMeter: telemetry_air = {!r} must be a finite number '
                             '>= 0'.format(telemetry_air))
        self.T = float(T)
        self.telemetry_air = float(telemetry_air)
        self.pose_lead = _count('pose_lead', pose_lead, 0, 1)
        self.window = _count('window', window, 1, 100000)
        self.recent = _count('recent', recent, 1, 100000)
        self.reset()

    def reset(self) -> None:
        """Forget everything, the distribution measured so far included."""
        self.new_clock()
        self.histogram: Dict[int, int] = {}
        self._recent: Deque[int] = collections.deque(maxlen=self.recent)
        self.unknown_stamps = 0                # commands whose state stamp was not ours
        self.superseded = 0                    # commands replaced before a frame carried them
        # Holding to a target (a bridge's delay_target): the delays the commands would have
        # had at the first cycle after they came, whose 90th percentile is the target.
        self._earliest: Deque[int] = collections.deque(maxlen=self.recent)
        self._target: Optional[int] = None
        #: The delay a bridge holds the commands to [samples], None when it does not.
        self.holding: Optional[int] = None

    def new_clock(self) -> None:
        """Forget the robot's ticks (a new connection: its ticks may have started over)."""
        # Sliding minimum of (arrival - air - tick T): (index, value), values increasing.
        self._offsets: Deque[Tuple[int, float]] = collections.deque()
        self._frames = 0
        self._stamps: 'collections.OrderedDict[int, int]' = collections.OrderedDict()
        self._pending: Optional[int] = None    # tick of the state the newest command answers

    # -- what the link gives --------------------------------------------------------------
    def telemetry(self, tick: int, arrival: float) -> None:
        """Take a telemetry frame of robot tick ``tick``, read at ``arrival`` [s]."""
        value = arrival - self.telemetry_air - tick * self.T
        index = self._frames
        self._frames += 1
        offsets = self._offsets
        while offsets and offsets[-1][1] >= value:
            offsets.pop()
        offsets.append((index, value))
        while offsets[0][0] <= index - self.window:
            offsets.popleft()

    def state(self, stamp_ns: int, tick: int) -> None:
        """Take the pose of robot tick ``tick``, published as a state stamped ``stamp_ns``."""
        self._stamps[int(stamp_ns)] = int(tick)
        while len(self._stamps) > self.window:
            self._stamps.popitem(last=False)

    def command(self, stamp_ns: int) -> None:
        """Take a command answering the state stamped ``stamp_ns`` (the newest wins)."""
        tick = self._stamps.get(int(stamp_ns))
        if tick is None:
            self.unknown_stamps += 1      # a controller's own stamp (a watchdog stop)
            return
        if self._pending is not None:
            self.superseded += 1
        self._pending = tick

    def sent(self, written: float, air: float) -> Optional[int]:
        """
        Take a frame carrying the newest command, written at ``written`` [s].

        :param air: the frame's air time [s] (its bytes at the baud rate).
        :returns: the delay of the command [samples] the first time a frame carries it,
            else None (a frame repeating it, or no offset known yet).
        """
        tick = self._pending
        if tick is None or not self._offsets:
            return None
        self._pending = None
        t0 = self._offsets[0][1]
        applied = math.ceil((written + air - t0) / self.T - 1e-9)
        delay = max(0, applied - self.pose_lead - tick)
        self.histogram[delay] = self.histogram.get(delay, 0) + 1
        self._recent.append(delay)
        return delay

    def act_tick(self, written: float, air: float) -> Optional[int]:
        """Return the robot tick a frame written at ``written`` [s] acts at (None: no offset)."""
        if not self._offsets:
            return None
        return math.ceil((written + air - self._offsets[0][1]) / self.T - 1e-9)

    def tick_time(self, tick: int) -> Optional[float]:
        """Return the time [s, our clock] of robot tick ``tick`` (None: no offset yet)."""
        if not self._offsets:
            return None
        return self._offsets[0][1] + int(tick) * self.T

    def tick_of(self, stamp_ns: int) -> Optional[int]:
        """Return the robot tick of the state stamped ``stamp_ns`` (None: not one of ours)."""
        return self._stamps.get(int(stamp_ns))

    def offered(self, delay: int) -> None:
        """Take the delay a command would have had at the first cycle after it came."""
        self._earliest.append(max(0, int(delay)))
        self._target = None

    def applied(self, state_tick: int, written: float, air: float) -> Optional[int]:
        """
        Take the first frame carrying the command answering ``state_tick`` (when holding).

        :returns: its delay [samples], or None before the offset is known.
        """
        tick = self.act_tick(written, air)
        if tick is None:
            return None
        delay = max(0, tick - self.pose_lead - int(state_tick))
        self.histogram[delay] = self.histogram.get(delay, 0) + 1
        self._recent.append(delay)
        return delay

    # -- what it tells ---------------------------------------------------------------------
    @property
    def target(self) -> Optional[int]:
        """Return the 90th percentile of the earliest delays (None before MIN_DELAYS)."""
        if self._target is None and len(self._earliest) >= MIN_DELAYS:
            self._target = histogram_summary(collections.Counter(self._earliest))['p90']
        return self._target

    def pose_time(self, tick: int) -> Optional[float]:
        """
        Return the time [s, our clock] of the pose the telemetry of ``tick`` carries.

        Tick ``tick``'s time on our clock, from the earliest reads (the offset), plus
        ``pose_lead`` periods; None before any telemetry frame.
        """
        if not self._offsets:
            return None
        return self._offsets[0][1] + (int(tick) + self.pose_lead) * self.T

    @property
    def recommended(self) -> Optional[int]:
        """
        Return the delay a controller with ``auto`` compensates [samples], or None.

        None before MIN_DELAYS were measured.  The 75th percentile of the recent delays;
        when holding (:attr:`holding`), the delay the commands are held to (the delays
        themselves never go below it, so they would only ratchet it up).
        """
        if self.holding is not None:
            return self.holding
        if len(self._recent) < MIN_DELAYS:
            return None
        return histogram_summary(collections.Counter(self._recent))['p75']

    def summary(self) -> Dict[str, Any]:
        """Return the distribution (:func:`histogram_summary`), ``auto`` and the counters."""
        out = histogram_summary(self.histogram)
        out['superseded'] = self.superseded
        out['unknown_stamps'] = self.unknown_stamps
        out['auto'] = self.recommended
        return out


#: The key of a link's /diagnostics status holding the delay a controller with
#: ``delay_samples: auto`` compensates (the median measured; -1 before any measurement).
AUTO_KEY = 'delay_auto'
#: ``delay_samples`` of the controller and the estimator that means: the link's measurement.
AUTO = -1


def link_status_values(summary: Dict[str, Any]) -> Dict[str, Any]:
    """Return a :meth:`LinkDelayMeter.summary` as /diagnostics values (``delay_*`` keys)."""
    return {'delay_' + key: (-1 if value is None else value)
            for key, value in summary.items()}


def auto_delay(statuses, namespace: str) -> Optional[int]:
    """
    Return the delay a link of ``namespace`` reports in ``statuses``, or None.

    :param statuses: (status name, {key: value text}) pairs of a /diagnostics array; the
        name is ``<node fqn>: <what>``, and a link is a node of the same namespace whose
        status has :data:`AUTO_KEY` with a value >= 0.
    :param namespace: the reader's namespace ('/' or '/robot1').
    """
    for name, values in statuses:
        if AUTO_KEY not in values:
            continue
        node = name.split(':', 1)[0].strip()
        space = node.rsplit('/', 1)[0] or '/'
        if space != (namespace or '/'):
            continue
        value = values[AUTO_KEY]
        if isinstance(value, str):
            try:
                value = int(value)
            except ValueError:
                continue
        if isinstance(value, bool) or not isinstance(value, int):
            continue
        if 0 <= value <= MAX_DELAY:
            return value
    return None
