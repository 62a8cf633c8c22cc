"""The plant: chain descriptions, the spring law, eta, and conformance of the JAX and MJX plants with MuJoCo C."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from plant_sim.chain import (
    ChainDescription,
    ChainDescriptionError,
    chain_from_dict,
    load_chain,
    paper_chain,
    save_chain,
)
from plant_sim.dynamics import (
    plant_arrays,
    plant_energy,
    plant_eta,
    plant_rollout,
    potential_energy,
    spring_force,
    stiffness_matrix,
)
from plant_sim.mujoco_plant import MjxPlant, MujocoPlant, chain_mjcf


def random_chain(n, seed, damping=True):
    rng = np.random.default_rng(seed)
    return ChainDescription(
        masses=rng.uniform(0.01, 0.05, n), k_linear=rng.uniform(5.0, 25.0, n), k_cubic=rng.uniform(0.0, 5.0, n),
        damping=rng.uniform(0.0, 0.02, n) if damping else np.zeros(n), timestep=0.002,
        initial_positions=rng.uniform(-1.0, 1.0, n), initial_velocities=rng.uniform(-1.0, 1.0, n))


def test_paper_chain_file_is_the_paper_example(plant_params):
    chain = load_chain(plant_params)
    assert chain == paper_chain(1.0)
    np.testing.assert_array_equal(stiffness_matrix(chain.k_linear), [[25, -10, 0], [-10, 30, -20], [0, -20, 20]])
    assert plant_eta(chain) == pytest.approx(2.579040, abs=1e-6)


@pytest.mark.parametrize('n', [1, 3, 20])
def test_jax_plant_matches_mujoco_c_over_5000_steps(n):
    chain = paper_chain(1.0) if n == 3 else random_chain(n, seed=n)
    forces = np.random.default_rng(7).uniform(-5.0, 5.0, (5000, n))
    q_mj, v_mj = MujocoPlant(chain).rollout(forces)
    q_jx, v_jx = plant_rollout(plant_arrays(chain), jnp.asarray(chain.initial_positions),
                               jnp.asarray(chain.initial_velocities), jnp.asarray(forces))
    assert np.abs(q_mj - np.asarray(q_jx)).max() <= 1e-9
    assert np.abs(v_mj - np.asarray(v_jx)).max() <= 1e-9


def test_mjx_backend_matches_mujoco_c():
    chain = random_chain(3, seed=11)
    forces = np.random.default_rng(3).uniform(-5.0, 5.0, (300, 3))
    q_mj, v_mj = MujocoPlant(chain).rollout(forces)
    q_x, v_x = MjxPlant(chain).rollout(chain.initial_positions, chain.initial_velocities, forces)
    assert np.abs(q_mj - np.asarray(q_x)).max() <= 1e-9
    assert np.abs(v_mj - np.asarray(v_x)).max() <= 1e-9


def test_mjcf_is_absolute_coordinates_with_unit_gear_motors():
    chain = random_chain(4, seed=1)
    plant = MujocoPlant(chain)
    m = plant.model
    assert m.nq == m.nv == m.nu == 4
    np.testing.assert_array_equal(m.actuator_gear[:, 0], 1.0)
    np.testing.assert_array_equal(m.body_parentid[1:], 0)  # every mass is a child of the world: qpos = q
    assert 'integrator="Euler"' in chain_mjcf(chain)
    np.testing.assert_allclose(plant.q, chain.initial_positions)


@pytest.mark.parametrize('scale', [1e-3, 1e-2, 1e-1, 1.0, 10.0, 1e2])
def test_eta_certifies_quadratic_growth_and_pl(scale):
    """V(q) >= eta|q|^2/2 and |grad V|^2/2 >= eta V at random q of every scale, for the paper's and random chains."""
    for chain in (paper_chain(), random_chain(3, 5), random_chain(20, 6)):
        eta = plant_eta(chain)
        q = scale * np.random.default_rng(0).normal(size=(500, chain.n))
        k_l, k_n = np.asarray(chain.k_linear), np.asarray(chain.k_cubic)
        V = potential_energy(k_l, k_n, q)
        grad = -spring_force(k_l, k_n, q)
        assert np.all(V >= 0.5 * eta * (q ** 2).sum(-1) * (1 - 1e-12))
        assert np.all(0.5 * (grad ** 2).sum(-1) >= eta * V * (1 - 1e-12))


