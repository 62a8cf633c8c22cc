"""`ninode replay SESSION.mcap`: republish a recorded session on ROS 2, or verify its commands offline.

Playback (like `ros2 bag play`): every recorded message of the selected topics (default: all, /clock included) is
published again as the raw recorded CDR bytes (`Publisher.publish(bytes)` -> rcl publish_serialized; no decode and
re-encode, so subscribers receive exactly what was recorded), in recording order (log_time), with the recorded
inter-message timing divided by `--rate`; a gap longer than `--max-gap` wall seconds (default 1 s) is cut to it and
counted in the output, so a message stamped far in the future never stalls the playback. Publisher QoS follows the
recorded `offered_qos_profiles` as rosbag2's player does (reliability and durability of the offering publishers;
depth as offered, at least 10; reliable depth 10 when nothing is recorded). `--loop` repeats until interrupted.
The file is read by `session_reader.read_raw_messages` (the same bounded reader as everything else); every option
is checked (finite, in range) and every problem is one line and exit status 2 before ROS starts.

Verification (`--verify`, no ROS graph): the controller named in the session's metadata (or `--controller FILE`) is
loaded, its content hash checked against the recorded one, and it is fed the recorded measurements in order through
the very function the controller node calls (see `verify_commands`). The maximum deviation of its forces from the
recorded commands is printed, then one `FAIL:` line per reason the recording does not verify, or `OK`. A
recording verifies only if nothing in it escapes the check: every recorded value finite; at least one tick compared;
lockstep: every measurement answered by its command, no measurement missing, the plant's applied forces equal to the
commands; realtime: every non-zero command recomputed from a recorded controller state, every applied force a
recorded command; every recorded plant step following the dynamics of the plant that ran
(`analysis.plant_step_problem`: a trajectory edited, fabricated or simulated on another plant does not); stamps
never going back and a republished stamp never carrying other values; no message skipped as inconsistent with the
session; the file complete (or `--allow-incomplete`) and its metadata consistent; the controller file the recorded
one; and its certificate holding for the plant that ran (the plant's recorded report, `analysis.check_plant`; a
plant different from the one certified is reported). Exit status: 0 verified, 1 not
verified, 2 verification impossible (unreadable file, no controller, no plant).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

VERIFY_TOLERANCE = 1e-9
MAX_TOLERANCE = 1.0          # N: a larger tolerance would verify anything
DEFAULT_PLAYBACK_DEPTH = 10
MAX_PLAYBACK_DEPTH = 100_000
DEFAULT_MAX_GAP = 1.0        # wall s: the longest pause playback makes between two messages
MAX_MAX_GAP = 3600.0
MIN_RATE, MAX_RATE = 1e-3, 1e3
MAX_WAIT = 3600.0
MATCH_SETTLE = 0.5      # s after the publishers see their subscribers, for the subscribers to see them too
ACK_TIMEOUT = 5.0       # s a finished playback waits for reliable subscribers to acknowledge


class ReplayError(ValueError):
    """A session that cannot be replayed or verified as asked; the message names the file and the problem."""


def checked_number(name: str, value, low: float, high: float, low_open: bool = False) -> float:
    """`value` as a float if it is finite and in [low, high] ((low, high] with low_open), else ReplayError naming
    the option: a NaN, an inf or an absurd value never reaches a sleep or a comparison."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ReplayError(f'{name} {value!r}: not a number') from None
    if not (math.isfinite(number) and low <= number <= high) or (low_open and number == low):
        interval = f'({low:g}, {high:g}]' if low_open else f'[{low:g}, {high:g}]'
        raise ReplayError(f'{name} {value!r}: must be a finite number in {interval}')
    return number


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
    skipped: int = 0               # messages on an undefined channel or a second channel of a topic


