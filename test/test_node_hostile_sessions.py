"""Two sessions on ONE ROS domain: plant + controller pairs with different session_ids, and a recorder of one of
them. Each controller must answer only its own plant (each run equals an isolated run, computed offline), the
plants ignore the other session's commands, the controllers the other plant's states and report, and the recorder
keeps only its session's joint states, arrays and report.
"""
import json
import re
import signal

import jax
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool

from ninode_ros.files.controller_file import save_controller
from ninode_ros.interface import CONTROLLER_REPORT_TOPIC, PLANT_REPORT_TOPIC, SET_PAUSE_SERVICE
from ninode_ros.model import controllers
from ninode_ros.ros.env import Participant, stop_process
from plant_sim.chain import load_chain
from plant_sim.dynamics import plant_eta
from plant_sim.plant_report import PlantReport

from support import (
    PROCESS_TIMEOUT,
    QOS,
    REPORT_QOS,
    offline,
    plant_summary,
    stamp_ns,
    start_controller,
    start_plant,
    start_recorder,
    summary_of,
)

N_STEPS = 600      # ~0.5-1.5 s of lockstep each; both plants start paused and are resumed together
INITIAL = {'a': None, 'b': [-1.0, 0.5, 2.0]}      # session b: another initial state (same plant hash)


def recorded(path):
    """topic -> decoded messages of an MCAP file, in log order."""
    out = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, message in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(message)
    return out


def first_of_each_stamp(states):
    out = []
    for s in states:
        if not out or stamp_ns(s) != stamp_ns(out[-1]):
            out.append(s)
    return out


def test_two_sessions_share_a_domain_without_crosstalk(ros_env, tmp_path, plant_params):
    chain = load_chain(plant_params)
    params = controllers.init_controller('ninode', {'n': 3}, 0, plant_eta(chain))
    controller_file = tmp_path / 'ninode.yaml'
    save_controller(controller_file, params, plant=chain)
    output = tmp_path / 'session_a.mcap'
    with Participant('probe', ros_env) as probe:
        states = {'a': [], 'b': [], 'other': []}
        probe.node.create_subscription(
            JointState, '/joint_states', lambda m: states.get(m.header.frame_id, states['other']).append(m), QOS)
        ready = set()
        probe.node.create_subscription(String, CONTROLLER_REPORT_TOPIC,
                                       lambda m: ready.add(json.loads(m.data)['session_id']), REPORT_QOS)
        recorder = start_recorder(ros_env, tmp_path, output, 'session_id:=a')
        ctrls = {sid: start_controller(ros_env, controller_file, 'mode:=lockstep', f'session_id:={sid}',
                                       plant=plant_params) for sid in INITIAL}
        # both plants start paused (each its own set_pause service) and step only once both controllers are ready:
        # the two runs overlap however far apart the controllers become ready, so each side sees the other's messages
        plants = {sid: start_plant(ros_env, plant_params, 'mode:=lockstep', f'max_steps:={N_STEPS}',
                                   f'session_id:={sid}', 'start_paused:=true',
                                   *([f'chain.initial_positions:={q0}'] if q0 else []),
                                   remaps=[f'{SET_PAUSE_SERVICE}:=/plant_{sid}/set_pause'])
                  for sid, q0 in INITIAL.items()}
        try:
            probe.wait_for(lambda: ready >= set(INITIAL) or any(p.poll() is not None for p in (*ctrls.values(),
                                                                                               *plants.values())),
                           240, 'both controllers ready')
            for sid in INITIAL:
                assert probe.call(SetBool, f'/plant_{sid}/set_pause', SetBool.Request(data=False)).success, sid
            probe.wait_for(lambda: all(p.poll() is not None for p in plants.values())
                           or any(c.poll() is not None for c in ctrls.values()), 240, 'both lockstep runs')
            assert [p.wait(30) for p in plants.values()] == [0, 0], [p.stdout.read() for p in plants.values()]
            probe.spin_for(0.5)
        finally:
            codes = {sid: stop_process(c) for sid, c in ctrls.items()}
            for p in plants.values():
                stop_process(p)
            recorder.send_signal(signal.SIGINT)
            recorder.wait(PROCESS_TIMEOUT)
    ctrl_out = {sid: c.stdout.read() for sid, c in ctrls.items()}
    plant_out = {sid: p.stdout.read() for sid, p in plants.items()}
    assert codes == {'a': 0, 'b': 0}, ctrl_out
    assert not states['other']

    step = jax.jit(lambda x2, q: controllers.step(params, x2, q, None, chain.timestep))
    for sid, q0 in INITIAL.items():
        run = first_of_each_stamp(states[sid])
        assert len(run) == N_STEPS + 1, (sid, len(run), plant_out[sid][-2000:])
        q = np.array([s.position for s in run])
        effort = np.array([s.effort for s in run[1:]])
        # the isolated closed loop, offline: each force = the controller's step on this plant's own measurement
        x2, expected = controllers.initial_state(params), []
        for k in range(N_STEPS):
            x2, force = step(x2, q[k])
            expected.append(np.asarray(force))
        np.testing.assert_allclose(effort, np.array(expected), rtol=1e-9, atol=1e-15)
        own_chain = chain if q0 is None else chain.with_initial_state(q0)
        np.testing.assert_array_equal(q, offline(own_chain, effort)[0])
    for sid in INITIAL:      # and each side saw the other session's messages (so the test did test something)
        summary = summary_of(ctrl_out[sid])
        assert summary['foreign_measurements'] > 0 and summary['foreign_reports'] == 1, summary
        assert summary['plant_reports'] == 1 and summary['session_id'] == sid
        assert plant_summary(plant_out[sid])['foreign'] > 0, plant_out[sid][-1500:]

    # the recorder of session a: only a's joint states, commands, controller states and report
    log = (tmp_path / 'recorder.log').read_text()
    dropped = json.loads(re.search(r'foreign dropped (\{.*?\})', log).group(1))
    for topic in ('/joint_states', '/ninode_controller/commands', '/ninode_controller/state', PLANT_REPORT_TOPIC):
        assert dropped[topic] > 0, (topic, log)
    messages = recorded(output)
    assert {m.header.frame_id for m in messages['/joint_states']} == {'a'}
    recorded_run = first_of_each_stamp(messages['/joint_states'])
    probe_run = first_of_each_stamp(states['a'])
    assert [stamp_ns(s) for s in recorded_run] == [stamp_ns(s) for s in probe_run[-len(recorded_run):]]
    assert len(recorded_run) >= N_STEPS
    for topic in ('/ninode_controller/commands', '/ninode_controller/state'):
        assert {tuple(d.label for d in m.layout.dim) for m in messages[topic]} == {('a',)}, topic
    assert len(messages['/ninode_controller/commands']) >= N_STEPS
    reports = [PlantReport.from_json(m.data) for m in messages[PLANT_REPORT_TOPIC]]
    assert [r.session_id for r in reports] == ['a'] and reports[0].chain == chain


