"""Input delay (issue 23): the delay line, the link's measurement, the compensated MPC."""

import copy
import dataclasses
import math

import numpy as np
import pytest

from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.delay import (auto_delay, histogram_summary, InputDelay, link_status_values,
                                  LinkDelayMeter)
from t3mpc_ros.core.mpc import RobotMPC, RobotMPCSettings
from t3mpc_ros.core.plants import make_plant, PlantSettings
from t3mpc_ros.core.scenario import ClosedLoop, metrics, scenario_from_mapping
from t3mpc_ros.core.settings import SettingsError

T = 0.02


# ----------------------------------------------------------------------------- delay line
def test_no_delay_passes_the_command_itself():
    line = InputDelay()
    u = np.array([0.3, -0.1])
    assert line(u) is u
    assert not line.active


def test_a_fixed_delay_applies_the_command_of_d_samples_before():
    line = InputDelay(delay=2)
    out = [line(np.array([float(k) + 1.0, 0.5])).tolist() for k in range(6)]
    assert out == [[0.0, 0.0], [0.0, 0.0], [1.0, 0.5], [2.0, 0.5], [3.0, 0.5], [4.0, 0.5]]
    assert line.histogram == {2: 4}


def test_jitter_is_seeded_in_order_and_within_its_range():
    def run(seed):
        line = InputDelay(delay=1, jitter=2, seed=seed)
        return [float(line(np.array([float(k), 0.0]))[0]) for k in range(400)], line

    a, line = run(7)
    b, _ = run(7)
    c, _ = run(8)
    assert a == b and a != c
    # In order: the applied command index never goes back.
    assert all(x <= y for x, y in zip(a, a[1:]))
    assert set(line.histogram) <= {1, 2, 3} and len(line.histogram) == 3
    # Some commands were overtaken within their sample and never acted.
    assert line.never_applied > 0
    assert sum(line.histogram.values()) + line.never_applied <= 400


@pytest.mark.parametrize('field, value', [('input_delay', -1), ('input_delay', 51),
                                          ('input_delay_jitter', 1.5),
                                          ('input_delay_seed', True)])
def test_bad_delay_settings_name_the_field(field, value):
    with pytest.raises(SettingsError, match=field):
        PlantSettings(**{field: value})


def test_the_plant_integrates_the_delayed_input_and_reports_it():
    plant = make_plant(PlantSettings(model='unicycle', input_delay=1))
    first = plant.step([0.5, 0.0])
    second = plant.step([0.1, 0.0])
    assert first.applied.tolist() == [0.0, 0.0]
    assert second.applied.tolist() == [0.5, 0.0]
    assert plant.state[0] == pytest.approx(0.5 * T)


# ------------------------------------------------------------------------- link meter
def _link(delay_ticks_after_state, latency=0.005, air_cmd=0.0156, telemetry_air=0.0125,
          commands=200, t0=100.0, meter=None, first=0):
    """
    Feed a synthetic link: robot tick n at t0 + n T, its telemetry read after its air time.

    Each read comes 0 .. latency after it (the bridge's poll period: the earliest reads
    place the ticks).

    Each state's command is written so that it arrives (written + air_cmd) 5 ms after the
    tick time t0 + (n + delay_ticks_after_state) T - T, i.e. acts at tick n + delay_ticks.
    """
    meter = meter or LinkDelayMeter(T, telemetry_air)
    for n in range(first, first + commands):
        arrival = t0 + n * T + telemetry_air + latency * 0.5 * (1.0 + math.sin(n))
        meter.telemetry(n, arrival)
        meter.state(10 ** 9 + n, n)
        meter.command(10 ** 9 + n)
        acts = n + delay_ticks_after_state
        meter.sent(t0 + (acts - 1) * T + 0.005 - air_cmd, air_cmd)
    return meter


@pytest.mark.parametrize('ticks', [2, 3, 4])
def test_the_meter_finds_the_delay_of_a_regular_link(ticks):
    meter = _link(ticks)
    # The emulator's telemetry of tick n carries the pose after tick n's step (pose_lead 1).
    assert set(meter.histogram) == {ticks - 1}
    assert meter.recommended == ticks - 1
    summary = meter.summary()
    assert summary['count'] == 200 and summary['min'] == summary['max'] == ticks - 1


def test_auto_is_the_upper_quartile_of_the_recent_delays():
    # A start-up answered late (the graph waiting for its inputs), then the steady link.
    meter = _link(7, commands=150)
    assert meter.recommended == 6
    _link(3, commands=260, meter=meter, first=150)
    summary = meter.summary()
    assert summary['auto'] == meter.recommended == 2
    assert summary['histogram'] == '2:260 6:150' and summary['max'] == 6