def load_recording(path, topics=None) -> Recording:
    """Read the raw messages of `path` (only `topics` if given). A file cut short (killed recorder) is read up to the
    last intact chunk, with a warning; an unreadable file or a topic selection naming an unrecorded topic is a
    ReplayError."""
    from ninode_ros.session_reader import SessionFileError, clip, read_raw_messages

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
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from ninode_ros.session_reader import clip, safe_yaml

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
    from ninode_ros import mcap_schema as ms
    from ninode_ros.recorder_node import RecorderError, message_class
    from ninode_ros.session_reader import clip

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
    from rclpy.duration import Duration
    from rclpy.node import Node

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


# ------------------------------------------------------------------------------------------------ verification
MAX_CANDIDATES = 200     # realtime: most measurements tried per tick (a held measurement is at most this old)
CANDIDATES_PER_TICK = 4  # realtime: candidate evaluations allowed on average per tick before the search gives up


def node_tick(params, h, z):
    """(compiled tick, x2_initial): the controller node's own tick (controllers.compile_tick)."""
    from ninode_ros import controllers
    return controllers.compile_tick(params, h, z)


@dataclasses.dataclass(frozen=True)
class Verification:
    """force_deviation: max |recomputed force - recorded command| over the compared ticks (inf if none compared or
    any value involved is not finite); state_deviation: the same for x2 against /ninode_controller/state (None if not
    recorded); first_bad_tick: the first tick above the tolerance; failures: every other reason the recording does
    not verify, one line each (non-finite values naming their tick, pairing, missing or unverified messages, stamps
    going back, ...) -- independent of the tolerance."""

    mode: str
    ticks: int
    force_deviation: float
    state_deviation: float | None
    first_bad_tick: int | None
    note: str = ''
    measurement_rows: np.ndarray | None = None   # the measurement (distinct-stamp row) each compared tick used
    command_rows: np.ndarray | None = None       # the recorded command each compared tick produced
    failures: tuple[str, ...] = ()
    first_bad_state: int | None = None

    def passed(self, tolerance: float = VERIFY_TOLERANCE) -> bool:
        state_ok = self.state_deviation is None or self.state_deviation <= tolerance
        return self.ticks > 0 and self.force_deviation <= tolerance and state_ok and not self.failures


def deviation(computed, recorded) -> float:
    """max |computed - recorded|, inf when the shapes differ or any value is not finite (never NaN, never skipped)."""
    computed, recorded = np.asarray(computed, float), np.asarray(recorded, float)
    if computed.shape != recorded.shape or not (np.all(np.isfinite(computed)) and np.all(np.isfinite(recorded))):
        return math.inf
    return float(np.max(np.abs(computed - recorded))) if computed.size else 0.0


def controller_z(params, record):
    """The z the node used: the recorded one, else None (z_dim = 0) or zeros (the node's default). ReplayError when
    the recorded z does not fit the controller."""
    z_dim = getattr(params.config, 'z_dim', 0)
    if record.z is not None:
        if np.shape(record.z) != (z_dim,):
            raise ReplayError(f'{record.path}: the recorded z has shape {np.shape(record.z)}, the controller takes '
                              f'{z_dim} values')
        return record.z
    return None if z_dim == 0 else np.zeros(z_dim)


class _Comparison:
    """Deviations collected tick by tick; the first non-finite one is named."""

    def __init__(self, tolerance: float):
        self.tolerance = tolerance
        self.force, self.state, self.first_bad, self.first_bad_state = [], [], None, None
        self.non_finite = None

    def add(self, tick: int, force, recorded_force, x2=None, recorded_x2=None) -> None:
        d = deviation(force, recorded_force)
        self.force.append(d)
        if self.non_finite is None and not np.all(np.isfinite(force)):
            self.non_finite = f'tick {tick}: the recomputed command {np.asarray(force).tolist()} is not finite'
        if self.first_bad is None and not d <= self.tolerance:
            self.first_bad = tick
        if recorded_x2 is not None:
            s = deviation(x2, recorded_x2)
            self.state.append(s)
            if self.first_bad_state is None and not s <= self.tolerance:
                self.first_bad_state = tick

    def unmatched(self, tick: int) -> None:
        """A tick with no measurement to compute it from."""
        self.force.append(math.inf)
        if self.first_bad is None:
            self.first_bad = tick


