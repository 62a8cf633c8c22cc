"""The closed loop, its cost, and the two references (LQR, open-loop optimum) against independent computations."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.model import closed_loop, controllers, objective
from ninode_ros.training import lqr, open_loop
from plant_sim.dynamics import plant_arrays, plant_step, stiffness_matrix

from support import ARRAYS, CHAIN, ETA

Q0 = jnp.array([1.0, 2.0, 3.0])
V0 = jnp.zeros(3)

SMALL_CONFIGS = {
    'ninode': dict(n=3, widths=(8,), jr_hidden=(8,)),
    'ninode_dg': dict(n=3, widths=(8,), jr_hidden=(8,), integrator='discrete_gradient', dg_iterations=4),
    'linear_ni': dict(n=3),
    'ppf': dict(n=3),
    'lstm': dict(n=3, hidden=8),
}


def make_controller(name, seed=0):
    kind = 'ninode' if name.startswith('ninode') else name
    return controllers.init_controller(kind, SMALL_CONFIGS[name], seed, ETA)


def python_loop(params, q0, v0, n_steps, h):
    """The closed loop written out by hand: controllers.step (the interface, not the hoisted step) then plant_step."""
    step = jax.jit(lambda x2, q: controllers.step(params, x2, q, None, h))
    plant = jax.jit(lambda q, v, u: plant_step(ARRAYS, q, v, u))
    x2, q, v = controllers.initial_state(params), q0, v0
    qs, vs, us, x2s = [], [], [], []
    for _ in range(n_steps):
        x2, u = step(x2, q)
        q, v = plant(q, v, u)
        qs.append(q), vs.append(v), us.append(u), x2s.append(x2)
    return objective.Trajectory(*(np.array(a) for a in (qs, vs, us, x2s)))


@pytest.mark.parametrize('name', list(SMALL_CONFIGS))
def test_rollout_matches_python_loop_over_step_and_plant_step(name):
    params = make_controller(name)
    n_steps = 150
    expected = python_loop(params, Q0, V0, n_steps, CHAIN.timestep)
    traj = closed_loop.rollout_jit(params, ARRAYS, Q0, V0, n_steps=n_steps)
    for field in objective.Trajectory._fields:
        np.testing.assert_allclose(getattr(traj, field), getattr(expected, field), rtol=1e-12, atol=1e-12,
                                   err_msg=field)
    # and the force actually moves the chain away from the uncontrolled motion (a controller that does something)
    free = closed_loop.open_loop_trajectory(ARRAYS, Q0, V0, jnp.zeros((n_steps, 3)))
    assert np.max(np.abs(np.asarray(traj.q) - np.asarray(free.q))) > 1e-6


def test_rollout_batch_and_remat_blocks_give_the_same_values_and_gradients():
    params = make_controller('ninode', seed=3)
    q0s = jnp.array([[1.0, 2.0, 3.0], [-0.5, 0.1, 0.2]])
    v0s = jnp.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.5]])
    batch = closed_loop.rollout_batch(params, ARRAYS, q0s, v0s, n_steps=200)
    for i in range(2):
        single = closed_loop.rollout_jit(params, ARRAYS, q0s[i], v0s[i], n_steps=200)
        np.testing.assert_allclose(batch.q[i], single.q, rtol=1e-13, atol=1e-13)

    def total(p, block):
        return objective.cost(closed_loop.rollout(p, ARRAYS, Q0, V0, 200, checkpoint_every=block))

    params = make_controller('linear_ni', seed=3)   # (a cheap compile; the remat logic does not depend on the kind)
    j_plain, g_plain = jax.jit(jax.value_and_grad(lambda p: total(p, 0)))(params)
    j_remat, g_remat = jax.jit(jax.value_and_grad(lambda p: total(p, 40)))(params)
    assert float(j_plain) == pytest.approx(float(j_remat), rel=1e-14)
    scale = max(float(jnp.max(jnp.abs(a))) for a in jax.tree.leaves(g_plain))
    for a, b in zip(jax.tree.leaves(g_plain), jax.tree.leaves(g_remat)):   # equal up to summation order
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10 * scale)
    with pytest.raises(ValueError, match='divide'):
        total(params, 33)


def test_cost_is_the_documented_sum_in_both_readings():
    rng = np.random.default_rng(0)
    traj = objective.Trajectory(*(rng.normal(size=(7, 3)) for _ in range(3)), np.zeros((7, 2)))
    masses = np.array(CHAIN.masses)
    expected_qv = sum(traj.q[k] @ traj.q[k] + traj.v[k] @ traj.v[k] + 0.1 * traj.force[k] @ traj.force[k]
                      for k in range(7))
    expected_qp = sum(traj.q[k] @ traj.q[k] + (masses * traj.v[k]) @ (masses * traj.v[k])
                      + 0.1 * traj.force[k] @ traj.force[k] for k in range(7))
    assert float(objective.cost(traj)) == pytest.approx(expected_qv, rel=1e-14)
    assert float(objective.cost(traj, masses, reading='qp')) == pytest.approx(expected_qp, rel=1e-14)
    assert float(objective.cost(traj, q_weight=2.0, r_weight=0.0)) == pytest.approx(
        2 * sum(traj.q[k] @ traj.q[k] + traj.v[k] @ traj.v[k] for k in range(7)), rel=1e-14)
    with pytest.raises(ValueError):
        objective.cost(traj, reading='qp')


def test_zero_control_cost_matches_the_spec_numbers():
    # docs/model.md §8.1: J_open = 9.04e4 (r = 1/8), 6.30e6 (r = 1), 2.77e8 (r = 4) for x = (q, qdot)
    for r, expected in [(0.125, 9.04e4), (1.0, 6.30e6), (4.0, 2.77e8)]:
        traj = closed_loop.open_loop_trajectory(ARRAYS, r * Q0, V0, jnp.zeros((5000, 3)))
        assert float(objective.cost(traj)) == pytest.approx(expected, rel=5e-3)


def test_open_loop_trajectory_is_plant_step_applied_to_the_forces():
    forces = np.random.default_rng(1).normal(size=(50, 3))
    traj = closed_loop.open_loop_trajectory(ARRAYS, Q0, V0, forces)
    q, v = np.asarray(Q0), np.asarray(V0)
    for k in range(50):
        q, v = plant_step(plant_arrays(CHAIN), q, v, forces[k])
        np.testing.assert_allclose(traj.q[k], q, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(traj.v[k], v, rtol=1e-13, atol=1e-13)


def test_linearisation_is_semi_implicit_euler():
    a, b = lqr.linearise(ARRAYS)
    h, m_inv, k = CHAIN.timestep, np.diag(1 / np.array(CHAIN.masses)), stiffness_matrix(CHAIN.k_linear)
    eye = np.eye(3)
    # v' = v + h M^-1 (-K q + u),  q' = q + h v'
    np.testing.assert_allclose(a, np.block([[eye - h * h * m_inv @ k, h * eye], [-h * m_inv @ k, eye]]), atol=1e-15)
    np.testing.assert_allclose(b, np.vstack([h * h * m_inv, h * m_inv]), atol=1e-15)


def test_linearisation_is_the_jacobian_of_plant_step_at_the_origin():
    # lqr.linearise evaluates A's columns at +-1e-30 e_i (robust to a kink at the origin, see its docstring): on the
    # smooth chain that is jax.jacfwd at exactly 0, to the last bit, so the LQR's numbers are those of the Jacobian
    def step_x(x, u):
        return jnp.concatenate(plant_step(ARRAYS, x[:3], x[3:], u))

    a, b = lqr.linearise(ARRAYS)
    np.testing.assert_array_equal(a, jax.jacfwd(step_x, argnums=0)(jnp.zeros(6), jnp.zeros(3)))
    np.testing.assert_array_equal(b, jax.jacfwd(step_x, argnums=1)(jnp.zeros(6), jnp.zeros(3)))


@pytest.mark.parametrize('reading', ['qv', 'qp'])
def test_lqr_stabilises_and_its_cost_is_the_riccati_value_on_the_linear_chain(reading):
    solution = lqr.solve_lqr(ARRAYS, reading=reading)
    eigenvalues = np.linalg.eigvals(lqr.closed_loop_matrix(solution))
    assert np.max(np.abs(eigenvalues)) < 1.0
    # P solves the DARE with cross term: P = Qb + A^T P A - (A^T P B + S)(Rb + B^T P B)^-1 (B^T P A + S^T)
    linear = plant_arrays(dataclasses.replace(CHAIN, k_cubic=(0.0, 0.0, 0.0)))
    a, b = lqr.linearise(linear)
    masses = np.array(CHAIN.masses)
    t = np.eye(6) if reading == 'qv' else np.diag(np.concatenate([np.ones(3), masses]))
    x0 = t @ np.concatenate([np.asarray(Q0), np.zeros(3)])
    traj = lqr.lqr_rollout_jit(solution, linear, Q0, V0, n_steps=5000)
    j = float(objective.cost(traj, masses, reading=reading))
    assert j == pytest.approx(float(x0 @ solution.riccati @ x0), rel=1e-6)
    # and a perturbed gain does worse (the LQR gain is the optimum among linear state feedbacks)
    worse = solution._replace(gain=solution.gain * 1.1)
    assert float(objective.cost(lqr.lqr_rollout_jit(worse, linear, Q0, V0, n_steps=5000), masses,
                                  reading=reading)) > j


def finite_horizon_optimum(a, b, x0, n_steps, q_weight=1.0, r_weight=0.1):
    """min over u_0..u_{N-1} of sum x_{k+1}^T Q x_{k+1} + u_k^T R u_k for x_{k+1} = A x_k + B u_k (backward Riccati)."""
    qm, rm = q_weight * np.eye(a.shape[0]), r_weight * np.eye(b.shape[1])
    q_bar, r_bar, s_bar = a.T @ qm @ a, rm + b.T @ qm @ b, a.T @ qm @ b
    p = np.zeros_like(a)
    for _ in range(n_steps):
        cross = a.T @ p @ b + s_bar
        p = q_bar + a.T @ p @ a - cross @ np.linalg.solve(r_bar + b.T @ p @ b, cross.T)
        p = 0.5 * (p + p.T)   # without this the recursion drifts (0.4% at N = 1000)
    return float(x0 @ p @ x0)


def test_open_loop_optimum_reaches_the_finite_horizon_riccati_optimum_on_the_linear_chain():
    linear = plant_arrays(dataclasses.replace(CHAIN, k_cubic=(0.0, 0.0, 0.0)))
    n_steps = 1000   # 2 s: short enough that the finite horizon matters (the LQR warm start is not optimal)
    a, b = lqr.linearise(linear)
    optimum = finite_horizon_optimum(a, b, np.concatenate([np.asarray(Q0), np.zeros(3)]), n_steps)
    result = open_loop.optimise_forces(linear, Q0, V0, n_steps)
    assert result.J_initial > optimum * (1 + 1e-4)
    assert result.J == pytest.approx(optimum, rel=1e-7)


def test_open_loop_optimum_improves_on_lqr_on_the_nonlinear_chain():
    result = open_loop.optimise_forces(ARRAYS, 2.0 * Q0, V0, 5000, max_iterations=300)
    assert result.J < result.J_initial * (1 - 1e-3)
    traj = closed_loop.open_loop_trajectory(ARRAYS, 2.0 * Q0, V0, result.forces)
    assert float(objective.cost(traj)) == pytest.approx(result.J, rel=1e-12)


def test_controller_substeps_integrate_the_controller_with_q_held():
    params = make_controller('ninode', seed=1)
    h = CHAIN.timestep
    base = closed_loop.rollout_jit(params, ARRAYS, Q0, V0, n_steps=30)
    same = closed_loop.rollout_jit(params, ARRAYS, Q0, V0, n_steps=30, substeps=1)
    np.testing.assert_array_equal(base.q, same.q)
    fine = closed_loop.rollout_jit(params, ARRAYS, Q0, V0, n_steps=30, substeps=3)
    step = jax.jit(lambda x2, q: controllers.step(params, x2, q, None, h / 3))
    x2, q, v = controllers.initial_state(params), Q0, V0
    for k in range(30):
        for _ in range(3):
            x2, u = step(x2, q)
        q, v = plant_step(ARRAYS, q, v, u)
        np.testing.assert_allclose(fine.force[k], u, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(fine.q[-1], q, rtol=1e-12)
