"""What rosbag2 writes into an MCAP file, as pure functions: schema text, type hash, QoS YAML, bag metadata YAML.

Everything here reproduces rosbag2 (Jazzy, BagMetadata version 9; docs/sessions.md) so that a file
written by `ninode_ros.ros.recorder_node` reads in `ros2 bag info/play`, Foxglove, `rosbags` and `mcap_ros2`:

* `message_definition(type)` -- the `ros2msg` schema text: the root `.msg` file verbatim, then every dependency not
  seen yet, depth-first in sorted order, each after "\\n" + "=" * 80 + "\\nMSG: pkg/Type\\n" (the algorithm of
  rosbag2_cpp's LocalMessageDefinitionSource).
* `type_hash(type)` -- the RIHS01 type hash from `share/<pkg>/msg/<Type>.json`.
* `qos_profiles_yaml(profiles)` -- the `offered_qos_profiles` channel metadata (a YAML list, v9 string enums).
* `bag_metadata(...)` / `bag_metadata_yaml(...)` -- the `serialized_metadata` of the `rosbag2` metadata record.

Message packages are looked up the way ament_index does: the first prefix in `AMENT_PREFIX_PATH` (or the prefixes
passed in) holding `share/ament_index/resource_index/packages/<pkg>` owns `share/<pkg>`.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import yaml

from ninode_ros.interface import CONTROLLER_NODE, CONTROLLER_REPORT_TOPIC, TOPIC_TYPES
from plant_sim.chain import MAX_PLANT_FILE_BYTES, PlantDescriptionError
from plant_sim.parameter_file import ParameterFileError, nested, read_file_bytes, read_parameters
from plant_sim.plant_file import load_plant

BAG_METADATA_VERSION = 9
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
PROFILE = 'ros2'
DEFINITION_DELIMITER = '=' * 80 + '\n'
# rosbag2's field-type pattern for .msg text ("foo_msgs/Bar" in "foo_msgs/Bar[] bar"); comments never match because
# a line must start with the type name.
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVE_TYPES = frozenset({'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
                              'int32', 'uint32', 'int64', 'uint64', 'string'})
_ROS_NAME = r'[a-zA-Z][a-zA-Z0-9_]*'
_TYPE_NAME = re.compile(rf'^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$')
_MAX_DEPTH = 50
# rmw's "infinite" duration as rosbag2 writes it: {sec: 9223372036, nsec: 854775807}.
DURATION_INFINITE_NS = 2 ** 63 - 1


class MessageDefinitionError(LookupError):
    """A message type whose definition (.msg / .json) cannot be found or understood. The message names the type."""


@dataclass(frozen=True)
class TypeName:
    """A ROS interface type `package/namespace/Name` (namespace 'msg' when written `package/Name`)."""

    package: str
    namespace: str
    name: str

    @classmethod
    def parse(cls, text: str) -> TypeName:
        match = _TYPE_NAME.match(text)
        if not match:
            raise MessageDefinitionError(f'{text!r} is not a ROS message type (expected pkg/msg/Type or pkg/Type)')
        package, namespace, name = match.groups()
        return cls(package, namespace or 'msg', name)

    def __str__(self) -> str:
        return f'{self.package}/{self.namespace}/{self.name}'


def ament_prefixes(prefixes: Sequence[str | os.PathLike] | None = None) -> list[Path]:
    """The install prefixes to search: `prefixes` if given, else `AMENT_PREFIX_PATH` (error if unset)."""
    if prefixes is None:
        value = os.environ.get('AMENT_PREFIX_PATH', '')
        if not value:
            raise MessageDefinitionError('AMENT_PREFIX_PATH is not set: message definitions cannot be found '
                                         '(export AMENT_PREFIX_PATH=$VIRTUAL_ENV for the venv install)')
        prefixes = [p for p in value.split(os.pathsep) if p]
    return [Path(p) for p in prefixes]


def package_share_directory(package: str, prefixes: Sequence[str | os.PathLike] | None = None) -> Path:
    """`<prefix>/share/<package>` of the first prefix whose ament index lists the package."""
    searched = ament_prefixes(prefixes)
    for prefix in searched:
        if (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / package).is_file():
            return prefix / 'share' / package
    raise MessageDefinitionError(f'package {package!r} not found in the ament index of {[str(p) for p in searched]}')


def _interface_file(type_name: TypeName, suffix: str, prefixes) -> Path:
    path = package_share_directory(type_name.package, prefixes) / type_name.namespace / (type_name.name + suffix)
    if not path.is_file():
        raise MessageDefinitionError(f'{type_name}: no {suffix} file at {path}')
    return path


def msg_dependencies(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text, as rosbag2 names them (`pkg/Type`), sorted, unique.

    A type without a package (`Header` in std_msgs) belongs to `package`.
    """
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVE_TYPES:
            continue
        deps.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(deps)


