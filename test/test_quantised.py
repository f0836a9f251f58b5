"""
The estimator's view of a rounded pose (core.quantised, issue 23).

The radio sends the pose in 1 mm / 1 mrad steps, and one-sample differences of it put up
to 0.05 into every identification target; the estimator learns instead from the state the
rounded pose allows, predicted over the inputs applied.
"""

import copy
import dataclasses
import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.time import Time
from ros_helpers import executor, probe, ros_context, spin_until, spun  # noqa: F401
from std_msgs.msg import Float64MultiArray
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.delay import AUTO_KEY
from t3mpc_ros.core.mpc.chained import chained_step
from t3mpc_ros.core.plants import unicycle_to_chained
from t3mpc_ros.core.quantised import quantised_pose, QuantisedState
from t3mpc_ros.core.scenario import ClosedLoop, metrics, scenario_from_mapping
from t3mpc_ros.link.wire import TLM_POS_SCALE, TLM_RESOLUTION, TLM_THETA_SCALE
from t3mpc_ros.nodes.common import QOS_DATA
from t3mpc_ros.nodes.estimator import EstimatorNode

T = 0.02
Q = 0.001


def _drive(samples, u=(0.3, 0.4), z0=(0.0, 0.1, 0.0)):
    """Return the exact chained states of the inputs u held, and their rounded poses."""
    filt = QuantisedState(0.0, T)
    true = [np.array(z0, float)]
    for _ in range(samples):
        true.append(filt.predict(true[-1], [u]))
    measured = [unicycle_to_chained(quantised_pose((z[0], z[2], math.atan(z[1])), Q))
                for z in true]
    return true, measured


def test_the_wire_quantum_is_the_same_for_position_and_heading():
    assert TLM_POS_SCALE == TLM_THETA_SCALE and TLM_RESOLUTION == 1.0 / TLM_POS_SCALE


def test_a_right_prediction_removes_the_rounding_and_stays_in_the_box():
    true, measured = _drive(200)
    filt = QuantisedState(Q, T)
    estimates = [filt.update(measured[0], ())]
    for z in measured[1:]:
        estimates.append(filt.update(z, [(0.3, 0.4)]))
        low, high = filt.box(z)
        assert (estimates[-1] >= low - 1e-15).all() and (estimates[-1] <= high + 1e-15).all()
    raw = np.abs(np.diff(np.array(measured)[:, 2]) / T - 0.3 * 0.5 * (
        np.array(measured)[:-1, 1] + np.array(measured)[1:, 1]))
    est = np.array(estimates)
    kept = np.abs(np.diff(est[:, 2]) / T - 0.3 * 0.5 * (est[:-1, 1] + est[1:, 1]))
    # The targets F + d (= 0 here) from the rounded states against those from the estimate.
    assert raw.mean() > 0.01 and kept.mean() < 0.05 * raw.mean(), (raw.mean(), kept.mean())
    # With the prediction right, the estimate is never further from the truth than half a
    # quantum (the first measurement's error, cut at each clip), and on average nearer
    # than the rounded states.
    error = np.abs(est - np.array(true))
    rounding = np.abs(np.array(measured) - np.array(true))
    assert error[:, [0, 2]].max() <= Q / 2 + 1e-12
    assert (error[20:].mean(axis=0) < 0.5 * rounding[20:].mean(axis=0)).all(), (
        error[20:].mean(axis=0), rounding[20:].mean(axis=0))
    assert filt.measured == 200 and filt.clipped < 60


def test_an_unknown_drift_follows_the_measurement_and_loses_nothing():
    # A drift of y the prediction does not know (6 mm per sample, as robot_perturbed's
    # F + d): the estimate sits at the box's edge, and the mean target over the run is the
    # drift to within q / (N T).
    filt = QuantisedState(Q, T)
    drift = 0.3
    z = np.array([0.0, 0.0, 0.0])
    estimates = []
    for k in range(100):
        pose = quantised_pose((z[0], z[2], math.atan(z[1])), Q)
        estimates.append(filt.update(unicycle_to_chained(pose), [(0.5, 0.0)] if k else ()))
        z = z + T * np.array([0.5, 0.0, drift])
    est = np.array(estimates)
    mean_target = (est[-1, 2] - est[0, 2]) / (99 * T)
    assert abs(mean_target - drift) <= Q / (99 * T) + 1e-12
    assert filt.clipped >= 90


