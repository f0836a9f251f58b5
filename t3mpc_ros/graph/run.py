"""
Running the graph without launch: the processes or the composed nodes, the run loop, the result.

:func:`run_graph` starts every robot's nodes (or composes them in this process), waits until
the run is over, stops everything in order and returns the result that ``bringup`` writes
(the executable and what a run does are documented in :mod:`t3mpc_ros.cli.bringup`).
"""

import json
import os
from pathlib import Path
import signal
import sys
import time
from typing import Dict, List, Optional

from t3mpc_ros.cli.verdict import failure_line, overall_exit, run_outcome
from t3mpc_ros.core.scenario import Scenario
from t3mpc_ros.graph.monitors import Monitor, RealtimeMonitor
from t3mpc_ros.graph.params import drive_limits, NODES
from t3mpc_ros.graph.proc import CpuMeter, FLEET_PREFIX, ROBOT_PREFIX, since_process_start
from t3mpc_ros.graph.processes import Supervisor
from t3mpc_ros.graph.watch import ControllerStatus, DivergenceWatch
from t3mpc_ros.offline.simulate import format_table
from t3mpc_ros.output import json_safe

# --plant radio: the plant's place is taken by serial_bridge (and a robot_emulator process).
# Start order and the topics the monitor must see before the next stage starts.
RADIO_STAGES = ((('serial_bridge',), ('state',)),
                (('estimator', 'controller'), ('estimate', 'control')),
                (('reference',), ()))
# Wall-clock bound for an emulator to create its pty link [s] (an upper bound only).
RADIO_START_SEC = 30.0
# Topics whose publishers the monitor must have discovered before the plant starts.
MONITORED = ('reference', 'estimate', 'control')
CHECK_PERIOD = 0.05       # [s] between checks of the children and of the run's progress


def _avr_robot(scenario: Scenario, files: Dict[str, Path]) -> List[str]:
    """
    Return the --robot avr command line: the firmware on a simulated ATmega328P.

    Built by the source checkout's tools/firmware.py (avr-gcc, simavr, libsimavr-dev;
    firmware/sim).
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / 'tools'))
    import firmware
    return firmware.sim_robot_command(scenario.plant, str(files['robot_key']),
                                      files['link'].parent / 'avr_{}'.format(files['robot_id']),
                                      files['link'], files['stats'], drive_limits(scenario),
                                      files['robot_id'])


def _start_radio(robots: 'Supervisor', scenario: Scenario, spaces, files,
                 robot: str = 'emulator') -> Optional[str]:
    """Start one robot per robot ns; return a failure message or None when ready."""
    # The emulated robot's drive keeps the limits the simulated plant's has in real time.
    limits = drive_limits(scenario)
    drive = [] if limits is None else ['--a-max', repr(limits[0]), '--alpha-max',
                                       repr(limits[1])]
    for ns in spaces:
        link = files[ns]['link']
        if os.path.lexists(link):
            link.unlink()
        if robot == 'avr':
            try:
                robots.start('{}/t3sim'.format(ns), _avr_robot(scenario, files[ns]))
            except RuntimeError as err:       # firmware.FirmwareError: a tool or build
                return '--robot avr: {}'.format(err)
            continue
        robots.start('{}/robot_emulator'.format(ns), [
            sys.executable, '-m', 't3mpc_ros.cli.robot_emulator', '--pty', str(link),
            '--key-file', str(files[ns]['robot_key']), '--robot-id',
            str(files[ns]['robot_id']), '--scenario', str(files[ns]['robot']),
            '--stats-file', str(files[ns]['stats'])] + drive)
    deadline = time.monotonic() + RADIO_START_SEC
    while not all(os.path.exists(files[ns]['link']) for ns in spaces):
        failure = robots.failed()
        if failure:
            return failure
        if time.monotonic() > deadline:
            return 'robot_emulator did not create its pty link within {:.0f} s'.format(
                RADIO_START_SEC)
        time.sleep(0.05)
    return None


def _radio_summary(spaces, files) -> Dict[str, dict]:
    """Return ns -> the emulator's final statistics (those it wrote), for result.json."""
    summary = {}
    for ns in spaces:
        try:
            with open(files[ns]['stats'], 'r', encoding='utf-8') as handle:
                summary[ns or '/'] = json.load(handle)
        except (OSError, ValueError):
            summary[ns or '/'] = None
    return summary


