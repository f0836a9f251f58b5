"""
The secret patrol (docs/patrol.md): the observer without the key, and the keyed horizon.

The observer tests reproduce issue 24's measurement (today's keyed reference: predicted
for at least a minute from 2 s of exact observations) and the bound of the keyed horizon
(the same observer, exact and noisy observations, never beyond H + key_blend).
"""

import dataclasses
import json

import numpy as np
import pytest

from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.patrol_observer import (horizon_table, measure, ObserverSettings,
                                            patrol_routes, RouteModel, window_ends)
from t3mpc_ros.core.references import (ATTRACTOR_CENTRE, ATTRACTOR_RANGES, make_reference,
                                       MAX_KICK, Reference, ReferenceSettings, segment_kick,
                                       smoothstep)
import t3mpc_ros.core.references.reference as references
from t3mpc_ros.core.scenario import scenario_from_mapping
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.offline.patrol import tracking_rows

KEY = b'patrol-test-key-0123456789'


def _reference(name):
    return scenario_from_mapping(load_scenario_mapping(name), name).reference


def _plain(settings):
    return dataclasses.replace(settings, key_horizon=0.0)


# -- the keyed horizon in the reference ---------------------------------------------------
def test_segment_kick_is_keyed_in_range_and_keeps_x14_inside():
    kicks = [segment_kick(KEY, 'p', j, 0.0, 25.0) for j in range(1, 200)]
    assert all(25.0 <= abs(k) <= 50.0 for k in kicks)
    assert max(abs(k) for k in kicks) > 45.0 and min(abs(k) for k in kicks) < 30.0
    assert 60 < sum(k > 0 for k in kicks) < 140              # both signs, keyed
    assert segment_kick(KEY, 'p', 5, 0.0) == segment_kick(bytearray(KEY), 'p', 5, 0.0)
    assert segment_kick(KEY, 'p', 5, 0.0) != segment_kick(KEY, 'q', 5, 0.0)
    assert segment_kick(KEY, 'p', 5, 0.0) != segment_kick(KEY + b'!', 'p', 5, 0.0)
    x_lo, x_hi = ATTRACTOR_RANGES[3]
    for x14 in (x_lo, -50.0, 0.0, 50.0, x_hi):
        for j in range(1, 50):
            assert x_lo <= x14 + segment_kick(KEY, 'p', j, x14, MAX_KICK) <= x_hi
    with pytest.raises(ValueError, match='low = 41'):
        segment_kick(KEY, 'p', 1, 0.0, 41.0)
    with pytest.raises(ValueError, match='segment = 0'):
        segment_kick(KEY, 'p', 0, 0.0)
    with pytest.raises(ValueError, match='key'):
        segment_kick(b'', 'p', 1, 0.0)


def test_smoothstep_is_a_c2_blend():
    tau = np.linspace(0.0, 1.0, 10001)
    w = smoothstep(tau)
    assert w[0] == 0.0 and w[-1] == 1.0 and np.all(np.diff(w) >= 0.0)
    d1 = np.gradient(w, tau)
    d2 = np.gradient(d1, tau)
    assert abs(d1[0]) < 1e-3 and abs(d1[-1]) < 1e-3
    assert abs(d2[1]) < 1e-2 and abs(d2[-2]) < 1e-2
    assert smoothstep(-1.0) == 0.0 and smoothstep(2.0) == 1.0


def test_keyed_horizon_needs_a_key_and_valid_times():
    with pytest.raises(ValueError, match='key_horizon = 3.0 needs a key'):
        Reference(ReferenceSettings(key_horizon=3.0))
    with pytest.raises(SettingsError, match='key_horizon'):
        ReferenceSettings(key_horizon=0.5, key_blend=1.0)
    with pytest.raises(SettingsError, match='key_blend'):
        ReferenceSettings(key_horizon=3.0, key_blend=0.0)
    ref = Reference(ReferenceSettings(key_horizon=3.0, key_blend=1.0), key=KEY, patrol_id='a')
    assert (ref.segment_samples, ref.blend_samples) == (150, 50)
    with pytest.raises(SettingsError, match='key_kick'):
        ReferenceSettings(key_horizon=3.0, key_kick=45.0)
    assert ref.name == 'chaotic/hyperchaotic/keyed/horizon'


