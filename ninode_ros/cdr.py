"""Vectorised CDR (XCDR1) decoding of the session's own message types, with numpy.

A session holds hundreds of thousands of small messages whose layout hardly ever changes: every /joint_states
message has the same frame_id, joint names and array lengths, so its doubles sit at the same byte offsets. The decoders
here therefore work on a *batch* of serialized messages (`Payloads`: one byte buffer plus the offset and length of
each message) and

1. group the messages by byte length and stack each group into an (N, L) uint8 matrix (one copy, no Python loop);
2. parse the first message of the group field by field (`_Cursor`), which gives the byte offset of every value and
   the positions of every *structural* byte (encapsulation id, sequence lengths, string lengths and contents);
3. keep the rows whose structural bytes equal the template's -- they have exactly the template's layout -- and read
   their values with one `view` per field; the rows that differ form a new group with their own template.

Alignment padding is never compared (rmw leaves it uninitialised). The rules are those of XCDR1 as rmw_fastrtps
writes it and mcap_ros2 reads it: a 4-byte encapsulation header (00 01 = little endian, 00 00 = big endian), alignment
relative to the end of that header, strings as uint32 length (terminating NUL included) + bytes, sequences as uint32
count + elements, no alignment before an empty sequence. Every decoder returns exactly what mcap_ros2's generic
decoder returns for each message (test/test_session_reader.py checks that on recorded messages).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

CDR_BE = 0x0000
CDR_LE = 0x0001
ENCAPSULATION_HEADER = 4


class CdrError(ValueError):
    """A message that cannot be decoded as the type it claims; the text names the message index and the problem."""


@dataclass(frozen=True)
class Payloads:
    """N serialized messages of one type: message i is buffer[offsets[i]: offsets[i] + lengths[i]]."""

    buffer: np.ndarray      # uint8, 1-D
    offsets: np.ndarray     # int64 (N,)
    lengths: np.ndarray     # int64 (N,)

    def __len__(self) -> int:
        return len(self.offsets)

    def message(self, i: int) -> bytes:
        return self.buffer[self.offsets[i]: self.offsets[i] + self.lengths[i]].tobytes()


class _Cursor:
    """Walks one serialized message (a template), recording value offsets and structural byte positions."""

    def __init__(self, data: bytes, index: int):
        self.data, self.index = data, index
        if len(data) < ENCAPSULATION_HEADER:
            self.fail(f'{len(data)} bytes, shorter than the CDR encapsulation header')
        kind = (data[0] << 8) | data[1]
        if kind not in (CDR_LE, CDR_BE):
            self.fail(f'encapsulation kind 0x{kind:04x} is not plain CDR (0x0000 big / 0x0001 little endian)')
        self.endian = '<' if kind == CDR_LE else '>'
        self.pos = ENCAPSULATION_HEADER
        self.structure: list[int] = [0, 1]

    def fail(self, problem: str):
        raise CdrError(f'message {self.index}: {problem}')

    def align(self, n: int) -> None:
        self.pos = ENCAPSULATION_HEADER + -(-(self.pos - ENCAPSULATION_HEADER) // n) * n

    def _need(self, size: int, what: str) -> None:
        if self.pos + size > len(self.data):
            self.fail(f'{what} needs bytes {self.pos}..{self.pos + size} but the message has {len(self.data)}')

    def uint32(self, what: str) -> int:
        """A structural uint32 (sequence or string length): its 4 bytes must match across the group."""
        self.align(4)
        self._need(4, what)
        (value,) = struct.unpack_from(self.endian + 'I', self.data, self.pos)
        self.structure.extend(range(self.pos, self.pos + 4))
        self.pos += 4
        return value

    def string(self, what: str) -> str:
        """A structural string (length and bytes must match across the group); '' for length 0 or 1, as mcap_ros2."""
        length = self.uint32(what + ' length')
        self._need(length, what)
        raw = self.data[self.pos: self.pos + length]
        self.structure.extend(range(self.pos, self.pos + length))
        self.pos += length
        if length <= 1:
            return ''
        try:
            return raw[:-1].decode('utf-8')
        except UnicodeDecodeError:
            self.fail(f'{what} is not UTF-8')

    def values(self, size: int, alignment: int, what: str) -> int:
        """Skip `size` bytes of values aligned to `alignment`; returns their offset. Nothing is aligned if size 0."""
        if size == 0:
            return self.pos
        self.align(alignment)
        self._need(size, what)
        offset = self.pos
        self.pos += size
        return offset


def _length_groups(payloads: Payloads):
    """(message indices, (n, length) uint8 rows) for each distinct message length, rows stacked in one copy."""
    if len(payloads) == 0:
        return
    lengths = payloads.lengths
    unique, inverse = np.unique(lengths, return_inverse=True)
    for k, length in enumerate(unique):
        indices = np.flatnonzero(inverse == k)
        if length == 0:
            raise CdrError(f'message {int(indices[0])}: empty (0 bytes)')
        windows = np.lib.stride_tricks.sliding_window_view(payloads.buffer, int(length))
        yield indices, windows[payloads.offsets[indices]]


def _layout_groups(payloads: Payloads, parse_template):
    """Split messages into groups of identical layout: yields (template layout, endian, indices, rows).

    parse_template(cursor) walks a template message and returns its layout; rows of the same length whose
    structural bytes equal the template's share that layout exactly.
    """
    for indices, rows in _length_groups(payloads):
        while len(indices):
            cursor = _Cursor(rows[0].tobytes(), int(indices[0]))
            layout = parse_template(cursor)
            structure = np.asarray(cursor.structure, dtype=np.intp)
            same = (rows[:, structure] == rows[0, structure]).all(axis=1)
            yield layout, cursor.endian, indices[same], rows[same]
            indices, rows = indices[~same], rows[~same]


def _column(rows: np.ndarray, offset: int, dtype: str, count: int = 1) -> np.ndarray:
    """Values of `count` elements of `dtype` at byte `offset` of every row: shape (n, count)."""
    size = np.dtype(dtype).itemsize * count
    return np.ascontiguousarray(rows[:, offset: offset + size]).view(dtype).reshape(len(rows), count)


def _same_across_groups(what: str, first, first_index: int, other, other_index: int):
    if other != first:
        raise CdrError(f'{what} changes within the topic: message {first_index} has {first!r}, '
                       f'message {other_index} has {other!r}')


@dataclass(frozen=True)
class JointStateColumns:
    """sensor_msgs/msg/JointState columns. Names, frame_id and array lengths are the same in every message."""

    stamp_sec: np.ndarray       # int32 (N,)
    stamp_nanosec: np.ndarray   # uint32 (N,)
    frame_id: str
    names: tuple[str, ...]
    position: np.ndarray        # float64 (N, n_position)
    velocity: np.ndarray        # float64 (N, n_velocity)
    effort: np.ndarray          # float64 (N, n_effort)


def _joint_state_template(c: _Cursor) -> dict:
    stamp = c.values(8, 4, 'header.stamp')
    frame_id = c.string('header.frame_id')
    names = tuple(c.string(f'name[{i}]') for i in range(c.uint32('name count')))
    arrays = {}
    for field in ('position', 'velocity', 'effort'):
        count = c.uint32(f'{field} count')
        arrays[field] = (c.values(8 * count, 8, field), count)
    return {'stamp': stamp, 'frame_id': frame_id, 'names': names, **arrays}


def decode_joint_states(payloads: Payloads) -> JointStateColumns:
    """Decode N JointState messages at once. CdrError if a message is malformed or joint names/lengths vary."""
    n = len(payloads)
    sec = np.zeros(n, np.int32)
    nanosec = np.zeros(n, np.uint32)
    first = None
    out: dict[str, np.ndarray] = {}
    for layout, endian, indices, rows in _layout_groups(payloads, _joint_state_template):
        shape = (layout['frame_id'], layout['names'], tuple(layout[f][1] for f in ('position', 'velocity', 'effort')))
        if first is None:
            first = (shape, int(indices[0]))
            out = {f: np.zeros((n, layout[f][1])) for f in ('position', 'velocity', 'effort')}
        _same_across_groups('joint_states (frame_id, names, array lengths)', first[0], first[1], shape,
                            int(indices[0]))
        sec[indices] = _column(rows, layout['stamp'], endian + 'i4')[:, 0]
        nanosec[indices] = _column(rows, layout['stamp'] + 4, endian + 'u4')[:, 0]
        for field in ('position', 'velocity', 'effort'):
            offset, count = layout[field]
            out[field][indices] = _column(rows, offset, endian + 'f8', count)
    if first is None:
        empty = np.zeros((0, 0))
        return JointStateColumns(sec, nanosec, '', (), empty, empty.copy(), empty.copy())
    frame_id, names, _ = first[0]
    return JointStateColumns(sec, nanosec, frame_id, names, out['position'], out['velocity'], out['effort'])


@dataclass(frozen=True)
class MultiArrayColumns:
    """std_msgs/msg/Float64MultiArray columns; layout (dims, data_offset) and length are the same in every message."""

    dims: tuple[tuple[str, int, int], ...]   # (label, size, stride) per MultiArrayDimension
    data_offset: int
    data: np.ndarray                          # float64 (N, n)


def _multi_array_template(c: _Cursor) -> dict:
    dims = []
    for i in range(c.uint32('layout.dim count')):
        label = c.string(f'layout.dim[{i}].label')
        dims.append((label, c.uint32(f'layout.dim[{i}].size'), c.uint32(f'layout.dim[{i}].stride')))
    data_offset = c.uint32('layout.data_offset')
    count = c.uint32('data count')
    return {'dims': tuple(dims), 'data_offset': data_offset, 'data': (c.values(8 * count, 8, 'data'), count)}


def decode_float64_multi_arrays(payloads: Payloads) -> MultiArrayColumns:
    """Decode N Float64MultiArray messages at once. CdrError if malformed or if the layout/length varies."""
    n = len(payloads)
    first = None
    data = np.zeros((n, 0))
    for layout, endian, indices, rows in _layout_groups(payloads, _multi_array_template):
        shape = (layout['dims'], layout['data_offset'], layout['data'][1])
        if first is None:
            first = (shape, int(indices[0]))
            data = np.zeros((n, layout['data'][1]))
        _same_across_groups('Float64MultiArray (layout, data length)', first[0], first[1], shape, int(indices[0]))
        offset, count = layout['data']
        data[indices] = _column(rows, offset, endian + 'f8', count)
    if first is None:
        return MultiArrayColumns((), 0, data)
    return MultiArrayColumns(first[0][0], first[0][1], data)


def decode_float64(payloads: Payloads) -> np.ndarray:
    """Decode N std_msgs/msg/Float64 messages: float64 (N,)."""
    data = np.zeros(len(payloads))
    for offset, endian, indices, rows in _layout_groups(payloads, lambda c: c.values(8, 8, 'data')):
        data[indices] = _column(rows, offset, endian + 'f8')[:, 0]
    return data


def decode_clock(payloads: Payloads) -> tuple[np.ndarray, np.ndarray]:
    """Decode N rosgraph_msgs/msg/Clock messages: (sec int32 (N,), nanosec uint32 (N,))."""
    sec = np.zeros(len(payloads), np.int32)
    nanosec = np.zeros(len(payloads), np.uint32)
    for offset, endian, indices, rows in _layout_groups(payloads, lambda c: c.values(8, 4, 'clock')):
        sec[indices] = _column(rows, offset, endian + 'i4')[:, 0]
        nanosec[indices] = _column(rows, offset + 4, endian + 'u4')[:, 0]
    return sec, nanosec
