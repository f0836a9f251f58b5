"""
``benchmark``: the subcommand dispatch, bad arguments and the real-time summary.

The runs themselves are bringup's (test_bringup's real-time test); here the summary is
checked on results written the way bringup writes them, and bad arguments give one line
and exit code 2 before anything is started.
"""

import subprocess
import sys

import pytest
from ros_helpers import child_env
from t3mpc_ros.bench import realtime as benchmark
from t3mpc_ros.cli import benchmark as benchmark_cli


def _result(rmse, steps=1000, **status):
    values = {'steps': steps, 'deadline_misses': 0, 'watchdog': 0, 'startup_stale': 0,
              'fallbacks': 0, 'final': True}
    values.update(status)
    return {'rmse_after_settle': rmse, 'controller_diagnostics': values, 'steps': steps,
            'missed_commands': 0, 'drive_limited': status.pop('drive_limited', 0),
            'cpu': {'total': 0.2, 'scope': 'node processes', 'monitor': 0.125},
            'max_bound_violation': status.pop('violation', 0.0)}


def test_summary_is_ratios_to_lockstep_and_run_totals():
    lockstep = {'rmse_after_settle': [0.01, 0.5, 0.02]}
    results = [
        _result([0.01, 0.5, 0.04], latency_median_ms=1.0, latency_p99_ms=3.0,
                deadline_misses=5, watchdog=1, fallbacks=2, violation=0.25, drive_limited=3),
        _result([0.03, 0.5, 0.02], latency_median_ms=2.0, latency_p99_ms=9.0,
                deadline_misses=15, startup_stale=40),
        _result([None, None, None], steps=0)]      # a robot of an incomplete run
    row = benchmark.summarize('robot_perturbed', 2, results, lockstep)
    assert row['ratio_median'] == pytest.approx([2.0, 1.0, 1.5])
    assert row['ratio_worst'] == pytest.approx([3.0, 1.0, 2.0])
    assert row['latency_median_ms'] == 1.5 and row['latency_p99_ms'] == 9.0
    assert row['samples'] == 2000 and row['deadline_misses'] == 20
    assert row['deadline_miss_share'] == pytest.approx(0.01)
    assert row['watchdog_after_start'] == 1 and row['startup_stale'] == 40
    assert row['fallbacks'] == 2 and row['cpu_per_robot'] == pytest.approx(0.2)
    assert row['monitor_cpu'] == 0.125     # bringup's process, once per run, not per robot
    assert row['all_final'] is True and row['max_bound_violation'] == 0.25
    assert row['drive_limited'] == 3          # the robots' sum
    line = benchmark.table([dict(row, compose='per-kind')], (1.0, 2.0, 3.0)).splitlines()[-1]
    assert line.startswith('| robot_perturbed | 2 | per-kind | 2.00 / 1.00 / 1.50 |')
    assert '| 20.0 (12.5) |' in line
    assert line.endswith('| 1 | 2 | 0.250 | 3 |')


def test_cpu_hog_runs_beside_each_run_and_stops_after(tmp_path, monkeypatch):
    """--cpu-hog: a busy-loop child exists while bringup runs, and not after."""
    from pathlib import Path
    import os

    def hogs():
        found = []
        for entry in Path('/proc').iterdir():
            if entry.name.isdigit():
                try:
                    argv = (entry / 'cmdline').read_bytes().split(b'\0')
                    ppid = (entry / 'stat').read_text().rsplit(')', 1)[1].split()[1]
                except OSError:
                    continue
                if benchmark.HOG.encode() in argv and int(ppid) == os.getpid():
                    found.append(int(entry.name))
        return found

    seen = []

    def fake_run(cmd, what, log, check=True):
        seen.append(hogs())
        return 'not run'

    monkeypatch.setattr(benchmark, '_run', fake_run)
    for hog in (True, False):
        benchmark.realtime_results('robot_perturbed', 1, 1.0, 'processes',
                                   tmp_path / str(hog), hog=hog)
    assert len(seen[0]) == 1 and seen[1] == []
    assert hogs() == []


