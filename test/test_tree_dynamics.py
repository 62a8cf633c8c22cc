"""plant_sim.tree equals MuJoCo C: kinematics, mass matrix, bias and passive forces, energies, and 5000-step
rollouts under a random force for every example model under params/*.xml and for this file's own small models
(damping, armature, welded bodies, branches, slides under the world and on hinged bodies, 3-D hinges with
non-parallel axes, joint `ref`, fixed tendons with a deadband, damping and armature, RK4, eulerdamp disabled)."""
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from plant_sim.tree import (
    bias_force,
    forward_kinematics,
    kinetic_energy,
    mass_matrix,
    passive_force,
    potential_energy,
    tendon_spring_stretch,
    tree_arrays,
    tree_energy,
    tree_rollout,
    tree_step,
)

jax.config.update('jax_enable_x64', True)

PARAMS = Path(__file__).resolve().parents[1] / 'params'

ARM_3D = """
<mujoco model="arm_3d">
  <option timestep="0.002" integrator="Euler" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody>
    <body name="a" pos="0.1 0 0.2" quat="0.9 0.1 0.3 0.2">
      <joint name="j1" type="hinge" axis="0 0.3 1" pos="0.02 0 0.01" stiffness="20" springref="0.3" ref="0.1"
             damping="0.2" armature="0.01"/>
      <inertial pos="0.05 0.01 -0.1" mass="0.7" fullinertia="0.004 0.003 0.002 0.0003 -0.0002 0.0001"/>
      <body name="b" pos="0 0.05 -0.2" euler="20 -10 30">
        <joint name="j2" type="hinge" axis="1 0.2 0" pos="0 0.01 0" stiffness="10" springref="-0.2" damping="0.1"/>
        <inertial pos="0.03 0 -0.08" mass="0.4" diaginertia="0.002 0.0015 0.001"/>
        <body name="welded" pos="0.05 0.02 -0.1" euler="0 40 0">
          <inertial pos="0.02 0.01 0" quat="0.8 0.2 0.4 0.1" mass="0.2" diaginertia="0.0005 0.0004 0.0003"/>
          <body name="c" pos="0.05 0 -0.05">
            <joint name="j3" type="hinge" axis="0.3 -1 0.5" stiffness="5" damping="0.05" armature="0.002"/>
            <inertial pos="0 0.02 -0.06" mass="0.3" diaginertia="0.001 0.0008 0.0005"/>
          </body>
        </body>
      </body>
      <body name="side" pos="0 0.1 0">
        <joint name="j4" type="slide" axis="0.5 0.5 0.1" stiffness="30" damping="0.3"/>
        <inertial pos="0.01 0 0" mass="0.25" diaginertia="0.0003 0.0003 0.0003"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j3" gear="1"/>
    <motor joint="j1" gear="1"/>
    <motor joint="j4" gear="1"/>
    <motor joint="j2" gear="1"/>
  </actuator>
</mujoco>
"""

CART_PENDULUM_RK4 = """
<mujoco model="cart_pendulum_rk4">
  <option timestep="0.004" integrator="RK4" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody>
    <body name="cart" pos="0 0 0.5">
      <joint name="x" type="slide" axis="1 0 0" stiffness="8" damping="0.1"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
      <body name="pole" pos="0 0 0">
        <joint name="theta" type="hinge" axis="0 1 0" pos="0 0 0.02" stiffness="2" armature="0.001"/>
        <inertial pos="0 0 -0.25" mass="0.3" diaginertia="0.006 0.006 0.0002"/>
      </body>
    </body>
    <body name="base" pos="0.2 0.3 0" euler="10 0 -25">
      <body name="slider" pos="0 0.1 0">
        <joint name="y" type="slide" axis="0 1 0.2" stiffness="4" springref="0.05"/>
        <inertial pos="0.01 0 0" mass="0.5" diaginertia="0.002 0.002 0.002"/>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="coupling" stiffness="30" springlength="-0.02 0.03" damping="0.2">
      <joint joint="x" coef="1"/>
      <joint joint="y" coef="-0.7"/>
      <joint joint="theta" coef="0.1"/>
    </fixed>
    <fixed name="plain" stiffness="5" springlength="0.01 0.01">
      <joint joint="y" coef="1"/>
    </fixed>
    <fixed name="inertial" armature="0.05">
      <joint joint="x" coef="1"/>
      <joint joint="theta" coef="0.2"/>
    </fixed>
  </tendon>
  <actuator>
    <motor joint="x" gear="1"/>
    <motor joint="theta" gear="1"/>
    <motor joint="y" gear="1"/>
  </actuator>
</mujoco>
"""