def test_keyed_horizon_route_is_the_keyed_route_until_the_first_reseed():
    settings = _reference('chaotic_keyed')
    n = 4 * 150
    keyed = make_reference(settings, key=KEY, patrol_id='a').preview(0, n)
    plain = make_reference(_plain(settings), key=KEY, patrol_id='a').preview(0, n)
    # preview(0, n) is r[1..n]: r[k] equal for k <= 150 (the blend starts with w = 0).
    np.testing.assert_array_equal(keyed[:150], plain[:150])
    assert np.max(np.linalg.norm(keyed[150:] - plain[150:], axis=1)) > 0.5


def test_a_segment_key_changes_only_the_route_after_its_reseed(monkeypatch):
    settings = _reference('chaotic_keyed')
    n = 6 * 150
    before = make_reference(settings, key=KEY, patrol_id='a').preview(0, n)
    original = references.segment_kick

    def other_from_3(key, patrol_id, segment, x14, low, attempt):
        kick = original(key, patrol_id, segment, x14, low, attempt)
        return kick if segment < 3 else -kick

    monkeypatch.setattr(references, 'segment_kick', other_from_3)
    after = make_reference(settings, key=KEY, patrol_id='a').preview(0, n)
    np.testing.assert_array_equal(after[:450], before[:450])
    assert np.max(np.linalg.norm(after[450:] - before[450:], axis=1)) > 0.5


@pytest.mark.parametrize('name', ['chaotic_keyed', 'robot_chaotic_keyed'])
def test_every_reseed_moves_the_route_by_key_spread_within_the_blend(name, monkeypatch):
    settings = _reference(name)
    ref = make_reference(settings, key=KEY, patrol_id='a')
    n_seg, n_blend = ref.segment_samples, ref.blend_samples
    segments = 12
    route = ref.preview(0, (segments + 1) * n_seg)
    original = references.segment_kick
    reached = 0
    for j in range(1, segments + 1):
        def none_at_j(key, patrol_id, segment, x14, low, attempt, j=j):
            return 0.0 if segment == j else original(key, patrol_id, segment, x14, low,
                                                     attempt)
        monkeypatch.setattr(references, 'segment_kick', none_at_j)
        without = make_reference(settings, key=KEY, patrol_id='a').preview(
            0, (segments + 1) * n_seg)
        k = j * n_seg - 1                          # preview row of r[k_j]
        np.testing.assert_array_equal(without[:k + 1], route[:k + 1])
        moved = np.linalg.norm(route[k:k + n_blend + 1] - without[k:k + n_blend + 1], axis=1)
        # Measured over 390 re-seeds (docs/patrol.md): all reach key_spread in paper mode;
        # in robot mode (a 3.3 x slower orbit) 7 % took the farthest of 16 candidates.
        assert moved.max() >= 0.5 * settings.key_spread, (name, j, moved.max())
        reached += moved.max() >= settings.key_spread
    assert reached >= segments - (0 if name == 'chaotic_keyed' else 2)


def test_keyed_horizon_preview_is_exact_across_chunks_and_eviction():
    settings = _reference('chaotic_keyed')
    ref = make_reference(settings, key=KEY, patrol_id='a')
    k = references.CHUNK - 7                            # a window across a chunk boundary
    window = ref.preview(k, 40)
    np.testing.assert_array_equal(window, np.array([ref.value(k + i) for i in range(1, 41)]))
    far = (references.CACHED_CHUNKS + 2) * references.CHUNK + 3
    late = ref.preview(far, 20)
    np.testing.assert_array_equal(ref.preview(k, 40), window)          # regenerated
    fresh = make_reference(settings, key=KEY, patrol_id='a')
    np.testing.assert_array_equal(fresh.preview(far, 20), late)


