"""
Robot mode: the standstill manoeuvre reaches every reachable goal in its stated time.

Issue 10: a parking pose with a 26.6 deg heading planned a 225 m, 55-minute excursion, and a
goal heading of 80 deg with theta_max 30 deg a 34-hour one.  Here goals with headings
across the allowed range are planned within :func:`manoeuvre_time_bound` and reached in
closed loop on the unicycle; a heading at or beyond theta_max is refused at once, and
``simulate`` says so in one warning line.
"""

import contextlib
import io
import json
import math

import numpy as np
import pytest
from t3mpc_ros.cli import simulate
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.mpc import (kinematic_residual, MANOEUVRE_SHARE, manoeuvre_time_bound,
                                RobotMPC, RobotMPCSettings, StandstillManoeuvre)
from t3mpc_ros.core.plants import make_plant, PlantSettings
import yaml

S = RobotMPCSettings()
HEADINGS = (-55.0, -40.0, -26.57, -10.0, 0.0, 10.0, 26.57, 40.0, 55.0, 59.5)


def _goal(heading_deg, lateral, x1=0.0):
    return np.array([x1, math.tan(math.radians(heading_deg)), lateral])


@pytest.mark.parametrize('heading', HEADINGS)
@pytest.mark.parametrize('lateral, x1', [(1.0, 0.0), (-0.3, 0.0), (0.5, 1.5), (-2.0, -1.0)])
def test_planned_manoeuvre_is_feasible_within_limits_and_the_stated_bound(heading, lateral,
                                                                          x1):
    start = np.array([0.0, 0.2, 0.0])
    goal = _goal(heading, lateral, x1)
    m = StandstillManoeuvre(start, goal, S)
    bound = manoeuvre_time_bound(start, goal, S)
    assert m.duration <= bound + 1e-9
    # The bound is linear in distance and offset: these goals, up to 3 m off their line,
    # take at most two minutes at 0.5 m/s whatever the heading (the old plan: 55 minutes
    # for a 1 m offset at 26.6 deg).
    assert bound < 120.0
    r, u = m.preview(-1, m.steps + 1)
    np.testing.assert_allclose(r[0], start, atol=1e-12)
    np.testing.assert_allclose(r[-1], goal, atol=1e-12)
    assert kinematic_residual(r, S.T) < 1e-3
    theta = np.arctan(r[:, 1])
    assert np.abs(theta).max() < math.radians(S.theta_max_deg)
    c = np.sqrt(1.0 + r[1:, 1] ** 2)
    assert np.abs(u[1:, 0] * c).max() <= MANOEUVRE_SHARE * S.v_max * (1 + 1e-6)
    assert np.abs(u[1:, 1] / c ** 2).max() <= MANOEUVRE_SHARE * S.omega_max * (1 + 1e-6)


@pytest.mark.parametrize('heading', [-55.0, 26.57])
def test_the_robot_reaches_the_goal_within_the_planned_time(heading):
    # The case is 26.57 deg: goal [0, 0.5, 1.0] from rest at the origin.
    goal = _goal(heading, 1.0)
    mpc = RobotMPC(S)
    plant = make_plant(PlantSettings(model='unicycle'))
    plan = StandstillManoeuvre(plant.chained_state, goal, S)
    ref = np.tile(goal, (S.horizon, 1))
    cmds, thetas = [], []
    for _ in range(plan.steps + 25):
        res = mpc.step(plant.chained_state, ref)
        plant.step(res.cmd)
        cmds.append(res.cmd)
        thetas.append(plant.state[2])
    error = plant.chained_state - goal
    print('heading {} deg: excursion {:.3f} m, {:.1f} s (bound {:.1f} s), final error {}'.format(
        heading, abs(plan.x1e), plan.duration, manoeuvre_time_bound(np.zeros(3), goal, S),
        error))
    assert mpc.counters.manoeuvres == 1 and not res.manoeuvre
    assert np.abs(error).max() < 0.01
    assert np.abs(np.array(cmds)[-1]).max() < 1e-2
    assert np.abs(thetas).max() <= math.radians(S.theta_max_deg)


@pytest.mark.parametrize('heading, theta_max', [(80.0, 30.0), (30.0, 30.0), (-61.0, 60.0)])
def test_an_unreachable_heading_is_refused_at_once(heading, theta_max):
    s = RobotMPCSettings(theta_max_deg=theta_max)
    mpc = RobotMPC(s)
    goal = np.tile(_goal(heading, 1.0), (s.horizon, 1))
    res = mpc.step(np.zeros(3), goal)
    assert res.standstill_condition and res.unreachable_goal and not res.manoeuvre
    assert res.goal_heading_deg == pytest.approx(heading)
    # No manoeuvre is ever planned; the MPC alone tracks what it can within its limits.
    plant = make_plant(PlantSettings(model='unicycle'))
    for _ in range(100):
        res = mpc.step(plant.chained_state, goal)
        plant.step(res.cmd)
        assert not res.manoeuvre and abs(res.cmd[0]) <= s.v_max
    assert mpc.counters.manoeuvres == 0 and mpc.counters.unreachable_goal >= 1
    with pytest.raises(ValueError, match='beyond theta_max_deg'):
        StandstillManoeuvre(np.zeros(3), goal[0], s)
    reachable = RobotMPC(s).step(np.zeros(3), np.tile(_goal(0.9 * theta_max, 1.0),
                                                      (s.horizon, 1)))
    assert reachable.manoeuvre and not reachable.unreachable_goal


def test_simulate_warns_of_a_refused_goal_in_one_line(tmp_path):
    # Issue 10: a goal heading of 80 deg with theta_max 30 deg: the robot never moved and
    # simulate said nothing.  Now one warning line names the heading (exit 0: the run did
    # what it could); a reachable parking pose (26.6 deg) is not warned about.
    paths = []
    for name, heading, theta_max in (('refused', 80.0, 30.0), ('parking', 26.57, 60.0)):
        data = load_scenario_mapping('robot_feasible')
        data.update(name=name, reference={'kind': 'constant',
                                          'constant_value': _goal(heading, 1.0).tolist()})
        data['plant'] = dict(data['plant'], model='unicycle', x0=[0.0, 0.0, 0.0])
        # At the robot MPC's default tolerance: robot_feasible's own 1e-6 is not reached
        # within max_iter on a goal no manoeuvre can end at (every step a fallback).
        data['robot_mpc'] = dict(data.get('robot_mpc') or {}, theta_max_deg=theta_max,
                                 eps_abs=1.0e-4, eps_rel=1.0e-4)
        paths.append(tmp_path / (name + '.yaml'))
        paths[-1].write_text(yaml.safe_dump(data))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = simulate.main([str(p) for p in paths] + ['--duration', '3', '--no-plots',
                                                        '--out', str(tmp_path / 'out')])
    assert code == 0
    refused = json.loads((tmp_path / 'out' / 'refused' / 'result.json').read_text())
    steps = refused['refused_goals']['steps']
    assert steps >= 1 and refused['refused_goals'] == {
        'steps': steps, 'heading_deg': pytest.approx(80.0), 'theta_max_deg': 30.0}
    assert err.getvalue().splitlines() == [
        'simulate: warning: refused: standstill goal refused in {} steps: its heading 80.0 '
        'deg is beyond robot_mpc.theta_max_deg = 30 deg, so no manoeuvre can end there; the '
        'robot does not drive to it'.format(steps)]
    parking = json.loads((tmp_path / 'out' / 'parking' / 'result.json').read_text())
    assert parking['refused_goals']['steps'] == 0
