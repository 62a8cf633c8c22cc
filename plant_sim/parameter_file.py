"""ROS 2 parameter files read exactly as a ROS node reads them: with rcl's own parser and rclpy's precedence.

A parameter file has one meaning, the one the nodes act on. The plant node gets its chain from rcl (its
`--params-file`), so every other reader of a plant or controller file -- `ninode certify`, the controller node's
certificate check, `ninode session`, the recorder -- must see the same values, or a file that two parsers read
differently (PyYAML merges `/**` first; rcl applies entries in file order; PyYAML reads `1e3` as a string and rcl
as a double) certifies one plant while another one runs. So this module does not parse YAML itself:

* the file is parsed by rcl_yaml_param_parser (`rcl_parse_yaml_file`, the C library every ROS node uses), called
  through ctypes -- no rclpy context, no DDS participant;
* the entries that apply to a node are chosen as rclpy 7 (Jazzy) chooses them: every entry whose name, with `/*`
  read as one name segment and `/**` as any number of them, matches the node's fully qualified name, in file order,
  a later entry overriding an earlier one (test/test_parameter_file.py checks this against a real rclpy Node).

Before rcl sees a file it must be a regular file of at most MAX_FILE_BYTES, UTF-8 without NUL bytes, and a scan of
its YAML events (libyaml through PyYAML; it only refuses, it never supplies a value) bounds nesting, list lengths
and the number of events, and refuses aliases (rcl refuses them too), so no file can make rcl run for minutes or
expand a billion laughs. Node-name keys must be ROS names or wildcard patterns. rcl itself refuses mixed-type lists.
Values come back as rclpy gives them to a node: bool, int, float, str or a list of one of them.
"""
from __future__ import annotations

import ctypes
import os
import re
import stat
import tempfile

import yaml

from ninode_ros.text import clip

MAX_FILE_BYTES = 8 << 20          # the largest committed controller file is ~0.1 MiB
MAX_DEPTH = 64                    # nested mappings/sequences (a controller file needs ~10)
MAX_SEQUENCE_LENGTH = 16384       # rcl's parser is quadratic in a list's length (700k entries: 235 s); controller
                                  # files split arrays into chunks of 8192 (controller_file.CHUNK)
MAX_EVENTS = 4_000_000            # YAML events (scalars, keys, collections) in one file
MAX_MESSAGE_CHARS = 200           # longest piece of a file or of rcl's error quoted in a message
# An entry name: segments of ASCII word characters, or `*` / `**` wildcards (so rclpy's regex and ours agree).
_NODE_KEY = re.compile(r'/?(\*\*?|\w+)(/(\*\*?|\w+))*', flags=re.ASCII)


class ParameterFileError(ValueError):
    """A parameter file that cannot be read as ROS reads it; the message names the file and the problem."""


# ------------------------------------------------------------------------------------------------ rcl via ctypes

class _Allocator(ctypes.Structure):
    _fields_ = [('allocate', ctypes.c_void_p), ('deallocate', ctypes.c_void_p), ('reallocate', ctypes.c_void_p),
                ('zero_allocate', ctypes.c_void_p), ('state', ctypes.c_void_p)]


def _array(value_type):
    class Array(ctypes.Structure):
        _fields_ = [('values', ctypes.POINTER(value_type)), ('size', ctypes.c_size_t)]
    return Array


_BoolArray, _IntArray, _DoubleArray, _ByteArray = (_array(ctypes.c_bool), _array(ctypes.c_int64),
                                                   _array(ctypes.c_double), _array(ctypes.c_uint8))


class _StringArray(ctypes.Structure):
    _fields_ = [('size', ctypes.c_size_t), ('data', ctypes.POINTER(ctypes.c_char_p)), ('allocator', _Allocator)]


class _Variant(ctypes.Structure):
    _fields_ = [('bool_value', ctypes.POINTER(ctypes.c_bool)), ('integer_value', ctypes.POINTER(ctypes.c_int64)),
                ('double_value', ctypes.POINTER(ctypes.c_double)), ('string_value', ctypes.c_char_p),
                ('byte_array_value', ctypes.POINTER(_ByteArray)), ('bool_array_value', ctypes.POINTER(_BoolArray)),
                ('integer_array_value', ctypes.POINTER(_IntArray)),
                ('double_array_value', ctypes.POINTER(_DoubleArray)),
                ('string_array_value', ctypes.POINTER(_StringArray))]


