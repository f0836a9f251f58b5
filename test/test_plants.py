"""Tests of t3mpc_ros.core.plants: integration accuracy, F, d, unicycle map, validation."""

import math

import numpy as np
import pytest

from t3mpc_ros.core.plants import (chained_to_unicycle_inputs, ChainedPlant, Disturbance,
                                   DisturbanceSettings, DriveLimiter, make_plant, PaperPlant,
                                   PlantSettings, Term, unicycle_to_chained,
                                   unicycle_to_chained_inputs, UnicyclePlant, UnknownDynamics,
                                   UnknownDynamicsSettings)
from t3mpc_ros.core.settings import from_mapping, SettingsError

MIXED_TERMS = (Term('const', 0.3), Term('linear', -0.7, 2), Term('sin', 0.5, 1),
               Term('cos', -0.4, 3), Term('square', 0.2, 2), Term('prod', 0.6, 1, 3),
               Term('prod', -0.25, 2, 2))


def test_rk4_matches_analytic_solution_constant_f_and_inputs():
    c, u1, u2 = 0.7, 0.4, -0.3
    z0 = np.array([0.5, -0.2, 1.0])
    plant = make_plant(PlantSettings(x0=tuple(z0), F=UnknownDynamicsSettings(
        terms=(Term('const', c),))))
    assert isinstance(plant, ChainedPlant) and plant.n_inputs == 2
    for _ in range(250):
        res = plant.step([u1, u2])
    t = res.t
    assert res.k == 250 and t == pytest.approx(5.0, abs=1e-12)
    # z3' = c + u1 (z20 + u2 t)  =>  z3 = z30 + c t + u1 (z20 t + u2 t^2 / 2).
    expected = np.array([z0[0] + u1 * t, z0[1] + u2 * t,
                         z0[2] + c * t + u1 * (z0[1] * t + u2 * t * t / 2.0)])
    np.testing.assert_allclose(res.state, expected, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(res.chained, expected, rtol=0.0, atol=1e-9)
    assert res.ok and res.status == 'ok'
    assert res.truth == pytest.approx(c)


def test_rk4_samples_sinusoidal_disturbance_inside_the_step():
    amp, freq, phase = 0.8, 1.0, 0.3
    plant = ChainedPlant(PlantSettings(d=DisturbanceSettings(sinusoids=((amp, freq, phase),))))
    omega = 2.0 * math.pi * freq
    for _ in range(110):
        res = plant.step((0.0, 0.0))
    # z3 = int_0^t amp sin(omega s + phase) ds.
    expected = amp / omega * (math.cos(phase) - math.cos(omega * res.t + phase))
    assert res.state[2] == pytest.approx(expected, abs=1e-9)
    # A single sample-and-hold of d would be off by about amp * T / 2 after a step.
    assert abs(expected) > 1e-2


def test_paper_plant_has_independent_third_input():
    c, u = 0.2, (0.5, -0.1, 0.3)
    plant = make_plant(PlantSettings(model='paper', x0=(0.0, 1.0, 0.0),
                                     F={'terms': [{'kind': 'const', 'coef': c}]}))
    assert isinstance(plant, PaperPlant) and plant.n_inputs == 3
    for _ in range(50):
        res = plant.step(u)
    t = res.t
    # No z2 u1 coupling: z3 = z30 + (c + u3) t although z2 = 1 - 0.1 t and u1 = 0.5.
    np.testing.assert_allclose(res.state, [u[0] * t, 1.0 + u[1] * t, (c + u[2]) * t],
                               atol=1e-12)
    with pytest.raises(ValueError, match='shape'):
        plant.step((0.1, 0.2))


def test_term_values():
    x = np.array([0.3, -1.2, 2.0])
    cases = [(Term('const', 1.5), 1.5), (Term('linear', 2.0, 2), 2.0 * -1.2),
             (Term('sin', 0.5, 3), 0.5 * math.sin(2.0)),
             (Term('cos', -0.4, 1), -0.4 * math.cos(0.3)),
             (Term('square', 3.0, 2), 3.0 * 1.44), (Term('prod', 0.7, 1, 3), 0.7 * 0.3 * 2.0)]
    for term, value in cases:
        assert UnknownDynamics(UnknownDynamicsSettings(terms=(term,)))(x) == pytest.approx(value)
    total = UnknownDynamics(UnknownDynamicsSettings(terms=tuple(t for t, _ in cases)))
    assert total(x) == pytest.approx(sum(v for _, v in cases))
    assert UnknownDynamics(UnknownDynamicsSettings())(x) == 0.0


def test_gradient_matches_finite_differences():
    f = UnknownDynamics(UnknownDynamicsSettings(terms=MIXED_TERMS))
    rng = np.random.default_rng(7)
    eps = 1e-6
    for x in rng.uniform(-2.0, 2.0, size=(10, 3)):
        fd = np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(3)])
        np.testing.assert_allclose(f.gradient(x), fd, atol=1e-7)


