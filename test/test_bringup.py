"""
``bringup`` as a process: lockstep numbers equal ``simulate``'s, failures and signals.

Each test starts ``python -m t3mpc_ros.cli.bringup`` as a child (conftest's DDS settings, a
fresh ``--out`` directory per test) and looks at it from outside: its exit code and output,
its children (``/proc/<pid>/task/*/children`` and their command lines), the processes left
on the machine, and, for the namespaced real-time run, the ROS graph through a probe node.

Tolerances of the lockstep comparison.  The graph computes what ``ClosedLoop.step``
computes, in the same order, on the same doubles (messages carry float64 exactly; in robot
mode both map the unicycle command to chained inputs with ``command_to_chained``), so the
runs agree to the last bit; 1e-9 relative leaves room only for a last-bit difference in the
metric sums, nothing that a wrong pairing of samples or a lost sample could hide under
(they change the RMSE in the 2nd-4th digit).
"""

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Dict, List

from geometry_msgs.msg import Vector3Stamped
import pytest
from ros_helpers import (child_env, executor, has_topics, LineReader,  # noqa: F401
                         probe, ros_context, spin_until)
from t3mpc_ros.nodes.common import QOS_DATA
import yaml

ROOT = Path(__file__).resolve().parent.parent
NODES = ('reference', 'estimator', 'controller', 'plant')
# Wall-clock bound for a bringup to stop after a signal or a failure (its own grace periods
# are 5 s for SIGINT and 5 s for SIGTERM); only an upper bound, never waited for in full.
STOP_SEC = 30.0


class Bringup:
    """A bringup child process whose merged stdout/stderr is read on a thread."""

    def __init__(self, args: List[str], out: Path):
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 't3mpc_ros.cli.bringup', *args, '--out', str(out)],
            env=child_env(), cwd=out.parent, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)
        self.output = LineReader(self.proc.stdout)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait(self, timeout: float = STOP_SEC) -> int:
        code = self.proc.wait(timeout=timeout)
        self.output.wait_for(r'$^', timeout_sec=2.0)       # read to the end of the stream
        return code

    def text(self) -> str:
        return '\n'.join(self.output.lines)

    def children(self) -> Dict[str, int]:
        """Return node name -> pid of the node processes this bringup started."""
        found = {}
        for task in Path('/proc/{}/task'.format(self.pid)).iterdir():
            try:
                pids = (task / 'children').read_text().split()
            except FileNotFoundError:
                continue
            for pid in pids:
                argv = _cmdline(int(pid))
                for node in NODES:
                    if 't3mpc_ros.nodes.' + node in argv:
                        found[node] = int(pid)
        return found


@pytest.fixture
def bringups():
    """Start Bringup processes; stop any still running at the end (SIGINT, then SIGKILL)."""
    started: List[Bringup] = []

    def start(args: List[str], out: Path) -> Bringup:
        run = Bringup(args, out)
        started.append(run)
        return run

    yield start
    for run in started:
        if run.proc.poll() is None:
            run.proc.send_signal(signal.SIGINT)
            try:
                run.proc.wait(timeout=STOP_SEC)
            except subprocess.TimeoutExpired:
                run.proc.kill()
                run.proc.wait()
        # Only after a failed test can node processes of this run be left: end them by pid.
        for pid in _node_processes(str(run.out)):
            os.kill(pid, signal.SIGKILL)


def _cmdline(pid: int) -> List[str]:
    try:
        raw = Path('/proc/{}/cmdline'.format(pid)).read_bytes()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return []
    return raw.decode(errors='replace').split('\0')


def _node_processes(marker: str) -> List[int]:
    """Return the pids of live t3mpc_ros node processes whose command line holds marker."""
    pids = []
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            argv = ' '.join(_cmdline(int(entry.name)))     # a zombie's cmdline is empty
            if 't3mpc_ros.nodes.' in argv and marker in argv:
                pids.append(int(entry.name))
    return pids


