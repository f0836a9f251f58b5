"""
The attacks of issue 20 against the link, each reproduced as an attacker would run it.

Every test here failed on the protocol v2 code (commit aa3bdef, run against that tree: see
docs/protocol.md section 12 for the outcome each one measured there and here) and passes on
v3.  Library level, no ROS: the robot is a :class:`RobotLink`, the laptop a
:class:`BridgeLink` driven once per 20 ms cycle (its :meth:`command` calls are the laptop's
own clock), the channel a list the attacker reads, jams and writes.
"""

import os
import random
import stat
import threading

import pytest
from t3mpc_ros.link import reference as p
from test_protocol import KEY, run_session

K = p.CommandKind
MASTER = bytes(range(100, 132))


def telemetry_poses(events):
    return [e for e in events if isinstance(e, p.TelemetryFrame)]


# --------------------------------------------------------------------------------------------
# 1. Pre-play: a forged CRC-only telemetry frame far ahead must not move the echoed tick
# --------------------------------------------------------------------------------------------

def test_attack_preplay_a_forged_seq_ahead_does_not_make_old_commands_fresh():
    robot, bridge, _, _, _ = run_session(200)
    latest = bridge.latest_tick
    # One forged telemetry frame (right CRC, nothing else) 127 ticks ahead of the robot.
    bridge.feed(p.telemetry_frame((latest + 127) & 0xFF, 1.2, 0.5, 0.1, 0.0, 0.0))
    # The attacker jams the laptop -> robot leg and records what the laptop sends now.
    bridge.resync()                                 # a SYNC first: it places on its own
    recorded = [bridge.command(0.8, 0.0) for _ in range(5)]
    # At most the periods the laptop counted since its last verified block, plus one: the
    # robot's real newest tick then (its frame 199 was in flight, 5 periods passed) + 1.
    assert bridge.latest_tick <= robot.tick + 5 + 1 < latest + 127
    assert bridge.counts['echo_bounded'] == 5
    # The operator's STOP is jammed too; 2.5 s later the robot's clock reaches the forged
    # tick and the attacker plays the recorded commands.
    for _ in range(127 + 2):
        robot.next_frame(1.2, 0.5, 0.1, 0.0, 0.0)
    accepted = []
    for frame in recorded:
        accepted += robot.feed(frame)
        robot.next_frame(1.2, 0.5, 0.1, 0.0, 0.0)
    assert accepted == []
    assert robot.counts['stale'] + robot.counts['unsynced'] + robot.counts['mac_errors'] >= 5


# --------------------------------------------------------------------------------------------
# 2. Same-boot replay after a forced resync
# --------------------------------------------------------------------------------------------

def _record_session(cycles):
    """Run a genuine session; return (robot, bridge, every robot frame by tick)."""
    by_tick = {}

    def tap(k, robot, bridge, up, down):
        by_tick[robot.tick - 1] = down[-1]

    robot, bridge, _, _, _ = run_session(cycles, on_cycle=tap)
    return robot, bridge, by_tick


def test_attack_same_boot_replay_after_a_forced_resync_publishes_nothing():
    robot, bridge, frames = _record_session(400)
    verified = bridge.counts['blocks_verified']
    # The robot is jammed; the attacker plays a recorded 2.4 s window of this boot (ticks
    # 260..379: their seqs are behind, four in a row force the resync) in a loop for 12 s.
    window = [frames[t] for t in range(260, 380)]
    events = []
    for loop in range(5):
        for frame in window:
            robot.next_frame(1.0, 0.5, 0.1, 0.0, 0.0)           # jammed
            events += bridge.feed(frame)
            bridge.command(0.8, 0.0)
    assert bridge.counts['resyncs'] >= 1
    published = len(telemetry_poses(events))
    assert published == 0                       # no replayed pose reaches the controller
    assert bridge.counts['blocks_verified'] == verified
    assert bridge.counts['announces_stale'] >= 1


# --------------------------------------------------------------------------------------------
# 3. Teleport after a resync
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('authenticated', [True, False], ids=['key', 'plain'])
def test_attack_teleport_after_a_forced_resync_is_not_published(authenticated):
    key = KEY if authenticated else None
    robot = p.RobotLink(key, authenticated, rng=random.Random(3))
    bridge = p.BridgeLink(key, authenticated)
    robot, bridge, _, _, _ = run_session(200, robot=robot, bridge=bridge)
    seq = (robot.tick + 160) & 0xFF            # behind the stream's window: "old"
    events = []
    # Four forged frames every 0.4 s, seqs following each other far from the stream's: each
    # group forces a resync, then teleports the robot 5 m away.
    for group in range(6):
        for i in range(4):
            events += bridge.feed(p.telemetry_frame((seq + i) & 0xFF, 6.0, 5.0, 0.0, 0.0, 0.0))
        seq = (seq + 3 + 160) & 0xFF
        for _ in range(20):
            robot.next_frame(1.0, 0.5, 0.1, 0.0, 0.0)         # jammed
            bridge.command(0.3, 0.0)
    assert bridge.counts['resyncs'] >= 5
    assert [e for e in telemetry_poses(events) if abs(e.x - 1.2) > 0.5] == []


