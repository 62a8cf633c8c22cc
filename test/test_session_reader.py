"""read_session: numpy fast path == mcap_ros2 on every message, generic fallback, recovery of cut/corrupt files."""
import json
import struct
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import Twist
from mcap.reader import make_reader
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from ninode_ros.ros.recorder_node import SessionWriter
from ninode_ros.sessions import schema as ms
from ninode_ros.sessions.reader import (
    ClockSeries,
    JointStates,
    MessageList,
    SessionFileError,
    read_session,
)
from ninode_ros.sessions.writer import SessionWriteError
from plant_sim.chain import load_chain

from support import assert_matches_mcap_ros2, bits

NAMES = ['mass_1', 'mass_2', 'mass_3']
pytestmark = pytest.mark.usefixtures('ament_prefix')


# ---------------------------------------------------------------- an independent CDR encoder (nonzero padding)
class _Encoder:
    def __init__(self, big_endian=False, empty_string_as_zero=False):
        self.e = '>' if big_endian else '<'
        self.zero = empty_string_as_zero
        self.out = bytearray(b'\x00\x00\x00\x00' if big_endian else b'\x00\x01\x00\x00')

    def align(self, n):
        while (len(self.out) - 4) % n:
            self.out.append(0xAB)      # rmw leaves padding uninitialised: the reader must ignore it

    def pack(self, fmt, *values, alignment=4):
        self.align(alignment)
        self.out += struct.pack(self.e + fmt, *values)

    def string(self, text):
        raw = text.encode()
        if not raw and self.zero:
            self.pack('I', 0)
        else:
            self.pack('I', len(raw) + 1)
            self.out += raw + b'\x00'

    def doubles(self, values):
        self.pack('I', len(values))
        if len(values):
            self.pack(f'{len(values)}d', *values, alignment=8)


def encode_joint_state(sec, nanosec, frame_id, names, position, velocity, effort, **kw) -> bytes:
    enc = _Encoder(**kw)
    enc.pack('iI', sec, nanosec)
    enc.string(frame_id)
    enc.pack('I', len(names))
    for name in names:
        enc.string(name)
    for values in (position, velocity, effort):
        enc.doubles(values)
    return bytes(enc.out)


def encode_multi_array(dims, data_offset, data, **kw) -> bytes:
    enc = _Encoder(**kw)
    enc.pack('I', len(dims))
    for label, size, stride in dims:
        enc.string(label)
        enc.pack('II', size, stride)
    enc.pack('I', data_offset)
    enc.doubles(data)
    return bytes(enc.out)


def encode_clock(sec, nanosec, **kw) -> bytes:
    enc = _Encoder(**kw)
    enc.pack('iI', sec, nanosec)
    return bytes(enc.out)


def encode_float64(value, **kw) -> bytes:
    enc = _Encoder(**kw)
    enc.pack('d', value, alignment=8)
    return bytes(enc.out)


# ---------------------------------------------------------------- session files
SPECIAL = [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1.7976931348623157e308]


def _values(rng, n):
    v = rng.standard_normal(n) * 10.0 ** rng.integers(-5, 5, n)
    v[rng.random(n) < 0.05] = rng.choice(SPECIAL)
    return [float(x) for x in v]


