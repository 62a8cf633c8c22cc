"""`ninode replay`: offline verification of recorded commands, and republishing a session on ROS 2.

The sessions are real: `ninode session` runs plant, controller and recorder as ROS 2 processes (lockstep and
realtime), and the tests check the recorded commands against the controller file the session names.
"""
import dataclasses
import importlib.metadata
import subprocess

import numpy as np
import pytest

from ninode_ros import cli
from ninode_ros.ros.env import node_executable, stop_process
from ninode_ros.ros.playback import load_recording, playback_qos, playback_schedule
from ninode_ros.sessions.reader import read_session
from ninode_ros.sessions.record import load_session_controller, recorded_controller_settings, session_record
from ninode_ros.sessions.verify import ReplayError, node_tick, verify_commands

from support import rewrite, run_cli


def test_verify_reproduces_a_lockstep_session_and_rejects_another_controller(recorded, capsys):
    assert cli.main(['replay', str(recorded['lockstep']), '--verify']) == 0
    out = capsys.readouterr().out
    assert 'hash' in out and '= recorded' in out
    deviation = float(out.split('max force deviation: ')[1].split()[0])
    assert deviation <= 1e-9
    assert '1001 measurements answered one to one' in out
    version = importlib.metadata.version('ninode_ros')     # the recorder process ran the installed package
    assert f'recorded with ninode_ros {version}; verifying with {version}' in out

    # the same session checked against another controller file: different hash, commands not reproduced
    assert cli.main(['replay', str(recorded['lockstep']), '--verify',
                     '--controller', str(recorded['controllers'][1])]) == 1
    out = capsys.readouterr().out
    assert 'DIFFERS from the recorded' in out
    assert float(out.split('max force deviation: ')[1].split()[0]) > 1e-6


def test_verify_detects_a_changed_command(recorded):
    """The comparison itself (not only the hash) catches a recorded force that the controller did not compute."""
    session = read_session(recorded['lockstep'])
    record = session_record(session)
    params = load_session_controller(session).params
    tick = node_tick(params, record.h, None)
    exact = verify_commands(record, params, tick=tick)
    assert exact.passed() and exact.ticks == len(record.forces) and exact.state_deviation <= 1e-9
    # as if the controller had sent (and the plant applied) a slightly different force at tick 500
    forces, effort = record.forces.copy(), record.effort.copy()
    forces[500, 1] += 1e-7
    effort[501, 1] = forces[500, 1]
    altered = dataclasses.replace(record, forces=forces, effort=effort)
    result = verify_commands(altered, params, tick=tick)
    assert not result.passed() and result.first_bad_tick == 500
    assert result.force_deviation == pytest.approx(1e-7, rel=1e-3)


def test_verify_matches_realtime_ticks_to_their_measurements(recorded, capsys):
    record = session_record(read_session(recorded['realtime']))
    assert record.mode == 'realtime'
    assert cli.main(['replay', str(recorded['realtime']), '--verify']) == 0
    out = capsys.readouterr().out
    assert 'realtime session' in out and 'matched to the measurement it used' in out
    assert float(out.split('max force deviation: ')[1].split()[0]) <= 1e-9


def test_verify_refuses_a_session_without_its_controller_file(recorded, tmp_path, capsys):
    controller = tmp_path / 'moved.yaml'
    controller.write_bytes(recorded['controllers'][0].read_bytes())
    session = tmp_path / 'session.mcap'
    session.write_bytes(recorded['lockstep'].read_bytes())
    original = recorded['controllers'][0]
    hidden = original.with_suffix('.hidden')
    original.rename(hidden)
    try:
        assert cli.main(['replay', str(session), '--verify']) == 2
        assert 'not found; pass --controller' in capsys.readouterr().err
        # a --controller that is not a file is named as the user's, not as the session's
        assert cli.main(['replay', str(session), '--verify', '--controller', '/dev/zero']) == 2
        assert capsys.readouterr().err.strip() == 'replay --verify: --controller /dev/zero: not a regular file'
        assert cli.main(['replay', str(session), '--verify', '--controller', str(tmp_path / 'none.yaml')]) == 2
        assert capsys.readouterr().err.strip() == f'replay --verify: --controller {tmp_path / "none.yaml"}: not found'
        assert cli.main(['replay', str(session), '--verify', '--controller', str(controller)]) == 0
    finally:
        hidden.rename(original)


