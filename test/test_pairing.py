"""
The one sample pairing (core.pairing) and the running figures (core.run_metrics), without ROS.

bringup's monitors and ``report`` both feed :class:`RealtimePairing` / :class:`LockstepPairing`
and hand the samples to :class:`RunMetrics`.  These tests check that the running figures are
those of the full-sample computation (``metrics`` of the Trace of every sample) to the last
bit, that what the pairing and the figures keep does not grow with the number of samples,
and that the real-time pairing does not depend on the order in which the messages of a
sample arrive (the monitor and the recorder receive them in different orders).
"""

import json
import math

import numpy as np
import pytest
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.pairing import LockstepPairing, RealtimePairing, WINDOW
from t3mpc_ros.core.run_metrics import RunMetrics
from t3mpc_ros.core.scenario import metrics, scenario_from_mapping, trace_from_samples

SCENARIOS = ('chaotic', 'robot_feasible', 'robot_perturbed')   # paper, chained, unicycle
NOT_RECORDED = ('compute_median_us', 'compute_p99_us', 'statuses', 'fallbacks')
BASE = 1_798_074_292_000_000_000        # a wall-clock stamp [ns]


def _scenario(name, duration=None):
    mapping = load_scenario_mapping(name)
    if duration is not None:
        mapping['duration'] = duration
    return scenario_from_mapping(mapping, name)


def _full(scenario, trace):
    """Return ``metrics`` of a trace without what a recorded run does not carry."""
    out = metrics(scenario, trace)
    for key in NOT_RECORDED:
        out.pop(key)
    return out