def test_the_meter_counts_what_it_cannot_pair():
    meter = LinkDelayMeter(T, 0.0125)
    meter.command(12345)                      # no state with that stamp: a watchdog stop
    assert meter.unknown_stamps == 1
    meter.telemetry(0, 1.0)
    meter.state(1, 0)
    meter.state(2, 1)
    meter.command(1)
    meter.command(2)                          # the first one never went out
    assert meter.superseded == 1
    assert meter.sent(1.03, 0.015) is not None
    assert meter.sent(1.05, 0.015) is None    # a frame repeating the newest command
    assert meter.summary()['count'] == 1


def test_a_new_clock_keeps_the_distribution():
    meter = _link(2, commands=20)
    meter.new_clock()
    assert meter.sent(5.0, 0.015) is None     # no offset known after the reconnection
    assert meter.summary()['count'] == 20


def test_the_meter_places_ticks_targets_and_measures_held_commands():
    meter = LinkDelayMeter(T, 0.0125, pose_lead=1, window=50)
    assert meter.act_tick(0.0, 0.0) is None and meter.tick_time(3) is None
    assert meter.target is None
    for n in range(60):      # reads 0..2 ms late: the earliest place the ticks
        meter.telemetry(n, 100.0 + n * T + 0.0125 + 0.001 * (n % 3))
    assert meter.tick_time(10) == pytest.approx(100.0 + 10 * T)
    # A frame acts at the first tick at or after its end.
    assert meter.act_tick(100.0 + 10 * T - 0.0166, 0.0156) == 10
    assert meter.act_tick(100.0 + 10 * T - 0.0146, 0.0156) == 11
    for delay in [1] * 85 + [2] * 15:
        meter.offered(delay)
    assert meter.target == 2                      # the 90th percentile
    assert meter.recommended is None              # no command measured yet
    meter.holding = meter.target
    assert meter.recommended == 2                 # what the commands are held to
    # Held: the command answering tick 5, written to reach the robot before tick 8.
    assert meter.applied(5, 100.0 + 8 * T - 0.02, 0.0156) == 8 - 1 - 5
    assert meter.histogram == {2: 1}


def test_histogram_summary():
    assert histogram_summary({}) == {'count': 0, 'min': None, 'median': None, 'p75': None,
                                     'p90': None, 'max': None, 'mean': None, 'histogram': ''}
    s = histogram_summary({1: 10, 2: 80, 4: 10})
    assert (s['min'], s['median'], s['p75'], s['p90'], s['max']) == (1, 2, 2, 2, 4)
    assert histogram_summary({2: 70, 3: 30})['p75'] == 3
    assert s['mean'] == pytest.approx(2.1)
    assert s['histogram'] == '1:10 2:80 4:10'


def test_auto_reads_the_link_of_its_own_namespace():
    meter = _link(3, commands=10)
    # Fewer than MIN_DELAYS measured: no recommendation yet (-1 on /diagnostics).
    assert link_status_values(meter.summary())['delay_auto'] == -1
    _link(3, commands=50, meter=meter, first=10)
    values = link_status_values(meter.summary())
    assert values['delay_auto'] == 2 and values['delay_median'] == 2
    statuses = [('/robot2/serial_bridge: link', {'delay_auto': 5}),
                ('/robot1/controller: mpc', {'delay_auto': True, 'delay_samples': 1}),
                ('/robot1/serial_bridge: link', dict(values))]
    assert auto_delay(statuses, '/robot1') == 2
    assert auto_delay(statuses, '/robot3') is None
    assert auto_delay([('/serial_bridge: link', {'delay_auto': -1})], '/') is None
    assert auto_delay([('/serial_bridge: link', {'delay_auto': '3'})], '/') == 3


# ---------------------------------------------------------------- the compensated MPC
def _feasible_preview(k, n, speed=0.3, steer=0.4):
    t = (k + 1 + np.arange(n)) * T
    return np.stack([speed * t, steer * np.sin(0.5 * t), speed * t * 0.1], axis=1)


def test_the_prediction_is_the_unicycle_over_the_commands_in_flight():
    plant = make_plant(PlantSettings(model='unicycle', input_delay=3, x0=(0.0, 0.0, 0.2)))
    mpc = RobotMPC(RobotMPCSettings(), delay_samples=3)
    errors = []
    predicted = {}
    for k in range(60):
        z = plant.chained_state
        if k in predicted:
            errors.append(float(np.max(np.abs(predicted[k] - z))))
        predicted[k + 3] = mpc.predict_delayed(z)
        step = mpc.step(z, _feasible_preview(k + 3, mpc.N))
        plant.step(step.cmd)
    assert len(errors) == 57 and max(errors) < 1e-12