def _wait_no_nodes(marker: str, timeout: float = STOP_SEC) -> List[int]:
    """Poll until no node process of that bringup is left; return those still there."""
    deadline = time.monotonic() + timeout
    while _node_processes(marker) and time.monotonic() < deadline:
        time.sleep(0.1)
    return _node_processes(marker)


def _wait_running(bringup: Bringup, probe, executor, topic: str = '/control'):  # noqa: F811
    """Wait until commands flow (every node is up and spinning) and return the children."""
    received = []
    probe.create_subscription(Vector3Stamped, topic, received.append, QOS_DATA)
    ok = spin_until(executor, lambda: len(received) >= 3 or bringup.proc.poll() is not None,
                    timeout_sec=60.0)
    assert ok and bringup.proc.poll() is None, bringup.text()
    children = bringup.children()
    assert sorted(children) == sorted(NODES), children
    return children


# --------------------------------------------------------------------------------------------
# Lockstep bringup == simulate
# --------------------------------------------------------------------------------------------

# Keys that only one side can know: bringup takes fallbacks and deadline misses from the
# controller's diagnostics (which count the command for the final state too, see
# test_result_has_the_controllers_fallbacks), does not see the solver's statuses, compute
# times or how far the limits moved the QP's first move (max_qp_clip: null in bringup),
# and adds its mode and namespace.
NOT_COMPARED = {'first_sample_s', 'last_sample_s', 'fallbacks', 'statuses',
                'compute_median_us', 'compute_p99_us', 'completed', 'stop_reason',
                'result_file', 'mode', 'namespace', 'controller_diagnostics',
                'deadline_misses', 'max_qp_clip',
                # simulate's verdict on its own run (divergence, fallback share, exit code)
                'diverged', 'divergence', 'fallback_share', 'max_fallback_share',
                'excessive_fallbacks', 'exit_code', 'fallback_steps',
                # simulate's note of refused standstill goals (the controller node WARNs)
                'refused_goals'}


def _compare(got, want, rel, abs_tol, where=''):
    if isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (a, b) in enumerate(zip(got, want)):
            _compare(a, b, rel, abs_tol, '{}[{}]'.format(where, i))
    elif isinstance(want, float) or isinstance(got, float):
        assert math.isclose(got, want, rel_tol=rel, abs_tol=abs_tol), (where, got, want)
    else:
        assert got == want, (where, got, want)


@pytest.mark.parametrize('scenario, rel, single', [
    ('chaotic', 1e-9, False), ('robot_feasible', 1e-9, False), ('chaotic', 1e-9, True),
    ('robot_feasible', 1e-9, True)],
    ids=['chaotic', 'robot_feasible', 'chaotic-single-process',
         'robot_feasible-single-process'])