def test_playback_schedule_and_qos():
    schedule = playback_schedule([5_000_000_000, 5_500_000_000, 7_000_000_000], 2.0)
    np.testing.assert_allclose(schedule.offsets, [0.0, 0.25, 1.0])
    assert schedule.gaps_cut == 0 and schedule.recorded_s == 2.0
    # a message logged 1e18 ns late (or at 2^64 - 1 ns) waits max_gap, not 30 years; the cut is counted
    late = playback_schedule([0, 1_000_000, 10**18, 2**64 - 1], 1.0, max_gap=0.5)
    np.testing.assert_allclose(late.offsets, [0.0, 0.001, 0.501, 1.001])
    assert late.gaps_cut == 2
    for rate in (0.0, -1.0, float('nan'), float('inf'), 1e9):
        with pytest.raises(ReplayError, match='--rate'):
            playback_schedule([0], rate)
    for gap in (0.0, float('nan'), float('inf'), -1.0):
        with pytest.raises(ReplayError, match='--max-gap'):
            playback_schedule([0], 1.0, gap)
    for offers in ('- {depth: -1}\n', '- {depth: 1e30}\n', '- {depth: many}\n', 'a: &a [1]\nb: *a\n'):
        with pytest.raises(ReplayError, match='offered_qos_profiles'):
            playback_qos(offers)
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    reliable = playback_qos('- {history: keep_last, depth: 1000, reliability: reliable, durability: volatile}\n')
    assert reliable.reliability == ReliabilityPolicy.RELIABLE and reliable.depth == 1000
    mixed = playback_qos('- {reliability: reliable, durability: transient_local, depth: 5}\n'
                         '- {reliability: best_effort, durability: transient_local, depth: 5}\n')
    assert mixed.reliability == ReliabilityPolicy.BEST_EFFORT and mixed.depth == 10
    assert mixed.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert playback_qos('').reliability == ReliabilityPolicy.RELIABLE


def test_replay_republishes_the_recorded_bytes(recorded, ros_env, tmp_path):
    """Replay two topics into a fresh recorder: every message arrives, byte for byte, in order."""
    topics = ['/joint_states', '/ninode_controller/commands']
    with pytest.raises(ReplayError, match='not recorded'):
        load_recording(recorded['lockstep'], ['/no_such_topic'])
    output = tmp_path / 'replayed.mcap'
    log = open(tmp_path / 'recorder.log', 'w')
    recorder = subprocess.Popen([str(node_executable('recorder', env=ros_env)), '--ros-args', '-p',
                                 f'output:={output}'], env=ros_env, stdout=log, stderr=subprocess.STDOUT)
    try:
        result = run_cli('replay', recorded['lockstep'], '--topics', *topics, '--rate', 2.0,
                         '--wait-for-subscribers', 120, env=ros_env)
        assert result.returncode == 0, result.stdout + result.stderr
        assert 'published /joint_states 1001, /ninode_controller/commands 1001' in result.stdout
    finally:
        assert stop_process(recorder) == 0, (tmp_path / 'recorder.log').read_text()
    original = load_recording(recorded['lockstep'], topics)
    replayed = load_recording(output)
    assert sorted(replayed.topics) == topics
    for topic in topics:
        want = [data for _, t, data in original.messages if t == topic]
        got = [data for _, t, data in replayed.messages if t == topic]
        differ = [i for i, (a, b) in enumerate(zip(got, want)) if a != b]
        assert got == want, f'{topic}: {len(got)} replayed, {len(want)} recorded, first difference at {differ[:1]}'


def test_a_cut_recording_replays_and_verifies_up_to_the_cut(recorded, tmp_path, capsys):
    data = recorded['lockstep'].read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 2 // 3])
    with pytest.warns(UserWarning, match='incomplete session file'):
        recording = load_recording(cut)
    full = load_recording(recorded['lockstep'])
    assert not recording.complete and 0 < len(recording.messages) < len(full.messages)
    # what survives is the full recording's messages of the intact chunks, in the same order (not necessarily a
    # prefix: log times of different topics interleave across a chunk boundary)
    recovered = set(recording.messages)
    assert len(recovered) == len(recording.messages)
    assert recording.messages == [message for message in full.messages if message in recovered]
    # verification says what it checked, but a cut recording does not verify unless that is asked for
    assert cli.main(['replay', str(cut), '--verify']) == 1
    captured = capsys.readouterr()
    assert 'replay --verify: warning: ' in captured.err and 'incomplete session file' in captured.err
    assert 'FAIL: the recording is incomplete' in captured.out and 'OK' not in captured.out
    assert cli.main(['replay', str(cut), '--verify', '--allow-incomplete']) == 0
    assert 'OK: the recorded commands are reproduced (incomplete recording' in capsys.readouterr().out


