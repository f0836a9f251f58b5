"""
bringup's real-time monitor measures the rates of the input the robot got, not of the commands.

The controller's watchdog stops are stamped with its own time (they answer no state), so
the command table never pairs them: a monitor that held the last answered command over them
saw the ramp down and the resumed control as one jump (a CI run: ``max_accel_violation``
2.0 for a_max = 1, three samples of the ramp in one).  The plant reports in ``truth`` the
input it integrated over each sample, and the trace is built from it.  These tests feed
the monitor's callbacks directly (no DDS), with a unicycle (robot_perturbed's plant) that
accelerates at a_max, is ramped down by two watchdog stops and then resumes at a_max.
"""

from types import SimpleNamespace

import numpy as np
import pytest
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.mpc import command_to_chained
from t3mpc_ros.core.scenario import robot_violations, scenario_from_mapping
from t3mpc_ros.graph.monitors import RealtimeMonitor
from t3mpc_ros.nodes.layouts import parse_truth, truth_message
from t3mpc_ros.nodes.messages import to_multiarray

T = 0.02
T0 = 100.0          # the patrol's t_0 [s]
X2 = 0.1            # tan(theta), held: the chained map is the same at every sample
OMEGA = 0.1


class _Node:
    """What RealtimeMonitor needs of a node: subscriptions it never uses here."""

    def create_subscription(self, *args):
        return None