def test_lockstep_bringup_matches_simulate(bringups, tmp_path, scenario, rel, single):
    duration = '2.5'        # 125 samples; the shipped settle time is 2.0 s
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', scenario, '--duration', duration] +
                   (['--single-process'] if single else []), out)
    # Node processes of this run (their parameter files are under its --out) while it
    # runs: the four children, or none when bringup composes the nodes in itself.
    seen = set()
    deadline = time.monotonic() + 120.0
    while run.proc.poll() is None and time.monotonic() < deadline:
        seen.update(_node_processes(str(out)))
        time.sleep(0.05)
    assert run.wait(timeout=120) == 0, run.text()
    assert len(seen) == (0 if single else len(NODES)), seen
    simulate = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.simulate', scenario, '--duration', duration,
         '--no-plots', '--out', str(tmp_path / 'simulate')], env=child_env(), cwd=tmp_path,
        capture_output=True, text=True, timeout=120)
    assert simulate.returncode == 0, simulate.stderr
    assert 'lockstep mode' in run.text()
    results = json.loads((out / 'result.json').read_text())
    assert isinstance(results, list) and len(results) == 1
    got = results[0]
    want = json.loads((tmp_path / 'simulate' / scenario / 'result.json').read_text())
    assert want['completed'] is True and want['steps'] == 125
    assert got['mode'] == 'lockstep' and got['namespace'] == '/'
    # fallbacks: the controller's counter from the last status it published as it shut
    # down (no QP fails in these scenarios, offline or in the graph).
    assert got['controller_diagnostics']['final'] is True
    assert got['fallbacks'] == got['controller_diagnostics']['fallbacks'] == \
        want['fallbacks'] == 0
    assert set(got) - NOT_COMPARED <= set(want)
    # Start-up and steady state: the first and the last sample at the monitor, in order.
    assert 0.0 < got['first_sample_s'] <= got['last_sample_s'], got
    compared = sorted(set(want) - NOT_COMPARED)
    assert {'rmse', 'rmse_after_settle', 'estimator_rmse', 'max_abs_u', 'steps'} <= \
        set(compared)
    for key in compared:
        _compare(got[key], want[key], rel, 1e-9, key)
    # The printed table is simulate's (same formatter, same numbers).
    table_row = next(line for line in simulate.stdout.splitlines()
                     if line.startswith(scenario + ' '))
    assert table_row in run.output.lines


def test_result_has_the_controllers_fallbacks(bringups, tmp_path):
    """
    result.json's and the table's fallbacks are the controller's counter, not a constant.

    With mpc.max_iter = 1 OSQP stops after one iteration (it checks for convergence only
    every 25 by default), so every step of the paper MPC falls back: simulate counts 125
    fallbacks in 125 steps (measured).  The controller counts the steps it computed: the
    125 of the run, and the command for the final state if it came before bringup stopped
    the nodes (computed, never applied; bringup stops as soon as the run is complete, so
    126 or 125), and its final status says so.  (A probe of this process listening for that
    status too missed it once on a loaded machine: it had not yet matched the short run's
    publisher; bringup's monitor is matched before the plant starts.)
    """
    data = yaml.safe_load((ROOT / 'config' / 'scenarios' / 'chaotic.yaml').read_text())
    data['name'] = 'fallbacks'
    data['mpc']['max_iter'] = 1
    scenario = tmp_path / 'fallbacks.yaml'
    scenario.write_text(yaml.safe_dump(data))
    out = tmp_path / 'bringup'
    # --single-process: 2 s instead of 8 (no node processes to start); the multi-process
    # path of the final status is checked by the lockstep and signal tests.
    run = bringups(['--scenario', str(scenario), '--duration', '2.5', '--single-process'],
                   out)
    # Every step fell back: more than max_fallback_share (docs/errors.md), exit 4.
    assert run.wait(timeout=120) == 4, run.text()
    (result,) = json.loads((out / 'result.json').read_text())
    status = result['controller_diagnostics']
    assert status['final'] is True
    steps = int(status['steps'])
    assert steps in (125, 126)
    assert result['fallbacks'] == int(status['fallbacks']) == steps
    assert result['deadline_misses'] == int(status['deadline_misses'])
    row = next(line for line in run.output.lines if line.startswith('fallbacks '))
    assert row.split()[10] == str(steps), row
    assert ("(/: fallbk = the controller's QP fallbacks over the {} steps it computed, "
            'from its final /diagnostics status)'.format(steps)) in run.output.lines


