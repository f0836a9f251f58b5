"""The `compare` command: equal tuning on training seeds, held-out evaluation, its files."""

import json
import math

import numpy as np
import pytest
from t3mpc_ros.cli import compare
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core import comparison as cmp
from t3mpc_ros.core import comparison_stats as cst
from t3mpc_ros.core.scenario import scenario_from_mapping
from t3mpc_ros.offline import compare_table
from t3mpc_ros.offline.compare import evaluate, load_scenarios, tune

ROW_KEYS = ('controller', 'scenario', 'seed', 'draw', 'rmse_after_settle', 'rmse', 'max_abs_u',
            'mean_abs_du', 'share_at_bound', 'preview', 'max_bound_violation',
            'compute_median_us')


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
            cands = cmp.candidates(controller, data, 6)
            assert len(cands) == 6
            assert cands[0] == cmp.nominal(controller, data['model'])
            assert cands == cmp.candidates(controller, data, 6)   # deterministic
            other = cmp.candidates(controller, data, 6, draw=3)
            assert other[0] != cands[0]                          # only draw 0 has the centre
            space = cmp.search_space(controller, data['model'])
            for cand in cands[1:] + other:
                assert set(cand) == set(space)
                for key, (_, low, high) in space.items():
                    assert low <= cand[key] <= high
    # Every candidate of every draw builds valid settings (none is lost to a settings error).
    for name in cmp.SCENARIOS:
        data = load_scenario_mapping(name)
        for controller in cmp.CONTROLLERS:
            for cand in cmp.candidates(controller, data, 10) + cmp.candidates(
                    controller, data, 10, draw=4):
                scenario = scenario_from_mapping(cmp.configure(controller, data, cand), name)
                if not controller.startswith('mpc'):
                    assert cmp.smc_settings(controller, scenario, cand).rho <= 1.0 + 1e-12
    assert cmp.select([3.0, 1.0, math.inf, 1.0]) == 1
    assert cmp.tuning_cost([{'completed': True, 'rmse_after_settle': [1.0, 2.0, 3.0]},
                            {'completed': True, 'rmse_after_settle': [0.0, 0.0, 2.0]}]) == 4.0
    assert cmp.tuning_cost([{'completed': False, 'rmse_after_settle': [0.0] * 3}]) == math.inf
    with pytest.raises(ValueError, match='draw must be an integer >= 0'):
        cmp.candidates('mpc-t3', data, 2, draw=-1)


def test_controllers_sharing_a_box_get_the_same_candidates_in_every_draw():
    # Common random numbers are seeded by the draw index, not by the box's names: controllers
    # with the same box get the same candidates, and a controller whose box lacks one of
    # another's parameters (mpc-none has no forgetting factor) still gets the same values
    # of the parameters they share; so the ablation rows differ by what they ablate only.
    for model, name in (('paper', 'chaotic'), ('robot', 'robot_chaotic')):
        data = load_scenario_mapping(name)
        for draw in range(5):
            get = {c: cmp.candidates(c, data, 6, draw) for c in cmp.CONTROLLERS}
            assert get['mpc-t3'] == get['mpc-it2'] == get['mpc-t1'] == get['mpc-t3-p1']
            assert get['mpc-none'] == get['mpc-oracle']
            assert get['smc-t1'] == get['smc-it2'] == get['smc-t1-pv'] == get['smc-it2-pv']
            assert get['asmc-t1'] == get['asmc-it2']
            for pair in (('mpc-t3', 'mpc-none'), ('smc-t1', 'asmc-t1')):
                a, b = (get[c] for c in pair)
                shared = set(a[0]) & set(b[0])
                assert shared and shared != set(a[0]) | set(b[0])
                assert [{k: c[k] for k in shared} for c in a] == \
                    [{k: c[k] for k in shared} for c in b], (model, draw, pair)
        # Draws are independent of each other, and scenarios of one mode share them.
        d0, d1 = (cmp.candidates('mpc-t3', data, 6, d) for d in (0, 1))
        assert d0[1] != d1[1] and d1[0] != d1[1]
        same_mode = 'unconstrained' if model == 'paper' else 'robot_feasible'
        assert cmp.candidates('mpc-t3', load_scenario_mapping(same_mode), 6, 2) == \
            cmp.candidates('mpc-t3', data, 6, 2)
    assert 'forgetting' not in cmp.search_space('mpc-oracle', 'paper')
    assert 'gamma' in cmp.search_space('asmc-t1', 'paper')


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
            first = cmp.candidates(controller, data, 3)
            assert cmp.candidates(controller, edited, 3) == first
            a = scenario_from_mapping(cmp.configure(controller, data, first[0]), name)
            b = scenario_from_mapping(cmp.configure(controller, edited, first[0]), name)
            settings = a.mpc if data['model'] == 'paper' else a.robot_mpc
            other = b.mpc if data['model'] == 'paper' else b.robot_mpc
            if controller.startswith('mpc'):
                assert settings == other, (controller, name)
            if cmp.ESTIMATOR_OF[controller] != 'none':
                assert cmp.configure(controller, edited, first[0])['rls']['forgetting'] == \
                    pytest.approx(0.9745)


