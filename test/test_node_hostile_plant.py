"""The `plant` node under hostile or mistaken input: its plant report, the force limit, MuJoCo's divergence resets,
foreign commands of another session, unknown parameters, and a flood of bad commands in realtime.

Every test runs the installed executable on its own ROS_DOMAIN_ID (loopback discovery) against an in-process
participant, as test_plant_node.py does.
"""
import dataclasses
import math
import re
import subprocess
import time

import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String
from std_srvs.srv import SetBool

from ninode_ros.interface import PLANT_REPORT_TOPIC
from ninode_ros.ros.env import Participant, node_executable, stop_process
from plant_sim.chain import load_chain
from plant_sim.plant_node import default_force_limit
from plant_sim.plant_report import PlantReport

from support import COMMANDS, QOS, REPORT_QOS, LockstepAnswerer, offline, plant_summary, stamp_ns, start_plant


def labelled(data, label=None) -> Float64MultiArray:
    layout = MultiArrayLayout() if label is None else MultiArrayLayout(
        dim=[MultiArrayDimension(label=label, size=len(data), stride=len(data))])
    return Float64MultiArray(layout=layout, data=[float(x) for x in data])


def lockstep_run(ros_env, plant_params, make_answerer, n_steps: int, *params):
    """A lockstep plant (extra -p `params`) answered by `make_answerer(probe)` for n_steps: (the states it published,
    its output). Asserts it exited 0 after exactly n_steps + 1 states."""
    with Participant('probe', ros_env) as probe:
        ctrl = make_answerer(probe)
        plant = start_plant(ros_env, plant_params, 'mode:=lockstep', f'max_steps:={n_steps}', *params)
        try:
            probe.wait_for(lambda: len(ctrl.states) == n_steps + 1 or plant.poll() is not None, 60, 'lockstep run')
            assert plant.wait(30) == 0
        finally:
            stop_process(plant)
        out = plant.stdout.read()
    assert len(ctrl.states) == n_steps + 1, out
    return ctrl.states, out


def test_plant_report_describes_the_running_chain_and_reaches_a_late_subscriber(ros_env, plant_params):
    """The report is what runs after a -p override (not the file), with the session id and the derived force
    limit; a subscriber created after the plant published it still gets it (transient local)."""
    expected = dataclasses.replace(load_chain(plant_params), k_linear=(0.75, 0.5, 1.0))
    with Participant('probe', ros_env) as probe:
        plant = start_plant(ros_env, plant_params, 'chain.k_linear:=[0.75, 0.5, 1.0]', 'session_id:=s1',
                            'start_paused:=true', 'mode:=lockstep')
        try:
            probe.wait_for(lambda: bool(probe.endpoint_nodes(PLANT_REPORT_TOPIC)[0]) or plant.poll() is not None,
                           60, 'the report publisher')
            assert plant.poll() is None, plant.stdout.read()
            probe.spin_for(0.3)
            reports = []
            probe.node.create_subscription(String, PLANT_REPORT_TOPIC, reports.append, REPORT_QOS)   # late
            probe.wait_for(lambda: reports, 30, 'the plant report')
            probe.spin_for(0.3)
        finally:
            stop_process(plant)
    assert len(reports) == 1
    report = PlantReport.from_json(reports[0].data)
    assert report.chain == expected and report.content_hash == expected.content_hash()
    assert report.content_hash != load_chain(plant_params).content_hash()
    assert report.session_id == 's1'
    assert report.force_limit == default_force_limit(expected) == 100 * (0.75 + 5.0)   # the stiffest spring at 1 m


@pytest.mark.parametrize('policy', ['hold', 'zero'])
def test_force_limit_rejects_finite_but_absurd_commands(ros_env, plant_params, policy):
    """|f| > force_limit is rejected like a NaN (hold/zero) and counted separately; f = force_limit is applied."""
    chain = load_chain(plant_params)
    n_steps = 40
    rng = np.random.default_rng(3)
    answers = [list(rng.uniform(-2, 2, 3)) for _ in range(n_steps)]
    bad = {10: [10.5, 0.0, 0.0], 11: [0.0, -1e300, 0.0], 20: [0.0, math.nan, 0.0]}
    for k, a in bad.items():
        answers[k] = a
    answers[12] = [0.0, 0.0, 10.0]            # exactly the limit: valid
    expected, held = [], np.zeros(3)
    for k in range(n_steps):
        held = (held if policy == 'hold' else np.zeros(3)) if k in bad else np.array(answers[k])
        expected.append(held)
    states, out = lockstep_run(ros_env, plant_params, lambda probe: LockstepAnswerer(probe, answers), n_steps,
                               'force_limit:=10.0', f'on_invalid_command:={policy}')
    np.testing.assert_array_equal(np.array([s.effort for s in states[1:]]), np.array(expected))
    q_ref, _ = offline(chain, expected)
    np.testing.assert_array_equal(np.array([s.position for s in states]), q_ref)
    summary = plant_summary(out)
    assert summary['rejected'] == 3
    assert summary['by_fault'] == {'wrong_length': 0, 'non_finite': 1, 'over_force_limit': 2}
    assert '|force| > force_limit 10 N at joint(s) [0]: [10.5]' in out


