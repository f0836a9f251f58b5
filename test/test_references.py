"""Tests of t3mpc_ros.core.references: chaos of (62), keyed mode, caching, simple kinds."""

import math

import numpy as np
import pytest

from t3mpc_ros.core.plants import ChainedPlant, PlantSettings
from t3mpc_ros.core.references import (ATTRACTOR_CENTRE, ATTRACTOR_RANGES, chaotic_rhs,
                                       chaotic_trajectory, KEY_BOX, keyed_initial_condition,
                                       lyapunov_exponent, make_reference, Reference,
                                       ReferenceSettings)
from t3mpc_ros.core.references.reference import CACHED_CHUNKS, CHUNK
from t3mpc_ros.core.settings import SettingsError

KEY = b'patrol-secret-0123456789'


def test_rhs_forms_differ_only_in_the_sign_of_25_x11():
    s = np.array([1.5, -0.5, 2.0, 3.0])
    a, b, c, d = s
    printed = [35 * b * c + 35 * (b - a), -5 * a * c - 25 * a + b + d, a * b - 4 * c, -100 * b]
    np.testing.assert_allclose(chaotic_rhs(s, 'printed'), printed)
    hyper = chaotic_rhs(s)
    np.testing.assert_allclose(hyper - chaotic_rhs(s, 'printed'), [0.0, 50 * a, 0.0, 0.0])
    with pytest.raises(ValueError, match='form'):
        chaotic_rhs(s, 'lorenz')


def test_hyperchaotic_orbit_stays_on_the_attractor():
    traj = chaotic_trajectory((1.0, 1.0, 1.0, 1.0), 0.002, 100000)[2500:]  # 200 s, 5 s dropped
    assert np.all(np.isfinite(traj))
    lo, hi = traj.min(axis=0), traj.max(axis=0)
    for i, (rlo, rhi) in enumerate(ATTRACTOR_RANGES):
        width = rhi - rlo
        # Bounded: within the ERRATA ranges plus 20 % of their width (measured over 200 s:
        # x11 [-36, 41], x12 [-8.5, 9.9], x13 [1.2, 9.0], x14 [-69, 72]).
        assert rlo - 0.2 * width < lo[i] and hi[i] < rhi + 0.2 * width
        # Not decaying: the orbit sweeps most of each range.
        assert hi[i] - lo[i] > 0.6 * width
        # The centre used by the reference map lies mid-range.
        assert abs(0.5 * (lo[i] + hi[i]) - ATTRACTOR_CENTRE[i]) < 0.15 * width


def test_hyperchaotic_largest_lyapunov_exponent_is_about_2_3():
    # ERRATA: 2.29.  Measured with this code: 2.38 (t_total 50 s), 2.25 (200 s).  The finite
    # time estimate fluctuates by about 0.1-0.2 at 60 s; the window excludes both a
    # non-chaotic orbit (<= 0) and a gross error in the method (e.g. per-step, not per-second).
    lam = lyapunov_exponent('hyperchaotic', t_total=60.0, t_transient=10.0)
    assert 1.5 < lam < 3.2


def test_printed_form_decays_to_the_origin():
    rng = np.random.default_rng(2024)
    for x0 in rng.uniform(-20.0, 20.0, size=(8, 4)):
        traj = chaotic_trajectory(x0, 0.002, 15000, 'printed')  # 30 s
        assert np.linalg.norm(traj[-1]) < 1e-6
    # At the origin the slowest eigenvalue is -4: the exponent tends to -4.
    lam = lyapunov_exponent('printed', t_total=30.0, t_transient=10.0)
    assert -4.5 < lam < -3.5


