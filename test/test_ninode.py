"""Guarantees of the NINODE controller (docs/model.md §3.5–3.10, §4, §3.8, §7, §10): structure, exact zeros, certified
Jacobian
bounds, positive definite W, exact discrete dissipation, Hurwitz linearisation, differentiable jitted step.

The guarantees hold for EVERY weight value, so the checks run on randomised weights. Jitted functions take the
controller as an argument, so each configuration compiles once for the whole module."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.model import bilipnet, certified_loop, controllers, ninode
from ninode_ros.model.integrators import discrete_gradient, rk4_step
from plant_sim.dynamics import potential_energy

from support import ARRAYS, DG, ETA, ROLLOUT, SMALL, random_points, randomized

PREPARE = jax.jit(controllers.prepare)
STEP = jax.jit(controllers.step)
FIELD = jax.jit(controllers.vector_field)
OUTPUT = jax.jit(controllers.output)
STORAGE = jax.jit(controllers.storage)


def random_ninode(seed, scale=0.3, **config):
    """A NINODE (SMALL unless overridden) with init weights perturbed by N(0, scale^2), the learned scale included."""
    params = controllers.init_controller('ninode', {'n': 3, **SMALL, **config}, seed, ETA)
    return controllers.ControllerParams('ninode', params.config, randomized(params.weights, seed, scale))


def random_prepared(seed, scale=0.3, **config):
    """The same, prepared (explicit weights): what most checks evaluate, at half the compilation cost."""
    return PREPARE(random_ninode(seed, scale, **config))


@jax.jit
def structure_at(params, x2, z):
    return jax.vmap(lambda x, z: ninode.structure_matrices(params.config, params.explicit, x, z))(x2, z)


@pytest.mark.parametrize('jr_rank', [0, 1, 3])
def test_structure_matrices_are_skew_and_dissipative_at_random_states_and_inputs(jr_rank):
    """Full rank (the paper's) and the low-rank factors alike; R2 = L L^T + eps I has rank jr_rank + eps I."""
    params = random_prepared(0, 1.0, z_dim=2, jr_rank=jr_rank)
    assert params.config.jr_config().out_dim == (36 if jr_rank == 0 else 18 * jr_rank)
    j2, r2 = (np.asarray(a) for a in structure_at(params, random_points(1, 200, 6, 3.0), random_points(2, 200, 2, 3.0)))
    assert np.all(j2 + j2.transpose(0, 2, 1) == 0.0)
    assert np.all(r2 == r2.transpose(0, 2, 1))
    assert np.linalg.eigvalsh(r2)[:, 0].min() >= params.config.eps * (1 - 1e-12)
    assert np.abs(j2).max() <= params.config.j_bound   # bounded outputs


@pytest.mark.parametrize('jr_rank', [0, 2])
def test_the_vector_fields_product_is_the_structure_matrices_and_dissipates(jr_rank):
    """structure_times (what the vector field uses; O(m k) for rank k) is [J2 - R2] v to rounding, and
    v^T [J2 - R2] v <= -eps |v|^2 for it too."""
    params = random_prepared(4, 1.0, jr_rank=jr_rank)
    x2s, vs = random_points(5, 50, 6, 3.0), random_points(6, 50, 6, 3.0)
    product = jax.jit(jax.vmap(lambda x, v: ninode.structure_times(params.config, params.explicit, x, v)))(x2s, vs)
    j2, r2 = structure_at(params, x2s, jnp.zeros((50, 0)))
    expected = np.einsum('bij,bj->bi', np.asarray(j2) - np.asarray(r2), np.asarray(vs))
    np.testing.assert_allclose(np.asarray(product), expected, rtol=0, atol=1e-14 * np.abs(expected).max())
    dissipation = np.einsum('bi,bi->b', np.asarray(vs), np.asarray(product))
    assert np.all(dissipation <= -params.config.eps * np.sum(np.asarray(vs) ** 2, axis=1) * (1 - 1e-12))


def test_storage_output_and_field_vanish_exactly_at_the_origin():
    raw = random_ninode(3, 1.0, activation='softplus')   # softplus(0) != 0 and random biases: B(0) != 0
    params = PREPARE(raw)
    zero = jnp.zeros(6)
    assert float(STORAGE(params, zero)) == 0.0   # H2(0) = 1/2|G(0)|^2 = 0, so G(0) = 0 exactly
    assert np.all(np.asarray(OUTPUT(params, zero)) == 0.0)
    assert np.all(np.asarray(FIELD(params, zero, jnp.zeros(3))) == 0.0)
    b_c_at_zero = jax.jit(lambda p: bilipnet.apply_explicit(p.config.c_config(), p.explicit['c'], zero))(params)
    assert np.any(np.asarray(b_c_at_zero) != 0.0)


@jax.jit
def g_and_c_bar_jacobians(params, x2):
    explicit = params.explicit
    cfg = params.config

    def g_and_c_bar(x):
        return (explicit['scale'] * bilipnet.centered_explicit(cfg.g_config(), explicit['g'], x),
                explicit['scale'] * bilipnet.centered_explicit(cfg.c_config(), explicit['c'], x))

    return jax.vmap(jax.jacfwd(g_and_c_bar))(x2)


@pytest.mark.parametrize('config', [{'widths': (16, 16)}, {'widths': (8,), 'depth': 2, 'activation': 'softplus',
                                                            'm': 4}])
def test_jacobians_of_g_and_c_bar_inside_certified_bounds(config):
    raw = random_ninode(4, 0.5, **config)
    cert = controllers.certificate(raw, ETA)
    jac_g, jac_c = g_and_c_bar_jacobians(PREPARE(raw), random_points(5, 300, raw.config.m, 2.0))
    assert np.linalg.svd(np.asarray(jac_g), compute_uv=False).min() >= cert.gamma * (1 - 1e-9)
    singular_c = np.linalg.svd(np.asarray(jac_c), compute_uv=False)
    assert singular_c.max() <= cert.mu_hi * (1 + 1e-9)
    assert singular_c.min() >= cert.mu_hi / raw.config.tau_c * (1 - 1e-9)   # mu_lo > 0: J_C_bar invertible


def test_vector_field_is_the_paper_form():
    """x2' = (J2 - R2)(grad H2 - J_C2^T q), computed here from separate Jacobians."""
    params = random_prepared(6, 0.5)
    x2, q = random_points(7, 1, 6)[0], random_points(8, 1, 3)[0]

    @jax.jit
    def paper_form(params):
        j2, r2 = ninode.structure_matrices(params.config, params.explicit, x2)
        grad_h = jax.grad(lambda x: controllers.storage(params, x))(x2)
        jac_c = jax.jacfwd(lambda x: controllers.output(params, x))(x2)
        return (j2 - r2) @ (grad_h - jac_c.T @ q)

    np.testing.assert_allclose(np.asarray(FIELD(params, x2, q)), np.asarray(paper_form(params)), rtol=1e-12,
                               atol=1e-14)


def lyapunov_potential(params, q, x2):
    """W without the kinetic term: V(q) + H2(x2) - q^T C2(x2)."""
    return (potential_energy(ARRAYS.k_linear, ARRAYS.k_cubic, q) + controllers.storage(params, x2)
            - q @ controllers.output(params, x2))


@jax.jit
def hessian_at_origin_and_samples(params, q, x2):
    hessian = jax.hessian(lambda s: lyapunov_potential(params, s[:3], s[3:]))(jnp.zeros(9))
    return hessian, jax.vmap(lambda q, x: lyapunov_potential(params, q, x))(q, x2)


def test_hessian_of_w_at_origin_is_positive_definite_and_w_is_bounded_below():
    for seed in range(4):
        raw = random_ninode(10 + seed, 0.5)
        cert = controllers.certificate(raw, ETA)
        q, x2 = random_points(seed, 300, 3, 3.0), random_points(seed + 100, 300, 6, 3.0)
        hessian, w = (np.asarray(a) for a in hessian_at_origin_and_samples(PREPARE(raw), q, x2))
        assert np.linalg.eigvalsh(hessian)[0] > 0
        nq, nx = np.linalg.norm(np.asarray(q), axis=1), np.linalg.norm(np.asarray(x2), axis=1)
        bound = 0.5 * ETA * nq ** 2 + 0.5 * cert.gamma ** 2 * nx ** 2 - cert.mu_hi * nq * nx
        assert np.all(bound > 0) and np.all(w >= bound * (1 - 1e-9))


@jax.jit
def phi_change_and_dissipation(params, x2, q, h):
    explicit = params.explicit
    x2_next, _ = controllers.step(params, x2, q, None, h)
    phi = lambda x: ninode.potential(params.config, explicit, x, q)   # noqa: E731
    g = discrete_gradient(phi, x2, x2_next)
    _, r2 = ninode.structure_matrices(params.config, explicit, 0.5 * (x2 + x2_next))
    return phi(x2_next) - phi(x2), h * g @ r2 @ g


@pytest.mark.parametrize('jr_rank', [0, 2])
def test_discrete_gradient_step_decreases_phi_exactly(jr_rank):
    params = random_prepared(20, 0.3, jr_rank=jr_rank, **DG)
    for seed, h in ((0, 0.002), (1, 0.002), (2, 0.005)):
        change, dissipation = phi_change_and_dissipation(params, random_points(30 + seed, 1, 6)[0],
                                                         random_points(40 + seed, 1, 3)[0], h)
        assert float(change) < 0
        assert float(change) == pytest.approx(-float(dissipation), rel=1e-9, abs=1e-13)


@jax.jit
def fine_flow(params, x2, q, h):
    """64 RK4 substeps of the continuous vector field over h: the reference solution."""
    return jax.lax.fori_loop(0, 64, lambda _, x: rk4_step(lambda y: controllers.vector_field(params, y, q), x, h / 64),
                             x2)


def test_integrators_converge_at_their_order():
    """One step's error against a fine reference shrinks like h^5 (RK4) and h^3 (discrete gradient with J, R at the
    midpoint: a second-order method); the force is the output at the new state."""
    x2, q = random_points(50, 1, 6)[0], random_points(51, 1, 3)[0]
    for config, expected_ratio in (({}, 32.0), (DG, 8.0)):
        params = random_prepared(21, 0.3, **config)
        errors = []
        for h in (0.008, 0.004):
            x2_next, force = STEP(params, x2, q, None, h)
            errors.append(float(jnp.linalg.norm(x2_next - fine_flow(params, x2, q, h))))
        assert errors[0] / errors[1] == pytest.approx(expected_ratio, rel=0.3)
        np.testing.assert_array_equal(np.asarray(force), np.asarray(OUTPUT(params, x2_next)))


def test_substeps_are_rk4_steps_of_a_fraction_of_the_period():
    """substeps = k: k RK4 steps of h / k with q held, bit for bit; the force is the output after the last. It is
    the closed loop's own substep diagnostic (closed_loop.controller_policy) made part of the controller, and the
    config leaves it out of files and hashes at its default, so every existing controller steps as before."""
    x2, q = random_points(52, 1, 6)[0], random_points(53, 1, 3)[0]
    base = random_ninode(22)
    four = controllers.ControllerParams('ninode', dataclasses.replace(base.config, substeps=4), base.weights)
    prepared = PREPARE(base)
    by_hand = x2
    for _ in range(4):
        by_hand = rk4_step(lambda x: ninode.vector_field(prepared.config, prepared.explicit, x, q), by_hand, 0.0005)
    x2_next, force = STEP(four, x2, q, None, 0.002)
    np.testing.assert_array_equal(np.asarray(x2_next), np.asarray(by_hand))
    np.testing.assert_array_equal(np.asarray(force), np.asarray(OUTPUT(base, by_hand)))
    assert 'substeps' not in controllers.config_dict(base.config)
    assert controllers.config_dict(four.config)['substeps'] == 4
    for bad, message in ((0, 'substeps = 0 must be in 1..64'), (65, 'substeps = 65 must be in 1..64')):
        with pytest.raises(ValueError, match=message):
            controllers.init_controller('ninode', {'n': 3, 'substeps': bad}, 0, ETA)
    with pytest.raises(ValueError, match='substeps = 2 needs integrator rk4'):
        controllers.init_controller('ninode', {'n': 3, 'substeps': 2, **DG}, 0, ETA)


@pytest.mark.parametrize('r', [1.0, 4.0])
def test_exactly_dissipative_closed_loop_never_increases_w(r):
    """docs/model.md §7.5: discrete-gradient controller + energy-consistent chain, 10 s at h = 2 ms, random weights."""
    params = random_ninode(60, 0.3, widths=(16, 16), jr_hidden=(32, 32), **DG)   # the default sizes
    q, v, x2, w = ROLLOUT(params, ARRAYS, r * jnp.array([1.0, 2.0, 3.0]), jnp.zeros(3), 5000, 0.002)
    w = np.asarray(w)
    assert w[0] == pytest.approx(22.5 * r ** 2 + 2.5 * r ** 4)
    assert np.all(np.isfinite(w))
    assert np.diff(w).max() <= 1e-9 * w[0]
    assert w[-1] < w[0]


def test_closed_loop_jacobian_at_origin_is_hurwitz_for_many_random_weights():
    base = controllers.init_controller('ninode', {'n': 3}, 0, ETA)
    draws = [randomized(base.weights, seed, 0.5) for seed in range(50)]
    # one jitted draw at a time: the same computation vmapped over all 50 draws once hung forever inside XLA's CPU
    # runtime (BlockUntilReady, 0 % CPU) after certain earlier tests, in two CI runs in a row
    jacobian = jax.jit(lambda w: certified_loop.origin_jacobian(controllers.ControllerParams('ninode', base.config, w),
                                                                ARRAYS))
    jacobians = np.stack([np.asarray(jacobian(w)) for w in draws])
    largest_real = np.linalg.eigvals(jacobians).real.max(axis=1)
    assert np.all(largest_real < 0), largest_real.max()
    for w in draws[:5]:
        assert controllers.certificate(controllers.ControllerParams('ninode', base.config, w), ETA).holds


def test_jitted_step_and_its_gradient():
    """jit(step) with numpy in; grad through step w.r.t. params is a ControllerParams and matches finite differences."""
    params = random_ninode(70, 0.3)
    x2, q = random_points(71, 1, 6)[0], jnp.array([1.0, 2.0, 3.0])

    @jax.jit
    def loss(params):
        x2_next, force = controllers.step(params, x2, q, None, 0.002)
        return jnp.sum(force ** 2) + jnp.sum(x2_next ** 2)

    x2_next, force = STEP(params, np.asarray(x2), np.asarray(q), None, 0.002)   # numpy in
    assert x2_next.shape == (6,) and force.shape == (3,)
    grad = jax.jit(jax.grad(loss))(params)
    assert isinstance(grad, controllers.ControllerParams)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(grad))
    step = 1e-6   # the learned scale, by central differences
    shifted = [controllers.ControllerParams('ninode', params.config,
                                            dict(params.weights, log_scale=params.weights['log_scale'] + d))
               for d in (step, -step)]
    numeric = (loss(shifted[0]) - loss(shifted[1])) / (2 * step)
    assert float(grad.weights['log_scale']) == pytest.approx(float(numeric), rel=1e-6)