def session_messages(n, seed=0) -> dict:
    """topic -> (type, [payload bytes]) covering every layout the fast path must handle."""
    rng = np.random.default_rng(seed)
    joint_states, commands, state, clock, storage, tick, twists, strings = [], [], [], [], [], [], [], []
    for k in range(n):
        sec, nanosec = int(rng.integers(-2**31, 2**31)), int(rng.integers(0, 10**9))
        variant = k % 4
        if variant == 0:     # what rmw serializes
            msg = JointState(name=NAMES, position=_values(rng, 3), velocity=_values(rng, 3))
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
            joint_states.append(serialize_message(msg))
        else:                # little/big endian, empty frame_id written with length 0 or 1, garbage padding
            joint_states.append(encode_joint_state(sec, nanosec, '', NAMES, _values(rng, 3), _values(rng, 3), [],
                                                   big_endian=variant == 3, empty_string_as_zero=variant == 2))
        commands.append(serialize_message(Float64MultiArray(data=_values(rng, 3))) if k % 2 else
                        encode_multi_array([], 0, _values(rng, 3), big_endian=k % 3 == 0))
        dims = [('rows', 2, 4), ('cols', 2, 2)]
        state.append(encode_multi_array(dims, 1, _values(rng, 4), big_endian=k % 5 == 0))
        clock.append(serialize_message(Clock()) if k == 0 else encode_clock(sec, nanosec, big_endian=k % 2 == 0))
        storage.append(serialize_message(Float64(data=_values(rng, 1)[0])) if k % 2 else
                       encode_float64(_values(rng, 1)[0], big_endian=k % 3 == 0))
        tick.append(serialize_message(Float64(data=float(k))))
        twist = Twist()
        twist.linear.x, twist.angular.z = _values(rng, 2)
        twists.append(serialize_message(twist))
        strings.append(serialize_message(String(data=f'message {k} é')))
    return {
        '/joint_states': ('sensor_msgs/msg/JointState', joint_states),
        '/clock': ('rosgraph_msgs/msg/Clock', clock),
        '/ninode_controller/commands': ('std_msgs/msg/Float64MultiArray', commands),
        '/ninode_controller/state': ('std_msgs/msg/Float64MultiArray', state),
        '/ninode_controller/storage': ('std_msgs/msg/Float64', storage),
        '/ninode_controller/tick_time': ('std_msgs/msg/Float64', tick),
        '/cmd_vel': ('geometry_msgs/msg/Twist', twists),
        '/chatter': ('std_msgs/msg/String', strings),
    }


def write_session(path, topics: dict, chunk_size=1024 * 1024, plant_params=None, empty_topics=()) -> Path:
    custom = ms.session_custom_data(start_ns=time.time_ns(), topics=[f'{t}:{ty}' for t, (ty, _) in topics.items()],
                                    plant_params_file=plant_params)
    writer = SessionWriter(path, custom, chunk_size=chunk_size)
    channels = {topic: writer.add_topic(topic, type_name, []) for topic, (type_name, _) in topics.items()}
    for topic, type_name in empty_topics:
        writer.add_topic(topic, type_name, [])
    n = max((len(msgs) for _, msgs in topics.values()), default=0)
    for k in range(n):
        for topic, (_, msgs) in topics.items():
            if k < len(msgs):
                writer.write(channels[topic], 1_000 + k, 500 + k, msgs[k])
    writer.close()
    return Path(path)


# ---------------------------------------------------------------- tests
def test_an_output_whose_folder_cannot_be_made_is_one_error(tmp_path):
    (tmp_path / 'afile').write_text('x')
    with pytest.raises(SessionWriteError, match=r'^output .*afile/s\.mcap: cannot make its folder .*afile \(File '
                                                r'exists\)$'):
        SessionWriter(tmp_path / 'afile' / 's.mcap', {})
    assert (tmp_path / 'afile').read_text() == 'x'


def test_fast_path_equals_mcap_ros2_on_every_message(tmp_path):
    topics = session_messages(400)
    path = write_session(tmp_path / 's.mcap', topics, chunk_size=16 * 1024)
    session = read_session(path)
    assert session.recovery.complete and session.recovery.messages == 8 * 400
    assert isinstance(session.joint_states, JointStates) and session.joint_states.positions.shape == (400, 3)
    assert session.joint_states.names == tuple(NAMES) and session.joint_states.efforts.shape == (400, 0)
    assert session.commands.forces.shape == (400, 3) and session.commands.forces is session.commands.data
    assert isinstance(session.clock, ClockSeries)
    assert isinstance(session['/cmd_vel'], MessageList) and isinstance(session['/chatter'], MessageList)
    assert session['/chatter'].messages[7].data == 'message 7 é'
    assert set(session.diagnostics) == {'/ninode_controller/state', '/ninode_controller/storage',
                                        '/ninode_controller/tick_time'}
    assert np.array_equal(session['/ninode_controller/tick_time'].data, np.arange(400.0))
    assert np.array_equal(session.joint_states.log_time, 1_000 + np.arange(400))
    assert np.array_equal(session.joint_states.publish_time, 500 + np.arange(400))
    assert_matches_mcap_ros2(session, path)


