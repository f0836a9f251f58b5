"""
Bad inputs and runaways: one line and the documented exit code, never a traceback.

The corpus follows issue 10 case by case (and the families they stand for) through
``simulate`` and ``bringup`` (their ``main(argv)``, which the console scripts call; bringup
refuses every case here before it starts a node) and each node's start-up
(:func:`t3mpc_ros.nodes.startup.check_startup`, the first call of every node's ``main``, in
this process, then every node's real ``main`` as a process, all in parallel).  Exit codes:
docs/errors.md.  A Hypothesis test feeds ``simulate`` scenario mappings with random types,
magnitudes and shapes in every section.
"""

import contextlib
import io
import itertools
import json
import math
from pathlib import Path
import subprocess
import sys
import tempfile
import warnings

from hypothesis import given, HealthCheck, settings, strategies as st
import pytest
from ros_helpers import child_env
from t3mpc_ros import bringup
from t3mpc_ros.cli import simulate
from t3mpc_ros.cli.errors import EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_FALLBACKS, EXIT_OK
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.nodes import controller, estimator, plant, recorder, reference, serial_bridge
from t3mpc_ros.nodes.startup import check_startup
import yaml

ROOT = Path(__file__).resolve().parent.parent
NODE_MODULES = {'controller': controller, 'estimator': estimator, 'plant': plant,
                'reference': reference, 'serial_bridge': serial_bridge, 'recorder': recorder}


