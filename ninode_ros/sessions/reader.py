"""Read a recorded session (.mcap) into numpy arrays: `read_session(path) -> Session`.

Guarantees:
* Every message of the file is accounted for, per topic, in recording order (the order of `sequence`, which is the
  recorder's receive order): either returned in `Session.topics` or counted in `Session.rejected` with the reason.
  The session's own types (sensor_msgs/JointState, std_msgs/Float64MultiArray, std_msgs/Float64,
  rosgraph_msgs/Clock) are decoded by the vectorised numpy decoders of `sessions.cdr`, which give exactly what
  mcap_ros2's generic decoder gives; any other topic is decoded by mcap_ros2 into a list of message objects
  (`MessageList`).
* Read what is valid: a topic's messages must agree on their shape (JointState: frame_id, joint names, array lengths;
  Float64MultiArray: layout and data length). The shape of the session is the one most of the topic's messages have
  (the first of them on a tie); when the recorder stored the session id (`ninode.session_id`), a JointState must
  carry it as its frame_id and a Float64MultiArray as the label of its first layout dimension (what the recorder
  keeps of a session: the same rule as recorder_node.session_filter). Messages of another
  shape, messages that do not decode, messages on a channel no record defines or on a second channel of a topic
  are left out of `topics` and counted in `Session.rejected` (topic -> count and the first reasons) -- one foreign
  message never makes the whole file unreadable.
* A file that ends early (recorder killed with -9, download cut short) or whose tail is corrupt is read up to the
  last complete, intact chunk; a `warnings.warn` says how many messages and chunks were recovered and how many
  bytes of the file were read (also in `Session.recovery`). Nothing after a corrupt record is trusted.
* Metadata that is malformed (custom_data values that are not JSON, of the wrong type, too large or too deeply
  nested, a plant description that fails validation, records that contradict each other or the data) never stops
  the reading: the value is left out and the problem is listed, one line each, in `Session.problems`.
* The plant's own report of what it simulated (`plant_sim.plant_report`, topic /plant/description) is parsed and
  checked: `Session.plant_report` (None when absent or unusable) and `Session.plant_report_problem` (why not).
* Bounded work and memory whatever the bytes: the file is read record by record (never whole), decompression is
  streamed and capped (`MAX_DECOMPRESSED_BYTES` for the whole file, and a chunk may not decompress to more than its
  record says), metadata records over `MAX_METADATA_RECORD_BYTES` are skipped, JSON values over
  `MAX_METADATA_JSON_CHARS` and YAML over `MAX_METADATA_YAML_CHARS` are not parsed, and a plant of more than
  `MAX_PLANT_MASSES` masses is refused.
* A file that cannot be read at all -- missing, a directory or other non-regular file, empty, not MCAP -- raises
  SessionFileError naming the file and the problem in one line. Every message text is cut to a sane length (`clip`).

The file is read sequentially (records walked front to back, no summary or index needed), which is what makes
truncated files readable. `mcap.stream_reader.StreamReader` reads the same way, but it builds a Python object per
message, trusts the sizes a record claims, and ends a truncated file with an exception from inside a record rather
than a position; so the record framing is walked here -- each record's length checked against the bytes present,
each chunk's size against the limits and its CRC checked -- which gives the exact byte count read, stops cleanly
before the first damaged record, and leaves message decoding to numpy. mcap's record classes parse the few
non-message records.
"""
from __future__ import annotations

import array
import contextlib
import io
import json
import re
import stat
import struct
import sys
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
import yaml
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Metadata, Schema, Statistics
from mcap_ros2.decoder import DecoderFactory

from ninode_ros import interface
from ninode_ros.interface import PLANT_REPORT_TOPIC
from ninode_ros.sessions import cdr
from ninode_ros.sessions import schema as ms
from ninode_ros.text import clip
from plant_sim.chain import MAX_MASSES, PlantDescriptionError
from plant_sim.plant_file import plant_from_dict
from plant_sim.plant_report import PlantReport, PlantReportError

MAGIC = b'\x89MCAP0\r\n'
_RECORD_HEADER = struct.Struct('<BQ')       # opcode, length
_CRC = struct.Struct('<I')
_FOOTER_FIELDS = struct.Struct('<QQI')     # summary_start, summary_offset_start, summary_crc
_CHUNK_FIELDS = struct.Struct('<QQQI')      # message_start_time, message_end_time, uncompressed_size, crc
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_STATISTICS, OP_METADATA, OP_DATA_END = 0x0B, 0x0C, 0x0F
_SMALL_RECORDS = (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_METADATA, OP_STATISTICS)
_CHUNK_CONTENT = (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE)     # the only records the MCAP spec allows inside a chunk
# A message record: opcode(1) length(8) channel_id(2) sequence(4) log_time(8) publish_time(8) data.
_MESSAGE_PREFIX = 31
_MESSAGE_FIELDS = 22

MAX_DECOMPRESSED_BYTES = 2 << 30       # all message records of a file together (a 500 Hz session: ~1 GB per hour)
MAX_METADATA_RECORD_BYTES = 64 << 20   # a metadata/schema/channel record larger than this is skipped, not parsed
MAX_METADATA_JSON_CHARS = 1 << 20      # a custom_data JSON value longer than this is not parsed
MAX_METADATA_YAML_CHARS = 2 << 20      # nor a rosbag2 serialized_metadata longer than this (pure-Python YAML)
MAX_PLANT_MASSES = MAX_MASSES       # as for a plant file: a larger recorded plant is refused (n x n eigenproblem)
MAX_SESSION_ID_CHARS = 256
MAX_REASONS = 3                        # reasons kept per topic for its rejected messages
_READ_PIECE = 16 << 20

# custom_data key of the session id (the recorder writes it; the plant puts it in JointState.header.frame_id and the
# controller in the first layout label of its commands)
NO_PLANT_REPORT = 'no plant report recorded'