def test_metadata_round_trips(tmp_path, plant_params):
    path = write_session(tmp_path / 's.mcap', session_messages(5), plant_params=plant_params)
    meta = read_session(path).metadata
    assert meta.profile == 'ros2' and meta.rosbag2['version'] == 9
    assert meta.plant_chain() == load_chain(plant_params)
    assert meta.plant_content_hash == load_chain(plant_params).content_hash()
    assert meta.plant_params_yaml == plant_params.read_text()
    assert meta.start_ns <= meta.end_ns
    assert json.loads(meta.custom_data[ms.KEY_TOPICS])[0] == '/joint_states:sensor_msgs/msg/JointState'
    assert meta.rosbag2['custom_data'] == meta.custom_data
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta.rosbag2['topics_with_message_count']}
    assert counts['/joint_states'] == 5 and meta.rosbag2['message_count'] == 40


def test_channel_without_messages_is_an_empty_series(tmp_path):
    path = write_session(tmp_path / 's.mcap', {}, empty_topics=[('/joint_states', 'sensor_msgs/msg/JointState'),
                                                               ('/ninode_controller/storage', 'std_msgs/msg/Float64'),
                                                               ('/chatter', 'std_msgs/msg/String')])
    session = read_session(path)
    assert len(session.joint_states) == 0 and session.joint_states.positions.shape[0] == 0
    assert session['/ninode_controller/storage'].data.shape == (0,)
    assert session['/chatter'].messages == []


def test_a_message_of_another_shape_is_skipped_and_counted(tmp_path):
    """Read what is valid: the shape most messages have is the session's (even when the odd one comes first); the
    others are left out of the topic and counted with the reason."""
    odd = [encode_joint_state(0, 0, '', ['mass_1', 'mass_2', 'mass_9'], [9.0] * 3, [], []),
           encode_joint_state(0, 1, '', NAMES, [1.0, 2.0, 3.0, 4.0], [], [])]
    good = [encode_joint_state(1, k, '', NAMES, [float(k)] * 3, [], [], big_endian=k % 2 == 0) for k in range(5)]
    path = write_session(tmp_path / 's.mcap', {'/joint_states': ('sensor_msgs/msg/JointState', odd + good)})
    session = read_session(path)
    js = session.joint_states
    assert js.names == tuple(NAMES) and np.array_equal(js.positions[:, 0], np.arange(5.0))
    assert np.array_equal(js.sequence, np.arange(2, 7))          # the recorded index of each message kept
    rejected = session.rejected['/joint_states']
    assert rejected.count == 2
    assert "message 0: joint names ('mass_1', 'mass_2', 'mass_9') where the session's messages have" in \
        rejected.reasons[0]
    assert 'message 1: position/velocity/effort lengths (4, 0, 0) where' in rejected.reasons[1]
    assert session.rejected_count() == 2 and session.recovery.messages == 7


def test_malformed_messages_are_skipped_and_counted(tmp_path):
    good = encode_joint_state(0, 0, '', NAMES, [1.0] * 3, [], [])
    bad = [good[:30], b'', b'\x00\x07\x00\x00' + good[4:], encode_joint_state(0, 0, '\xff', NAMES, [], [], [])[:12]]
    path = write_session(tmp_path / 's.mcap', {'/joint_states': ('sensor_msgs/msg/JointState', [good] + bad + [good]),
                                               '/chatter': ('std_msgs/msg/String', [b'\x00\x01\x00\x00\xff'])})
    session = read_session(path)
    assert len(session.joint_states) == 2 and session.rejected['/joint_states'].count == 4
    reasons = ' '.join(session.rejected['/joint_states'].reasons)
    assert 'needs bytes' in reasons and 'empty (0 bytes)' in reasons
    assert session.rejected['/chatter'].count == 1 and 'does not decode' in session.rejected['/chatter'].reasons[0]


