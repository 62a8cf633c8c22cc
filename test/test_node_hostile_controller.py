"""The `ninode_controller` node under hostile or mistaken input: a running plant that is not the certified one, no
plant report, foreign and forged reports and measurements, implausible positions, duplicate joint names, old and
future stamps, a non-finite storage value, unknown parameters.

Controllers come from conftest's controller_files (random initialisation, certified for the paper's plant); every
process runs the installed executable on its own ROS_DOMAIN_ID.
"""
import dataclasses
import math
import subprocess

import jax
import numpy as np
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from ninode_ros.interface import PLANT_REPORT_TOPIC
from ninode_ros.model import controllers
from ninode_ros.ros.env import Participant, stop_process
from plant_sim.plant_report import PlantReport

from support import QOS, REPORT_QOS, controller_cmd, publish_report, start_controller, start_plant, summary_of

WEAK_SPRINGS = 'chain.k_linear:=[0.75, 0.5, 1.0]'      # the paper's springs / 20: eta 20x smaller


def weak(chain):
    return dataclasses.replace(chain, k_linear=(0.75, 0.5, 1.0))


def label_of(msg: Float64MultiArray):
    return tuple((d.label, d.size, d.stride) for d in msg.layout.dim)


def test_a_running_plant_other_than_the_certified_one_stops_the_controller(ros_env, controller_files):
    """Two sessions on one domain, each a lockstep plant that runs weaker springs than the controller was certified
    for (a -p override the plant file does not show): with plant_params_file the report's hash differs ('hash'); without
    one, the certificate re-checked on the reported eta fails ('cert'). Each controller exits 2 naming both plants,
    and no non-zero force is ever published."""
    with Participant('probe', ros_env) as probe:
        commands, states = [], []
        probe.node.create_subscription(Float64MultiArray, '/ninode_controller/commands', commands.append, QOS)
        probe.node.create_subscription(JointState, '/joint_states', states.append, QOS)
        ctrls = {'hash': start_controller(ros_env, controller_files['ninode'], 'mode:=lockstep', 'session_id:=hash',
                                          plant=controller_files['plant']),
                 'cert': start_controller(ros_env, controller_files['ninode'], 'mode:=lockstep', 'session_id:=cert')}
        plants = [start_plant(ros_env, controller_files['plant'], 'mode:=lockstep', 'max_steps:=50', WEAK_SPRINGS,
                              f'session_id:={sid}') for sid in ctrls]
        try:
            probe.wait_for(lambda: all(c.poll() is not None for c in ctrls.values()), 240, 'both controllers to stop')
            probe.spin_for(0.5)
        finally:
            for proc in [*ctrls.values(), *plants]:
                stop_process(proc)
    out = {sid: c.stdout.read() for sid, c in ctrls.items()}
    assert {sid: c.returncode for sid, c in ctrls.items()} == {'hash': 2, 'cert': 2}, out
    weak_hash = weak(controller_files['chain']).content_hash()
    paper_hash = controller_files['chain'].content_hash()
    assert (f'controller: error: plant report: the plant simulates the chain {weak_hash[:12]} (eta = '
            in out['hash']) and f'not {paper_hash[:12]}' in out['hash'], out['hash'][-2000:]
    assert 'controller: error: plant report: the running plant ' in out['cert']
    assert 'fails the certificate that was checked at start against eta = 2.57' in out['cert']
    assert 'certificate violated' in out['cert'], out['cert'][-2000:]
    for text in out.values():
        assert '[ERROR]' in text and 'Traceback' not in text
        summary = summary_of(text)
        assert summary['plant_reports'] == 1 and summary['ticks'] == 0
    assert commands, 'the controllers published no zero force at the refusal'
    assert all(list(c.data) == [0.0, 0.0, 0.0] for c in commands)
    assert all(list(s.effort) == [0.0, 0.0, 0.0] for s in states)


