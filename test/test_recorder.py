"""The recorder as a real ROS 2 process, fed by a real publisher process (test/session_publisher.py).

Pinned: the file is rosbag2-compatible (rosbags and mcap_ros2 decode every message; the rosbag2 record is BagMetadata
v9; channels carry the offered QoS and type hash), SIGTERM/SIGINT close a valid file, kill -9 keeps every flushed
chunk, every message the reliable topics carried is recorded with its exact bytes, bad parameters fail loudly.
"""
import hashlib
import json
import shutil
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from ninode_ros.interface import PLANT_REPORT_TOPIC
from ninode_ros.ros.env import Participant, stop_process
from ninode_ros.ros.recorder_node import MAX_TICK_PERIOD, adapted_qos, tick_count
from ninode_ros.sessions import schema as ms
from ninode_ros.sessions.reader import read_session
from plant_sim.chain import load_chain
from plant_sim.plant_report import PlantReport

import session_publisher
from support import PROCESS_TIMEOUT, REPO, assert_matches_mcap_ros2, start_plant, start_recorder

pytestmark = pytest.mark.usefixtures('ament_prefix')     # for sessions.schema in this process
RELIABLE_TOPICS = ('/ninode_controller/commands', '/ninode_controller/state', '/ninode_controller/storage')