class _NodeParams(ctypes.Structure):
    _fields_ = [('parameter_names', ctypes.POINTER(ctypes.c_char_p)), ('parameter_values', ctypes.POINTER(_Variant)),
                ('num_params', ctypes.c_size_t), ('capacity_params', ctypes.c_size_t)]


class _Params(ctypes.Structure):
    _fields_ = [('node_names', ctypes.POINTER(ctypes.c_char_p)), ('params', ctypes.POINTER(_NodeParams)),
                ('num_nodes', ctypes.c_size_t), ('capacity_nodes', ctypes.c_size_t), ('allocator', _Allocator)]


class _ErrorString(ctypes.Structure):
    _fields_ = [('str', ctypes.c_char * 1024)]


_LIBRARIES = None


def _libraries():
    """(rcl_yaml_param_parser, rcutils), loaded once. The ROS wheels put their libraries on LD_LIBRARY_PATH."""
    global _LIBRARIES
    if _LIBRARIES is None:
        try:
            rcutils = ctypes.CDLL('librcutils.so')
            parser = ctypes.CDLL('librcl_yaml_param_parser.so')
        except OSError as e:
            raise ParameterFileError(f'cannot load ROS 2 rcl_yaml_param_parser ({e}); is the ROS environment of '
                                     'the venv active?') from None
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        rcutils.rcutils_get_error_string.restype = _ErrorString
        rcutils.rcutils_reset_error.restype = None
        parser.rcl_yaml_node_struct_init.argtypes = [_Allocator]
        parser.rcl_yaml_node_struct_init.restype = ctypes.POINTER(_Params)
        parser.rcl_parse_yaml_file.argtypes = [ctypes.c_char_p, ctypes.POINTER(_Params)]
        parser.rcl_parse_yaml_file.restype = ctypes.c_bool
        parser.rcl_yaml_node_struct_fini.argtypes = [ctypes.POINTER(_Params)]
        parser.rcl_yaml_node_struct_fini.restype = None
        _LIBRARIES = (parser, rcutils)
    return _LIBRARIES


def _variant_value(variant: _Variant):
    if variant.bool_value:
        return bool(variant.bool_value[0])
    if variant.integer_value:
        return int(variant.integer_value[0])
    if variant.double_value:
        return float(variant.double_value[0])
    if variant.string_value is not None:
        return variant.string_value.decode('utf-8', errors='replace')
    for name, convert in (('bool_array_value', bool), ('integer_array_value', int), ('double_array_value', float),
                          ('byte_array_value', int)):
        array = getattr(variant, name)
        if array:
            return [convert(array[0].values[i]) for i in range(array[0].size)]
    if variant.string_array_value:
        strings = variant.string_array_value[0]
        return [strings.data[i].decode('utf-8', errors='replace') for i in range(strings.size)]
    return None


def _rcl_parse(path: str) -> list[tuple[str, dict]]:
    """rcl's parse of a file: [(node name as written, {parameter: value})] in the order rcl keeps the nodes."""
    parser, rcutils = _libraries()
    params = parser.rcl_yaml_node_struct_init(rcutils.rcutils_get_default_allocator())
    if not params:
        raise ParameterFileError(f'{path}: rcl could not allocate its parameter structure')
    try:
        if not parser.rcl_parse_yaml_file(os.fsencode(path), params):
            message = rcutils.rcutils_get_error_string().str.decode('utf-8', errors='replace')
            rcutils.rcutils_reset_error()
            raise ParameterFileError(f'rcl cannot parse it: {clip(message, MAX_MESSAGE_CHARS, one_line=True)}')
        nodes = []
        for i in range(params[0].num_nodes):
            node = params[0].params[i]
            values = {node.parameter_names[j].decode('utf-8', errors='replace'):
                      _variant_value(node.parameter_values[j]) for j in range(node.num_params)}
            nodes.append((params[0].node_names[i].decode('utf-8', errors='replace'), values))
        return nodes
    finally:
        parser.rcl_yaml_node_struct_fini(params)