def test_tuning_sees_only_training_seeds_and_evaluation_uses_each_draws_winner():
    # A fake runner scores each job by a function of its parameters, so the winner is known;
    # the evaluation must then run each draw's winner, and only on the held-out seeds.
    names = ('chaotic', 'robot_feasible', 'chaotic_noise_0.1')
    scenarios = load_scenarios(list(names))
    seen = []

    def fake(jobs, workers):
        seen.extend(jobs)
        return [{'seed': job['seed'], 'completed': True, 'controller': job['controller'],
                 'rmse_after_settle': [sum(job['params'].values()), 0.0, 0.0]}
                for job in jobs]

    train, held_out, draws = cmp.train_seeds(2), cmp.eval_seeds(3), 3
    tuning = tune(scenarios, 4, train, 8.0, 1, runner=fake, draws=draws)
    assert {job['seed'] for job in seen} == set(train)
    cells = sum(len(cmp.controllers_for(n)) for n in names)
    assert len(seen) == cells * draws * 4 * 2
    assert len(cmp.controllers_for('chaotic_noise_0.1')) < len(cmp.CONTROLLERS)
    for key, result in tuning.items():
        assert len(result['draws']) == draws
        for draw, entry in enumerate(result['draws']):
            costs = [c['cost'] for c in entry['candidates']]
            assert entry['chosen'] == int(np.argmin(costs))
            assert entry['candidates'][0]['seeds'] == train
            controller, name = key.split('/')
            assert [c['params'] for c in entry['candidates']] == cmp.candidates(
                controller, scenarios[name], 4, draw)
    seen.clear()
    evaluate(scenarios, tuning, held_out, None, 1, runner=fake)
    assert {job['seed'] for job in seen} == set(held_out)
    assert len(seen) == cells * draws * len(held_out)
    for job in seen:
        name = next(n for n, d in scenarios.items() if d is job['data'])
        chosen = tuning['{}/{}'.format(job['controller'], name)]['draws'][job['draw']]
        assert job['params'] == chosen['params']


def test_intervals_and_paired_tests():
    rng = np.random.default_rng(5)
    base = rng.uniform(1.0, 2.0, (5, 5, 1))
    assert cst.point(base)[0] == pytest.approx(np.median(base.mean(axis=1)))
    low, high = cst.bootstrap_interval(base)[:, 0]
    assert low <= cst.point(base)[0] <= high and low < high
    assert np.array_equal(cst.bootstrap_interval(base), cst.bootstrap_interval(base))
    one = np.array([[[0.25]]])
    assert cst.bootstrap_interval(one).tolist() == [[0.25], [0.25]]
    # A shift of 0.3 on every seed of every draw is significant in all of them; noise of
    # the same size as the shift in one draw is not.
    lower = base - 0.3 + rng.normal(0.0, 0.01, base.shape)
    tests = cst.paired_tests(lower, base)
    assert cst.verdict(tests, 0) == {'lower': 5, 'higher': 0, 'draws': 5}
    assert cst.survives(cst.verdict(tests, 0)) == 'lower'
    mixed = lower.copy()
    mixed[2] = base[2] + rng.normal(0.0, 0.3, (5, 1))
    assert cst.survives(cst.verdict(cst.paired_tests(mixed, base), 0)) == ''
    assert cst.survives(cst.verdict(cst.paired_tests(base, lower), 0)) == 'higher'
    assert cst.paired_tests(base[:, :1], base[:, :1])[0] == [None]      # one seed
    assert cst.paired_tests(base * (1 + 1e-13), base)[0] == [None]       # round-off
    with pytest.raises(ValueError, match='shapes differ'):
        cst.paired_tests(base, base[:2])