def _start_stages(args, stages, radio, context, executor, supervisor, robots, monitors,
                  composed, scenario, spaces, files, start, limit, interrupted) -> Optional[str]:
    """
    Start the graph stage by stage, each once the monitor sees the previous one's topics.

    :param stages: (node names, topics waited for) pairs, in start order.
    :param composed: list that the nodes composed in this process are appended to.
    :returns: a failure message (a radio robot that did not come up) or None.
    """
    failure = None
    for stage, waited in stages:
        if radio and stage == ('serial_bridge',):
            failure = _start_radio(robots, scenario, spaces, files, args.robot)
            if failure:
                break
        if args.single_process:
            composed += _compose(context, executor, spaces, files, stage)
        elif args.per_robot:
            # The whole robot in one process, started with the first stage: its
            # plant then waits for the readers as in four processes (lockstep), and
            # in real time its reference holds until the controller is ready.
            for ns in spaces if stage == stages[0][0] else ():
                supervisor.start(ROBOT_PREFIX + ns, [
                    sys.executable, '-m', 't3mpc_ros.nodes.fleet', 'robot', ns or '/'] + [
                    '{}={}'.format(node, files[ns][node]) for node in NODES])
        elif args.per_kind:
            for node in stage:
                supervisor.start(FLEET_PREFIX + node, [
                    sys.executable, '-m', 't3mpc_ros.nodes.fleet', node] + [
                    '{}={}'.format(ns or '/', files[ns][node]) for ns in spaces])
        else:
            for ns in spaces:
                for node in stage:
                    supervisor.start('{}/{}'.format(ns, node), [
                        sys.executable, '-m', 't3mpc_ros.nodes.' + node, '--ros-args',
                        '-r', '__ns:=' + (ns or '/'), '--params-file',
                        str(files[ns][node])])
        if args.per_robot:
            waited = MONITORED
        while waited and not interrupted and not supervisor.failed() and \
                time.monotonic() - start < limit and not all(
                    monitors[ns].matched(waited) for ns in spaces):
            executor.spin_once(timeout_sec=0.05)
        if args.per_robot:
            # Every robot's process is up: now the plants get their last reader.
            for monitor in monitors.values():
                monitor.subscribe_state()
    return failure


def _wait_run(executor, monitors, watch, cpu, supervisor, robots, recording, scenario,
              lockstep, start, limit, interrupted, failure):
    """
    Spin until every robot has run the scenario, diverged, a child failed or time ran out.

    :param recording: the requested :class:`Recording` (its recorder dying fails the run), or
        None.

    :param failure: a failure from the start-up; the loop does not run when it is set.
    :returns: (failure or None, first_sample, last_sample): the two are wall seconds since
        the process start to every robot's first state and to the run's end, or None.
    """
    first_sample = last_sample = None
    steps = scenario.steps
    while not interrupted and not failure:
        _spin_for(executor, CHECK_PERIOD)
        if first_sample is None and all(m.states_seen() for m in monitors.values()):
            first_sample = since_process_start()
        watch.poll()
        # A robot that diverged is done (the others run on); checked before the
        # children, since a node may die of the diverged state it was sent.
        if watch.found and all(ns in watch.found or monitors[ns].complete() >= steps
                               for ns in monitors):
            cpu.stop()
            break
        failure = supervisor.failed() or robots.failed() or (
            recording.failed() if recording is not None else None)
        if failure:
            break
        elapsed = time.monotonic() - start
        if not lockstep:
            for monitor in monitors.values():
                monitor.drop_preview()
        if not lockstep and cpu.started is None and \
                all(m.t0 is not None for m in monitors.values()):
            cpu.start()         # every patrol has started: the measured window opens
        # Real time: the run is the patrol, counted from each reference's start.
        if all(m.complete() >= steps for m in monitors.values()):
            cpu.stop()
            last_sample = since_process_start()
            break
        if elapsed > limit:
            failure = 'timed out after {:.0f} s of wall time'.format(elapsed)
            break
    return failure, first_sample, last_sample


