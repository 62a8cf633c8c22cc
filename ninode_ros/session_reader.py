"""Read a recorded session (.mcap) into numpy arrays: `read_session(path) -> Session`.

Guarantees:
* Every message of the file is returned, per topic, in recording order (the order of `sequence`, which is the
  recorder's receive order). The session's own types (sensor_msgs/JointState, std_msgs/Float64MultiArray,
  std_msgs/Float64, rosgraph_msgs/Clock) are decoded by the vectorised numpy decoders of `ninode_ros.cdr`, which
  give exactly what mcap_ros2's generic decoder gives; any other topic is decoded by mcap_ros2 into a list of
  message objects (`MessageList`).
* A file that ends early (recorder killed with -9, download cut short) or whose tail is corrupt is read up to the
  last complete, intact chunk; a `warnings.warn` says how many messages and chunks were recovered and how many
  bytes of the file were read (also in `Session.recovery`). Nothing after a corrupt record is trusted.
* A file that is not MCAP, or whose messages cannot be decoded as their schema says, raises SessionFileError naming
  the file and the problem.

The file is read sequentially (records walked front to back, no summary or index needed), which is what makes
truncated files readable. `mcap.stream_reader.StreamReader` reads the same way, but it builds a Python object per
message and ends a truncated file with an exception from inside a record (EndOfFile, a zstd error) rather than a
position; so the record framing is walked here -- each record's length checked against the bytes present, each
chunk's CRC checked -- which gives the exact byte count read, stops cleanly before the first damaged record, and
leaves message decoding to numpy. mcap's record classes parse the few non-message records.
"""
from __future__ import annotations

import io
import json
import struct
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Metadata, Schema, Statistics

from ninode_ros import cdr
from ninode_ros import mcap_schema as ms

MAGIC = b'\x89MCAP0\r\n'
_RECORD_HEADER = struct.Struct('<BQ')       # opcode, length
_CHUNK_FIELDS = struct.Struct('<QQQI')      # message_start_time, message_end_time, uncompressed_size, crc
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_STATISTICS, OP_METADATA, OP_DATA_END = 0x0B, 0x0C, 0x0F
# A message record: opcode(1) length(8) channel_id(2) sequence(4) log_time(8) publish_time(8) data.
_MESSAGE_PREFIX = 31
_MESSAGE_FIELDS = 22


class SessionFileError(ValueError):
    """A session file that cannot be read: not MCAP, unreadable, or messages that contradict their schema."""


class _Damaged(Exception):
    """Internal: the record at this point of the file is unusable; reading stops before it."""


# ------------------------------------------------------------------------------------------------ result types
@dataclass(frozen=True)
class TopicSeries:
    """One topic's messages in recording order. Times are int64 ns since the epoch (log = receive time)."""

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
class SessionMetadata:
    """What the recorder stored about the session (custom_data) and the rosbag2 bag metadata, parsed."""

    custom_data: dict[str, str]
    rosbag2: dict | None          # BagMetadata (version 9) from the `rosbag2` record; None if the file was not closed
    profile: str
    library: str
    start_ns: int | None
    end_ns: int | None
    plant: dict | None            # ChainDescription fields
    plant_content_hash: str | None
    plant_params_yaml: str | None
    controller_params_file: str | None
    controller_sha256: str | None
    controller_certificate: Any
    controller_metadata: Any
    controller_content_hash: str | None
    package_version: str | None   # ninode_ros version that recorded the session (None: recorded before it was kept)

    def plant_chain(self):
        """The recorded plant as a validated ChainDescription (SessionFileError if the session has none)."""
        from plant_sim.chain import chain_from_dict
        if self.plant is None:
            raise SessionFileError('the session has no plant description (recorder ran without plant_params_file)')
        return chain_from_dict(self.plant)


@dataclass(frozen=True)
class Session:
    path: Path
    topics: dict[str, TopicSeries]
    metadata: SessionMetadata
    recovery: Recovery

    def __getitem__(self, topic: str) -> TopicSeries:
        try:
            return self.topics[topic]
        except KeyError:
            raise KeyError(f'{self.path}: no topic {topic!r}; recorded: {sorted(self.topics)}') from None

    @property
    def joint_states(self) -> JointStates:
        return self[ms.JOINT_STATES_TOPIC]

    @property
    def commands(self) -> Float64Arrays:
        return self[ms.COMMANDS_TOPIC]

    @property
    def clock(self) -> ClockSeries:
        return self[ms.CLOCK_TOPIC]

    @property
    def diagnostics(self) -> dict[str, TopicSeries]:
        """The controller's topics under /ninode_controller/ other than its commands."""
        return {name: series for name, series in self.topics.items()
                if name.startswith(ms.CONTROLLER_NAMESPACE) and name != ms.COMMANDS_TOPIC}


