"""Throughput of sessions.reader.read_session on a synthetic session written the way the recorder writes it.

    .venv/bin/python benchmarks/bench_reader.py [--ticks 100000]

Each tick adds one message to each of the six default session topics (JointState with 3 joints, Clock, commands,
state, storage, tick_time), so the file holds 6 * ticks messages in zstd chunks of ~1 MiB written by the recorder's
SessionWriter. Prints read_session's messages/s (whole call: file read, decompression, record walk, CDR decode),
and mcap_ros2's generic decoding rate on a sample for comparison; checks the fast path against mcap_ros2 on that
sample first (so the figure is for correct output).
"""
import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from rclpy.serialization import serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from ninode_ros.ros.recorder_node import SessionWriter  # noqa: E402
from ninode_ros.sessions import cdr  # noqa: E402
from ninode_ros.sessions import schema as ms  # noqa: E402
from ninode_ros.sessions.reader import read_session  # noqa: E402


def _rows(template: bytes, n: int) -> np.ndarray:
    return np.tile(np.frombuffer(template, np.uint8), (n, 1))


def _put(rows: np.ndarray, offset: int, values: np.ndarray) -> None:
    raw = np.ascontiguousarray(values).view(np.uint8).reshape(len(rows), -1)
    rows[:, offset: offset + raw.shape[1]] = raw


def _stamps(k: np.ndarray) -> np.ndarray:
    """builtin_interfaces/Time at 500 Hz for tick k, as (N, 8) little-endian bytes."""
    stamps = np.zeros(len(k), dtype=[('sec', '<i4'), ('nanosec', '<u4')])
    stamps['sec'] = k // 500
    stamps['nanosec'] = (k % 500) * 2_000_000
    return stamps.view(np.uint8).reshape(len(k), 8)


def synthetic_payloads(ticks: int, rng) -> dict[str, np.ndarray]:
    """Per topic an (ticks, L) uint8 array of serialized messages with varying values (templates from rclpy)."""
    js = JointState()
    js.name = ['mass_1', 'mass_2', 'mass_3']
    js.position = [0.0] * 3
    js.velocity = [0.0] * 3
    layout = cdr._joint_state_template(cdr._Cursor(serialize_message(js), 0))
    rows = _rows(serialize_message(js), ticks)
    k = np.arange(ticks)
    _put(rows, layout['stamp'], _stamps(k))
    _put(rows, layout['position'][0], rng.standard_normal((ticks, 3)))
    _put(rows, layout['velocity'][0], rng.standard_normal((ticks, 3)))
    out = {'/joint_states': rows}
    clock = _rows(serialize_message(Clock()), ticks)
    _put(clock, 4, _stamps(k))
    out['/clock'] = clock
    for topic, n in (('/ninode_controller/commands', 3), ('/ninode_controller/state', 6)):
        msg = serialize_message(Float64MultiArray(data=[0.0] * n))
        rows = _rows(msg, ticks)
        _put(rows, cdr._multi_array_template(cdr._Cursor(msg, 0))['data'][0], rng.standard_normal((ticks, n)))
        out[topic] = rows
    for topic in ('/ninode_controller/storage', '/ninode_controller/tick_time'):
        rows = _rows(serialize_message(Float64()), ticks)
        _put(rows, 4, rng.standard_normal((ticks, 1)))
        out[topic] = rows
    return out


def write_session(path: Path, ticks: int) -> int:
    payloads = synthetic_payloads(ticks, np.random.default_rng(0))
    types = dict(ms.parse_topic_entry(e) for e in ms.DEFAULT_SESSION_TOPICS)
    writer = SessionWriter(path, ms.session_custom_data(start_ns=time.time_ns(), topics=ms.DEFAULT_SESSION_TOPICS))
    channels = {topic: writer.add_topic(topic, types[topic], []) for topic in payloads}
    t0 = 1_800_000_000_000_000_000
    blobs = {topic: [row.tobytes() for row in rows] for topic, rows in payloads.items()}
    for k in range(ticks):
        t = t0 + k * 2_000_000
        for topic, channel in channels.items():
            writer.write(channel, t, t, blobs[topic][k])
    writer.close()
    return ticks * len(channels)


def check_against_mcap_ros2(path: Path, session, sample: int) -> float:
    """Compare the fast path with mcap_ros2 on the first `sample` messages; returns mcap_ros2's messages/s."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    index = {topic: 0 for topic in session.topics}
    t = time.perf_counter()
    decoded = []
    with open(path, 'rb') as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            decoded.append((channel.topic, msg))
            if len(decoded) == sample:
                break
    rate = sample / (time.perf_counter() - t)
    for topic, msg in decoded:
        i = index[topic]
        index[topic] += 1
        series = session[topic]
        if topic == '/joint_states':
            assert list(series.positions[i]) == list(msg.position) and list(series.velocities[i]) == list(msg.velocity)
            assert series.stamp_ns[i] == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        elif topic == '/clock':
            assert series.stamp_ns[i] == msg.clock.sec * 10**9 + msg.clock.nanosec
        elif hasattr(msg, 'layout'):
            assert list(series.data[i]) == list(msg.data)
        else:
            assert series.data[i] == msg.data
    return rate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--ticks', type=int, default=100_000)
    parser.add_argument('--repeats', type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'bench_session.mcap'
        t = time.perf_counter()
        n = write_session(path, args.ticks)
        print(f'wrote {n} messages ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t:.1f} s')
        best = float('inf')
        for _ in range(args.repeats):
            t = time.perf_counter()
            session = read_session(path)
            best = min(best, time.perf_counter() - t)
        assert sum(len(s) for s in session.topics.values()) == n
        generic = check_against_mcap_ros2(path, session, sample=30_000)
        print(f'read_session: {n} messages in {best:.3f} s = {n / best:,.0f} messages/s (best of {args.repeats})')
        print(f'mcap_ros2 generic decode: {generic:,.0f} messages/s (first 30000 messages; fast path matches)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
