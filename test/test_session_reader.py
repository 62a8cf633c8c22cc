"""read_session: numpy fast path == mcap_ros2 on every message, generic fallback, recovery of cut/corrupt files."""
import json
import struct
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import Twist
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from ninode_ros import mcap_schema as ms
from ninode_ros.recorder_node import SessionWriter
from ninode_ros.session_reader import (ClockSeries, Float64Arrays, Float64Series, JointStates, MessageList,
                                       SessionFileError, read_session)
from plant_sim.chain import load_chain

NAMES = ['mass_1', 'mass_2', 'mass_3']


@pytest.fixture(autouse=True)
def ament_prefix(monkeypatch):
    monkeypatch.setenv('AMENT_PREFIX_PATH', sys.prefix)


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


def _bits(a):
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def assert_matches_mcap_ros2(session, path):
    """Every message mcap_ros2 decodes from `path` equals the fast path's row for it, bit for bit."""
    index = dict.fromkeys(session.topics, 0)
    with open(path, 'rb') as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            log_time_order=False))
    for _, channel, message, msg in decoded:
        topic = channel.topic
        i = index[topic]
        index[topic] += 1
        s = session[topic]
        assert s.log_time[i] == message.log_time and s.publish_time[i] == message.publish_time
        assert s.sequence[i] == message.sequence == i
        if isinstance(s, JointStates):
            assert s.stamp_ns[i] == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert s.t[i] == msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            assert s.frame_id == msg.header.frame_id and list(s.names) == list(msg.name)
            for ours, theirs in ((s.positions, msg.position), (s.velocities, msg.velocity),
                                 (s.efforts, msg.effort)):
                assert ours.shape[1] == len(theirs)
                assert np.array_equal(_bits(ours[i]), _bits(theirs))
        elif isinstance(s, Float64Arrays):
            assert np.array_equal(_bits(s.data[i]), _bits(msg.data))
            assert s.dims == tuple((d.label, d.size, d.stride) for d in msg.layout.dim)
            assert s.data_offset == msg.layout.data_offset
        elif isinstance(s, Float64Series):
            assert _bits(s.data[i]) == _bits(msg.data)
        elif isinstance(s, ClockSeries):
            assert s.stamp_ns[i] == msg.clock.sec * 10**9 + msg.clock.nanosec
        else:
            assert isinstance(s, MessageList)
            assert repr(s.messages[i]) == repr(msg)
    assert index == {topic: len(s) for topic, s in session.topics.items()}


# ---------------------------------------------------------------- tests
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


def test_changing_joint_names_is_a_clear_error(tmp_path):
    msgs = [encode_joint_state(0, 0, '', NAMES, [1.0] * 3, [], []),
            encode_joint_state(0, 0, '', ['mass_1', 'mass_2', 'mass_9'], [1.0] * 3, [], [])]
    path = write_session(tmp_path / 's.mcap', {'/joint_states': ('sensor_msgs/msg/JointState', msgs)})
    with pytest.raises(SessionFileError, match=r'/joint_states.*changes within the topic.*message 0.*message 1'):
        read_session(path)


def test_malformed_message_is_a_clear_error(tmp_path):
    good = encode_joint_state(0, 0, '', NAMES, [1.0] * 3, [], [])
    path = write_session(tmp_path / 's.mcap', {'/joint_states': ('sensor_msgs/msg/JointState', [good, good[:30]])})
    with pytest.raises(SessionFileError, match=r'/joint_states.*message 1.*needs bytes'):
        read_session(path)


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
                assert np.array_equal(_bits(getattr(series, field)) if field != 'stamp_ns' else series.stamp_ns,
                                      _bits(getattr(reference, field)[:n]) if field != 'stamp_ns'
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
    with pytest.raises(SessionFileError, match='missing.mcap: cannot read'):
        read_session(tmp_path / 'missing.mcap')
