"""`ninode replay SESSION.mcap`: republish a recorded session on ROS 2, or verify its commands offline.

Playback (like `ros2 bag play`): every recorded message of the selected topics (default: all, /clock included) is
published again as the raw recorded CDR bytes (`Publisher.publish(bytes)` -> rcl publish_serialized; no decode and
re-encode, so subscribers receive exactly what was recorded), in recording order (log_time), with the recorded
inter-message timing divided by `--rate`. Publisher QoS follows the recorded `offered_qos_profiles` as rosbag2's
player does (reliability and durability of the offering publishers; depth as offered, at least 10; reliable depth 10
when nothing is recorded). `--loop` repeats until interrupted.

Verification (`--verify`, no ROS graph): the controller named in the session's metadata (or `--controller FILE`) is
loaded, its content hash checked against the recorded one, and it is fed the recorded measurements in order through
the very function the controller node calls (see `verify_commands`). The maximum deviation of its forces from the
recorded commands is printed; the exit status is 1 above `VERIFY_TOLERANCE` (or when verification is impossible).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

VERIFY_TOLERANCE = 1e-9
DEFAULT_PLAYBACK_DEPTH = 10
MATCH_SETTLE = 0.5      # s after the publishers see their subscribers, for the subscribers to see them too
ACK_TIMEOUT = 5.0       # s a finished playback waits for reliable subscribers to acknowledge


class ReplayError(ValueError):
    """A session that cannot be replayed or verified as asked; the message names the file and the problem."""


# ------------------------------------------------------------------------------------------------ playback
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


def load_recording(path, topics=None) -> Recording:
    """Read the raw messages of `path` (only `topics` if given). A file cut short (killed recorder) is read up to the
    last readable message, with a warning; a topic selection naming an unrecorded topic is a ReplayError."""
    from mcap.reader import NonSeekingReader

    path = Path(path)
    if not path.is_file():
        raise ReplayError(f'{path}: no such session file')
    recorded: dict[str, RecordedTopic] = {}
    messages: list[tuple[int, str, bytes]] = []
    complete = True
    with open(path, 'rb') as f:
        try:
            # front to back (no summary needed), so that a file cut short yields everything before the cut
            for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if channel.topic not in recorded:
                    recorded[channel.topic] = RecordedTopic(channel.topic, schema.name if schema else '',
                                                            channel.metadata.get('offered_qos_profiles', ''))
                messages.append((message.log_time, channel.topic, bytes(message.data)))
        except Exception as e:  # mcap raises several types for a file that ends early or is not MCAP
            if not messages:
                raise ReplayError(f'{path}: not a readable MCAP session ({type(e).__name__}: {e})') from None
            complete = False
            warnings.warn(f'{path}: incomplete session file ({type(e).__name__}: {e}); replaying the '
                          f'{len(messages)} messages read before the damage', stacklevel=2)
    if topics:
        unknown = sorted(set(topics) - set(recorded))
        if unknown:
            raise ReplayError(f'{path}: --topics {unknown} not recorded; recorded topics: {sorted(recorded)}')
        recorded = {name: t for name, t in recorded.items() if name in topics}
        messages = [m for m in messages if m[1] in recorded]
    messages.sort(key=lambda m: m[0])  # stable: equal log times keep file order
    return Recording(path=path, topics=recorded, messages=messages, complete=complete)


def playback_offsets(log_times_ns, rate: float) -> np.ndarray:
    """Wall-clock offset (s) of each message from the start of playback: (t_i - t_0) / rate."""
    if not (np.isfinite(rate) and rate > 0):
        raise ReplayError(f'--rate {rate}: must be a positive factor')
    t = np.asarray(log_times_ns, np.int64)
    if t.size == 0:
        return np.zeros(0)
    return (t - t[0]) * 1e-9 / rate


def playback_qos(offered_yaml: str):
    """The publisher QoS for a recorded topic, from its offered_qos_profiles (rosbag2 player's adaptation):
    reliable only if every recorded offer was reliable, transient_local only if every offer was; keep_last with the
    largest offered depth (at least 10). No recorded offers -> reliable, volatile, depth 10."""
    import yaml
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    try:
        offers = yaml.safe_load(offered_yaml) if offered_yaml else []
    except yaml.YAMLError as e:
        raise ReplayError(f'offered_qos_profiles is not YAML ({e})') from None
    offers = [o for o in (offers or []) if isinstance(o, dict)]
    if not offers:
        return QoSProfile(depth=DEFAULT_PLAYBACK_DEPTH, reliability=ReliabilityPolicy.RELIABLE)

    def key(value, names):  # v9 writes string keys, v8 ints
        return names[value] if isinstance(value, int) and 0 <= value < len(names) else str(value)

    reliable = all(key(o.get('reliability'), ['system_default', 'reliable', 'best_effort']) == 'reliable'
                   for o in offers)
    transient = all(key(o.get('durability'), ['system_default', 'transient_local', 'volatile']) == 'transient_local'
                    for o in offers)
    depth = max([DEFAULT_PLAYBACK_DEPTH] + [int(o.get('depth') or 0) for o in offers])
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)


def play(recording: Recording, rate: float = 1.0, loop: bool = False, wait_for_subscribers: float = 0.0,
         log=print) -> dict[str, int]:
    """Publish the recording on ROS 2 (rclpy must be initialised). Returns the number of messages published per
    topic. wait_for_subscribers > 0: first wait up to that many seconds until every topic has a subscriber."""
    from rclpy.duration import Duration
    from rclpy.node import Node

    from ninode_ros.recorder_node import message_class

    offsets = playback_offsets([m[0] for m in recording.messages], rate)
    node = Node('ninode_replay')
    try:
        publishers = {name: node.create_publisher(message_class(t.type), name, playback_qos(t.offered_qos_profiles))
                      for name, t in recording.topics.items()}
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
        log(f'replay: {len(recording.messages)} messages on {sorted(publishers)} over '
            f'{offsets[-1] if len(offsets) else 0.0:.3f} s (rate {rate}{", looping" if loop else ""})')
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


# ------------------------------------------------------------------------------------------------ verification
MAX_CANDIDATES = 200     # realtime: most measurements tried per tick (a held measurement is at most this old)


def node_tick(params, h, z):
    """(compiled tick, x2_initial): the controller node's own tick (controllers.compile_tick)."""
    from ninode_ros import controllers
    return controllers.compile_tick(params, h, z)


@dataclasses.dataclass(frozen=True)
class Verification:
    """force_deviation: max |recomputed force - recorded command| over the compared ticks (inf if none compared);
    state_deviation: the same for x2 against /ninode_controller/state (None if not recorded)."""

    mode: str
    ticks: int
    force_deviation: float
    state_deviation: float | None
    first_bad_tick: int | None
    note: str = ''
    measurement_rows: np.ndarray | None = None   # the measurement (distinct-stamp row) each compared tick used
    command_rows: np.ndarray | None = None       # the recorded command each compared tick produced

    def passed(self, tolerance: float = VERIFY_TOLERANCE) -> bool:
        return self.ticks > 0 and self.force_deviation <= tolerance


def controller_z(params, record):
    """The z the node used: the recorded one, else None (z_dim = 0) or zeros (the node's default)."""
    z_dim = getattr(params.config, 'z_dim', 0)
    if record.z is not None:
        return record.z
    return None if z_dim == 0 else np.zeros(z_dim)


def verify_commands(record, params, tolerance: float = VERIFY_TOLERANCE, tick=None) -> Verification:
    """Recompute the session's commands with `params` through `node_tick` and compare with the recorded ones.

    Lockstep: one tick per distinct measurement, in order, from x2 = 0 (command k answers measurement k; the pairing
    is checked against the plant's applied forces). Realtime: the controller ticked on a timer with the latest
    measurement it had, which the recording does not name; each computed tick (one /ninode_controller/state
    message) is matched to the measurement that reproduces its force, searched newest first among those published
    before its command and not older than the previous tick's, and x2 is carried along the recomputed chain.
    tick: a `node_tick(params, record.h, z)` result to reuse (compiling it is most of the cost).
    """
    tick, x2 = node_tick(params, record.h, controller_z(params, record)) if tick is None else tick
    force_dev, state_dev, first_bad, rows, command_rows = [], [], None, [], []
    if record.mode == 'lockstep':
        pairs = record.lockstep_pairs()
        have_state = record.x2 is not None and len(record.x2) >= pairs
        for k in range(pairs):
            x2_next, force, _ = tick(x2, record.q[k])
            x2 = np.asarray(x2_next)
            force_dev.append(float(np.max(np.abs(np.asarray(force) - record.forces[k]))))
            if have_state:
                state_dev.append(float(np.max(np.abs(x2 - record.x2[k]))))
            if first_bad is None and force_dev[-1] > tolerance:
                first_bad = k
        rows = command_rows = list(range(pairs))
        note = f'{pairs} measurements answered one to one'
    else:
        if record.x2 is None:
            raise ReplayError(f'{record.path}: a realtime session needs /ninode_controller/state to pair ticks')
        command_index = np.searchsorted(record.command_publish_ns, record.state_publish_ns, side='right') - 1
        newest_rows = np.searchsorted(record.measurement_publish_ns, record.command_publish_ns[command_index],
                                      side='right') - 1
        oldest = 0
        for j, (c, newest) in enumerate(zip(command_index, newest_rows)):
            # the controller uses its latest measurement, so the stamps it uses never go back: try the one the
            # previous tick used (held), then from the newest published before the command back towards it
            best = None
            newer = range(int(newest), max(oldest, int(newest) - MAX_CANDIDATES), -1)
            for row in ([oldest] if oldest <= newest else []) + list(newer):
                x2_next, force, _ = tick(x2, record.q[row])
                deviation = float(np.max(np.abs(np.asarray(force) - record.forces[c])))
                if best is None or deviation < best[0]:
                    best = (deviation, np.asarray(x2_next), row)
                if deviation <= tolerance:
                    break
            command_rows.append(int(c))
            if best is None:
                force_dev.append(math.inf)
                rows.append(-1)
            else:
                force_dev.append(best[0])
                x2, oldest = best[1], best[2]
                rows.append(best[2])
                state_dev.append(float(np.max(np.abs(x2 - record.x2[j]))))
            if first_bad is None and force_dev[-1] > tolerance:
                first_bad = j
        note = (f'{len(command_index)} computed ticks, each matched to the measurement it used (the previous '
                "tick's, or a newer one published before its command; the recording does not name it)")
    return Verification(mode=record.mode, ticks=len(force_dev),
                        force_deviation=max(force_dev) if force_dev else math.inf,
                        state_deviation=max(state_dev) if state_dev else None, first_bad_tick=first_bad, note=note,
                        measurement_rows=np.asarray(rows, np.int64), command_rows=np.asarray(command_rows, np.int64))


def run_verify(args) -> int:
    from ninode_ros.jax_config import configure_jax

    configure_jax()
    from ninode_ros.analysis import AnalysisError, load_session_controller, session_record
    from ninode_ros.session_reader import SessionFileError, read_session

    try:
        session = read_session(args.session)
        record = session_record(session)
        controller = load_session_controller(session, args.controller)
        result = verify_commands(record, controller.params, args.tolerance)
    except (SessionFileError, AnalysisError, ReplayError) as e:
        print(f'replay --verify: {e}', file=sys.stderr)
        return 2
    from ninode_ros.mcap_schema import package_version
    recorded_version, running_version = session.metadata.package_version, package_version()
    recorded_text = recorded_version or '(version not recorded)'
    print(f'controller: {controller.describe()}')
    print(f'recorded with ninode_ros {recorded_text}; verifying with {running_version}')
    print(f'{record.mode} session, {result.note}')
    print(f'max force deviation: {result.force_deviation:.3e} over {result.ticks} ticks (tolerance {args.tolerance:g})')
    if result.state_deviation is not None:
        print(f'max controller-state deviation: {result.state_deviation:.3e}')
    ok = result.passed(args.tolerance) and controller.hash_matches
    if not controller.hash_matches:
        print('FAIL: the controller file is not the one the session recorded (content hash differs)')
    elif not result.passed(args.tolerance):
        print(f'FAIL: recomputed commands deviate from the recorded ones (first at tick {result.first_bad_tick})')
        if recorded_version != running_version:
            print(f'  (the weights match, but the session was recorded with ninode_ros {recorded_text}: the model '
                  f'code may differ; verify with that version)')
    else:
        print('OK: the recorded commands are reproduced')
    return 0 if ok else 1


# ------------------------------------------------------------------------------------------------ command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('session', type=Path, help='the recorded session (.mcap)')
    parser.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1: recorded timing)')
    parser.add_argument('--loop', action='store_true', help='repeat until interrupted')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='replay only these topics (default: all)')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SECONDS',
                        help='wait up to this long for every replayed topic to have a subscriber before playing')
    parser.add_argument('--verify', action='store_true',
                        help='no ROS: recompute the commands with the controller and compare with the recorded ones')
    parser.add_argument('--controller', type=Path,
                        help='with --verify: this controller parameter file instead of the one the session names')
    parser.add_argument('--tolerance', type=float, default=VERIFY_TOLERANCE,
                        help=f'with --verify: largest accepted force deviation (default {VERIFY_TOLERANCE:g})')


def run(args) -> int:
    if args.verify:
        return run_verify(args)
    try:
        recording = load_recording(args.session, args.topics)
        playback_offsets([], args.rate)  # validates the rate before ROS starts
    except ReplayError as e:
        print(f'replay: {e}', file=sys.stderr)
        return 2
    import signal

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    # Ctrl-C and SIGTERM end the playback between two messages (rclpy's own handler would invalidate the context
    # under a publish in progress)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        counts = play(recording, rate=args.rate, loop=args.loop, wait_for_subscribers=args.wait_for_subscribers)
        print('replay: published ' + ', '.join(f'{t} {n}' for t, n in sorted(counts.items())))
    except KeyboardInterrupt:
        print('replay: interrupted')
    finally:
        rclpy.try_shutdown()
    return 0