def test_terms_from_yaml_mappings():
    s = from_mapping(PlantSettings, {'F': {'terms': [{'kind': 'prod', 'coef': 2, 'i': 1,
                                                      'j': 2}]}})
    assert s.F.terms == (Term('prod', 2.0, 1, 2),)
    assert isinstance(s.F.terms[0].coef, float)


def test_disturbance_is_deterministic_and_order_independent():
    settings = DisturbanceSettings(constant=0.1, sinusoids=((0.3, 0.5, 0.2),), noise_std=0.2,
                                   seed=11)
    times = np.arange(0, 3000) * 0.02 + 0.007
    forward = [Disturbance(settings)(t) for t in times]
    d = Disturbance(settings)
    backward = [d(t) for t in times[::-1]][::-1]
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(times))
    d2 = Disturbance(settings)
    shuffled = np.empty(len(times))
    shuffled[perm] = [d2(times[i]) for i in perm]
    np.testing.assert_array_equal(forward, backward)
    np.testing.assert_array_equal(forward, shuffled)
    # Noise is held over a sample: only the smooth part changes inside it.
    t0 = 40 * 0.02
    assert d(t0 + 0.019) - d.smooth(t0 + 0.019) == d(t0) - d.smooth(t0)
    # A different seed gives different noise.
    other = Disturbance(DisturbanceSettings(noise_std=0.2, seed=12))
    same = Disturbance(DisturbanceSettings(noise_std=0.2, seed=11))
    assert other(1.0) != same(1.0)
    with pytest.raises(ValueError, match='>= 0'):
        d(-1.0)


def test_disturbance_noise_statistics():
    d = Disturbance(DisturbanceSettings(noise_std=0.5, seed=3), T=0.01)
    draws = np.array([d.noise(k) for k in range(20000)])
    # Standard error of the std estimate is 0.5 / sqrt(2 * 20000) = 0.0025; mean's is 0.0035.
    assert np.std(draws) == pytest.approx(0.5, abs=0.015)
    assert abs(np.mean(draws)) < 0.02
    # Consecutive samples are uncorrelated.
    assert abs(np.corrcoef(draws[:-1], draws[1:])[0, 1]) < 0.05


def test_plant_holds_noise_over_the_sample_and_reports_truth():
    plant = make_plant(PlantSettings(d={'noise_std': 0.3, 'seed': 5},
                                     F={'terms': [{'kind': 'linear', 'coef': 0.0, 'i': 1}]}))
    for _ in range(20):
        before = plant.state
        truth = plant.truth()
        res = plant.step((0.0, 0.0))
        # F = 0, u = 0: z3 gains exactly T times the held noise.
        assert res.state[2] - before[2] == pytest.approx(0.02 * truth, abs=1e-14)
        assert res.truth == truth
        assert truth == plant.d(res.t - 0.02)
    plant.reset()
    assert plant.k == 0 and plant.t == 0.0
    np.testing.assert_array_equal(plant.state, np.zeros(3))


def _unicycle_inputs(k):
    return 0.5 + 0.2 * math.sin(k / 10.0), 0.6 * math.cos(k / 15.0)


