"""`ninode session` end to end: plant, controller and recorder processes, the MCAP file, and the offline rollout.

* lockstep, 5000 steps: the recorded positions and forces equal closed_loop.rollout of the same plant and
  controller step by step (<= 1e-6; in practice ~1e-13).
* realtime at 500 Hz for 10 s: the chain converges as the offline rollout predicts -- the RMS of |q| over the last
  second relative to the first second is within 10 % of the offline figure.
"""
import subprocess

import numpy as np
import pytest

from ninode_ros.model import objective
from ninode_ros.sessions.reader import read_session
from plant_sim.chain import load_chain

from support import NINODE, PARAMS, generated_controller, offline_rollout, rms_decay, run_session

TRAINED = sorted(PARAMS.glob('*ninode*.yaml'))


@pytest.fixture(scope='module')
def controller_file(tmp_path_factory):
    """A trained NINODE from params/ if there is one, else a certified random initialisation (seed 0)."""
    return TRAINED[0] if TRAINED else generated_controller(tmp_path_factory.mktemp('controller'), 'ninode')


@pytest.fixture(scope='module')
def converging_controller(tmp_path_factory):
    """A certified linear NI controller (seed 0) whose RMS |q| falls to ~8 % within 10 s.

    Deliberately not the trained NINODE: that one brings |q| down by 1e-4 or more, a residual so small that a few
    late ticks on a loaded 2-core machine change it by far more than 10 %, so the comparison would measure the
    machine's load, not the loop."""
    return generated_controller(tmp_path_factory.mktemp('controller'), 'linear_ni')


def session_of(ros_env, tmp_path, plant_params, controller_file, mode):
    """A 10 s session in `mode`: (the recording read, the command's stdout)."""
    path, stdout = run_session(ros_env, tmp_path / 'sessions', mode, plant_params, controller_file, mode=mode)
    return read_session(path), stdout


def test_lockstep_session_reproduces_the_offline_rollout(ros_env, tmp_path, plant_params, controller_file):
    n_steps = 5000
    session, stdout = session_of(ros_env, tmp_path, plant_params, controller_file, 'lockstep')
    traj = offline_rollout(plant_params, controller_file, n_steps)
    js = session.joint_states
    _, first = np.unique(js.stamp_ns, return_index=True)       # a resent state counts once
    q = js.positions[np.sort(first)]
    forces = session.commands.forces
    assert q.shape == (n_steps + 1, 3) and forces.shape == (n_steps + 1, 3)   # the last state is answered too
    np.testing.assert_array_equal(q[0], load_chain(plant_params).initial_positions)
    assert np.abs(q[1:] - np.asarray(traj.q)).max() <= 1e-6
    assert np.abs(forces[:n_steps] - np.asarray(traj.force)).max() <= 1e-6
    np.testing.assert_array_equal(js.efforts[np.sort(first)][1:], forces[:n_steps])   # what the plant applied
    for topic in ('/ninode_controller/state', '/ninode_controller/storage', '/ninode_controller/tick_time', '/clock'):
        assert len(session[topic]) == n_steps + 1, topic
    np.testing.assert_allclose(session['/ninode_controller/state'].data[:n_steps], np.asarray(traj.x2), atol=1e-6)
    assert 'cost J = ' in stdout and '5000 steps' in stdout and ', 0 late' in stdout
    j_offline = float(objective.cost(traj))
    j_session = float(stdout.split('cost J = ')[1].split(';')[0])
    assert j_session == pytest.approx(j_offline, rel=1e-6)


def test_realtime_session_converges_as_predicted(ros_env, tmp_path, plant_params, converging_controller):
    """10 s at 500 Hz, controller on its own steady-clock timer: |q| falls by the offline factor within 10 %.
    The decay is compared at the steps recorded: on a slow, loaded machine the recorder can fall behind the 500 Hz
    of its six topics and its queues overflow (3229 of 5001 states recorded in the CI run of 2026-12-18; the
    recorder's speed is issue 15, its completeness at a rate it keeps up with is test_recorder's), so the test takes
    each recorded state at its step (stamp / timestep) against the offline rollout's state at that step."""
    n_steps = 5000
    session, stdout = session_of(ros_env, tmp_path, plant_params, converging_controller, 'realtime')
    traj = offline_rollout(plant_params, converging_controller, n_steps)
    offline_q = np.vstack([load_chain(plant_params).initial_positions, np.asarray(traj.q)])   # row k = step k
    js = session.joint_states
    steps = js.stamp_ns // 2_000_000
    assert np.all(js.stamp_ns % 2_000_000 == 0) and np.all(np.diff(steps) > 0), 'stamps are not distinct steps'
    assert steps[0] == 0 and steps[-1] <= n_steps, stdout
    assert len(js) >= (n_steps + 1) // 2, stdout
    predicted = rms_decay(offline_q[steps], steps, 500)
    measured = rms_decay(js.positions, steps, 500)
    print(f'RMS |q| last/first second: realtime session {measured:.4f}, offline {predicted:.4f} '
          f'({len(js)} of {steps[-1] + 1} states recorded); {stdout}')
    assert predicted < 0.5                        # the controller does bring the chain towards rest
    assert abs(measured - predicted) <= 0.1 * predicted


