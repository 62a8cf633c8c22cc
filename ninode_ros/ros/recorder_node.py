"""ROS 2 node `recorder`: records the session topics into ONE rosbag2-compatible MCAP file.

Parameters (all read-only: they act at start; declared from RECORDER_PARAMETERS, so `ros2 param describe` shows
each one's description; use_sim_time is read-only too and changes nothing: log times are wall time). A parameter
override the recorder does not know (`outptu`) ends it with exit code 2 and one line naming it, like any bad
parameter (`recorder: error: ...`).
  output                  path of the .mcap file (default sessions/session_<UTC timestamp>.mcap); never overwritten
  topics                  string array of "name:type" (default DEFAULT_TOPICS: schema.DEFAULT_SESSION_TOPICS and
                          the controller report /ninode_controller/report:std_msgs/msg/String)
  plant_params_file       plant parameter file: its text, chain fields and content hash go into custom_data
  controller_params_file  controller parameter file: its path, sha256 and certificate/metadata go into custom_data
  flush_period            s between forced chunk boundaries (default 0.5, in [0.01, 1.0])
  queue_depth             subscription history depth (default 1000, at most 100 000)
  session_id              the session to record (default '': every message). Non-empty: messages of
                          other sessions sharing the ROS domain are dropped and counted (per topic, in the closing
                          line `recorder: closed ...: messages {...}, foreign dropped {...}`), decided from the raw CDR
                          bytes without deserializing: sensor_msgs/JointState by header.frame_id, std_msgs/
                          Float64MultiArray by the label of the first layout dimension (a message without one is not
                          of the session), the plant and controller reports by their JSON session_id. Messages of
                          other types (/clock, the Float64 diagnostics) carry no session and are all recorded: sessions
                          that share a domain share those topics.

The file (rosbag2's MCAP layout, docs/sessions.md): profile `ros2`; one `ros2msg` schema per type with the full
dependency text (sessions.schema.message_definition); one `cdr` channel per topic with metadata `offered_qos_profiles`
(the QoS the publishers offered when the recorder subscribed, v9 YAML) and `topic_type_hash`; messages are the raw
wire bytes (encapsulation header included) with log_time = receive time (ns since the epoch), publish_time = the
publisher's source timestamp, sequence = 0, 1, 2, ... per channel (the index of the message on its topic). A metadata
record `ninode_session` holding the session description (custom_data) is written first, so that a killed recording
keeps it; on close the `rosbag2` record (BagMetadata v9 with the same custom_data) and the summary (statistics,
indexes) follow.

Taking messages: the executor never dispatches the recorder's subscriptions one message at a time (TakenInBatches)
and they have no QoS event handlers (an event handler's status condition wakes the executor for every message not
taken at once: measured, it kept the recorder's thread 100 % busy at 500 Hz). One steady-clock timer, ticking at most
MAX_TICK_PERIOD s apart (a whole number of ticks per flush_period), does all the recorder's work, since each executor
wake-up costs hundreds of microseconds: it discovers publishers, takes everything pending (one C call per message, in
arrival order per topic) and, every flush_period, flushes. A subscription's queue (queue_depth, default 1000) must
hold a tick's messages: 1000 is 10 kHz per topic. log_time is the middleware's receive time, so a message that waits
for the next take keeps its time. The file format is written by sessions.mcap_file (one struct pack per message).
The recorder's CPU per session step: docs/performance.md.

Durability: chunks are zstd-compressed, and every `flush_period` seconds of wall time (a steady-clock timer, so a
paused simulation does not stop it) the chunk in progress is closed -- SessionWriter.flush(), which
finishes the chunk, writes it and its message indexes and flushes the stream -- and the file is fsync'ed. After
`kill -9` every chunk flushed before the kill is on disk and readable (sessions.reader.read_session recovers them);
SIGINT/SIGTERM close a valid file with summary and statistics.

The controller report (ninode_ros.interface.CONTROLLER_REPORT_TOPIC, recorded like any topic): the last valid one of
the session also goes into the custom_data of the closing rosbag2 record -- ninode.controller_report (its JSON),
ninode.controller_mode, ninode.controller_h (repr of the float) and, when the controller has an extra input,
ninode.controller_z (JSON list) -- the keys ninode_ros.sessions.record reads to recompute the commands
(replay --verify).
A killed recording has no closing record: the report is still in the file, on its topic.

QoS, as rosbag2 adapts it: a topic is subscribed once a publisher of the configured type appears (polled every
tick); the subscription is reliable if every publisher offers reliable, otherwise best effort (which matches both),
and transient_local only if every publisher offers it -- so a recorder that starts after the plant still gets the
plant report (reliable + transient local, published once). A best-effort (or volatile) publisher appearing later on a
reliable (or transient-local) subscription makes the recorder resubscribe best effort (volatile): a transient-local
subscription does not match a volatile publisher. The old subscription is kept for RETIRE_PERIOD seconds
after the new one is made, so a message already on its way to it (a transient-local publisher's history, delivered
asynchronously after matching) is not lost; a message both take is written once (told apart by its source timestamp,
publication sequence number and bytes), for OVERLAP_MEMORY seconds after the resubscription.
"""
from __future__ import annotations

