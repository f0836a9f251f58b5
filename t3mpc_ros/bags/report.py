"""
The report of a recorded run, from its bag alone: the trace per robot, its numbers, report.md.

:func:`report_bag` reads the bag (:mod:`t3mpc_ros.bags.reader`), pairs its messages into the
per-sample trace as bringup's monitor does, and writes result.json, report.md and the plots
(what it reports and how it pairs: :mod:`t3mpc_ros.cli.report`).  No rclpy.
"""

from dataclasses import dataclass
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from t3mpc_ros.bags.reader import (bag_namespace, BagData, read_bag, ReportError, REQUIRED,
                                   ROBOT_INPUTS, SCENARIO_TOPIC, VECTOR)
from t3mpc_ros.cli.errors import InputError
from t3mpc_ros.cli.files import load_scenario_mapping
from t3mpc_ros.core.pairing import LockstepPairing, RealtimePairing, sample_index
from t3mpc_ros.core.run_metrics import RunMetrics
from t3mpc_ros.core.scenario import Scenario, scenario_from_mapping, Trace, with_overrides
from t3mpc_ros.core.settings import SettingsError
from t3mpc_ros.nodes.layouts import parse_estimate, parse_preview, parse_truth
from t3mpc_ros.nodes.status import FINAL_KEY, published_counts, status_values
from t3mpc_ros.output import cell as _cell, json_safe
import yaml


#: A lockstep stamp is t_k = k T rounded to the ns, so |stamp / T - k| <= 0.5 ns / T.
_ALIGNMENT = 1e-6
# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# The trace
# --------------------------------------------------------------------------------------------

def robot_namespaces(data: BagData) -> List[str]:
    """Return the namespaces ('' for the root) that have a Vector3Stamped ``state`` topic."""
    spaces = [bag_namespace(t, 'state') for t in data.topics if data.types[t] == VECTOR]
    return sorted(ns for ns in spaces if ns is not None)


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _vector(msg) -> np.ndarray:
    return np.array([msg.vector.x, msg.vector.y, msg.vector.z], dtype=np.float64)


@dataclass
class Samples:
    """One robot's samples paired from a bag: their figures and trace, and how they paired."""

    run: RunMetrics             # the figures (and the trace, for the plots)
    complete: int               # samples paired (at most the scenario's are taken)
    resent: int = 0             # messages of a sample already recorded (lockstep re-sends)
    rejected: int = 0           # arrays with a wrong layout
    has_truth: bool = True


def _check_topics(data: BagData, ns: str, lockstep: bool) -> bool:
    """Raise ReportError when a needed topic is missing; return whether truth is recorded."""
    prefix = ns + '/'
    required = REQUIRED + (() if lockstep else ('reference_preview',))
    missing = [name for name in required if data.counts.get(prefix + name, 0) == 0 or
               data.types.get(prefix + name) != ROBOT_INPUTS[name]]
    if missing:
        raise ReportError('robot {}: the bag has no messages on {} (a {} report needs {} of '
                          'types {}); its topics: {}'.format(
                              ns or '/', ', '.join(prefix + m for m in missing),
                              'lockstep' if lockstep else 'real-time',
                              ', '.join(prefix + m for m in required),
                              ', '.join(sorted({ROBOT_INPUTS[m] for m in required})),
                              ', '.join(data.topics)))
    return data.counts.get(prefix + 'truth', 0) > 0


def _feed_lockstep(data: BagData, prefix: str, T: float, pairing: LockstepPairing,
                   run: RunMetrics) -> int:
    """Feed the bag's messages to the lockstep pairing; return the rejected arrays."""
    rejected = 0
    for _, topic, msg in data.messages:
        name = topic[len(prefix):] if topic.startswith(prefix) else None
        if name not in pairing.names:
            continue
        try:
            if name == 'estimate':
                k, _, value, _ = parse_estimate(msg)
            elif name == 'truth':
                k, _, value, _ = parse_truth(msg)
            else:
                t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                k, value = sample_index(t, T), _vector(msg)
                if abs(t / T - k) > _ALIGNMENT:
                    raise ReportError('{}: stamp {:.9f} s is not a multiple of T = {} s, the '
                                      "scenario's sample time (wrong --scenario?)".format(
                                          topic, t, T))
        except ValueError:
            rejected += 1
            continue
        pairing.add(name, k, value)
        for sample in pairing.take():
            run.add(sample)
    return rejected


