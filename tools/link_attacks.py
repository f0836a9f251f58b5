#!/usr/bin/env python3
"""
Measure the attacks of issue 20 against the link of the tree on the path (v2 or v3).

Usage: ``python3 tools/dev.py shell python tools/link_attacks.py`` in this tree, and the same
script run from a checkout of the version 2 code (commit aa3bdef: ``git archive aa3bdef``)
for the "version 2" column of docs/protocol.md section 12.  Library level (RobotLink and
BridgeLink one frame per 20 ms cycle, the channel in the attacker's hands), deterministic
(seeded), no ROS.  Prints one line per measurement.  Features the v2 code lacks (robot ids,
per-robot keys) are measured as v2 deployed them: one key for every robot.
"""

from pathlib import Path
import random
import sys

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'test'))

try:
    from t3mpc_ros.link import reference as p   # noqa: E402 (the tree's own code)
except ImportError:                              # the version 2 tree
    from t3mpc_ros.core import protocol as p    # noqa: E402
from test_protocol import KEY, run_session      # noqa: E402

K = p.CommandKind
V3 = hasattr(p, 'robot_key')


def preplay():
    """Return (echo lead over the verified tick, commands accepted of 50 played 2.5 s later)."""
    robot, bridge, _, _, _ = run_session(200)
    latest = bridge.latest_tick
    bridge.feed(p.telemetry_frame((latest + 127) & 0xFF, 1.2, 0.5, 0.1, 0.0, 0.0))
    bridge.resync()
    recorded = [bridge.command(0.8, 0.0) for _ in range(50)]
    for _ in range(127 - 50 + 2):
        robot.next_frame(1.2, 0.5, 0.1, 0.0, 0.0)
    accepted = []
    for frame in recorded:
        accepted += robot.feed(frame)
        robot.next_frame(1.2, 0.5, 0.1, 0.0, 0.0)
    return bridge.latest_tick - latest, len(accepted)


def same_boot_replay():
    """Return (poses published, replayed frames, blocks verified) over a 28.8 s loop."""
    by_tick = {}

    def tap(k, robot, bridge, up, down):
        by_tick[robot.tick - 1] = down[-1]

    robot, bridge, _, _, _ = run_session(400, on_cycle=tap)
    window = [by_tick[t] for t in range(260, 380)]
    verified = bridge.counts['blocks_verified']
    events = []
    for _ in range(12):
        for frame in window:
            robot.next_frame(1.0, 0.5, 0.1, 0.0, 0.0)         # the robot is jammed
            events += bridge.feed(frame)
            bridge.command(0.8, 0.0)
    poses = [e for e in events if isinstance(e, p.TelemetryFrame)]
    return len(poses), 12 * len(window), bridge.counts['blocks_verified'] - verified


def teleport(authenticated):
    """Return the teleported poses published: 25 groups of 4 forged frames, 0.4 s apart."""
    key = KEY if authenticated else None
    robot, bridge, _, _, _ = run_session(
        200, robot=p.RobotLink(key, authenticated, rng=random.Random(3)),
        bridge=p.BridgeLink(key, authenticated))
    seq = (robot.tick + 160) & 0xFF
    events = []
    for _ in range(25):
        for i in range(4):
            events += bridge.feed(p.telemetry_frame((seq + i) & 0xFF, 6.0, 5.0, 0.0, 0.0, 0.0))
        seq = (seq + 3 + 160) & 0xFF
        for _ in range(20):
            robot.next_frame(1.0, 0.5, 0.1, 0.0, 0.0)
            bridge.command(0.3, 0.0)
    return len([e for e in events if isinstance(e, p.TelemetryFrame) and abs(e.x - 1.2) > 0.5])