def test_zero_delay_is_the_plain_controller():
    a, b = RobotMPC(RobotMPCSettings()), RobotMPC(RobotMPCSettings(), delay_samples=0)
    for k in range(20):
        z = np.array([0.01 * k, 0.05, 0.002 * k])
        ra, rb = a.step(z, _feasible_preview(k, a.N)), b.step(z, _feasible_preview(k, b.N))
        assert ra.cmd.tolist() == rb.cmd.tolist()
    assert b.predict_delayed(np.array([1.0, 0.2, 3.0])).tolist() == [1.0, 0.2, 3.0]


def test_set_delay_keeps_the_newest_commands_in_flight():
    mpc = RobotMPC(RobotMPCSettings(), delay_samples=1)
    for k in range(5):
        mpc.step(np.array([0.0, 0.0, 0.0]), _feasible_preview(k, mpc.N))
    newest = mpc.cmd_prev
    mpc.set_delay(3)
    assert list(mpc._inflight)[-1] == newest and len(mpc._inflight) == 3
    with pytest.raises(ValueError, match='delay_samples'):
        mpc.set_delay(-1)
    with pytest.raises(ValueError, match='delay_samples'):
        RobotMPC(RobotMPCSettings(), delay_samples=2.0)


def test_a_scenario_rejects_a_bad_delay():
    data = load_scenario_mapping('robot_perturbed')
    with pytest.raises(SettingsError, match='delay_samples'):
        scenario_from_mapping(dict(data, delay_samples=-2), 'x')
    chained = load_scenario_mapping('chaotic')
    chained = dict(chained, delay_samples=1, plant=dict(chained['plant'], model='chained'))
    with pytest.raises(SettingsError, match='needs plant.model: paper'):
        scenario_from_mapping(chained, 'x')


def _run(name, plant_delay, compensated, eps=None, **gaps):
    data = copy.deepcopy(load_scenario_mapping(name))
    data['plant']['input_delay'] = plant_delay
    data['delay_samples'] = compensated
    if eps is not None:
        data.setdefault('robot_mpc', {}).update(eps_abs=eps, eps_rel=eps)
    scenario = scenario_from_mapping(data, name)
    loop = ClosedLoop(scenario, **gaps)
    trace = loop.run()
    assert loop.ok, loop.stop_reason
    # A robot whose commands act D samples late cannot start before t = D T: after
    # settling means settle_time + D T here (the same 2 s of the undelayed run's motion).
    shifted = dataclasses.replace(scenario, settle_time=scenario.settle_time + plant_delay * T)
    result = metrics(shifted, trace)
    return np.array(result['rmse_after_settle']), result['fallbacks']


# robot_feasible's errors after settling are 1e-4 .. 1e-3, the size of OSQP's stopping
# tolerance (1e-4): at it, its x2 moved between 0.001 and 0.009 from one run to another
# whatever the delay (measured: 1e-5 made the undelayed run worse, 0.0019 against 0.0010).
# Solved to 1e-6 the numbers measure the controller, not where OSQP stopped.
@pytest.mark.parametrize('name, eps', [('robot_feasible', 1e-6), ('robot_perturbed', None),
                                       ('robot_chaotic', None)])
def test_a_two_sample_delay_compensated_is_within_1_2_of_none(name, eps):
    plain, plain_fallbacks = _run(name, 0, 0, eps)
    compensated, fallbacks = _run(name, 2, 2, eps)
    uncompensated, _ = _run(name, 2, 0, eps)
    ratio = compensated / plain
    print('{}: undelayed {}, compensated {} (x {}), uncompensated {} (x {})'.format(
        name, np.round(plain, 5).tolist(), np.round(compensated, 5).tolist(),
        np.round(ratio, 2).tolist(), np.round(uncompensated, 5).tolist(),
        np.round(uncompensated / plain, 2).tolist()))
    assert (ratio <= 1.2).all(), ratio
    assert fallbacks == plain_fallbacks == 0
    # The contrast: without the compensation the same delay costs more than 1.2 x.
    assert (uncompensated / plain).max() > 1.2


