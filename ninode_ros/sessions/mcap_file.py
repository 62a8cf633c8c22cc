"""Writing an MCAP file, chunked and indexed, with one struct pack per message (no ROS, no mcap objects per message).

The session writer's file format layer. It writes what the `mcap` package's Writer (version 1.6.0, the pinned one)
writes with zstd chunks, data CRCs and every index -- the same records in the same order, byte for byte (a test
compares them) -- at a fraction of the CPU per message: the recorder writes six messages per session step at 500 Hz,
and mcap's Writer spent about 5.5 us on each (a Message object, a record builder, a message index object), a fifth
of the recorder's 150 us budget per step; this one spends about 2.3 us (docs/performance.md).

Layout (the MCAP specification): magic, Header, then the data section: Metadata records as they are added, and
chunks. Schemas and channels are written into the chunk in progress when they are registered, so a chunk that is on
disk holds every schema and channel its messages need (a file cut short by kill -9 is readable up to its last
complete chunk). A chunk is a zstd-compressed run of records, written when it exceeds `chunk_size` bytes or on
flush(), followed by one MessageIndex record per channel it holds (log time and offset of every message). finish()
writes DataEnd (CRC-32 of the whole data section), the summary -- every schema and channel again, Statistics, the
chunk and metadata indexes, and a SummaryOffset per group -- and the Footer (CRC-32 of the summary) and magic.
"""
from __future__ import annotations

import struct
import zlib

import zstandard

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT_INDEX, OP_STATISTICS = 0x07, 0x08, 0x0A, 0x0B
OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0C, 0x0D, 0x0E, 0x0F
MESSAGE_HEAD = struct.Struct('<BQHIQQ')        # opcode, record length, channel id, sequence, log time, publish time
MESSAGE_FIELDS = 2 + 4 + 8 + 8                  # the record's bytes before the message data
MAX_U16, MAX_U32 = 0xFFFF, 0xFFFFFFFF


def _string(text: str) -> bytes:
    data = text.encode()
    return struct.pack('<I', len(data)) + data