# ------------------------------------------------------------------------------------------------ file walking
@dataclass
class _Scan:
    """Everything collected while walking the file."""

    blocks: list = field(default_factory=list)       # bytes objects holding message records (chunk contents)
    block_size: int = 0
    positions: list = field(default_factory=list)    # offset of each message record in the joined blocks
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


def _record_stream(body) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _parse_small_record(scan: _Scan, opcode: int, body) -> None:
    """Schema, channel, metadata, statistics, header: parsed with mcap's record classes."""
    try:
        if opcode == OP_SCHEMA:
            schema = Schema.read(_record_stream(body))
            scan.schemas[schema.id] = schema
        elif opcode == OP_CHANNEL:
            channel = Channel.read(_record_stream(body))
            scan.channels[channel.id] = channel
        elif opcode == OP_METADATA:
            record = Metadata.read(_record_stream(body))
            scan.metadata[record.name] = record.metadata
        elif opcode == OP_STATISTICS:
            scan.statistics = Statistics.read(_record_stream(body))
        elif opcode == OP_HEADER:
            stream = _record_stream(body)
            scan.profile = stream.read_prefixed_string()
            scan.library = stream.read_prefixed_string()
    except Exception as e:  # a malformed record body (EndOfFile, struct.error, UnicodeDecodeError, ...)
        raise _Damaged(f'malformed record (opcode 0x{opcode:02x}): {e!r}') from None


def _chunk_records(body: memoryview) -> bytes:
    """The uncompressed records of a chunk record, CRC-checked."""
    if len(body) < _CHUNK_FIELDS.size + 4:
        raise _Damaged('chunk record too short')
    _, _, uncompressed_size, crc = _CHUNK_FIELDS.unpack_from(body, 0)
    pos = _CHUNK_FIELDS.size
    (name_length,) = struct.unpack_from('<I', body, pos)
    pos += 4
    compression = bytes(body[pos: pos + name_length]).decode('utf-8', 'replace')
    pos += name_length
    if pos + 8 > len(body):
        raise _Damaged('chunk record too short')
    (data_length,) = struct.unpack_from('<Q', body, pos)
    pos += 8
    if pos + data_length > len(body):
        raise _Damaged('chunk data runs past its record')
    data = body[pos: pos + data_length]
    try:
        if compression == 'zstd':
            import zstandard
            records = zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_size)
        elif compression == 'lz4':
            import lz4.frame
            records = lz4.frame.decompress(bytes(data))
        elif compression == '':
            records = bytes(data)
        else:
            raise _Damaged(f'unknown chunk compression {compression!r}')
    except _Damaged:
        raise
    except Exception as e:
        raise _Damaged(f'chunk does not decompress ({compression}): {e}') from None
    if len(records) != uncompressed_size:
        raise _Damaged(f'chunk decompressed to {len(records)} bytes, its record says {uncompressed_size}')
    if crc and zlib.crc32(records) != crc:
        raise _Damaged('chunk CRC mismatch')
    return records


def _add_block(scan: _Scan, records: bytes) -> None:
    """Walk the records of a chunk (or one top-level message record): note messages, parse schemas/channels."""
    base = scan.block_size
    unpack = _RECORD_HEADER.unpack_from
    append = scan.positions.append
    pos, end = 0, len(records)
    n_before = len(scan.positions)
    try:
        while pos < end:
            opcode, length = unpack(records, pos)
            if opcode == OP_MESSAGE:
                append(base + pos)
            elif opcode in (OP_SCHEMA, OP_CHANNEL):
                _parse_small_record(scan, opcode, records[pos + 9: pos + 9 + length])
            pos += 9 + length
    except struct.error:
        pos = end + 1
    if pos != end:
        del scan.positions[n_before:]
        raise _Damaged('a record inside the chunk runs past its end')
    scan.blocks.append(records)
    scan.block_size += end


def _walk(data: memoryview, scan: _Scan) -> None:
    """Walk the top-level records after the magic until the footer, the end of the data or a damaged record."""
    pos, size = len(MAGIC), len(data)
    scan.bytes_read = pos
    while pos < size:
        if pos + 9 > size:
            raise _Damaged(f'file ends inside a record header at byte {pos}')
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        end = pos + 9 + length
        if end > size:
            raise _Damaged(f'file ends inside a record (opcode 0x{opcode:02x}, {length} bytes at byte {pos})')
        body = data[pos + 9: end]
        if opcode == OP_CHUNK:
            _add_block(scan, _chunk_records(body))
            scan.chunks += 1
        elif opcode == OP_MESSAGE:
            _add_block(scan, bytes(data[pos: end]))
        elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_METADATA, OP_STATISTICS, OP_HEADER):
            _parse_small_record(scan, opcode, bytes(body))
        scan.bytes_read = end
        if opcode == OP_FOOTER:
            scan.footer = bytes(data[end: end + len(MAGIC)]) == MAGIC
            if not scan.footer:
                raise _Damaged('footer not followed by the closing magic')
            scan.bytes_read = end + len(MAGIC)
            return
        pos = end
    raise _Damaged('file ends before the footer (recording not closed)')