def test_realtime_bringup_is_close_to_lockstep(bringups, tmp_path):
    """
    Real time, separate processes: the patrol starts when the loop is closed, and tracks.

    robot_perturbed over 6 s (300 samples; settling 2 s).  The run is counted from the
    reference's start, so it has exactly the scenario's samples; every sample's command is
    the one stamped like its state (few or none missing).  Quality: RMSE after settling
    within 3 x the lockstep (= simulate) figure per chained state, a loose bound that holds
    on a loaded machine (the benchmark measures the real ratio: ``benchmark realtime``).
    Start-up waiting is reported apart from watchdog trips, and CPU per node process is
    measured over the patrol.
    """
    duration = '6'
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', 'robot_perturbed', '--realtime', '--duration', duration],
                   out)
    assert run.wait(timeout=240) == 0, run.text()
    simulate = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.simulate', 'robot_perturbed', '--duration',
         duration, '--no-plots', '--out', str(tmp_path / 'simulate')], env=child_env(),
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert simulate.returncode == 0, simulate.stderr
    (got,) = json.loads((out / 'result.json').read_text())
    want = json.loads((tmp_path / 'simulate' / 'robot_perturbed' / 'result.json').read_text())
    assert got['mode'] == 'realtime' and got['steps'] == want['steps'] == 300
    for state, (rt, ls) in enumerate(zip(got['rmse_after_settle'], want['rmse_after_settle'])):
        assert rt <= 3.0 * ls, (state, got['rmse_after_settle'], want['rmse_after_settle'])
    assert got['missed_commands'] <= 30, got['missed_commands']
    # Start-up is measured from the process start to the first state (a number of seconds
    # within the run's wall time, not a speed figure).
    assert 0.0 < got['first_sample_s'] < 240.0, got['first_sample_s']
    # Every command the robot got respects its limits, the first one of the patrol
    # included (the robot is already moving then: its rates are taken from the command
    # before, not from rest).
    for key in ('max_speed_violation', 'max_omega_violation', 'max_accel_violation',
                'max_alpha_violation', 'max_wheel_violation'):
        assert got[key] <= 1e-6, (key, got[key])
    status = got['controller_diagnostics']
    assert status['final'] is True
    assert {'startup_stale', 'watchdog', 'latency_median_ms', 'latency_p99_ms'} <= set(status)
    assert set(got['cpu']['per_node']) == set(NODES)
    assert all(share > 0.0 for share in got['cpu']['per_node'].values())
    assert got['cpu']['monitor'] > 0.0          # bringup's own process, reported apart


def test_record_writes_a_bag_and_its_report(bringups, tmp_path):
    # bringup --record: the recorder subscribes before the plant starts, so the bag holds
    # every sample, and the report read back from the bag equals bringup's own numbers.
    run = bringups(['--scenario', 'chaotic', '--duration', '2.5', '--record',
                    str(tmp_path / 'bags')], tmp_path / 'bringup')
    assert run.wait(timeout=120) == 0, run.text()
    bags = [p for p in (tmp_path / 'bags').iterdir() if not p.name.endswith('_report')]
    assert len(bags) == 1 and (bags[0] / 'metadata.yaml').is_file()
    report_dir = bags[0].with_name(bags[0].name + '_report')
    assert (report_dir / 'report.md').is_file()
    assert 'report: ' in run.text() and str(report_dir.name) in run.text()
    mine = json.loads((tmp_path / 'bringup' / 'result.json').read_text())[0]
    report = json.loads((report_dir / 'result.json').read_text())[0]
    assert report['steps'] == mine['steps'] == 125
    for key in ('rmse', 'rmse_after_settle', 'estimator_rmse'):
        _compare(report[key], mine[key], 1e-9, 1e-12, key)


def test_realtime_record_report_equals_bringup(bringups, tmp_path):
    """
    A real-time run's result.json and the report of its bag agree (one sample pairing).

    bringup's monitor and report feed the same pairing (core.pairing) with the messages
    each received (the monitor live, the recorder's bag in its order) and take the same
    running figures (core.run_metrics): the same samples give the same bits.  (Before, the
    report closed a sample at each control message, from the recording's first, with the
    newest reference: a 20 s chaotic run gave x1 0.0196 where bringup gave 0.0022.)
    """
    run = bringups(['--scenario', 'chaotic', '--realtime', '--duration', '4', '--record',
                    str(tmp_path / 'bags')], tmp_path / 'bringup')
    assert run.wait(timeout=240) == 0, run.text()
    bags = [p for p in (tmp_path / 'bags').iterdir() if not p.name.endswith('_report')]
    report = json.loads((bags[0].with_name(bags[0].name + '_report') /
                         'result.json').read_text())[0]
    mine = json.loads((tmp_path / 'bringup' / 'result.json').read_text())[0]
    assert report['mode'] == mine['mode'] == 'realtime'
    assert report['steps'] == mine['steps'] == 200
    for key in ('rmse', 'rmse_after_settle', 'estimator_rmse', 'estimator_rmse_after_settle',
                'max_abs_u', 'max_bound_violation', 'max_output_violation'):
        _compare(report[key], mine[key], 1e-9, 1e-12, key)