def test_mujoco_divergence_reset_is_fatal_and_never_published(ros_env, plant_params, tmp_path):
    """A force within a (raised) force_limit that makes MuJoCo's acceleration check fire: MuJoCo resets the state
    to qpos0 and would carry on; the plant publishes nothing after it, exits 3 naming the warning, and leaves no
    MUJOCO_LOG.TXT in its working directory."""
    chain = load_chain(plant_params)
    answers = [[0.1, 0.0, -0.1]] * 5 + [[1e9, 0.0, 0.0]] + [[0.1, 0.0, 0.0]] * 10
    with Participant('probe', ros_env) as probe:
        ctrl = LockstepAnswerer(probe, answers)
        cmd = [str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file', str(plant_params),
               '-p', 'mode:=lockstep', '-p', 'force_limit:=1e9']
        plant = subprocess.Popen(cmd, env=ros_env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True)
        try:
            probe.wait_for(lambda: plant.poll() is not None, 60, 'the plant to stop')
            code = plant.returncode
            probe.spin_for(0.5)
        finally:
            stop_process(plant)
        out = plant.stdout.read()
    assert code == 3, out
    assert 'plant: error: simulation diverged in the step after step 5' in out
    assert 'mjWARN_BADQACC' in out and 'Traceback' not in out
    states = ctrl.states
    assert len(states) == 6, out       # states 0..5; the reset state after the divergent step is not published
    q_ref, _ = offline(chain, answers[:5])
    np.testing.assert_array_equal(np.array([s.position for s in states]), q_ref)
    assert plant_summary(out)['mujoco_warnings'] == {'mjWARN_BADQACC': 1}
    assert plant_summary(out)['steps'] == 5
    assert not (tmp_path / 'MUJOCO_LOG.TXT').exists()


def test_mujoco_plant_reports_every_reset_it_causes(plant_params):
    """MujocoPlant.step returns MuJoCo's warnings of that step: none normally, and each BADQACC reset again (MuJoCo
    clears its counters in the reset and counts 1, so a counter compared with the last step would miss the second)."""
    import mujoco

    from plant_sim.mujoco_plant import MujocoPlant
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda text: None)       # no MUJOCO_LOG.TXT from this test
    try:
        plant = MujocoPlant(load_chain(plant_params))
        seen = [plant.step(f) for f in ([0.5, 0.0, 0.0], [1e9, 0.0, 0.0], [0.0, 0.0, 0.0], [1e9, 0.0, 0.0])]
    finally:
        mujoco.set_mju_user_warning(previous)
    assert seen[0] == () and seen[2] == ()
    for warnings in (seen[1], seen[3]):
        assert [(w.kind, w.count, w.unstable) for w in warnings] == [('mjWARN_BADQACC', 1, True)]
        assert 'QACC' in warnings[0].text
    assert list(plant.q) == [0.0, 0.0, 0.0]                # what MuJoCo silently reset to


class SessionAnswerer(LockstepAnswerer):
    """Answers the states of session `label`; before each answer it sends a command of another session and an
    unlabelled one, which a plant of that session must not take as the answer."""

    def __init__(self, probe, answers, label):
        super().__init__(probe, answers)
        self.label = label

    def on_state(self, msg):
        if self.states and stamp_ns(msg) == stamp_ns(self.states[-1]):
            return
        self.states.append(msg)
        k = len(self.states) - 1
        if k < len(self.answers):
            self.pub.publish(labelled([5.0, 5.0, 5.0], 'other'))
            self.pub.publish(labelled([4.0, 4.0, 4.0]))
            self.pub.publish(labelled(self.answers[k], self.label))


def test_commands_of_another_session_are_not_lockstep_answers(ros_env, plant_params):
    chain = load_chain(plant_params)
    n_steps = 30
    answers = [[0.2 * math.sin(k), -0.1, 0.3] for k in range(n_steps)]
    states, out = lockstep_run(ros_env, plant_params, lambda probe: SessionAnswerer(probe, answers, 'a'), n_steps,
                               'session_id:=a')
    assert {s.header.frame_id for s in states} == {'a'}
    q_ref, _ = offline(chain, answers)
    np.testing.assert_array_equal(np.array([s.position for s in states]), q_ref)
    summary = plant_summary(out)
    assert summary['foreign'] == 2 * n_steps and summary['rejected'] == 0 and summary['unexpected'] == 0


