"""The `plant` node as a process: parameter validation, the lockstep handshake, command rejection, services.

Every test starts the installed executable (<prefix>/lib/ninode_ros/plant, as `ros2 run` resolves it) on its own
ROS_DOMAIN_ID and talks to it from an in-process participant (ninode_ros.ros.env.Participant).
"""
import math
import subprocess

import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from ninode_ros.ros.env import Participant, node_executable, stop_process
from plant_sim.chain import load_chain

from support import COMMANDS, PARAMS, QOS, LockstepAnswerer, offline, stamp_ns, start_plant


@pytest.mark.parametrize('policy', ['hold', 'zero'])
def test_lockstep_steps_once_per_answer_and_rejects_bad_commands(ros_env, plant_params, policy):
    """300 lockstep steps against a scripted controller; wrong-length/NaN/inf answers step with the hold/zero force.
    The published states equal MuJoCo stepped offline with the forces the plant reports as applied (effort)."""
    chain = load_chain(plant_params)
    n_steps = 300
    rng = np.random.default_rng(0)
    answers = [list(rng.uniform(-2, 2, 3)) for _ in range(n_steps)]
    bad = {50: [1.0, 2.0], 51: [0.0, math.nan, 0.0], 120: [math.inf, 0.0, 0.0], 121: [0.0] * 4}
    for k, a in bad.items():
        answers[k] = a
    expected_force, held = [], np.zeros(3)
    for k in range(n_steps):
        if k in bad:
            held = held if policy == 'hold' else np.zeros(3)
        else:
            held = np.array(answers[k])
        expected_force.append(held)
    with Participant('probe', ros_env) as probe:
        ctrl = LockstepAnswerer(probe, answers)
        plant = start_plant(ros_env, plant_params, 'mode:=lockstep', f'max_steps:={n_steps}',
                            f'on_invalid_command:={policy}')
        try:
            probe.wait_for(lambda: len(ctrl.states) == n_steps + 1 or plant.poll() is not None, 60, 'lockstep run')
            assert plant.wait(30) == 0   # exits by itself at max_steps
        finally:
            stop_process(plant)
        out = plant.stdout.read()
    states = ctrl.states
    assert len(states) == n_steps + 1, out
    stamps = [stamp_ns(s) for s in states]
    assert stamps == [k * 2_000_000 for k in range(n_steps + 1)]
    effort = np.array([s.effort for s in states[1:]])
    np.testing.assert_array_equal(effort, np.array(expected_force))   # rejected commands never reached MuJoCo
    q_ref, v_ref = offline(chain, expected_force)
    np.testing.assert_array_equal(np.array([s.position for s in states]), q_ref)
    np.testing.assert_array_equal(np.array([s.velocity for s in states]), v_ref)
    assert states[0].name == ['mass_1', 'mass_2', 'mass_3']
    assert 'rejected command on /ninode_controller/commands: 2 values for 3 joints' in out
    assert f'plant: {n_steps} steps, {len(bad)} rejected commands' in out


def test_realtime_holds_the_latest_valid_command(ros_env, plant_params):
    """Realtime at real_time_factor 2: every step is published with stamp k*h; NaN commands are never applied."""
    n_steps = 400
    with Participant('probe', ros_env) as probe:
        states = []
        sub = probe.node.create_subscription(JointState, '/joint_states', states.append, QOS)
        pub = probe.node.create_publisher(Float64MultiArray, COMMANDS, QOS)
        plant = start_plant(ros_env, plant_params, f'max_steps:={n_steps}', 'real_time_factor:=2.0',
                            'start_paused:=true')
        try:
            probe.wait_for(lambda: pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0, 60,
                           'the plant')
            probe.spin_for(0.3)    # let the plant's side of the matching settle too
            assert probe.call(SetBool, '/plant/set_pause', SetBool.Request(data=False)).success
            k = 0
            while plant.poll() is None and k < 10_000:
                pub.publish(Float64MultiArray(data=[0.5, -0.5, 1.0] if k % 2 else [math.nan, 0.0, 0.0]))
                probe.spin_for(0.005)
                k += 1
            assert plant.wait(30) == 0
            probe.spin_for(0.5)
        finally:
            stop_process(plant)
        out = plant.stdout.read()
    assert len(states) == n_steps + 1, out
    assert [stamp_ns(s) for s in states] == [k * 2_000_000 for k in range(n_steps + 1)]
    efforts = {tuple(s.effort) for s in states}
    assert efforts <= {(0.0, 0.0, 0.0), (0.5, -0.5, 1.0)} and (0.5, -0.5, 1.0) in efforts
    assert 'non-finite force at joint(s) [0]' in out