# --------------------------------------------------------------------------------------------
# Failures and signals
# --------------------------------------------------------------------------------------------

def test_a_child_that_dies_makes_bringup_fail_naming_it(bringups, probe, executor,  # noqa: F811
                                                        tmp_path):
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', 'chaotic', '--duration', '60'], out)
    children = _wait_running(run, probe, executor)
    victim = children['estimator']
    os.kill(victim, signal.SIGKILL)
    assert run.wait() == 1, run.text()
    assert 'bringup: node /estimator (pid {}) exited with code -9'.format(victim) in \
        run.output.lines, run.text()
    assert _wait_no_nodes(str(out)) == []
    assert 'Traceback' not in run.text()


def test_a_recorder_that_dies_fails_the_run_naming_its_bag(  # noqa: F811
        bringups, probe, executor, tmp_path):  # noqa: F811
    """
    A requested recording that failed fails the run: the recorder killed mid-run.

    Its bag is left unclosed (no metadata.yaml); bringup stops the run, exits 1 and says in
    one line which bag and that ``recorder --recover`` restores it.
    """
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', 'chaotic', '--duration', '60', '--record',
                    str(tmp_path / 'bags')], out)
    _wait_running(run, probe, executor)
    (recorder,) = [pid for pid in _node_processes(str(tmp_path / 'bags'))
                   if 't3mpc_ros.nodes.recorder' in _cmdline(pid)]
    os.kill(recorder, signal.SIGKILL)
    assert run.wait() == 1, run.text()
    (bag,) = (tmp_path / 'bags').iterdir()
    assert not (bag / 'metadata.yaml').exists()
    lines = [line for line in run.output.lines if line.startswith('bringup: the recording')]
    assert len(lines) == 1, run.text()
    assert 'pid {}'.format(recorder) in lines[0] and str(bag) in lines[0], lines
    assert '`recorder --recover {}`'.format(bag) in lines[0], lines
    assert _wait_no_nodes(str(out)) == [] and 'Traceback' not in run.text()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_signal_stops_everything_cleanly(bringups, probe, executor, tmp_path,  # noqa: F811
                                           sig):
    """SIGINT or SIGTERM: every child stops, exit code 128 + signal (bringup's docstring)."""
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', 'chaotic', '--duration', '60'], out)
    children = _wait_running(run, probe, executor)
    assert sorted(_node_processes(str(out))) == sorted(children.values())
    run.proc.send_signal(sig)
    assert run.wait() == 128 + sig, run.text()
    assert 'bringup: stopped by {}'.format(sig.name) in run.output.lines
    assert _wait_no_nodes(str(out)) == []
    # Every node shut down without a traceback, and the partial run is reported, with the
    # controller's final counters.
    assert 'Traceback' not in run.text()
    results = json.loads((out / 'result.json').read_text())
    assert len(results) == 1 and results[0]['steps'] > 0
    assert results[0]['controller_diagnostics']['final'] is True


def test_children_die_with_a_killed_bringup(bringups, probe, executor, tmp_path):  # noqa: F811
    """SIGKILL leaves bringup no chance to clean up: PR_SET_PDEATHSIG ends the children."""
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', 'chaotic', '--duration', '60'], out)
    children = _wait_running(run, probe, executor)
    assert sorted(_node_processes(str(out))) == sorted(children.values())
    run.proc.kill()
    assert run.wait() == -signal.SIGKILL
    assert _wait_no_nodes(str(out)) == []