def _fake_runs():
    """Return runs of four controllers, 3 draws x 4 seeds, mpc-t3 lowest on x1."""
    runs = []
    for controller, x1 in (('mpc-t3', 0.1), ('mpc-t3-p1', 0.2), ('smc-t1', 0.3),
                           ('smc-t1-pv', 0.15)):
        for draw in range(3):
            for seed in range(4):
                runs.append({
                    'controller': controller, 'scenario': 'constrained_pulse', 'draw': draw,
                    'seed': seed, 'completed': True, 'max_bound_violation': 0.0,
                    'rmse_after_settle': [x1 * (1 + 0.1 * seed) + 0.001 * draw, 0.1,
                                          0.1],
                    'rmse': [0.5, 0.5, 0.5], 'max_abs_u': [2.0, 1.0, 3.0],
                    'mean_abs_du': [0.1, 0.2, 0.3], 'share_at_bound': 0.25,
                    'compute_median_us': 100.0,
                    'preview': {'samples': 1 if controller in ('mpc-t3-p1', 'smc-t1') else 10,
                                'feedforward': False, 'kind': 'x'}})
    return runs


def test_the_table_shows_preview_matched_rows_and_the_pairs():
    runs = _fake_runs()
    settings = {'draws': 3, 'seeds': 4, 'eval_seeds': [0, 1, 2, 3], 'budget': 2,
                'train_seeds': 1}
    table = compare_table.format_table(runs, settings)
    section = table.split('## constrained_pulse')[1].split('## Pairs')[0]
    rows = {line.split(' | ')[0][2:]: line.split(' | ') for line in section.splitlines()
            if line.startswith('| ') and not line.startswith('| controller')}
    # A controller with the reference's preview and one without, both in the table.
    assert rows['mpc-t3'][1] == '10' and rows['mpc-t3-p1'][1] == '1'
    assert rows['smc-t1-pv'][1] == '10' and rows['smc-t1'][1] == '1'
    # x1 of mpc-t3-p1: the median over draws of the seed means 0.23 + 0.001 d; higher than
    # mpc-t3 on every seed of every draw: (+).
    assert rows['mpc-t3-p1'][2].startswith('0.2310 [') and rows['mpc-t3-p1'][2].endswith('(+)')
    assert rows['mpc-t3'][2].startswith('0.1160 [') and '(' not in rows['mpc-t3'][2]
    pairs = [line for line in table.splitlines() if line.startswith('| constrained_pulse | ')]
    assert any('| mpc-t3 | mpc-t3-p1 | preview, MPC |' in line and '**lower**' in line
               for line in pairs)
    assert any('| smc-t1-pv | smc-t1 | preview, T1 SMC |' in line for line in pairs)
    assert any('| mpc-t3-p1 | smc-t1 | controller, both one-step |' in line for line in pairs)
    survivors = table.split('## What survives every draw')[1].split('## Beside')[0]
    assert '- constrained_pulse: mpc-t3 lower than mpc-t3-p1 on x1 (0.1160 against 0.2310; ' \
        'preview, MPC)' in survivors
    assert 'on x2' not in survivors                               # equal x2 everywhere
    drawn = compare_table.draw_rows(compare_table.cells(runs))
    assert len(drawn) == 4 * 3
    for row in drawn:
        low, high = row['cell_ci95_low'][0], row['cell_ci95_high'][0]
        assert low <= row['cell_median'][0] <= high
        assert row['max_abs_u'] == 3.0 and row['mean_abs_du'] == pytest.approx(0.2)
        assert row['share_at_bound'] == 0.25


def test_smc_preview_is_the_centred_mean_and_the_one_step_mpc_holds_r_next():
    data = json.loads(json.dumps(load_scenario_mapping('constrained_pulse')))
    seen = []
    for controller in ('smc-t1-pv', 'mpc-t3-p1'):
        params = cmp.nominal(controller, 'paper')
        scenario = scenario_from_mapping(cmp.configure(controller, data, params), 'pulse')
        smc = None if controller.startswith('mpc') else cmp.smc_settings(
            controller, scenario, params)
        loop = cmp.VariantLoop(scenario, controller, smc, params)
        inner = loop.smc if loop.smc is not None else loop.controller

        def spy(*args, _step=inner.step):
            seen.append(args)
            return _step(*args)

        inner.step = spy
        loop.run(12)
        ref, h = loop.reference, loop.half_window
        if controller.startswith('smc'):
            for k, (z, r_now, r_next, fhat) in enumerate(seen):
                want = np.mean([ref.value(max(j, 0)) for j in range(k - h, k + h + 1)], axis=0)
                assert np.allclose(r_now, want, atol=1e-15)
                assert np.allclose(r_next, np.mean([ref.value(max(j, 0)) for j in range(
                    k + 1 - h, k + h + 2)], axis=0), atol=1e-15)
        else:
            for k, (z, preview, fhat) in enumerate(seen):
                assert preview.shape == (loop.n, 3)
                assert np.array_equal(preview, np.repeat(ref.preview(k, 1), loop.n, axis=0))
        seen.clear()
    scenario = scenario_from_mapping(data, 'pulse')
    assert cmp.preview_of('mpc-t3', scenario)['samples'] == scenario.mpc.ny
    assert cmp.preview_of('mpc-t3-p1', scenario) == {'samples': 1, 'feedforward': False,
                                                     'kind': 'one-step'}
    assert cmp.preview_of('smc-t1-pv', scenario)['samples'] <= scenario.mpc.ny