def _call(main, argv):
    """Run an entry point in this process; return (exit code, stderr)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:          # argparse
            code = exc.code
    return code, err.getvalue()


def _one_line(text):
    assert 'Traceback' not in text, text
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    return lines[0]


def _scenario(tmp_path, base, file='case', **sections):
    """Write shipped scenario ``base`` with sections replaced or updated; return the path."""
    data = load_scenario_mapping(base)
    for key, value in sections.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = dict(data[key], **value)
        else:
            data[key] = value
    data['name'] = sections.get('name', file)
    path = tmp_path / (file + '.yaml')
    path.write_text(yaml.safe_dump(data))
    return path


def _text(tmp_path, body, name='raw.yaml'):
    path = tmp_path / name
    if isinstance(body, bytes):
        path.write_bytes(body)
    else:
        path.write_text(body)
    return path


def _key_file(tmp_path):
    path = tmp_path / 'link.key'
    path.write_text('0123456789abcdef0123456789abcdef')
    path.chmod(0o600)
    return path


def _bad_scenario_cases(tmp_path):
    """(argv, fragment of the message) of scenario inputs that must give exit 2."""
    count = itertools.count()
    sc = lambda **kw: str(_scenario(tmp_path, kw.pop('base', 'unconstrained'),  # noqa: E731
                                    'case{}'.format(next(count)), **kw))
    cases = []
    cases += [
        ([sc(mpc=[1, 2, 3])], 'mpc = [1, 2, 3] is invalid: must be a mapping'),
        ([sc(reference='abc')], "reference = 'abc' is invalid: must be a mapping"),
        ([sc(fuzzy=5)], 'fuzzy = 5 is invalid: must be a mapping'),
        ([sc(rls={'inputs': ['x1', 'x2']})], 'fuzzy.n_inputs = 3'),
        ([sc(base='chaotic', reference={'x0': [1e10, 1.0, 1.0, 1.0]})], '|value| <= 20'),
        ([sc(plant={'F': {'terms': [{'kind': 'cos', 'coef': 1e300, 'i': 3}]}})],
         'coef = 1e+300'),
        ([sc(plant={'x0': [1e300, 0.0, 0.0]})], 'x0'),
        ([sc(plant={'d': {'sinusoids': [[1e300, 0.1, 0.0]]}})], 'sinusoids[0]'),
        ([sc(reference={'sine_amplitude': [1e300, 1.0, 1.0]})], 'sine_amplitude'),
        ([sc(mpc={'q_weights': [1e300, 1.0, 1.0]})], 'q_weights'),
        ([sc(base='robot_feasible', robot_mpc={'q_weights': [1e300, 1.0, 1.0]})],
         'q_weights'),
        ([sc(duration=1e12)], 'duration = 1000000000000.0 is invalid'),
        ([sc(duration=2.01)], 'leaves no sample after the settling time'),
        ([sc(name='../../x')], "name = '../../x' is invalid"),
        ([sc(name='a/b')], "name = 'a/b' is invalid"),
        ([sc(plant={'F': {'terms': 'x3^2'}})], 'terms'),
        ([sc(plant={'F': {'terms': [{'kind': 'cos', 'coef': {'a': 1}}]}})], 'coef'),
        ([sc(mpc={'ny': 1e400})], 'ny'),
        ([sc(model=['robot'])], "model = ['robot'] is invalid"),
        ([sc(divergence_error=0.0)], 'divergence_error'),
        ([str(_text(tmp_path, 'model: paper\nmodel: robot\n', 'dup.yaml'))],
         "dup.yaml:2:1: not valid YAML: duplicate key 'model' (first at line 1)"),
        ([str(_text(tmp_path, 'plant:\n  x0: [0, 0\nmodel: robot\n', 'syntax.yaml'))],
         'syntax.yaml:3:6: not valid YAML'),
        ([str(_text(tmp_path, b'model: paper\n\xff\xfe\n', 'latin.yaml'))],
         'not a UTF-8 text file'),
        ([str(_text(tmp_path, '- 1\n- 2\n', 'list.yaml'))], 'must hold a mapping'),
        ([str(_text(tmp_path, '1: 2\n', 'intkey.yaml'))], 'unknown key(s) 1'),
        ([str(tmp_path / 'missing.yaml')], 'does not exist'),
        (['no_such_scenario'], 'no scenario named'),
        (['constrained_pulse', '--key-file', str(_key_file(tmp_path))],
         "--key-file applies only to a chaotic reference, but reference.kind = 'pulse'"),
        (['chaotic', '--key-file', str(tmp_path / 'nokey')],
         'cannot read (No such file or directory)'),
        (['chaotic', '--model', 'fast'], "argument --model: invalid choice: 'fast'"),
        (['chaotic', '--duration', 'abc'], "invalid float value: 'abc'"),
        (['chaotic', '--bogus'], 'unrecognized arguments: --bogus'),
        (['chaotic', '--duration', 'nan'], '--duration must be a positive number'),
        (['chaotic', 'chaotic'], 'is used by another scenario'),
    ]
    afile = _text(tmp_path, 'x', 'a_file')
    cases += [
        (['chaotic', '--out', str(afile)], 'exists and is not a directory'),
        (['chaotic', '--out', '/proc/t3mpc_ros_out'], 'cannot create the directory'),
        (['chaotic', '--out', str(afile / 'sub')], 'cannot create the directory'),
    ]
    return cases


def test_simulate_refuses_each_bad_input_in_one_line_before_running(tmp_path):
    for argv, fragment in _bad_scenario_cases(tmp_path):
        out = [] if '--out' in argv else ['--out', str(tmp_path / 'out')]
        code, err = _call(simulate.main, argv + out + ['--no-plots', '--duration', '3'] *
                          ('--duration' not in argv and 'duration' not in fragment
                           and 'settling' not in fragment))
        line = _one_line(err)
        assert code == EXIT_BAD_INPUT, (argv, err)
        assert line.startswith('simulate: ') and fragment in line, (argv, line)
    assert not (tmp_path / 'out').exists() or not any((tmp_path / 'out').iterdir())


def test_simulate_process_gives_one_line_for_argparse_and_yaml_errors(tmp_path):
    broken = _text(tmp_path, 'model: [paper\n', 'broken.yaml')
    procs = [subprocess.Popen([sys.executable, '-m', 't3mpc_ros.cli.simulate', *argv],
                              cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
             for argv in (['chaotic', '--model', 'fast'], [str(broken)])]
    for proc, fragment in zip(procs, ("invalid choice: 'fast'", 'broken.yaml:2:1: not valid')):
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == EXIT_BAD_INPUT and fragment in _one_line(err), err


def _run_json(tmp_path, argv):
    code, err = _call(simulate.main, argv + ['--no-plots', '--out', str(tmp_path / 'o')])
    name = Path(argv[0]).stem
    result = json.loads((tmp_path / 'o' / name / 'result.json').read_text())
    return code, err, result


def test_divergence_stops_the_run_with_exit_3_and_says_why(tmp_path):
    # Issue 10: F = x3^2 + 0.5 cos(x3), |v| <= 1, no estimator: x3 became inf and cos(inf)
    # raised in the plant.  Now the run stops once |x3 - r3| passes divergence_error.
    path = _scenario(tmp_path, 'robot_perturbed', 'runaway', estimator='none',
                     plant={'F': {'terms': [{'kind': 'square', 'coef': 1.0, 'i': 3},
                                            {'kind': 'cos', 'coef': 0.5, 'i': 3}]},
                            'd': {'constant': 0.0, 'sinusoids': []}},
                     robot_mpc={'v_max': 1.0})
    code, err, result = _run_json(tmp_path, [str(path), '--duration', '10'])
    assert code == EXIT_DIVERGED
    assert 'runaway stopped after' in err and 'divergence_error = 50' in err
    assert result['diverged'] is True and result['completed'] is False
    assert result['stop_reason'] == 'diverged' and '|x3 - r3|' in result['divergence']
    assert result['exit_code'] == EXIT_DIVERGED and result['steps'] < 500


def test_a_non_finite_state_is_a_divergence_too(tmp_path):
    # divergence_error at its cap lets x3 = x3^2 blow up within one sample: the plant
    # reports non_finite instead of raising in math.cos.
    path = _scenario(tmp_path, 'robot_perturbed', 'blowup', estimator='none',
                     divergence_error=1e6, plant={'x0': [0.0, 5.0, 0.0], 'F': {'terms': [
                         {'kind': 'square', 'coef': 1000.0, 'i': 3},
                         {'kind': 'cos', 'coef': 0.5, 'i': 3}]}})
    code, err, result = _run_json(tmp_path, [str(path), '--duration', '5'])
    assert code == EXIT_DIVERGED and result['diverged'] is True, err
    assert 'non-finite' in result['divergence'] or 'divergence_error' in result['divergence']


def test_destabilised_pulse_diverges_instead_of_completing(tmp_path):
    # Issue 10: |v| <= 1, |dv| <= 0.05, F = x2 x3 + 0.5 x3, no estimator, 200 s: x3 reached
    # 1e79 and the result said completed.
    path = _scenario(tmp_path, 'constrained_pulse', 'pulse_runaway', estimator='none',
                     plant={'F': {'terms': [{'kind': 'prod', 'coef': 1.0, 'i': 2, 'j': 3},
                                            {'kind': 'linear', 'coef': 0.5, 'i': 3}]}},
                     mpc={'u_min': [-1.0] * 3, 'u_max': [1.0] * 3, 'du_min': [-0.05] * 3,
                          'du_max': [0.05] * 3})
    code, err, result = _run_json(tmp_path, [str(path), '--duration', '200'])
    assert code == EXIT_DIVERGED, err
    assert result['completed'] is False and result['steps'] < 10000
    assert math.isfinite(result['rmse'][2])


def test_excessive_fallbacks_end_with_exit_4(tmp_path):
    # Hard output bounds the bounded inputs cannot keep (README: 186 of 300 steps fell back)
    path = _scenario(tmp_path, 'constrained_pulse', 'hard_bounds',
                     mpc={'y_soft': False, 'y_min': [-math.inf, -math.inf, -0.5],
                          'y_max': [math.inf, math.inf, 0.5]})
    code, err, result = _run_json(tmp_path, [str(path), '--duration', '6'])
    assert code == EXIT_FALLBACKS, err
    assert result['excessive_fallbacks'] is True and result['fallback_share'] > 0.1
    assert 'were QP fallbacks, more than max_fallback_share = 0.1' in _one_line(err)
    relaxed = _scenario(tmp_path, 'constrained_pulse', 'hard_bounds', max_fallback_share=1.0,
                        mpc={'y_soft': False, 'y_min': [-math.inf, -math.inf, -0.5],
                             'y_max': [math.inf, math.inf, 0.5]})
    code, err, result = _run_json(tmp_path, [str(relaxed), '--duration', '6'])
    assert code == EXIT_OK and result['fallbacks'] > 0 and err == ''


def test_bringup_refuses_bad_arguments_before_starting_a_node(tmp_path):
    cases = [(argv, fragment) for argv, fragment in _bad_scenario_cases(tmp_path)
             if argv[0] not in ('chaotic', 'constrained_pulse') and 'name =' not in fragment
             and 'key' not in fragment]
    afile = _text(tmp_path, 'x', 'a_file')
    cases = [(['--scenario'] + argv, fragment) for argv, fragment in cases] + [
        (['--robots', '0'], '--robots must be >= 1'),
        (['--namespace', '1robot'], "--namespace '1robot' is not a ROS namespace"),
        (['--timeout', '-1'], '--timeout must be a number of seconds >= 0'),
        (['--model', 'fast'], "invalid choice: 'fast'"),
        (['--duration', '-1'], '--duration must be a positive number'),
        (['--out', str(afile)], 'exists and is not a directory'),
        (['--record', str(afile)], '--record {}: exists and is not a directory'.format(afile)),
        (['--plant', 'radio', '--scenario', 'chaotic'], 'unicycle needs model: robot'),
    ]
    for argv, fragment in cases:
        out = [] if '--out' in argv else ['--out', str(tmp_path / 'bringup')]
        code, err = _call(bringup.main, argv + out)
        line = _one_line(err)
        assert code == EXIT_BAD_INPUT and line.startswith('bringup: '), (argv, err)
        assert fragment in line, (argv, line)
    assert not (tmp_path / 'bringup' / 'params').exists()


def _node_cases(tmp_path, node):
    """(ROS arguments, fragment) of start-up inputs every node must refuse."""
    def params(body, name):
        return str(_text(tmp_path, body.replace('NODE', node), '{}_{}.yaml'.format(node, name)))
    first = NODE_MODULES[node].SPECS[0].name
    typo = first[:-1] + first[-1].upper() + 'x'
    return [
        (['--params-file', str(tmp_path / 'missing.yaml')], 'missing.yaml: no such file'),
        (['--params-file', str(tmp_path)], 'is a directory'),
        (['--params-file', str(ROOT / 'config' / 'scenarios' / 'chaotic.yaml')],
         'not a ROS 2 parameter file'),
        (['--params-file', params('/**/NODE:\n  ros__parameters:\n    {}: 1\n'.format(typo),
                                  'typo')],
         "has no parameter '{}' (closest declared name: '{}')".format(typo, first)),
        (['--params-file', params('NODE:\n  ros__parameters:\n    a: 1\n    a: 2\n', 'dup')],
         "not valid YAML: duplicate key 'a'"),
        (['--params-file', params('NODE:\n  ros__parameters: [1\n', 'syntax')],
         'not valid YAML'),
        (['--params-file', params('NODE:\n  ros__parameters: 3\n', 'shape')],
         'ros__parameters must be a mapping'),
        (['-p', typo + ':=1'], "has no parameter '{}'".format(typo)),
        (['-r', '__node:=other', '--params-file',
          params('/other:\n  ros__parameters:\n    nope: 1\n', 'renamed')],
         "node '/other' has no parameter 'nope'"),
    ]


@pytest.mark.parametrize('node', sorted(NODE_MODULES))
def test_node_startup_refuses_bad_parameter_files_in_one_line(tmp_path, capfd, node):
    specs = NODE_MODULES[node].SPECS
    for ros_args, fragment in _node_cases(tmp_path, node):
        assert check_startup(node, specs, [node, '--ros-args'] + ros_args) == EXIT_BAD_INPUT
        line = _one_line(capfd.readouterr().err)
        assert '[FATAL]' in line and '[{}]: cannot start: '.format(node) in line, line
        assert fragment in line, (ros_args, line)
    good = ['--params-file', str(ROOT / 'config' / (node + '.yaml'))] \
        if (ROOT / 'config' / (node + '.yaml')).is_file() else []
    assert check_startup(node, specs, [node, '--ros-args'] + good + [
        '-p', 'use_sim_time:=true', '-r', '__ns:=/robot1']) is None
    assert capfd.readouterr().err == ''


def test_every_node_main_refuses_before_rclpy_init_with_its_logger(tmp_path):
    # The real entry points, as processes, all at once: a misspelt name for each node, and
    # for the controller also a bad value (found by the declaration after rclpy.init).
    runs = []
    for node in sorted(NODE_MODULES):
        ros_args, fragment = _node_cases(tmp_path, node)[3]
        runs.append((node, ros_args, fragment))
    bad_value = _text(tmp_path, '/**/controller:\n  ros__parameters:\n    mpc.ny: 0\n', 'ny.yaml')
    runs.append(('controller', ['--params-file', str(bad_value)], "parameter 'mpc.ny'"))
    procs = []
    for node, ros_args, _ in runs:
        code = 'import sys; from t3mpc_ros.nodes.{} import main; sys.exit(main())'.format(node)
        procs.append(subprocess.Popen([sys.executable, '-c', code, '--ros-args'] + ros_args,
                                      env=child_env(), stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    for (node, _, fragment), proc in zip(runs, procs):
        _, err = proc.communicate(timeout=120)
        line = _one_line(err)
        assert proc.returncode == EXIT_BAD_INPUT, (node, err)
        assert '[{}]: cannot start: '.format(node) in line and fragment in line, line


# ------------------------------------------------------------------------------ Hypothesis
_SECTION_KEYS = {
    'plant': ('model', 'substeps', 'x0', 'F', 'd', 'theta_limit_deg'),
    'reference': ('kind', 'form', 'x0', 'time_scale', 'channels', 'amplitude', 'offset',
                  'levels_low', 'levels_high', 'period', 'duty', 'sine_amplitude',
                  'sine_frequency_hz', 'constant_value', 'speed', 'steer_amplitude'),
    'mpc': ('alpha', 'ny', 'nu', 'q_weights', 'r_weights', 'u_min', 'u_max', 'du_min',
            'du_max', 'y_min', 'y_max', 'y_soft', 'max_iter', 'eps_abs'),
    'robot_mpc': ('horizon', 'q_weights', 'r_du', 'v_max', 'omega_max', 'a_max',
                  'theta_max_deg', 'track_width', 'wheel_speed_max', 'max_iter',
                  'gradient_clip', 'standstill_min_distance'),
    'fuzzy': ('n_inputs', 'centers', 'spread_left', 'alpha_lower', 'input_scale'),
    'rls': ('forgetting', 'p0', 'p_max', 'output_cap', 'inputs', 'input_scale'),
    '': ('model', 'estimator', 'settle_time', 'name', 'divergence_error',
         'max_fallback_share', 'bogus'),
}
_SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-10 ** 20, 10 ** 20),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(-3.0, 3.0),
    st.sampled_from([0, 1, 3, 1e300, -1e300, 1e-300, 'x1', 'paper', 'robot', 'sine', '']),
    st.text(max_size=4))
_VALUES = st.one_of(
    _SCALARS, st.lists(_SCALARS, max_size=4),
    st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=4),
    st.dictionaries(st.sampled_from(['kind', 'coef', 'i', 'terms', 'constant', 'a']),
                    _SCALARS, max_size=3))
_CHANGES = st.lists(st.sampled_from(sorted(_SECTION_KEYS)), min_size=1, max_size=4)


def _finite_numbers(value):
    if isinstance(value, list):
        return all(_finite_numbers(v) for v in value)
    return isinstance(value, (int, float)) and math.isfinite(value)


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(base=st.sampled_from(['unconstrained', 'constrained_pulse', 'chaotic',
                             'robot_feasible', 'robot_perturbed']),
       changes=_CHANGES, data=st.data())
def test_random_scenarios_run_or_fail_in_one_line(base, changes, data):
    mapping = load_scenario_mapping(base)
    for section in changes:
        key = data.draw(st.sampled_from(_SECTION_KEYS[section]))
        value = data.draw(_VALUES)
        if section == '':
            mapping[key] = value
        elif data.draw(st.integers(0, 9)) == 0:
            mapping[section] = value                     # the whole section replaced
        else:
            old = mapping.get(section)
            mapping[section] = dict(old if isinstance(old, dict) else {}, **{key: value})
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter('always')
        path = Path(tmp) / 'random.yaml'
        path.write_text(yaml.safe_dump(mapping))
        code, err = _call(simulate.main, [str(path), '--duration', '0.3', '--no-plots',
                                          '--out', tmp])
        runtime = [w for w in seen if issubclass(w.category, RuntimeWarning)]
        if code == EXIT_BAD_INPUT:
            assert _one_line(err).startswith('simulate: ')
            return
        assert code in (EXIT_OK, EXIT_DIVERGED, EXIT_FALLBACKS), (code, err)
        name = str(mapping.get('name', 'random'))
        result = json.loads((Path(tmp) / name / 'result.json').read_text())
    assert result['exit_code'] == code
    if code == EXIT_DIVERGED:
        assert result['completed'] is False and result['stop_reason'], result
        return
    assert not runtime, [str(w.message) for w in runtime]
    for key in ('rmse', 'rmse_after_settle', 'max_abs_u', 'estimator_rmse',
                'max_bound_violation', 'fallback_share'):
        assert _finite_numbers(result[key]), (key, result[key])