def test_paper_mode_compensates_a_delay_on_the_three_input_plant():
    """
    Predict over the commands in flight with fhat frozen: x1 and x2 as undelayed.

    x3 (fhat + u3, the estimate held over the 2 samples) doubled: 0.0067 against 0.0032
    (measured); without the compensation the loop barely holds x3 (6.7, x 2000).
    """
    plain, _ = _run('chaotic', 0, 0)
    compensated, fallbacks = _run('chaotic', 2, 2)
    uncompensated, _ = _run('chaotic', 2, 0)
    ratio = compensated / plain
    assert (ratio[:2] <= 1.2).all() and ratio[2] <= 2.5, ratio
    assert fallbacks == 0
    assert uncompensated[2] / plain[2] > 100.0


# --------------------------------------------------------------- samples without a state
def _planned(delay=0):
    mpc = RobotMPC(RobotMPCSettings(), delay)
    for k in range(5):
        step = mpc.step(np.array([0.0, 0.0, 0.0]), _feasible_preview(k, mpc.N),
                        None, (0.0, np.zeros(3)))
    return mpc, step


def test_the_planned_next_move_is_the_plans_second_and_changes_nothing():
    mpc, step = _planned()
    before = (mpc.cmd_prev, mpc.u_prev.copy(), mpc.counters.steps)
    move = mpc.planned_next()
    assert (mpc.cmd_prev, mpc.counters.steps) == (before[0], before[2])
    assert np.array_equal(mpc.u_prev, before[1])
    x2 = step.predicted_x[1][1]
    c0 = math.sqrt(1.0 + x2 * x2)
    u1, u2 = step.predicted_u[1]
    # The limits of a first move (the heading guard) may move it, by little here.
    assert move == pytest.approx([c0 * u1, u2 / (c0 * c0)], abs=1e-4)
    s = mpc.settings
    assert abs(move[0] - mpc.cmd_prev[0]) <= s.a_max * s.T + 1e-12
    assert abs(move[1] - mpc.cmd_prev[1]) <= s.alpha_max * s.T + 1e-12


def test_hold_records_the_sample_in_flight_and_checks_its_command():
    mpc, _ = _planned(delay=2)
    move = mpc.planned_next()
    mpc.hold(move)
    assert mpc.cmd_prev == tuple(move) and list(mpc._inflight)[-1] == tuple(move)
    mpc.hold()
    assert list(mpc._inflight) == [tuple(move), tuple(move)]
    with pytest.raises(ValueError, match='hold: cmd'):
        mpc.hold([math.nan, 0.0])
    fresh = RobotMPC(RobotMPCSettings())
    assert fresh.planned_next().tolist() == [0.0, 0.0]      # no plan: the last command


def test_a_bad_state_gap_period_is_refused_naming_it():
    scenario = scenario_from_mapping(load_scenario_mapping('robot_feasible'), 'robot_feasible')
    for value in (1, -1, 2.5, True):
        with pytest.raises(ValueError, match='state_gap_period'):
            ClosedLoop(scenario, state_gap_period=value)
    with pytest.raises(ValueError, match='gap_fill'):
        ClosedLoop(scenario, state_gap_period=10, gap_fill='zero')


# Every tenth sample without a state, as the radio's SEAL ticks, with the 2-sample delay
# compensated: the plan's next move for that sample keeps the robot within 1.35 x of the
# loop with a state at every sample and no delay; the robot holding its last command over
# it (what the radio did before) does not.  Measured (25 s): robot_perturbed 1.30 / 1.02 /
# 1.20 x planned, 1.25 / 1.02 / 1.18 x when the controller is given the true state at the
# gap (what the plan cannot know: the rest is the estimator, which learns from neither
# sample beside the gap), held 1.25 / 1.03 / 1.94 x; robot_chaotic 1.01 / 1.01 / 0.99 x
# planned, held 1.46 / 1.05 / 0.93 x.
@pytest.mark.parametrize('name', ['robot_perturbed', 'robot_chaotic'])
def test_a_sample_without_a_state_is_driven_with_the_plans_next_move(name):
    plain, _ = _run(name, 0, 0)
    planned, fallbacks = _run(name, 2, 2, state_gap_period=10)
    held, _ = _run(name, 2, 2, state_gap_period=10, gap_fill='hold')
    print('{}: plain {}, gaps planned {} (x {}), held {} (x {})'.format(
        name, np.round(plain, 5).tolist(), np.round(planned, 5).tolist(),
        np.round(planned / plain, 2).tolist(), np.round(held, 5).tolist(),
        np.round(held / plain, 2).tolist()))
    assert (planned / plain <= 1.35).all(), planned / plain
    assert fallbacks == 0
    assert (held / plain).max() > (planned / plain).max() + 0.15