def test_unicycle_and_chained_plants_agree_under_mapped_inputs():
    F = UnknownDynamicsSettings(terms=(Term('sin', 0.3, 1), Term('prod', 0.2, 2, 3),
                                       Term('const', -0.1)))
    d = DisturbanceSettings(sinusoids=((0.2, 0.7, 0.4),))
    T, fine = 0.02, 200
    uni = make_plant(PlantSettings(model='unicycle', T=T, substeps=20, x0=(0.1, -0.2, 0.3),
                                   F=F, d=d))
    assert isinstance(uni, UnicyclePlant)
    chained = ChainedPlant(PlantSettings(T=T / fine, substeps=1,
                                         x0=tuple(uni.chained_state), F=F, d=d))
    errors, swing = [], 0.0
    for k in range(100):
        v, omega = _unicycle_inputs(k)
        theta_k = uni.state[2]
        # With (v, omega) held, theta(t) is linear over the sample; drive the chained plant
        # with the exact continuous u1 = v cos(theta), u2 = omega / cos^2(theta), sampled at
        # the mid-points of its (200 times finer) steps, which is second-order accurate.
        for m in range(fine):
            th = theta_k + omega * (m + 0.5) * T / fine
            chained.step(unicycle_to_chained_inputs((0.0, 0.0, th), v, omega))
        res = uni.step((v, omega))
        assert res.ok
        errors.append(np.max(np.abs(res.chained - chained.chained_state)))
        swing = max(swing, abs(res.state[2] - 0.3))
    assert max(errors) < 1e-8  # measured 2e-10
    # The trajectory is not trivial: theta swung and z3 = y moved.
    assert swing > 0.15 and abs(uni.chained_state[2] + 0.2) > 0.1


def test_transform_round_trip():
    rng = np.random.default_rng(4)
    for _ in range(50):
        pose = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-1.4, 1.4)])
        v, omega = rng.uniform(-1, 1, size=2)
        z = unicycle_to_chained(pose)
        np.testing.assert_allclose(z, [pose[0], math.tan(pose[2]), pose[1]])
        u = unicycle_to_chained_inputs(pose, v, omega)
        np.testing.assert_allclose(u, [v * math.cos(pose[2]), omega / math.cos(pose[2]) ** 2])
        v2, omega2 = chained_to_unicycle_inputs(z, u)
        assert v2 == pytest.approx(v, abs=1e-12) and omega2 == pytest.approx(omega, abs=1e-12)
    # theta is wrapped: a full turn maps like the original heading.
    np.testing.assert_allclose(unicycle_to_chained((1.0, 2.0, 0.2 + 2 * math.pi)),
                               unicycle_to_chained((1.0, 2.0, 0.2)))


@pytest.mark.parametrize('theta_deg', [89.5, -89.99, 90.0, 180.0])
def test_theta_near_ninety_degrees_raises(theta_deg):
    pose = (0.0, 0.0, math.radians(theta_deg))
    with pytest.raises(ValueError, match=r'theta.*limit 89 deg.*only valid for \|theta\| < 90'):
        unicycle_to_chained(pose)
    with pytest.raises(ValueError, match='theta'):
        unicycle_to_chained_inputs(pose, 0.3, 0.1)
    with pytest.raises(ValueError, match='limit 60 deg'):
        unicycle_to_chained((0.0, 0.0, math.radians(61.0)), theta_limit_deg=60.0)
    with pytest.raises(ValueError, match='theta'):
        chained_to_unicycle_inputs((0.0, 1e4, 0.0), (0.1, 0.1))


def test_unicycle_plant_flags_theta_limit():
    plant = make_plant(PlantSettings(model='unicycle', theta_limit_deg=45.0))
    statuses = []
    for _ in range(60):  # omega = 1 rad/s: theta passes 45 deg at t = 0.785 s
        res = plant.step((0.2, 1.0))
        statuses.append(res.status)
    first = statuses.index('theta_limit')
    assert all(s == 'ok' for s in statuses[:first])
    assert (first + 1) * 0.02 == pytest.approx(math.pi / 4, abs=0.02)
    assert not res.ok and res.status == 'theta_limit'
    with pytest.raises(ValueError, match='theta_limit_deg'):
        plant.reset((0.0, 0.0, math.radians(50.0)))


def test_non_finite_input_raises():
    plant = make_plant(PlantSettings())
    with pytest.raises(ValueError, match=r'u\[1\] = nan'):
        plant.step((0.1, float('nan')))
    with pytest.raises(ValueError, match=r'u\[0\] = inf'):
        plant.step(np.array([np.inf, 0.0]))
    assert plant.k == 0


