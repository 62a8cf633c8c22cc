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
count + elements, no alignment before an empty sequence.

Guarantees (test/test_session_reader.py checks them on recorded and on hostile messages):
* Every decoder returns a `Split`: the messages grouped by *shape* (what must agree across a topic -- JointState:
  frame_id, joint names and array lengths; Float64MultiArray: layout and data length), each group's values exactly
  what mcap_ros2's generic decoder returns for those messages, plus the messages that do not decode as the type
  (`malformed`, with the reason for the first few). No message is dropped without being counted, and no value is
  converted: a message either decodes bit for bit or is reported.
* The work is bounded whatever the bytes: sorting by length is O(N log N), and at most `MAX_TEMPLATES` templates are
  parsed per batch (a batch with more distinct layouts or malformed templates than that reports the remaining
  messages as malformed, "too many distinct layouts"), so a hostile topic cannot make decoding quadratic.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np

from ninode_ros.interface import SESSION_REPORT_TOPICS

CDR_BE = 0x0000
CDR_LE = 0x0001
ENCAPSULATION_HEADER = 4
JOINT_STATE_FRAME_ID_AT = ENCAPSULATION_HEADER + 8   # after header.stamp (int32 sec, uint32 nanosec)
MULTI_ARRAY_DIM_COUNT_AT = ENCAPSULATION_HEADER      # layout.dim: uint32 count, then the first label
MAX_TEMPLATES = 64          # templates parsed per batch (a real topic has one to four layouts)
MAX_REASONS = 3             # reasons kept per batch for the malformed messages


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


@dataclass(frozen=True)
class Group:
    """The messages of one shape: `indices` (ascending) into the batch, `values` field -> array with one row each."""

    shape: tuple
    indices: np.ndarray
    values: dict


@dataclass(frozen=True)
class Split:
    """A batch decoded: `groups` one per distinct shape, in the order of their first message; `malformed` the indices
    (ascending) of the messages that do not decode, `reasons` (index, 'message i: problem') for the first few."""

    groups: tuple[Group, ...]
    malformed: np.ndarray
    reasons: tuple[tuple[int, str], ...]      # (message index, 'message i: problem')

    def group(self, shape) -> Group | None:
        return next((g for g in self.groups if g.shape == shape), None)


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

    def count(self, what: str) -> int:
        """A sequence length; each element takes at least one byte, so a count beyond the message is malformed."""
        value = self.uint32(what)
        if value > len(self.data) - self.pos:
            self.fail(f'{what} = {value} but only {len(self.data) - self.pos} bytes follow')
        return value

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
    """(message indices ascending, (n, length) uint8 rows) per distinct message length, shortest first."""
    if len(payloads) == 0:
        return
    order = np.argsort(payloads.lengths, kind='stable')
    lengths = payloads.lengths[order]
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(lengths)) + 1, [len(order)]])
    for start, end in zip(bounds[:-1], bounds[1:]):
        indices, length = order[start:end], int(lengths[start])
        if length == 0:
            yield indices, None
            continue
        windows = np.lib.stride_tricks.sliding_window_view(payloads.buffer, length)
        yield indices, windows[payloads.offsets[indices]]