NESTED_SLIDES_NO_EULERDAMP = """
<mujoco model="nested_slides_no_eulerdamp">
  <option timestep="0.002" integrator="Euler" gravity="0.5 -1 -9.81">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <worldbody>
    <body name="s1" quat="0.7 0 0.7 0.1">
      <joint name="s1" type="slide" axis="1 0 0" stiffness="12" damping="0.05" armature="0.01"/>
      <inertial pos="0 0.1 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
      <body name="s2" pos="0.1 0 0">
        <joint name="s2" type="slide" axis="0.2 1 0" stiffness="7"/>
        <inertial pos="0 0 0" mass="0.2" diaginertia="0.001 0.001 0.001"/>
        <body name="h3" pos="0 0 -0.1">
          <joint name="h3" type="hinge" axis="1 1 1" stiffness="3" damping="0.02"/>
          <inertial pos="0.05 0 -0.05" mass="0.1" diaginertia="0.0004 0.0003 0.0002"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="s1" gear="1"/>
    <motor joint="s2" gear="1"/>
    <motor joint="h3" gear="1"/>
  </actuator>
</mujoco>
"""

OWN_MODELS = {'arm_3d': ARM_3D, 'cart_pendulum_rk4': CART_PENDULUM_RK4,
              'nested_slides_no_eulerdamp': NESTED_SLIDES_NO_EULERDAMP}
EXAMPLES = sorted(path.name for path in PARAMS.glob('*.xml'))
MODEL_NAMES = sorted(OWN_MODELS) + EXAMPLES
STEPS = 5000
HOLD = 50


def evaluate(tree, q, v, force):
    """Everything compared with MuJoCo at one state, in one function (one compilation per model)."""
    return dict(poses=forward_kinematics(tree, q), mass=mass_matrix(tree, q), bias=bias_force(tree, q, v),
                passive=passive_force(tree, q, v), potential=potential_energy(tree, q),
                potential_at_zero=potential_energy(tree, jnp.zeros_like(q)), kinetic=kinetic_energy(tree, q, v),
                energy=tree_energy(tree, q, v), step=tree_step(tree, q, v, force))


EVALUATE = jax.jit(jax.vmap(evaluate, in_axes=(None, 0, 0, 0)))


def load_model(name: str) -> mujoco.MjModel:
    """The model named `name` (one of this file's or a params/ file), with MuJoCo's energy computation on."""
    if name in OWN_MODELS:
        model = mujoco.MjModel.from_xml_string(OWN_MODELS[name])
    else:
        model = mujoco.MjModel.from_xml_path(str(PARAMS / name))
    model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    return model


def mujoco_state(model: mujoco.MjModel, q, v) -> mujoco.MjData:
    """mjData at (q, v) after mj_forward."""
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(q) + model.qpos_spring
    data.qvel[:] = np.asarray(v)
    mujoco.mj_forward(model, data)
    return data


def random_states(model: mujoco.MjModel, count: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-1, 1, model.nv), rng.uniform(-2, 2, model.nv)) for _ in range(count)]


def ctrl_of_force(model: mujoco.MjModel, force) -> np.ndarray:
    """data.ctrl that applies the generalised force `force` (dof order) through the joints' gear-1 motors."""
    return np.asarray(force)[model.jnt_dofadr[model.actuator_trnid[:, 0]]]


def static_force_scale(model: mujoco.MjModel) -> float:
    """The largest generalised force that holds the model still at a random configuration of size 0.1."""
    q = np.random.default_rng(1).uniform(-0.1, 0.1, model.nv)
    data = mujoco_state(model, q, np.zeros(model.nv))
    return float(np.max(np.abs(data.qfrc_bias - data.qfrc_passive)))