def _stop_graph(supervisor, robots, recorder, composed, executor, monitor_node,
                controller_status, spaces) -> None:
    """
    Stop the processes and the composed nodes, then the radio robots and the recorder.

    The monitor node and the executor are destroyed after the controllers' final statuses.
    """
    supervisor.stop()
    # A controller that shut down cleanly published a last status with its final
    # counters (and waited for the monitor to acknowledge it): wait for those.
    clean = [ns for ns in spaces
             if 0 in (supervisor.exit_code('{}/controller'.format(ns)),
                      supervisor.exit_code(FLEET_PREFIX + 'controller'),
                      supervisor.exit_code(ROBOT_PREFIX + ns))]
    for node in composed:
        executor.remove_node(node)
        if node.get_name() == 'controller':
            clean += [ns for ns in spaces if (ns or '/') == node.get_namespace()]
        on_shutdown = getattr(node, 'on_shutdown', None)
        if on_shutdown is not None:
            on_shutdown()    # the serial bridge's STOP frames, the final statuses
        node.destroy_node()
    controller_status.wait_final(monitor_node, executor, clean)
    robots.stop()
    recorder.stop()
    executor.shutdown()
    monitor_node.destroy_node()


def _robot_result(scenario, ns, monitor, watch, controller_status, lockstep,
                  multi) -> Optional[dict]:
    """
    Return one robot's result (metrics, the controller's counters, the run's outcome).

    :param multi: whether the run has more than one robot (its scenario is then its ns).
    :returns: the result, or None when the robot recorded no sample.
    """
    # Real time: the samples still open are paired with what came (radio: samples keep
    # coming while the nodes stop; the run is its first `steps`, as RunMetrics takes).
    monitor.finish()
    result = monitor.result()
    if result is None:
        return None
    if monitor.run.stopped is not None:
        _, reason, why = monitor.run.stopped
    elif ns in watch.found:           # its stopping state came after the paired ones
        _, reason, why = watch.found[ns]
    else:
        reason = why = ''
    result['scenario'] = (ns or scenario.name) if multi else scenario.name
    result['namespace'] = ns or '/'
    result['mode'] = 'lockstep' if lockstep else 'realtime'
    status = controller_status.latest.get(ns)
    result['controller_diagnostics'] = status
    result['fallbacks'] = status.get('fallbacks') if status else None
    result['deadline_misses'] = status.get('deadline_misses') if status else None
    # The controller's fallbacks over the steps it computed (its own counters).
    result.update(run_outcome(scenario.max_fallback_share, reason, why,
                              result['fallbacks'],
                              status.get('steps') if status else None))
    return result


def _collect_results(scenario, spaces, files, monitors, watch, controller_status, cpu,
                     lockstep, radio, first_sample, last_sample) -> List[dict]:
    """
    Return the result of every robot that recorded a sample, for result.json.

    :param first_sample: wall seconds from the process start to every robot's first state.
    :param last_sample: ... and to the run's last sample; None when it did not end so.
    """
    results = []
    for ns, monitor in monitors.items():
        result = _robot_result(scenario, ns, monitor, watch, controller_status, lockstep,
                               len(spaces) > 1)
        if result is None:
            continue
        # Wall seconds from the start of bringup's process to the first state of every
        # robot at the monitor (imports, discovery and the waits included; to within
        # CHECK_PERIOD).
        result['first_sample_s'] = None if first_sample is None else round(first_sample, 2)
        # ... and to the last sample of the run: the steady state lies between the two.
        result['last_sample_s'] = None if last_sample is None else round(last_sample, 2)
        if not lockstep:
            result['missed_commands'] = monitor.missed
            # Samples whose input the robot's drive limited (a late command's jump; a
            # stop ramped), from the plant's newest status: null without a simulated plant.
            plant_status = controller_status.plants.get(ns)
            result['plant_diagnostics'] = plant_status
            result['drive_limited'] = (plant_status or {}).get('drive_limited')
            result['cpu'] = cpu.share(ns, len(spaces))
        results.append(result)
    if radio:
        link_stats = _radio_summary(spaces, files)
        for result in results:
            result['radio'] = link_stats.get(result['namespace'])
            # The state-to-application delay [samples] the bridge measured (core.delay).
            link = controller_status.links.get('' if result['namespace'] == '/'
                                               else result['namespace']) or {}
            result['link_delay'] = {key[len('delay_'):]: value for key, value in link.items()
                                    if key.startswith('delay_')} or None
    return results


