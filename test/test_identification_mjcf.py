"""Identification of MJCF plants from recorded (q, v, u): joint stiffness, joint damping and tendon springs recovered
to round-off from MuJoCo C data, ill-posed data refused naming the parameter, `with_parameters` changing only what it
is asked to, and the full `ninode train --from-mcap` path on a recorded MJCF session."""
import types

import mujoco
import numpy as np
import pytest

from ninode_ros.training.identification import (
    IdentificationError,
    format_identification,
    identify_mjcf,
    identify_sessions,
    mjcf_parameters,
    mjcf_regression,
)
from ninode_ros.training.offline import mjcf_model_path, save_plant
from plant_sim.chain import PlantDescriptionError
from plant_sim.imperfections import NONE
from plant_sim.mjcf_plant import (
    CHANGEABLE_FIELDS,
    MjcfDescription,
    MjcfDescriptionError,
    model_differences,
    with_parameters,
)
from plant_sim.mujoco_plant import MujocoPlant
from plant_sim.plant_file import load_plant

from support import PARAMS, record_session

ARM = PARAMS / 'plant_arm_3link.yaml'                       # 3 hinges with springs, gravity
LINEAR_CHAIN = PARAMS / 'plant_chain_3mass_linear.yaml'     # 3 slides, wall spring + 2 tendon springs
# True plants: the examples with other springs and with joint damping (the recorded model is the nominal example).
TRUE_ARM = {'joint_stiffness': [45.0, 55.0, 60.0], 'joint_damping': [0.02, 0.01, 0.005]}
TRUE_CHAIN = {'joint_stiffness': [13.0, 0.0, 0.0], 'joint_damping': [0.01, 0.0, 0.02], 'tendon_stiffness': [12.0, 17.0]}


def mujoco_trajectory(plant: MjcfDescription, n_steps: int, amplitude: float, seed: int = 0):
    """MuJoCo C run of `plant` from its initial state under a uniform random force in [-amplitude, amplitude] on
    every joint: states q, v (N+1, n) and forces (N, n)."""
    forces = np.random.default_rng(seed).uniform(-amplitude, amplitude, (n_steps, plant.n))
    q, v = MujocoPlant(plant).rollout(forces)
    return (np.vstack([plant.initial_positions, q]), np.vstack([plant.initial_velocities, v]), forces)


def model_values(plant: MjcfDescription) -> dict:
    return {'joint_stiffness': plant.model.jnt_stiffness.tolist(), 'joint_damping': plant.model.dof_damping.tolist(),
            'tendon_stiffness': plant.model.tendon_stiffness.tolist()}


def test_with_parameters_changes_exactly_the_named_parameters():
    arm = load_plant(ARM)
    changed = with_parameters(arm, joint_stiffness=[45.0, 55.000000000000014, 60.0], joint_damping=[0.02, 1 / 3, 0.0])
    assert changed.model.jnt_stiffness.tolist() == [45.0, 55.000000000000014, 60.0]
    assert changed.model.dof_damping.tolist() == [0.02, 1 / 3, 0.0]
    assert sorted(model_differences(arm.model, changed.model)) == ['dof_damping', 'jnt_stiffness']
    assert changed.initial_positions == arm.initial_positions and changed.joint_names == arm.joint_names
    assert changed.content_hash() != arm.content_hash()
    assert with_parameters(arm).model.jnt_stiffness.tolist() == [50.0, 50.0, 50.0]      # nothing asked: same values
    chain = load_plant(LINEAR_CHAIN)
    stiffer = with_parameters(chain, tendon_stiffness=[12.0, 17.0])
    assert stiffer.model.tendon_stiffness.tolist() == [12.0, 17.0]
    assert model_differences(chain.model, stiffer.model) == ['tendon_stiffness']
    assert set(CHANGEABLE_FIELDS) == {'jnt_stiffness', 'dof_damping', 'tendon_stiffness'}
    with pytest.raises(MjcfDescriptionError, match='joint_damping: expected 3 values'):
        with_parameters(arm, joint_damping=[0.1, 0.2])
    with pytest.raises(MjcfDescriptionError, match='must be finite and >= 0'):
        with_parameters(arm, joint_stiffness=[50.0, -1.0, 50.0])
    with pytest.raises(PlantDescriptionError, match='too soft for the gravity load'):      # not certifiable
        with_parameters(arm, joint_stiffness=[1.0, 1.0, 1.0])