def message_definition(type_name: str, prefixes: Sequence[str | os.PathLike] | None = None) -> str:
    """The full `ros2msg` schema text rosbag2 writes for `type_name` (e.g. 'sensor_msgs/msg/JointState').

    Root .msg verbatim (comments included); then each dependency not yet written, depth-first, dependencies of one
    file in sorted order, each preceded by "\\n" + 80 "=" + "\\nMSG: <dep as rosbag2 names it>\\n".
    """
    seen: set[str] = set()

    def text_with_dependencies(name: TypeName, depth: int) -> str:
        if depth <= 0:
            raise MessageDefinitionError(f'{type_name}: dependency chain deeper than {_MAX_DEPTH} (a cycle?)')
        text = _interface_file(name, '.msg', prefixes).read_text()
        out = text
        for dep in msg_dependencies(text, name.package):
            if dep in seen:
                continue
            seen.add(dep)
            out += '\n' + DEFINITION_DELIMITER + 'MSG: ' + dep + '\n' + text_with_dependencies(TypeName.parse(dep),
                                                                                              depth - 1)
        return out

    return text_with_dependencies(TypeName.parse(type_name), _MAX_DEPTH)


def type_hash(type_name: str, prefixes: Sequence[str | os.PathLike] | None = None) -> str:
    """The RIHS01 type description hash of `type_name` from its `.json` type description."""
    name = TypeName.parse(type_name)
    path = _interface_file(name, '.json', prefixes)
    try:
        hashes = json.loads(path.read_text())['type_hashes']
    except (ValueError, KeyError, TypeError) as e:
        raise MessageDefinitionError(f'{type_name}: {path} has no type_hashes ({e})') from None
    for entry in hashes:
        if entry.get('type_name') == str(name):
            return entry['hash_string']
    raise MessageDefinitionError(f'{type_name}: {path} lists no hash for {name}')


def _duration(ns: int) -> dict:
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def qos_profile_dict(profile) -> dict:
    """One QoS profile (rclpy `QoSProfile`) as rosbag2 v9 writes it: string enums, durations as {sec, nsec}."""
    return {
        'history': profile.history.short_key,
        'depth': int(profile.depth),
        'reliability': profile.reliability.short_key,
        'durability': profile.durability.short_key,
        'deadline': _duration(profile.deadline.nanoseconds),
        'lifespan': _duration(profile.lifespan.nanoseconds),
        'liveliness': profile.liveliness.short_key,
        'liveliness_lease_duration': _duration(profile.liveliness_lease_duration.nanoseconds),
        'avoid_ros_namespace_conventions': bool(profile.avoid_ros_namespace_conventions),
    }


def qos_profiles_yaml(profiles: Iterable) -> str:
    """The `offered_qos_profiles` channel metadata for rclpy QoSProfiles: a YAML list ('[]' when none)."""
    return qos_dicts_yaml([qos_profile_dict(p) for p in profiles])


def qos_dicts_yaml(profile_dicts: Iterable[dict]) -> str:
    """The `offered_qos_profiles` channel metadata for `qos_profile_dict`s: a YAML list ('[]' when none)."""
    return yaml.safe_dump(list(profile_dicts), sort_keys=False, default_flow_style=False)


@dataclass(frozen=True)
class TopicRecord:
    """What the bag metadata says about one topic."""

    name: str
    type: str
    offered_qos_profiles: tuple = ()      # qos_profile_dict()s
    type_description_hash: str = ''
    message_count: int = 0