def _feed_realtime(data: BagData, prefix: str, pairing: RealtimePairing,
                   run: RunMetrics) -> int:
    """Feed the bag's messages, in its order, to the real-time pairing; return the rejected."""
    rejected = 0
    adders = {'state': pairing.add_state, 'control': pairing.add_control,
              'reference': pairing.add_reference}
    for _, topic, msg in data.messages:
        name = topic[len(prefix):] if topic.startswith(prefix) else None
        try:
            if name in adders:
                adders[name](_stamp_ns(msg), _vector(msg))
            elif name == 'reference_preview':
                if pairing.t0 is None:
                    k, t, _, _ = parse_preview(msg)
                    pairing.add_preview(k, t)
            elif name == 'estimate':
                _, t, fhat, _ = parse_estimate(msg)
                pairing.add_estimate(t, fhat)
            elif name == 'truth' and pairing.truth:
                _, t, value, applied = parse_truth(msg)
                pairing.add_truth(t, value, applied)
            else:
                continue
        except ValueError:
            rejected += 1
            continue
        for sample in pairing.take():
            run.add(sample)
    for sample in pairing.finish():
        run.add(sample)
    return rejected


def pair_samples(data: BagData, ns: str, scenario: Scenario, lockstep: bool) -> Samples:
    """
    Pair one robot's messages into samples with bringup's pairing (core.pairing), in bag order.

    :raises ReportError: a needed topic is missing, or lockstep stamps are not multiples
        of T (wrong scenario), or no sample could be paired.
    """
    has_truth = _check_topics(data, ns, lockstep)
    prefix = ns + '/'
    run = RunMetrics(scenario, keep_trace=True)
    if lockstep:
        pairing = LockstepPairing(truth=has_truth)
        rejected = _feed_lockstep(data, prefix, scenario.plant.T, pairing, run)
        resent = pairing.resent
    else:
        pairing = RealtimePairing(scenario.plant.T, scenario.plant.model == 'unicycle',
                                  has_truth)
        rejected = _feed_realtime(data, prefix, pairing, run)
        resent = 0
    if run.count == 0:
        needed = list(REQUIRED) + (['truth'] if has_truth else [])
        where = ' k' if lockstep else ' of the patrol, from t_0 of reference_preview'
        raise ReportError('robot {}: no complete sample (state, reference, control, estimate{} '
                          'of one sample{}); messages per topic: {}'.format(
                              ns or '/', ', truth' if has_truth else '', where,
                              ', '.join('{} {}'.format(prefix + n, data.counts.get(prefix + n, 0))
                                        for n in needed)))
    return Samples(run, pairing.count, resent, rejected, has_truth)


def controller_diagnostics(data: BagData, ns: str) -> Optional[Dict[str, Any]]:
    """Return the values of the last ``<ns>/<node>: mpc`` diagnostic status, or None."""
    last = None
    for _, topic, msg in data.messages:
        if topic != '/diagnostics':
            continue
        for status in msg.status:
            fqn, _, what = status.name.rpartition(': ')
            if what == 'mpc' and fqn.rpartition('/')[0] == ns:
                last = status_values(status)
                last['level'] = int(status.level)
                last['message'] = status.message
    return last


def published_at_source(data: BagData) -> Dict[str, Optional[int]]:
    """
    Return topic -> messages its publishers counted, from their statuses in the bag.

    Each node's newest status with ``published:`` counts is used (the final one, published
    as the node shuts down, when it is there); the counts of nodes publishing the same topic
    add up.  A topic is mapped to None when any of its counts comes from a status that is not
    final (the node published on after it: the count is a lower bound).
    """
    newest: Dict[str, Dict[str, Any]] = {}
    for _, topic, msg in data.messages:
        if topic != '/diagnostics':
            continue
        for status in msg.status:
            values = status_values(status)
            if published_counts(values):
                newest[status.name] = values
    totals: Dict[str, Optional[int]] = {}
    for values in newest.values():
        final = values.get(FINAL_KEY) is True
        for topic, count in published_counts(values).items():
            known = totals.get(topic, 0)
            totals[topic] = known + count if final and known is not None else None
    return totals


# --------------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------------

def load_scenario(data: BagData, name_or_path: Optional[str]) -> Tuple[Scenario, str]:
    """Return (scenario, where it came from): --scenario, else the one stored in the bag."""
    try:
        if name_or_path is not None:
            return (scenario_from_mapping(load_scenario_mapping(name_or_path), name_or_path),
                    '--scenario {}'.format(name_or_path))
        texts = [msg.data for _, topic, msg in data.messages if topic == SCENARIO_TOPIC]
        if not texts:
            raise ReportError('the bag holds no scenario (the recorder was started without '
                              'scenario_file): pass --scenario NAME|FILE, the scenario of '
                              'the run, for its bounds, sample time and settling time')
        try:
            mapping = yaml.safe_load(texts[0])
        except yaml.YAMLError as err:
            raise ReportError('the scenario stored in the bag is not valid YAML: {}'.format(
                err)) from None
        if isinstance(mapping, dict):
            mapping.setdefault('name', 'recorded')
        return scenario_from_mapping(mapping, 'scenario stored in the bag'), 'stored in the bag'
    except (InputError, SettingsError) as err:
        raise ReportError(str(err)) from None