@pytest.mark.parametrize('plant_file, true_values, amplitude', [(ARM, TRUE_ARM, 2.0), (LINEAR_CHAIN, TRUE_CHAIN, 0.5)],
                         ids=['arm_3link', 'chain_3mass_linear'])
def test_recovers_stiffness_and_damping_from_mujoco_data(plant_file, true_values, amplitude):
    nominal = load_plant(plant_file)
    true = with_parameters(nominal, **true_values)
    q, v, u = mujoco_trajectory(true, 3000, amplitude)
    result = identify_mjcf([(q, v, u, None)], nominal, reference=true)
    identified = result.chain
    assert isinstance(identified, MjcfDescription)
    assert result.max_relative_error() < 0.02, format_identification(result, true)
    assert result.max_relative_error() < 1e-10, format_identification(result, true)    # in fact round-off
    assert result.residual_rms < 1e-10 and result.n_transitions == 3000
    # the recorded model apart from the identified attributes; the first recorded state as initial state
    assert set(model_differences(nominal.model, identified.model)) <= set(CHANGEABLE_FIELDS)
    assert identified.initial_positions == tuple(q[0]) and identified.initial_velocities == tuple(v[0])
    assert result.eta == pytest.approx(true.eta, rel=1e-9)
    assert result.fitted == tuple(label for _, _, label in mjcf_parameters(nominal))
    # against the nominal plant the errors are the perturbation
    against_nominal = identify_mjcf([(q, v, u, None)], nominal, reference=nominal)
    assert against_nominal.max_relative_error(['joint_stiffness']) > 0.05


def test_regression_is_the_euler_step():
    """A @ theta = y on MuJoCo data for the true theta (joint springs, damping, tendon springs in mjcf_parameters'
    order): the regression is MuJoCo's step itself."""
    nominal = load_plant(LINEAR_CHAIN)
    true = with_parameters(nominal, **TRUE_CHAIN)
    q, v, u = mujoco_trajectory(true, 200, 0.5, seed=3)
    a, y = mjcf_regression(nominal, q, v, u)
    values = model_values(true)
    theta = [values[kind][index] for kind, index, _ in mjcf_parameters(nominal)]
    assert [label for _, _, label in mjcf_parameters(nominal)] == [
        'joint_stiffness[q1]', 'joint_stiffness[q2]', 'joint_stiffness[q3]', 'joint_damping[q1]', 'joint_damping[q2]',
        'joint_damping[q3]', 'tendon_stiffness[k2]', 'tendon_stiffness[k3]']
    np.testing.assert_allclose(a @ theta, y, atol=1e-11)


def test_fixed_damping_masked_transitions_and_sessions():
    arm = load_plant(ARM)
    q, v, u = mujoco_trajectory(arm, 800, 2.0, seed=4)
    q_bad = q.copy()
    q_bad[400] += 0.1                                       # a corrupted sample, as a dropped message would leave
    with pytest.raises(IdentificationError, match='not consecutive plant steps'):
        identify_mjcf([(q_bad, v, u, None)], arm)
    mask = np.ones(len(u), bool)
    mask[399:401] = False
    result = identify_mjcf([(q_bad, v, u, mask)], arm, with_damping=False, reference=arm)
    assert result.n_transitions == len(u) - 2
    assert result.max_relative_error() < 1e-10
    assert result.chain.model.dof_damping.tolist() == [0.0, 0.0, 0.0]
    assert 'fixed, not fitted' in format_identification(result, arm)
    # recorded sessions (as session_record gives them): the force of step k is the effort of state k+1
    record = types.SimpleNamespace(chain=arm, q=q, v=v, effort=np.vstack([np.zeros(3), u]),
                                   transitions_valid=np.ones(len(u), bool), imperfections=NONE)
    from_sessions = identify_sessions([record, record])
    assert from_sessions.n_transitions == 2 * len(u) and from_sessions.max_relative_error() < 1e-10