class SessionFileError(ValueError):
    """A session file that cannot be read: missing, not a regular file, empty, not MCAP."""


class _Damaged(Exception):
    """Internal: the record at this point of the file is unusable; reading stops before it."""


@contextlib.contextmanager
def one_line_warnings(prefix: str):
    """Within it, every warning (an incomplete file, ...) is printed on stderr as one line `prefix: warning: ...`,
    as the command-line tools print everything else, instead of Python's two-line source-quoting format."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f'{prefix}: warning: {clip(str(message), 600)}', file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


# ------------------------------------------------------------------------------------------------ result types
@dataclass(frozen=True)
class TopicSeries:
    """One topic's messages in recording order. Times are int64 ns since the epoch (log = receive time);
    `sequence` is each message's recorded per-topic index (a rejected message leaves a gap)."""

    topic: str
    type: str
    log_time: np.ndarray
    publish_time: np.ndarray
    sequence: np.ndarray
    channel_metadata: dict = field(repr=False)

    def __len__(self) -> int:
        return len(self.log_time)


@dataclass(frozen=True)
class JointStates(TopicSeries):
    """sensor_msgs/msg/JointState: `t` = header stamp in s (`stamp_ns` exact), arrays (N, n) in `names` order."""

    stamp_ns: np.ndarray
    t: np.ndarray
    frame_id: str
    names: tuple[str, ...]
    positions: np.ndarray
    velocities: np.ndarray
    efforts: np.ndarray


@dataclass(frozen=True)
class Float64Arrays(TopicSeries):
    """std_msgs/msg/Float64MultiArray: `data` (N, n); `forces` is the same array (the commands topic)."""

    data: np.ndarray
    dims: tuple[tuple[str, int, int], ...]
    data_offset: int

    @property
    def forces(self) -> np.ndarray:
        return self.data


@dataclass(frozen=True)
class Float64Series(TopicSeries):
    """std_msgs/msg/Float64: `data` (N,)."""

    data: np.ndarray


@dataclass(frozen=True)
class ClockSeries(TopicSeries):
    """rosgraph_msgs/msg/Clock: `t` = clock in s (`stamp_ns` exact)."""

    stamp_ns: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class MessageList(TopicSeries):
    """Any other type: the messages decoded by mcap_ros2 (objects with the message's fields as attributes)."""

    messages: list


@dataclass(frozen=True)
class Recovery:
    """How much of the file was read. complete: summary and footer present and every record intact."""

    complete: bool
    messages: int
    chunks: int
    bytes_read: int
    file_size: int
    problem: str = ''


@dataclass(frozen=True)
class Rejected:
    """Messages of one topic left out of the session: how many, and why (one line each, for the first few)."""

    count: int
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class SessionMetadata:
    """What the recorder stored about the session (custom_data) and the rosbag2 bag metadata, parsed. A value that
    could not be parsed is None and its problem is in Session.problems."""

    custom_data: dict[str, str]
    rosbag2: dict | None          # BagMetadata (version 9) from the `rosbag2` record; None if the file was not closed
    profile: str
    library: str
    start_ns: int | None
    end_ns: int | None
    plant: dict | None            # the plant description's fields (None if absent or unusable: see plant_problem)
    plant_content_hash: str | None
    plant_params_yaml: str | None
    controller_params_file: str | None
    controller_sha256: str | None
    controller_certificate: Any
    controller_metadata: Any
    controller_content_hash: str | None
    package_version: str | None   # ninode_ros version that recorded the session (None: recorded before it was kept)
    session_id: str | None = None     # ninode.session_id (None: recorded before sessions had one)
    plant_problem: str | None = None  # why `plant` is None although the session has a plant description

    def plant_chain(self):
        """The recorded plant as a validated description (chain or MJCF) (SessionFileError if the session has none)."""
        if self.plant is None:
            raise SessionFileError(self.plant_problem or 'the session has no plant description (recorder ran without '
                                   'plant_params_file)')
        return plant_from_dict(self.plant)


@dataclass(frozen=True)
class Session:
    path: Path
    topics: dict[str, TopicSeries]
    metadata: SessionMetadata
    recovery: Recovery
    rejected: dict[str, Rejected] = field(default_factory=dict)   # topic -> messages left out (only topics with any)
    problems: tuple[str, ...] = ()        # what is wrong with the file's metadata or structure, one line each
    plant_report: Any = None              # plant_sim.plant_report.PlantReport the plant published, if usable
    plant_report_problem: str | None = NO_PLANT_REPORT   # why plant_report is None (None when it is not)

    def __getitem__(self, topic: str) -> TopicSeries:
        try:
            return self.topics[topic]
        except KeyError:
            raise KeyError(f'{self.path}: no topic {topic!r}; recorded: {sorted(self.topics)}') from None

    @property
    def joint_states(self) -> JointStates:
        return self[interface.JOINT_STATES_TOPIC]

    @property
    def commands(self) -> Float64Arrays:
        return self[interface.COMMANDS_TOPIC]

    @property
    def clock(self) -> ClockSeries:
        return self[interface.CLOCK_TOPIC]

    @property
    def diagnostics(self) -> dict[str, TopicSeries]:
        """The controller's topics under /ninode_controller/ other than its commands."""
        return {name: series for name, series in self.topics.items()
                if name.startswith(ms.CONTROLLER_NAMESPACE) and name != interface.COMMANDS_TOPIC}

    def rejected_count(self, topics=None) -> int:
        """Messages left out, over `topics` (default: all)."""
        return sum(r.count for t, r in self.rejected.items() if topics is None or t in topics)