def test_a_sample_without_a_state_is_predicted_and_bad_values_restart_it():
    filt = QuantisedState(Q, T)
    assert filt.update(None, ()) is None
    first = filt.update([0.0, 0.0, 0.0], ())
    assert first.tolist() == [0.0, 0.0, 0.0]
    predicted = filt.update(None, [(0.5, 0.0)])
    assert predicted.tolist() == pytest.approx([0.01, 0.0, 0.0])
    after = filt.update([0.02, 0.0, 0.0], [(0.5, 0.0)])
    assert after.tolist() == pytest.approx([0.02, 0.0, 0.0])
    # A non-finite input: the measurement as it is (nothing is predicted from it).
    assert filt.update([0.5, 0.1, 0.2], [(math.nan, 0.0)]).tolist() == [0.5, 0.1, 0.2]
    # A non-finite measurement is returned and forgets the estimate: the next finite one
    # starts it again (it never sticks at NaN).
    assert np.isnan(filt.update([math.nan, 0.0, 0.2], [(0.5, 0.0)])[0])
    assert filt.update([0.6, 0.0, 0.2], [(0.5, 0.0)]).tolist() == [0.6, 0.0, 0.2]
    assert filt.update([0.61, 0.0, 0.2], [(0.5, 0.0)]).tolist() == pytest.approx(
        [0.61, 0.0, 0.2])
    # Within q/2 of a right angle tan(theta) has no bound on that side (the box stays
    # ordered; the chained map refuses such headings long before).
    low, high = filt.box([0.0, math.tan(0.5 * math.pi - 0.0002), 0.0])
    assert (low <= high).all() and high[1] == math.inf
    # No resolution: a pass-through.
    plain = QuantisedState(0.0, T)
    plain.update([0.0, 0.0, 0.0], ())
    assert plain.update([0.3, 0.0, 0.0], [(0.5, 0.0)]).tolist() == [0.3, 0.0, 0.0]


@pytest.mark.parametrize('field, value', [('resolution', -0.001), ('resolution', math.inf),
                                          ('T', 0.0), ('T', True)])
def test_bad_settings_name_the_field(field, value):
    kwargs = {'resolution': Q, 'T': T}
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        QuantisedState(**kwargs)


def _loop(name, delay, resolution, gaps, filter_states=True):
    data = copy.deepcopy(load_scenario_mapping(name))
    data['plant']['input_delay'] = data['delay_samples'] = delay
    data['duration'] = 14.0
    scenario = scenario_from_mapping(data, name)
    loop = ClosedLoop(scenario, state_gap_period=gaps, state_resolution=resolution,
                      filter_states=filter_states)
    trace = loop.run()
    assert loop.ok, loop.stop_reason
    shifted = dataclasses.replace(scenario, settle_time=scenario.settle_time + delay * T)
    return np.array(metrics(shifted, trace)['rmse_after_settle']), loop


def test_robot_feasible_as_over_the_radio_is_within_0_003_of_lockstep_offline():
    """
    The radio's three costs offline: rounded poses, a 2-sample delay, a SEAL every 10.

    robot_feasible (F = d = 0, OSQP at 1e-6) learns nothing from what the rounded pose
    allows; from the rounded states themselves its x2 was 0.0081 against 0.0007 (20 s).
    """
    plain, _ = _loop('robot_feasible', 0, 0.0, 0)
    radio, loop = _loop('robot_feasible', 2, Q, 10)
    rounded, _ = _loop('robot_feasible', 2, Q, 10, filter_states=False)
    assert (radio - plain <= 0.003).all(), (plain, radio, rounded)
    assert loop.quantised.measured > 500
    assert (rounded - plain).max() > 0.003


def test_a_pose_the_rounding_cannot_take_is_passed_on_as_it_is():
    # A non-finite pose (a diverged plant): the loop reads the state as it is, so the run
    # stops as it does without the rounding (diverged), never with an exception.
    scenario = scenario_from_mapping(load_scenario_mapping('robot_feasible'), 'x')
    loop = ClosedLoop(scenario, state_resolution=Q)
    assert loop._state().tolist() == [0.0, 0.0, 0.1]         # x0 = (0, 0.1, 0) rounded
    loop.plant._x = (math.nan, 0.0, 0.0)
    assert np.isnan(loop._state()[0])


def test_a_resolution_needs_a_unicycle():
    scenario = scenario_from_mapping(load_scenario_mapping('chaotic'), 'chaotic')
    with pytest.raises(ValueError, match='state_resolution'):
        ClosedLoop(scenario, state_resolution=Q)


# -- the estimator node ------------------------------------------------------------------------

@pytest.fixture
def estimators(ros_context, executor):  # noqa: F811
    """Yield a maker of spun estimator nodes; destroy them after the test."""
    with spun(executor) as add:
        yield lambda **overrides: add(EstimatorNode(
            context=ros_context, parameter_overrides=[
                Parameter(k, value=v) for k, v in dict(plant_model='unicycle',
                                                       **overrides).items()]))