def cross_robot_relay():
    """Return (commands robot B accepted of 500 relayed from bridge A, metres driven)."""
    keys = (p.robot_key(KEY, 1), p.robot_key(KEY, 2)) if V3 else (KEY, KEY)

    def ident(i):
        return {'robot_id': i} if V3 else {}

    robot_a = p.RobotLink(keys[0], rng=random.Random(1), **ident(1))
    robot_b = p.RobotLink(keys[1], rng=random.Random(2), **ident(2))
    bridge_a = p.BridgeLink(keys[0], **ident(1))
    run_session(100, robot=robot_a, bridge=bridge_a)
    accepted = []
    for _ in range(500):
        bridge_a.feed(robot_b.next_frame(0.0, 0.0, 0.0, 0.0, 0.0))
        frame = bridge_a.command(0.98, 0.0)
        if frame is not None:
            accepted += robot_b.feed(frame)
    return len(accepted), round(sum(c.v for c in accepted) * 0.02, 2)


def chunking():
    """Return the commands accepted of one genuine frame followed by 13 junk in one read."""
    robot = p.RobotLink(KEY, epoch=0x1A2B3C4D)
    for _ in range(51):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    robot.feed(p.command_frame(K.SYNC, 0.2, 0, counter=100, key=KEY, epoch=0x1A2B3C4D,
                               echo_tick=50))
    robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    junk = b''.join(b'\x00' + p.cobs_encode(bytes([0xC8, i + 1, 0x55])) + b'\x00'
                    for i in range(13))
    normal = p.command_frame(K.NORMAL, 0.3, 0, counter=101, key=KEY, epoch=0x1A2B3C4D,
                             echo_tick=51)
    return len(robot.feed(normal + junk))


def rollback():
    """Return the seconds until commands flow after a counter file rolled back by 3000."""
    robot, bridge, _, _, _ = run_session(300, bridge=p.BridgeLink(KEY, counter_start=9000))
    restarted = p.BridgeLink(KEY, counter_start=bridge.counter - 3000)
    for k in range(10000):
        restarted.feed(robot.next_frame(1.0, 0.5, 0.1, 0.0, 0.0))
        frame = restarted.command(0.3, 0.0)
        if frame is not None and robot.feed(frame):
            return round(k * 0.02, 2)
    return None


def eavesdropper():
    """Return ((commands, of which in clear), (poses, of which in clear)) of 800 cycles."""
    ups, downs = [], []

    def tap(k, robot, bridge, up, down):
        downs.append(down[-1])
        if up:
            ups.append(up[-1])

    run_session(800, on_cycle=tap)
    counts = dict.fromkeys(('bytes_in', 'crc_errors', 'malformed', 'overruns'), 0)
    heard = [f for frame in ups + downs for f in p.FrameReader(64, counts).feed(frame)]
    commands = [f for f in heard if isinstance(f, p.CommandWire) and f.kind != K.HELLO]
    poses = [f for f in heard if isinstance(f, p.TelemetryFrame)]
    return ((len(commands), sum((c.v_code, c.omega_code) == (300, 100) for c in commands)),
            (len(poses), sum(abs(f.y - 0.5) < 0.002 for f in poses)))


def load():
    """Return the bytes per cycle each way of a 1600-cycle genuine session."""
    _, _, _, _, sent = run_session(1600)
    return sent[0] / 1600, sent[1] / 1600


def main() -> int:
    """Print every measurement."""
    print('protocol version', p.VERSION)
    print('preplay: echo lead {}, accepted {} of 50'.format(*preplay()))
    print('same-boot replay: {} of {} poses published, {} blocks verified'.format(
        *same_boot_replay()))
    print('teleport: {} published (key), {} (no key)'.format(teleport(True), teleport(False)))
    print('cross-robot relay: {} of 500 accepted, {} m'.format(*cross_robot_relay()))
    print('genuine frame + 13 junk in one read: {} accepted'.format(chunking()))
    print('rollback of 3000 counters: link back after {} s'.format(rollback()))
    (n_cmd, clear_cmd), (n_pose, clear_pose) = eavesdropper()
    print('eavesdropper: {} of {} command values, {} of {} poses in clear'.format(
        clear_cmd, n_cmd, clear_pose, n_pose))
    print('load: {:.2f} bytes/cycle laptop -> robot, {:.2f} robot -> laptop (limit 15.36)'.format(
        *load()))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