def _verify_lockstep(record, tick, x2, states, comparison: _Comparison, failures: list, cut: bool = False):
    pairs, problem = record.lockstep_pairing()
    if problem is not None:
        failures.append(problem)
    left_out = 0
    if cut and states is not None and len(states) < pairs:
        left_out, pairs = pairs - len(states), len(states)
    gaps = np.flatnonzero(~record.transitions_valid[:pairs])
    if gaps.size:
        failures.append(f'{gaps.size} measurements are not one plant step after the one before (first: measurement '
                        f'{int(gaps[0]) + 1}): lockstep measurements were lost')
    if states is not None and len(states) < pairs:
        failures.append(f'{len(states)} controller states recorded for {pairs} ticks: states were lost')
        states = None
    for k in range(pairs):
        x2_next, force, _ = tick(x2, record.q[k])
        x2 = np.asarray(x2_next)
        comparison.add(k, np.asarray(force), record.forces[k], x2, None if states is None else states[k])
    rows = np.arange(pairs, dtype=np.int64)
    note = f'{pairs} measurements answered one to one'
    if left_out:
        note += f' ({left_out} trailing tick(s) of the cut file without their controller state left out)'
    return rows, rows.copy(), note


def _nondecreasing(name: str, times, failures: list) -> None:
    back = np.flatnonzero(np.diff(np.asarray(times, np.int64)) < 0)
    if back.size:
        failures.append(f'{name} publish times go backwards ({back.size} times, first after message {int(back[0])}): '
                        'realtime ticks cannot be paired with their measurements')


def _verify_realtime(record, tick, x2, states, comparison: _Comparison, failures: list, cut: bool = False):
    for name, times in (('/joint_states', record.measurement_publish_ns), ('command', record.command_publish_ns),
                        ('/ninode_controller/state', record.state_publish_ns)):
        _nondecreasing(name, times, failures)
    command_index = np.searchsorted(record.command_publish_ns, record.state_publish_ns, side='right') - 1
    answered = record.command_publish_ns[np.maximum(command_index, 0)]
    newest_rows = np.searchsorted(record.measurement_publish_ns, answered, side='right') - 1
    before = np.flatnonzero(command_index < 0)
    if before.size:
        failures.append(f'{before.size} controller states were published before any command (first: state '
                        f'{int(before[0])})')
    repeated = np.flatnonzero(np.diff(command_index) == 0)
    if repeated.size:
        failures.append(f'{repeated.size} controller states pair with the same command as the state before (first: '
                        f'state {int(repeated[0]) + 1}): commands were lost')
    budget = CANDIDATES_PER_TICK * len(command_index) + 1000
    gave_up = False
    rows, command_rows = [], []
    oldest = 0
    for j, (c, newest) in enumerate(zip(command_index, newest_rows)):
        if c < 0:
            continue
        if comparison.first_bad is not None:
            break           # x2 is no longer the node's: the remaining ticks cannot be compared
        # the controller uses its latest measurement, so the stamps it uses never go back: try the one the
        # previous tick used (held), then from the newest published before the command back towards it
        best = None
        newer = range(int(newest), max(oldest, int(newest) - MAX_CANDIDATES), -1)
        for row in ([oldest] if oldest <= newest else []) + list(newer):
            budget -= 1
            x2_next, force, _ = tick(x2, record.q[row])
            d = deviation(force, record.forces[c])
            if best is None or d < best[0]:
                best = (d, np.asarray(x2_next), row, np.asarray(force))
            if d <= comparison.tolerance:
                break
        if budget < 0:
            gave_up = True
            failures.append('the search for the measurement each tick used gave up (more than '
                            f'{CANDIDATES_PER_TICK} candidates per tick): the ticks do not pair with the measurements')
            break
        command_rows.append(int(c))
        if best is None:
            failures.append(f'tick {j}: no measurement was published before its command')
            comparison.unmatched(j)
            rows.append(-1)
        else:
            x2, oldest = best[1], best[2]
            comparison.add(j, best[3], record.forces[c], x2, states[j])
            rows.append(best[2])
    computed = set(command_rows)
    unverified = [i for i in np.flatnonzero(np.any(record.forces != 0.0, axis=1)) if int(i) not in computed]
    if unverified and comparison.first_bad is None and not gave_up:
        failures.append(f'{len(unverified)} non-zero commands were not recomputed (no controller state recorded for '
                        f'them; first: command {int(unverified[0])})')
    commands = {row.tobytes() for row in np.ascontiguousarray(record.forces)} | \
        {np.zeros(record.forces.shape[1]).tobytes()}
    foreign = [k for k in range(1, len(record.effort)) if np.ascontiguousarray(record.effort[k]).tobytes()
               not in commands]
    if foreign:
        failures.append(f'{len(foreign)} measurements report an applied force that is no recorded command (first: '
                        f'measurement {foreign[0]})')
    note = (f'{len(command_rows)} computed ticks, each matched to the measurement it used (the previous '
            "tick's, or a newer one published before its command; the recording does not name it)")
    return np.asarray(rows, np.int64), np.asarray(command_rows, np.int64), note


