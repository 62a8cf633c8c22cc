"""Playback of a recorded session on ROS 2 (`ninode replay SESSION.mcap`, like `ros2 bag play`).

Every recorded message of the selected topics (default: all, /clock included) is
published again as the raw recorded CDR bytes (`Publisher.publish(bytes)` -> rcl publish_serialized; no decode and
re-encode, so subscribers receive exactly what was recorded), in recording order (log_time), with the recorded
inter-message timing divided by `--rate`; a gap longer than `--max-gap` wall seconds (default 1 s) is cut to it and
counted in the output, so a message stamped far in the future never stalls the playback. Publisher QoS follows the
recorded `offered_qos_profiles` as rosbag2's player does (reliability and durability of the offering publishers;
depth as offered, at least 10; reliable depth 10 when nothing is recorded). `--loop` repeats until interrupted.
The file is read by `sessions.reader.read_raw_messages` (the same bounded reader as everything else); every option
is checked (finite, in range) and every problem is one line and exit status 2 before ROS starts.
"""
from __future__ import annotations

import dataclasses
import signal
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ninode_ros.ros.recorder_node import RecorderError, message_class
from ninode_ros.sessions import schema as ms
from ninode_ros.sessions.reader import SessionFileError, read_raw_messages, safe_yaml
from ninode_ros.sessions.verify import ReplayError, checked_number
from ninode_ros.text import clip

DEFAULT_PLAYBACK_DEPTH = 10
MAX_PLAYBACK_DEPTH = 100_000
DEFAULT_MAX_GAP = 1.0        # wall s: the longest pause playback makes between two messages
MAX_MAX_GAP = 3600.0
MIN_RATE, MAX_RATE = 1e-3, 1e3
MAX_WAIT = 3600.0
MATCH_SETTLE = 0.5      # s after the publishers see their subscribers, for the subscribers to see them too
ACK_TIMEOUT = 5.0       # s a finished playback waits for reliable subscribers to acknowledge


@dataclasses.dataclass(frozen=True)
class RecordedTopic:
    name: str
    type: str
    offered_qos_profiles: str      # the channel's `offered_qos_profiles` YAML (may be empty)


@dataclasses.dataclass(frozen=True)
class Recording:
    """The raw messages of a session file: `messages` = (log_time ns, topic, CDR bytes) in log_time order."""

    path: Path
    topics: dict[str, RecordedTopic]
    messages: list[tuple[int, str, bytes]]
    complete: bool
    skipped: int = 0               # messages on an undefined channel or a second channel of a topic


def load_recording(path, topics=None) -> Recording:
    """Read the raw messages of `path` (only `topics` if given). A file cut short (killed recorder) is read up to the
    last intact chunk, with a warning; an unreadable file or a topic selection naming an unrecorded topic is a
    ReplayError."""

    path = Path(path)
    try:
        raw = read_raw_messages(path)
    except SessionFileError as e:
        raise ReplayError(str(e)) from None
    if not raw.messages:
        why = '' if raw.recovery.complete else f' (incomplete file: {clip(raw.recovery.problem)})'
        raise ReplayError(f'{path}: no message to replay{why}')
    recorded = {name: RecordedTopic(name, type_name, str(metadata.get('offered_qos_profiles', '')))
                for name, (type_name, metadata) in raw.topics.items()}
    messages = raw.messages
    if topics:
        unknown = sorted(set(topics) - set(recorded))
        if unknown:
            raise ReplayError(f'{path}: --topics {clip(unknown)} not recorded; recorded topics: '
                              f'{clip(sorted(recorded), 400)}')
        recorded = {name: t for name, t in recorded.items() if name in topics}
        messages = [m for m in messages if m[1] in recorded]
    messages.sort(key=lambda m: m[0])  # stable: equal log times keep file order
    return Recording(path=path, topics=recorded, messages=messages, complete=raw.recovery.complete,
                     skipped=raw.skipped)


@dataclasses.dataclass(frozen=True)
class Schedule:
    """offsets: wall-clock offset (s) of each message from the start of playback; gaps_cut: how many gaps between
    consecutive messages were longer than max_gap (after dividing by the rate) and cut to it; recorded_s: the
    recorded time spanned (s)."""

    offsets: np.ndarray
    gaps_cut: int
    recorded_s: float


def playback_schedule(log_times_ns, rate: float, max_gap: float = DEFAULT_MAX_GAP) -> Schedule:
    """offset_i = sum over the gaps before message i of min((t_j - t_(j-1)) / rate, max_gap); log times in
    nondecreasing order, any size (exact integer differences, so stamps near 2^64 ns cannot overflow)."""
    rate = checked_number('--rate', rate, MIN_RATE, MAX_RATE)
    max_gap = checked_number('--max-gap', max_gap, 0.0, MAX_MAX_GAP, low_open=True)
    times = [int(t) for t in log_times_ns]
    if not times:
        return Schedule(np.zeros(0), 0, 0.0)
    gaps = np.array([b - a for a, b in zip(times, times[1:])], dtype=float) * 1e-9 / rate
    cut = gaps > max_gap
    offsets = np.concatenate([[0.0], np.cumsum(np.where(cut, max_gap, gaps))])
    return Schedule(offsets=offsets, gaps_cut=int(cut.sum()), recorded_s=(times[-1] - times[0]) * 1e-9)