def describe_rejected(rejected: dict[str, Rejected], topics=None) -> str | None:
    """One line: how many messages were left out per topic and the first reason of each (None if none)."""
    parts = [f'{topic} {r.count} ({r.reasons[0] if r.reasons else "no reason"})'
             for topic, r in sorted(rejected.items()) if topics is None or topic in topics]
    if not parts:
        return None
    total = sum(r.count for t, r in rejected.items() if topics is None or t in topics)
    return clip(f'{total} messages inconsistent with the session were skipped: ' + '; '.join(parts), 600)


# ------------------------------------------------------------------------------------------------ file walking
@dataclass
class _Scan:
    """Everything collected while walking the file."""

    buffer: bytearray = field(default_factory=bytearray)        # message records (chunk contents), joined
    positions: array.array = field(default_factory=lambda: array.array('q'))   # offset of each message record
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    statistics: Statistics | None = None
    profile: str = ''
    library: str = ''
    chunks: int = 0
    footer: bool = False
    bytes_read: int = 0
    problem: str = ''
    problems: list = field(default_factory=list)
    max_bytes: int = MAX_DECOMPRESSED_BYTES

    def note(self, problem: str) -> None:
        if len(self.problems) < 50 and problem not in self.problems:
            self.problems.append(clip(problem, 400))


def _record_stream(body) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _parse_small_record(scan: _Scan, opcode: int, body, where: str, schemas: dict, channels: dict) -> None:
    """Schema, channel, metadata, statistics, header: parsed with mcap's record classes. A malformed body (its
    framing is intact, so reading goes on) or a record contradicting an earlier one of the same id is noted."""
    try:
        if opcode == OP_SCHEMA:
            schema = Schema.read(_record_stream(body))
            _define(scan, schemas, schema.id, schema, f'schema id {schema.id}')
        elif opcode == OP_CHANNEL:
            channel = Channel.read(_record_stream(body))
            _define(scan, channels, channel.id, channel, f'channel id {channel.id}')
        elif opcode == OP_METADATA:
            record = Metadata.read(_record_stream(body))
            _define(scan, scan.metadata, record.name, dict(record.metadata), f'metadata record {clip(record.name)!r}')
        elif opcode == OP_STATISTICS:
            scan.statistics = Statistics.read(_record_stream(body))
        elif opcode == OP_HEADER:
            stream = _record_stream(body)
            scan.profile = stream.read_prefixed_string()
            scan.library = stream.read_prefixed_string()
    except Exception as e:  # a malformed record body (EndOfFile, struct.error, UnicodeDecodeError, ...)
        scan.note(f'malformed record (opcode 0x{opcode:02x}) {where} skipped: {clip(repr(e), 120)}')


def _define(scan: _Scan, table: dict, key, value, what: str) -> None:
    """The first definition of an id counts; an identical repeat (the summary section) is fine, another is noted."""
    if key not in table:
        table[key] = value
    elif table[key] != value:
        scan.note(f'{what} is defined twice with different contents; the first definition is used')


def _read_bounded(reader, size: int) -> bytearray:
    """Up to size + 1 bytes from a decompressing reader, in pieces (never more memory than the output, no copy)."""
    out = bytearray()
    while len(out) <= size:
        piece = reader.read(min(_READ_PIECE, size + 1 - len(out)))
        if not piece:
            break
        out += piece
    return out


def _chunk_records(body: bytes, budget: int):
    """The uncompressed records of a chunk record, size-capped and CRC-checked."""
    if len(body) < _CHUNK_FIELDS.size + 4:
        raise _Damaged('chunk record too short')
    _, _, uncompressed_size, crc = _CHUNK_FIELDS.unpack_from(body, 0)
    if uncompressed_size > budget:
        raise _Damaged(f'chunk claims {uncompressed_size} bytes uncompressed, past the reader\'s limit of '
                       f'{MAX_DECOMPRESSED_BYTES} bytes of messages per file')
    pos = _CHUNK_FIELDS.size
    (name_length,) = struct.unpack_from('<I', body, pos)
    pos += 4
    if pos + name_length + 8 > len(body):
        raise _Damaged('chunk record too short')
    compression = body[pos: pos + name_length].decode('utf-8', 'replace')
    pos += name_length
    (data_length,) = struct.unpack_from('<Q', body, pos)
    pos += 8
    if pos + data_length > len(body):
        raise _Damaged('chunk data runs past its record')
    data = body[pos: pos + data_length]
    try:
        if compression == 'zstd':
            records = _read_bounded(zstandard.ZstdDecompressor().stream_reader(data), uncompressed_size)
        elif compression == 'lz4':
            records = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=uncompressed_size + 1)
        elif compression == '':
            records = data
        else:
            raise _Damaged(f'unknown chunk compression {clip(compression, 40)!r}')
    except _Damaged:
        raise
    except Exception as e:
        raise _Damaged(f'chunk does not decompress ({compression}): {clip(str(e), 120)}') from None
    if len(records) != uncompressed_size:
        size = f'more than {uncompressed_size}' if len(records) > uncompressed_size else len(records)
        raise _Damaged(f'chunk decompresses to {size} bytes, its record says {uncompressed_size}')
    if crc and zlib.crc32(records) != crc:
        raise _Damaged('chunk CRC mismatch')
    return records