@pytest.mark.parametrize('name', ['chaotic_keyed', 'robot_chaotic_keyed'])
def test_keyed_horizon_stays_smooth_in_the_workspace_and_as_fast(name):
    settings = _reference(name)
    n = 5000                                           # 100 s, 33 re-seeds per patrol
    keyed, plain = [], []
    for i in range(4):
        keyed.append(make_reference(settings, key=KEY, patrol_id=str(i)).preview(0, n))
        plain.append(make_reference(_plain(settings), key=KEY, patrol_id=str(i)).preview(0, n))
    keyed, plain = np.concatenate(keyed), np.concatenate(plain)
    T = settings.T
    # Workspace: the attractor's ranges mapped to the outputs, plus 10 % of their width.
    gain = np.array(settings.amplitude)
    centre = np.array(ATTRACTOR_CENTRE)[:3]
    lo = gain * (np.array([r[0] for r in ATTRACTOR_RANGES[:3]]) - centre)
    hi = gain * (np.array([r[1] for r in ATTRACTOR_RANGES[:3]]) - centre)
    margin = 0.1 * (hi - lo)
    assert np.all(keyed.min(axis=0) > lo - margin) and np.all(keyed.max(axis=0) < hi + margin)
    # Rates and accelerations near those of the plain chaotic reference (docs/patrol.md,
    # 8 patrols: |r'| p99 up to 1.11 x, peaks up to 1.43 x; |r''| p99 up to 1.18 x, peaks
    # up to 1.69 x): the blend is C2, so a re-seed makes no jump (a 0.3 m step would make
    # |r''| 750 m/s^2, 80 x the peaks).
    for order, p99_ratio, peak_ratio in ((1, 1.55, 1.6), (2, 1.7, 1.8)):
        rk = np.abs(np.diff(keyed, order, axis=0)) / T ** order
        rp = np.abs(np.diff(plain, order, axis=0)) / T ** order
        assert np.all(np.percentile(rk, 99, axis=0) < p99_ratio * np.percentile(rp, 99, axis=0))
        assert np.all(rk.max(axis=0) < peak_ratio * rp.max(axis=0))


@pytest.mark.parametrize('name', ['chaotic_keyed', 'robot_chaotic_keyed'])
def test_keyed_horizon_tracks_within_1_2_of_the_keyed_initial_condition(name):
    """
    Issue 24: tracking after settling within 1.2 x of today's reference, no added fallbacks.

    The offline closed loop (deterministic) on the first 8 of patrol_security's 20 tracking
    keys, medians over the keys; measured ratios 0.90 / 0.90 / 1.07 (paper) and 1.15 / 1.05 /
    0.86 (robot); over all 20 keys docs/patrol.md.
    """
    scenario = scenario_from_mapping(load_scenario_mapping(name), name)
    plain, keyed = tracking_rows(name, scenario, 8, 0, jobs=2)
    assert (plain['form'], keyed['form']) == ('initial condition keyed', 'keyed horizon')
    ratio = np.array(keyed['median_after_settle']) / np.array(plain['median_after_settle'])
    assert np.all(ratio <= 1.2), ratio
    assert keyed['fallbacks'] <= plain['fallbacks']


def test_tracking_rows_are_the_same_on_worker_processes():
    scenario = scenario_from_mapping(load_scenario_mapping('chaotic_keyed'), 'chaotic_keyed')
    short = dataclasses.replace(scenario, duration=3.0)
    alone = tracking_rows('chaotic_keyed', short, 2, 0)
    assert tracking_rows('chaotic_keyed', short, 2, 0, jobs=2) == alone
    assert len(alone[0]['per_key_after_settle']) == 2
    assert alone[0]['per_key_after_settle'] != alone[1]['per_key_after_settle']