@pytest.mark.parametrize('override, file_extra, message', [
    ('chain.k_lineer:=[1.0, 2.0, 3.0]', None, "unknown parameter 'chain.k_lineer'"),
    ('mdoe:=lockstep', None, "unknown parameter 'mdoe'"),
    (None, 'k_lineer: [1.0, 2.0, 3.0]', "unknown parameter 'chain.k_lineer'"),
    ('force_limit:=-1.0', None, 'force_limit = -1.0: must be > 0 N'),
    ('force_limit:=.nan', None, 'force_limit = nan: must be > 0 N'),
    ('session_id:=' + 'x' * 300, None, 'session_id: 300 characters, at most 256'),
    # finite but absurd: each of these raised a traceback (OverflowError, rclpy's QoS or topic name error)
    ('real_time_factor:=1e308', None, 'real_time_factor = 1e+308: must be finite and at most 10000'),
    ('duration:=1e308', None, 'duration = 1e+308: must be at most 1.84467e+16 s (9223372036854775807 steps'),
    ('qos_depth:=9999999999', None, 'qos_depth = 9999999999: must be in [1, 100000]'),
    ('command_topic:=bad topic', None, "command_topic = 'bad topic': not a valid topic name: topic name must not "
                                      'contain characters other than alphanumerics'),
    ('lockstep_resend_period:=1e308', None, 'lockstep_resend_period = 1e+308: must be in (0, 3600] s'),
])
def test_unknown_or_bad_parameters_are_refused_in_one_line(ros_env, plant_params, tmp_path, override, file_extra,
                                                           message):
    params = plant_params
    if file_extra is not None:     # the typo inside the params file's chain section
        params = tmp_path / 'plant.yaml'
        params.write_text(plant_params.read_text().replace('      timestep: 0.002\n',
                                                           f'      timestep: 0.002\n      {file_extra}\n'))
        assert file_extra in params.read_text()
    cmd = [str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file', str(params)]
    if override is not None:
        cmd += ['-p', override]
    result = subprocess.run(cmd, env=ros_env, capture_output=True, text=True, timeout=60)
    lines = (result.stdout + result.stderr).strip().splitlines()
    assert result.returncode == 2, lines
    assert len(lines) == 1 and lines[0].startswith('plant: error: ') and message in lines[0], lines


def test_flood_of_bad_commands_is_rejected_and_counted_while_the_plant_steps(ros_env, plant_params):
    """~10,000 bad commands per second (NaN, wrong length, over the force limit) for the whole 2 s run: the plant
    takes every one of its steps at the right sim-time stamps, counts every rejection it received by reason, and
    applies only the one valid command. Bounded: the flood stops when the plant has taken its steps (or after 20 s).
    How many steps the flood makes the realtime schedule slip is a speed figure of the machine, printed and not
    asserted (0 of 1000 when this test was written; 100-640 on a day when the whole machine ran about 4x slower)."""
    n_steps = 1000
    valid = [0.5, -0.5, 1.0]
    bad = [Float64MultiArray(data=[math.nan, 0.0, 0.0]), Float64MultiArray(data=[1.0, 2.0]),
           Float64MultiArray(data=[0.0, 1e6, 0.0])]
    burst, period = 100, 0.01          # 100 messages every 10 ms
    with Participant('probe', ros_env) as probe:
        states = []
        sub = probe.node.create_subscription(JointState, '/joint_states', states.append, QOS)
        pub = probe.node.create_publisher(Float64MultiArray, COMMANDS, QOS)
        plant = start_plant(ros_env, plant_params, f'max_steps:={n_steps}', 'start_paused:=true')
        sent = 0
        try:
            probe.wait_for(lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0, 60,
                           'the plant')
            probe.spin_for(0.3)
            pub.publish(Float64MultiArray(data=valid))
            probe.spin_for(0.1)
            assert probe.call(SetBool, '/plant/set_pause', SetBool.Request(data=False)).success
            deadline = time.monotonic() + 20.0
            next_burst = time.monotonic()
            while plant.poll() is None and len(states) < n_steps + 1 and time.monotonic() < deadline:
                for i in range(burst):
                    pub.publish(bad[(sent + i) % 3])
                sent += burst
                next_burst += period
                probe.spin_for(max(0.0, next_burst - time.monotonic()))
            assert plant.wait(30) == 0
            probe.spin_for(0.3)
        finally:
            stop_process(plant)
        out = plant.stdout.read()
    summary = plant_summary(out)
    wall = float(re.search(r'done: \d+ steps, sim time [0-9.]+ s, ([0-9.]+) s wall', out).group(1))
    assert sent >= 10_000, f'only {sent} commands sent in {wall} s: no flood'
    assert summary['steps'] == n_steps and len(states) == n_steps + 1, out[-2000:]
    print(f'flood: {sent} bad commands in {wall} s wall, {summary["slipped"]} of {n_steps} steps slipped')
    by_fault = summary['by_fault']
    assert all(by_fault[f] > 0 for f in ('wrong_length', 'non_finite', 'over_force_limit')), by_fault
    assert summary['rejected'] == sum(by_fault.values()) <= sent
    assert summary['rejected'] >= sent // 2, (summary, sent)       # the plant received (and rejected) the flood
    assert {tuple(s.effort) for s in states[1:]} == {tuple(valid)}   # hold: only the valid command was applied
    assert [stamp_ns(s) for s in states] == [k * 2_000_000 for k in range(n_steps + 1)]