# --------------------------------------------------------------------------------------------
# 4. Cross-robot relay
# --------------------------------------------------------------------------------------------

def test_attack_cross_robot_relay_moves_nothing():
    keys = {i: p.robot_key(MASTER, i) for i in (1, 2)}
    assert keys[1] != keys[2]
    robot_a = p.RobotLink(keys[1], robot_id=1, rng=random.Random(1))
    robot_b = p.RobotLink(keys[2], robot_id=2, rng=random.Random(2))
    bridge_a = p.BridgeLink(keys[1], robot_id=1)
    robot_a, bridge_a, accepted_a, _, _ = run_session(300, robot=robot_a, bridge=bridge_a)
    assert len(accepted_a) > 200
    # Bridge A's frames relayed to robot B (and B's stream to bridge A): nothing is accepted.
    accepted_b = []
    for _ in range(300):
        bridge_a.feed(robot_b.next_frame(0.0, 0.0, 0.0, 0.0, 0.0))
        frame = bridge_a.command(0.8, 0.0)
        if frame is not None:
            accepted_b += robot_b.feed(frame)
    assert accepted_b == []
    # Even two robots that shared a key would refuse each other's commands (robot_id binds).
    same_key = p.RobotLink(keys[1], robot_id=2, epoch=robot_a.epoch)
    for _ in range(robot_a.tick):
        same_key.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(20):
        frame = bridge_a.command(0.8, 0.0)
        if frame is not None:
            assert same_key.feed(frame) == []
        same_key.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    assert same_key.counts['accepted'] == 0


# --------------------------------------------------------------------------------------------
# 5. Python and C agree on chunks (section 7.3 in any chunking)
# --------------------------------------------------------------------------------------------

def _junk(count):
    # Three-byte payloads with a CRC that does not fit: each one a CRC-failed candidate.
    return b''.join(b'\x00' + p.cobs_encode(bytes([0xC8, i + 1, 0x55])) + b'\x00'
                    for i in range(count))


@pytest.mark.parametrize('chunking', ['one_chunk', 'bytes', 'frames'])
def test_a_genuine_frame_then_junk_is_judged_the_same_in_any_chunking(chunking):
    robot = p.RobotLink(KEY, epoch=0x1A2B3C4D)
    for _ in range(51):
        robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    sync = p.command_frame(K.SYNC, 0.2, 0.0, counter=100, key=KEY, epoch=0x1A2B3C4D,
                           echo_tick=50)
    assert len(robot.feed(sync)) == 1
    robot.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
    normal = p.command_frame(K.NORMAL, 0.3, 0.0, counter=101, key=KEY, epoch=0x1A2B3C4D,
                             echo_tick=51)
    stream = normal + _junk(13)
    if chunking == 'one_chunk':
        pieces = [stream]
    elif chunking == 'bytes':
        pieces = [stream[i:i + 1] for i in range(len(stream))]
    else:
        pieces = [normal] + [_junk(1)] * 13
    accepted = []
    for piece in pieces:
        accepted += robot.feed(piece)
    # The junk after the frame is counted after it: the frame is placed and acted on.
    assert [c.counter for c in accepted] == [101]
    assert robot.counts['crc_errors'] + robot.counts['malformed'] == 13
    assert robot.counts['unsynced'] == 0


# --------------------------------------------------------------------------------------------
# 6. Smaller ones: a FIFO as key file, erased EEPROM, rolled-back counter file
# --------------------------------------------------------------------------------------------