# -- the observer -----------------------------------------------------------------------
def test_route_model_reproduces_the_reference_exactly():
    settings = _reference('chaotic_keyed')
    ref = make_reference(settings, key=KEY, patrol_id='a')
    truth = np.vstack((ref.value(0)[None, :], ref.preview(0, 399)))
    model = RouteModel(settings)
    # The fitted model run from a state the reference passed through, with the true kicks.
    x = np.array(ref._checkpoints[0][0])[None, :]
    events = model.events(0, 399)
    assert events == [150, 300]
    # Kicks as the reference applies them (x14 at the re-seed needs the old orbit's x14).
    states = [x[0]]
    for _ in range(150):
        states.append(model.step(states[-1][None, :])[0])
    # The re-seed's candidate rule is the reference's; the kick it took is public here.
    kick1 = ref._reseed(1, tuple(states[150]))[3] - states[150][3]
    run = model.run(x, np.array([[kick1, 0.0]]), 0, 300, events[:1])
    np.testing.assert_allclose(run[:, 0], truth[:300], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match='channels'):
        RouteModel(ReferenceSettings(channels=(0, 1, 3)))


def test_observer_predicts_todays_keyed_patrol_for_a_minute():
    """Issue 24: from 2 s of the exact reference, at least 60 s (measured: all > 65 s)."""
    settings = _plain(_reference('chaotic'))
    observer = ObserverSettings(window=2.0, sigma=0.0, max_horizon=65.0)
    k_end = 500
    routes = patrol_routes(settings, KEY, ['p0', 'p1', 'p2'], k_end + 3300)
    result = measure(settings, observer, routes, k_end)
    assert np.all(result['horizon'] >= 60.0), result


@pytest.mark.parametrize('name', ['chaotic_keyed', 'robot_chaotic_keyed'])
def test_keyed_horizon_bounds_the_observer_for_every_noise_level(name):
    settings = _reference(name)
    bound = settings.key_horizon + settings.key_blend
    observer = ObserverSettings(window=2.0, max_horizon=20.0)
    rows = horizon_table(settings, observer, KEY, patrols=3, sigmas=(0.0, 0.01), phases=3)
    for row in rows:
        assert row['bound'] == pytest.approx(bound)
        assert row['max'] <= bound and row['exceed'] == 0, row
        assert row['censored'] == 0
    # Not vacuous: with exact observations the observer follows the route up to the next
    # re-seed (a window ending one sample after a re-seed predicts most of a segment).
    assert rows[0]['max'] > settings.key_horizon - 0.5
    # ... and the same observer on the same patrols without the keyed horizon goes far past it.
    plain = horizon_table(_plain(settings), observer, KEY, patrols=3, sigmas=(0.0,), phases=1)
    assert plain[0]['min'] > 3 * bound


def test_window_ends_follow_the_segments():
    settings = _reference('chaotic_keyed')
    assert window_ends(settings, 10.0, 3) == [601, 651, 701]
    with pytest.raises(ValueError, match='phases'):
        window_ends(settings, 10.0, 0)


def test_patrol_security_writes_table_json_and_plot(tmp_path):
    from t3mpc_ros.cli import patrol_security
    out = tmp_path / 'ps'
    code = patrol_security.main(['--out', str(out), '--scenarios', 'chaotic_keyed',
                                 '--patrols', '2', '--phases', '1', '--sigmas', '0', '0.01',
                                 '--max-horizon', '15'])
    assert code == 0
    result = json.loads((out / 'patrol_security.json').read_text())
    assert len(result['rows']) == 4              # two forms x two noise levels
    table = (out / 'table.md').read_text()
    assert 'keyed horizon' in table and 'initial condition keyed' in table
    assert (out / 'horizon.png').stat().st_size > 1000
    assert patrol_security.main(['--out', str(out), '--scenarios', 'chaotic']) == 2
    assert patrol_security.main(['--out', str(out), '--sigmas', '-1']) == 2
    assert patrol_security.main(['--out', str(out), '--tracking', '1', '--jobs', '0']) == 2