def test_measurement_noise_reaches_the_controller_and_the_estimator_not_the_plant():
    base = load_scenario_mapping('chaotic')
    data = cmp.family_mapping('chaotic_noise_0.1', base)
    assert data['measurement_noise'] == 0.1 and 'measurement_noise' not in base
    drift = cmp.family_mapping('chaotic_drift_2', base)
    assert drift['plant']['d']['sinusoids'][-1] == [2.0, 1.0 / cmp.DRIFT_PERIOD_S, 0.0]
    assert len(base['plant']['d']['sinusoids']) == 1                 # the base is unchanged
    quiet = cmp.run('mpc-t3', base, cmp.nominal('mpc-t3', 'paper'), 0, 3.0)
    noisy = cmp.run('mpc-t3', data, cmp.nominal('mpc-t3', 'paper'), 0, 3.0)
    again = cmp.run('mpc-t3', data, cmp.nominal('mpc-t3', 'paper'), 0, 3.0)
    assert noisy['measurement_noise'] == 0.1 and quiet['measurement_noise'] == 0.0
    assert noisy['rmse'] == again['rmse'] and noisy['rmse'] != quiet['rmse']
    # The controller gets the true state plus the loop's noise; the trace (and so the RMSE)
    # keeps the true state; the estimator's updates see the noise too.
    mapping = cmp.configure('mpc-t3', cmp.seeded_mapping(data, 0),
                            cmp.nominal('mpc-t3', 'paper'))
    mapping.pop('measurement_noise')
    mapping['duration'] = 3.0
    loop = cmp.VariantLoop(scenario_from_mapping(mapping, 'noisy'), 'mpc-t3',
                           measurement_noise=0.1, seed=0)
    got, inner = [], loop.controller.step

    def spy(z, preview, fhat):
        got.append(np.array(z))
        return inner(z, preview, fhat)

    loop.controller.step = spy
    trace = loop.run(20)
    true_z = np.asarray(trace.z)
    assert np.allclose(np.asarray(got) - true_z, loop.noise[:20], atol=1e-12)
    assert 0.05 < np.std(loop.noise) < 0.15
    assert isinstance(loop.estimator, cmp.NoisyUpdates)
    with pytest.raises(ValueError, match='unknown uncertainty scenario'):
        cmp.family_mapping('chaotic_noise_9', base)