def test_chaotic_reference_is_the_scaled_orbit():
    settings = ReferenceSettings(warmup=0.0, x0=(2.0, -1.0, 3.0, 4.0), channels=(3, 0, 2),
                                 amplitude=(0.01, 0.05, 0.2), offset=(1.0, 2.0, 3.0))
    ref = Reference(settings)
    # time_scale 0.1, T 0.02: the orbit advances 2 ms per sample (a single RK4 step).
    traj = chaotic_trajectory(settings.x0, 0.002, 1500)
    centre = np.array(ATTRACTOR_CENTRE)[[3, 0, 2]]
    expected = np.array([1.0, 2.0, 3.0]) + np.array([0.01, 0.05, 0.2]) * (
        traj[:, [3, 0, 2]] - centre)
    np.testing.assert_allclose(ref.preview(0, 1500), expected[1:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ref.value(0), expected[0], rtol=0, atol=1e-12)
    assert ref.inputs(3) is None and ref.input_preview(3, 5) is None
    # A step larger than 5 ms is split: time_scale 1 gives 4 sub-steps of 5 ms per sample.
    fast = Reference(ReferenceSettings(warmup=0.0, time_scale=1.0, amplitude=(1, 1, 1)))
    traj = chaotic_trajectory((1.0, 1.0, 1.0, 1.0), 0.005, 400)[::4]
    np.testing.assert_allclose(fast.preview(0, 100), traj[1:, :3] - [0.0, 0.0, 5.1],
                               rtol=0, atol=1e-9)


def test_default_chaotic_reference_range():
    ref = make_reference({})
    assert ref.name == 'chaotic/hyperchaotic' and ref.T == 0.02
    r = ref.preview(0, 20000)  # 400 s of robot time = 40 s of chaotic time
    # amplitude (0.05, 0.2, 0.2) times the attractor's half-ranges (38, 8.9, 3.6), with margin.
    assert np.all(np.abs(r) < [2.3, 2.2, 0.9])
    assert np.all(r.max(axis=0) - r.min(axis=0) > [1.5, 1.5, 0.5])
    # Rates scale with time_scale.  Measured |r'| percentiles (r1, r2, r3) at the default 0.1:
    # 50 %: 0.76, 0.57, 0.31; 99 %: 4.4, 4.9, 1.9 per second.
    rate = np.abs(np.diff(r, axis=0)) / 0.02
    assert np.all(np.percentile(rate, 50, axis=0) < 1.0)
    assert np.all(np.percentile(rate, 99, axis=0) < 6.0)
    slow = make_reference({'time_scale': 0.03}).preview(0, 20000)
    slow_rate = np.abs(np.diff(slow, axis=0)) / 0.02
    assert np.all(np.percentile(slow_rate, 99, axis=0) < 2.0)


def test_preview_equals_values_across_chunks_and_eviction():
    ref = Reference(ReferenceSettings(warmup=1.0))
    fresh = Reference(ReferenceSettings(warmup=1.0))
    k = CHUNK - 10
    window = ref.preview(k, 30)
    np.testing.assert_array_equal(window, np.array([ref.value(k + i) for i in range(1, 31)]))
    # Jump far ahead (more chunks than the cache holds), then back: regenerated bit for bit.
    far = (CACHED_CHUNKS + 3) * CHUNK + 5
    late = ref.preview(far, 3 * CHUNK)
    np.testing.assert_array_equal(ref.preview(k, 30), window)
    np.testing.assert_array_equal(fresh.preview(k, 30), window)
    np.testing.assert_array_equal(ref.preview(far, 3 * CHUNK), late)
    np.testing.assert_array_equal(late[0], fresh.value(far + 1))
    assert ref.preview(5, 0).shape == (0, 3)
    with pytest.raises(ValueError, match='k = -1'):
        ref.value(-1)
    with pytest.raises(ValueError, match='n = 2.5'):
        ref.preview(0, 2.5)


def test_keyed_reference_is_reproducible_and_key_dependent():
    settings = ReferenceSettings(warmup=2.0)
    a = Reference(settings, key=KEY, patrol_id='route-7').preview(0, 3000)
    b = make_reference(settings, key=KEY, patrol_id='route-7').preview(0, 3000)
    np.testing.assert_array_equal(a, b)
    other_key = Reference(settings, key=KEY + b'!', patrol_id='route-7').preview(0, 3000)
    other_id = Reference(settings, key=KEY, patrol_id='route-8').preview(0, 3000)
    unkeyed = Reference(settings).preview(0, 3000)
    for other in (other_key, other_id, unkeyed):
        assert np.max(np.abs(other - a)) > 0.2
    assert Reference(settings, key=KEY, patrol_id='x').name == 'chaotic/hyperchaotic/keyed'
    # On the attractor after the warm-up: same ranges as the default reference.
    assert np.all(np.abs(a) < [2.3, 2.2, 0.9])


def test_keyed_initial_condition_lies_in_the_box_and_stays_bounded():
    seen = set()
    for n in range(6):
        x0 = keyed_initial_condition(KEY, 'patrol-{}'.format(n))
        for v, (lo, hi) in zip(x0, KEY_BOX):
            assert lo <= v <= hi
        seen.add(tuple(x0))
        traj = chaotic_trajectory(x0, 0.002, 5000)
        assert np.all(np.abs(traj[-1]) < 100.0) and np.linalg.norm(traj[-1]) > 1.0
    assert len(seen) == 6
    np.testing.assert_array_equal(keyed_initial_condition(b'k', ''),
                                  keyed_initial_condition(bytearray(b'k'), ''))
    with pytest.raises(ValueError, match='key'):
        keyed_initial_condition(b'', 'a')
    with pytest.raises(ValueError, match='key'):
        keyed_initial_condition('text-key', 'a')
    with pytest.raises(ValueError, match='patrol_id'):
        keyed_initial_condition(b'k', 3)
    with pytest.raises(ValueError, match='chaotic'):
        Reference(ReferenceSettings(kind='sine'), key=KEY)


def test_pulse_levels_period_duty():
    ref = make_reference({'kind': 'pulse', 'levels_low': [-1, 0, 2], 'levels_high': [1, 3, 5],
                          'period': 8.0, 'duty': 0.25})
    high, low = np.array([1.0, 3.0, 5.0]), np.array([-1.0, 0.0, 2.0])
    # T = 0.02: high for k in [0, 100) of every 400-sample period.
    for k, level in [(0, high), (99, high), (100, low), (399, low), (400, high), (499, high),
                     (500, low), (40000, high), (40100, low)]:
        np.testing.assert_array_equal(ref.value(k), level)
    r = ref.preview(399, 4000)  # samples 400 .. 4399: ten periods
    assert np.mean(np.all(r == high, axis=1)) == pytest.approx(0.25)


def test_sine_values():
    s = ReferenceSettings(kind='sine', sine_amplitude=(1.0, 0.5, 2.0),
                          sine_frequency_hz=(0.1, 0.2, 0.0), sine_phase=(0.0, 1.0, 0.5),
                          sine_offset=(0.0, -1.0, 0.3))
    ref = Reference(s)
    for k in (0, 7, 999, 1000, 12345):
        t = 0.02 * k
        expected = [math.sin(2 * math.pi * 0.1 * t),
                    -1.0 + 0.5 * math.sin(0.4 * math.pi * t + 1.0),
                    0.3 + 2.0 * math.sin(0.5)]
        np.testing.assert_allclose(ref.value(k), expected, atol=1e-12)
    const = make_reference({'kind': 'constant', 'constant_value': [0.5, -0.2, 1.0]})
    np.testing.assert_array_equal(const.preview(2000, 3), [[0.5, -0.2, 1.0]] * 3)


def test_feasible_reference_satisfies_its_kinematics():
    s = ReferenceSettings(kind='feasible', speed=0.4, speed_amplitude=0.1,
                          speed_frequency_hz=0.05, steer_amplitude=0.5, steer_frequency_hz=0.1,
                          feasible_x0=(0.5, 0.1, -0.2))
    ref = Reference(s)
    n = 5000
    r = np.vstack([ref.value(0), ref.preview(0, n)])
    u = ref.input_preview(0, n)
    assert u.shape == (n, 2)
    np.testing.assert_array_equal(u[7], ref.inputs(7))
    t = 0.02 * np.arange(n)
    np.testing.assert_allclose(u[:, 0], 0.4 + 0.1 * np.sin(2 * math.pi * 0.05 * t))
    np.testing.assert_allclose(u[:, 1], 0.5 * np.cos(2 * math.pi * 0.1 * t))
    np.testing.assert_allclose(r[0], [0.5, 0.1, -0.2])
    dr = np.diff(r, axis=0) / 0.02
    np.testing.assert_allclose(dr[:, 0], u[:, 0], atol=1e-9)
    np.testing.assert_allclose(dr[:, 1], u[:, 1], atol=1e-9)
    # Finite difference of r3 against r2 u1r: they differ by u1 u2 T / 2 <= 0.5 * 0.5 * 0.01.
    assert np.max(np.abs(dr[:, 2] - r[:-1, 1] * u[:, 0])) < 0.0026
    # r2 swings by 0.5 / (2 pi 0.1) = 0.80 about its start; the held inputs add O(T).
    assert np.max(np.abs(r[:, 1] - 0.1)) < 0.80 + 0.02
    assert np.max(np.abs(r[:, 1] - 0.1)) > 0.75
    # The sampled chained plant driven by the reference inputs reproduces r exactly (F = d = 0).
    plant = ChainedPlant(PlantSettings(x0=tuple(r[0])))
    for k in range(600):
        res = plant.step(u[k])
        np.testing.assert_allclose(res.state, r[k + 1], atol=1e-9)


@pytest.mark.parametrize('kwargs, field', [
    ({'kind': 'spiral'}, 'ReferenceSettings.kind'),
    ({'T': -0.02}, 'ReferenceSettings.T'),
    ({'form': 'lorenz'}, 'ReferenceSettings.form'),
    ({'x0': (1.0, 1.0, 1.0)}, 'ReferenceSettings.x0'),
    ({'time_scale': 0.0}, 'ReferenceSettings.time_scale'),
    ({'warmup': -1.0}, 'ReferenceSettings.warmup'),
    ({'channels': (0, 1, 4)}, 'ReferenceSettings.channels'),
    ({'channels': (0, 1)}, 'ReferenceSettings.channels'),
    ({'amplitude': (0.1, float('inf'), 0.1)}, 'ReferenceSettings.amplitude'),
    ({'levels_high': (1.0, 'a', 1.0)}, 'ReferenceSettings.levels_high'),
    ({'period': 0.0}, 'ReferenceSettings.period'),
    ({'duty': 1.0}, 'ReferenceSettings.duty'),
    ({'sine_frequency_hz': (0.1, -0.2, 0.1)}, 'ReferenceSettings.sine_frequency_hz'),
    ({'speed': float('nan')}, 'ReferenceSettings.speed'),
    ({'steer_frequency_hz': 0.0}, 'ReferenceSettings.steer_frequency_hz'),
    ({'feasible_x0': 0.0}, 'ReferenceSettings.feasible_x0'),
])
def test_bad_settings_name_the_field(kwargs, field):
    with pytest.raises(SettingsError, match=field):
        ReferenceSettings(**kwargs)


def test_unknown_reference_key_is_rejected():
    with pytest.raises(SettingsError, match='amplitudes'):
        make_reference({'kind': 'chaotic', 'amplitudes': [1, 1, 1]})