def _same(a, b) -> bool:
    """Equal to the last bit (NaN equal to NaN), as result.json would hold them."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _lockstep_values(rng, k):
    z = rng.normal(0.0, 0.3, 3)
    z[1] *= 0.3             # headings well inside a unicycle's theta_limit
    return {'state': z, 'reference': z + rng.normal(0.0, 0.05, 3),
            'control': rng.normal(0.0, 0.5, 3), 'estimate': float(rng.normal()),
            'truth': float(rng.normal())}


@pytest.mark.parametrize('name', SCENARIOS)
def test_running_figures_equal_the_full_sample_computation(name):
    """Lockstep: the old path (every sample in tables, trace_from_samples, metrics)."""
    scenario = _scenario(name)
    rng = np.random.default_rng(1)
    tables = {key: {} for key in ('state', 'reference', 'control', 'estimate', 'truth')}
    pairing, run = LockstepPairing(), RunMetrics(scenario)
    count = scenario.steps + 7          # the nodes answer the final state too
    for k in range(count):
        values = _lockstep_values(rng, k)
        for key in ('truth', 'control', 'state', 'estimate', 'reference'):
            tables[key][k] = values[key]
            pairing.add(key, k, values[key])
        for sample in pairing.take():
            run.add(sample)
    assert pairing.count == count and run.count == scenario.steps
    want = _full(scenario, trace_from_samples(scenario, tables, count))
    assert _same(run.result(), want)


def _realtime_messages(scenario, rng, states, late_ns=9_000_000):
    """
    Return a real-time run's messages as (arrival [ns], kind, stamp or t, value), in order.

    States every T with jitter (two skipped: a late tick the plant caught up), each with a
    control stamped like it (3 % a watchdog stop stamped with the controller's time), an
    estimate and a truth with the applied input; the reference on its own grid, the
    preview giving t_0 = 1.3 s; every message up to ``late_ns`` after its state.
    """
    period = int(round(scenario.plant.T * 1e9))
    t0 = BASE + 1_300_000_000
    out = []
    for i in range(states + 60):
        stamp = BASE + 7_000_000 + i * period
        out.append((stamp + 200_000, 'reference', stamp, rng.normal(0.0, 0.3, 3)))
        if stamp >= t0:
            out.append((stamp + 300_000, 'preview', round((stamp - t0) / period),
                        stamp * 1e-9))
    for i in range(states):
        if i in (120, 121):
            continue
        stamp = BASE + i * period + int(rng.integers(-200_000, 200_000))
        z = rng.normal(0.0, 0.3, 3)
        z[1] *= 0.3
        out.append((stamp + 100_000, 'state', stamp, z))
        answered = rng.random() > 0.03
        out.append((stamp + int(rng.integers(1_000_000, late_ns)), 'control',
                    stamp if answered else stamp + 3_700_000, rng.normal(0.0, 0.5, 3)))
        out.append((stamp + int(rng.integers(1_000_000, late_ns)), 'estimate', stamp * 1e-9,
                    float(rng.normal())))
        out.append((stamp + int(rng.integers(200_000, late_ns)), 'truth', stamp * 1e-9,
                    (float(rng.normal()), rng.normal(0.0, 0.5, 3))))
    out.sort(key=lambda message: message[0])
    return out


def _add(pairing, message):
    """Give one message of :func:`_realtime_messages` to a RealtimePairing."""
    _, kind, key, value = message
    if kind == 'truth':
        pairing.add_truth(key, value[0], value[1])
    else:
        {'state': pairing.add_state, 'control': pairing.add_control,
         'reference': pairing.add_reference, 'preview': pairing.add_preview,
         'estimate': pairing.add_estimate}[kind](key, value)


def _feed(pairing, run, messages):
    for message in messages:
        _add(pairing, message)
        for sample in pairing.take():
            run.add(sample)
    for sample in pairing.finish():
        run.add(sample)


@pytest.mark.parametrize('name', SCENARIOS)
def test_real_time_running_figures_equal_metrics_of_the_trace(name):
    """Sample -1, late ticks (gaps) and missed commands included."""
    scenario = _scenario(name)
    messages = _realtime_messages(scenario, np.random.default_rng(2), scenario.steps + 150)
    kept = RunMetrics(scenario, keep_trace=True)
    running = RunMetrics(scenario)
    unicycle = scenario.plant.model == 'unicycle'
    _feed(RealtimePairing(scenario.plant.T, unicycle), kept, messages)
    _feed(RealtimePairing(scenario.plant.T, unicycle), running, messages)
    assert running.trace is None and running.count == scenario.steps
    assert kept.trace.u_before is not None                  # sample -1 was paired
    assert 3 in kept.trace.gaps                             # the caught-up tick
    assert 0 < running.missed < 0.1 * scenario.steps
    assert _same(running.result(), _full(scenario, kept.trace))
    assert _same(kept.result(), running.result())


def test_the_real_time_pairing_does_not_depend_on_arrival_order():
    """
    The monitor and the recorder receive a sample's messages in different orders.

    Shuffled within windows of a few samples (messages of different topics overtaking each
    other), the samples are the same: each is closed once everything it pairs is in.
    """
    scenario = _scenario('robot_perturbed')
    rng = np.random.default_rng(3)
    messages = _realtime_messages(scenario, rng, scenario.steps + 80)
    shuffled = []
    for start in range(0, len(messages), 12):
        block = messages[start:start + 12]
        # One writer per topic: keep each topic's own order, mix the topics.
        order = rng.permutation(len(block))
        by_kind = {}
        for message in block:
            by_kind.setdefault(message[1], []).append(message)
        kinds = [block[i][1] for i in order]
        shuffled += [by_kind[kind].pop(0) for kind in kinds]
    assert shuffled != messages
    results = []
    for stream in (messages, shuffled):
        run = RunMetrics(scenario)
        _feed(RealtimePairing(scenario.plant.T, True), run, stream)
        results.append(run.result())
    assert _same(*results)


def test_a_message_later_than_the_window_counts_as_lost():
    scenario = _scenario('chaotic')
    messages = _realtime_messages(scenario, np.random.default_rng(4), 300)
    pairing = RealtimePairing(scenario.plant.T, False)
    run = RunMetrics(scenario, keep_trace=True)
    # Hold back every estimate: each sample closes WINDOW states later, with the estimate
    # before it (the first ones: 0).
    _feed(pairing, run, [m for m in messages if m[1] != 'estimate'])
    assert run.count > 200 and set(run.trace.fhat) == {0.0}


def test_what_pairing_and_figures_keep_does_not_grow_with_the_run():
    """
    Count-based: the messages held after 2,000 and after 20,000 samples are as many.

    (bringup's monitor used to keep every sample: 150 MiB per hour of a lockstep soak.)
    """
    scenario = _scenario('chaotic', duration=1000.0)       # 50,000 steps
    rng = np.random.default_rng(5)
    pairing, run = LockstepPairing(), RunMetrics(scenario)
    held = {}
    for k in range(20_000):
        values = _lockstep_values(rng, k)
        # The command of sample k comes with the state of k + 1 (as the plant waits for it).
        for key in ('state', 'reference', 'estimate', 'truth'):
            pairing.add(key, k + 1, values[key])
        pairing.add('control', k, values['control'])
        if k == 0:
            for key in ('state', 'reference', 'estimate', 'truth'):
                pairing.add(key, 0, values[key])
        for sample in pairing.take():
            run.add(sample)
        if k + 1 in (2_000, 20_000):
            held[k + 1] = pairing.retained()
    assert held[2_000] == held[20_000] == 4 and run.count == 20_000
    assert run.trace is None
    messages = _realtime_messages(scenario, rng, 20_000)
    pairing = RealtimePairing(scenario.plant.T, False)
    run = RunMetrics(scenario)
    most = {}
    # Up to the last state (the references that come after it wait for a state to pair).
    last = max(i for i, message in enumerate(messages) if message[1] == 'state')
    for index, message in enumerate(messages[:last + 1]):
        _add(pairing, message)
        for sample in pairing.take():
            run.add(sample)
        part = 'start' if index < len(messages) // 10 else 'rest'
        most[part] = max(most.get(part, 0), pairing.retained())
    # Before t_0 is known: at most WINDOW states, their four kinds of message and the
    # references around them; then the states in flight (up to WINDOW behind one whose
    # command never came), their messages and references.
    assert most['start'] <= 7 * WINDOW and most['rest'] <= 7 * WINDOW, most
    assert pairing.count > 19_000 and run.trace is None


def test_a_stopping_sample_ends_the_figures_there():
    """As simulate stops: sample j >= 1 beyond divergence_error is not taken."""
    scenario = _scenario('chaotic')
    pairing, run = LockstepPairing(), RunMetrics(scenario)
    for k in range(20):
        z = np.zeros(3) if k != 9 else np.array([math.nan, 0.0, 0.0])
        for key, value in (('state', z), ('reference', np.zeros(3)),
                           ('control', np.zeros(3)), ('estimate', 0.0), ('truth', 0.0)):
            pairing.add(key, k, value)
        for sample in pairing.take():
            run.add(sample)
    assert run.count == 9 and run.stopped[:2] == (9, 'diverged')
    assert run.result()['steps'] == 9