def start_publisher(ros_env, duration):
    return subprocess.Popen([sys.executable, str(REPO / 'test/session_publisher.py'), '--duration', str(duration),
                             '--rate', '200'], env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def published_counts(output: str) -> dict:
    counts = {}
    for line in output.splitlines():
        if line.startswith('published '):
            _, topic, count = line.split()
            counts[topic] = int(count)
    return counts


def stop(process, sig, tmp_path):
    process.send_signal(sig)
    rc = process.wait(timeout=PROCESS_TIMEOUT)
    return rc, (tmp_path / 'recorder.log').read_text()


def assert_values_of_ticks(session, topic, ticks):
    """The recorded messages of `topic` are exactly the publisher's messages number `ticks`."""
    s = session[topic]
    if topic == '/joint_states':
        expected = [session_publisher.joint_state(int(k)) for k in ticks]
        assert np.array_equal(s.positions, np.array([list(m.position) for m in expected]))
        assert np.array_equal(s.velocities, np.array([list(m.velocity) for m in expected]))
        assert s.names == tuple(session_publisher.JOINTS)
    elif topic == '/ninode_controller/commands':
        assert np.array_equal(s.forces, np.array([list(session_publisher.command(int(k)).data) for k in ticks]))
    elif topic == '/ninode_controller/state':
        assert np.array_equal(s.data, np.repeat(np.asarray(ticks, float)[:, None], 4, axis=1))
    elif topic == '/ninode_controller/storage':
        assert np.array_equal(s.data, np.asarray(ticks) * 0.5)


def ticks_from_stamps(stamp_ns):
    return stamp_ns // 1_000_000   # the publisher stamps message k with k ms


def test_records_session_and_closes_valid_file_on_sigterm(ros_env, tmp_path, plant_params):
    controller = tmp_path / 'controller.yaml'
    certificate = {'eta': 3.25, 'certified': True}
    controller.write_text(yaml.safe_dump({'ninode_controller': {'ros__parameters': {'controller': {
        'kind': 'ninode', 'certificate': certificate}}}}))
    output = tmp_path / 'out' / 'session.mcap'
    recorder = start_recorder(ros_env, tmp_path, output, f'plant_params_file:={plant_params}',
                              f'controller_params_file:={controller}')
    publisher = start_publisher(ros_env, duration=2.0)
    pub_out, _ = publisher.communicate(timeout=PROCESS_TIMEOUT)
    assert publisher.returncode == 0 and 'subscribed' in pub_out, pub_out
    published = published_counts(pub_out)
    time.sleep(0.5)  # let the last messages arrive (losing them would only shorten best-effort topics)
    rc, log = stop(recorder, signal.SIGTERM, tmp_path)
    assert rc == 0, log
    assert 'Traceback' not in log, log

    with warnings.catch_warnings():
        warnings.simplefilter('error')    # a complete file reads without any warning
        session = read_session(output)
    assert session.recovery.complete
    # every message of a reliable topic published after the recorder subscribed, in order, exact values
    for topic in RELIABLE_TOPICS:
        assert len(session[topic]) == published[topic] > 100, (topic, published)
        assert_values_of_ticks(session, topic, np.arange(published[topic]))
    for topic in ('/joint_states', '/clock'):   # best effort: whatever arrived, in order, exact values
        ticks = ticks_from_stamps(session[topic].stamp_ns)
        assert 0 < len(ticks) <= published[topic] and np.all(np.diff(ticks) > 0)
    assert_values_of_ticks(session, '/joint_states', ticks_from_stamps(session.joint_states.stamp_ns))
    assert '/ninode_controller/tick_time' not in session.topics   # never published, so never subscribed
    for s in session.topics.values():
        assert np.array_equal(s.sequence, np.arange(len(s)))
        assert np.all(s.log_time > session.metadata.start_ns) and np.all(s.publish_time > session.metadata.start_ns)

    with open(output, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header, summary = reader.get_header(), reader.get_summary()
        assert header.profile == 'ros2'
        assert summary.statistics.message_count == sum(len(s) for s in session.topics.values())
        assert summary.statistics.chunk_count >= 1
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg' and schema.data.decode() == ms.message_definition(schema.name)
        channels = {c.topic: c for c in summary.channels.values()}
        for topic, channel in channels.items():
            assert channel.message_encoding == 'cdr'
            assert channel.metadata['topic_type_hash'] == ms.type_hash(summary.schemas[channel.schema_id].name)
            offered = yaml.safe_load(channel.metadata['offered_qos_profiles'])
            expected = 'reliable' if topic in RELIABLE_TOPICS else 'best_effort'
            assert [p['reliability'] for p in offered] == [expected], (topic, offered)
        # mcap_ros2 decodes every message, and the fast path agrees with it on every one
        decoded = list(reader.iter_decoded_messages(log_time_order=False))
        assert len(decoded) == summary.statistics.message_count
        assert all(message.data[:4] == b'\x00\x01\x00\x00' for _, _, message, _ in decoded)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert_matches_mcap_ros2(session, output)

    # the rosbag2 record is BagMetadata v9 with our custom_data
    bag = yaml.safe_load(metadata['rosbag2']['serialized_metadata'])
    assert bag['version'] == 9 and bag['storage_identifier'] == 'mcap' and bag['ros_distro'] == 'jazzy'
    assert bag['relative_file_paths'] == ['session.mcap'] and bag['files'][0]['path'] == 'session.mcap'
    assert bag['message_count'] == summary.statistics.message_count == bag['files'][0]['message_count']
    assert bag['starting_time']['nanoseconds_since_epoch'] == summary.statistics.message_start_time
    assert bag['duration']['nanoseconds'] == (summary.statistics.message_end_time
                                             - summary.statistics.message_start_time)
    topics = {t['topic_metadata']['name']: t for t in bag['topics_with_message_count']}
    assert {name: t['message_count'] for name, t in topics.items()} == {n: len(s) for n, s in session.topics.items()}
    assert topics['/joint_states']['topic_metadata']['offered_qos_profiles'][0]['reliability'] == 'best_effort'
    custom = bag['custom_data']
    assert metadata[ms.SESSION_METADATA_RECORD].items() <= custom.items()
    assert custom[ms.KEY_PLANT_YAML] == plant_params.read_text()
    assert custom[ms.KEY_PLANT_HASH] == load_chain(plant_params).content_hash()
    assert custom[ms.KEY_CONTROLLER_SHA256] == hashlib.sha256(controller.read_bytes()).hexdigest()
    assert json.loads(custom[ms.KEY_CONTROLLER_CERTIFICATE]) == certificate
    assert session.metadata.controller_certificate == certificate
    assert session.metadata.plant_chain() == load_chain(plant_params)

    # rosbags decodes every message, as a bare file and as a rosbag2 directory with this metadata
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([output], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        n = sum(1 for c, _, raw in r.messages() if r.deserialize(raw, c.msgtype) is not None)
    assert n == summary.statistics.message_count
    bag_dir = tmp_path / 'bag'
    bag_dir.mkdir()
    shutil.copy(output, bag_dir / 'session.mcap')
    (bag_dir / 'metadata.yaml').write_text(yaml.safe_dump({'rosbag2_bagfile_information': bag}))
    with Reader(bag_dir) as r:
        assert r.message_count == n and r.ros_distro == "jazzy" and r.duration == bag["duration"]["nanoseconds"] + 1
        qos = {c.topic: c.ext.offered_qos_profiles[0].reliability.name for c in r.connections}
        assert qos['/joint_states'] == 'BEST_EFFORT' and qos['/ninode_controller/commands'] == 'RELIABLE'


def test_kill_9_keeps_every_flushed_chunk(ros_env, tmp_path):
    output = tmp_path / 'killed.mcap'
    recorder = start_recorder(ros_env, tmp_path, output)
    publisher = start_publisher(ros_env, duration=8.0)
    first_second = None
    for line in publisher.stdout:
        if line.startswith('first second '):
            first_second = int(line.split()[-1])
            break
    assert first_second, 'publisher did not start'
    time.sleep(1.6)   # > 2 s after publishing began: the first second was flushed at least once since
    recorder.send_signal(signal.SIGKILL)
    recorder.wait(timeout=PROCESS_TIMEOUT)
    publisher.terminate()
    publisher.communicate(timeout=PROCESS_TIMEOUT)

    with pytest.warns(UserWarning, match=r'incomplete session file .*recovered \d+ messages in \d+ chunks'):
        session = read_session(output)
    assert not session.recovery.complete and session.recovery.chunks >= 1
    assert session.metadata.start_ns is not None   # the session description survives the kill
    for topic in RELIABLE_TOPICS:
        assert len(session[topic]) >= first_second, (topic, len(session[topic]), first_second)
        assert_values_of_ticks(session, topic, np.arange(len(session[topic])))
    ticks = ticks_from_stamps(session.joint_states.stamp_ns)
    assert len(ticks) >= first_second and np.all(np.diff(ticks) > 0)
    assert_values_of_ticks(session, '/joint_states', ticks)


def test_sigint_closes_a_valid_empty_session(ros_env, tmp_path):
    output = tmp_path / 'empty.mcap'
    recorder = start_recorder(ros_env, tmp_path, output, 'flush_period:=0.2')
    deadline = time.monotonic() + PROCESS_TIMEOUT
    while 'recording' not in (tmp_path / 'recorder.log').read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    rc, log = stop(recorder, signal.SIGINT, tmp_path)
    assert rc == 0 and 'Traceback' not in log, log
    session = read_session(output)
    assert session.recovery.complete and session.topics == {}
    assert session.metadata.rosbag2['message_count'] == 0 and session.metadata.start_ns <= session.metadata.end_ns
    from rosbags.highlevel import AnyReader
    with AnyReader([output]) as r:
        assert r.message_count == 0


@pytest.mark.parametrize('params, problem', [
    (['topics:=["joint_states:sensor_msgs/msg/JointState"]'], 'topic entry'),
    (['topics:=["/x:nonexistent_msgs/msg/Thing"]'], 'nonexistent_msgs'),
    (['plant_params_file:=/nonexistent/plant.yaml'], '/nonexistent/plant.yaml: cannot read'),
    (['flush_period:=2.0'], 'flush_period'),
    (['flush_period:=0.000000001'], 'flush_period = 1e-09 s: must be in [0.01, 1.0]'),
    ([], 'exists'),
])
def test_bad_parameters_fail_before_recording(ros_env, tmp_path, params, problem):
    output = tmp_path / 'session.mcap'
    if problem == 'exists':
        output.write_bytes(b'an earlier session')
    recorder = start_recorder(ros_env, tmp_path, output, *params)
    rc = recorder.wait(timeout=PROCESS_TIMEOUT)
    log = (tmp_path / 'recorder.log').read_text()
    assert rc == 2 and problem in log and 'recorder: error: ' in log and 'Traceback' not in log, log
    if problem == 'exists':
        assert output.read_bytes() == b'an earlier session'
    else:
        assert not output.exists()


def test_subscription_qos_adapts_to_publishers():
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    assert adapted_qos([reliable, latched], 50).reliability == ReliabilityPolicy.RELIABLE
    assert adapted_qos([reliable, latched], 50).durability == DurabilityPolicy.VOLATILE
    assert adapted_qos([latched], 50).durability == DurabilityPolicy.TRANSIENT_LOCAL
    mixed = adapted_qos([reliable, qos_profile_sensor_data], 50)
    assert mixed.reliability == ReliabilityPolicy.BEST_EFFORT and mixed.depth == 50
    assert adapted_qos([], 50).durability == DurabilityPolicy.VOLATILE


def test_a_recorder_started_after_the_plant_records_its_report(ros_env, tmp_path, plant_params):
    """The plant publishes its report once, at start; a recorder that starts later subscribes transient local (as
    every publisher offers it) and records it with that offered QoS."""
    output = tmp_path / 'late.mcap'
    plant = start_plant(ros_env, plant_params, 'start_paused:=true', 'session_id:=late')
    try:
        with Participant('probe', ros_env) as probe:
            probe.wait_for(lambda: bool(probe.endpoint_nodes(PLANT_REPORT_TOPIC)[0]) or plant.poll() is not None,
                           PROCESS_TIMEOUT, 'the plant report publisher')
        assert plant.poll() is None
        recorder = start_recorder(ros_env, tmp_path, output)
        subscribed = f'{PLANT_REPORT_TOPIC} (std_msgs/msg/String): subscribed reliable, transient_local'
        deadline = time.monotonic() + PROCESS_TIMEOUT
        while subscribed not in (tmp_path / 'recorder.log').read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        rc, log = stop(recorder, signal.SIGINT, tmp_path)
    finally:
        stop_process(plant)
    assert rc == 0 and subscribed in log, log
    with open(output, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        reports = [(channel, message) for _, channel, _, message in reader.iter_decoded_messages()
                   if channel.topic == PLANT_REPORT_TOPIC]
    assert len(reports) == 1, log
    channel, message = reports[0]
    report = PlantReport.from_json(message.data)
    assert report.chain == load_chain(plant_params) and report.session_id == 'late'
    offered = yaml.safe_load(channel.metadata['offered_qos_profiles'])
    assert [(p['reliability'], p['durability']) for p in offered] == [('reliable', 'transient_local')]


def test_a_volatile_publisher_joining_a_transient_local_topic_is_recorded(ros_env, tmp_path):
    """A transient-local subscription does not match a volatile publisher: when one appears, the recorder
    resubscribes volatile (as rosbag2 adapts), so its messages are recorded too; the transient-local message, which
    may still be on its way to the old subscription, is not lost, and a message both subscriptions take is written
    once."""
    from std_msgs.msg import String
    output = tmp_path / 'mixed.mcap'
    latched_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
    log_file = tmp_path / 'recorder.log'

    def wait_for_log(text):
        deadline = time.monotonic() + PROCESS_TIMEOUT
        while text not in log_file.read_text() and time.monotonic() < deadline:
            probe.spin_for(0.1)
        assert text in log_file.read_text(), log_file.read_text()

    with Participant('probe', ros_env) as probe:
        latched = probe.node.create_publisher(String, PLANT_REPORT_TOPIC, latched_qos)
        latched.publish(String(data='from the transient-local publisher'))
        recorder = start_recorder(ros_env, tmp_path, output, f'topics:=["{PLANT_REPORT_TOPIC}:std_msgs/msg/String"]')
        try:
            wait_for_log('subscribed reliable, transient_local')
            volatile = probe.node.create_publisher(String, PLANT_REPORT_TOPIC,
                                                   QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
            wait_for_log('resubscribing reliable, volatile')
            probe.wait_for(lambda: volatile.get_subscription_count() > 0, PROCESS_TIMEOUT, 'the new subscription')
            probe.spin_for(0.3)
            volatile.publish(String(data='from the volatile publisher'))
            latched.publish(String(data='again from the transient-local publisher'))
            probe.spin_for(1.0)
        finally:
            rc, log = stop(recorder, signal.SIGINT, tmp_path)
    assert rc == 0, log
    with open(output, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        data = [message.data for _, _, _, message in reader.iter_decoded_messages()]
    assert sorted(data) == sorted(['from the transient-local publisher', 'from the volatile publisher',
                                   'again from the transient-local publisher']), log


@pytest.mark.parametrize('flush_period', [0.01, 0.05, 0.1, 0.1000001, 0.2, 0.33, 0.5, 0.999, 1.0])
def test_the_recorders_ticks_divide_the_flush_period_into_the_fewest_ticks_of_at_most_the_tick_period(flush_period):
    ticks = tick_count(flush_period)
    assert flush_period / ticks <= MAX_TICK_PERIOD * (1 + 1e-9)            # discovery and takes often enough
    assert ticks == 1 or flush_period / (ticks - 1) > MAX_TICK_PERIOD      # no more wake-ups than needed