def verify_commands(record, params, tolerance: float = VERIFY_TOLERANCE, tick=None, cut: bool = False) -> Verification:
    """Recompute the session's commands with `params` through `node_tick` and compare with the recorded ones.

    Lockstep: one tick per distinct measurement, in order, from x2 = 0 (command k answers measurement k; the pairing
    is checked against the plant's applied forces). Realtime: the controller ticked on a timer with the latest
    measurement it had, which the recording does not name; each computed tick (one /ninode_controller/state
    message) is matched to the measurement that reproduces its force, searched newest first among those published
    before its command and not older than the previous tick's, and x2 is carried along the recomputed chain (the
    search stops at the first tick that does not reproduce: x2 is no longer the node's after it).
    Every way the recording could escape the comparison is a failure (see Verification and the module docstring).
    tick: a `node_tick(params, record.h, z)` result to reuse (compiling it is most of the cost).
    cut: the file was cut (and that is accepted): the topics end at slightly different ticks, so lockstep compares
    the ticks that have every message and says how many trailing ones it left out.
    ReplayError: the controller does not fit the recording (masses, z), or a realtime session without states.
    """
    n = params.config.n
    if record.q.shape[1] != n or record.forces.shape[1] != n:
        raise ReplayError(f'{record.path}: the controller is for {n} masses, the recording has {record.q.shape[1]}')
    if record.mode != 'lockstep' and record.x2 is None:
        raise ReplayError(f'{record.path}: a realtime session needs /ninode_controller/state to pair ticks')
    z = controller_z(params, record)
    tick, x2 = node_tick(params, record.h, z) if tick is None else tick
    failures = list(record.non_finite) + record.stamp_problems()
    states = record.x2
    if states is not None and states.shape[1] != np.shape(x2)[0]:
        failures.append(f'/ninode_controller/state carries {states.shape[1]} values, the controller state has '
                        f'{np.shape(x2)[0]}')
        if record.mode != 'lockstep':
            raise ReplayError(f'{record.path}: {failures[-1]}: realtime ticks cannot be paired')
        states = None
    comparison = _Comparison(tolerance)
    verify = _verify_lockstep if record.mode == 'lockstep' else _verify_realtime
    rows, command_rows, note = verify(record, tick, x2, states, comparison, failures, cut)
    if comparison.non_finite is not None:
        failures.append(comparison.non_finite)
    if not comparison.force:
        failures.append('no tick was compared: the recording holds nothing to verify')
    if comparison.first_bad_state is not None:
        failures.append(f'recomputed controller states deviate from the recorded ones (first at tick '
                        f'{comparison.first_bad_state})')
    return Verification(mode=record.mode, ticks=len(comparison.force),
                        force_deviation=max(comparison.force) if comparison.force else math.inf,
                        state_deviation=max(comparison.state) if comparison.state else None,
                        first_bad_tick=comparison.first_bad, note=note, measurement_rows=rows,
                        command_rows=command_rows, failures=tuple(failures),
                        first_bad_state=comparison.first_bad_state)


