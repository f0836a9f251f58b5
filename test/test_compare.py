"""The `compare` command: equal tuning on training seeds, held-out evaluation, its files."""

import json
import math

import numpy as np
import pytest
from t3mpc_ros.cli import compare
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.core.scenario import scenario_from_mapping
from t3mpc_ros.offline.compare import evaluate, tune

ROW_KEYS = ('controller', 'scenario', 'seed', 'rmse_after_settle', 'max_abs_u',
            'max_bound_violation', 'compute_median_us')


def test_seeds_draw_initial_state_and_disturbance_reproducibly():
    data = load_scenario_mapping('constrained_pulse')
    a, b, again = (cmp.seeded_mapping(data, s) for s in (0, 1, 0))
    assert a == again and a != b
    assert a['plant']['x0'] != b['plant']['x0']
    assert a['plant']['d']['seed'] == 0 and b['plant']['d']['seed'] == 1
    offset = np.asarray(a['plant']['x0']) - np.asarray(data['plant']['x0'])
    assert np.all(np.abs(offset) <= 0.5)
    assert 0.1 <= a['plant']['d']['constant'] <= 0.3          # 0.2 times [0.5, 1.5]
    assert set(cmp.train_seeds(4)).isdisjoint(cmp.eval_seeds(50))


def test_candidates_are_the_box_centre_first_then_in_the_box():
    for name in ('chaotic', 'robot_feasible'):
        data = load_scenario_mapping(name)
        for controller in cmp.CONTROLLERS:
            cands = cmp.candidates(controller, name, data, 6)
            assert len(cands) == 6
            assert cands[0] == cmp.nominal(controller, data['model'])
            assert cands == cmp.candidates(controller, name, data, 6)   # deterministic
            space = cmp.search_space(controller, data['model'])
            for cand in cands[1:]:
                assert set(cand) == set(space)
                for key, (_, low, high) in space.items():
                    assert low <= cand[key] <= high
    # Every candidate builds valid settings (none is lost to a settings error).
    for name in cmp.SCENARIOS:
        data = load_scenario_mapping(name)
        for controller in cmp.CONTROLLERS:
            for cand in cmp.candidates(controller, name, data, 30):
                scenario = scenario_from_mapping(cmp.configure(controller, data, cand), name)
                if controller.startswith('smc'):
                    assert cmp.smc_settings(controller, scenario, cand).rho <= 1.0 + 1e-12
    # The same box gives the same candidates (common random numbers), another box others.
    data = load_scenario_mapping('chaotic')
    t3, it2, t1, none, smc1, smc2 = (cmp.candidates(c, 'chaotic', data, 6) for c in (
        'mpc-t3', 'mpc-it2', 'mpc-t1', 'mpc-none', 'smc-t1', 'smc-it2'))
    assert t3 == it2 == t1 and smc1 == smc2
    assert t3[1] != cmp.candidates('mpc-t3', 'unconstrained', data, 6)[1]
    assert none[1]['r_ratio'] != t3[1]['r_ratio']
    # Every controller gets the same budget; the estimator-free MPCs have no forgetting.
    assert 'forgetting' not in cmp.search_space('mpc-oracle', 'paper')
    assert cmp.select([3.0, 1.0, math.inf, 1.0]) == 1
    assert cmp.tuning_cost([{'completed': True, 'rmse_after_settle': [1.0, 2.0, 3.0]},
                            {'completed': True, 'rmse_after_settle': [0.0, 0.0, 2.0]}]) == 4.0
    assert cmp.tuning_cost([{'completed': False, 'rmse_after_settle': [0.0] * 3}]) == math.inf


def test_the_starting_candidate_depends_only_on_the_box():
    # Candidate 0 is the centre of each parameter's range, computed by hand here ...
    assert cmp.centre({'a': ('log', 0.01, 1.0), 'b': ('lin', 0.95, 0.999)}) == {
        'a': pytest.approx(0.1), 'b': pytest.approx(0.9745)}
    for controller in cmp.CONTROLLERS:
        for model in ('paper', 'robot'):
            start = cmp.nominal(controller, model)
            for key, (kind, low, high) in cmp.search_space(controller, model).items():
                mid = math.sqrt(low * high) if kind == 'log' else 0.5 * (low + high)
                assert start[key] == pytest.approx(mid, rel=1e-12), (controller, key)
    # ... and a scenario file's weights and forgetting factor change neither candidate 0 nor
    # the controller it configures: only the plant, reference and limits come from the file.
    for name in cmp.SCENARIOS:
        data = load_scenario_mapping(name)
        edited = json.loads(json.dumps(data))
        edited['rls'] = {'forgetting': 0.9}
        if data['model'] == 'paper':
            edited['mpc'] = dict(edited['mpc'], q_weights=[1.0, 5.0, 9.0],
                                 r_weights=[3.0, 2.0, 1.0], r2_weights=[0.5, 0.5, 0.5])
        else:
            edited['robot_mpc'] = dict(edited['robot_mpc'], q_weights=[7.0, 7.0, 7.0],
                                       terminal_weights=[1.0, 1.0, 1.0], r_du=[5.0, 5.0],
                                       r_u=[1.0, 1.0])
        for controller in cmp.CONTROLLERS:
            first = cmp.candidates(controller, name, data, 3)
            assert cmp.candidates(controller, name, edited, 3) == first
            a = scenario_from_mapping(cmp.configure(controller, data, first[0]), name)
            b = scenario_from_mapping(cmp.configure(controller, edited, first[0]), name)
            settings = a.mpc if data['model'] == 'paper' else a.robot_mpc
            other = b.mpc if data['model'] == 'paper' else b.robot_mpc
            if controller.startswith('mpc'):
                assert settings == other, (controller, name)
            if controller not in ('mpc-none', 'mpc-oracle'):
                assert cmp.configure(controller, edited, first[0])['rls']['forgetting'] == \
                    pytest.approx(0.9745)