def bag_metadata(*, file_name: str, starting_time_ns: int, duration_ns: int, topics: Sequence[TopicRecord],
                 custom_data: dict[str, str], ros_distro: str = 'jazzy', compression_format: str = '',
                 compression_mode: str = '') -> dict:
    """The rosbag2 BagMetadata (version 9) of a single bare .mcap file, as a plain dict.

    `compression_format`/`compression_mode` describe rosbag2 *file/message* compression, so they stay empty for MCAP
    chunk compression (as rosbag2 writes them for `--storage-preset-profile zstd_fast`). custom_data must map str->str.
    """
    for key, value in custom_data.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError(f'custom_data must map str to str; {key!r}: {type(value).__name__}')
    message_count = sum(t.message_count for t in topics)
    return {
        'version': BAG_METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': int(duration_ns)},
        'starting_time': {'nanoseconds_since_epoch': int(starting_time_ns)},
        'message_count': message_count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': t.name, 'type': t.type, 'serialization_format': MESSAGE_ENCODING,
                                'offered_qos_profiles': list(t.offered_qos_profiles),
                                'type_description_hash': t.type_description_hash},
             'message_count': int(t.message_count)}
            for t in topics],
        'compression_format': compression_format,
        'compression_mode': compression_mode,
        'relative_file_paths': [file_name],
        'files': [{'path': file_name, 'starting_time': {'nanoseconds_since_epoch': int(starting_time_ns)},
                   'duration': {'nanoseconds': int(duration_ns)}, 'message_count': message_count}],
        'custom_data': dict(custom_data),
        'ros_distro': ros_distro,
    }


def bag_metadata_yaml(metadata: dict) -> str:
    """`serialized_metadata`: the BagMetadata YAML in rosbag2's field order (not wrapped in rosbag2_bagfile_information,
    which only metadata.yaml of a bag directory has)."""
    return yaml.safe_dump(metadata, sort_keys=False, default_flow_style=False, allow_unicode=True)


# ---------------------------------------------------------------------------------------------------------------
# The ninode_ros session: its topics and what the recorder stores about it in custom_data (str -> str).

CONTROLLER_NAMESPACE = f'/{CONTROLLER_NODE}/'
# "name:type" entries, the recorder's default `topics` parameter (the controller report is added by the recorder).
DEFAULT_SESSION_TOPICS = tuple(f'{topic}:{type_name}' for topic, type_name in TOPIC_TYPES.items()
                               if topic != CONTROLLER_REPORT_TOPIC)
# Name of the metadata record the recorder writes when it starts (so a killed recording keeps it); the `rosbag2`
# record written on close carries the same custom_data.
SESSION_METADATA_RECORD = 'ninode_session'
ROSBAG2_METADATA_RECORD = 'rosbag2'

KEY_FORMAT = 'ninode.format'
FORMAT_VERSION = 'ninode_ros session 1'
KEY_START_NS = 'ninode.session_start_ns'
KEY_START_UTC = 'ninode.session_start_utc'
KEY_END_NS = 'ninode.session_end_ns'
KEY_TOPICS = 'ninode.topics'                                  # JSON list of "name:type"
KEY_PLANT_FILE = 'ninode.plant_params_file'
KEY_PLANT_YAML = 'ninode.plant_params_yaml'                   # the file's text, verbatim
KEY_PLANT_DESCRIPTION = 'ninode.plant_description'            # JSON of ChainDescription.to_dict()
KEY_PLANT_HASH = 'ninode.plant_content_hash'                  # ChainDescription.content_hash()
KEY_CONTROLLER_FILE = 'ninode.controller_params_file'
KEY_CONTROLLER_SHA256 = 'ninode.controller_params_sha256'     # sha256 of the file bytes
KEY_CONTROLLER_CERTIFICATE = 'ninode.controller_certificate'  # JSON of controller.certificate, if in the file
KEY_CONTROLLER_METADATA = 'ninode.controller_metadata'        # JSON of controller.metadata, if in the file
KEY_CONTROLLER_HASH = 'ninode.controller_content_hash'        # controller.content_hash, if in the file
KEY_PACKAGE_VERSION = 'ninode.package_version'                # ninode_ros version of the recording process
KEY_SESSION_ID = 'ninode.session_id'                          # the session's id ('' or absent: none)
# Written on close from the controller's own report (/ninode_controller/report), when the recorder got one:
KEY_CONTROLLER_REPORT = 'ninode.controller_report'            # the report's JSON, verbatim
KEY_CONTROLLER_MODE = 'ninode.controller_mode'                # 'realtime' | 'lockstep'
KEY_CONTROLLER_H = 'ninode.controller_h'                      # the controller step h in s, repr(float)
KEY_CONTROLLER_Z = 'ninode.controller_z'                      # JSON list of the constant extra input (when z_dim > 0)
# The keys only the closing rosbag2 record may hold; every other key is in both records, with the same value.
CLOSING_ONLY_KEYS = frozenset({KEY_END_NS, KEY_CONTROLLER_REPORT, KEY_CONTROLLER_MODE, KEY_CONTROLLER_H,
                               KEY_CONTROLLER_Z})