# ------------------------------------------------------------------------------------------------ decoding
def _message_columns(scan: _Scan):
    """(buffer, channel_id, sequence, log_time, publish_time, data offset, data length) over all messages."""
    buffer = np.frombuffer(b''.join(scan.blocks + [bytes(_MESSAGE_PREFIX)]), np.uint8)
    positions = np.asarray(scan.positions, dtype=np.int64)
    prefix = np.lib.stride_tricks.sliding_window_view(buffer, _MESSAGE_PREFIX)[positions]
    length = np.ascontiguousarray(prefix[:, 1:9]).view('<u8')[:, 0]
    if np.any(length < _MESSAGE_FIELDS):
        raise SessionFileError(f'message record {int(np.argmax(length < _MESSAGE_FIELDS))} is shorter than its '
                               'fixed fields')
    channel_id = np.ascontiguousarray(prefix[:, 9:11]).view('<u2')[:, 0]
    sequence = np.ascontiguousarray(prefix[:, 11:15]).view('<u4')[:, 0]
    log_time = np.ascontiguousarray(prefix[:, 15:23]).view('<u8')[:, 0].astype(np.int64)
    publish_time = np.ascontiguousarray(prefix[:, 23:31]).view('<u8')[:, 0].astype(np.int64)
    return (buffer, channel_id, sequence, log_time, publish_time, positions + _MESSAGE_PREFIX,
            (length - _MESSAGE_FIELDS).astype(np.int64))


def _normalised_type(name: str) -> str:
    try:
        return str(ms.TypeName.parse(name))
    except ms.MessageDefinitionError:
        return name


def _decode_topic(path, channel: Channel, schema: Schema | None, payloads: cdr.Payloads, times) -> TopicSeries:
    log_time, publish_time, sequence = times
    type_name = _normalised_type(schema.name) if schema is not None else ''
    common = dict(topic=channel.topic, type=type_name, log_time=log_time, publish_time=publish_time,
                  sequence=sequence, channel_metadata=dict(channel.metadata))
    fast = channel.message_encoding == ms.MESSAGE_ENCODING and schema is not None
    try:
        if fast and type_name == 'sensor_msgs/msg/JointState':
            c = cdr.decode_joint_states(payloads)
            stamp_ns = c.stamp_sec.astype(np.int64) * 1_000_000_000 + c.stamp_nanosec
            return JointStates(**common, stamp_ns=stamp_ns, t=c.stamp_sec + c.stamp_nanosec * 1e-9,
                               frame_id=c.frame_id, names=c.names, positions=c.position, velocities=c.velocity,
                               efforts=c.effort)
        if fast and type_name == 'std_msgs/msg/Float64MultiArray':
            c = cdr.decode_float64_multi_arrays(payloads)
            return Float64Arrays(**common, data=c.data, dims=c.dims, data_offset=c.data_offset)
        if fast and type_name == 'std_msgs/msg/Float64':
            return Float64Series(**common, data=cdr.decode_float64(payloads))
        if fast and type_name == 'rosgraph_msgs/msg/Clock':
            sec, nanosec = cdr.decode_clock(payloads)
            return ClockSeries(**common, stamp_ns=sec.astype(np.int64) * 1_000_000_000 + nanosec,
                               t=sec + nanosec * 1e-9)
    except cdr.CdrError as e:
        raise SessionFileError(f'{path}: topic {channel.topic} ({type_name}): {e}') from None
    return MessageList(**common, messages=_decode_generic(path, channel, schema, payloads))


def _decode_generic(path, channel: Channel, schema: Schema | None, payloads: cdr.Payloads) -> list:
    from mcap_ros2.decoder import DecoderFactory
    try:
        decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
    except Exception as e:
        raise SessionFileError(f'{path}: topic {channel.topic}: schema not understood ({e})') from None
    if decoder is None:
        raise SessionFileError(f'{path}: topic {channel.topic}: no decoder for message encoding '
                               f'{channel.message_encoding!r} with schema '
                               f'{(schema.encoding if schema else None)!r}')
    messages = []
    for i in range(len(payloads)):
        try:
            messages.append(decoder(payloads.message(i)))
        except Exception as e:
            raise SessionFileError(f'{path}: topic {channel.topic}: message {i} does not decode ({e})') from None
    return messages