def _split(payloads: Payloads, parse_template, shape_of, read_values) -> Split:
    """Group a batch by layout (see the module docstring) and merge the layouts of equal shape.

    parse_template(cursor) walks a template message and returns its layout; shape_of(layout) what must agree across a
    topic; read_values(layout, endian, rows) -> field -> array (one row per message)."""
    parts: dict = {}                    # shape -> [(indices, values)]
    malformed, reasons = [], []
    budget = MAX_TEMPLATES

    def reject(indices, reason):
        malformed.append(indices)
        if len(reasons) < MAX_REASONS:
            reasons.append((int(indices[0]), reason))

    for indices, rows in _length_groups(payloads):
        if rows is None:
            reject(indices, f'message {int(indices[0])}: empty (0 bytes)')
            continue
        while len(indices):
            if budget == 0:
                reject(indices, f'message {int(indices[0])}: not decoded, the topic has more than {MAX_TEMPLATES} '
                                'distinct layouts or malformed messages')
                break
            budget -= 1
            try:
                cursor = _Cursor(rows[0].tobytes(), int(indices[0]))
                layout = parse_template(cursor)
            except CdrError as e:
                reject(indices[:1], str(e))
                indices, rows = indices[1:], rows[1:]
                continue
            structure = np.asarray(cursor.structure, dtype=np.intp)
            same = (rows[:, structure] == rows[0, structure]).all(axis=1)
            parts.setdefault(shape_of(layout), []).append((indices[same], read_values(layout, cursor.endian,
                                                                                      rows[same])))
            indices, rows = indices[~same], rows[~same]
    groups = []
    for shape, pieces in parts.items():
        index = np.concatenate([p[0] for p in pieces])
        order = np.argsort(index, kind='stable')
        values = {name: np.concatenate([p[1][name] for p in pieces])[order] for name in pieces[0][1]}
        groups.append(Group(shape=shape, indices=index[order], values=values))
    groups.sort(key=lambda g: int(g.indices[0]))
    bad = np.sort(np.concatenate(malformed)) if malformed else np.zeros(0, np.int64)
    return Split(groups=tuple(groups), malformed=bad.astype(np.int64), reasons=tuple(reasons))


def _column(rows: np.ndarray, offset: int, dtype: str, count: int = 1) -> np.ndarray:
    """Values of `count` elements of `dtype` at byte `offset` of every row: shape (n, count)."""
    size = np.dtype(dtype).itemsize * count
    return np.ascontiguousarray(rows[:, offset: offset + size]).view(dtype).reshape(len(rows), count)


# ---------------------------------------------------------------------------------------------- sensor_msgs/JointState
JOINT_STATE_ARRAYS = ('position', 'velocity', 'effort')


def _joint_state_template(c: _Cursor) -> dict:
    stamp = c.values(8, 4, 'header.stamp')
    frame_id = c.string('header.frame_id')
    names = tuple(c.string(f'name[{i}]') for i in range(c.count('name count')))
    arrays = {}
    for field in JOINT_STATE_ARRAYS:
        count = c.count(f'{field} count')
        arrays[field] = (c.values(8 * count, 8, field), count)
    return {'stamp': stamp, 'frame_id': frame_id, 'names': names, **arrays}


def _joint_state_shape(layout: dict) -> tuple:
    """(frame_id, names, (n_position, n_velocity, n_effort))."""
    return layout['frame_id'], layout['names'], tuple(layout[f][1] for f in JOINT_STATE_ARRAYS)


def _joint_state_values(layout: dict, endian: str, rows: np.ndarray) -> dict:
    out = {'stamp_sec': _column(rows, layout['stamp'], endian + 'i4')[:, 0].astype(np.int32),
           'stamp_nanosec': _column(rows, layout['stamp'] + 4, endian + 'u4')[:, 0].astype(np.uint32)}
    for field in JOINT_STATE_ARRAYS:
        offset, count = layout[field]
        out[field] = _column(rows, offset, endian + 'f8', count).astype(np.float64)
    return out


def split_joint_states(payloads: Payloads) -> Split:
    """Decode N JointState messages at once. Shape: (frame_id, names, array lengths); values: stamp_sec (int32),
    stamp_nanosec (uint32), position/velocity/effort (float64 (n, count))."""
    return _split(payloads, _joint_state_template, _joint_state_shape, _joint_state_values)


# ---------------------------------------------------------------------------------------- std_msgs/Float64MultiArray
def _multi_array_template(c: _Cursor) -> dict:
    dims = []
    for i in range(c.count('layout.dim count')):
        label = c.string(f'layout.dim[{i}].label')
        dims.append((label, c.uint32(f'layout.dim[{i}].size'), c.uint32(f'layout.dim[{i}].stride')))
    data_offset = c.uint32('layout.data_offset')
    count = c.count('data count')
    return {'dims': tuple(dims), 'data_offset': data_offset, 'data': (c.values(8 * count, 8, 'data'), count)}


def _multi_array_shape(layout: dict) -> tuple:
    """(dims ((label, size, stride), ...), data_offset, data length)."""
    return layout['dims'], layout['data_offset'], layout['data'][1]


def _multi_array_values(layout: dict, endian: str, rows: np.ndarray) -> dict:
    offset, count = layout['data']
    return {'data': _column(rows, offset, endian + 'f8', count).astype(np.float64)}