def test_lockstep_measurements_that_must_not_be_used(ros_env, controller_files):
    """One lockstep controller (session 's', use_sim_time, max_abs_position 1e250) driven step by step: nothing is
    answered before its plant report; foreign and invalid reports are ignored; a foreign state, an old stamp and a
    stamp ahead of the sim clock get no answer; duplicate names and |q| beyond the bound get a zero answer without
    advancing x2; a finite step whose storage overflows publishes force and x2 but no storage."""
    params = controller_files['linear_ni_params']
    h = controller_files['chain'].timestep
    with Participant('probe', ros_env) as probe:
        commands, states, storages = [], [], []
        probe.node.create_subscription(Float64MultiArray, '/ninode_controller/commands', commands.append, QOS)
        probe.node.create_subscription(Float64MultiArray, '/ninode_controller/state', states.append, QOS)
        probe.node.create_subscription(Float64, '/ninode_controller/storage', storages.append, QOS)
        pub = probe.node.create_publisher(JointState, '/joint_states', QOS)
        clock = probe.node.create_publisher(ClockMsg, '/clock', QOS)
        reports = probe.node.create_publisher(String, PLANT_REPORT_TOPIC, REPORT_QOS)
        proc = start_controller(ros_env, controller_files['linear_ni'], 'mode:=lockstep', 'session_id:=s',
                                'use_sim_time:=true', 'max_abs_position:=1e250', plant=controller_files['plant'])

        def state(q, stamp_ms, frame='s', names=('mass_1', 'mass_2', 'mass_3'), clock_ms=None):
            if clock_ms is not None:
                msg = ClockMsg()
                msg.clock.sec, msg.clock.nanosec = divmod(clock_ms * 1_000_000, 10**9)
                clock.publish(msg)
                probe.spin_for(0.05)
            m = JointState()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ms * 1_000_000, 10**9)
            m.header.frame_id = frame
            m.name = list(names)
            m.position = [float(x) for x in q]
            pub.publish(m)

        def answered(expected, what):
            if expected > len(commands):
                probe.wait_for(lambda: len(commands) >= expected, 30, what)
            probe.spin_for(0.4)           # and nothing more comes
            assert len(commands) == expected and proc.poll() is None, what

        q0, q1 = [1.0, 2.0, 3.0], [0.9, 2.1, 2.8]
        try:
            probe.wait_for(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 240, 'controller')
            assert proc.poll() is None, proc.stdout.read()
            probe.spin_for(0.5)
            state(q0, 0, clock_ms=0)
            answered(0, 'no answer before the plant report')
            other_session = PlantReport(weak(controller_files['chain']), 'other')
            reports.publish(String(data=other_session.to_json()))     # another session
            reports.publish(String(data='{"format": 1, "session_id": "s"}'))     # not a valid report
            answered(0, 'foreign and invalid reports change nothing')
            reports.publish(String(data=PlantReport(controller_files['chain'], 's').to_json()))
            probe.spin_for(0.5)
            state(q0, 0)                                              # the plant's resend of state 0
            answered(1, 'state 0 answered once the report matched')
            state(q1, 2, frame='x', clock_ms=2)
            answered(1, 'a state of another session')
            state(q1, 2)
            answered(2, 'state 2 ms')
            state(q1 + [5.0], 4, names=('mass_1', 'mass_2', 'mass_3', 'mass_1'), clock_ms=4)
            answered(3, 'duplicate joint names: a zero answer')
            state([0.0, 2e250, 0.0], 6, clock_ms=6)
            answered(4, '|q| beyond max_abs_position: a zero answer')
            state(q1, 1)
            answered(4, 'a stamp older than the last one used')
            state(q1, 20, clock_ms=8)
            answered(4, 'a stamp 12 ms ahead of the sim clock')
            state([1e200, 0.0, 0.0], 10, clock_ms=10)
            answered(5, 'a finite step with an overflowing storage')
        finally:
            code = stop_process(proc)
        out = proc.stdout.read()
    assert code == 0, out[-3000:]
    step = jax.jit(lambda x2, q: controllers.step(params, x2, q, None, h))
    x2, expected = controllers.initial_state(params), []
    for q in (q0, q1, None, None, [1e200, 0.0, 0.0]):
        if q is None:
            expected.append(np.zeros(3))
            continue
        x2, force = step(x2, np.array(q))
        expected.append(np.asarray(force))
    got = np.array([c.data for c in commands])
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-9, atol=1e-15)
    assert np.all(np.isfinite(got)) and abs(got[4]).max() > 1e190
    assert {label_of(c) for c in commands} == {(('s', 3, 3),)}
    assert len(states) == 3 and {label_of(s) for s in states} == {(('s', params.config.state_dim,
                                                                    params.config.state_dim),)}
    assert all(np.all(np.isfinite(s.data)) for s in states)
    assert len(storages) == 2 and all(math.isfinite(s.data) for s in storages)
    summary = summary_of(out)
    expected_counts = {'measurements_before_report': 1, 'foreign_reports': 1, 'invalid_reports': 1,
                       'plant_reports': 1, 'foreign_measurements': 1, 'invalid_measurements': 2, 'old_stamps': 1,
                       'future_stamps': 1, 'nonfinite_storage': 1, 'repeated_stamps': 0, 'zero_force_ticks': 2,
                       'ticks': 5}
    assert {k: summary[k] for k in expected_counts} == expected_counts, summary
    assert 'zero force: invalid measurement: duplicate joint names' in out
    assert 'storage H2(x2) = inf not published' in out