def _string_map(entries: dict[str, str]) -> bytes:
    body = b''.join(_string(k) + _string(v) for k, v in entries.items())
    return struct.pack('<I', len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack('<BQ', opcode, len(body)) + body


class McapWriter:
    """An MCAP file on an open binary stream: add_schema, add_channel, add_metadata, add_message, flush, finish.

    Guarantees: records are written in call order (a schema or channel before any message that names it);
    flush() ends the chunk in progress, writes it and its message indexes and flushes the stream (it does not fsync);
    finish() writes the summary and footer and leaves the stream open. Ids are 1, 2, ... in registration order.
    """

    def __init__(self, stream, profile: str, library: str, chunk_size: int):
        self._stream = stream
        self._chunk_size = chunk_size
        self._data_crc = 0
        self._schemas: list[bytes] = []          # Schema records, in id order
        self._channels: list[bytes] = []         # Channel records, in id order
        self._metadata_indexes: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self.message_counts: dict[int, int] = {}  # channel id -> messages, in order of each channel's first message
        self.message_count = 0
        self.message_start_time = self.message_end_time = 0
        self._metadata_count = 0
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_start_time = self._chunk_end_time = 0
        self._chunk_index: dict[int, list[int]] = {}   # channel id -> [log time, offset, log time, offset, ...]
        self._write(MAGIC + _record(OP_HEADER, _string(profile) + _string(library)))

    def _write(self, data: bytes) -> None:
        self._data_crc = zlib.crc32(data, self._data_crc)
        self._stream.write(data)

    def _add_to_chunk(self, record: bytes) -> None:
        self._chunk += record
        if len(self._chunk) > self._chunk_size:
            self._end_chunk()

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        record = _record(OP_SCHEMA, struct.pack('<H', schema_id) + _string(name) + _string(encoding)
                         + struct.pack('<I', len(data)) + data)
        self._schemas.append(record)
        self._add_to_chunk(record)
        return schema_id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        channel_id = len(self._channels) + 1
        if channel_id > MAX_U16:
            raise ValueError(f'an MCAP file holds at most {MAX_U16} channels')
        record = _record(OP_CHANNEL, struct.pack('<HH', channel_id, schema_id) + _string(topic)
                         + _string(message_encoding) + _string_map(metadata))
        self._channels.append(record)
        self._add_to_chunk(record)
        return channel_id

    def add_metadata(self, name: str, entries: dict[str, str]) -> None:
        """A Metadata record in the data section, at once (it is not part of a chunk)."""
        offset = self._stream.tell()
        record = _record(OP_METADATA, _string(name) + _string_map(entries))
        self._write(record)
        self._metadata_count += 1
        self._metadata_indexes.append(_record(OP_METADATA_INDEX, struct.pack('<QQ', offset, len(record))
                                              + _string(name)))

    def add_message(self, channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes) -> None:
        """Append one Message record to the chunk in progress. sequence is taken modulo 2^32 (a u32 field)."""
        chunk = self._chunk
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index += (log_time, len(chunk))
        chunk += MESSAGE_HEAD.pack(OP_MESSAGE, MESSAGE_FIELDS + len(data), channel_id, sequence & MAX_U32, log_time,
                                   publish_time)
        chunk += data
        if self._chunk_messages:
            self._chunk_start_time = min(self._chunk_start_time, log_time)
            self._chunk_end_time = max(self._chunk_end_time, log_time)
        else:
            self._chunk_start_time = self._chunk_end_time = log_time
        self._chunk_messages += 1
        if self.message_count:
            self.message_start_time = min(self.message_start_time, log_time)
            self.message_end_time = max(self.message_end_time, log_time)
        else:
            self.message_start_time = self.message_end_time = log_time
        self.message_count += 1
        self.message_counts[channel_id] = self.message_counts.get(channel_id, 0) + 1
        if len(chunk) > self._chunk_size:
            self._end_chunk()

    def _end_chunk(self) -> None:
        """Write the chunk in progress and its message indexes (nothing when it holds no message: its schemas and
        channels stay in it for the next one)."""
        if not self._chunk_messages:
            return
        records = bytes(self._chunk)
        compressed = zstandard.compress(records)
        chunk_offset = self._stream.tell()
        chunk = _record(OP_CHUNK, struct.pack('<QQQI', self._chunk_start_time, self._chunk_end_time, len(records),
                                              zlib.crc32(records)) + _string('zstd')
                        + struct.pack('<Q', len(compressed)) + compressed)
        offsets, indexes, position = [], [], chunk_offset + len(chunk)
        for channel_id, entries in self._chunk_index.items():
            index = _record(OP_MESSAGE_INDEX, struct.pack(f'<HI{len(entries)}Q', channel_id, 8 * len(entries),
                                                          *entries))
            offsets.append(struct.pack('<HQ', channel_id, position))
            indexes.append(index)
            position += len(index)
        message_indexes = b''.join(indexes)
        self._write(chunk + message_indexes)
        self._chunk_indexes.append(_record(
            OP_CHUNK_INDEX, struct.pack('<QQQQI', self._chunk_start_time, self._chunk_end_time, chunk_offset,
                                        len(chunk), 10 * len(offsets)) + b''.join(offsets)
            + struct.pack('<Q', len(message_indexes)) + _string('zstd')
            + struct.pack('<QQ', len(compressed), len(records))))
        self._chunk = bytearray()
        self._chunk_index = {}
        self._chunk_messages = 0

    def flush(self) -> None:
        """End the chunk in progress (if it holds messages), write it and flush the stream (no fsync)."""
        self._end_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, DataEnd, the summary, the Footer and the closing magic (the stream stays open)."""
        self._end_chunk()
        self._write(_record(OP_DATA_END, struct.pack('<I', self._data_crc)))
        summary_start = self._stream.tell()
        statistics = _record(OP_STATISTICS, struct.pack(
            '<QHIIIIQQI', self.message_count, len(self._schemas), len(self._channels), 0, self._metadata_count,
            len(self._chunk_indexes), self.message_start_time, self.message_end_time, 10 * len(self.message_counts))
            + b''.join(struct.pack('<HQ', c, n) for c, n in self.message_counts.items()))
        groups = [(OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels), (OP_STATISTICS, [statistics]),
                  (OP_CHUNK_INDEX, self._chunk_indexes), (OP_ATTACHMENT_INDEX, []),
                  (OP_METADATA_INDEX, self._metadata_indexes)]
        summary, offsets = bytearray(), bytearray()
        for opcode, records in groups:
            group = b''.join(records)
            offsets += _record(OP_SUMMARY_OFFSET, struct.pack('<BQQ', opcode, summary_start + len(summary),
                                                              len(group)))
            summary += group
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = struct.pack('<BQQQ', OP_FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._stream.write(bytes(summary) + footer_head + struct.pack('<I', summary_crc) + MAGIC)