def _robot_result(data: BagData, ns: str, scenario: Scenario, lockstep: bool,
                  multiple: bool) -> Tuple[Dict[str, Any], Trace, Samples]:
    samples = pair_samples(data, ns, scenario, lockstep)
    trace = samples.run.trace
    result = samples.run.result()
    if not samples.has_truth:
        result['estimator_rmse'] = math.nan
        result['estimator_rmse_after_settle'] = math.nan
    u = np.asarray(trace.u)
    result.update({
        'scenario': (ns or '/') if multiple else scenario.name,
        'namespace': ns or '/',
        'mode': 'lockstep' if lockstep else 'realtime',
        'samples_expected': scenario.steps,
        'complete': samples.complete >= scenario.steps,
        'resent_messages': samples.resent,
        'rejected_messages': samples.rejected,
        'truth_recorded': samples.has_truth,
        # Where simulate (and bringup) would have stopped the run: the samples end there.
        'stop_reason': samples.run.stopped[1] if samples.run.stopped else '',
        'u_min': u.min(axis=0).tolist(),
        'u_max': u.max(axis=0).tolist(),
        'bounds': _bounds(scenario),
    })
    diag = controller_diagnostics(data, ns)
    result['controller_diagnostics'] = diag
    result['deadline_misses'] = diag.get('deadline_misses') if diag else None
    result['fallbacks'] = diag.get('fallbacks') if diag else None
    return result, trace, samples


def _bounds(scenario: Scenario) -> Dict[str, Any]:
    if scenario.model == 'paper':
        m = scenario.mpc
        return {'u_min': list(m.u_min), 'u_max': list(m.u_max), 'du_min': list(m.du_min),
                'du_max': list(m.du_max)}
    s = scenario.robot_mpc
    return {'v_max': s.v_max, 'omega_max': s.omega_max, 'a_max': s.a_max,
            'alpha_max': s.alpha_max, 'theta_max_deg': s.theta_max_deg}


def _u_labels(scenario: Scenario) -> List[str]:
    return {'paper': ['u1', 'u2', 'u3'], 'chained': ['u1', 'u2'],
            'unicycle': ['v [m/s]', 'omega [rad/s]']}[scenario.plant.model]


def report_bag(bag, out_dir=None, scenario: Optional[str] = None,
               settle: Optional[float] = None, plots: bool = True) -> Dict[str, Any]:
    """
    Read a bag, compute the results, write result.json, report.md and the plots.

    :param bag: bag directory (or split-recording folder).
    :param out_dir: output directory (default ``BAG_report`` beside the bag).
    :param scenario: scenario name or file; default: the one stored in the bag.
    :param settle: settling time [s] overriding the scenario's.
    :param plots: write the plots.
    :returns: ``{'results': [...], 'markdown': path, 'result_file': path, 'out_dir': path}``.
    :raises ReportError: bad input (see the module docstring).
    """
    data = read_bag(bag)
    spaces = robot_namespaces(data)
    if not spaces:
        raise ReportError('{} has no t3mpc_ros state topic ({} on /state or <ns>/state); its '
                          'topics: {}'.format(bag, VECTOR, ', '.join(data.topics) or 'none'))
    chosen, source = load_scenario(data, scenario)
    if settle is not None:
        if not (math.isfinite(settle) and settle >= 0.0):
            raise ReportError('--settle must be a number of seconds >= 0, got {}'.format(settle))
        chosen = with_overrides(chosen, settle_time=float(settle))
    lockstep = data.counts.get('/clock', 0) > 0
    bag = Path(bag)
    out = Path(out_dir) if out_dir is not None else bag.with_name(bag.name + '_report')
    out.mkdir(parents=True, exist_ok=True)
    results, images = [], {}
    for ns in spaces:
        result, trace, _ = _robot_result(data, ns, chosen, lockstep, len(spaces) > 1)
        if plots:
            from t3mpc_ros.plots import plot_run
            target = out / (ns.strip('/').replace('/', '_') or 'root') if len(spaces) > 1 \
                else out
            a = trace.arrays()
            files = plot_run(target, a['t'], a['z'], a['r'], a['u'], result['scenario'],
                             _u_labels(chosen),
                             None if chosen.estimator == 'none' else a['fhat'],
                             a['truth'] if result['truth_recorded'] else None)
            result['plots'] = files
            images[ns] = files
        results.append(result)
    result_file = out / 'result.json'
    with open(result_file, 'w', encoding='utf-8') as handle:
        json.dump(json_safe(results), handle, indent=2, sort_keys=True)
    markdown = out / 'report.md'
    markdown.write_text(format_markdown(data, chosen, source, lockstep, results, images, out),
                        encoding='utf-8')
    return {'results': results, 'markdown': markdown, 'result_file': result_file,
            'out_dir': out}