def test_session_filter_reads_only_the_bytes_it_needs(plant_params):
    """The recorder's raw-CDR session test against real serialized messages of each kind."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String

    from ninode_ros.ros.recorder_node import session_filter
    js = JointState()
    js.header.frame_id = 'a'
    js.name = ['mass_1']
    js.position = [1.0]
    of_a = session_filter('/joint_states', 'sensor_msgs/msg/JointState', 'a')
    assert of_a(serialize_message(js))
    for other in ('', 'ab', 'b'):
        js.header.frame_id = other
        assert not of_a(serialize_message(js)), other

    def array(label):
        dims = [] if label is None else [MultiArrayDimension(label=label, size=1, stride=1)]
        return serialize_message(Float64MultiArray(layout=MultiArrayLayout(dim=dims), data=[1.0]))
    of_a = session_filter('/ninode_controller/commands', 'std_msgs/msg/Float64MultiArray', 'a')
    assert of_a(array('a')) and not of_a(array(None)) and not of_a(array('b')) and not of_a(array('a2'))
    assert not of_a(b'\x00\x01\x00\x00')       # truncated: not of the session

    of_a = session_filter(PLANT_REPORT_TOPIC, 'std_msgs/msg/String', 'a')
    chain = load_chain(plant_params)
    assert of_a(serialize_message(String(data=PlantReport(chain, 'a').to_json())))
    assert not of_a(serialize_message(String(data=PlantReport(chain, 'b').to_json())))
    assert of_a(serialize_message(String(data='not json')))          # unreadable: kept as evidence
    assert session_filter('/clock', 'rosgraph_msgs/msg/Clock', 'a') is None