def _add_block(scan: _Scan, records: bytes, where: str) -> None:
    """Walk the records of a chunk (or one top-level message record): note messages, parse schemas/channels.
    The block is taken whole or not at all."""
    unpack = _RECORD_HEADER.unpack_from
    base = len(scan.buffer)
    found = array.array('q')
    schemas, channels = dict(scan.schemas), dict(scan.channels)
    pos, end = 0, len(records)
    while pos < end:
        if pos + 9 > end:
            raise _Damaged(f'a record inside the chunk {where} runs past its end')
        opcode, length = unpack(records, pos)
        if pos + 9 + length > end:
            raise _Damaged(f'a record inside the chunk {where} runs past its end')
        if opcode == OP_MESSAGE:
            if length < _MESSAGE_FIELDS:
                raise _Damaged(f'a message record {where} is shorter than its fixed fields')
            found.append(base + pos)
        elif opcode in (OP_SCHEMA, OP_CHANNEL):
            _parse_small_record(scan, opcode, records[pos + 9: pos + 9 + length], where, schemas, channels)
        else:
            raise _Damaged(f'record opcode 0x{opcode:02x} is not allowed inside a chunk ({where})')
        pos += 9 + length
    scan.schemas, scan.channels = schemas, channels
    scan.positions.extend(found)
    scan.buffer += records


def _check_crc(f, start: int, stop: int, expected: int, what: str, scan: _Scan) -> None:
    """Note a mismatch between bytes [start, stop) of the file and their recorded CRC-32 (0: none recorded). A closed
    file whose metadata records or summary were damaged is caught here: neither record has a CRC of its own."""
    if not expected or not 0 <= start <= stop:
        return
    f.seek(start)
    crc, left = 0, stop - start
    while left > 0:
        block = f.read(min(left, 1 << 20))
        if not block:
            break
        crc, left = zlib.crc32(block, crc), left - len(block)
    if left or crc != expected:
        scan.note(f'the {what} does not match its CRC (the file was damaged after it was closed)')


def _walk(f, size: int, scan: _Scan) -> None:
    """Walk the top-level records after the magic until the footer, the end of the data or a damaged record."""
    pos = len(MAGIC)
    scan.bytes_read = pos
    while pos < size:
        if pos + 9 > size:
            raise _Damaged(f'file ends inside a record header at byte {pos}')
        f.seek(pos)
        opcode, length = _RECORD_HEADER.unpack(f.read(9))
        end = pos + 9 + length
        if end > size:
            raise _Damaged(f'file ends inside a record (opcode 0x{opcode:02x}, {length} bytes at byte {pos})')
        where = f'at byte {pos}'
        if opcode == OP_CHUNK:
            if length > scan.max_bytes - len(scan.buffer) + 1024:
                raise _Damaged(f'chunk record of {length} bytes {where} is past the reader\'s limit of '
                               f'{scan.max_bytes} bytes of messages per file')
            _add_block(scan, _chunk_records(f.read(length), scan.max_bytes - len(scan.buffer)), where)
            scan.chunks += 1
        elif opcode == OP_MESSAGE:
            if length > scan.max_bytes - len(scan.buffer):
                raise _Damaged(f'message record of {length} bytes {where} is past the reader\'s limit')
            f.seek(pos)
            _add_block(scan, f.read(9 + length), where)
        elif opcode in _SMALL_RECORDS:
            if length > MAX_METADATA_RECORD_BYTES:
                scan.note(f'record (opcode 0x{opcode:02x}) of {length} bytes {where} skipped: larger than '
                          f'{MAX_METADATA_RECORD_BYTES} bytes')
            else:
                _parse_small_record(scan, opcode, f.read(length), where, scan.schemas, scan.channels)
        scan.bytes_read = end
        if opcode == OP_DATA_END and length >= 4:
            _check_crc(f, 0, pos, _CRC.unpack(f.read(4))[0], 'data section', scan)
        if opcode == OP_FOOTER and length >= 20:
            summary_start, _, summary_crc = _FOOTER_FIELDS.unpack(f.read(20))
            if summary_start:
                _check_crc(f, summary_start, pos + 9 + 16, summary_crc, 'summary section', scan)
        if opcode == OP_FOOTER:
            f.seek(end)
            scan.footer = f.read(len(MAGIC)) == MAGIC
            if not scan.footer:
                raise _Damaged('footer not followed by the closing magic')
            scan.bytes_read = end + len(MAGIC)
            return
        pos = end
    raise _Damaged('file ends before the footer (recording not closed)')


def _scan_file(path: Path, max_bytes: int) -> tuple[_Scan, Recovery]:
    """Walk the file (SessionFileError if it cannot be read at all); warns when it is incomplete."""
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SessionFileError(f'{clip(str(path))}: no such file') from None
    except (OSError, ValueError) as e:
        raise SessionFileError(f'{clip(str(path))}: cannot read ({clip(getattr(e, "strerror", None) or str(e))})') \
            from None
    if stat.S_ISDIR(info.st_mode):
        raise SessionFileError(f'{clip(str(path))}: is a directory, not a session file')
    if not stat.S_ISREG(info.st_mode):
        raise SessionFileError(f'{clip(str(path))}: not a regular file')
    scan = _Scan(max_bytes=max_bytes)
    try:
        with open(path, 'rb') as f:
            head = f.read(len(MAGIC))
            if head != MAGIC:
                what = 'empty (0 bytes)' if not head else f'it does not start with the MCAP magic bytes; first ' \
                                                         f'bytes {head!r}'
                raise SessionFileError(f'{clip(str(path))}: not an MCAP file ({what})')
            try:
                _walk(f, info.st_size, scan)
            except _Damaged as e:
                scan.problem = str(e)
            except MemoryError:
                scan.problem = 'not enough memory to read further'
    except OSError as e:
        raise SessionFileError(f'{clip(str(path))}: cannot read ({e.strerror})') from None
    recovery = Recovery(complete=scan.footer and not scan.problem, messages=len(scan.positions), chunks=scan.chunks,
                        bytes_read=scan.bytes_read, file_size=info.st_size, problem=scan.problem)
    if not recovery.complete:
        warnings.warn(f'{path}: incomplete session file ({scan.problem}); recovered {recovery.messages} messages in '
                      f'{recovery.chunks} chunks, read {recovery.bytes_read} of {recovery.file_size} bytes',
                      stacklevel=3)
    elif scan.statistics is not None and scan.statistics.message_count != recovery.messages:
        scan.note(f'the summary counts {scan.statistics.message_count} messages but the data section holds '
                  f'{recovery.messages}')
    return scan, recovery