def _feed(probe, executor, nodes, states, inputs, skip=(), start=None, first=0):  # noqa
    """
    Publish states stamped T apart (``skip`` left out) and the commands answering them.

    Sample k (from ``first``) is stamped ``start`` + k T (default: now); returns ``start``.
    """
    state_pub = probe.create_publisher(Vector3Stamped, 'state', QOS_DATA)
    control_pub = probe.create_publisher(Vector3Stamped, 'control', QOS_DATA)
    estimates = []
    probe.create_subscription(Float64MultiArray, 'estimate', estimates.append, QOS_DATA)
    assert spin_until(executor, lambda: all(
        n.count_publishers('state') >= 1 and n.count_publishers('control') >= 1
        for n in nodes) and state_pub.get_subscription_count() >= len(nodes))
    start = probe.get_clock().now().nanoseconds if start is None else start
    before = [len(n._answers) for n in nodes]
    sent = 0
    for k, (z, u) in enumerate(zip(states, inputs), start=first):
        if k in skip:
            continue
        stamp = Time(nanoseconds=start + k * int(T * 1e9)).to_msg()
        for publisher, values in ((state_pub, z), (control_pub, (u[0], u[1], 0.0))):
            msg = Vector3Stamped()
            msg.header.stamp = stamp
            msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in values)
            publisher.publish(msg)
            if publisher is state_pub:
                sent += 1
                assert spin_until(executor, lambda: len(estimates) >= sent * len(nodes))
        assert spin_until(executor, lambda: all(len(n._answers) >= min(b + sent, 50)
                                                for n, b in zip(nodes, before)))
    return start


def _drive_delayed(commands, delay, skip, z0=(0.0, 0.1, 0.0)):
    """
    Return the rounded states of a robot whose input over [k, k + 1] is the command of k - D.

    At rest before the first; a command that was never sent (its state was skipped) leaves
    the one before it acting, as a robot holds its last command.
    """
    z, acting, measured = np.array(z0, float), (0.0, 0.0), []
    for k in range(len(commands)):
        measured.append(unicycle_to_chained(quantised_pose(
            (z[0], z[2], math.atan(z[1])), Q)))
        if k - delay >= 0 and k - delay not in skip:
            acting = commands[k - delay]
        z = chained_step(z, acting, T)
    return measured


def test_the_node_learns_from_the_state_the_rounded_pose_allows(
        estimators, executor, probe):  # noqa: F811
    # Two estimators side by side, fed the same rounded states of a robot with F + d = 0
    # driven one sample late by commands that change every sample: the one told the
    # resolution, pairing each sample with the command that acted over it (across the
    # sample without a state, and the one after it whose command never came), sees
    # targets 20 x smaller.  A shift by one command would leave it targets of 0.01-0.1.
    commands = [(0.3 + 0.1 * math.sin(k / 2.0), 0.4 * math.cos(k / 3.0)) for k in range(80)]
    measured = _drive_delayed(commands, 1, skip=(40,))
    rounded = estimators(delay_samples=1)
    allowed = estimators(delay_samples=1, state_resolution=Q)
    start = _feed(probe, executor, [rounded, allowed], measured, commands, skip=(40,))
    assert allowed.quantised.measured == len(measured) - 2
    # Across the gap after state 39: the first input as given, the second the command
    # answering state 39 (D = 1), at the heading where it acted.
    first = np.array([9.0, 9.0])
    across = allowed._inputs_over(start + 39 * int(T * 1e9), 2 * T, first)
    assert across[0] is first and len(across) == 2
    assert across[1] == pytest.approx(commands[39], abs=0.01)
    assert abs(across[1][0] - commands[38][0]) > 0.03
    assert allowed.skipped_updates == rounded.skipped_updates == 1
    # Not learnt from: [0, 1] (at rest, no command answered a state before 0) and [41, 42]
    # (driven by the command of 39, the one of 40 never came).
    assert allowed.unpaired_updates == rounded.unpaired_updates == 2
    assert np.mean(allowed.errors) < 0.05 * np.mean(rounded.errors), (
        np.mean(allowed.errors), np.mean(rounded.errors))


def _link_status(delay: int) -> DiagnosticArray:
    array = DiagnosticArray()
    status = DiagnosticStatus(name='/serial_bridge: link')
    status.values = [KeyValue(key=AUTO_KEY, value=str(delay))]
    array.status = [status]
    return array


def test_auto_learns_nothing_before_the_links_delay_nor_just_after_it_changes(
        estimators, executor, probe):  # noqa: F811
    node = estimators(delay_samples=-1)
    _, measured = _drive(29)            # 30 states
    inputs = [(0.3, 0.4)] * len(measured)
    start = _feed(probe, executor, [node], measured[:10], inputs[:10])
    assert node.estimator.n_updates == 0 and node.unpaired_updates == 9
    diagnostics = probe.create_publisher(DiagnosticArray, '/diagnostics', 10)
    assert spin_until(executor, lambda: node.count_publishers('/diagnostics') >= 1)
    diagnostics.publish(_link_status(1))
    assert spin_until(executor, lambda: node.delay == 1)
    _feed(probe, executor, [node], measured[10:], inputs[10:], start=start, first=10)
    # The first D + 1 = 2 states after the delay came are not learnt from, though the
    # commands that acted over their samples are known (they answered states 8 and 9).
    assert node.estimator.n_updates + node.estimator.n_rejected == 18
    assert node.unpaired_updates == 11