def _verdict(args, results, out, failure, interrupted, recording=None) -> int:
    """
    Write result.json, print the table and return bringup's exit code.

    :param failure: the run's failure message, or None.
    :param interrupted: the signals received (the first one sets the exit code).
    :param recording: the requested :class:`Recording` (a failed one fails the run), or None.
    :returns: 128 + the signal, 1 on a failure, else the results' overall exit code.
    """
    out.mkdir(parents=True, exist_ok=True)
    with open(out / 'result.json', 'w', encoding='utf-8') as handle:
        json.dump(json_safe(results), handle, indent=2, sort_keys=True)
    if results:
        print(format_table([dict(r, fallbacks=r['fallbacks'] or 0) for r in results]))
        for result in results:
            print(_fallbacks_note(result))
    print('results: {}'.format((out / 'result.json').resolve()))
    if recording is not None and not failure:
        failure = recording.closed_failure() or _report(recording.bag())
    if interrupted:
        print('bringup: stopped by {}'.format(signal.Signals(interrupted[0]).name),
              file=sys.stderr)
        return 128 + interrupted[0]
    if failure:
        print('bringup: {}'.format(failure), file=sys.stderr)
        return 1
    for result in results:
        line = failure_line(result)
        if line:
            print('bringup: ' + line, file=sys.stderr)
    return overall_exit(r['exit_code'] for r in results)


