"""The session files' MCAP writer (sessions.mcap_file): the mcap package's own Writer's bytes, and readable by it."""
import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from ninode_ros.sessions.mcap_file import McapWriter


def write_both(steps, chunk_size):
    """Run one sequence of calls on mcap's Writer and on McapWriter; return both files' bytes."""
    ours_stream, theirs_stream = io.BytesIO(), io.BytesIO()
    theirs = Writer(theirs_stream, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
    theirs.start(profile='ros2', library='test')
    ours = McapWriter(ours_stream, profile='ros2', library='test', chunk_size=chunk_size)
    for step in steps:
        kind, args = step[0], step[1:]
        if kind == 'schema':
            assert theirs.register_schema(*args) == ours.add_schema(*args)
        elif kind == 'channel':
            topic, encoding, schema_id, metadata = args
            theirs_id = theirs.register_channel(topic=topic, message_encoding=encoding, schema_id=schema_id,
                                                metadata=metadata)
            assert theirs_id == ours.add_channel(topic, encoding, schema_id, metadata)
        elif kind == 'metadata':
            theirs.add_metadata(*args)
            ours.add_metadata(*args)
        elif kind == 'message':
            channel_id, sequence, log_time, publish_time, data = args
            theirs.add_message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                               sequence=sequence)
            ours.add_message(channel_id, sequence, log_time, publish_time, data)
        elif kind == 'flush':
            theirs.flush()
            ours.flush()
    theirs.finish()
    ours.finish()
    return ours_stream.getvalue(), theirs_stream.getvalue()


def random_session(seed, messages):
    rng = random.Random(seed)
    steps = [('metadata', 'ninode_session', {'a': 'b', 'ü': 'x' * rng.randrange(50)}),
             ('schema', 'std_msgs/msg/Float64', 'ros2msg', b'float64 data'),
             ('channel', '/a', 'cdr', 1, {'offered_qos_profiles': '- history: 3'}),
             ('channel', '/unused', 'cdr', 1, {})]
    time = 1_700_000_000_000_000_000
    for k in range(messages):
        if k == messages // 3:
            steps += [('schema', 'sensor_msgs/msg/JointState', 'ros2msg', b'x' * 300),
                      ('channel', '/joint_states', 'cdr', 2, {'k': 'v'})]
        if k == messages // 2:
            steps.append(('metadata', 'middle', {}))
        if rng.random() < 0.02:
            steps.append(('flush',))
        channel = 1 if k < messages // 3 else rng.choice((1, 3))
        time += rng.randrange(-1000, 2_000_000)     # receive times may go back a little
        steps.append(('message', channel, k, time, time - 5, rng.randbytes(rng.randrange(0, 400))))
    steps.append(('flush',))
    steps.append(('flush',))                         # an empty chunk is not written
    return steps


@pytest.mark.parametrize('chunk_size', [1, 4096, 1024 * 1024])
def test_the_writer_writes_the_mcap_packages_bytes(chunk_size):
    ours, theirs = write_both(random_session(chunk_size, 600), chunk_size)
    assert ours == theirs


def test_an_empty_file_and_a_file_of_only_channels_are_the_mcap_packages_bytes():
    assert write_both([], 1024)[0] == write_both([], 1024)[1]
    only_channels = [('schema', 's', 'ros2msg', b''), ('channel', '/c', 'cdr', 1, {}), ('flush',)]
    ours, theirs = write_both(only_channels, 1024)
    assert ours == theirs


def test_the_file_reads_back_with_crcs_checked_and_sequences_wrap_at_32_bits():
    stream = io.BytesIO()
    writer = McapWriter(stream, profile='ros2', library='test', chunk_size=200)
    writer.add_schema('s', 'ros2msg', b'')
    writer.add_channel('/c', 'cdr', 1, {})
    for k in range(50):
        writer.add_message(1, 2**32 - 25 + k, 10 + k, 5 + k, bytes([k]) * k)
    writer.finish()
    stream.seek(0)
    reader = make_reader(stream, validate_crcs=True)
    got = [(m.sequence, m.log_time, m.publish_time, m.data) for _, _, m in reader.iter_messages()]
    assert got == [((2**32 - 25 + k) % 2**32, 10 + k, 5 + k, bytes([k]) * k) for k in range(50)]
    summary = reader.get_summary()
    assert summary.statistics.message_count == 50 and summary.statistics.chunk_count > 1
    assert summary.statistics.channel_message_counts == {1: 50}