def test_two_robots_in_real_time_get_namespaced_sets(bringups, probe, executor,  # noqa: F811
                                                     tmp_path):
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', 'chaotic', '--robots', '2', '--realtime', '--duration',
                    '120'], out)
    expected = {}
    for ns in ('/robot1', '/robot2'):
        for topic, kind in (('state', 'Vector3Stamped'), ('reference', 'Vector3Stamped'),
                            ('control', 'Vector3Stamped'), ('reference_preview',
                                                            'Float64MultiArray'),
                            ('estimate', 'Float64MultiArray'), ('truth',
                                                                'Float64MultiArray')):
            package = 'geometry_msgs' if kind == 'Vector3Stamped' else 'std_msgs'
            expected['{}/{}'.format(ns, topic)] = '{}/msg/{}'.format(package, kind)
    wanted_nodes = {(node, ns) for node in NODES for ns in ('/robot1', '/robot2')}
    # A real-time controller publishes zeros until its inputs arrive; a non-zero command
    # shows that the robot's whole set runs.
    moving = {'/robot1': [], '/robot2': []}
    for ns, items in moving.items():
        probe.create_subscription(
            Vector3Stamped, ns + '/control',
            lambda msg, items=items: items.append(msg) if msg.vector.x or msg.vector.y
            else None, QOS_DATA)

    def ready():
        return (has_topics(probe, expected) and all(moving.values()) and
                wanted_nodes <= set(probe.get_node_names_and_namespaces()))

    assert spin_until(executor, lambda: ready() or run.proc.poll() is not None,
                      timeout_sec=90.0), run.text()
    assert run.proc.poll() is None, run.text()
    graph = dict(probe.get_topic_names_and_types())
    assert not any(name in graph for name in ('/state', '/control', '/clock'))
    assert len(_node_processes(str(out))) == 8
    run.proc.send_signal(signal.SIGINT)
    assert run.wait() == 128 + signal.SIGINT, run.text()
    assert 'real-time mode' in run.text()
    assert _wait_no_nodes(str(out)) == []
    assert 'Traceback' not in run.text()
    # The stop path ran to the end and reported per robot.  How many robots have samples
    # depends on how soon bringup's own monitor discovered the plants (it waits for the
    # reference, estimate and control publishers only), so only their labels are checked.
    results = json.loads((out / 'result.json').read_text())
    assert isinstance(results, list)
    assert {r['namespace'] for r in results} <= {'/robot1', '/robot2'}
    assert all(r['mode'] == 'realtime' for r in results)


def test_a_fleet_composed_per_robot_runs_each_patrol(bringups, tmp_path):
    """
    --per-robot: one process per robot hosting its four nodes; every patrol runs through.

    Two robots on robot_perturbed for 3 s (150 samples each): each robot's result is the
    real-time patrol from its first state (the plants start together once both processes
    are up), with its process's CPU, every command inside the input bounds, and RMSE after
    settling within 3 x lockstep (a loose bound for a loaded machine).
    """
    out = tmp_path / 'bringup'
    run = bringups(['--scenario', 'robot_perturbed', '--robots', '2', '--realtime',
                    '--per-robot', '--duration', '3'], out)
    assert run.wait(timeout=240) == 0, run.text()
    results = json.loads((out / 'result.json').read_text())
    assert sorted(r['namespace'] for r in results) == ['/robot1', '/robot2']
    simulate = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.simulate', 'robot_perturbed', '--duration', '3',
         '--no-plots', '--out', str(tmp_path / 'simulate')], env=child_env(),
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert simulate.returncode == 0, simulate.stderr
    want = json.loads((tmp_path / 'simulate' / 'robot_perturbed' / 'result.json').read_text())
    for got in results:
        assert got['mode'] == 'realtime' and got['steps'] == 150
        assert got['cpu']['scope'] == 'robot process' and got['cpu']['total'] > 0.0
        assert got['max_bound_violation'] <= 1e-6, got['max_bound_violation']
        assert got['controller_diagnostics']['final'] is True
        for rt, ls in zip(got['rmse_after_settle'], want['rmse_after_settle']):
            assert rt <= 3.0 * ls, (got['namespace'], got['rmse_after_settle'],
                                    want['rmse_after_settle'])
    assert 'Traceback' not in run.text()