def run_graph(args, scenario, spaces, files, out, lockstep, radio=False) -> int:
    """
    Run the graph once: start it, wait until the run is over, stop it, write the result.

    :returns: bringup's exit code.
    """
    import rclpy
    from rclpy.experimental.events_executor import EventsExecutor
    interrupted = []

    def on_signal(signum, frame):
        interrupted.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    context = rclpy.Context()
    rclpy.init(args=['--ros-args', '-p', 'use_sim_time:=false'], context=context,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    executor = EventsExecutor(context=context)
    monitor_node = rclpy.create_node('bringup_monitor', context=context)
    if lockstep:
        monitors = {ns: Monitor(monitor_node, ns, scenario, subscribe_state=not args.per_robot)
                    for ns in spaces}
    else:
        monitors = {ns: RealtimeMonitor(monitor_node, ns, scenario, truth=not radio,
                                        subscribe_state=not args.per_robot)
                    for ns in spaces}

    controller_status = ControllerStatus(monitor_node, spaces)
    watch = DivergenceWatch(monitors)
    executor.add_node(monitor_node)
    supervisor = Supervisor()
    cpu = CpuMeter(supervisor, args.single_process)
    robots = Supervisor()                     # the radio path's emulators, stopped last
    recorder = Supervisor()                   # stopped after the nodes: it gets every message
    recording = None
    composed = []
    failure = None
    try:
        limit = args.timeout or (10.0 * scenario.duration + 30.0)
        start = time.monotonic()
        # The plant starts last, once the other nodes' publishers have matched the monitor
        # (and, recording, the recorder: it subscribes state only then, and the plant waits
        # for that reader), so that both record every sample from k = 0.  The radio
        # robots start first instead (emulator and bridge take seconds to come up, and in
        # real time the reference runs from its own start): the others follow once the
        # monitor sees the bridges' state.
        # The reference comes last there: it counts samples from its own start, and a
        # reference running ahead of a robot that is not yet driven is a start-up error
        # that the RMSE would charge to the controller.
        stages = RADIO_STAGES if radio else ((NODES[:-1], MONITORED), (NODES[-1:], ()))
        if args.record:
            from t3mpc_ros.graph.recording import Recording
            recording = Recording(recorder, args.record)
            failure = _start_recorder(args, recorder, monitor_node, executor, spaces, out,
                                      lockstep, limit, start, interrupted)
        if not failure:
            failure = _start_stages(args, stages, radio, context, executor, supervisor,
                                    robots, monitors, composed, scenario, spaces, files,
                                    start, limit, interrupted)
        print('bringup: {} robot(s), {} mode, scenario {}, {:.1f} s {}'.format(
            len(spaces), 'lockstep' if lockstep else 'real-time', scenario.name,
            scenario.duration, 'simulated' if lockstep else 'of patrol in real time'),
            flush=True)
        failure, first_sample, last_sample = _wait_run(
            executor, monitors, watch, cpu, supervisor, robots, recording, scenario, lockstep,
            start, limit, interrupted, failure)
    finally:
        _stop_graph(supervisor, robots, recorder, composed, executor, monitor_node,
                    controller_status, spaces)
        rclpy.shutdown(context=context)
        for s, handler in old.items():
            signal.signal(s, handler)
    results = _collect_results(scenario, spaces, files, monitors, watch, controller_status,
                               cpu, lockstep, radio, first_sample, last_sample)
    return _verdict(args, results, out, failure, interrupted, recording)


def _fallbacks_note(result) -> str:
    """Say where a result's fallbk number comes from (the controller, which status)."""
    status = result['controller_diagnostics']
    if not status:
        return ('({}: fallbk n/a, no controller status on /diagnostics was received; 0 '
                'printed)'.format(result['namespace']))
    return ("({}: fallbk = the controller's QP fallbacks over the {} steps it computed, "
            'from its {} /diagnostics status)'.format(
                result['namespace'], status.get('steps', '?'),
                'final' if status.get('final') is True else 'newest (not final)'))


def _start_recorder(args, recorder, monitor_node, executor, spaces, out, lockstep, limit,
                    start, interrupted) -> Optional[str]:
    """Start the recorder and wait until it has subscribed; return a failure or None."""
    from t3mpc_ros.graph.recording import recorder_command, recorder_ready
    recorder.start('recorder', recorder_command(
        Path(args.record), spaces, use_sim_time=lockstep, storage=args.storage,
        scenario_file=out / 'params' / 'scenario.yaml', state_last=True))
    while not recorder_ready(monitor_node, spaces, state_last=True):
        failure = recorder.failed()
        if failure or interrupted:
            return failure
        if time.monotonic() - start > limit:
            return 'the recorder did not subscribe within {:.0f} s'.format(limit)
        executor.spin_once(timeout_sec=0.05)
    return None


def _report(bag: Path) -> Optional[str]:
    """Write the report of this run's (closed) bag; return a failure or None."""
    from t3mpc_ros.bags.reader import ReportError
    from t3mpc_ros.bags.report import report_bag
    try:
        written = report_bag(bag)
    except ReportError as err:
        return 'report of {} failed: {}'.format(bag, err)
    print('bag: {}'.format(bag.resolve()))
    print('report: {}'.format(Path(written['markdown']).resolve()))
    return None


def _spin_for(executor, seconds: float) -> None:
    """
    Spin ``executor`` for about ``seconds`` in slices of at most common.SPIN_SLICE_SEC.

    ``--single-process`` nodes share this executor; events are handled as they come (a
    slice only bounds the wait), and the children are polled between calls.
    """
    from t3mpc_ros.nodes.common import SPIN_SLICE_SEC
    deadline = time.monotonic() + seconds
    while True:
        left = deadline - time.monotonic()
        if left <= 0.0:
            return
        executor.spin_once(timeout_sec=min(SPIN_SLICE_SEC, left))


def _compose(context, executor, spaces, files, names=NODES):
    """Create the given nodes of every robot in this process (``--single-process``)."""
    from t3mpc_ros.nodes.fleet import node_class
    nodes = []
    for ns in spaces:
        for name in names:
            node = node_class(name)(name, context=context, cli_args=[
                '--ros-args', '-r', '__ns:=' + (ns or '/'), '--params-file',
                str(files[ns][name])], use_global_arguments=False)
            executor.add_node(node)
            nodes.append(node)
    return nodes