def test_realtime_applies_no_force_before_the_plant_report(ros_env, controller_files):
    """Two realtime controllers, sessions 'r' (default) and 'f' (require_plant_report:=false), fed the same valid
    measurements: 'f' controls at once (and warns once); 'r' publishes only zero force until the report of its
    session arrives, then controls."""
    with Participant('probe', ros_env) as probe:
        commands = {'r': [], 'f': []}
        probe.node.create_subscription(Float64MultiArray, '/ninode_controller/commands',
                                       lambda m: commands[m.layout.dim[0].label].append(m), QOS)
        pub = probe.node.create_publisher(JointState, '/joint_states', QOS)
        procs = {'r': start_controller(ros_env, controller_files['linear_ni'], 'session_id:=r',
                                       plant=controller_files['plant']),
                 'f': start_controller(ros_env, controller_files['linear_ni'], 'session_id:=f',
                                       'require_plant_report:=false', plant=controller_files['plant'])}
        stamp = [0]

        def feed(seconds):
            for _ in range(int(seconds / 0.01)):
                stamp[0] += 10_000_000
                for sid in procs:
                    m = JointState()
                    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp[0], 10**9)
                    m.header.frame_id = sid
                    m.position = [0.5, 1.0, 1.5]
                    pub.publish(m)
                probe.spin_for(0.01)

        nonzero = lambda msgs: [m for m in msgs if any(m.data)]   # noqa: E731
        try:
            probe.wait_for(lambda: pub.get_subscription_count() >= 2
                           or any(p.poll() is not None for p in procs.values()), 240, 'both controllers subscribed')
            feed(1.5)
            assert nonzero(commands['f']), 'require_plant_report:=false controls without a report'
            assert commands['r'] and not nonzero(commands['r']), 'no force before the report'
            report = publish_report(probe, controller_files['chain'], 'r')   # noqa: F841 (kept alive)
            before = len(commands['r'])
            feed(1.0)
            assert nonzero(commands['r'][before:]), 'control once the report matched'
        finally:
            codes = {sid: stop_process(p) for sid, p in procs.items()}
        out = {sid: p.stdout.read() for sid, p in procs.items()}
    assert codes == {'r': 0, 'f': 0}, out
    assert out['f'].count('require_plant_report is false') == 1
    assert 'zero force: no plant report yet' in out['r']
    assert summary_of(out['r'])['plant_reports'] == 1 and summary_of(out['f'])['plant_reports'] == 0


def test_unknown_or_bad_parameters_are_refused_in_one_line(ros_env, controller_files):
    cases = {'mdoe:=lockstep': "unknown parameter 'mdoe'",
             'plant_params_fil:=x.yaml': "unknown parameter 'plant_params_fil'",
             'max_abs_position:=-1.0': 'max_abs_position = -1.0: must be > 0 m',
             'session_id:=' + 's' * 300: 'session_id: 300 characters, at most 256',
             # finite but absurd: each raised a traceback (a 0 ns tick period, rclpy's QoS, rcl's topic name check)
             'rate_hz:=1e308': 'rate_hz = 1e+308: must be in (0, 1e+06]',
             'qos_depth:=9999999999': 'qos_depth = 9999999999: must be in [1, 100000]',
             'state_topic:=bad topic': "state_topic = 'bad topic': not a valid topic name: topic name must not "
                                       'contain characters other than alphanumerics'}
    ninode, plant = controller_files['ninode'], controller_files['plant']
    procs = {o: subprocess.Popen(controller_cmd(ros_env, ninode, o, plant=plant), env=ros_env,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for o in cases}
    failures = []
    for override, proc in procs.items():
        try:
            out, _ = proc.communicate(timeout=240)
        finally:
            stop_process(proc)
        lines = out.strip().splitlines()
        if not (proc.returncode == 2 and len(lines) == 1 and lines[0].startswith('controller: error: ')
                and cases[override] in lines[0]):
            failures.append(f'{override}: exit {proc.returncode}: {lines}')
    assert not failures, '\n'.join(failures)