def test_lockstep_pause_and_reset(ros_env, plant_params):
    """Pause takes effect at a step boundary; reset restores the initial state at a new stamp and the answer in
    flight for the old state is not applied to the new one."""
    chain = load_chain(plant_params)
    answers = [[0.1 * (k % 7), -0.2, 0.3] for k in range(10_000)]
    with Participant('probe', ros_env) as probe:
        ctrl = LockstepAnswerer(probe, answers)
        plant = start_plant(ros_env, plant_params, 'mode:=lockstep')
        try:
            probe.wait_for(lambda: len(ctrl.states) >= 20, 60, '20 lockstep states')
            assert probe.call(SetBool, '/plant/set_pause', SetBool.Request(data=True)).success
            probe.spin_for(0.3)
            paused_at = len(ctrl.states)
            probe.spin_for(0.7)
            assert len(ctrl.states) == paused_at    # no step while paused (answers keep arriving)
            reset = probe.call(Trigger, '/plant/reset', Trigger.Request())
            assert reset.success, reset.message
            assert probe.call(SetBool, '/plant/set_pause', SetBool.Request(data=False)).success
            probe.wait_for(lambda: len(ctrl.states) >= paused_at + 10, 30, 'states after the reset')
        finally:
            stop_process(plant)
        out = plant.stdout.read()
    states = ctrl.states
    # the answer to the last state before the pause arrived while paused; the reset discarded it: the next state
    # published is the initial state, at a later stamp, with zero applied force
    first_after = paused_at
    assert list(states[first_after].position) == list(chain.initial_positions)
    assert stamp_ns(states[first_after]) > stamp_ns(states[first_after - 1])
    assert list(states[first_after].effort) == [0.0, 0.0, 0.0]
    # from the reset state on, each state is one MuJoCo step of the answer to the previous state
    forces = [answers[i] for i in range(first_after, len(states) - 1)]
    q_ref, _ = offline(chain, forces)
    np.testing.assert_array_equal(np.array([s.position for s in states[first_after:]]), q_ref)
    assert ', 0 rejected commands, 0 unexpected' in out, out


@pytest.mark.parametrize('content, message', [
    ('plant: {ros__parameters: {chain: {k_linear: [15.0], k_cubic: [5.0], timestep: 0.002}}}', 'chain.masses: missing'),
    ('plant: {ros__parameters: {chain: {masses: [0.02, 0.01], k_linear: [15.0], k_cubic: [5.0, 2.0], '
     'timestep: 0.002}}}', 'chain.k_linear: has 1 entries, expected 2'),
    ('plant: {ros__parameters: {chain: {masses: [0.02, .nan], k_linear: [15.0, 1.0], k_cubic: [5.0, 2.0], '
     'timestep: 0.002}}}', 'chain.masses[1] = nan is not finite'),
    ('plant: {ros__parameters: {chain: {masses: [0.02], k_linear: [15.0], k_cubic: [5.0], timestep: 0.5}}}',
     'chain.timestep = 0.5 out of range'),
    ('plant: {ros__parameters: {chain: {masses: [0.02, 1], k_linear: [1.0, 1.0], k_cubic: [5.0, 2.0], '
     'timestep: 0.002}}}', 'Sequence should be of same type'),
    ('other_node: {ros__parameters: {chain: {masses: [0.02]}}}', 'no chain.* or model.* parameters'),
    ('plant: {ros__parameters: {model: {mjcf: missing.xml}}}', 'missing.xml: cannot read'),
    ('plant: {ros__parameters: {chain: {masses: [0.02]}, model: {mjcf: arm.xml}}}', 'both chain.* and model.*'),
    ('plant: {ros__parameters: {model: {mjcf: arm.xml, initial_positions: [1.0]}}}',
     'model.initial_positions: 1 entries, the model has 3 joints'),
])
def test_bad_chain_description_exits_with_a_clear_error(ros_env, tmp_path, content, message):
    (tmp_path / 'arm.xml').write_text((PARAMS / 'arm_3link.xml').read_text())   # model.mjcf: next to the file
    path = tmp_path / 'plant.yaml'
    path.write_text(content + '\n')
    result = subprocess.run([str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file', str(path)],
                            env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert 'plant: error:' in result.stderr and message in result.stderr, result.stderr


@pytest.mark.parametrize('override, message', [
    ('mode:=stepwise', "mode = 'stepwise': must be one of ['realtime', 'lockstep']"),
    ('on_invalid_command:=ignore', "on_invalid_command = 'ignore'"),
    ('max_steps:=-3', 'max_steps = -3: must be >= 0'),
])
def test_bad_plant_parameter_exits_with_a_clear_error(ros_env, plant_params, override, message):
    result = subprocess.run([str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file',
                             str(plant_params), '-p', override], env=ros_env, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and message in result.stderr, result.stderr
