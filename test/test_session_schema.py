"""sessions.schema reproduces what rosbag2 writes: schema text, type hash, QoS YAML, BagMetadata v9, session
custom_data."""
import hashlib
import importlib.metadata
import json
from pathlib import Path

import pytest
import yaml
from rclpy.duration import Infinite
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from ninode_ros.sessions import schema as ms
from plant_sim.chain import load_chain

from support import VENV

pytestmark = pytest.mark.usefixtures('ament_prefix')
SHARE = VENV / 'share'
DELIM = '\n' + '=' * 80 + '\n'


def _msg(pkg, name):
    return (SHARE / pkg / 'msg' / f'{name}.msg').read_text()


def test_joint_state_definition_is_rosbag2_concatenation():
    expected = (_msg('sensor_msgs', 'JointState')
                + DELIM + 'MSG: std_msgs/Header\n' + _msg('std_msgs', 'Header')
                + DELIM + 'MSG: builtin_interfaces/Time\n' + _msg('builtin_interfaces', 'Time'))
    assert ms.message_definition('sensor_msgs/msg/JointState') == expected
    assert ms.message_definition('sensor_msgs/JointState') == expected


def test_float64_multi_array_dependencies_resolve_in_own_package_depth_first():
    expected = (_msg('std_msgs', 'Float64MultiArray')
                + DELIM + 'MSG: std_msgs/MultiArrayLayout\n' + _msg('std_msgs', 'MultiArrayLayout')
                + DELIM + 'MSG: std_msgs/MultiArrayDimension\n' + _msg('std_msgs', 'MultiArrayDimension'))
    assert ms.message_definition('std_msgs/msg/Float64MultiArray') == expected
    assert ms.message_definition('std_msgs/msg/Float64') == _msg('std_msgs', 'Float64')


def _fake_prefix(root: Path, files: dict) -> Path:
    (root / 'share/ament_index/resource_index/packages').mkdir(parents=True)
    (root / 'share/ament_index/resource_index/packages/pkg_a').write_text('')
    (root / 'share/pkg_a/msg').mkdir(parents=True)
    for name, text in files.items():
        (root / 'share/pkg_a/msg' / f'{name}.msg').write_text(text)
    return root


def test_dependencies_depth_first_sorted_each_written_once(tmp_path):
    files = {
        'Root': '# root comment\npkg_a/Zeta z\nAlpha a   # relative name\npkg_a/Alpha[] more\nint32 X=3\n',
        'Alpha': 'pkg_a/Zeta[<=4] zs\nBeta b\n',
        'Beta': 'string<=8 s\nfloat64 v\n',
        'Zeta': 'uint8 u\n',
    }
    prefix = _fake_prefix(tmp_path / 'prefix', files)
    expected = (files['Root'] + DELIM + 'MSG: pkg_a/Alpha\n' + files['Alpha']
                + DELIM + 'MSG: pkg_a/Beta\n' + files['Beta']
                + DELIM + 'MSG: pkg_a/Zeta\n' + files['Zeta'])
    assert ms.message_definition('pkg_a/msg/Root', prefixes=[prefix]) == expected


def test_schemas_parse_in_mcap_ros2_and_rosbags():
    from mcap_ros2._dynamic import generate_dynamic
    from rosbags.typesys import get_types_from_msg
    for entry in ms.DEFAULT_SESSION_TOPICS:
        _, type_name = ms.parse_topic_entry(entry)
        text = ms.message_definition(type_name)
        assert type_name in generate_dynamic(type_name, text)
        assert type_name in get_types_from_msg(text, type_name)


def test_missing_definitions_name_the_problem(tmp_path, monkeypatch):
    with pytest.raises(ms.MessageDefinitionError, match='nonexistent_msgs'):
        ms.message_definition('nonexistent_msgs/msg/Thing')
    with pytest.raises(ms.MessageDefinitionError, match='std_msgs/msg/NoSuchType'):
        ms.message_definition('std_msgs/msg/NoSuchType')
    with pytest.raises(ms.MessageDefinitionError, match='not a ROS message type'):
        ms.message_definition('JointState')
    monkeypatch.delenv('AMENT_PREFIX_PATH')
    with pytest.raises(ms.MessageDefinitionError, match='AMENT_PREFIX_PATH'):
        ms.message_definition('std_msgs/msg/Float64')


def test_type_hash_is_the_rihs01_of_the_json():
    for type_name in ('sensor_msgs/msg/JointState', 'rosgraph_msgs/msg/Clock', 'std_msgs/msg/Float64MultiArray'):
        pkg, _, name = type_name.split('/')
        doc = json.loads((SHARE / pkg / 'msg' / f'{name}.json').read_text())
        assert ms.type_hash(type_name) == doc['type_hashes'][0]['hash_string']
        assert ms.type_hash(type_name).startswith('RIHS01_')