def split_float64_multi_arrays(payloads: Payloads) -> Split:
    """Decode N Float64MultiArray messages at once. Shape: (dims, data_offset, data length); values: data."""
    return _split(payloads, _multi_array_template, _multi_array_shape, _multi_array_values)


# ------------------------------------------------------------------------------------------------ Float64, Clock
def split_float64(payloads: Payloads) -> Split:
    """Decode N std_msgs/msg/Float64 messages: one shape (); values: data (float64 (n,))."""
    return _split(payloads, lambda c: c.values(8, 8, 'data'), lambda offset: (),
                  lambda offset, endian, rows: {'data': _column(rows, offset, endian + 'f8')[:, 0].astype(np.float64)})


def split_clock(payloads: Payloads) -> Split:
    """Decode N rosgraph_msgs/msg/Clock messages: one shape (); values: sec (int32), nanosec (uint32)."""
    def values(offset, endian, rows):
        return {'sec': _column(rows, offset, endian + 'i4')[:, 0].astype(np.int32),
                'nanosec': _column(rows, offset + 4, endian + 'u4')[:, 0].astype(np.uint32)}
    return _split(payloads, lambda c: c.values(8, 4, 'clock'), lambda offset: (), values)


# ------------------------------------------------------------------------------------------------ session membership
def _cdr_strings(text: str) -> tuple[bytes, bytes]:
    """`text` as a CDR string (uint32 length incl. the NUL, bytes, NUL), little and big endian."""
    encoded = text.encode('utf-8') + b'\0'
    return struct.pack('<I', len(encoded)) + encoded, struct.pack('>I', len(encoded)) + encoded


def cdr_string(data: bytes) -> str:
    """The string of a raw std_msgs/String message (ValueError if the bytes are not one)."""
    try:
        (length,) = struct.unpack_from('<I' if data[1:2] == b'\x01' else '>I', data, ENCAPSULATION_HEADER)
    except struct.error:
        raise ValueError('not a CDR string') from None
    if length < 1 or ENCAPSULATION_HEADER + 4 + length > len(data):
        raise ValueError('not a CDR string')
    return data[ENCAPSULATION_HEADER + 4: ENCAPSULATION_HEADER + 4 + length - 1].decode('utf-8')


def session_filter(topic: str, type_name: str, session_id: str):
    """A function raw CDR bytes -> whether the message belongs to `session_id`, or None for a topic whose messages
    carry no session (all recorded). Cheap: a slice comparison (the report, rare, is parsed as JSON)."""
    little, big = _cdr_strings(session_id)
    if type_name == 'sensor_msgs/msg/JointState':
        start, end = JOINT_STATE_FRAME_ID_AT, JOINT_STATE_FRAME_ID_AT + len(little)

        def joint_state_of_session(data: bytes) -> bool:
            return data[start:end] == (little if data[1:2] == b'\x01' else big)
        return joint_state_of_session
    if type_name == 'std_msgs/msg/Float64MultiArray':
        count_end = MULTI_ARRAY_DIM_COUNT_AT + 4
        start, end = count_end, count_end + len(little)

        def multi_array_of_session(data: bytes) -> bool:
            return (data[MULTI_ARRAY_DIM_COUNT_AT:count_end] not in (b'', b'\0\0\0\0')
                    and data[start:end] == (little if data[1:2] == b'\x01' else big))
        return multi_array_of_session
    if topic in SESSION_REPORT_TOPICS and type_name == 'std_msgs/msg/String':
        def report_of_session(data: bytes) -> bool:
            """False only for a report that names another session; anything unreadable is kept as evidence."""
            try:
                (length,) = struct.unpack_from('<I' if data[1:2] == b'\x01' else '>I', data, ENCAPSULATION_HEADER)
                doc = json.loads(data[ENCAPSULATION_HEADER + 4: ENCAPSULATION_HEADER + 4 + max(length - 1, 0)])
            except (struct.error, ValueError, RecursionError):
                return True
            other = doc.get('session_id') if isinstance(doc, dict) else None
            return not (isinstance(other, str) and other != session_id)
        return report_of_session
    return None