def verdict(session, record, controller, result: Verification, tolerance: float, allow_incomplete: bool,
            plant) -> list[str]:
    """Every reason the session does not verify (empty: it does), one line each, most important first."""
    from ninode_ros import mcap_schema as ms
    from ninode_ros.analysis import plant_step_problem
    from ninode_ros.session_reader import NO_PLANT_REPORT, describe_rejected

    reasons = []
    if not controller.hash_matches:
        reasons.append(f'the controller file is not the one the session recorded ({controller.recorded_identity} '
                       'differs)')
    if result.first_bad_tick is not None:
        reasons.append(f'recomputed commands deviate from the recorded ones (first at tick {result.first_bad_tick}; '
                       f'max {result.force_deviation:.3e} > tolerance {tolerance:g})')
    reasons += list(result.failures)
    if plant.certificate_failure is not None:
        reasons.append(plant.certificate_failure)
    dynamics = plant_step_problem(record, plant.running) if plant.running is not None else None
    if dynamics is not None:
        reasons.append(dynamics)
    if plant.report is None and plant.report_problem is not None and plant.report_problem != NO_PLANT_REPORT:
        reasons.append(f'the plant report is unusable: {plant.report_problem}')
    elif plant.report is not None and plant.report_problem is not None:
        reasons.append(f'the plant report is suspect: {plant.report_problem}')
    loop_topics = [ms.JOINT_STATES_TOPIC, ms.COMMANDS_TOPIC, '/ninode_controller/state']
    skipped = describe_rejected({t: r for t, r in session.rejected.items()
                                 if t in loop_topics or t.startswith('(channel')})
    if skipped:
        reasons.append(f'{skipped}: they were not verified')
    if not session.recovery.complete and not allow_incomplete:
        reasons.append(f'the recording is incomplete ({session.recovery.problem}); {session.recovery.messages} '
                       'messages were read and checked -- pass --allow-incomplete to accept a cut recording')
    reasons += [f'the file is inconsistent: {problem}' for problem in session.problems]
    return reasons


def run_verify(args) -> int:
    from ninode_ros.session_reader import one_line_warnings
    with one_line_warnings('replay --verify'):
        return _run_verify(args)


def _run_verify(args) -> int:
    from ninode_ros.jax_config import configure_jax

    configure_jax()
    from ninode_ros.analysis import AnalysisError, check_plant, describe_plant, load_session_controller, session_record
    from ninode_ros.session_reader import SessionFileError, clip, describe_rejected, read_session

    try:
        tolerance = checked_number('--tolerance', args.tolerance, 0.0, MAX_TOLERANCE)
        session = read_session(args.session)
        record = session_record(session)
        controller = load_session_controller(session, args.controller)
        result = verify_commands(record, controller.params, tolerance,
                                 cut=args.allow_incomplete and not session.recovery.complete)
        plant = check_plant(session, controller)
    except (SessionFileError, AnalysisError, ReplayError) as e:
        print(f'replay --verify: {e}', file=sys.stderr)
        return 2
    except MemoryError:
        print(f'replay --verify: {args.session}: not enough memory to verify the session', file=sys.stderr)
        return 2
    from ninode_ros.mcap_schema import package_version
    recorded_version, running_version = session.metadata.package_version, package_version()
    recorded_text = clip(recorded_version, 60) if recorded_version else '(version not recorded)'
    print(f'controller: {controller.describe()}')
    print(f'recorded with ninode_ros {recorded_text}; verifying with {running_version}')
    for line in describe_plant(plant):
        print(line)
    skipped = describe_rejected(session.rejected)
    if skipped:
        print(skipped)
    print(f'{record.mode} session, {result.note}')
    print(f'max force deviation: {result.force_deviation:.3e} over {result.ticks} ticks (tolerance {tolerance:g})')
    if result.state_deviation is not None:
        print(f'max controller-state deviation: {result.state_deviation:.3e}')
    reasons = verdict(session, record, controller, result, tolerance, args.allow_incomplete, plant)
    for reason in reasons:
        print(f'FAIL: {clip(reason, 600)}')
    if reasons and result.first_bad_tick is not None and controller.hash_matches \
            and recorded_version != running_version:
        print(f'  (the weights match, but the session was recorded with ninode_ros {recorded_text}: the model '
              f'code may differ; verify with that version)')
    if not reasons:
        print('OK: the recorded commands are reproduced'
              + ('' if session.recovery.complete else f' (incomplete recording: the {session.recovery.messages} '
                 'messages before the cut)'))
    return 1 if reasons else 0