def test_drift_of_f_moves_the_coefficients_as_specified_and_leaves_the_other_rows():
    base = load_scenario_mapping('chaotic')
    terms = base['plant']['F']['terms']
    data = cmp.family_mapping('chaotic_fdrift_0.5', base)
    period = cmp.DRIFT_PERIOD_S
    assert data['plant']['F']['drift'] == [[0.5, 1.0 / period, 0.0]] * len(terms)
    assert 'drift' not in base['plant']['F']                          # the base is unchanged
    # The seed draws a phase per term from a stream of its own: everything else it draws
    # is what it draws for the scenario without the drift.
    a, b, again = (cmp.seeded_mapping(data, s) for s in (0, 1, 0))
    assert a == again and a['plant']['F'] != b['plant']['F']
    phases = [p for _, _, p in a['plant']['F']['drift']]
    assert len(set(phases)) == len(terms) and all(0.0 <= p < 2 * math.pi for p in phases)
    plain = cmp.seeded_mapping(base, 0)
    assert {k: v for k, v in a['plant'].items() if k != 'F'} == \
        {k: v for k, v in plain['plant'].items() if k != 'F'}
    # The old members of the family have no drift of F (their rows are those of before).
    for name, (_, _, _, f_drift) in cmp.UNCERTAINTY.items():
        assert ('drift' in cmp.family_mapping(name, base)['plant']['F']) == (f_drift > 0.0)
    # Over a run the plant's coefficients are c (1 + a sin(2 pi t / period + p)), held over
    # each sample.
    params = cmp.nominal('mpc-t3', 'paper')
    mapping = cmp.configure('mpc-t3', a, params)
    mapping.pop('measurement_noise')
    mapping['duration'] = 4.0
    loop = cmp.VariantLoop(scenario_from_mapping(mapping, 'fdrift'), 'mpc-t3')
    trace = loop.run()
    t_last = (len(trace.t) - 1) * loop.scenario.plant.T
    assert loop.plant.F.coefficients() == pytest.approx(
        [term['coef'] * (1.0 + 0.5 * math.sin(2 * math.pi * t_last / period + p))
         for term, p in zip(terms, phases)], abs=1e-12)
    drifted = cmp.run('mpc-t3', data, params, 0, 4.0)
    still = cmp.run('mpc-t3', base, params, 0, 4.0)
    assert drifted['completed'] and drifted['rmse'] != still['rmse']
    # A drift of zero amplitude reproduces the run without drift bit for bit.
    zero = cmp.json_copy(base)
    zero['plant']['F']['drift'] = [[0.0, 1.0 / period, 0.0]] * len(terms)
    for key in ('rmse', 'rmse_after_settle', 'max_abs_u', 'mean_abs_du',
                'estimator_rmse_after_settle'):
        assert cmp.run('mpc-t3', zero, params, 0, 4.0)[key] == still[key]


def test_compare_quick_covers_every_controller_and_scenario(tmp_path):
    # --budget 1 (the nominal candidates, no training runs) keeps the test small; the
    # tuning itself is covered above.
    assert compare.main(['--quick', '--budget', '1', '--jobs', '2', '--out', str(tmp_path)]) == 0
    result = json.loads((tmp_path / 'compare.json').read_text())
    runs, rows = result['runs'], result['rows']
    cells = {(c, s) for s in cmp.ALL_SCENARIOS for c in cmp.controllers_for(s)}
    assert {(r['controller'], r['scenario']) for r in runs} == cells
    assert len(runs) == len(cells)                               # one draw, one seed
    assert {(r['controller'], r['scenario'], r['draw']) for r in rows} == {
        (c, s, 0) for c, s in cells}
    assert not any('error' in row for row in runs)
    for row in runs:
        for key in ROW_KEYS:
            assert row[key] is not None, (row['controller'], row['scenario'], key)
        assert row['seed'] in result['settings']['eval_seeds']
        assert row['max_bound_violation'] <= 1e-9
    for row in rows:
        for key in ('rmse', 'rmse_after_settle', 'cell_median', 'cell_ci95_low',
                    'cell_ci95_high'):
            assert len(row[key]) == 3 and all(math.isfinite(v) for v in row[key]), key
        for key in ('max_abs_u', 'mean_abs_du', 'share_at_bound'):
            assert math.isfinite(row[key]), key
        assert row['preview']['samples'] >= 1
    assert set(result['tuning']) == {'{}/{}'.format(c, s) for c, s in cells}
    table = (tmp_path / 'table.md').read_text()
    for token in cmp.CONTROLLERS + cmp.ALL_SCENARIOS + ('1.3157', '0.2107', '0.0791',
                                                        '| mpc-t3-p1 | 1 |', '| mpc-t3 | 10 |',
                                                        '| smc-t1-pv | 6 |', 'preview, MPC'):
        assert token in table, token
    for name in ['fig{}'.format(n) for n in range(4, 11)] + ['comparison']:
        assert (tmp_path / 'figures').joinpath(result['figures'][name]).is_file()
    # --render rebuilds the same table from compare.json alone.
    (tmp_path / 'table.md').unlink()
    assert compare.main(['--render', '--out', str(tmp_path)]) == 0
    assert (tmp_path / 'table.md').read_text() == table
    assert json.loads((tmp_path / 'compare.json').read_text())['rows'] == rows
    assert compare.main(['--render', '--out', str(tmp_path / 'nothing')]) == 2


@pytest.mark.parametrize('argv', [['--seeds', '0'], ['--budget', '-1'], ['--jobs', '0'],
                                  ['--draws', '0']])
def test_bad_arguments_exit_2(argv, capsys, tmp_path):
    assert compare.main(argv + ['--out', str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('compare: --') and 'must be an integer >= 1' in err