def test_gradient_through_the_discrete_gradient_step():
    """The fixed-point loop differentiates (w.r.t. the prepared weights; prepare's gradient is checked above)."""
    params = random_prepared(70, 0.3, **DG)
    x2, q = random_points(71, 1, 6)[0], jnp.array([1.0, 2.0, 3.0])

    def loss(params):
        x2_next, force = controllers.step(params, x2, q, None, 0.002)
        return jnp.sum(force ** 2) + jnp.sum(x2_next ** 2)

    grad = jax.jit(jax.grad(loss))(params)
    assert isinstance(grad, controllers.PreparedController)
    step = 1e-6
    shifted = [controllers.PreparedController('ninode', params.config,
                                              dict(params.explicit, scale=params.explicit['scale'] * (1 + d)))
               for d in (step, -step)]
    numeric = (jax.jit(loss)(shifted[0]) - jax.jit(loss)(shifted[1])) / (2 * step * params.explicit['scale'])
    assert float(grad.explicit['scale']) == pytest.approx(float(numeric), rel=1e-5)


def test_prepared_controller_gives_the_same_results():
    params = random_ninode(72, 0.3)
    prepared = jax.jit(controllers.prepare)(params)
    x2, q = random_points(73, 1, 6)[0], jnp.array([1.0, 2.0, 3.0])
    for a, b in zip(STEP(params, x2, q, None, 0.002), STEP(prepared, x2, q, None, 0.002)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(STORAGE(params, x2)) == float(STORAGE(prepared, x2))


def test_extra_input_z():
    params = random_prepared(0, 1.0, z_dim=2)   # the configuration of the structure test: no new compilation
    x2, q = random_points(75, 1, 6)[0], jnp.ones(3)
    a, _ = STEP(params, x2, q, jnp.array([0.0, 0.0]), 0.002)
    b, _ = STEP(params, x2, q, jnp.array([3.0, -3.0]), 0.002)
    assert not np.allclose(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match='z must have shape'):
        STEP(params, x2, q, None, 0.002)
    with pytest.raises(ValueError, match='z_dim = 0'):
        STEP(random_prepared(6, 0.5), x2, q, jnp.ones(2), 0.002)


def test_bad_configs_and_shapes_are_refused_naming_the_problem():
    with pytest.raises(ValueError, match='rho'):
        controllers.init_controller('ninode', {'n': 3, 'rho': 1.0}, 0, ETA)
    with pytest.raises(ValueError, match='m = 2 must be >= n = 3'):
        controllers.init_controller('ninode', {'n': 3, 'm': 2}, 0, ETA)
    with pytest.raises(ValueError, match='unknown field'):
        controllers.init_controller('ninode', {'n': 3, 'width': [4]}, 0, ETA)
    with pytest.raises(ValueError, match='eta_design'):
        controllers.init_controller('ninode', {'n': 3, 'eta_design': 1.0}, 0, ETA)
    with pytest.raises(ValueError, match='not allowed'):
        controllers.init_controller('ninode', {'n': 3, 'activation': 'relu'}, 0, ETA)
    with pytest.raises(ValueError, match='integrator'):
        controllers.init_controller('ninode', {'n': 3, 'integrator': 'euler'}, 0, ETA)
    with pytest.raises(ValueError, match="missing field\\(s\\) \\['n'\\]"):
        controllers.init_controller('ninode', {}, 0, ETA)
    for rank in (-1, 7):
        with pytest.raises(ValueError, match=f'jr_rank = {rank} must be 0 \\(full\\) or in 1..m = 6'):
            controllers.init_controller('ninode', {'n': 3, 'jr_rank': rank}, 0, ETA)
    with pytest.raises(ValueError, match='unknown controller kind'):
        controllers.init_controller('pid', {'n': 3}, 0, ETA)
    params = random_prepared(0)
    with pytest.raises(ValueError, match='x2 must have shape'):
        STEP(params, jnp.zeros(5), jnp.zeros(3), None, 0.002)
    with pytest.raises(ValueError, match='q must have shape'):
        STEP(params, jnp.zeros(6), jnp.zeros(2), None, 0.002)