def test_tuning_sees_only_training_seeds_and_evaluation_uses_the_winner():
    # A fake runner scores each job by a function of its parameters, so the winner is known;
    # the evaluation must then run that winner, and only on the held-out seeds.
    names = ('chaotic', 'robot_feasible')
    scenarios = {name: load_scenario_mapping(name) for name in names}
    seen = []

    def fake(jobs, workers):
        seen.extend(jobs)
        return [{'seed': job['seed'], 'completed': True, 'controller': job['controller'],
                 'rmse_after_settle': [sum(job['params'].values()), 0.0, 0.0]}
                for job in jobs]

    train, held_out = cmp.train_seeds(2), cmp.eval_seeds(3)
    tuning = tune(scenarios, 4, train, 8.0, 1, runner=fake)
    assert {job['seed'] for job in seen} == set(train)
    assert len(seen) == len(scenarios) * len(cmp.CONTROLLERS) * 4 * 2
    for key, result in tuning.items():
        costs = [c['cost'] for c in result['candidates']]
        assert result['chosen'] == int(np.argmin(costs))
        assert result['candidates'][0]['seeds'] == train
    seen.clear()
    evaluate(scenarios, tuning, held_out, None, 1, runner=fake)
    assert {job['seed'] for job in seen} == set(held_out)
    for job in seen:
        name = next(n for n, d in scenarios.items() if d is job['data'])
        assert job['params'] == tuning['{}/{}'.format(job['controller'], name)]['params']


def test_compare_quick_covers_every_controller_and_scenario(tmp_path):
    # --budget 1 (the nominal candidates, no training runs) keeps the test small; the
    # tuning itself is covered above.
    assert compare.main(['--quick', '--budget', '1', '--out', str(tmp_path)]) == 0
    result = json.loads((tmp_path / 'compare.json').read_text())
    rows = result['rows']
    cells = {(r['controller'], r['scenario']) for r in rows}
    assert cells == {(c, s) for c in cmp.CONTROLLERS for s in cmp.SCENARIOS}
    assert len(rows) == len(cells)                               # one seed in quick mode
    assert not any('error' in row for row in rows)
    for row in rows:
        for key in ROW_KEYS:
            assert row[key] is not None, (row['controller'], row['scenario'], key)
        assert len(row['rmse_after_settle']) == 3
        assert all(math.isfinite(v) for v in row['rmse_after_settle'])
        assert row['seed'] in result['settings']['eval_seeds']
        assert row['max_bound_violation'] <= 1e-9
    assert set(result['tuning']) == {'{}/{}'.format(c, s) for c in cmp.CONTROLLERS
                                     for s in cmp.SCENARIOS}
    table = (tmp_path / 'table.md').read_text()
    for token in cmp.CONTROLLERS + cmp.SCENARIOS + ('1.3157', '0.2107', '0.0791'):
        assert token in table
    for name in ['fig{}'.format(n) for n in range(4, 11)] + ['comparison']:
        assert (tmp_path / 'figures').joinpath(result['figures'][name]).is_file()
    # --render rebuilds the same table from compare.json alone.
    (tmp_path / 'table.md').unlink()
    assert compare.main(['--render', '--out', str(tmp_path)]) == 0
    assert (tmp_path / 'table.md').read_text() == table
    assert compare.main(['--render', '--out', str(tmp_path / 'nothing')]) == 2


@pytest.mark.parametrize('argv', [['--seeds', '0'], ['--budget', '-1'], ['--jobs', '0']])
def test_bad_arguments_exit_2(argv, capsys, tmp_path):
    assert compare.main(argv + ['--out', str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('compare: --') and 'must be an integer >= 1' in err