def _stamp(t):
    ns = int(round(t * 1e9))
    return SimpleNamespace(sec=ns // 10 ** 9, nanosec=ns % 10 ** 9)


def _vector3(t, values):
    x, y, z = values
    return SimpleNamespace(header=SimpleNamespace(stamp=_stamp(t)),
                           vector=SimpleNamespace(x=x, y=y, z=z))


def _speeds():
    """(v applied over sample j for j = -1..10, the states whose command was a watchdog stop)."""
    rate = 1.0 * T                      # a_max T: robot_perturbed's a_max is 1 m/s^2
    v = [0.5 + rate * (j + 1) for j in range(5)]            # samples -1..3: speeding up
    v += [v[-1] - rate, v[-1] - 2 * rate]                     # 4, 5: the watchdog's ramp
    v += [v[-1] - rate * (i + 1) for i in range(5)]          # 6..10: the MPC slows on
    return v, {4, 5}


def _monitor(with_applied=True):
    mapping = load_scenario_mapping('robot_perturbed')
    scenario = scenario_from_mapping(mapping, 'robot_perturbed')
    assert scenario.plant.model == 'unicycle' and scenario.robot_mpc.a_max == 1.0
    monitor = RealtimeMonitor(_Node(), '', scenario, keep_trace=True)
    monitor._preview(SimpleNamespace(data=[1.0, T0 + T]))         # t_0 = T0
    speeds, stopped = _speeds()
    for j in range(-1, 11):
        t = T0 + j * T
        monitor._state(_vector3(t, (0.0, X2, 0.0)))
        v = speeds[j + 1]
        chained = command_to_chained(X2, (v, OMEGA))
        if j in stopped:            # a watchdog stop: stamped with the controller's time
            monitor._control(_vector3(t + 0.37 * T, (chained[0], chained[1], 0.0)))
        else:
            monitor._control(_vector3(t, (chained[0], chained[1], 0.0)))
        if with_applied and j >= 0:
            # truth of state j: the input integrated over sample j - 1.
            monitor._truth(truth_message(j, t, 0.0, (speeds[j], OMEGA, 0.0)))
    return scenario, monitor, speeds


def test_the_trace_has_the_inputs_the_robot_got():
    scenario, monitor, speeds = _monitor()
    monitor.finish()
    trace = monitor.run.trace
    assert len(trace.t) == 11                        # states 0..10 (10 is answered)
    assert monitor.missed == 2                       # the watchdog's two samples
    v = np.asarray(trace.u)[:, 0]
    # Samples 0..9 from the plant's report; sample 10 (no next state yet) from its command.
    np.testing.assert_allclose(v, speeds[1:], rtol=0, atol=1e-12)
    got = robot_violations(scenario, trace)
    assert got['max_accel_violation'] <= 1e-9, got
    assert got['max_alpha_violation'] <= 1e-9, got


def test_without_the_plant_report_the_watchdog_ramp_reads_as_one_jump():
    """The radio path (no truth): commands only, held over the stops (the old measure)."""
    scenario, monitor, speeds = _monitor(with_applied=False)
    monitor.finish()
    got = robot_violations(scenario, monitor.run.trace)
    # v held at sample 3's over 4 and 5, then sample 6's: three a_max T steps in one.
    assert got['max_accel_violation'] == pytest.approx(2.0, abs=1e-9)


def test_truth_of_the_one_value_layout_still_parses():
    """Bags recorded before the applied input was added carry F + d alone."""
    old = to_multiarray(np.array([1.5]), ('F_plus_d',), (7, 0.14))
    assert parse_truth(old) == (7, 0.14, 1.5, None)
    k, t, value, applied = parse_truth(truth_message(7, 0.14, 1.5, (0.25, -0.5)))
    assert (k, t, value) == (7, 0.14, 1.5) and applied.tolist() == [0.25, -0.5, 0.0]
    with pytest.raises(ValueError, match='size'):
        bad = to_multiarray(np.zeros(2), ('F_plus_d,applied1,applied2,applied3',), (7, 0.14))
        parse_truth(bad)


def test_rates_over_a_late_tick_are_taken_over_the_samples_it_caught_up():
    """
    A plant that caught up after a late tick published only the last state it integrated.

    States 0..4, then 7 (samples 5 and 6 integrated by the same tick), then 8..10; the
    robot sped up by a_max T over every sample.  The inputs reported with states 4 and 7 are
    three samples apart: over those three samples, not over one (a 3 a_max jump).
    """
    mapping = load_scenario_mapping('robot_perturbed')
    scenario = scenario_from_mapping(mapping, 'robot_perturbed')
    monitor = RealtimeMonitor(_Node(), '', scenario, keep_trace=True)
    monitor._preview(SimpleNamespace(data=[1.0, T0 + T]))
    published = [-1, 0, 1, 2, 3, 4, 7, 8, 9, 10]
    for j in published:
        t = T0 + j * T
        v = 0.5 + 0.02 * j                  # the input over the sample before state j
        monitor._state(_vector3(t, (0.0, X2, 0.0)))
        chained = command_to_chained(X2, (v + 0.02, OMEGA))
        monitor._control(_vector3(t, (chained[0], chained[1], 0.0)))
        monitor._truth(truth_message(j + 1, t, 0.0, (v, OMEGA, 0.0)))
    monitor.finish()
    trace = monitor.run.trace
    assert len(trace.t) == 9 and trace.gaps == [1, 1, 1, 1, 3, 1, 1, 1, 1]
    got = robot_violations(scenario, trace)
    assert got['max_accel_violation'] <= 1e-9, got
    trace.gaps = None                       # as if every entry were one sample apart
    assert robot_violations(scenario, trace)['max_accel_violation'] == pytest.approx(2.0)


def test_the_lockstep_monitor_keeps_running_figures_only():
    """
    The lockstep Monitor of bringup: the old full-sample figures, in storage that stays put.

    Fed through its own handlers (as bench/graph.py measures it): after 1,000 and after
    10,000 samples it holds as many messages (those of the sample in flight), and its figures
    equal ``metrics`` of the Trace of every sample fed (the old computation) bit for bit.
    """
    import json
    from t3mpc_ros.core.scenario import metrics, trace_from_samples
    from t3mpc_ros.graph.monitors import Monitor
    mapping = load_scenario_mapping('chaotic')
    mapping['duration'] = 200.0                         # 10,000 samples
    scenario = scenario_from_mapping(mapping, 'chaotic')
    monitor = Monitor(_Node(), '', scenario, subscribe_state=False)
    rng = np.random.default_rng(8)
    tables = {name: {} for name in ('state', 'reference', 'control', 'estimate', 'truth')}
    held = []
    for k in range(scenario.steps):
        for name in ('reference', 'state', 'control'):
            values = rng.normal(0.0, 0.3, 3)
            monitor._vector(name, _vector3(k * T, values))
            tables[name][k] = values
        for name in ('estimate', 'truth'):
            tables[name][k] = float(rng.normal())
            monitor._put(name, k, tables[name][k])
        if k + 1 in (1_000, 10_000):
            held.append(monitor.pairing.retained())
    assert held == [0, 0] and monitor.complete() == scenario.steps
    assert monitor.run.trace is None
    want = metrics(scenario, trace_from_samples(scenario, tables, scenario.steps))
    for key in ('compute_median_us', 'compute_p99_us', 'statuses', 'fallbacks'):
        want.pop(key)
    assert json.dumps(monitor.result(), sort_keys=True) == json.dumps(want, sort_keys=True)