def random_force(model: mujoco.MjModel, rng) -> np.ndarray:
    """STEPS forces, uniform up to the static scale, each held for HOLD steps (0.1 s at h = 0.002): the undamped
    examples swing up to about 1 rad; three times that drives arm_3link and beam_10link unstable under Euler (MuJoCo
    C's trajectory too becomes NaN)."""
    held = static_force_scale(model) * rng.uniform(-1, 1, (STEPS // HOLD, model.nv))
    return np.repeat(held, HOLD, axis=0)


def mujoco_rollout(model: mujoco.MjModel, q0, v0, forces) -> np.ndarray:
    """q = qpos - springref after each mj_step with data.ctrl = the motors' share of each force."""
    data = mujoco_state(model, q0, v0)
    qs = np.empty((len(forces), model.nv))
    for i, force in enumerate(forces):
        data.ctrl[:] = ctrl_of_force(model, force)
        mujoco.mj_step(model, data)
        qs[i] = data.qpos - model.qpos_spring
    return qs


@pytest.fixture(scope='module', params=MODEL_NAMES)
def loaded(request):
    model = load_model(request.param)
    return model, tree_arrays(model)


@pytest.fixture(scope='module')
def compared(loaded):
    """(model, [mjData after mj_forward], [mjData after mj_step], ours) at 5 random states with a random force."""
    model, tree = loaded
    states = random_states(model, 5)
    forces = np.random.default_rng(3).uniform(-1, 1, (len(states), model.nv))
    forwarded = [mujoco_state(model, q, v) for q, v in states]
    stepped = [mujoco_state(model, q, v) for q, v in states]
    for data, force in zip(stepped, forces):
        data.ctrl[:] = ctrl_of_force(model, force)
        mujoco.mj_step(model, data)
    q, v = jnp.asarray([s[0] for s in states]), jnp.asarray([s[1] for s in states])
    ours = jax.tree_util.tree_map(np.asarray, EVALUATE(tree, q, v, jnp.asarray(forces)))
    return model, forwarded, stepped, ours


def test_mass_matrix_of_the_3_mass_chain_equals_mj_full_m():
    """The quick check (one small compilation): M of the 3-mass chain at a random configuration."""
    model = load_model('chain_3mass_linear.xml')
    q, v = random_states(model, 1)[0]
    full = np.zeros((3, 3))
    mujoco.mj_fullM(model, mujoco_state(model, q, v), full)
    assert np.max(np.abs(jax.jit(mass_matrix)(tree_arrays(model), jnp.asarray(q)) - full)) <= 1e-12 * np.max(full)


def test_the_examples_are_there():
    assert {'arm_3link.xml', 'beam_10link.xml', 'chain_3mass_linear.xml', 'chain_100mass_linear.xml'} <= set(EXAMPLES)


@pytest.mark.slow     # the shared fixture compiles everything for each model: 5-15 s
def test_forward_kinematics_equals_mujoco(compared):
    model, forwarded, _, ours = compared
    for i, data in enumerate(forwarded):
        for field in ('xpos', 'xipos', 'xanchor', 'xaxis', 'xmat', 'ximat'):
            expected = getattr(data, field)
            np.testing.assert_allclose(np.reshape(getattr(ours['poses'], field)[i], expected.shape), expected,
                                       rtol=0, atol=1e-14, err_msg=field)


@pytest.mark.slow     # the shared fixture compiles everything for each model: 5-15 s
def test_mass_matrix_equals_mj_full_m(compared):
    model, forwarded, _, ours = compared
    for i, data in enumerate(forwarded):
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        assert np.max(np.abs(ours['mass'][i] - full)) <= 1e-12 * np.max(np.abs(full))
        np.testing.assert_array_equal(ours['mass'][i], ours['mass'][i].T)


@pytest.mark.slow     # the shared fixture compiles everything for each model: 5-15 s
def test_bias_force_equals_qfrc_bias(compared):
    model, forwarded, _, ours = compared
    for i, data in enumerate(forwarded):
        scale = max(np.max(np.abs(data.qfrc_bias)), 1e-300)
        assert np.max(np.abs(ours['bias'][i] - data.qfrc_bias)) <= 1e-12 * scale


@pytest.mark.slow     # the shared fixture compiles everything for each model: 5-15 s
def test_passive_force_equals_qfrc_passive(compared):
    model, forwarded, _, ours = compared
    for i, data in enumerate(forwarded):
        scale = max(np.max(np.abs(data.qfrc_passive)), 1e-300)
        assert np.max(np.abs(ours['passive'][i] - data.qfrc_passive)) <= 1e-12 * scale


@pytest.mark.slow     # the shared fixture compiles everything for each model: 5-15 s
def test_energies_equal_mujocos_up_to_the_constant_at_zero(compared):
    model, forwarded, _, ours = compared
    at_zero = mujoco_state(model, np.zeros(model.nv), np.zeros(model.nv)).energy[0]
    assert np.all(ours['potential_at_zero'] == 0.0)
    for i, data in enumerate(forwarded):
        scale = abs(data.energy[0]) + abs(at_zero) + abs(data.energy[1])
        assert abs(ours['potential'][i] - (data.energy[0] - at_zero)) <= 1e-12 * scale
        assert abs(ours['kinetic'][i] - data.energy[1]) <= 1e-12 * scale
        assert abs(ours['energy'][i] - ours['potential'][i] - ours['kinetic'][i]) <= 1e-15 * scale


@pytest.mark.slow     # the shared fixture compiles everything for each model: 5-15 s
def test_single_step_equals_mj_step(compared):
    model, _, stepped, ours = compared
    q_next, v_next = ours['step']
    for i, data in enumerate(stepped):
        np.testing.assert_allclose(q_next[i], data.qpos - model.qpos_spring, rtol=0, atol=1e-13)
        np.testing.assert_allclose(v_next[i], data.qvel, rtol=0, atol=1e-11 * max(1.0, np.max(np.abs(data.qvel))))


@pytest.mark.slow
def test_rollout_matches_mujoco_c_over_5000_steps(loaded):
    """5000 steps from a random state under a random force (random_force): positions within 1e-9 of mj_step's (and
    the trajectory moves: it is not a test of standing still)."""
    model, tree = loaded
    rng = np.random.default_rng(2)
    q0, v0 = rng.uniform(-0.1, 0.1, model.nv), rng.uniform(-0.1, 0.1, model.nv)
    forces = random_force(model, rng)
    expected = mujoco_rollout(model, q0, v0, forces)
    qs, _ = jax.jit(tree_rollout)(tree, jnp.asarray(q0), jnp.asarray(v0), jnp.asarray(forces))
    error = np.max(np.abs(np.asarray(qs) - expected))
    assert error <= 1e-9, f'max position error {error:.3g} over {STEPS} steps'
    assert np.max(np.abs(expected)) > 1e-2


@pytest.mark.slow
def test_step_under_vmap_over_states_and_over_parameters():
    """vmap over a batch of states equals stepping each; vmap over a stack of trees (the structure is static, the
    arrays are batched) equals stepping with each tree."""
    model = load_model('arm_3d')
    tree = tree_arrays(model)
    states = random_states(model, 4)
    q, v = jnp.asarray([s[0] for s in states]), jnp.asarray([s[1] for s in states])
    force = jnp.ones((4, model.nv))
    step = jax.jit(tree_step)
    batched = jax.jit(jax.vmap(tree_step, in_axes=(None, 0, 0, 0)))(tree, q, v, force)
    for i in range(4):
        np.testing.assert_allclose(batched[1][i], step(tree, q[i], v[i], force[i])[1], rtol=1e-13, atol=1e-13)
    heavier = tree._replace(body_mass=tree.body_mass * 1.5)
    stacked = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), tree, heavier)
    per_tree = jax.jit(jax.vmap(tree_step, in_axes=(0, None, None, None)))(stacked, q[0], v[0], force[0])
    np.testing.assert_allclose(per_tree[1][1], step(heavier, q[0], v[0], force[0])[1], rtol=1e-13, atol=1e-13)
    assert not np.allclose(per_tree[1][0], per_tree[1][1])