def _topics(path, scan: _Scan) -> dict[str, TopicSeries]:
    if not scan.positions:
        columns = None
    else:
        columns = _message_columns(scan)
    topics = {}
    unknown_channels = set()
    if columns is not None:
        buffer, channel_id, sequence, log_time, publish_time, offsets, lengths = columns
        order = np.argsort(channel_id, kind='stable')
        ids, starts = np.unique(channel_id[order], return_index=True)
        bounds = list(starts) + [len(order)]
        for k, cid in enumerate(ids):
            index = order[bounds[k]: bounds[k + 1]]
            channel = scan.channels.get(int(cid))
            if channel is None:
                unknown_channels.add(int(cid))
                continue
            schema = scan.schemas.get(channel.schema_id)
            payloads = cdr.Payloads(buffer, offsets[index], lengths[index])
            topics[channel.topic] = _decode_topic(path, channel, schema, payloads,
                                                  (log_time[index], publish_time[index], sequence[index]))
    if unknown_channels:
        raise SessionFileError(f'{path}: messages on channel ids {sorted(unknown_channels)} that no channel record '
                               'defines')
    # channels without messages: empty series of the right kind
    empty = cdr.Payloads(np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64))
    no_times = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.uint32))
    for channel in scan.channels.values():
        if channel.topic not in topics:
            topics[channel.topic] = _decode_topic(path, channel, scan.schemas.get(channel.schema_id), empty,
                                                  no_times)
    return dict(sorted(topics.items()))


def _json_or_none(custom: dict, key: str):
    return json.loads(custom[key]) if key in custom else None


def _metadata(path, scan: _Scan) -> SessionMetadata:
    rosbag2 = None
    if ms.ROSBAG2_METADATA_RECORD in scan.metadata:
        text = scan.metadata[ms.ROSBAG2_METADATA_RECORD].get('serialized_metadata', '')
        try:
            rosbag2 = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise SessionFileError(f'{path}: rosbag2 serialized_metadata is not YAML ({e})') from None
    custom = dict(scan.metadata.get(ms.SESSION_METADATA_RECORD, {}))
    if isinstance(rosbag2, dict) and isinstance(rosbag2.get('custom_data'), dict):
        custom.update({str(k): str(v) for k, v in rosbag2['custom_data'].items()})
    try:
        plant = _json_or_none(custom, ms.KEY_PLANT_DESCRIPTION)
        certificate = _json_or_none(custom, ms.KEY_CONTROLLER_CERTIFICATE)
        controller_metadata = _json_or_none(custom, ms.KEY_CONTROLLER_METADATA)
    except ValueError as e:
        raise SessionFileError(f'{path}: custom_data holds malformed JSON ({e})') from None

    def integer(key):
        return int(custom[key]) if custom.get(key, '').lstrip('-').isdigit() else None

    return SessionMetadata(
        custom_data=custom, rosbag2=rosbag2, profile=scan.profile, library=scan.library,
        start_ns=integer(ms.KEY_START_NS), end_ns=integer(ms.KEY_END_NS), plant=plant,
        plant_content_hash=custom.get(ms.KEY_PLANT_HASH), plant_params_yaml=custom.get(ms.KEY_PLANT_YAML),
        controller_params_file=custom.get(ms.KEY_CONTROLLER_FILE),
        controller_sha256=custom.get(ms.KEY_CONTROLLER_SHA256), controller_certificate=certificate,
        controller_metadata=controller_metadata, controller_content_hash=custom.get(ms.KEY_CONTROLLER_HASH),
        package_version=custom.get(ms.KEY_PACKAGE_VERSION))


def read_session(path) -> Session:
    """Read a session file; see the module docstring for what is guaranteed. Warns when the file is incomplete."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SessionFileError(f'{path}: cannot read ({e.strerror})') from None
    if data[:len(MAGIC)] != MAGIC:
        raise SessionFileError(f'{path}: not an MCAP file (it does not start with the MCAP magic bytes; '
                               f'first bytes {data[:8]!r})')
    scan = _Scan()
    try:
        _walk(memoryview(data), scan)
    except _Damaged as e:
        scan.problem = str(e)
    recovery = Recovery(complete=scan.footer and not scan.problem, messages=len(scan.positions), chunks=scan.chunks,
                        bytes_read=scan.bytes_read, file_size=len(data), problem=scan.problem)
    if recovery.complete and scan.statistics is not None and scan.statistics.message_count != recovery.messages:
        raise SessionFileError(f'{path}: the summary counts {scan.statistics.message_count} messages but the data '
                               f'section holds {recovery.messages}')
    if not recovery.complete:
        warnings.warn(f'{path}: incomplete session file ({scan.problem}); recovered {recovery.messages} messages in '
                      f'{recovery.chunks} chunks, read {recovery.bytes_read} of {recovery.file_size} bytes',
                      stacklevel=2)
    return Session(path=path, topics=_topics(path, scan), metadata=_metadata(path, scan), recovery=recovery)
