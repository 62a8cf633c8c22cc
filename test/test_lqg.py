"""The LQR and the output-feedback LQG on any plant: the linearisation of plant_step on MJCF plants, the Riccati value
on an exactly linear MJCF plant, the observer's convergence from an unknown initial state, stabilisation of the arm
and of the paper's chain."""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.model import closed_loop, objective
from ninode_ros.training import lqg, lqr
from plant_sim.dynamics import plant_arrays
from plant_sim.plant_file import load_plant

from support import ARRAYS, CHAIN, PARAMS

N_STEPS = 5000


@pytest.fixture(scope='module')
def linear_mjcf():
    """The linear 3-mass chain as MJCF (exactly linear: the paper chain's masses and k_linear) and its LQG design."""
    plant = load_plant(PARAMS / 'plant_chain_3mass_linear.yaml')
    arrays = plant_arrays(plant)
    return plant, arrays, lqg.design_lqg(arrays)


@pytest.fixture(scope='module')
def arm():
    plant = load_plant(PARAMS / 'plant_arm_3link.yaml')
    return plant, plant_arrays(plant)


def initial_state(plant):
    return jnp.asarray(plant.initial_positions), jnp.asarray(plant.initial_velocities)


@pytest.mark.slow
def test_linearisation_of_the_linear_mjcf_chain_is_that_of_the_linear_chain(linear_mjcf):
    # the MJCF chain's tendon springs have a zero-width deadband (a kink at length 0, which the origin sits on):
    # lqr.linearise must still give their full stiffness, i.e. exactly the chain's semi-implicit Euler Jacobians
    _, arrays, solution = linear_mjcf
    a, b = lqr.linearise(plant_arrays(dataclasses.replace(CHAIN, k_cubic=(0.0, 0.0, 0.0))))
    np.testing.assert_allclose(solution.lqr.a, a, rtol=0, atol=1e-12)
    np.testing.assert_allclose(solution.lqr.b, b, rtol=0, atol=1e-15)


@pytest.mark.slow
def test_lqr_cost_is_the_riccati_value_on_the_linear_mjcf_chain(linear_mjcf):
    plant, arrays, solution = linear_mjcf
    q0, v0 = initial_state(plant)
    traj = lqr.lqr_rollout_jit(solution.lqr, arrays, q0, v0, n_steps=N_STEPS)
    x0 = np.concatenate([q0, v0])
    assert float(objective.cost(traj)) == pytest.approx(float(x0 @ solution.lqr.riccati @ x0), rel=1e-9)
    assert lqg.spectral_radius(lqr.closed_loop_matrix(solution.lqr)) < 1.0


@pytest.mark.slow
def test_lqg_observer_error_converges_to_zero_from_an_unknown_initial_state(linear_mjcf):
    plant, arrays, solution = linear_mjcf
    q0, v0 = initial_state(plant)
    traj = lqg.lqg_rollout_jit(solution, arrays, q0, v0, n_steps=N_STEPS)
    error = np.concatenate([traj.q, traj.v], axis=1) - np.asarray(traj.x2)    # x_{k+1} - x_hat_{k+1|k}
    # the plant is linear, so e_{k+1} = A (I - L C) e_k from e_0 = x_0 - 0, whatever the forces
    observer = lqg.observer_matrix(solution)
    radius = lqg.spectral_radius(observer)
    assert radius < lqg.spectral_radius(lqr.closed_loop_matrix(solution.lqr)) < 1.0     # faster than the loop
    e = np.concatenate([q0, v0])
    for k in range(40):
        e = observer @ e
        np.testing.assert_allclose(error[k], e, rtol=1e-9, atol=1e-9 * np.linalg.norm(error[0]))
    assert np.linalg.norm(error[0]) > 1.0
    assert np.linalg.norm(error[200]) < 1e-12 * np.linalg.norm(error[0])
    assert np.linalg.norm(error[-1]) < 1e-15
    assert float(objective.q_final_ratio(traj, q0)) < 1e-6


@pytest.mark.slow
def test_lqr_stabilises_the_arm_under_gravity(arm):
    plant, arrays = arm
    solution = lqr.solve_lqr(arrays)
    assert lqg.spectral_radius(lqr.closed_loop_matrix(solution)) < 1.0
    q0, v0 = initial_state(plant)
    traj = lqr.lqr_rollout_jit(solution, arrays, q0, v0, n_steps=N_STEPS)
    zero = closed_loop.open_loop_trajectory(arrays, q0, v0, jnp.zeros((N_STEPS, plant.n)))
    assert np.linalg.norm(traj.q[-1]) < 1e-9 and np.linalg.norm(traj.v[-1]) < 1e-9
    assert float(objective.cost(traj)) < 0.05 * float(objective.cost(zero))


def test_lqr_refuses_reading_qp_on_an_mjcf_plant(arm):
    _, arrays = arm
    with pytest.raises(ValueError, match="reading 'qp' needs a plant with constant diagonal masses"):
        lqr.solve_lqr(arrays, reading='qp')


@pytest.mark.slow
def test_lqg_stabilises_the_paper_chain_at_r_1():
    solution = lqg.design_lqg(ARRAYS)
    q0, v0 = jnp.asarray(CHAIN.initial_positions), jnp.zeros(3)
    traj = lqg.lqg_rollout_jit(solution, ARRAYS, q0, v0, n_steps=N_STEPS)
    assert float(objective.q_final_ratio(traj, q0)) < 1e-6
    j = float(objective.cost(traj))
    zero = closed_loop.open_loop_trajectory(ARRAYS, q0, v0, jnp.zeros((N_STEPS, 3)))
    full_state = lqr.lqr_rollout_jit(solution.lqr, ARRAYS, q0, v0, n_steps=N_STEPS)
    # positions only (and an observer that starts at 0) costs more than the full state, less than no control
    assert float(objective.cost(full_state)) < j < float(objective.cost(zero))


def test_design_lqg_refuses_non_positive_noise():
    with pytest.raises(ValueError, match='process_noise and measurement_noise must be > 0'):
        lqg.design_lqg(ARRAYS, measurement_noise=0.0)


@pytest.mark.slow
def test_the_tuned_observer_is_the_best_of_its_grid_and_no_worse_than_the_default():
    """tuned_lqg returns the lowest J of its grid; the grid holds the default V, so tuning never costs J (on the
    paper chain from q0 = (1, 2, 3) it gains: measured 5.8e5 at V = 1e-4, 9.7e4 at V = 1)."""
    q0, v0 = jnp.asarray(CHAIN.initial_positions), jnp.zeros(3)
    grid = (1e-4, 1e-2, 1.0, 1e2)
    tuned, trajectory, j = lqg.tuned_lqg(ARRAYS, q0, v0, N_STEPS, grid=grid)
    costs = [float(objective.cost(lqg.lqg_rollout_jit(lqg.design_lqg(ARRAYS, measurement_noise=v), ARRAYS, q0, v0,
                                                      n_steps=N_STEPS))) for v in grid]
    assert j == min(costs) and tuned.measurement_noise[0, 0] == grid[int(np.argmin(costs))]
    assert float(objective.cost(trajectory)) == j       # the chosen design's own rollout, not another one
    assert lqg.DEFAULT_MEASUREMENT_NOISE in lqg.MEASUREMENT_NOISE_GRID
    assert j < costs[0]