def test_non_finite_state_is_flagged():
    # x3' = 1000 x3^2 from x3 = 1000 overflows within the sample; cos(inf) must not raise
    # (issue 10: math.cos(inf) ended a run with 'math domain error').
    terms = [{'kind': 'square', 'coef': 1000.0, 'i': 3}, {'kind': 'cos', 'coef': 0.5, 'i': 3}]
    plant = make_plant(PlantSettings(F={'terms': terms}, x0=(0.0, 0.0, 1000.0)))
    res = plant.step((0.0, 0.0))
    assert not res.ok and res.status == 'non_finite'


@pytest.mark.parametrize('kwargs, field', [
    ({'model': 'tricycle'}, 'PlantSettings.model'),
    ({'T': 0.0}, 'PlantSettings.T'),
    ({'substeps': 0}, 'PlantSettings.substeps'),
    ({'substeps': 2.5}, 'PlantSettings.substeps'),
    ({'x0': (0.0, 1.0)}, 'PlantSettings.x0'),
    ({'x0': (0.0, float('nan'), 1.0)}, 'PlantSettings.x0'),
    ({'theta_limit_deg': 90.0}, 'PlantSettings.theta_limit_deg'),
    ({'model': 'unicycle', 'x0': (0.0, 0.0, 1.5)}, 'PlantSettings.x0'),
    ({'F': {'terms': [{'kind': 'tan', 'coef': 1.0}]}}, r'terms\[0\].*Term.kind'),
    ({'F': {'terms': [{'kind': 'sin', 'coef': 1.0, 'i': 4}]}}, r'terms\[0\].*Term.i'),
    ({'F': {'terms': [{'kind': 'sin', 'coef': 1.0}, {'kind': 'sin'}]}}, r'terms\[1\]'),
    ({'F': {'terms': [{'kind': 'sin', 'coef': 1.0, 'k': 2}]}}, 'unknown key'),
    ({'F': 3}, 'PlantSettings.F'),
    ({'d': {'noise_std': -0.1}}, 'DisturbanceSettings.noise_std'),
    ({'d': {'seed': -1}}, 'DisturbanceSettings.seed'),
    ({'d': {'sinusoids': [[1.0, -2.0, 0.0]]}}, r'DisturbanceSettings.sinusoids\[0\]'),
    ({'d': {'sinusoids': [[1.0, 2.0]]}}, r'DisturbanceSettings.sinusoids\[0\]'),
    ({'d': {'gust': 1.0}}, 'gust'),
])
def test_bad_settings_name_the_field(kwargs, field):
    with pytest.raises(SettingsError, match=field):
        PlantSettings(**kwargs)


def test_unknown_plant_key_is_rejected():
    with pytest.raises(SettingsError, match='subteps'):
        make_plant({'subteps': 2})


def test_drive_limiter_spreads_a_jump_over_samples_at_the_limits():
    """A unicycle commanded from rest to v = 0.06 with a_max T = 0.02: three samples of a_max."""
    drive = DriveLimiter(0.02, 1.0, 5.0, chained=False)
    applied = [drive(np.array([0.06, 0.0]), 0.0)[0] for _ in range(4)]
    np.testing.assert_allclose(applied, [0.02, 0.04, 0.06, 0.06], rtol=0, atol=1e-15)
    assert drive.limited == 2 and drive.max_excess[0] == pytest.approx(0.04)
    # A stop from there ramps down too (omega's limit, 5 * 0.02 = 0.1 per sample, holds).
    out = drive(np.array([0.0, 0.25]), 0.0)
    assert out.tolist() == pytest.approx([0.04, 0.1])
    assert drive.limited == 3 and drive.max_excess[1] == pytest.approx(0.15)


def test_drive_limiter_passes_inputs_within_its_limits_unchanged():
    for drive in (DriveLimiter(0.02, 1.0, 5.0, chained=True),
                  DriveLimiter(0.02, 0.0, 0.0, chained=True)):
        u = np.array([0.0101, -0.05])
        assert drive(u, 0.5) is u
        assert drive.limited == 0
    assert not DriveLimiter(0.02, 0.0, 0.0, chained=False).active