def test_session_refuses_a_controller_the_plant_does_not_cover(ros_env, tmp_path, plant_params, controller_file):
    """A plant the certificate does not cover: refused before any node starts (exit 2, one line, no recording)."""
    import dataclasses

    from plant_sim.chain import save_chain
    chain = load_chain(plant_params)
    weak = tmp_path / 'weak_plant.yaml'
    save_chain(dataclasses.replace(chain, k_linear=tuple(k / 10 for k in chain.k_linear)), weak)
    result = subprocess.run([str(NINODE), 'session', '--duration', '1', '--plant', str(weak), '--controller',
                             str(controller_file), '--out', str(tmp_path), '--name', 'refused'],
                            env=ros_env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stdout + result.stderr
    assert 'certificate violated' in result.stderr and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not (tmp_path / 'refused.mcap').exists()


# Values rcl's YAML reading of '-p name:=text' changes when unquoted: digits (an INTEGER), an exponent (a DOUBLE),
# a bool word, ' #' (a comment), ': ' (a mapping: rcl refuses it), flow brackets, '~', a quote, the empty string.
AWKWARD_VALUES = ['804790185114', '1e5', 'true', 'off', '/tmp/runs #1/x.mcap', 'a: b', '[1, 2]', '{a: 1}', '~',
                  "it's", '', 'ä €', 0.002, 1e20, -3.5, True, False, 7]

RCLPY_OVERRIDES = '''
import json, sys
import rclpy
from rclpy.context import Context
from rclpy.node import Node
context = Context()
rclpy.init(context=context, args=['--ros-args', *json.loads(sys.argv[1])])
node = Node('reader', context=context, start_parameter_services=False, enable_rosout=False)
print(json.dumps({name: [p.value, type(p.value).__name__] for name, p in node._parameter_overrides.items()}))
node.destroy_node()
rclpy.shutdown(context=context)
'''


def test_a_parameter_override_reaches_the_node_as_written(ros_env):
    """What the session passes on a node's command line (node_commands) reaches a real rclpy node unchanged, value
    and type: a session id of digits stays a string (unquoted it became an INTEGER and every node refused it) and
    an output path with ' #' keeps its tail (unquoted the recorder wrote to the path cut at the '#')."""
    import json
    import sys

    from ninode_ros.ros.session import parameter_override
    words = [word for i, value in enumerate(AWKWARD_VALUES) for word in parameter_override(f'p{i}', value)]
    result = subprocess.run([sys.executable, '-c', RCLPY_OVERRIDES, json.dumps(words)], env=ros_env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    read = json.loads(result.stdout.strip().splitlines()[-1])
    for i, value in enumerate(AWKWARD_VALUES):
        assert read[f'p{i}'] == [value, type(value).__name__], (value, read[f'p{i}'])


@pytest.mark.parametrize('value, message', [('a\nb', 'line break'), (float('nan'), 'cannot be passed'),
                                            (float('inf'), 'cannot be passed')])
def test_a_value_no_override_can_carry_is_refused(value, message):
    from ninode_ros.ros.session import parameter_override
    with pytest.raises(ValueError, match=message):
        parameter_override('output', value)


def test_a_session_records_where_it_was_told_whatever_the_characters(ros_env, tmp_path, plant_params,
                                                                     controller_file):
    """--out and --name with YAML's special characters: the recording is at exactly <out>/<name>.mcap."""
    out = tmp_path / 'runs #1'
    path, stdout = run_session(ros_env, out, "a: b 'c'", plant_params, controller_file, duration=0.2)
    assert path.is_file() and read_session(path).joint_states.positions.shape == (101, 3), stdout
    assert not (tmp_path / 'runs').exists()


@pytest.mark.parametrize('flag', ['--name', '--out'])
def test_a_line_break_in_a_path_is_refused_before_anything_is_made(tmp_path, plant_params, controller_file, capsys,
                                                                    flag):
    from ninode_ros import cli
    values = {'--name': 'ok', '--out': str(tmp_path / 'out')}
    values[flag] = values[flag] + '\nx'
    code = cli.main(['session', '--plant', str(plant_params), '--controller', str(controller_file), '--duration', '1',
                     *[word for item in values.items() for word in item]])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and f'{flag} ' in err, err
    assert 'must not contain a line break' in err and not list(tmp_path.iterdir())