def test_every_chunk_boundary_of_a_lockstep_recording_keeps_each_commands_measurement(recorded, tmp_path):
    """Cut after each chunk (what kill -9 leaves): no prefix holds more commands than measurements (the recorder's
    drain repeats its passes until one takes nothing, so a state that arrived mid-pass is not left for the next chunk
    while its command is in this one)."""
    from mcap.reader import make_reader
    data = recorded['lockstep'].read_bytes()
    with open(recorded['lockstep'], 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 2
    for k, chunk in enumerate(chunks[:-1]):
        cut = tmp_path / f'cut_{k}.mcap'
        cut.write_bytes(data[:chunk.chunk_start_offset + chunk.chunk_length + chunk.message_index_length])
        with pytest.warns(UserWarning, match='incomplete session file'):
            recording = load_recording(cut)
        topics = [t for _, t, _ in recording.messages]
        assert topics.count('/ninode_controller/commands') <= topics.count('/joint_states'), f'after chunk {k}'


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_a_recording_cut_before_its_closing_record_knows_how_its_controller_ran(recorded, tmp_path, mode):
    """The closing rosbag2 record (which holds ninode.controller_mode/_h/_z) is what a killed recorder never writes;
    the controller's own report, recorded at the start, then says how the controller ran: mode and h are the same
    as the complete recording's, never inferred from a pairing that the cut may break."""
    full = read_session(recorded[mode])
    data = recorded[mode].read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 2 // 3])
    with pytest.warns(UserWarning, match='incomplete session file'):
        session = read_session(cut)
    assert 'ninode.controller_mode' not in session.metadata.custom_data      # the closing record is gone
    settings = recorded_controller_settings(session)
    assert settings['ninode.controller_mode'] == mode == full.metadata.custom_data['ninode.controller_mode']
    assert float(settings['ninode.controller_h']) == float(full.metadata.custom_data['ninode.controller_h'])
    record, complete = session_record(session), session_record(full)
    assert (record.mode, record.h) == (complete.mode, complete.h) == (mode, complete.h)


# ---------------------------------------------------------------------------------- forged copies of real sessions
def _edit_message(messages, topic: str, index: int, change):
    """Messages with the index-th message of `topic` deserialized, changed and serialized again."""
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    cls = JointState if topic == '/joint_states' else Float64MultiArray
    rows = [i for i, m in enumerate(messages) if m[0] == topic]
    message = deserialize_message(messages[rows[index]][3], cls)
    change(message)
    messages = [list(m) for m in messages]
    messages[rows[index]][3] = serialize_message(message)
    return messages


def test_verify_refuses_forged_copies_of_a_realtime_session(recorded, tmp_path, capsys, ament_prefix):
    """Realtime verification cannot be fooled either: a forged command, an extra command no controller state
    accounts for, an applied force that is no command, a NaN measurement each make it fail, naming why."""
    record = session_record(read_session(recorded['realtime']))
    ticks = np.flatnonzero(np.any(record.forces != 0.0, axis=1))
    k = int(ticks[len(ticks) // 2])

    def forge_command(m):
        m.data = [x + 1e-6 for x in m.data]

    def extra_command(messages):
        # published just before command k + 1: no controller state pairs with it
        from rclpy.serialization import deserialize_message, serialize_message
        from std_msgs.msg import Float64MultiArray
        i = [n for n, m in enumerate(messages) if m[0] == '/ninode_controller/commands'][k + 1]
        extra = deserialize_message(messages[i][3], Float64MultiArray)
        extra.data = [0.5, 0.5, 0.5]
        return messages[:i] + [[messages[i][0], messages[i][1] - 1, messages[i][2] - 1,
                                serialize_message(extra)]] + messages[i:]

    measurement = int(np.searchsorted(record.measurement_publish_ns, record.command_publish_ns[k])) + 2
    cases = {
        'forged command': (lambda ms: _edit_message(ms, '/ninode_controller/commands', k, forge_command),
                           'deviate from the recorded ones'),
        'unaccounted command': (extra_command, 'non-zero commands were not recomputed'),
        'forged applied force': (lambda ms: _edit_message(ms, '/joint_states', measurement,
                                                          lambda m: setattr(m, 'effort', [7.0, 7.0, 7.0])),
                                 'applied force that is no recorded command'),
        'NaN measurement': (lambda ms: _edit_message(ms, '/joint_states', measurement,
                                                     lambda m: setattr(m, 'position', [float('nan')] * 3)),
                            'position[0] is nan'),
    }
    for name, (change, reason) in cases.items():
        path = rewrite(recorded['realtime'], tmp_path / f'{name.replace(" ", "_")}.mcap', change)
        assert cli.main(['replay', str(path), '--verify']) == 1, name
        out = capsys.readouterr().out
        assert 'FAIL: ' in out and reason in out and 'OK' not in out, (name, out)
    # the unchanged copy still verifies: the forgeries, not the copying, make the difference
    copy = rewrite(recorded['realtime'], tmp_path / 'copy.mcap', lambda ms: ms)
    assert cli.main(['replay', str(copy), '--verify']) == 0, capsys.readouterr().out
