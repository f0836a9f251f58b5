"""
``report`` on bags of a real lockstep run of the node graph, and on bad input.

The module fixture runs the four nodes of the graph once as processes (scenario
constrained_pulse, which has input bounds, for 2.5 s), with their parameter files made as
bringup makes them, and two recorders beside them, one per storage, started with
:func:`recorder_command` and waited for with :func:`recorder_ready` in the order bringup is
to follow (see ``run``); each stores the scenario in its bag.  (bringup itself is not used:
its plant waits for a fixed number of ``state`` subscribers, which recorders started beside
it would satisfy early.)

Tolerance of the comparison with ``simulate``: the lockstep graph computes what
``ClosedLoop.step`` computes, in the same order, on the same doubles; the recorder stores
the CDR bytes unchanged and CDR carries float64 exactly, and report builds the trace as
bringup's monitor does.  So the numbers agree to the last bit (measured: difference 0.0 on
every metric); 1e-9 relative (as test_bringup.py uses) leaves room only for a last-bit
difference in a metric's sums, far below what a lost, duplicated or mispaired sample would
change (the 2nd-4th digit of an RMSE).
"""

import json
import math
import shutil
import signal
import subprocess
import sys

from geometry_msgs.msg import Vector3Stamped
import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from ros_helpers import child_env, fresh_context, spin_until
from rosbags.rosbag2 import Reader
from t3mpc_ros.bags import (recovery as bag_recovery, report, topics as bag_topics,
                            writer as bag_writer)
from t3mpc_ros.cli import report as report_cli
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.scenario import scenario_from_mapping, with_overrides
from t3mpc_ros.graph import recording
from t3mpc_ros.nodes.common import FINAL_KEY, QOS_DATA
from t3mpc_ros.nodes.layouts import estimate_message, preview_message, truth_message
from t3mpc_ros.nodes.scenario_params import node_parameters
from t3mpc_ros.nodes.status import published_counts, status_values
from t3mpc_ros.offline.simulate import apply_cli_overrides, run_one
import yaml

SCENARIO = 'constrained_pulse'
DURATION = 2.5
STORAGES = ('mcap', 'sqlite3')
NODES = ('reference', 'estimator', 'controller', 'plant')
COMPARED = ('steps', 'rmse', 'rmse_after_settle', 'max_abs_u', 'max_bound_violation',
            'estimator_rmse', 'estimator_rmse_after_settle')


def _scenario_mapping():
    return apply_cli_overrides(load_scenario_mapping(SCENARIO), None, None, None, DURATION)