def test_a_fifo_as_key_file_is_refused_at_once(tmp_path):
    fifo = tmp_path / 'link.key'
    os.mkfifo(fifo, 0o600)
    outcome = []

    def load():
        try:
            p.load_key(str(fifo), None)
        except p.ProtocolError as err:
            outcome.append(str(err))

    thread = threading.Thread(target=load, daemon=True)
    thread.start()
    thread.join(timeout=5.0)
    hung = thread.is_alive()
    if hung:
        # Unblock the reader of the old code (it waits for a writer) before failing.
        with open(fifo, 'w') as writer:
            writer.write(KEY.hex())
        thread.join(timeout=5.0)
    assert not hung, 'load_key blocked on the FIFO'
    assert outcome and 'not a regular file' in outcome[0]
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_an_erased_eeprom_does_not_repeat_an_epoch():
    # Two boots after a chip erase: the EEPROM boot count is 0 both times, the entropy of
    # each boot (watchdog jitter on the chip, os.urandom here) differs.
    epochs = [p.derive_epoch(KEY, 0, 0, 0, os.urandom(8)) for _ in range(2)]
    assert epochs[0] != epochs[1]
    recorded = []

    def tap(k, robot, bridge, up, down):
        recorded.extend(up)

    first = p.RobotLink(KEY, epoch_fn=lambda sub: epochs[0])
    run_session(600, robot=first, on_cycle=tap)
    assert first.counts['accepted'] > 500
    # The second boot: every recorded command is played to it, at the matching ticks.
    second = p.RobotLink(KEY, epoch_fn=lambda sub: epochs[1])
    accepted = []
    for frame in recorded:
        second.next_frame(0.0, 0.0, 0.0, 0.0, 0.0)
        accepted += second.feed(frame)
    assert accepted == []


def test_a_rolled_back_counter_file_recovers_within_seconds():
    robot, bridge, accepted, _, _ = run_session(300, bridge=p.BridgeLink(KEY, counter_start=9000))
    assert len(accepted) > 250
    used = bridge.counter
    persisted = []
    # The bridge restarts from a counter file rolled back by 3000 counters (60 s).
    restarted = p.BridgeLink(KEY, counter_start=used - 3000, before_use=persisted.append)
    _, restarted, accepted, _, _ = run_session(150, robot=robot, bridge=restarted)
    assert restarted.counts['counter_recoveries'] == 1
    assert restarted.counter > used and persisted and max(persisted) > used
    # Commands flow again within 3 s (150 cycles), not 3000 / 25 = 120 s.
    assert len(accepted) > 50
    assert min(c.counter for c in accepted) > used


# --------------------------------------------------------------------------------------------
# Confidentiality: an eavesdropper without the key
# --------------------------------------------------------------------------------------------

def test_a_recorded_session_decoded_without_the_key_yields_no_values_and_no_poses():
    up, down, poses = [], [], []

    def tap(k, robot, bridge, up_queue, down_queue):
        down.append(down_queue[-1])
        poses.append((robot.tick - 1, 1.0 + 0.001 * k, 0.5, 0.1, 0.05, 0.0))
        if up_queue:
            up.append(up_queue[-1])

    robot, bridge, accepted, _, _ = run_session(800, on_cycle=tap)
    assert len(accepted) > 700
    counts = dict.fromkeys(('bytes_in', 'crc_errors', 'malformed', 'overruns'), 0)
    listener = p.FrameReader(64, counts)
    heard = [f for frame in up + down for f in listener.feed(frame)]
    commands = [f for f in heard if isinstance(f, p.CommandWire) and f.kind != K.HELLO]
    telemetry = [f for f in heard if isinstance(f, p.TelemetryFrame)]
    assert len(commands) > 700 and len(telemetry) > 600
    # The laptop sent v = 0.3 m/s, omega = 0.1 rad/s (codes 300, 100) in every command;
    # no frame carries them in clear.
    assert not any((c.v_code, c.omega_code) == (300, 100) for c in commands)
    # Nor does any telemetry frame carry a pose the robot reported (to the millimetre).
    truth = {round(x, 3) for _, x, *_ in poses}
    assert not any(round(f.x, 3) in truth and abs(f.y - 0.5) < 0.002 for f in telemetry)
    assert counts['crc_errors'] == counts['malformed'] == 0


# --------------------------------------------------------------------------------------------
# The laptop's STATUS watch: a jammed page is noticed
# --------------------------------------------------------------------------------------------

def test_a_jammed_status_page_is_missing_in_the_laptops_page_times():
    robot = p.RobotLink(KEY, rng=random.Random(3))
    bridge = p.BridgeLink(KEY)
    for k in range(800):                               # 16 s, 2.5 cycles of each page
        frame = robot.next_frame(1.0, 0.5, 0.1, 0.0, 0.0)
        tick = robot.tick - 1
        jammed = tick % 10 == 0 and p.seal_page(tick) == 1
        if not jammed:
            bridge.feed(frame, now=k * 0.02)
        command = bridge.command(0.3, 0.1, now=k * 0.02 + 0.005)
        if command is not None:
            robot.feed(command)
    assert sorted(bridge.page_verified_at) == [2, 3, 4]
    assert all(799 * 0.02 - at <= 1.7 for at in bridge.page_verified_at.values())