def _counter(res: Dict[str, Any], key: str) -> str:
    """Format a diagnostics counter with the number of steps it was counted over."""
    diag = res['controller_diagnostics']
    if not diag or key not in diag:
        return 'n/a'
    return '{} (of {} steps counted)'.format(diag[key], diag.get('steps', '?'))


def format_markdown(data: BagData, scenario: Scenario, source: str, lockstep: bool,
                    results: Sequence[Dict[str, Any]], images: Dict[str, Dict[str, str]],
                    out: Path) -> str:
    """Return the Markdown summary: run facts, result tables, diagnostics, topics, images."""
    span = ((data.end_ns - data.start_ns) * 1e-9 if data.start_ns is not None else 0.0)
    lines = [
        '# Run report: {}'.format(scenario.name), '',
        '- bag: `{}` ({}, {} part(s), {} messages, {:.2f} s of node-clock time)'.format(
            data.parts[0] if len(data.parts) == 1 else data.parts[0].parent, data.storage,
            len(data.parts), sum(data.counts.values()), span),
        '- scenario: {} ({}): {} mode, {} plant, estimator {}, T = {} s, settling time {} s'
        .format(scenario.name, source, scenario.model, scenario.plant.model, scenario.estimator,
                scenario.plant.T, scenario.settle_time),
        '- pairing: {}'.format(
            'lockstep, by sample index k = round(stamp / T)' if lockstep else
            "real time, bringup's: the patrol's states from t_0, each with the input the "
            'plant reports having applied after it, the estimate and truth of its stamp and '
            'the reference interpolated at its time'),
        '',
        '## Tracking, estimation and constraints', '',
        '| robot | samples | RMSE x1 | RMSE x2 | RMSE x3 | x1 after settling | x2 after '
        'settling | x3 after settling | estimator RMSE | max bound violation | deadline misses '
        '| QP fallbacks |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|',
    ]
    for res in results:
        lines.append('| {} | {} of {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |'.format(
            res['namespace'], res['steps'], res['samples_expected'],
            *[_cell(v) for v in res['rmse']], *[_cell(v) for v in res['rmse_after_settle']],
            _cell(res['estimator_rmse']), _cell(res.get('max_bound_violation'), 6),
            _counter(res, 'deadline_misses'), _counter(res, 'fallbacks')))
    lines += ['', 'RMSE of z - r per chained state; "after settling" is t >= {} s.  Estimator '
              'RMSE: fhat - (F + d) (n/a without a recorded truth).  Deadline misses and '
              "fallbacks: the controller's cumulative counters in its last /diagnostics "
              'status (1 Hz, and a last one with the final counters when the controller shuts '
              'down cleanly; "of N steps" says how many steps they cover).'.format(
                  scenario.settle_time), '',
              '## Control extremes and bounds', '',
              '| robot | min u | max u | max abs u | bounds |', '|---|---|---|---|---|']
    for res in results:
        lines.append('| {} | {} | {} | {} | {} |'.format(
            res['namespace'], _cell(res['u_min']), _cell(res['u_max']),
            _cell(res['max_abs_u']), ', '.join('{} = {}'.format(k, _cell(v))
                                               for k, v in res['bounds'].items())))
    for res in results:
        diag = res['controller_diagnostics']
        lines += ['', '## Controller diagnostics: {}'.format(res['namespace']), '']
        if not diag:
            lines.append('No controller status on /diagnostics in the bag.')
            continue
        lines += ['| key | value |', '|---|---|']
        lines += ['| {} | {} |'.format(k, v) for k, v in sorted(diag.items())]
    published = published_at_source(data)
    lines += ['', '## Messages per topic', '',
              '| topic | type | messages | published (counted by the node) |',
              '|---|---|---|---|']
    lines += ['| {} | {} | {} | {} |'.format(t, data.types[t], data.counts[t],
                                             _cell(published.get(t)))
              for t in data.topics]
    lines += ['', "published: the publishing nodes' own counts in their final /diagnostics "
              'status (n/a: no final status in the bag, or a topic no t3mpc_ros node counts, '
              'such as /diagnostics); fewer messages in the bag than published were lost on '
              'the way or published before the recorder subscribed.']
    for ns, files in images.items():
        lines += ['', '## Plots{}'.format(': ' + (ns or '/') if len(images) > 1 else ''), '']
        for kind, path in files.items():
            lines.append('![{}]({})'.format(kind, Path(path).relative_to(out).as_posix()))
    return '\n'.join(lines) + '\n'
# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------