@pytest.mark.slow
def test_gradient_of_a_5000_step_rollout_matches_central_differences():
    """d/du of |q_N|^2 + |v_N|^2 / 10 under a constant force u, reverse mode through 5000 scan steps, against a
    central finite difference along a random direction (relative agreement 1e-6)."""
    model = load_model('arm_3d')
    tree = tree_arrays(model)
    rng = np.random.default_rng(4)
    q0, v0 = jnp.asarray(rng.uniform(-0.1, 0.1, model.nv)), jnp.zeros(model.nv)

    def cost(u):
        qs, vs = tree_rollout(tree, q0, v0, jnp.broadcast_to(u, (STEPS, model.nv)))
        return jnp.sum(qs[-1] ** 2) + 0.1 * jnp.sum(vs[-1] ** 2)

    u = jnp.asarray(rng.uniform(-0.5, 0.5, model.nv))
    value, gradient = jax.jit(jax.value_and_grad(cost))(u)
    assert np.all(np.isfinite(gradient)) and np.isfinite(value)
    direction = jnp.asarray(rng.standard_normal(model.nv))
    eps = 1e-5
    jitted = jax.jit(cost)
    central = (jitted(u + eps * direction) - jitted(u - eps * direction)) / (2 * eps)
    assert abs(central - gradient @ direction) <= 1e-6 * abs(central)


def test_tendon_armature_across_kinematic_trees_is_refused():
    model = mujoco.MjModel.from_xml_string(CART_PENDULUM_RK4.replace('damping="0.2">', 'damping="0.2" armature="1">'))
    with pytest.raises(ValueError, match='more than one kinematic tree'):
        tree_arrays(model)


def test_a_zero_width_tendon_deadband_is_a_linear_spring_to_autodiff_at_its_rest_length():
    """springlength "0 0": the stretch is the tendon length, so its derivative at the rest length is exactly 1 (a
    clip-based stretch gives JAX's tie slope 1/4 there: a wrong Jacobian at q = 0, the linearisation point)."""
    tree = tree_arrays(mujoco.MjModel.from_xml_path(str(PARAMS / 'chain_3mass_linear.xml')))
    jacobian = jax.jacfwd(lambda q: tendon_spring_stretch(tree, q))(jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(jacobian), np.asarray(tree.tendon_coef))