# ------------------------------------------------------------------------------------------------ the reading

def node_entry_applies(entry_name: str, node_fqn: str) -> bool:
    """Whether the file entry `entry_name` gives parameters to the node `node_fqn` (rclpy 7's rule: a leading '/'
    added, then `/*` = one name segment and `/**` = any number of segments, matched against the whole name)."""
    name = entry_name if entry_name.startswith('/') else '/' + entry_name
    if not _NODE_KEY.fullmatch(name):
        raise ParameterFileError(f'node name {clip(name, MAX_MESSAGE_CHARS, one_line=True)!r}: not a ROS node name or '
                                 'wildcard pattern')
    return re.fullmatch(name.replace('/*', r'(/\w+)'), node_fqn, flags=re.ASCII) is not None


def read_file_bytes(path, limit: int = MAX_FILE_BYTES, what: str = 'a parameter file') -> bytes:
    """The bytes of a regular file of at most `limit` bytes (ParameterFileError otherwise, naming the file and `what`
    it is; never reads more)."""
    try:
        info = os.stat(path)
    except OSError as e:
        raise ParameterFileError(f'{path}: cannot read ({e.strerror})') from None
    if not stat.S_ISREG(info.st_mode):
        raise ParameterFileError(f'{path}: not a regular file')
    if info.st_size > limit:
        raise ParameterFileError(f'{path}: {info.st_size} bytes, more than the {limit} {what} may have')
    try:
        with open(path, 'rb') as f:
            data = f.read(limit + 1)
    except OSError as e:
        raise ParameterFileError(f'{path}: cannot read ({e.strerror})') from None
    if len(data) > limit:
        raise ParameterFileError(f'{path}: more than the {limit} bytes {what} may have')
    return data


def output_file_problem(path, inputs=()) -> str | None:
    """Why a file cannot be written at `path` (one line naming it), checked before any work is done, so that a long
    computation does not end in a traceback and its result is not lost: its folder missing, not a folder or not
    writable, the path naming something other than a regular file (a folder; a FIFO or a device, whose open
    would block or write elsewhere), or the same file as one of `inputs` (paths this command reads; None entries
    skipped), a link to it included: writing would destroy the plant file, model or recording it was made from.
    None when it can be written (an existing regular file that is not an input is replaced)."""
    path = os.fspath(path)
    for source in inputs:
        if source is not None and same_file(path, source):
            return f'{path}: is {os.fspath(source)}, an input of this command (writing it would replace that file)'
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        return f'{path}: its folder {folder} does not exist (or is not a folder)'
    if not os.access(folder, os.W_OK | os.X_OK):
        return f'{path}: its folder {folder} is not writable'
    try:
        info = os.stat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        return f'{path}: cannot be written ({e.strerror})'
    if not stat.S_ISREG(info.st_mode):
        what = 'a folder' if stat.S_ISDIR(info.st_mode) else 'a FIFO, device or socket'
        return f'{path}: exists and is not a regular file ({what})'
    return None


def same_file(a, b) -> bool:
    """True when the paths a and b name one file: the same path once links are followed (whether or not it exists
    yet, so two outputs that would be one file are caught before either is written), or, both existing, the same
    file (a hard link)."""
    try:
        if os.path.realpath(a) == os.path.realpath(b):
            return True
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def output_folder_problem(path) -> str | None:
    """Why results cannot be written into the folder `path` (one line naming it), checked before any work is done:
    it exists and is not a folder, or it (or, when it does not exist yet, the nearest folder above it that does,
    where it will be made) is not writable. None when it can be written."""
    path = os.fspath(path)
    if os.path.exists(path) and not os.path.isdir(path):
        return f'{path}: exists and is not a folder'
    existing = os.path.abspath(path)
    while not os.path.exists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        return f'{path}: cannot be made: {existing} is not a folder'
    if not os.access(existing, os.W_OK | os.X_OK):
        return f'{path}: {existing} is not writable'
    return None


_INT_TAG, _FLOAT_TAG, _BOOL_TAG = 'tag:yaml.org,2002:int', 'tag:yaml.org,2002:float', 'tag:yaml.org,2002:bool'
_RETYPED_TAGS = (_INT_TAG, _FLOAT_TAG, _BOOL_TAG, 'tag:yaml.org,2002:timestamp')