# ------------------------------------------------------------------------------------------------ decoding
@dataclass(frozen=True)
class _Columns:
    """The message records of a scan as columns (one row per message, file order)."""

    buffer: np.ndarray
    channel_id: np.ndarray
    sequence: np.ndarray
    log_time: np.ndarray       # uint64 as recorded
    publish_time: np.ndarray
    offsets: np.ndarray        # of each message's data in buffer
    lengths: np.ndarray


def _message_columns(scan: _Scan) -> _Columns:
    scan.buffer += bytes(_MESSAGE_PREFIX)
    buffer = np.frombuffer(scan.buffer, np.uint8)
    positions = np.frombuffer(scan.positions, np.int64) if len(scan.positions) else np.zeros(0, np.int64)
    prefix = np.lib.stride_tricks.sliding_window_view(buffer, _MESSAGE_PREFIX)[positions]
    length = np.ascontiguousarray(prefix[:, 1:9]).view('<u8')[:, 0]
    return _Columns(buffer=buffer, channel_id=np.ascontiguousarray(prefix[:, 9:11]).view('<u2')[:, 0],
                    sequence=np.ascontiguousarray(prefix[:, 11:15]).view('<u4')[:, 0],
                    log_time=np.ascontiguousarray(prefix[:, 15:23]).view('<u8')[:, 0],
                    publish_time=np.ascontiguousarray(prefix[:, 23:31]).view('<u8')[:, 0],
                    offsets=positions + _MESSAGE_PREFIX, lengths=(length - _MESSAGE_FIELDS).astype(np.int64))


def _channel_rows(scan: _Scan, columns: _Columns):
    """(channel, rows) of each defined channel whose topic it is first to define, and rejected (topic -> Rejected)
    for messages on undefined channels or on a second channel of a topic."""
    order = np.argsort(columns.channel_id, kind='stable')
    ids, starts = np.unique(columns.channel_id[order], return_index=True)
    bounds = list(starts) + [len(order)]
    rows = {int(cid): order[bounds[k]: bounds[k + 1]] for k, cid in enumerate(ids)}
    owner = {}
    for cid, channel in scan.channels.items():
        owner.setdefault(channel.topic, cid)
    selected, rejected = [], {}
    for cid, index in rows.items():
        channel = scan.channels.get(cid)
        if channel is None:
            scan.note(f'{len(index)} messages on channel id {cid}, which no channel record defines')
            rejected[f'(channel {cid})'] = Rejected(len(index), (f'no channel record defines channel id {cid}',))
        elif owner[channel.topic] != cid:
            scan.note(f'topic {clip(channel.topic)} has a second channel (id {cid})')
            rejected[channel.topic] = Rejected(len(index), (f'{len(index)} messages on a second channel (id {cid}) '
                                                            'for the topic',))
        else:
            selected.append((channel, index))
    for cid, channel in scan.channels.items():       # channels without messages: empty series of the right kind
        if owner[channel.topic] == cid and cid not in rows:
            selected.append((channel, np.zeros(0, np.int64)))
    return selected, rejected


def _normalised_type(name: str) -> str:
    try:
        return str(ms.TypeName.parse(name))
    except ms.MessageDefinitionError:
        return name


# shape field names, for the reasons of rejected messages
_JOINT_STATE_FIELDS = ('frame_id', 'joint names', 'position/velocity/effort lengths')
_MULTI_ARRAY_FIELDS = ('layout dims', 'layout data_offset', 'data length')


def _shape_difference(fields, shape, reference) -> str:
    """'<field> X where the session's messages have Y' for the fields in which `shape` differs from `reference`."""
    parts = [f'{name} {clip(repr(a), 80)} where the session\'s messages have {clip(repr(b), 80)}'
             for name, a, b in zip(fields, shape, reference) if a != b]
    return '; '.join(parts)


def _choose(split: cdr.Split, allowed, foreign_reason, fields) -> tuple[cdr.Group | None, Rejected | None]:
    """The session's group (the largest allowed shape, the earliest on a tie) and what is rejected besides it."""
    candidates = [g for g in split.groups if allowed(g.shape)]
    chosen = max(candidates, key=lambda g: (len(g.indices), -int(g.indices[0])), default=None)
    reasons = list(split.reasons)
    count = len(split.malformed)
    for g in split.groups:
        if g is chosen:
            continue
        count += len(g.indices)
        why = foreign_reason(g.shape) if not allowed(g.shape) else _shape_difference(fields, g.shape, chosen.shape)
        more = f' (and {len(g.indices) - 1} more like it)' if len(g.indices) > 1 else ''
        reasons.append((int(g.indices[0]), f'message {int(g.indices[0])}{more}: {why}'))
    if not count:
        return chosen, None
    # the decoder's reasons first (malformed messages, too many layouts), then the other shapes in message order
    return chosen, Rejected(count, tuple(clip(r, 300) for _, r in reasons[:MAX_REASONS]))