import datetime
import functools
import importlib
import json
import math
import sys
import time
from pathlib import Path

from rclpy.callback_groups import CallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from rclpy.task import Future

from ninode_ros.interface import CONTROLLER_REPORT_TOPIC, MAX_QOS_DEPTH, RECORDER_NODE, TOPIC_TYPES
from ninode_ros.ros.env import (
    ParameterSpec,
    declare_parameter_table,
    describe_unknown,
    run_node,
    topic_name_problem,
    unknown_parameter_overrides,
)
from ninode_ros.sessions import schema as ms
from ninode_ros.sessions.cdr import cdr_string, session_filter
from ninode_ros.sessions.controller_report import ControllerReportError, parse_controller_report
from ninode_ros.sessions.writer import SessionWriteError, SessionWriter

DEFAULT_FLUSH_PERIOD = 0.5
MIN_FLUSH_PERIOD, MAX_FLUSH_PERIOD = 0.01, 1.0
DEFAULT_QUEUE_DEPTH = 1000
MAX_TICK_PERIOD = 0.1            # s at most between the recorder's ticks: discovery and a batched take of every
                                  # subscription's pending messages (the queues hold queue_depth messages each)
MAX_DRAIN_PASSES = 10             # passes of one drain over the subscriptions (until one takes nothing)
RETIRE_PERIOD = 2.0               # s an old subscription stays after a resubscription (its pending messages)
OVERLAP_MEMORY = 2 * RETIRE_PERIOD   # s the messages written during an overlap are remembered (duplicates)
MAX_SESSION_ID_LENGTH = 256       # as plant_sim.plant_report accepts
DEFAULT_TOPICS = tuple(ms.DEFAULT_SESSION_TOPICS) + (
    f'{CONTROLLER_REPORT_TOPIC}:{TOPIC_TYPES[CONTROLLER_REPORT_TOPIC]}',)

# Every parameter of the node (all read-only: they act at start). The module docstring describes each at length.
RECORDER_PARAMETERS = (
    ParameterSpec('output', '', '.mcap path (default sessions/session_<UTC>.mcap); never overwritten'),
    ParameterSpec('topics', list(DEFAULT_TOPICS), 'topics to record, "name:type"'),
    ParameterSpec('plant_params_file', '', 'plant parameter file described in the metadata'),
    ParameterSpec('controller_params_file', '', 'controller file described in the metadata'),
    ParameterSpec('flush_period', DEFAULT_FLUSH_PERIOD, f's between forced chunk boundaries (in '
                  f'[{MIN_FLUSH_PERIOD}, {MAX_FLUSH_PERIOD}])'),
    ParameterSpec('queue_depth', DEFAULT_QUEUE_DEPTH, 'subscription history depth'),
    ParameterSpec('session_id', '', "record only this session's joint states, arrays and reports"),
)
USE_SIM_TIME_DESCRIPTION = 'read-only and without effect: log times are wall time (receive time)'


class RecorderError(ValueError):
    """A recorder configuration that cannot work; the message names the parameter and the problem."""


def default_output(now: datetime.datetime | None = None) -> Path:
    now = now or datetime.datetime.now(datetime.UTC)
    return Path('sessions') / f'session_{now.strftime("%Y%m%d_%H%M%S")}.mcap'


def adapted_qos(offered: list[QoSProfile], depth: int) -> QoSProfile:
    """The subscription QoS that receives from every offering publisher (rosbag2's adapt_request_to_offers):
    reliable only if all offer reliable, transient_local only if all offer it; keep_last `depth`."""
    reliable = bool(offered) and all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    transient = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)


def message_class(type_name: str):
    """The Python message class of 'pkg/msg/Type' (RecorderError naming the type if it is not installed)."""
    name = ms.TypeName.parse(type_name)
    try:
        return getattr(importlib.import_module(f'{name.package}.{name.namespace}'), name.name)
    except (ImportError, AttributeError) as e:
        raise RecorderError(f'message type {type_name} is not installed ({e})') from None