@pytest.mark.parametrize('args, fragment', [
    ([], 'benchmark: no subcommand; choose one of: realtime, compute, graph'),
    (['bogus'], "benchmark: unknown subcommand 'bogus'"),
    (['realtime', '--robots', '1,x'], "--robots '1,x' is invalid"),
    (['realtime', '--robots', '0'], "--robots '0' is invalid"),
    (['realtime', '--duration', '-1'], '--duration must be > 0 s, got -1.0'),
], ids=['none', 'unknown', 'not-a-number', 'zero-robots', 'negative-duration'])
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, fragment):
    result = subprocess.run([sys.executable, '-m', 't3mpc_ros.cli.benchmark', *args,
                             *(['--out', str(tmp_path / 'out')] if args[:1] == ['realtime']
                               else [])],
                            env=child_env(), cwd=tmp_path, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert fragment in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / 'out').exists()


def test_auto_composition_is_processes_for_one_robot_and_per_robot_for_a_fleet():
    assert benchmark.compose_for('auto', 1) == 'processes'
    assert benchmark.compose_for('auto', 5) == 'per-robot'
    assert benchmark.compose_for('single', 5) == 'single'


def test_compute_is_a_subcommand_and_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit) as stop:
        benchmark_cli.main(['compute', '--no-such-option'])
    assert stop.value.code == 2
    assert 'benchmark compute' in capsys.readouterr().err


@pytest.mark.parametrize('flag', ['--json', '--markdown'])
def test_compute_writes_into_out_like_its_siblings_and_has_no_file_flags(flag, capsys):
    # One way: --out DIR (compute.json, compute.md), as realtime and graph take.
    with pytest.raises(SystemExit) as stop:
        benchmark_cli.main(['compute', flag, 'x'])
    assert stop.value.code == 2 and flag in capsys.readouterr().err