def test_drive_limiter_limits_a_chained_plant_in_v_and_omega():
    """Chained (u1, u2) at tan(theta) = x2 are v cos(theta), omega / cos^2(theta)."""
    drive = DriveLimiter(0.02, 1.0, 5.0, chained=True)
    x2 = 0.75                                   # cos(theta) = 0.8
    out = drive(np.array([0.8 * 0.5, 0.05 / 0.64]), x2)     # v = 0.5, omega = 0.05
    assert out[0] == pytest.approx(0.8 * 0.02) and out[1] == pytest.approx(0.05 / 0.64)
    assert drive.prev == pytest.approx([0.02, 0.05])


def test_drift_of_f_holds_each_samples_coefficients_and_zero_drift_changes_nothing():
    terms = (Term('sin', 0.5, 1), Term('prod', 0.3, 2, 3), Term('square', 0.2, 2))
    drift = ((0.5, 0.05, 0.3), (1.0, 0.05, 2.0), (2.0, 0.1, 4.0))
    settings = PlantSettings(model='paper', x0=(0.5, -0.5, 0.5),
                             F=UnknownDynamicsSettings(terms=terms, drift=drift))
    plant = make_plant(settings)
    rng = np.random.default_rng(3)
    T = settings.T
    for k in range(60):
        u = tuple(rng.uniform(-1.0, 1.0, 3))
        x, t = plant.state, k * T
        # As specified: term j's coefficient over the sample that starts at t.
        coefs = [term.coef * (1.0 + a * math.sin(2.0 * math.pi * f * t + p))
                 for term, (a, f, p) in zip(terms, drift)]
        fixed = make_plant(PlantSettings(model='paper', x0=tuple(x), F=UnknownDynamicsSettings(
            terms=tuple(Term(s.kind, c, s.i, s.j) for s, c in zip(terms, coefs)))))
        res, expected = plant.step(u), fixed.step(u)
        assert plant.F.coefficients() == tuple(coefs)
        assert np.array_equal(res.state, expected.state) and res.truth == expected.truth
        g = plant.F.gradient(x)
        assert np.array_equal(g, fixed.F.gradient(x))
    # The coefficients moved: the drift changes the plant over time.
    assert abs(plant.F.coefficients()[2] - 0.2) > 0.05
    # A drift of zero amplitude is the plant without drift, bit for bit (and the default).
    still = make_plant(PlantSettings(model='paper', x0=(0.5, -0.5, 0.5),
                                     F=UnknownDynamicsSettings(
                                         terms=terms, drift=((0.0, 0.05, 0.3),) * 3)))
    plain = make_plant(PlantSettings(model='paper', x0=(0.5, -0.5, 0.5),
                                     F=UnknownDynamicsSettings(terms=terms)))
    assert not plain.F.drifting and plain.F.coefficients() == (0.5, 0.3, 0.2)
    for k in range(60):
        u = (0.3, -0.2, 0.1 * k)
        a, b = still.step(u), plain.step(u)
        assert np.array_equal(a.state, b.state) and a.truth == b.truth


def test_drift_of_f_is_validated():
    terms = (Term('sin', 0.5, 1), Term('const', 0.1))
    with pytest.raises(SettingsError, match='one .* triple per term'):
        UnknownDynamicsSettings(terms=terms, drift=((0.5, 0.01, 0.0),))
    with pytest.raises(SettingsError, match='relative_amplitude'):
        UnknownDynamicsSettings(terms=terms, drift=((11.0, 0.01, 0.0), (0.1, 0.01, 0.0)))
    with pytest.raises(SettingsError, match='frequency_hz'):
        UnknownDynamicsSettings(terms=terms, drift=((1.0, -0.01, 0.0), (0.1, 0.01, 0.0)))
    with pytest.raises(SettingsError, match='finite numbers'):
        UnknownDynamicsSettings(terms=terms, drift=((1.0, math.nan, 0.0), (0.1, 0.01, 0.0)))
    s = from_mapping(PlantSettings, {'F': {'terms': [{'kind': 'const', 'coef': 1}],
                                           'drift': [[0.5, 0.01, 1]]}})
    assert s.F.drift == ((0.5, 0.01, 1.0),)