def tick_count(flush_period: float) -> int:
    """Ticks per flush period: the fewest whole ticks of at most MAX_TICK_PERIOD s each (flushes stay exactly
    flush_period apart)."""
    return max(1, math.ceil(flush_period / MAX_TICK_PERIOD - 1e-9))


class TakenInBatches(CallbackGroup):
    """The recorder's subscriptions: the executor never waits on or takes from them (Recorder.drain takes their
    pending messages in batches, from a timer). Anything else put in the group would run as in a reentrant one.

    Why (measured, docs/performance.md): with rclpy's default QoS event handlers a subscription's status condition
    woke the SingleThreadedExecutor for every message, and a wake costs 600-700 us of CPU on this VM: the recorder's
    thread was 100 % busy at 500 Hz, its queues overflowed and messages were lost. The subscriptions now have no event
    handlers, and the recorder's timer tick takes everything pending with one C call per message."""

    def can_execute(self, entity) -> bool:
        return not isinstance(entity, Subscription)

    def beginning_execution(self, entity) -> bool:
        return self.can_execute(entity)

    def ending_execution(self, entity) -> None:
        pass


class Recorder(Node):

    def __init__(self):
        super().__init__(RECORDER_NODE)
        p = declare_parameter_table(self, RECORDER_PARAMETERS, USE_SIM_TIME_DESCRIPTION)
        unknown = unknown_parameter_overrides(self, ('qos_overrides.',))
        if unknown:
            raise RecorderError(describe_unknown(unknown, self._parameters))
        output, entries = p['output'], p['topics']
        plant_file, controller_file = p['plant_params_file'], p['controller_params_file']
        flush_period, self.queue_depth, self.session_id = p['flush_period'], p['queue_depth'], p['session_id']
        self.finished = Future()        # never done: the recorder runs until SIGINT/SIGTERM
        self.controller_report = None   # the last valid controller report of the session (its JSON text)
        if len(self.session_id) > MAX_SESSION_ID_LENGTH:
            raise RecorderError(f'session_id: {len(self.session_id)} characters, at most {MAX_SESSION_ID_LENGTH}')
        if not MIN_FLUSH_PERIOD <= flush_period <= MAX_FLUSH_PERIOD:
            raise RecorderError(f'flush_period = {flush_period} s: must be in [{MIN_FLUSH_PERIOD}, {MAX_FLUSH_PERIOD}]')
        if not 1 <= self.queue_depth <= MAX_QOS_DEPTH:
            raise RecorderError(f'queue_depth = {self.queue_depth}: must be in [1, {MAX_QOS_DEPTH}]')
        self.wanted: dict[str, str] = {}
        for entry in entries:
            try:
                name, type_name = ms.parse_topic_entry(entry)
            except ValueError as e:
                raise RecorderError(f'topics: {e}') from None
            if problem := topic_name_problem(self, 'topics', name):
                raise RecorderError(problem)
            message_class(type_name)
            try:
                ms.message_definition(type_name)
                ms.type_hash(type_name)
            except ms.MessageDefinitionError as e:
                raise RecorderError(f'topics: {entry!r}: {e}') from None
            self.wanted[name] = type_name
        try:
            custom_data = ms.session_custom_data(start_ns=time.time_ns(), topics=entries,
                                                 plant_params_file=plant_file or None,
                                                 controller_params_file=controller_file or None,
                                                 session_id=self.session_id)
        except ms.SessionDescriptionError as e:
            raise RecorderError(str(e)) from None
        self.session = SessionWriter(output or self._free_default_output(), custom_data)
        self.subscribed: dict[str, tuple] = {}      # name -> (subscription, channel id, subscribed QoS)
        self.channel_of: dict[object, int] = {}     # subscription (current or retiring) -> its channel id
        self.session_filters: dict[int, object] = {}   # channel id -> of_session(bytes) (session_id set only)
        self.foreign: dict[int, int] = {}           # channel id -> messages of other sessions dropped
        self.retiring: list[tuple[float, object]] = []   # (steady time to destroy at, old subscription)
        self.overlaps: dict[int, tuple] = {}        # channel id -> (steady end, keys written) while two
                                                    # subscriptions of the channel may deliver one message
        self._warned_types: set[tuple[str, str]] = set()
        self.taken_in_batches = TakenInBatches()
        self.publishers_seen: dict[str, tuple] = {}   # name -> the publishers discover() last acted on
        self.ticks_per_flush = tick_count(flush_period)
        self.ticks = 0
        self.create_timer(flush_period / self.ticks_per_flush, self.tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'recording {sorted(self.wanted)} to {self.session.path}')
        self.discover()

    @staticmethod
    def _free_default_output() -> Path:
        path = default_output()
        k = 1
        while path.exists():
            path = path.with_name(f'{default_output().stem}_{k}.mcap')
            k += 1
        return path

    def tick(self) -> None:
        """The recorder's one timer (one executor wake-up for all its work): discover, take everything pending, and
        every ticks_per_flush-th tick end the chunk and fsync."""
        self.discover()
        self.ticks += 1
        if self.ticks % self.ticks_per_flush:
            self.drain()
        else:
            self.flush()

    def discover(self) -> None:
        """Subscribe to wanted topics whose publishers have appeared; widen reliable or transient-local
        subscriptions when a publisher that offers less appears. A topic whose publishers are the ones seen last
        time (same endpoint GIDs and types) is skipped: nothing about it can have changed."""
        for name, type_name in self.wanted.items():
            infos = self.get_publishers_info_by_topic(name)
            publishers = tuple(sorted((bytes(i.endpoint_gid), i.topic_type) for i in infos))
            if self.publishers_seen.get(name) == publishers:
                continue
            self.publishers_seen[name] = publishers
            matching = [i for i in infos if i.topic_type == type_name]
            for other in {i.topic_type for i in infos} - {type_name}:
                if (name, other) not in self._warned_types:
                    self._warned_types.add((name, other))
                    self.get_logger().error(f'{name}: a publisher offers type {other}, recording only {type_name}')
            if not matching:
                continue
            offered = [ms.qos_profile_dict(i.qos_profile) for i in matching]
            qos = adapted_qos([i.qos_profile for i in matching], self.queue_depth)
            if name not in self.subscribed:
                channel_id = self.session.add_topic(name, type_name, offered)
                of_session = session_filter(name, type_name, self.session_id) if self.session_id else None
                if of_session is not None:
                    self.session_filters[channel_id] = of_session
                    self.foreign[channel_id] = 0
                self._subscribe(name, type_name, channel_id, qos)
            else:
                subscription, channel_id, current = self.subscribed[name]
                self.session.note_offered_qos(channel_id, offered)
                narrower = []
                if current.reliability == ReliabilityPolicy.RELIABLE and qos.reliability != ReliabilityPolicy.RELIABLE:
                    narrower.append('best effort')
                if (current.durability == DurabilityPolicy.TRANSIENT_LOCAL
                        and qos.durability != DurabilityPolicy.TRANSIENT_LOCAL):
                    narrower.append('volatile')
                if narrower:
                    self.get_logger().info(f'{name}: a {" and ".join(narrower)} publisher appeared, resubscribing '
                                           f'{qos.reliability.short_key}, {qos.durability.short_key}')
                    now = time.monotonic()
                    self.retiring.append((now + RETIRE_PERIOD, subscription))
                    seen = self.overlaps.get(channel_id, (0.0, set()))[1]
                    self.overlaps[channel_id] = (now + OVERLAP_MEMORY, seen)
                    self._subscribe(name, type_name, channel_id, qos)
        self._retire(time.monotonic())

    def drain(self) -> None:
        """Take and record every message pending on every subscription (current and retiring), oldest subscription
        first, each one's messages in the order they arrived. The passes over the subscriptions repeat until one
        takes nothing (at most MAX_DRAIN_PASSES): a message that arrives during a pass, after its topic was taken, is
        taken by the next one. So when a flush ends the chunk, a message that was answered (a state and the command
        computed from it) is not left for the next chunk while its answer is in this one, and a recording cut at a
        chunk boundary (kill -9, a full disk) does not hold a command whose measurement it lacks."""
        for _ in range(MAX_DRAIN_PASSES):
            taken_any = False
            for subscription in [s for _, s in self.retiring] + [s for s, _, _ in self.subscribed.values()]:
                channel_id = self.channel_of[subscription]
                with subscription.handle:
                    while True:
                        taken = subscription.handle.take_message(subscription.msg_type, True)
                        if taken is None:
                            break
                        taken_any = True
                        self.on_message(channel_id, *taken)
            if not taken_any:
                return

    def flush(self) -> None:
        """Record what is pending, then end the chunk in progress and fsync (SessionWriter.flush)."""
        self.drain()
        self.session.flush()

    def _retire(self, now: float) -> None:
        """Destroy the old subscriptions whose RETIRE_PERIOD is over (their pending messages recorded first); forget
        overlaps older than OVERLAP_MEMORY."""
        if self.retiring and self.retiring[0][0] <= now:
            self.drain()
        while self.retiring and self.retiring[0][0] <= now:
            subscription = self.retiring.pop(0)[1]
            del self.channel_of[subscription]
            self.destroy_subscription(subscription)
        for channel_id in [c for c, (end, _) in self.overlaps.items() if end <= now]:
            del self.overlaps[channel_id]

    def _seen_during_overlap(self, channel_id: int, data: bytes, info: dict) -> bool:
        """True for a message this channel already wrote while two of its subscriptions overlap (a duplicate)."""
        seen = self.overlaps[channel_id][1]
        key = (info.get('source_timestamp'), info.get('publication_sequence_number'), bytes(data))
        if key in seen:
            return True
        seen.add(key)
        return False

    def _subscribe(self, name: str, type_name: str, channel_id: int, qos: QoSProfile) -> None:
        subscription = self.create_subscription(message_class(type_name), name,
                                                functools.partial(self.on_message, channel_id), qos, raw=True,
                                                callback_group=self.taken_in_batches,
                                                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        self.subscribed[name] = (subscription, channel_id, qos)
        self.channel_of[subscription] = channel_id
        self.get_logger().info(f'{name} ({type_name}): subscribed {qos.reliability.short_key}, '
                               f'{qos.durability.short_key}')

    def on_message(self, channel_id: int, data: bytes, info: dict) -> None:
        of_session = self.session_filters.get(channel_id)
        if of_session is not None and not of_session(data):
            self.foreign[channel_id] += 1
            return
        if channel_id in self.overlaps and self._seen_during_overlap(channel_id, data, info):
            return
        received = info.get('received_timestamp') or time.time_ns()
        published = info.get('source_timestamp') or received
        self.session.write(channel_id, received, published, data)
        if self.session.topics[channel_id].name == CONTROLLER_REPORT_TOPIC:
            self.note_controller_report(data)

    def note_controller_report(self, data: bytes) -> None:
        """Keep a valid controller report of this session (custom_data at close); others are recorded only."""
        try:
            text = cdr_string(data)
            report = parse_controller_report(text)
        except (ValueError, ControllerReportError) as e:
            self.get_logger().warn(f'{CONTROLLER_REPORT_TOPIC}: not a valid controller report ({e}); recorded only')
            return
        if report['session_id'] == self.session_id or not self.session_id:
            self.controller_report = (text, report)

    def controller_custom_data(self) -> dict[str, str]:
        """The closing custom_data entries from the controller report (none without one)."""
        if self.controller_report is None:
            return {}
        text, report = self.controller_report
        out = {ms.KEY_CONTROLLER_REPORT: text, ms.KEY_CONTROLLER_MODE: report['mode'],
               ms.KEY_CONTROLLER_H: repr(float(report['h']))}
        if report.get('z'):
            out[ms.KEY_CONTROLLER_Z] = json.dumps([float(v) for v in report['z']])
        return out

    def close(self) -> None:
        if self.context.ok():
            self.drain()
        counts = {t.name: self.session.message_count(cid) for cid, t in self.session.topics.items()}
        foreign = {self.session.topics[cid].name: n for cid, n in self.foreign.items()}
        self.session.add_closing_custom_data(self.controller_custom_data())
        self.session.close()
        self.closed_line = (f'recorder: closed {self.session.path}: messages {counts}'
                            + (f', foreign dropped {json.dumps(foreign)} (session {self.session_id!r})'
                               if self.session_id else ''))

    def end_run(self, interrupted: bool) -> int:
        """After spinning: close the file (summary, statistics, the rosbag2 record). Exit code 0."""
        self.close()
        return 0

    def destroy_node(self) -> None:
        """The file is closed whatever ended the run (end_run not reached: an unexpected exception)."""
        if not self.session.closed:
            self.close()
        super().destroy_node()

    def summary_line(self) -> str | None:
        """`recorder: closed <path>: messages {...}[, foreign dropped {...}]` (printed, not logged)."""
        return getattr(self, 'closed_line', None)


def main(args=None) -> int:
    # rclpy's EventsExecutor cannot deliver raw (bytes) subscriptions: the recorder spins a SingleThreadedExecutor
    return run_node(RECORDER_NODE, lambda _: Recorder(), args,
                    start_errors=(RecorderError, SessionWriteError, LookupError),
                    executor_class=SingleThreadedExecutor)


if __name__ == '__main__':
    sys.exit(main())