def test_compute_refuses_an_unusable_out_before_running(tmp_path, capsys):
    occupied = tmp_path / 'a_file'
    occupied.write_text('')
    assert benchmark_cli.main(['compute', '--quick', '--out', str(occupied)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('benchmark compute: --out {}'.format(occupied))


# ---------------------------------------------- the shared median / p99 and the table cell
def test_median_and_p99_are_numpys_and_skip_missing_values():
    import math
    import numpy as np
    from t3mpc_ros.core.stats import median, median_p99
    assert median([3.0, None, 1.0, 2.0]) == 2.0
    assert median([4.0, 1.0, 3.0, 2.0]) == 2.5             # the mean of the middle two
    assert median([None]) is None and median([]) is None
    values = np.random.default_rng(1).exponential(size=501)
    med, p99 = median_p99(values, 1e6)
    assert med == float(np.median(values)) * 1e6
    assert p99 == float(np.percentile(values, 99)) * 1e6
    assert all(math.isnan(v) for v in median_p99([]))


@pytest.mark.parametrize('value, kwargs, text', [
    (None, {}, 'n/a'), (float('nan'), {}, 'n/a'), (float('inf'), {}, 'inf'),
    (-float('inf'), {}, '-inf'), (0.123456, {}, '0.1235'), (0.123456, {'digits': 2}, '0.12'),
    (3, {}, '3'), ('robot', {}, 'robot'), ([0.5, None, 2], {'digits': 1}, '(0.5, n/a, 2)'),
    (1.234e-5, {'exponent_below': 1e-3}, '1.2e-05'), (0.0, {'exponent_below': 1e-3}, '0.0000'),
    (0.002, {'exponent_below': 1e-3}, '0.0020'),
])
def test_one_table_cell_format(value, kwargs, text):
    from t3mpc_ros.output import cell
    assert cell(value, **kwargs) == text


def test_compare_keeps_its_number_format():
    from t3mpc_ros.offline.compare_table import num
    assert [num(v) for v in (0.01244, 2.5e-4, 0.0, float('inf'), float('nan'))] == \
        ['0.0124', '2.5e-04', '0.0000', 'n/a', 'n/a']


@pytest.mark.parametrize('compose, processes', [('processes', 3), ('one', 1)])
def test_transport_floor_answers_the_states_and_reports_its_figures(tmp_path, compose,
                                                                    processes):
    # bench_floor: the graph's shape with nothing computed; each state is answered by a
    # command carrying its stamp, and the sink measures the latency of those answers.
    from t3mpc_ros.bench.floor import floor
    result = floor(compose, 2.0, tmp_path)
    assert result['compose'] == compose and result['processes'] == processes
    # 100 states in 2 s; the first ones may go before every reader matched (a loaded
    # machine), but most are answered, each latency positive and the order consistent.
    assert 50 <= result['samples'] <= 100, result
    assert 0.0 < result['latency_median_ms'] <= result['latency_p99_ms'] <= \
        result['latency_max_ms'], result
    assert result['cpu_share'] > 0.0, result
    assert (tmp_path / 'floor_{}.log'.format(compose)).is_file()


def test_graph_quick_runs_every_composition_and_writes_every_figure(tmp_path):
    """Quick mode of `benchmark graph`: three lockstep compositions and a soak, all written."""
    import json
    from t3mpc_ros.bench import graph as bench_graph
    out = tmp_path / 'graph'
    result = subprocess.run([sys.executable, '-m', 't3mpc_ros.cli.benchmark', 'graph', '--quick',
                             '--out', str(out)], env=child_env(), cwd=tmp_path,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((out / 'graph.json').read_text())
    assert report['mode'] == 'quick' and report['scenario'] == 'chaotic'
    assert set(report['machine']) >= {'python_1e6_additions_ms', 'numpy_matvec_32_us',
                                      'load_average_at_start', 'load_average_at_end'}
    assert [row['composition'] for row in report['rows']] == list(bench_graph.COMPOSITIONS)
    for row in report['rows']:
        (run,) = row['runs']
        # A whole 3 s run: 150 samples, and first sample < last sample < exit.
        assert run['steps'] == 150
        assert 0.0 < run['first_sample_s'] < run['last_sample_s'] < run['wall_s']
        for key in ('wall_s', 'first_sample_s', 'steady_x_real_time', 'ms_per_sample',
                    'cpu_ms_per_sample', 'shutdown_s'):
            assert row[key] == run[key] and row[key] > 0.0, (row['composition'], key)
    soak = report['soak']
    assert soak['simulated_s'] == 10.0 and soak['steps'] == 500
    # bringup's own process and the four node processes were sampled over the run.
    assert set(soak['processes']) == {'bringup', 'reference', 'estimator', 'controller',
                                      'plant'}
    for label, figures in soak['processes'].items():
        assert figures is not None and figures['samplings'] >= 2, label
        assert 0.0 < figures['start_mib'] <= figures['peak_mib'], label
        assert figures['end_mib'] <= figures['peak_mib'], label
    assert soak['monitor_bytes_per_sample'] > 0.0 and soak['steady_x_real_time'] > 0.0
    assert soak['cpu_ms_per_sample'] > 0.0
    text = (out / 'graph.md').read_text()
    assert text in result.stdout and 'Machine reference' in text
    for name in list(bench_graph.COMPOSITIONS) + ['controller', 'plant', 'bringup']:
        assert '| {} |'.format(name) in text, name


def test_rss_summary_is_the_window_between_the_first_and_the_last_sample():
    from t3mpc_ros.bench import graph as bench_graph
    samples = [[0.5, 1000], [2.0, 1024], [3.0, 2048], [4.0, 3072], [5.0, 5120], [9.0, 100]]
    figures = bench_graph.summarize_rss(samples, 1.0, 5.0, 1800.0)
    # start 1 MiB, end 5 MiB over half a simulated hour: 8 MiB/h; the second half (the
    # middle sampling is at 3.0 s, 2 MiB): 2 x 3 MiB per half hour = 12 MiB/h.
    assert figures['start_mib'] == 1.0 and figures['end_mib'] == 5.0
    assert figures['peak_mib'] == 5.0 and figures['samplings'] == 4
    assert figures['growth_mib_per_h'] == 8.0 and figures['late_growth_mib_per_h'] == 12.0
    assert bench_graph.summarize_rss(samples, 8.0, 9.5, 1800.0) is None


def test_steady_state_is_the_stepping_between_the_first_and_the_last_sample():
    from t3mpc_ros.bench import graph as bench_graph
    run = {'first_sample_s': 2.0, 'last_sample_s': 4.495, 'steps': 500, 'wall_s': 5.0}
    figures = bench_graph.steady_state(10.0, run)
    # 499 samples of 20 ms (9.98 s simulated) in 2.495 s of wall time.
    assert figures['steady_x_real_time'] == 4.0 and figures['ms_per_sample'] == 5.0
    assert figures['shutdown_s'] == pytest.approx(0.505)
    assert bench_graph.steady_state(10.0, dict(run, last_sample_s=None))[
        'steady_x_real_time'] is None


def test_cpu_per_sample_interpolates_between_the_first_and_the_last_sample():
    from t3mpc_ros.bench import graph as bench_graph
    cpu = [[1.0, 0.5], [2.0, 1.0], [4.0, 3.0], [6.0, 4.0]]
    run = {'first_sample_s': 1.5, 'last_sample_s': 5.0, 'steps': 101}
    # CPU 0.75 s at 1.5 s, 3.5 s at 5.0 s: 2.75 s over 100 samples.
    assert bench_graph.cpu_per_sample(cpu, run) == pytest.approx(27.5)
    assert bench_graph.cpu_per_sample(cpu, dict(run, last_sample_s=7.0)) is None


def test_radio_rows_count_fallbacks_by_cause_and_show_the_delay():
    from t3mpc_ros.bench.radio import fallback_causes, radio_row, radio_table
    assert fallback_causes('fallback_run_time_limit_reached=63 solved=900 '
                           'fallback_interrupted=1 solved inaccurate=12') == {
        'run_time_limit_reached': 63, 'interrupted': 1}
    assert fallback_causes('') == {}
    result = {'rmse_after_settle': [0.02, 0.8, 0.03],
              'controller_diagnostics': {'delay_samples': 2, 'fallbacks': 3, 'steps': 1000,
                                         'state_gaps': 99,
                                         'statuses': 'fallback_max_iter_reached=3 solved=997',
                                         'compute_p99_us': 4200.0, 'latency_median_ms': 4.1,
                                         'latency_p99_ms': 9.0},
              'link_delay': {'median': 2, 'p90': 3, 'histogram': '2:700 3:150'}}
    row = radio_row('robot_perturbed', 'auto', result,
                    {'rmse_after_settle': [0.01, 0.8, 0.02]}, None)
    assert row['ratio'] == pytest.approx([2.0, 1.0, 1.5])
    assert row['fallback_causes'] == {'max_iter_reached': 3} and row['compensated'] == 2
    line = radio_table([row], (1.0, 2.0, 3.0), 90.0).splitlines()[-1]
    assert line.startswith('| robot_perturbed | auto | 2 | 99 plan | 0.0200 / 0.8000 / 0.0300 |')
    assert '| 2.00 / 1.00 / 1.50 | 0.0100 / 0.0000 / 0.0100 |' in line
    assert '2 / 3 (2:700 3:150)' in line and '3 (max_iter_reached 3)' in line
    assert '| 4.2 | 4.1 / 9.0 |' in line
    # A run with no result keeps its row, marked.
    empty = radio_row('robot_feasible', '0', {}, {'rmse_after_settle': [0.1, 0.1, 0.1]},
                      'exited with code 3', 'hold')
    assert '| robot_feasible (incomplete) | 0 | n/a | n/a hold |' in radio_table(
        [empty], (0.0, 0.0, 0.0), None)