def test_the_session_id_selects_the_session_s_messages(tmp_path):
    """With ninode.session_id recorded, a JointState must carry it as frame_id and a Float64MultiArray as its first
    layout label, even where foreign messages are the majority."""
    from ninode_ros.sessions.schema import KEY_SESSION_ID
    ours = [encode_joint_state(0, k, 'ours', NAMES, [1.0] * 3, [], []) for k in range(2)]
    theirs = [encode_joint_state(0, k, 'theirs', NAMES, [2.0] * 3, [], []) for k in range(5)]
    commands = [encode_multi_array([('ours', 3, 3)], 0, [1.0] * 3), encode_multi_array([], 0, [2.0] * 3),
                encode_multi_array([('theirs', 3, 3)], 0, [3.0] * 3)]
    path = tmp_path / 's.mcap'
    custom = ms.session_custom_data(start_ns=time.time_ns(), topics=[])
    custom[KEY_SESSION_ID] = 'ours'
    writer = SessionWriter(path, custom)
    js = writer.add_topic('/joint_states', 'sensor_msgs/msg/JointState', [])
    cmd = writer.add_topic('/ninode_controller/commands', 'std_msgs/msg/Float64MultiArray', [])
    for k, data in enumerate(theirs[:3] + ours + theirs[3:]):
        writer.write(js, k, k, data)
    for k, data in enumerate(commands):
        writer.write(cmd, k, k, data)
    writer.close()
    session = read_session(path)
    assert session.metadata.session_id == 'ours'
    assert len(session.joint_states) == 2 and session.joint_states.frame_id == 'ours'
    assert np.array_equal(session.joint_states.sequence, [3, 4])
    assert session.rejected['/joint_states'].count == 5
    assert "frame_id 'theirs' is not the session id 'ours'" in session.rejected['/joint_states'].reasons[0]
    assert np.array_equal(session.commands.forces, [[1.0] * 3])
    reasons = ' '.join(session.rejected['/ninode_controller/commands'].reasons)
    assert 'no layout label' in reasons and "first layout label 'theirs' is not the session id" in reasons


def test_many_distinct_layouts_cost_bounded_work(tmp_path):
    """Every message with its own frame_id: at most cdr.MAX_TEMPLATES templates are parsed, the rest is rejected."""
    from ninode_ros.sessions import cdr
    msgs = [encode_joint_state(0, 0, f'f{k:05d}', NAMES, [1.0] * 3, [], []) for k in range(3000)]
    path = write_session(tmp_path / 's.mcap', {'/joint_states': ('sensor_msgs/msg/JointState', msgs)})
    start = time.perf_counter()
    session = read_session(path)
    assert time.perf_counter() - start < 10
    assert len(session.joint_states) == 1 and session.rejected['/joint_states'].count == 2999
    assert any(f'more than {cdr.MAX_TEMPLATES} distinct layouts' in r
               for r in session.rejected['/joint_states'].reasons)


def test_corrupt_metadata_is_a_problem_not_a_crash(tmp_path, plant_params):
    """Malformed custom_data values are left out and listed in Session.problems; the messages are still read."""
    from ninode_ros.sessions.reader import MAX_PLANT_MASSES
    topics = session_messages(20)
    for value, expected in (('{"masses": [1,', 'ninode.plant_description is not valid JSON'),
                            ('[' * 50_000 + ']' * 50_000, 'ninode.plant_description is not valid JSON'),
                            (json.dumps({'masses': [-1.0], 'k_linear': [1.0], 'k_cubic': [0.0], 'timestep': 0.002}),
                             'chain.masses[0] = -1.0 must be positive'),
                            (json.dumps({'masses': [1.0] * (MAX_PLANT_MASSES + 1)}), 'more than the 1000 accepted'),
                            ('x' * (3 << 19), 'characters, more than')):
        path = tmp_path / f'meta_{len(value)}.mcap'
        custom = ms.session_custom_data(start_ns=time.time_ns(), topics=[], plant_params_file=plant_params)
        custom[ms.KEY_PLANT_DESCRIPTION] = value
        custom[ms.KEY_START_NS] = '9' * 5000
        writer = SessionWriter(path, custom)
        channel = writer.add_topic('/clock', 'rosgraph_msgs/msg/Clock', [])
        for k, data in enumerate(topics['/clock'][1]):
            writer.write(channel, k, k, data)
        writer.custom_data = {**custom, ms.KEY_PLANT_FILE: '/elsewhere.yaml'}     # the closing record disagrees
        writer.close()
        session = read_session(path)
        assert len(session.clock) == 20
        assert session.metadata.plant is None and expected in session.metadata.plant_problem, session.problems
        assert any(expected in p for p in session.problems)
        assert session.metadata.start_ns is None
        assert any('is not an integer' in p for p in session.problems)
        assert any('differ between the ninode_session record and the rosbag2 record' in p for p in session.problems)
        with pytest.raises(SessionFileError):
            session.metadata.plant_chain()
        assert all(len(p) <= 500 for p in session.problems)