def playback_qos(offered_yaml: str):
    """The publisher QoS for a recorded topic, from its offered_qos_profiles (rosbag2 player's adaptation):
    reliable only if every recorded offer was reliable, transient_local only if every offer was; keep_last with the
    largest offered depth (at least 10). No recorded offers -> reliable, volatile, depth 10. ReplayError (one line)
    for offers that are not YAML or hold a depth that is not an integer in [0, MAX_PLAYBACK_DEPTH]."""


    try:
        offers = safe_yaml(offered_yaml) if offered_yaml else []
    except ValueError as e:
        raise ReplayError(f'offered_qos_profiles: {e}') from None
    offers = [o for o in (offers if isinstance(offers, list) else []) if isinstance(o, dict)]
    if not offers:
        return QoSProfile(depth=DEFAULT_PLAYBACK_DEPTH, reliability=ReliabilityPolicy.RELIABLE)

    def key(value, names):  # v9 writes string keys, v8 ints
        return names[value] if isinstance(value, int) and 0 <= value < len(names) else str(value)

    depths = [o.get('depth') or 0 for o in offers]
    bad = [d for d in depths if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= MAX_PLAYBACK_DEPTH]
    if bad:
        raise ReplayError(f'offered_qos_profiles: depth {clip(bad[0], 40)} is not an integer in '
                          f'[0, {MAX_PLAYBACK_DEPTH}]')
    reliable = all(key(o.get('reliability'), ['system_default', 'reliable', 'best_effort']) == 'reliable'
                   for o in offers)
    transient = all(key(o.get('durability'), ['system_default', 'transient_local', 'volatile']) == 'transient_local'
                    for o in offers)
    depth = max([DEFAULT_PLAYBACK_DEPTH] + depths)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)


def playback_publishers(recording: Recording) -> dict:
    """topic -> (message class, QoS) for every recorded topic; ReplayError naming a type that is not installed or
    QoS that cannot be used -- checked before ROS starts."""

    out = {}
    for name, t in recording.topics.items():
        try:
            out[name] = (message_class(t.type), playback_qos(t.offered_qos_profiles))
        except (RecorderError, ms.MessageDefinitionError) as e:
            raise ReplayError(f'{recording.path}: topic {clip(name, 80)}: {clip(str(e), 200)}') from None
        except ReplayError as e:
            raise ReplayError(f'{recording.path}: topic {clip(name, 80)}: {e}') from None
    return out


def play(recording: Recording, rate: float = 1.0, loop: bool = False, wait_for_subscribers: float = 0.0,
         log=print, max_gap: float = DEFAULT_MAX_GAP) -> dict[str, int]:
    """Publish the recording on ROS 2 (rclpy must be initialised). Returns the number of messages published per
    topic. wait_for_subscribers > 0: first wait up to that many seconds until every topic has a subscriber."""

    schedule = playback_schedule([m[0] for m in recording.messages], rate, max_gap)
    classes = playback_publishers(recording)
    node = Node('ninode_replay')
    try:
        publishers = {name: node.create_publisher(cls, name, qos) for name, (cls, qos) in classes.items()}
        if wait_for_subscribers > 0:
            deadline = time.monotonic() + wait_for_subscribers
            while any(p.get_subscription_count() == 0 for p in publishers.values()):
                if time.monotonic() > deadline:
                    missing = sorted(n for n, p in publishers.items() if p.get_subscription_count() == 0)
                    log(f'replay: no subscriber after {wait_for_subscribers} s on {missing}; playing anyway')
                    break
                time.sleep(0.02)
            time.sleep(MATCH_SETTLE)
        counts = dict.fromkeys(publishers, 0)
        offsets = schedule.offsets
        cut = (f', {schedule.gaps_cut} gaps longer than {max_gap:g} s cut to it (recorded span '
               f'{schedule.recorded_s:.6g} s)' if schedule.gaps_cut else '')
        log(f'replay: {len(recording.messages)} messages on {sorted(publishers)} over '
            f'{offsets[-1] if len(offsets) else 0.0:.3f} s (rate {rate}{", looping" if loop else ""}){cut}')
        while True:
            start = time.monotonic()
            for offset, (_, topic, data) in zip(offsets, recording.messages):
                delay = start + offset - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                publishers[topic].publish(data)
                counts[topic] += 1
            if not loop:
                # reliable subscribers get everything before the publishers go away
                for publisher in publishers.values():
                    publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))
                return counts
    finally:
        node.destroy_node()


def play_interruptible(recording: Recording, **play_options) -> dict[str, int]:
    """`play` in a ROS context of its own that Ctrl-C and SIGTERM end between two messages (KeyboardInterrupt
    reaches the caller; rclpy's own handler would invalidate the context under a publish in progress). The context
    is shut down however it ends."""
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        return play(recording, **play_options)
    finally:
        rclpy.try_shutdown()
