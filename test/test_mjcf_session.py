"""An MJCF plant through the whole ROS path: `ninode session` with the 3-link arm (params/plant_arm_3link.yaml) in
the plant node (MuJoCo C), a certified stiffness-scaled NINODE, the recorder; the lockstep recording equals the offline
rollout through plant_sim.tree (<= 1e-6), `ninode replay --verify` reproduces it, `ninode analyze` reports W from the
model's energy, and a realtime session on the beam runs and verifies."""
import json

import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.files.controller_file import load_controller, save_controller
from ninode_ros.model import closed_loop, controllers, objective
from ninode_ros.model.ninode import STIFFNESS_SCALED
from ninode_ros.sessions.reader import read_session
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness
from plant_sim.plant_file import load_plant

from support import PARAMS, record_session, run_cli

pytestmark = pytest.mark.slow
ARM = PARAMS / 'plant_arm_3link.yaml'
BEAM = PARAMS / 'plant_beam_10link.yaml'
DURATION = 2.0


def certified_controller(folder, plant_file, kind='ninode'):
    plant = load_plant(plant_file)
    config = {'n': plant.n, **(STIFFNESS_SCALED if kind == 'ninode' else {})}
    params = controllers.init_controller(kind, config, 0, plant_eta(plant), plant_stiffness(plant))
    path = folder / f'{kind}_{plant_file.stem}.yaml'
    save_controller(path, params, plant=plant)
    return path


@pytest.fixture(scope='module')
def arm_recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp('arm')
    controller = certified_controller(folder, ARM)
    return record_session(folder, 'arm', controller, 'lockstep', DURATION, plant=ARM), controller


def test_a_lockstep_session_on_the_arm_reproduces_the_offline_rollout(arm_recording):
    recording, controller_file = arm_recording
    plant = load_plant(ARM)
    params, _ = load_controller(controller_file, plant=plant)
    n_steps = round(DURATION / plant.timestep)
    traj = closed_loop.rollout(params, plant_arrays(plant), jnp.asarray(plant.initial_positions),
                               jnp.asarray(plant.initial_velocities), n_steps, plant.timestep)
    session = read_session(recording)
    js = session.joint_states
    _, first = np.unique(js.stamp_ns, return_index=True)
    q = js.positions[np.sort(first)]
    forces = session.commands.forces
    assert q.shape == (n_steps + 1, 3)
    np.testing.assert_array_equal(q[0], plant.initial_positions)
    assert list(js.names) == plant.joint_names == ['shoulder', 'elbow', 'wrist']
    assert np.abs(q[1:] - np.asarray(traj.q)).max() <= 1e-6
    assert np.abs(forces[:n_steps] - np.asarray(traj.force)).max() <= 1e-6
    assert float(objective.cost(traj)) > 0


def test_replay_verify_and_analyze_work_on_the_arm_recording(arm_recording, tmp_path):
    recording, _ = arm_recording
    verify = run_cli('replay', recording, '--verify')
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert 'OK: the recorded commands are reproduced' in verify.stdout
    analyze = run_cli('analyze', recording, '--out', tmp_path / 'analysis')
    assert analyze.returncode == 0, analyze.stdout + analyze.stderr
    summary = json.loads((tmp_path / 'analysis' / 'report.json').read_text())['sessions'][0]
    # the arm's Euler step makes the sampled W rise by more than the chain's 5 %; the lockstep recording is the
    # offline loop, so its rise is the offline loop's, and the certified controller is not flagged
    assert summary['W_max_increase'] > 0.05
    assert summary['W_max_increase'] == pytest.approx(summary['W_offline_rise'], rel=1e-9, abs=1e-12)
    assert summary['W_within_tolerance'] and summary['W_tolerance'] > summary['W_max_increase']


def test_a_realtime_session_on_the_beam_runs_and_verifies(tmp_path):
    controller = certified_controller(tmp_path, BEAM, 'linear_ni')
    recording = record_session(tmp_path, 'beam', controller, 'realtime', 1.0, plant=BEAM)
    session = read_session(recording)
    assert session.joint_states.positions.shape[1] == 10
    verify = run_cli('replay', recording, '--verify')
    assert verify.returncode == 0, verify.stdout + verify.stderr