def test_ill_posed_data_is_refused_naming_the_parameter():
    arm = load_plant(ARM)
    h = arm.timestep
    rng = np.random.default_rng(5)
    # a joint that never moved (wrist at its spring reference throughout): nothing determines its spring or damper
    v = np.column_stack([rng.normal(0, 1, (201, 2)), np.zeros(201)])
    q = np.cumsum(h * v, axis=0)
    u = rng.normal(0, 1, (200, 3))
    with pytest.raises(IdentificationError,
                       match=r"never excite \['joint_stiffness\[wrist\]', 'joint_damping\[wrist\]'\]"):
        identify_mjcf([(q, v, u, None)], arm)
    # a pure exponential motion: q_k and v_(k+1) proportional, so a joint's spring and damper cannot be told apart
    q = np.outer(0.99 ** np.arange(201), [0.3, -0.2, 0.1])
    v = np.vstack([np.zeros(3), np.diff(q, axis=0) / h])
    with pytest.raises(IdentificationError, match=r'ill-conditioned .* does not determine joint_(stiffness|damping)'):
        identify_mjcf([(q, v, u, None)], arm)
    with pytest.raises(IdentificationError, match='only 3 usable transitions for 6 parameters'):
        identify_mjcf([(q[:4], v[:4], u[:3], None)], arm)
    rk4 = MjcfDescription(arm.mjcf_text.replace('integrator="Euler"', 'integrator="RK4"'))
    with pytest.raises(IdentificationError, match="RK4: identification needs MuJoCo's Euler step"):
        identify_mjcf([(q, v, u, None)], rk4)


def test_saved_mjcf_plant_loads_back_as_the_same_plant(tmp_path):
    true = with_parameters(load_plant(ARM), **TRUE_ARM).with_initial_state([0.1, -0.2, 0.30000000000000004])
    written = save_plant(true, tmp_path / 'identified.yaml')
    assert written == (tmp_path / 'identified.xml', tmp_path / 'identified.yaml')
    assert mjcf_model_path(tmp_path / 'identified.yaml') == tmp_path / 'identified.xml'
    loaded = load_plant(tmp_path / 'identified.yaml')
    assert loaded.content_hash() == true.content_hash()
    assert loaded.initial_positions == true.initial_positions and loaded.initial_velocities == true.initial_velocities
    assert loaded.model.jnt_stiffness.tolist() == TRUE_ARM['joint_stiffness']


# ------------------------------------------------------------------------------------------------ recorded sessions
@pytest.fixture(scope='module')
def arm_session(tmp_path_factory):
    """A 2 s lockstep session (`ninode session`, ROS processes) of a linear NI controller designed for the nominal
    arm, run on an arm with other springs and with joint damping (TRUE_ARM)."""
    from ninode_ros import cli

    folder = tmp_path_factory.mktemp('identification_mjcf')
    plant = with_parameters(load_plant(ARM), **TRUE_ARM)
    plant_file = folder / 'arm_true.yaml'
    save_plant(plant, plant_file)
    controller = folder / 'linear_ni_arm.yaml'
    assert cli.main(['init', '--plant', str(ARM), '--out', str(controller), '--kind', 'linear_ni']) == 0
    session = record_session(folder, 'arm', controller, 'lockstep', 2.0, plant=plant_file)
    return {'folder': folder, 'plant': plant, 'controller': controller, 'session': session}


@pytest.mark.ros
@pytest.mark.slow
def test_train_from_mcap_on_an_mjcf_session(arm_session, capsys):
    from ninode_ros.files.controller_file import load_controller
    from ninode_ros.training.offline import run_from_mcap

    out = arm_session['folder'] / 'fine_tuned.yaml'
    plant_out = arm_session['folder'] / 'identified_arm.yaml'
    overrides = {'steps': 3, 'horizon': 500, 'warmup_steps': 0, 'learning_rate': 2e-2}
    assert run_from_mcap([arm_session['session']], out, plant_out=plant_out, progress=False,
                         train_overrides=overrides) == 0
    printed = capsys.readouterr().out
    assert 'identified MJCF plant from 1000 transitions' in printed
    assert f'and its model {mjcf_model_path(plant_out)}' in printed
    identified = load_plant(plant_out)
    assert isinstance(identified, MjcfDescription)
    true = model_values(arm_session['plant'])
    got = model_values(identified)
    for kind in ('joint_stiffness', 'joint_damping'):
        np.testing.assert_allclose(got[kind], true[kind], rtol=1e-9)          # the 2 % asked, in fact round-off
    assert set(model_differences(arm_session['plant'].model, identified.model)) <= set(CHANGEABLE_FIELDS)
    tuned, meta = load_controller(out, plant=identified)
    assert meta['certificate'].holds
    assert meta['certificate'].eta == pytest.approx(identified.eta, rel=1e-12)
    assert meta['extra']['identified_from'] == [str(arm_session['session'])]
    assert meta['extra']['train_steps'] == 3
    assert mujoco.mj_id2name(identified.model, mujoco.mjtObj.mjOBJ_JOINT, 2) == 'wrist'