@pytest.mark.parametrize('flags', [['--per-kind', '--per-robot'],
                                   ['--single-process', '--per-robot']],
                         ids=['per-kind', 'single-process'])
def test_two_compositions_at_once_are_refused(bringups, tmp_path, flags):
    run = bringups(['--scenario', 'robot_perturbed', '--robots', '2', '--realtime'] + flags,
                   tmp_path / 'bringup')
    assert run.wait(timeout=60) == 2
    text = run.text().strip()
    assert 'are different compositions of the graph; choose one' in text, text
    assert len(text.splitlines()) == 1, text


def _bad_scenario(tmp_path: Path, mistake: str) -> Path:
    data = yaml.safe_load((ROOT / 'config' / 'scenarios' / 'chaotic.yaml').read_text())
    if mistake == 'ny':
        data['mpc']['ny'] = 0
    else:
        data['bogus_key'] = 1.0
    path = tmp_path / 'bad_scenario.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize('args, fragments', [
    (['--scenario', 'no_such_scenario'], ['no_such_scenario']),
    (['--scenario', '{ny}'], ['PaperMPCSettings.ny = 0 is invalid', 'an integer in [1, ']),
    (['--scenario', '{key}'], ['bad_scenario.yaml: unknown key(s) bogus_key']),
    (['--robots', '2'], ['--robots 2 needs --realtime']),
    (['--robots', '0'], ['--robots must be >= 1']),
    (['--duration', '-1'], ['--duration must be a positive number']),
], ids=['unknown-scenario', 'invalid-field', 'unknown-key', 'robots-without-realtime',
        'no-robots', 'negative-duration'])
def test_bad_arguments_exit_2_with_a_clear_message(tmp_path, args, fragments):
    args = [str(_bad_scenario(tmp_path, a[1:-1])) if a.startswith('{') else a for a in args]
    result = subprocess.run(
        [sys.executable, '-m', 't3mpc_ros.cli.bringup', *args, '--out', str(tmp_path / 'out')],
        env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.startswith('bringup: '), result.stderr
    for fragment in fragments:
        assert fragment in result.stderr, result.stderr
    assert 'Traceback' not in result.stderr
    assert not (tmp_path / 'out').exists()          # nothing was started or written


@pytest.mark.parametrize('gaps', ['plan', 'hold'])
def test_state_gaps_reach_the_controller_and_the_bridge(tmp_path, gaps):
    # --state-gaps: the controller's state_gaps and the bridge's fill_state_gaps agree (a
    # controller that counts on the plan's next move needs a bridge that sends it).
    from t3mpc_ros.cli.files import load_scenario_mapping
    from t3mpc_ros.core.scenario import scenario_from_mapping
    from t3mpc_ros.graph.params import write_link_key, write_params, write_radio_files
    scenario = scenario_from_mapping(load_scenario_mapping('robot_chaotic'), 'robot_chaotic')
    files = write_params(scenario, '', False, tmp_path / 'params', state_gaps=gaps)
    files.update(write_radio_files(scenario, '', tmp_path / 'radio',
                                   write_link_key(tmp_path / 'key'), gaps == 'plan'))

    def values(path):
        with open(path, encoding='utf-8') as handle:
            return next(iter(yaml.safe_load(handle).values()))['ros__parameters']

    assert values(files['controller'])['state_gaps'] == gaps
    assert values(files['serial_bridge'])['fill_state_gaps'] is (gaps == 'plan')