def test_qos_yaml_is_rosbag2_v9_and_rosbags_reads_it():
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2.metadata import parse_qos
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL, deadline=Infinite)
    text = ms.qos_profiles_yaml([qos_profile_sensor_data, reliable])
    doc = yaml.safe_load(text)
    assert list(doc[0]) == ['history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan', 'liveliness',
                            'liveliness_lease_duration', 'avoid_ros_namespace_conventions']
    assert doc[0]['history'] == 'keep_last' and doc[0]['depth'] == 5 and doc[0]['reliability'] == 'best_effort'
    assert doc[1]['reliability'] == 'reliable' and doc[1]['durability'] == 'transient_local'
    assert doc[1]['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
    assert doc[1]['lifespan'] == {'sec': 0, 'nsec': 0}
    parsed = parse_qos(text)
    assert parsed[0].reliability == QosReliability.BEST_EFFORT and parsed[0].history == QosHistory.KEEP_LAST
    assert parsed[1].durability == QosDurability.TRANSIENT_LOCAL and parsed[1].deadline.nsec == 854775807
    assert ms.qos_profiles_yaml([]).strip() == '[]'


def test_bag_metadata_has_every_v9_field():
    topic = ms.TopicRecord('/joint_states', 'sensor_msgs/msg/JointState',
                           (ms.qos_profile_dict(qos_profile_sensor_data),), 'RIHS01_x', 7)
    other = ms.TopicRecord('/clock', 'rosgraph_msgs/msg/Clock', (), '', 3)
    meta = yaml.safe_load(ms.bag_metadata_yaml(ms.bag_metadata(
        file_name='s.mcap', starting_time_ns=10, duration_ns=5, topics=[topic, other], custom_data={'a': 'b: c'})))
    assert list(meta) == ['version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
                          'topics_with_message_count', 'compression_format', 'compression_mode',
                          'relative_file_paths', 'files', 'custom_data', 'ros_distro']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap' and meta['message_count'] == 10
    assert meta['duration'] == {'nanoseconds': 5} and meta['starting_time'] == {'nanoseconds_since_epoch': 10}
    t0 = meta['topics_with_message_count'][0]
    assert t0['message_count'] == 7
    assert t0['topic_metadata'] == {'name': '/joint_states', 'type': 'sensor_msgs/msg/JointState',
                                    'serialization_format': 'cdr',
                                    'offered_qos_profiles': [ms.qos_profile_dict(qos_profile_sensor_data)],
                                    'type_description_hash': 'RIHS01_x'}
    assert meta['files'] == [{'path': 's.mcap', 'starting_time': {'nanoseconds_since_epoch': 10},
                              'duration': {'nanoseconds': 5}, 'message_count': 10}]
    assert meta['relative_file_paths'] == ['s.mcap'] and meta['custom_data'] == {'a': 'b: c'}
    with pytest.raises(TypeError, match='custom_data'):
        ms.bag_metadata(file_name='s.mcap', starting_time_ns=0, duration_ns=0, topics=[], custom_data={'n': 1})


def test_topic_entries_parse_or_name_the_entry():
    assert ms.parse_topic_entry('/joint_states:sensor_msgs/msg/JointState') == ('/joint_states',
                                                                              'sensor_msgs/msg/JointState')
    for bad in ('joint_states:sensor_msgs/msg/JointState', '/joint_states', '/x:', '/x:not a type'):
        with pytest.raises(ValueError, match='topic entry|not a ROS message type'):
            ms.parse_topic_entry(bad)


def test_session_custom_data_describes_plant_and_controller(tmp_path, plant_params):
    controller = tmp_path / 'controller.yaml'
    certificate = {'eta': 12.5, 'margin': 0.25, 'certified': True}
    controller.write_text(yaml.safe_dump({'ninode_controller': {'ros__parameters': {
        'controller': {'kind': 'ninode', 'certificate': certificate, 'metadata': {'content_hash': 'abc123'}}}}}))
    custom = ms.session_custom_data(start_ns=1_700_000_000_123_456_789, topics=list(ms.DEFAULT_SESSION_TOPICS),
                                    plant_params_file=plant_params, controller_params_file=controller)
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in custom.items())
    assert custom[ms.KEY_START_NS] == '1700000000123456789'
    assert custom[ms.KEY_START_UTC].startswith('2023-11-14T22:13:20.123456')
    assert custom[ms.KEY_PACKAGE_VERSION] == importlib.metadata.version('ninode_ros')
    assert custom[ms.KEY_PLANT_YAML] == plant_params.read_text()
    chain = load_chain(plant_params)
    assert custom[ms.KEY_PLANT_HASH] == chain.content_hash()
    assert json.loads(custom[ms.KEY_PLANT_DESCRIPTION]) == chain.to_dict()
    assert custom[ms.KEY_CONTROLLER_SHA256] == hashlib.sha256(controller.read_bytes()).hexdigest()
    assert json.loads(custom[ms.KEY_CONTROLLER_CERTIFICATE]) == certificate
    assert custom[ms.KEY_CONTROLLER_HASH] == 'abc123'
    assert json.loads(custom[ms.KEY_TOPICS]) == list(ms.DEFAULT_SESSION_TOPICS)


def test_controller_file_without_certificate_is_described_by_its_hash(tmp_path):
    plain = tmp_path / 'plain.yaml'
    plain.write_text('not: [a, ros, params, file\n')
    custom = ms.controller_description(plain)
    assert set(custom) == {ms.KEY_CONTROLLER_FILE, ms.KEY_CONTROLLER_SHA256}
    with pytest.raises(ms.SessionDescriptionError, match='controller_params_file .*missing.yaml'):
        ms.controller_description(tmp_path / 'missing.yaml')


def test_bad_plant_file_names_the_problem(tmp_path):
    bad = tmp_path / 'plant.yaml'
    bad.write_text('plant:\n  ros__parameters:\n    chain:\n      masses: [1.0, -2.0]\n      k_linear: [1.0, 1.0]\n'
                   '      k_cubic: [0.0, 0.0]\n      timestep: 0.002\n')
    with pytest.raises(ms.SessionDescriptionError, match=r'masses\[1\]'):
        ms.plant_description(bad)
    with pytest.raises(ms.SessionDescriptionError, match='cannot read'):
        ms.plant_description(tmp_path / 'nope.yaml')