def _write_params(scenario, directory, subscribers):
    """Write the four nodes' parameter files for a lockstep run, as bringup does."""
    params = node_parameters(scenario)
    params['plant'].update(lockstep=True, wait_subscribers=subscribers)
    files = {}
    for node in NODES:
        values = dict(params[node])
        if node != 'plant':
            values['use_sim_time'] = True
        files[node] = directory / '{}.yaml'.format(node)
        files[node].write_text(yaml.safe_dump({'/**/' + node: {'ros__parameters': values}},
                                              default_flow_style=None), encoding='utf-8')
    return files


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    """
    Run the lockstep graph with a recorder per storage; return (work dir, storage -> bag).

    The procedure bringup is to follow: start the recorders, wait for recorder_ready, start
    reference, estimator and controller, wait until their publishers are in the graph, then
    start the plant, whose wait_subscribers counts the recorders too (each subscribes
    ``state``), so that it holds sample 0 until every subscriber of ``state`` is there.
    """
    work = tmp_path_factory.mktemp('run')
    mapping = _scenario_mapping()
    scenario = scenario_from_mapping(mapping, SCENARIO)
    scenario_file = work / 'scenario.yaml'
    scenario_file.write_text(yaml.safe_dump(mapping), encoding='utf-8')
    # state subscribers: estimator, controller, the probe below and the recorders.
    files = _write_params(scenario, work, 3 + len(STORAGES))
    recorders = {storage: subprocess.Popen(recording.recorder_command(
        work / storage, ['/'], use_sim_time=True, scenario_file=scenario_file,
        storage=storage, node_name='recorder_' + storage), env=child_env(), cwd=work,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for storage in STORAGES}
    nodes = []
    steps = []
    try:
        with fresh_context() as context:
            probe = Node('report_probe', context=context)
            spinner = SingleThreadedExecutor(context=context)
            spinner.add_node(probe)
            probe.create_subscription(
                Vector3Stamped, '/state', lambda msg: steps.append(
                    round((msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9) / 0.02)),
                QOS_DATA)
            try:
                assert spin_until(spinner, lambda: all(
                    recording.recorder_ready(probe, ['/'], 'recorder_' + s) for s in STORAGES))
                for stage in (NODES[:-1], NODES[-1:]):
                    for node in stage:
                        nodes.append(subprocess.Popen(
                            [sys.executable, '-m', 't3mpc_ros.nodes.' + node, '--ros-args',
                             '--params-file', str(files[node])], env=child_env(), cwd=work,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
                    if stage != NODES[-1:]:
                        assert spin_until(spinner, lambda: all(
                            probe.count_publishers(t) for t in ('/reference', '/estimate',
                                                                '/control')))
                assert spin_until(spinner, lambda: scenario.steps in steps, timeout_sec=120)
            finally:
                spinner.shutdown()
                probe.destroy_node()
    finally:
        for proc in nodes:
            proc.send_signal(signal.SIGINT)
        node_codes = [proc.wait(timeout=30) for proc in nodes]
        for proc in recorders.values():
            proc.send_signal(signal.SIGINT)
        codes = {s: p.wait(timeout=30) for s, p in recorders.items()}
    assert node_codes == [0] * len(NODES)
    assert codes == dict.fromkeys(STORAGES, 0)
    bags = {}
    for storage in STORAGES:
        (bags[storage],) = recording.recordings(work / storage)
    return work, bags


@pytest.fixture(scope='module')
def simulated():
    scenario = scenario_from_mapping(_scenario_mapping(), SCENARIO)
    return scenario, run_one(scenario, None, plots=False)


def _close(a, b):
    return a == pytest.approx(b, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize('storage', STORAGES)
def test_report_equals_simulate(storage, run, simulated, tmp_path):
    _, bags = run
    scenario, expected = simulated
    out = report.report_bag(bags[storage], tmp_path / 'report')
    (result,) = out['results']
    assert result['steps'] == scenario.steps == 125 and result['complete']
    for key in COMPARED:
        assert _close(result[key], expected[key]), (key, result[key], expected[key])
    assert expected['max_abs_u'][0] > 1.9     # the bounds are active, violations measured
    assert result['bounds']['u_max'] == [2.0, 2.0, 2.0]
    assert all(lo >= -2.0 - 1e-6 and hi <= 2.0 + 1e-6
               for lo, hi in zip(result['u_min'], result['u_max']))
    assert result['mode'] == 'lockstep' and result['truth_recorded']
    assert result['controller_diagnostics'] is not None
    assert result['deadline_misses'] == result['controller_diagnostics']['deadline_misses']
    # The controller's last status, published as it shuts down, counts every step: the
    # scenario's steps and, if it came before the SIGINT, the command for the final state
    # (computed, never applied); a 1 Hz status would have missed the last second.
    counted = int(result['controller_diagnostics']['steps'])
    assert counted in (scenario.steps, scenario.steps + 1)
    files = json.loads(out['result_file'].read_text())
    assert files[0]['rmse'] == result['rmse']
    text = out['markdown'].read_text()
    for kind in ('states', 'controls', 'phase2d', 'phase3d', 'estimate'):
        assert (tmp_path / 'report' / (kind + '.png')).stat().st_size > 1000
        assert '![{}]({}.png)'.format(kind, kind) in text
    assert '| / | 125 of 125 | {:.4f} |'.format(expected['rmse'][0]) in text
    assert 'stored in the bag' in text


@pytest.mark.parametrize('storage', STORAGES)
def test_bag_holds_every_sample_in_order(storage, run):
    _, bags = run
    samples, stamps = {}, {}
    with Reader(bags[storage]) as reader:
        for conn, stamp, raw in reader.messages():
            msg = bag_writer.TYPESTORE.deserialize_cdr(raw, conn.msgtype)
            stamps.setdefault(conn.topic, []).append(stamp)
            if conn.msgtype == 'geometry_msgs/msg/Vector3Stamped':
                t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                samples.setdefault(conn.topic, set()).add(round(t / 0.02))
    steps = int(round(DURATION / 0.02))
    assert samples['/state'] == set(range(steps + 1))          # z_0 .. z_N
    assert samples['/reference'] >= set(range(steps))
    assert samples['/control'] >= set(range(steps))
    for topic, values in stamps.items():
        assert values == sorted(values), topic
    # Sim time, not wall time: z_N arrives with /clock = t_N, whose callback may run after.
    assert round((DURATION - 0.02) * 1e9) <= max(stamps['/state']) <= round(DURATION * 1e9)


# The status each node of the graph publishes (with its publish counts), by name.
NODE_STATUSES = {'/reference: reference': 'reference', '/estimator: estimator health':
                 'estimator', '/controller: mpc': 'controller', '/plant: simulation': 'plant'}
# Every topic of the lockstep graph with a paper plant, and who publishes it.
COUNTED = {'/state': 'plant', '/truth': 'plant', '/clock': 'plant', '/reference': 'reference',
           '/reference_preview': 'reference', '/estimate': 'estimator',
           '/control': 'controller'}


@pytest.mark.parametrize('storage', STORAGES)
def test_bag_holds_exactly_what_the_nodes_published(storage, run, tmp_path):
    """
    Per topic, the bag holds exactly the messages its publisher counted.

    The counts come from the source: each node counts every message it publishes
    (common.PublishCounts) and puts the counts in the last status it publishes as it shuts
    down (``final``), after which it publishes nothing but waits until the readers have
    acknowledged it all.  Re-sends are messages too (the plant re-sends a held sample
    every 0.5 s until the command comes, and the reference and estimator answer a re-sent
    sample again), so the number of steps cannot stand in for these counts.
    """
    _, bags = run
    counts, finals = {}, {}
    with Reader(bags[storage]) as reader:
        for conn, _, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic != '/diagnostics':
                continue
            for status in bag_writer.TYPESTORE.deserialize_cdr(raw, conn.msgtype).status:
                values = status_values(status)
                if status.name in NODE_STATUSES and values.get(FINAL_KEY) is True:
                    assert status.name not in finals, status.name      # one final each
                    finals[NODE_STATUSES[status.name]] = published_counts(values)
    assert set(finals) == set(NODES)
    published = {topic: n for node in NODES for topic, n in finals[node].items()}
    assert set(published) == set(COUNTED)
    for topic, node in COUNTED.items():
        assert topic in finals[node], (topic, node)
        assert counts.get(topic, 0) == published[topic], (topic, counts.get(topic),
                                                          published[topic])
    steps = int(round(DURATION / 0.02))
    assert published['/state'] >= steps + 1 and published['/control'] >= steps
    # report shows the same per topic, beside the bag's numbers.
    text = report.report_bag(bags[storage], tmp_path / 'report', plots=False)[
        'markdown'].read_text()
    for topic, n in published.items():
        assert '| {} | {} | {} | {} |'.format(topic, _bag_type(bags[storage], topic), n, n) \
            in text, topic


def _bag_type(bag, topic):
    with Reader(bag) as reader:
        return next(c.msgtype for c in reader.connections if c.topic == topic)


def test_report_cli_with_settle_and_scenario(run, simulated, tmp_path):
    work, bags = run
    scenario, _ = simulated
    result = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.report', str(bags['mcap']), '--out',
         str(tmp_path / 'cli'), '--settle', '1.0', '--no-plots', '--scenario',
         str(work / 'scenario.yaml')],
        env=child_env(), capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    (got,) = json.loads((tmp_path / 'cli' / 'result.json').read_text())
    expected = run_one(with_overrides(scenario, settle_time=1.0), None, plots=False)
    assert _close(got['rmse_after_settle'], expected['rmse_after_settle'])
    assert got['settle_time'] == 1.0
    assert 'constrained_pulse' in result.stdout and 'report.md' in result.stdout
    assert not list((tmp_path / 'cli').glob('*.png'))


# The offline report needs no ROS: importing rclpy (or any of its modules) fails in the child.
BLOCK_RCLPY = 'import sys\nsys.modules["rclpy"] = None\n'
NO_RCLPY = BLOCK_RCLPY + 'from t3mpc_ros.cli import report\nsys.exit(report.main(sys.argv[1:]))\n'


def test_report_reads_a_bag_where_rclpy_cannot_be_imported(run, simulated, tmp_path):
    _, bags = run
    _, expected = simulated
    proc = subprocess.run(
        [sys.executable, '-c', NO_RCLPY, str(bags['mcap']), '--out', str(tmp_path / 'out'),
         '--no-plots'], env=child_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    (got,) = json.loads((tmp_path / 'out' / 'result.json').read_text())
    for key in COMPARED:
        assert _close(got[key], expected[key]), (key, got[key], expected[key])
    blocked = subprocess.run([sys.executable, '-c', BLOCK_RCLPY + 'import rclpy.node\n'],
                             env=child_env(), capture_output=True, text=True, timeout=60)
    assert blocked.returncode != 0 and "No module named 'rclpy.node'" in blocked.stderr


def _copy_messages(bag, out, keep):
    """Write the chosen topics of a bag into a new one with BagWriter (no scenario)."""
    writer = bag_writer.BagWriter(out, 'mcap', scenario=None)
    with Reader(bag) as reader:
        for conn, stamp, raw in reader.messages():
            if keep(conn.topic):
                writer.write(conn.topic, conn.msgtype, bytes(raw), stamp)
    writer.close()
    return writer.path


def _fails(args, capsys, *needles):
    assert report_cli.main([str(a) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith('report: ') and 'Traceback' not in err
    for needle in needles:
        assert needle in err, err
    return err


def test_bad_input_gives_a_clear_error(run, tmp_path, capsys):
    _, bags = run
    bag = bags['mcap']
    _fails([tmp_path / 'missing'], capsys, 'does not exist')
    (tmp_path / 'notes.txt').write_text('hello')
    _fails([tmp_path / 'notes.txt'], capsys, 'is a file, not a rosbag2 bag')
    (tmp_path / 'empty').mkdir()
    _fails([tmp_path / 'empty'], capsys, 'is not a rosbag2 bag')
    for storage in STORAGES:                                   # truncated storage files
        cut = tmp_path / ('cut_' + storage)
        shutil.copytree(bags[storage], cut)
        (data,) = [p for p in cut.iterdir() if p.suffix in ('.mcap', '.db3')]
        data.write_bytes(data.read_bytes()[:data.stat().st_size // 2])
        _fails([cut], capsys, 'cannot be read as a rosbag2 bag')
    open_bag = tmp_path / 'unfinished'
    shutil.copytree(bag, open_bag)
    (open_bag / 'metadata.yaml').unlink()
    _fails([open_bag], capsys, 'was not closed', 'recorder --recover')
    only_state = _copy_messages(bag, tmp_path / 'state_only', lambda t: t == '/state')
    _fails([only_state, '--scenario', SCENARIO], capsys, 'no messages on /reference, '
           '/control, /estimate')
    diag_only = _copy_messages(bag, tmp_path / 'diag_only', lambda t: t == '/diagnostics')
    _fails([diag_only, '--scenario', SCENARIO], capsys, 'no t3mpc_ros state topic')
    _fails([bag, '--settle', '-1'], capsys, '--settle must be')
    _fails([bag, '--settle', 'nan'], capsys, '--settle must be')
    _fails([bag, '--scenario', tmp_path / 'nothing.yaml'], capsys, 'nothing.yaml')
    wrong = _scenario_mapping()
    wrong['plant'] = dict(wrong['plant'], T=0.03)
    (tmp_path / 'wrong_T.yaml').write_text(yaml.safe_dump(wrong))
    _fails([bag, '--scenario', tmp_path / 'wrong_T.yaml'], capsys, 'not a multiple of T')


def test_a_bag_without_scenario_needs_one(run, simulated, tmp_path, capsys):
    _, bags = run
    scenario, expected = simulated
    plain = _copy_messages(bags['mcap'], tmp_path / 'plain',
                           lambda t: t != bag_topics.SCENARIO_TOPIC)
    _fails([plain], capsys, 'holds no scenario', '--scenario')
    scenario_file = tmp_path / 'run.yaml'
    scenario_file.write_text(yaml.safe_dump(_scenario_mapping()))
    (result,) = report.report_bag(plain, tmp_path / 'out', scenario=str(scenario_file),
                                  plots=False)['results']
    assert result['steps'] == expected['steps'] and result['complete']
    for key in COMPARED:
        assert _close(result[key], expected[key]), key


def test_split_and_recovered_parts_are_read_as_one_run(run, simulated, tmp_path):
    _, bags = run
    scenario, expected = simulated
    writer = bag_writer.BagWriter(tmp_path, 'mcap', split_bytes=20000,
                                  scenario=yaml.safe_dump(_scenario_mapping()))
    with Reader(bags['mcap']) as reader:
        for conn, stamp, raw in reader.messages():
            if conn.topic != bag_topics.SCENARIO_TOPIC:
                writer.write(conn.topic, conn.msgtype, bytes(raw), stamp)
    writer.close()
    assert len(writer.parts) >= 3
    # Make the middle part look crashed-then-recovered: report takes NAME_recovered.
    middle = writer.parts[1]
    middle.rename(middle.with_name(middle.name + bag_recovery.RECOVERED_SUFFIX))
    middle.mkdir()
    (middle / (middle.name + '.mcap')).write_bytes(b'\x89MCAP0\r\n')
    (result,) = report.report_bag(writer.path, tmp_path / 'out', plots=False)['results']
    for key in COMPARED:
        assert _close(result[key], expected[key]), key
    shutil.rmtree(middle.with_name(middle.name + bag_recovery.RECOVERED_SUFFIX))
    with pytest.raises(report.ReportError, match='recorder --recover'):
        report.report_bag(writer.path, tmp_path / 'out2', plots=False)


@pytest.mark.parametrize('case', ['not_a_bag', 'truncated'])
def test_the_executable_exits_2_without_traceback(case, run, tmp_path):
    _, bags = run
    if case == 'not_a_bag':
        target = tmp_path
    else:
        target = tmp_path / 'cut'
        shutil.copytree(bags['mcap'], target)
        (data,) = target.glob('*.mcap')
        data.write_bytes(data.read_bytes()[:100])
    result = subprocess.run([sys.executable, '-m', 't3mpc_ros.cli.report', str(target)],
                            env=child_env(), capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.startswith('report: ') and 'Traceback' not in result.stderr
    assert result.stderr.count('\n') == 1


def test_markdown_cells():
    assert report._cell(math.inf) == 'inf' and report._cell(-math.inf) == '-inf'
    assert report._cell(math.nan) == 'n/a' and report._cell(None) == 'n/a'
    assert report._cell([1.0, 2.5]) == '(1.0000, 2.5000)'


def _vec(stamp_ns, values):
    msg = Vector3Stamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 10 ** 9)
    msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in values)
    return msg


def _realtime_bag(scenario, rng):
    """Return (BagData, messages) of a synthetic real-time run in the order of its bag."""
    period = int(round(scenario.plant.T * 1e9))
    base = 1_798_074_292_000_000_000
    t0 = base + 300_000_000
    order = []
    for i in range(scenario.steps + 40):
        stamp = base + 7_000_000 + i * period
        order.append((stamp + 1, '/reference', _vec(stamp, rng.normal(0.0, 0.3, 3))))
        if stamp >= t0:
            k = round((stamp - t0) / period)
            order.append((stamp + 2, '/reference_preview', preview_message(
                k, stamp * 1e-9, np.zeros((3, 3)), None)))
    for i in range(scenario.steps + 30):
        stamp = base + i * period + int(rng.integers(-200_000, 200_000))
        order.append((stamp, '/state', _vec(stamp, rng.normal(0.0, 0.2, 3))))
        order.append((stamp + int(rng.integers(1e6, 5e6)), '/control',
                      _vec(stamp, rng.normal(0.0, 0.5, 3))))
        order.append((stamp + int(rng.integers(1e6, 5e6)), '/estimate', estimate_message(
            i, stamp * 1e-9, float(rng.normal()), [0.0, 0.0, 0.0])))
        order.append((stamp + int(rng.integers(1e5, 5e6)), '/truth', truth_message(
            i, stamp * 1e-9, float(rng.normal()), rng.normal(0.0, 0.5, 3))))
    order.sort(key=lambda message: message[0])
    data = report.BagData([], 'mcap')
    data.messages = order
    for _, topic, _ in order:
        data.counts[topic] = data.counts.get(topic, 0) + 1
        data.types[topic] = report.ROBOT_INPUTS[topic[1:]]
    return data


class _Node:
    """Stands for the monitor's node: its callbacks are fed directly here."""

    def create_subscription(self, *args):
        return None


def test_real_time_report_pairs_as_bringups_monitor():
    """
    ``report`` of a real-time bag gives the numbers bringup's monitor gives the same messages.

    Both feed core.pairing (the patrol from t_0, the applied input, the reference at each
    state's time) and core.run_metrics; the monitor gets the messages through its callbacks.
    """
    from t3mpc_ros.graph.monitors import RealtimeMonitor
    scenario = scenario_from_mapping(load_scenario_mapping('chaotic'), 'chaotic')
    data = _realtime_bag(scenario, np.random.default_rng(7))
    samples = report.pair_samples(data, '', scenario, lockstep=False)
    monitor = RealtimeMonitor(_Node(), '', scenario)
    feed = {'/state': monitor._state, '/control': monitor._control,
            '/reference': monitor._reference, '/reference_preview': monitor._preview,
            '/estimate': monitor._estimate, '/truth': monitor._truth}
    for _, topic, msg in data.messages:
        feed[topic](msg)
    monitor.finish()
    assert samples.complete >= scenario.steps and samples.has_truth
    got, want = samples.run.result(), monitor.result()
    assert got['steps'] == scenario.steps
    assert json.dumps(got, sort_keys=True) == json.dumps(want, sort_keys=True)
    # The samples start at t_0 (0.3 s after the first state): not the approach before it.
    assert samples.run.trace.z_before is not None
    with pytest.raises(report.ReportError, match='not a multiple of T'):
        report.pair_samples(data, '', scenario, lockstep=True)
    del data.counts['/reference_preview']
    with pytest.raises(report.ReportError, match='reference_preview'):
        report.pair_samples(data, '', scenario, lockstep=False)


def test_the_states_plot_draws_the_reference_visibly_on_top(tmp_path, monkeypatch):
    """A state on its reference (lockstep) hid it: it is drawn dashed, above the state."""
    from t3mpc_ros import plots
    figures = []
    monkeypatch.setattr(plots, 'save', lambda fig, path, tight=True: figures.append(fig) or
                        str(path))
    t = np.linspace(0.0, 1.0, 50)
    z = np.stack([np.sin(t), np.cos(t), t], axis=1)
    plots.plot_run(tmp_path, t, z, z.copy(), np.zeros((50, 3)), 'on top', fhat=t, truth=t)
    states = figures[0]
    for ax in states.axes:
        state, reference = ax.get_lines()
        assert reference.get_label() == 'reference' and reference.get_linestyle() == '--'
        assert reference.get_zorder() > state.get_zorder()
        assert reference.get_linewidth() < state.get_linewidth()