class SessionDescriptionError(ValueError):
    """A parameter file the recorder was pointed at cannot be described; the message names file and problem."""


def parse_topic_entry(entry: str) -> tuple[str, str]:
    """'name:type' -> (name, type), e.g. '/joint_states:sensor_msgs/msg/JointState'. ValueError naming the entry."""
    name, sep, type_name = entry.partition(':')
    name, type_name = name.strip(), type_name.strip()
    if not sep or not name.startswith('/') or not type_name:
        raise ValueError(f'topic entry {entry!r}: expected "/topic_name:package/msg/Type"')
    try:
        TypeName.parse(type_name)
    except MessageDefinitionError as e:
        raise ValueError(f'topic entry {entry!r}: {e}') from None
    return name, type_name


def _json(value) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def plant_description(path) -> dict[str, str]:
    """custom_data entries describing the plant parameter file: path, text, chain fields, content hash."""
    path = Path(path)
    try:
        chain = load_plant(path)       # bounded: at most MAX_PLANT_FILE_BYTES, UTF-8
        text = read_file_bytes(path, MAX_PLANT_FILE_BYTES).decode('utf-8')
    except (ParameterFileError, UnicodeDecodeError) as e:
        raise SessionDescriptionError(f'plant_params_file {path}: {e}') from None
    except PlantDescriptionError as e:
        raise SessionDescriptionError(f'plant_params_file: {e}') from None
    return {KEY_PLANT_FILE: str(path.resolve()), KEY_PLANT_YAML: text,
            KEY_PLANT_DESCRIPTION: _json(chain.to_dict()), KEY_PLANT_HASH: chain.content_hash()}


def controller_description(path) -> dict[str, str]:
    """custom_data entries for the controller parameter file: path and sha256 of its bytes (the file must exist);
    plus, when the file is a ROS 2 params YAML whose `ninode_controller` node has them under its `controller`
    namespace, its `certificate`, `metadata` and `content_hash`. A file without them is described by its hash alone.
    """
    path = Path(path)
    try:
        data = read_file_bytes(path)
    except ParameterFileError as e:
        raise SessionDescriptionError(f'controller_params_file {e}') from None
    out = {KEY_CONTROLLER_FILE: str(path.resolve()), KEY_CONTROLLER_SHA256: hashlib.sha256(data).hexdigest()}
    try:      # read as the controller node reads it (rcl), never by a second parser
        params = nested(read_parameters(path, '/' + CONTROLLER_NODE))
    except ParameterFileError:
        return out
    controller = params.get('controller') if isinstance(params.get('controller'), dict) else params
    for field, key in (('certificate', KEY_CONTROLLER_CERTIFICATE), ('metadata', KEY_CONTROLLER_METADATA)):
        if controller.get(field) is not None:
            out[key] = _json(controller[field])
    content_hash = controller.get('content_hash')
    if content_hash is None and isinstance(controller.get('metadata'), dict):
        content_hash = controller['metadata'].get('content_hash')
    if content_hash is not None:
        out[KEY_CONTROLLER_HASH] = str(content_hash)
    return out


def package_version() -> str:
    """The installed ninode_ros distribution's version, or 'unknown' (e.g. run from a source tree, not installed).

    A content hash pins the weights, not the code that runs them: the version recorded beside it tells replay
    --verify which release produced a session."""
    try:
        return metadata.version('ninode_ros')
    except metadata.PackageNotFoundError:
        return 'unknown'


def session_custom_data(*, start_ns: int, topics: Sequence[str], plant_params_file=None,
                        controller_params_file=None, session_id: str = '') -> dict[str, str]:
    """Everything the recorder stores about a session at its start (SessionDescriptionError for an unusable file)."""
    seconds, ns = divmod(int(start_ns), 1_000_000_000)
    start_utc = datetime.datetime.fromtimestamp(seconds, datetime.UTC).replace(microsecond=ns // 1000)
    out = {KEY_FORMAT: FORMAT_VERSION, KEY_START_NS: str(int(start_ns)),
           KEY_START_UTC: start_utc.isoformat(timespec='microseconds'), KEY_TOPICS: _json(list(topics)),
           KEY_PACKAGE_VERSION: package_version()}
    if session_id:
        out[KEY_SESSION_ID] = session_id
    if plant_params_file:
        out.update(plant_description(plant_params_file))
    if controller_params_file:
        out.update(controller_description(controller_params_file))
    return out