def test_decompression_is_capped(tmp_path):
    """A chunk may not decompress past its record's size nor past the reader's limit: reading stops before it."""
    path = write_session(tmp_path / 's.mcap', session_messages(300, seed=3), chunk_size=8 * 1024)
    with pytest.warns(UserWarning, match='past the reader.s limit'):
        part = read_session(path, max_decompressed_bytes=40_000)
    assert 0 < part.recovery.messages < read_session(path).recovery.messages


def test_raw_messages_are_the_recorded_bytes(tmp_path):
    from ninode_ros.sessions.reader import read_raw_messages
    path = write_session(tmp_path / 's.mcap', session_messages(50, seed=4), chunk_size=4 * 1024)
    raw = read_raw_messages(path)
    with open(path, 'rb') as f:
        expected = [(m.log_time, c.topic, bytes(m.data)) for _, c, m in make_reader(f).iter_messages(
            log_time_order=False)]
    assert raw.messages == expected and raw.recovery.complete and raw.skipped == 0
    assert raw.topics['/joint_states'][0] == 'sensor_msgs/msg/JointState'


def _read_quietly(path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        session = read_session(path)
    return session, [str(w.message) for w in caught]


def _assert_prefix(part, full):
    assert set(part.topics) <= set(full.topics)
    for topic, series in part.topics.items():
        n = len(series)
        reference = full[topic]
        assert n <= len(reference)
        assert np.array_equal(series.log_time, reference.log_time[:n])
        for field in ('positions', 'data', 'stamp_ns'):
            if hasattr(series, field):
                assert np.array_equal(bits(getattr(series, field)) if field != 'stamp_ns' else series.stamp_ns,
                                      bits(getattr(reference, field)[:n]) if field != 'stamp_ns'
                                      else reference.stamp_ns[:n])
        if isinstance(series, MessageList):
            assert [repr(m) for m in series.messages] == [repr(m) for m in reference.messages[:n]]


def test_cut_file_recovers_every_complete_chunk_with_a_warning(tmp_path, plant_params):
    path = write_session(tmp_path / 's.mcap', session_messages(300, seed=1), chunk_size=8 * 1024,
                         plant_params=plant_params)
    full = read_session(path)
    data = path.read_bytes()
    cut = tmp_path / 'cut.mcap'
    recovered = []
    for size in np.linspace(9, len(data) - 1, 23).astype(int):
        cut.write_bytes(data[:size])
        part, messages = _read_quietly(cut)
        assert len(messages) == 1 and 'incomplete session file' in messages[0]
        assert f'recovered {part.recovery.messages} messages in {part.recovery.chunks} chunks' in messages[0]
        assert f'read {part.recovery.bytes_read} of {size} bytes' in messages[0]
        assert not part.recovery.complete and part.recovery.bytes_read <= size
        _assert_prefix(part, full)
        if size > 4096:  # the session description is written before any message
            assert part.metadata.plant_chain() == load_chain(plant_params)
        recovered.append(part.recovery.messages)
    assert recovered == sorted(recovered) and recovered[-1] == full.recovery.messages
    assert full.recovery.chunks > 10


def test_corrupt_chunk_stops_reading_there_with_a_warning(tmp_path):
    path = write_session(tmp_path / 's.mcap', session_messages(300, seed=2), chunk_size=8 * 1024)
    full = read_session(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match='incomplete session file .*(CRC|decompress|record)'):
        part = read_session(bad)
    assert 0 < part.recovery.messages < full.recovery.messages
    _assert_prefix(part, full)


def test_not_mcap_is_a_clear_error(tmp_path):
    text = tmp_path / 'notes.mcap'
    text.write_text('this is not a recording\n')
    with pytest.raises(SessionFileError, match='notes.mcap: not an MCAP file'):
        read_session(text)
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    with pytest.raises(SessionFileError, match='not an MCAP file'):
        read_session(empty)
    with pytest.raises(SessionFileError, match='missing.mcap: no such file'):
        read_session(tmp_path / 'missing.mcap')
    with pytest.raises(SessionFileError, match='is a directory, not a session file'):
        read_session(tmp_path)
    with pytest.raises(SessionFileError, match=r'not an MCAP file .*first bytes'):
        latin = tmp_path / 'latin.mcap'
        latin.write_bytes('déjà vu'.encode('latin-1'))
        read_session(latin)


def _closed_session(path, plant_params, closing_extra=None):
    custom = ms.session_custom_data(start_ns=time.time_ns(), topics=[], plant_params_file=plant_params)
    writer = SessionWriter(path, custom)
    channel = writer.add_topic('/clock', 'rosgraph_msgs/msg/Clock', [])
    for k, data in enumerate(session_messages(20)['/clock'][1]):
        writer.write(channel, k, k, data)
    if closing_extra:
        writer.custom_data = {**custom, **closing_extra}
    writer.close()
    return path


def _first_record(data: bytes, opcode: int) -> int:
    """The offset of the first top-level record with this opcode in an MCAP file's bytes."""
    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from('<BQ', data, pos)
        if op == opcode:
            return pos
        pos += 9 + length
    raise AssertionError(f'no record with opcode 0x{opcode:02x}')


def test_a_flip_anywhere_in_a_closed_file_is_noted(tmp_path, plant_params):
    """The metadata records and the summary have no CRC of their own: the data section's CRC (DataEnd) and the
    summary's (footer) cover them, so one flipped bit in any of them is a problem of the session, never a silently
    different session_end_ns, key or count. (A flip in the header's magic or a record frame makes it incomplete.)"""
    path = _closed_session(tmp_path / 'base.mcap', plant_params)
    data = path.read_bytes()
    assert not read_session(path).problems
    closing = data.rindex(b'serialized_metadata')
    for name, position in (('the rosbag2 record\'s session_end_ns', data.index(b'session_end_ns', closing) + 20),
                           ('a key of the ninode_session record', data.index(ms.KEY_PLANT_HASH.encode()) + 3),
                           ('a key of the rosbag2 record', data.index(ms.KEY_PLANT_HASH.encode(), closing) + 3),
                           ('a schema in the summary', struct.unpack_from('<Q', data, len(data) - 37 + 9)[0] + 20),
                           ('a message index (a record the reader skips)', _first_record(data, 0x07) + 9 + 2)):
        flipped = bytearray(data)
        flipped[position] ^= 0x01
        damaged = tmp_path / f'flip_{position}.mcap'
        damaged.write_bytes(bytes(flipped))
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            problems = read_session(damaged).problems
        assert any('does not match its CRC' in p for p in problems), (name, problems)


def test_a_key_in_only_one_metadata_record_is_noted(tmp_path, plant_params):
    """Every custom_data key but the closing-only ones is written to both records: an extra key in the rosbag2
    record is ignored and noted; the closing-only keys are not."""
    path = _closed_session(tmp_path / 'extra.mcap', plant_params, {'ninode.injected': 'x'})
    session = read_session(path)
    assert 'ninode.injected' not in session.metadata.custom_data
    assert any("['ninode.injected'] only in the rosbag2 record" in p for p in session.problems), session.problems
    assert ms.KEY_END_NS in session.metadata.custom_data