# ------------------------------------------------------------------------------------------------ command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('session', type=Path, help='the recorded session (.mcap)')
    parser.add_argument('--rate', type=float, default=1.0,
                        help=f'playback speed factor in [{MIN_RATE:g}, {MAX_RATE:g}] (default 1: recorded timing)')
    parser.add_argument('--max-gap', type=float, default=DEFAULT_MAX_GAP, metavar='SECONDS',
                        help='longest wall-clock pause between two messages; longer recorded gaps are cut to it and '
                             f'counted (default {DEFAULT_MAX_GAP:g})')
    parser.add_argument('--loop', action='store_true', help='repeat until interrupted')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='replay only these topics (default: all)')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SECONDS',
                        help='wait up to this long for every replayed topic to have a subscriber before playing')
    parser.add_argument('--verify', action='store_true',
                        help='no ROS: recompute the commands with the controller and compare with the recorded ones')
    parser.add_argument('--controller', type=Path,
                        help='with --verify: this controller parameter file instead of the one the session names')
    parser.add_argument('--tolerance', type=float, default=VERIFY_TOLERANCE,
                        help=f'with --verify: largest accepted force deviation (default {VERIFY_TOLERANCE:g}, at most '
                             f'{MAX_TOLERANCE:g})')
    parser.add_argument('--allow-incomplete', action='store_true',
                        help='with --verify: a recording cut short (killed recorder) verifies on what was read')


def run(args) -> int:
    from ninode_ros.session_reader import one_line_warnings
    if args.verify:
        return run_verify(args)
    with one_line_warnings('replay'):
        return _run_playback(args)


def _run_playback(args) -> int:
    try:
        checked_number('--rate', args.rate, MIN_RATE, MAX_RATE)
        checked_number('--max-gap', args.max_gap, 0.0, MAX_MAX_GAP, low_open=True)
        checked_number('--wait-for-subscribers', args.wait_for_subscribers, 0.0, MAX_WAIT)
        recording = load_recording(args.session, args.topics)
        playback_publishers(recording)          # every type installed, every QoS usable, before ROS starts
    except ReplayError as e:
        print(f'replay: {e}', file=sys.stderr)
        return 2
    except MemoryError:
        print(f'replay: {args.session}: not enough memory to load the session', file=sys.stderr)
        return 2
    if recording.skipped:
        print(f'replay: {recording.skipped} messages on undefined or duplicate channels are not replayed')
    import signal

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    # Ctrl-C and SIGTERM end the playback between two messages (rclpy's own handler would invalidate the context
    # under a publish in progress)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        counts = play(recording, rate=args.rate, loop=args.loop, wait_for_subscribers=args.wait_for_subscribers,
                      max_gap=args.max_gap)
        print('replay: published ' + ', '.join(f'{t} {n}' for t, n in sorted(counts.items())))
    except KeyboardInterrupt:
        print('replay: interrupted')
    finally:
        rclpy.try_shutdown()
    return 0