# -- simulate and bringup run the keyed-horizon patrol -----------------------------------
def test_simulate_runs_the_keyed_horizon_patrol_with_a_fresh_key(tmp_path, capsys):
    from t3mpc_ros.cli import simulate
    from t3mpc_ros.offline.simulate import patrol_key
    out = tmp_path / 'sim'
    code = simulate.main(['chaotic_keyed', 'robot_chaotic_keyed', '--duration', '4',
                          '--no-plots', '--out', str(out)])
    assert code == 0, capsys.readouterr().err
    for name in ('chaotic_keyed', 'robot_chaotic_keyed'):
        result = json.loads((out / name / 'result.json').read_text())
        assert result['completed'] and result['steps'] == 200 and result['fallbacks'] == 0
    # The key is fresh per run: the same command gives another route.
    a = make_reference(_reference('chaotic_keyed'),
                       key=patrol_key(scenario_from_mapping(
                           load_scenario_mapping('chaotic_keyed'), 'x'), None))
    b = make_reference(_reference('chaotic_keyed'),
                       key=patrol_key(scenario_from_mapping(
                           load_scenario_mapping('chaotic_keyed'), 'x'), None))
    assert np.max(np.abs(a.preview(0, 200) - b.preview(0, 200))) > 0.01
    # A given key is kept; a scenario without a keyed horizon gets none.
    keyed = scenario_from_mapping(load_scenario_mapping('chaotic_keyed'), 'x')
    assert patrol_key(keyed, b'given-key-0123456') == b'given-key-0123456'
    plain = scenario_from_mapping(load_scenario_mapping('chaotic'), 'x')
    assert patrol_key(plain, None) is None


def test_bringup_runs_the_keyed_horizon_patrol_as_the_offline_loop(tmp_path):
    """
    Lockstep bringup of chaotic_keyed equals the offline loop with its patrol key.

    4 s, over the first re-seed (at 3 s), with the fresh key bringup wrote, to 1e-9: the
    reference node holds the key, so the controller's preview is exact across the re-seed.
    """
    import subprocess
    import sys
    from ros_helpers import child_env
    from t3mpc_ros.core.scenario import ClosedLoop, metrics
    from t3mpc_ros.link import load_key
    out = tmp_path / 'bringup'
    proc = subprocess.run([sys.executable, '-m', 't3mpc_ros.cli.bringup', '--scenario',
                           'chaotic_keyed', '--duration', '4', '--out', str(out)],
                          env=child_env(), cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    key_file = out / 'patrol' / 'link.key'
    assert (key_file.stat().st_mode & 0o777) == 0o600
    params = (out / 'params' / 'root_reference.yaml').read_text()
    assert str(key_file.resolve()) in params and 'key_horizon: 3.0' in params
    got = json.loads((out / 'result.json').read_text())[0]
    data = load_scenario_mapping('chaotic_keyed')
    data['duration'] = 4.0
    scenario = scenario_from_mapping(data, 'chaotic_keyed')
    loop = ClosedLoop(scenario, key=load_key(str(key_file), None), patrol_id='/')
    want = metrics(scenario, loop.run())
    assert want['steps'] == got['steps'] == 200
    np.testing.assert_allclose(got['rmse'], want['rmse'], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got['rmse_after_settle'], want['rmse_after_settle'],
                               rtol=1e-9, atol=1e-12)
    # Another key gives another route (the run did use the patrol key).
    other = ClosedLoop(scenario, key=b'another-key-0123456', patrol_id='/')
    assert metrics(scenario, other.run())['rmse'] != want['rmse']
    # `simulate --key-file` reads the same file as the reference node does (hex, mode 600):
    # the same route offline (its raw bytes as the key gave another one).
    from t3mpc_ros.cli import simulate
    code = simulate.main(['chaotic_keyed', '--duration', '4', '--key-file', str(key_file),
                          '--patrol-id', '/', '--no-plots', '--out', str(tmp_path / 'sim')])
    assert code == 0
    offline = json.loads((tmp_path / 'sim' / 'chaotic_keyed' / 'result.json').read_text())
    np.testing.assert_allclose(offline['rmse'], got['rmse'], rtol=1e-9, atol=1e-12)