def _decode_topic(channel: Channel, schema: Schema | None, payloads: cdr.Payloads, times, session_id: str | None):
    """(TopicSeries of the accepted messages, Rejected or None)."""
    log_time, publish_time, sequence = times
    type_name = _normalised_type(schema.name) if schema is not None else ''
    fast = channel.message_encoding == ms.MESSAGE_ENCODING and schema is not None

    def common(rows):
        return dict(topic=channel.topic, type=type_name, log_time=log_time[rows], publish_time=publish_time[rows],
                    sequence=sequence[rows], channel_metadata=dict(channel.metadata))

    if fast and type_name == 'sensor_msgs/msg/JointState':
        split = cdr.split_joint_states(payloads)
        group, rejected = _choose(split, lambda shape: session_id is None or shape[0] == session_id,
                                  lambda shape: f'frame_id {clip(shape[0], 80)!r} is not the session id '
                                                f'{session_id!r}', _JOINT_STATE_FIELDS)
        if group is None:
            empty = np.zeros((0, 0))
            return JointStates(**common(np.zeros(0, np.int64)), stamp_ns=np.zeros(0, np.int64), t=np.zeros(0),
                               frame_id='', names=(), positions=empty, velocities=empty.copy(),
                               efforts=empty.copy()), rejected
        v = group.values
        frame_id, names, _ = group.shape
        return JointStates(**common(group.indices),
                           stamp_ns=v['stamp_sec'].astype(np.int64) * 1_000_000_000 + v['stamp_nanosec'],
                           t=v['stamp_sec'] + v['stamp_nanosec'] * 1e-9, frame_id=frame_id, names=names,
                           positions=v['position'], velocities=v['velocity'], efforts=v['effort']), rejected
    if fast and type_name == 'std_msgs/msg/Float64MultiArray':
        split = cdr.split_float64_multi_arrays(payloads)

        def allowed(shape):
            return session_id is None or (bool(shape[0]) and shape[0][0][0] == session_id)

        def foreign(shape):
            if not shape[0]:
                return f'no layout label, the session\'s messages carry the session id {session_id!r}'
            return f'first layout label {clip(shape[0][0][0], 80)!r} is not the session id {session_id!r}'

        group, rejected = _choose(split, allowed, foreign, _MULTI_ARRAY_FIELDS)
        if group is None:
            return Float64Arrays(**common(np.zeros(0, np.int64)), data=np.zeros((0, 0)), dims=(), data_offset=0), \
                rejected
        return Float64Arrays(**common(group.indices), data=group.values['data'], dims=group.shape[0],
                             data_offset=group.shape[1]), rejected
    if fast and type_name in ('std_msgs/msg/Float64', 'rosgraph_msgs/msg/Clock'):
        clock = type_name == 'rosgraph_msgs/msg/Clock'
        split = cdr.split_clock(payloads) if clock else cdr.split_float64(payloads)
        group, rejected = _choose(split, lambda shape: True, lambda shape: '', ())
        rows = group.indices if group is not None else np.zeros(0, np.int64)
        if not clock:
            return Float64Series(**common(rows), data=group.values['data'] if group else np.zeros(0)), rejected
        sec = group.values['sec'] if group else np.zeros(0, np.int32)
        nanosec = group.values['nanosec'] if group else np.zeros(0, np.uint32)
        return ClockSeries(**common(rows), stamp_ns=sec.astype(np.int64) * 1_000_000_000 + nanosec,
                           t=sec + nanosec * 1e-9), rejected
    messages, rows, rejected = _decode_generic(channel, schema, payloads)
    return MessageList(**common(rows), messages=messages), rejected


def _decode_generic(channel: Channel, schema: Schema | None, payloads: cdr.Payloads):
    """(messages, their rows, Rejected or None) with mcap_ros2's decoder."""
    n = len(payloads)
    if n == 0:
        return [], np.zeros(0, np.int64), None
    try:
        decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
        problem = None if decoder is not None else (
            f'no decoder for message encoding {clip(channel.message_encoding, 40)!r} with schema encoding '
            f'{clip(schema.encoding if schema else None, 40)!r}')
    except Exception as e:
        decoder, problem = None, f'schema not understood ({clip(str(e), 120)})'
    if decoder is None:
        return [], np.zeros(0, np.int64), Rejected(n, (f'all {n} messages: {problem}',))
    messages, rows, reasons, bad = [], [], [], 0
    for i in range(n):
        try:
            messages.append(decoder(payloads.message(i)))
            rows.append(i)
        except Exception as e:
            bad += 1
            if len(reasons) < MAX_REASONS:
                reasons.append(f'message {i}: does not decode ({clip(str(e), 120)})')
    return messages, np.asarray(rows, np.int64), Rejected(bad, tuple(reasons)) if bad else None


def _topics(scan: _Scan, session_id: str | None) -> tuple[dict[str, TopicSeries], dict[str, Rejected]]:
    columns = _message_columns(scan)
    selected, rejected = _channel_rows(scan, columns)
    topics = {}
    for channel, index in selected:
        schema = scan.schemas.get(channel.schema_id)
        payloads = cdr.Payloads(columns.buffer, columns.offsets[index], columns.lengths[index])
        times = (columns.log_time[index].astype(np.int64), columns.publish_time[index].astype(np.int64),
                 columns.sequence[index])
        series, topic_rejected = _decode_topic(channel, schema, payloads, times, session_id)
        topics[channel.topic] = series
        if topic_rejected is not None:
            earlier = rejected.get(channel.topic)
            if earlier is not None:
                topic_rejected = Rejected(earlier.count + topic_rejected.count,
                                          (earlier.reasons + topic_rejected.reasons)[:MAX_REASONS])
            rejected[channel.topic] = topic_rejected
    return dict(sorted(topics.items())), rejected