class _OneReadingLoader(yaml.SafeLoader):
    """PyYAML's safe loader with one plain reading of every scalar: an int is decimal digits without a leading zero,
    a float is decimal (or .inf / .nan), a bool is true or false; anything else -- YAML 1.1's 0x10, 010 (octal
    8), 1_000, 1:30 (sexagesimal 90), yes/no/on/off, dates -- stays a string, which a typed field then refuses
    by name. Duplicate keys, merge keys (<<) and keys that are not scalars are refused."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            line = key_node.start_mark.line + 1
            if key_node.tag == 'tag:yaml.org,2002:merge':
                raise ParameterFileError(f'line {line}: merge keys (<<) are not accepted')
            if not isinstance(key_node, yaml.ScalarNode):
                raise ParameterFileError(f'line {line}: a key must be a plain scalar, not a list or mapping')
            key = self.construct_object(key_node)
            if key in seen:
                raise ParameterFileError(f'line {line}: duplicate key {clip(repr(key), 60)}')
            seen.add(key)
        return super().construct_mapping(node, deep)


_OneReadingLoader.yaml_implicit_resolvers = {
    first: [(tag, pattern) for tag, pattern in resolvers if tag not in _RETYPED_TAGS]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_OneReadingLoader.add_implicit_resolver(_BOOL_TAG, re.compile(r'^(?:true|True|TRUE|false|False|FALSE)$'),
                                        list('tTfF'))
_OneReadingLoader.add_implicit_resolver(_INT_TAG, re.compile(r'^[-+]?(?:0|[1-9][0-9]*)$'), list('-+0123456789'))
_OneReadingLoader.add_implicit_resolver(
    _FLOAT_TAG, re.compile(r'^(?:[-+]?(?:[0-9]+\.[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?|[-+]?[0-9]+[eE][-+]?[0-9]+'
                           r'|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$'), list('-+0123456789.'))


def load_plain_yaml(data: bytes, path):
    """The document of a YAML file that only this project reads (a training config, a sweep spec), after
    check_structure: UTF-8, one plain reading of every scalar (_OneReadingLoader), no duplicate or merge keys.
    ParameterFileError on one line naming the file (and the line) otherwise."""
    check_structure(data, path)
    try:
        return yaml.load(data.decode('utf-8'), Loader=_OneReadingLoader)
    except UnicodeDecodeError as e:
        raise ParameterFileError(f'{path}: not UTF-8 (byte offset {e.start})') from None
    except ParameterFileError as e:
        raise ParameterFileError(f'{path}: {e}') from None
    except yaml.YAMLError as e:
        mark = getattr(e, 'problem_mark', None)
        where = f'line {mark.line + 1}: ' if mark is not None else ''
        problem = getattr(e, 'problem', None) or str(e)
        raise ParameterFileError(f'{path}: {where}{clip(str(problem), MAX_MESSAGE_CHARS, one_line=True)}') from None


def check_structure(data: bytes, path) -> None:
    """ParameterFileError if the YAML in `data` is malformed, uses aliases, or exceeds MAX_DEPTH,
    MAX_SEQUENCE_LENGTH or MAX_EVENTS. Stops at the first violation (cost bounded by the limits)."""
    loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
    counts = []        # entries so far of each open collection (None for mappings)
    try:
        for number, event in enumerate(yaml.parse(data, Loader=loader)):
            if number > MAX_EVENTS:
                raise ParameterFileError(f'{path}: more than {MAX_EVENTS} YAML nodes')
            if isinstance(event, yaml.AliasEvent):
                anchor = clip(event.anchor, MAX_MESSAGE_CHARS, one_line=True)
                raise ParameterFileError(f'{path}: YAML aliases (*{anchor}) are not allowed in a parameter file')
            if isinstance(event, (yaml.ScalarEvent, yaml.SequenceStartEvent, yaml.MappingStartEvent)) and counts \
                    and counts[-1] is not None:
                counts[-1] += 1
                if counts[-1] > MAX_SEQUENCE_LENGTH:
                    raise ParameterFileError(f'{path}: a list longer than {MAX_SEQUENCE_LENGTH} entries (line '
                                             f'{event.start_mark.line + 1}); split it')
            if isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
                counts.append(0 if isinstance(event, yaml.SequenceStartEvent) else None)
                if len(counts) > MAX_DEPTH:
                    raise ParameterFileError(f'{path}: nested deeper than {MAX_DEPTH} levels (line '
                                             f'{event.start_mark.line + 1})')
            elif isinstance(event, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
                counts.pop()
    except yaml.YAMLError as e:
        raise ParameterFileError(f'{path}: malformed YAML ({clip(str(e), MAX_MESSAGE_CHARS, one_line=True)})') from None


def read_parameters(path, node_fqn: str, limit: int = MAX_FILE_BYTES, data: bytes | None = None) -> dict:
    """The parameters a node named `node_fqn` (e.g. '/plant') gets from the file: {'chain.masses': [...], ...}.

    Guarantees: the values are the ones rcl parses and rclpy hands to that node (same precedence, same types);
    ParameterFileError (one line naming the file) for an unreadable, oversized, non-UTF-8 or malformed file, a file
    rcl refuses, or one without an entry for the node. `limit`: the most bytes the file may have. `data`: the file's
    bytes, already read by the caller (read_file_bytes), parsed in place of reading `path` again, so that a caller
    that also hashes them sees the bytes that were parsed."""
    if data is None:
        data = read_file_bytes(path, limit)
    elif len(data) > limit:
        raise ParameterFileError(f'{path}: {len(data)} bytes, more than the {limit} a parameter file may have')
    try:
        data.decode('utf-8')
    except UnicodeDecodeError as e:
        raise ParameterFileError(f'{path}: not UTF-8 text (byte {e.start})') from None
    if b'\0' in data:
        raise ParameterFileError(f'{path}: contains a NUL byte (not a text file)')
    check_structure(data, path)
    # rcl parses a private copy of the bytes checked above, not the path, which could change in between.
    with tempfile.NamedTemporaryFile(prefix='ninode_params_', suffix='.yaml') as copy:
        copy.write(data)
        copy.flush()
        try:
            nodes = _rcl_parse(copy.name)
        except ParameterFileError as e:
            raise ParameterFileError(f'{path}: {e}') from None
    merged, found = {}, False
    for name, values in nodes:
        try:
            applies = node_entry_applies(name, node_fqn)
        except ParameterFileError as e:
            raise ParameterFileError(f'{path}: {e}') from None
        if applies:
            merged.update(values)
            found = True
    if not found:
        names = [name for name, _ in nodes]
        raise ParameterFileError(f'{path}: no parameters for node {node_fqn} '
                                 f'(entries: {clip(str(names), MAX_MESSAGE_CHARS, one_line=True)})')
    return merged


def nested(flat: dict) -> dict:
    """{'a.b': 1, 'a.c': 2} -> {'a': {'b': 1, 'c': 2}} (ParameterFileError if a name is both a value and a group)."""
    out: dict = {}
    for name, value in flat.items():
        node = out
        parts = name.split('.')
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ParameterFileError(f'parameter {clip(name, MAX_MESSAGE_CHARS, one_line=True)}: {part} is both a '
                                         'value and a group')
            node = child
        if isinstance(node.get(parts[-1]), dict):
            raise ParameterFileError(f'parameter {clip(name, MAX_MESSAGE_CHARS, one_line=True)} is both a value and '
                                     'a group')
        node[parts[-1]] = value
    return out


def fully_qualified(node_name: str, namespace: str = '/') -> str:
    """'/plant' for ('plant', '/'); '/robot/plant' for ('plant', '/robot')."""
    namespace = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{namespace}/{node_name}'


def params_files_from_args(argv) -> list[str]:
    """The `--params-file` paths among the ROS arguments of a command line, in order (the files rcl applies, a
    later one overriding an earlier one)."""
    files, in_ros_args = [], False
    argv = list(argv)
    for i, arg in enumerate(argv):
        if arg == '--ros-args':
            in_ros_args = True
        elif arg == '--':
            in_ros_args = False
        elif in_ros_args and arg == '--params-file' and i + 1 < len(argv):
            files.append(argv[i + 1])
    return files
