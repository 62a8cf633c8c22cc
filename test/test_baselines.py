"""The baselines (docs/model.md §6.2, §6.3): the linear NI controller, PPF in Hamiltonian form and the LSTM; exact
discrete
dissipation of implicit midpoint; and the negative controls: controllers violating the DC-gain condition are detected
unstable by the same harness that passes the certified ones."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from ninode_ros.model import certified_loop, controllers, linear_ni, ppf
from ninode_ros.model.integrators import discrete_gradient_step, implicit_midpoint_hamiltonian_step
from plant_sim.dynamics import stiffness_matrix

from support import ARRAYS, CHAIN, DG, ETA, ROLLOUT, randomized

K = stiffness_matrix(CHAIN.k_linear)
JACOBIAN = jax.jit(certified_loop.origin_jacobian)


def max_real_eigenvalue(params):
    return float(np.linalg.eigvals(np.asarray(JACOBIAN(params, ARRAYS))).real.max())


def ppf_with_gain(gain, eta_design=10.0, **config):
    """Three identical filters (omega 11 rad/s, zeta 0.5) with every g_i = gain (needs gain < 0.9 eta_design)."""
    return controllers.init_controller('ppf', {'n': 3, 'gain_init': gain / (0.9 * eta_design), **config}, 0,
                                       eta_design)


def test_linear_ni_is_the_papers_linear_controller():
    params = controllers.init_controller('linear_ni', {'n': 3}, 0, ETA)
    params = controllers.ControllerParams('linear_ni', params.config, randomized(params.weights, 1, 0.5))
    system = linear_ni.system(params.config, params.weights)
    p = 0.5 * np.asarray(system.hessian)   # H2 = x^T P x
    j, r, c = (np.asarray(a) for a in (system.j, system.r, system.c))
    assert np.all(j == -j.T) and np.linalg.eigvalsh(r)[0] >= params.config.r_eps * (1 - 1e-12)
    assert np.linalg.eigvalsh(p)[0] > 0
    a_c, b_c = 2 * (j - r) @ p, -(j - r) @ c.T
    x2, q = np.arange(6.0) / 6, np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(np.asarray(controllers.vector_field(params, x2, q)), a_c @ x2 + b_c @ q, rtol=1e-12)
    assert float(controllers.storage(params, x2)) == pytest.approx(x2 @ p @ x2, rel=1e-13)
    dc_state_space = -c @ np.linalg.solve(a_c, b_c)
    np.testing.assert_allclose(linear_ni.dc_gain(system), dc_state_space, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dc_state_space, 0.5 * c @ np.linalg.solve(p, c.T), rtol=1e-9, atol=1e-12)


def test_linear_ni_dc_gain_bounded_for_any_weights():
    """Gs(0) <= rho^2 eta_design I for every weight value (condition (b) with margin >= 1 - rho)."""
    base = controllers.init_controller('linear_ni', {'n': 3, 'm': 5}, 0, ETA)
    for seed in range(5):
        weights = randomized(base.weights, seed, 10.0)
        gain = linear_ni.dc_gain(linear_ni.system(base.config, weights))
        assert np.linalg.eigvalsh(gain)[-1] <= 0.81 * ETA * (1 + 1e-9)


def test_ppf_is_the_second_order_filter_bank():
    params = controllers.init_controller('ppf', {'n': 3}, 0, ETA)
    params = controllers.ControllerParams('ppf', params.config, randomized(params.weights, 2, 0.3))
    omega, zeta, gain = (np.asarray(a) for a in ppf.filter_parameters(params.config, params.weights))
    xi, xi_dot, q = np.array([0.1, -0.2, 0.3]), np.array([1.0, 0.5, -0.5]), np.array([0.3, 0.2, 0.1])
    field = np.asarray(controllers.vector_field(params, np.concatenate([xi, xi_dot]), q))
    np.testing.assert_allclose(field[:3], xi_dot, rtol=1e-12)
    np.testing.assert_allclose(field[3:], omega ** 2 * (q - xi) - 2 * zeta * omega * xi_dot, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(controllers.output(params, np.concatenate([xi, xi_dot]))), gain * xi,
                               rtol=1e-13)
    np.testing.assert_allclose(linear_ni.dc_gain(ppf.system(params.config, params.weights)), np.diag(gain), rtol=1e-12)


def test_ppf_gains_stay_below_rho_eta_design_for_any_weights():
    params = controllers.init_controller('ppf', {'n': 3}, 0, ETA)
    for logit in (-50.0, 0.0, 50.0):
        weights = dict(params.weights, gain_logit=jnp.full(3, logit))
        gain = np.asarray(ppf.filter_parameters(params.config, weights)[2])
        assert np.all(gain <= 0.9 * ETA) and np.all(gain >= 0)   # sigmoid saturates to 1.0 at logit 50
        cert = controllers.certificate(controllers.ControllerParams('ppf', params.config, weights), ETA)
        assert cert.holds and cert.margin >= 1 - np.sqrt(0.9) - 1e-12


@pytest.mark.parametrize('kind', ['linear_ni', 'ppf'])
def test_implicit_midpoint_dissipates_exactly_and_is_the_discrete_gradient(kind):
    params = controllers.init_controller(kind, {'n': 3, **DG}, 0, ETA)
    params = controllers.ControllerParams(kind, params.config, randomized(params.weights, 3, 0.3))
    system = controllers.prepare(params).explicit
    x2, q, h = jnp.asarray(np.random.default_rng(0).standard_normal(params.config.state_dim)), jnp.ones(3), 0.01
    phi = lambda x: linear_ni.linear_storage(system, x) - q @ linear_ni.linear_output(system, x)   # noqa: E731
    x2_next, _ = controllers.step(params, x2, q, None, h)
    gradient = jax.grad(phi)(0.5 * (x2 + x2_next))   # for a quadratic Phi: the discrete gradient
    assert float(phi(x2_next) - phi(x2)) == pytest.approx(-h * float(gradient @ system.r @ gradient), rel=1e-10)
    general = discrete_gradient_step(phi, lambda x: system.j - system.r, x2, h, 60)
    np.testing.assert_allclose(np.asarray(general), np.asarray(x2_next), rtol=1e-10, atol=1e-13)


def test_linear_integrators_against_the_exact_solution():
    params = controllers.init_controller('linear_ni', {'n': 3}, 0, ETA)
    system = controllers.prepare(params).explicit
    a = np.asarray((system.j - system.r) @ system.hessian)
    b = np.asarray(-(system.j - system.r) @ system.c.T) @ np.ones(3)
    x2, h = np.arange(6.0) / 6, 0.002
    exact = scipy.linalg.expm(a * h) @ x2 + np.linalg.solve(a, (scipy.linalg.expm(a * h) - np.eye(6)) @ b)
    rk4, _ = controllers.step(params, jnp.asarray(x2), jnp.ones(3), None, h)
    midpoint = implicit_midpoint_hamiltonian_step(system.j - system.r, system.hessian, system.c.T @ jnp.ones(3),
                                                  jnp.asarray(x2), h)
    eye = np.eye(6)   # the same step by a LAPACK solve, to rounding
    by_lapack = np.linalg.solve(eye - 0.5 * h * a, (eye + 0.5 * h * a) @ x2 + h * b)
    np.testing.assert_allclose(np.asarray(midpoint), by_lapack, rtol=1e-12, atol=1e-14)
    scale = np.linalg.norm(exact - x2)
    assert np.linalg.norm(np.asarray(rk4) - exact) <= 1e-8 * scale
    assert np.linalg.norm(np.asarray(midpoint) - exact) <= 1e-3 * scale


@pytest.mark.parametrize('kind', ['linear_ni', 'ppf'])
def test_certified_baselines_are_stable_by_the_harness(kind):
    params = controllers.init_controller(kind, {'n': 3, **DG}, 0, ETA)
    assert controllers.certificate(params, ETA).holds
    assert max_real_eigenvalue(params) < 0
    for r in (1.0, 4.0):
        q, v, x2, w = ROLLOUT(params, ARRAYS, r * jnp.array([1.0, 2.0, 3.0]), jnp.zeros(3), 5000, 0.002)
        w = np.asarray(w)
        assert np.diff(w).max() <= 1e-9 * w[0] and w[-1] < 0.1 * w[0]


def test_negative_control_linear_controller_violating_the_dc_gain_condition():
    """Designed for a plant 4x stiffer: lambda_max(K^-1 Gs(0)) > 1 on the real plant. The certificate refuses it, the
    linearisation has an unstable eigenvalue and the loop leaves the origin, while W still decreases (W indefinite)."""
    params = controllers.init_controller('linear_ni', {'n': 3, **DG}, 0, 10.0)
    gain = linear_ni.dc_gain(controllers.prepare(params).explicit)
    assert np.linalg.eigvals(np.linalg.solve(K, gain)).real.max() > 1
    assert not controllers.certificate(params, ETA).holds
    assert max_real_eigenvalue(params) > 0
    q, v, x2, w = ROLLOUT(params, ARRAYS, 1e-3 * jnp.array([1.0, 2.0, 3.0]), jnp.zeros(3), 5000, 0.002)
    assert np.linalg.norm(np.asarray(q[-1])) > 100 * np.linalg.norm(np.asarray(q[0]))
    assert float(w[-1]) < 0 < float(w[0])


def test_negative_control_ppf_threshold_at_eta():
    """Equal gains g: stable below eta = lambda_min(K) = 2.579, unstable above (docs/model.md §6.3: -0.011 at 2.5,
    +0.088 at 2.6)."""
    stable, unstable = ppf_with_gain(2.5, **DG), ppf_with_gain(2.6, **DG)
    assert controllers.certificate(stable, ETA).holds and not controllers.certificate(unstable, ETA).holds
    assert max_real_eigenvalue(stable) == pytest.approx(-0.0113, abs=5e-4)
    assert max_real_eigenvalue(unstable) == pytest.approx(0.0880, abs=5e-4)
    diverging = ppf_with_gain(3.0, **DG)
    q, v, x2, w = ROLLOUT(diverging, ARRAYS, 1e-3 * jnp.array([1.0, 2.0, 3.0]), jnp.zeros(3), 5000, 0.002)
    assert np.linalg.norm(np.asarray(q[-1])) > 100 * np.linalg.norm(np.asarray(q[0]))


def test_lstm_controller():
    params = controllers.init_controller('lstm', {'n': 3, 'hidden': 8, 'z_dim': 1}, 0, None)
    x2 = controllers.initial_state(params)
    assert x2.shape == (16,)
    assert controllers.certificate(params, ETA) is None
    assert float(controllers.storage(params, x2)) == 0.0
    step = jax.jit(controllers.step)
    x2_next, force = step(params, x2, jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5]), 0.002)
    assert x2_next.shape == (16,) and force.shape == (3,)
    np.testing.assert_array_equal(np.asarray(force), np.asarray(controllers.output(params, x2_next)))
    # the cell state is bounded by the gates: |c'| <= |c| + 1
    assert np.all(np.abs(np.asarray(x2_next[8:])) <= 1.0)
    grad = jax.grad(lambda p: jnp.sum(step(p, x2, jnp.ones(3), jnp.zeros(1), 0.002)[1] ** 2))(params)
    assert isinstance(grad, controllers.ControllerParams)
    with pytest.raises(ValueError, match='vector field'):
        controllers.vector_field(params, x2, jnp.ones(3))