# ------------------------------------------------------------------------------------------------ metadata
class _NoAliasLoader(yaml.SafeLoader):
    """YAML without anchors/aliases: a recording's metadata never needs them, and they make 'billion laughs'."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            raise yaml.YAMLError('YAML aliases are not accepted in session metadata')
        return super().compose_node(parent, index)


def safe_yaml(text: str, limit: int = MAX_METADATA_YAML_CHARS):
    """yaml.safe_load without aliases, size-capped; ValueError (one line) for anything unusable."""
    if len(text) > limit:
        raise ValueError(f'{len(text)} characters, more than {limit}')
    try:
        return yaml.load(text, Loader=_NoAliasLoader)
    except (yaml.YAMLError, RecursionError) as e:
        raise ValueError(f'not YAML ({clip(str(e).splitlines()[0] if str(e) else type(e).__name__, 120)})') \
            from None


def _json_value(custom: dict, key: str, problems: list):
    """(the JSON value of custom_data[key], None), or (None, the problem, also noted in `problems`) when it is
    unusable; (None, None) when absent."""
    if key not in custom:
        return None, None
    text = custom[key]
    if len(text) > MAX_METADATA_JSON_CHARS:
        problem = f'{key}: {len(text)} characters, more than the {MAX_METADATA_JSON_CHARS} read'
    else:
        try:
            return json.loads(text), None
        except (ValueError, RecursionError) as e:
            problem = f'{key} is not valid JSON ({clip(str(e) or type(e).__name__, 100)})'
    problems.append(problem + '; ignored')
    return None, problem


_INTEGER = re.compile(r'-?[0-9]{1,19}')


def _integer(custom: dict, key: str, problems: list) -> int | None:
    value = custom.get(key)
    if value is None:
        return None
    if _INTEGER.fullmatch(value) is None:
        problems.append(f'{key} = {clip(value, 60)!r} is not an integer; ignored')
        return None
    return int(value)


def _checked_plant(description, recorded_hash, problems: list) -> tuple[dict | None, str | None]:
    """(plant dict, None) when the recorded description validates, else (None, the problem)."""
    if description is None:
        return None, None
    masses = description.get('masses') if isinstance(description, dict) else None
    if isinstance(masses, list) and len(masses) > MAX_PLANT_MASSES:
        problem = f'{ms.KEY_PLANT_DESCRIPTION}: {len(masses)} masses, more than the {MAX_PLANT_MASSES} accepted'
    else:
        try:
            chain = plant_from_dict(description)
        except (PlantDescriptionError, RecursionError) as e:
            problem = f'{ms.KEY_PLANT_DESCRIPTION} is not a valid plant: {clip(str(e), 200)}'
        else:
            if recorded_hash is not None and recorded_hash != chain.content_hash():
                problems.append(f'{ms.KEY_PLANT_HASH} = {clip(recorded_hash, 70)} does not match the recorded plant '
                                f'description (hash {chain.content_hash()[:12]})')
            return description, None
    problems.append(problem)
    return None, problem


def _metadata(scan: _Scan) -> SessionMetadata:
    problems: list[str] = []
    rosbag2 = None
    if ms.ROSBAG2_METADATA_RECORD in scan.metadata:
        text = scan.metadata[ms.ROSBAG2_METADATA_RECORD].get('serialized_metadata', '')
        try:
            rosbag2 = safe_yaml(text)
        except ValueError as e:
            problems.append(f'rosbag2 serialized_metadata: {e}; ignored')
        if rosbag2 is not None and not isinstance(rosbag2, dict):
            problems.append(f'rosbag2 serialized_metadata is a {type(rosbag2).__name__}, not a mapping; ignored')
            rosbag2 = None
    opening = scan.metadata.get(ms.SESSION_METADATA_RECORD)
    custom = dict(opening or {})
    closing = rosbag2.get('custom_data') if rosbag2 is not None else None
    if isinstance(closing, dict):
        differ, only_closing = [], []
        for key, value in closing.items():
            if not isinstance(key, str) or not isinstance(value, str):
                problems.append(f'rosbag2 custom_data entry {clip(key, 60)!r} is not str -> str; ignored')
                continue
            if opening is not None and key not in opening and key not in ms.CLOSING_ONLY_KEYS:
                only_closing.append(key)
                continue
            if key in custom and custom[key] != value:
                differ.append(key)
            custom[key] = value
        if differ:
            problems.append(f'custom_data {clip(sorted(differ), 200)} differ between the {ms.SESSION_METADATA_RECORD} '
                            'record and the rosbag2 record (the rosbag2 values are used)')
        if only_closing:
            problems.append(f'custom_data {clip(sorted(only_closing), 200)} only in the rosbag2 record, not in the '
                            f'{ms.SESSION_METADATA_RECORD} record written at the start; ignored')
        only_opening = sorted(key for key in (opening or {}) if key not in closing)
        if only_opening:
            problems.append(f'custom_data {clip(only_opening, 200)} only in the {ms.SESSION_METADATA_RECORD} record, '
                            'missing from the rosbag2 record written at the close')
    elif closing is not None:
        problems.append('rosbag2 custom_data is not a mapping; ignored')
    description, plant_problem = _json_value(custom, ms.KEY_PLANT_DESCRIPTION, problems)
    if plant_problem is None:
        plant, plant_problem = _checked_plant(description, custom.get(ms.KEY_PLANT_HASH), problems)
    else:
        plant = None
    certificate, _ = _json_value(custom, ms.KEY_CONTROLLER_CERTIFICATE, problems)
    controller_metadata, _ = _json_value(custom, ms.KEY_CONTROLLER_METADATA, problems)
    session_id = custom.get(ms.KEY_SESSION_ID) or None        # '' = no session id
    if session_id is not None and len(session_id) > MAX_SESSION_ID_CHARS:
        problems.append(f'{ms.KEY_SESSION_ID}: {len(session_id)} characters, more than {MAX_SESSION_ID_CHARS}; ignored')
        session_id = None
    metadata = SessionMetadata(
        custom_data=custom, rosbag2=rosbag2, profile=scan.profile, library=scan.library,
        start_ns=_integer(custom, ms.KEY_START_NS, problems), end_ns=_integer(custom, ms.KEY_END_NS, problems),
        plant=plant, plant_content_hash=custom.get(ms.KEY_PLANT_HASH), plant_params_yaml=custom.get(ms.KEY_PLANT_YAML),
        controller_params_file=custom.get(ms.KEY_CONTROLLER_FILE),
        controller_sha256=custom.get(ms.KEY_CONTROLLER_SHA256), controller_certificate=certificate,
        controller_metadata=controller_metadata, controller_content_hash=custom.get(ms.KEY_CONTROLLER_HASH),
        package_version=custom.get(ms.KEY_PACKAGE_VERSION), session_id=session_id, plant_problem=plant_problem)
    for problem in problems:
        scan.note(problem)
    return metadata


def _check_counts(scan: _Scan, recovery: Recovery, metadata: SessionMetadata, columns_count: dict) -> None:
    """A closed file's rosbag2 record counts every topic's messages: they must be what the data section holds."""
    if not recovery.complete or metadata.rosbag2 is None:
        return
    entries = metadata.rosbag2.get('topics_with_message_count')
    if not isinstance(entries, list):
        return
    for entry in entries:
        try:
            name, count = entry['topic_metadata']['name'], entry['message_count']
        except (TypeError, KeyError):
            scan.note('rosbag2 topics_with_message_count has a malformed entry')
            return
        if isinstance(count, int) and columns_count.get(name, 0) != count:
            scan.note(f'the rosbag2 record counts {count} messages on {clip(name, 80)}, the data section holds '
                      f'{columns_count.get(name, 0)}')


# ------------------------------------------------------------------------------------------------ the plant report
def parse_plant_report(text):
    """A recorded plant report (PlantReport), checked by plant_sim.plant_report (size, JSON, at most 1000 masses
    before any eigenproblem, numbers recomputed); PlantReportError with a one-line reason otherwise."""
    return PlantReport.from_json(text)


def _plant_report(topics: dict, rejected: dict):
    """(PlantReport or None, problem or None) from the recorded /plant/description messages."""
    series = topics.get(PLANT_REPORT_TOPIC)
    if series is None or len(series) == 0:
        if PLANT_REPORT_TOPIC in rejected:
            return None, f'the plant report did not decode ({rejected[PLANT_REPORT_TOPIC].reasons[0]})'
        return None, NO_PLANT_REPORT
    if not isinstance(series, MessageList) or series.type != 'std_msgs/msg/String':
        return None, f'{PLANT_REPORT_TOPIC} was recorded as {clip(series.type, 60)!r}, not std_msgs/msg/String'
    texts = []
    for message in series.messages:
        text = getattr(message, 'data', None)
        if text not in texts:
            texts.append(text)
    reports = []
    for text in texts[:8]:
        try:
            reports.append(parse_plant_report(text))
        except PlantReportError as e:
            return None, f'malformed plant report: {clip(str(e), 300)}'
    if len(texts) > 1:
        hashes = sorted({r.content_hash[:12] for r in reports})
        if len(hashes) > 1 or len(texts) > len(reports):
            return reports[0], f'the plant published {len(texts)} different reports (chains {hashes})'
    return reports[0], None


# ------------------------------------------------------------------------------------------------ entry points
def read_session(path, *, max_decompressed_bytes: int = MAX_DECOMPRESSED_BYTES) -> Session:
    """Read a session file; see the module docstring for what is guaranteed. Warns when the file is incomplete."""
    path = Path(path)
    scan, recovery = _scan_file(path, max_decompressed_bytes)
    metadata = _metadata(scan)
    topics, rejected = _topics(scan, metadata.session_id)
    _check_counts(scan, recovery, metadata, {t: len(s) + (rejected[t].count if t in rejected else 0)
                                             for t, s in topics.items()})
    report, report_problem = _plant_report(topics, rejected)
    states = topics.get(interface.JOINT_STATES_TOPIC)
    session_id = metadata.session_id or (states.frame_id if isinstance(states, JointStates) and len(states) else '')
    if report is not None and session_id and report.session_id and report.session_id != session_id:
        report_problem = (f'the plant report belongs to session {clip(report.session_id, 80)!r}, the recording is '
                          f'session {clip(session_id, 80)!r}')
    return Session(path=path, topics=topics, metadata=metadata, recovery=recovery, rejected=rejected,
                   problems=tuple(scan.problems), plant_report=report, plant_report_problem=report_problem)


@dataclass(frozen=True)
class RawMessages:
    """The messages of a file as their recorded bytes, in file order: `messages` = (log_time ns, topic, data);
    `topics` = topic -> (type name, channel metadata). Messages on an undefined channel or a second channel of a
    topic are left out and counted in `skipped`."""

    path: Path
    topics: dict[str, tuple[str, dict]]
    messages: list[tuple[int, str, bytes]]
    recovery: Recovery
    problems: tuple[str, ...]
    skipped: int


def read_raw_messages(path, *, max_decompressed_bytes: int = MAX_DECOMPRESSED_BYTES) -> RawMessages:
    """The recorded bytes of every message (for republishing), with the same reading and limits as read_session."""
    path = Path(path)
    scan, recovery = _scan_file(path, max_decompressed_bytes)
    columns = _message_columns(scan)
    selected, rejected = _channel_rows(scan, columns)
    topics, topic_of = {}, np.full(len(columns.channel_id), -1, np.int64)
    names = []
    for channel, index in selected:
        schema = scan.schemas.get(channel.schema_id)
        topics[channel.topic] = (schema.name if schema is not None else '', dict(channel.metadata))
        topic_of[index] = len(names)
        names.append(channel.topic)
    keep = np.flatnonzero(topic_of >= 0)
    buffer, offsets, lengths = columns.buffer, columns.offsets, columns.lengths
    messages = [(int(columns.log_time[i]), names[topic_of[i]], buffer[offsets[i]: offsets[i] + lengths[i]].tobytes())
                for i in keep]
    return RawMessages(path=path, topics=topics, messages=messages, recovery=recovery, problems=tuple(scan.problems),
                       skipped=sum(r.count for r in rejected.values()))