def test_spring_force_is_minus_grad_of_potential():
    chain = random_chain(6, 2)
    k_l, k_n = jnp.asarray(chain.k_linear), jnp.asarray(chain.k_cubic)
    for q in np.random.default_rng(1).normal(scale=2.0, size=(20, 6)):
        auto = -jax.grad(lambda x: potential_energy(k_l, k_n, x))(jnp.asarray(q))
        np.testing.assert_allclose(spring_force(k_l, k_n, jnp.asarray(q)), auto, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(spring_force(np.asarray(chain.k_linear), np.asarray(chain.k_cubic), q), auto,
                                   rtol=1e-12, atol=1e-12)


def test_energy_is_nearly_conserved_without_control_or_damping():
    chain = paper_chain(1.0)
    arrays = plant_arrays(chain)
    q, v = plant_rollout(arrays, jnp.asarray(chain.initial_positions), jnp.zeros(3), jnp.zeros((5000, 3)))
    energy = np.asarray(plant_energy(arrays, q, v))
    assert plant_energy(arrays, np.asarray(chain.initial_positions), np.zeros(3)) == pytest.approx(25.0)
    # semi-implicit Euler conserves a modified energy: bounded oscillation, no drift (docs/model.md §7.6: ~1.7%)
    assert np.abs(energy / 25.0 - 1).max() < 0.03


def test_save_and_load_round_trip(tmp_path):
    chain = random_chain(5, 9)
    save_chain(chain, tmp_path / 'c.yaml')
    assert load_chain(tmp_path / 'c.yaml') == chain
    assert load_chain(tmp_path / 'c.yaml').content_hash() == chain.content_hash()
    assert chain.with_initial_state(np.zeros(5)).content_hash() == chain.content_hash()


def _paper_dict():
    return paper_chain().to_dict()


@pytest.mark.parametrize('field, value, message', [
    ('masses', [0.02, 0.0, 0.03], r'chain.masses\[1\] = 0.0 must be positive'),
    ('masses', [0.02, -1.0, 0.03], r'chain.masses\[1\] = -1.0 must be positive'),
    ('k_linear', [15.0, -10.0, 20.0], r'chain.k_linear\[1\] = -10.0 must be non-negative'),
    ('k_cubic', [5.0, float('nan'), 3.0], r'chain.k_cubic\[1\] = nan is not finite'),
    ('k_linear', [15.0, float('inf'), 20.0], r'chain.k_linear\[1\] = inf is not finite'),
    ('k_cubic', [5.0, 2.0], r'chain.k_cubic: has 2 entries, expected 3'),
    ('initial_positions', [1.0], r'chain.initial_positions: has 1 entries, expected 3'),
    ('damping', [0.0, 0.0, -0.1], r'chain.damping\[2\] = -0.1 must be non-negative'),
    ('timestep', 0.0, r'chain.timestep = 0.0 out of range'),
    ('timestep', 1.0, r'chain.timestep = 1.0 out of range'),
    ('timestep', 'fast', r'chain.timestep: expected a double'),
    ('masses', 'heavy', r'chain.masses: expected a list of numbers'),
    ('masses', [], r'chain.masses: needs at least one mass'),
])
def test_bad_description_names_the_field(field, value, message):
    d = _paper_dict()
    d[field] = value
    with pytest.raises(ChainDescriptionError, match=message):
        chain_from_dict(d)


def test_bad_files_name_the_problem(tmp_path):
    p = tmp_path / 'bad.yaml'
    p.write_text('plant: {ros__parameters: {chain: {masses: [0.1], k_linear: [1.0], k_cubic: [0.0]}}}')
    with pytest.raises(ChainDescriptionError, match='chain.timestep: missing'):
        load_chain(p)
    p.write_text('plant: [unclosed')
    with pytest.raises(ChainDescriptionError, match='malformed YAML'):
        load_chain(p)
    p.write_text(yaml.safe_dump({'other_node': {'ros__parameters': {}}}))
    with pytest.raises(ChainDescriptionError, match='no parameters for node /plant'):
        load_chain(p)
    d = _paper_dict()
    d['stiffness'] = [1.0]
    p.write_text(yaml.safe_dump({'plant': {'ros__parameters': {'chain': d}}}))
    with pytest.raises(ChainDescriptionError, match=r"unknown field\(s\) \['stiffness'\]"):
        load_chain(p)
    with pytest.raises(ChainDescriptionError, match='cannot read'):
        load_chain(tmp_path / 'missing.yaml')


def test_wildcard_node_entries_apply(tmp_path):
    p = tmp_path / 'w.yaml'
    d = _paper_dict()
    ts = d.pop('timestep')
    p.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'chain': {'timestep': ts}}},
                                 'plant': {'ros__parameters': {'chain': d}}}))
    assert load_chain(p) == paper_chain()
