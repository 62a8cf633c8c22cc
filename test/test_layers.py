"""Guarantees of the layers (docs/model.md §3.2–3.6, §10): Cayley orthonormality, the MonLipNet LMI, monotonicity and
Lipschitz bounds, BiLipNet Jacobian singular values inside the certified bounds, PLNet zero and growth bounds.

The certificates hold for EVERY parameter value, so the checks run on randomised parameters (not just the init)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ninode_ros.model import bilipnet, cayley, mlp, monlipnet, plnet
from ninode_ros.model.bilipnet import BiLipConfig
from ninode_ros.model.monlipnet import MonLipConfig

from support import random_points, randomized

TOL = 1e-9


def random_params(init, config, seed, scale=1.0):
    """init(key, config), then every leaf perturbed by N(0, scale^2)."""
    return randomized(init(jax.random.PRNGKey(seed), config), seed, scale)


def batched(function):
    """jit(vmap(function(params, x))) over a batch of x: one compilation, no eager per-op dispatch."""
    return jax.jit(jax.vmap(function, in_axes=(None, 0)))


def test_cayley_has_orthonormal_columns_or_rows():
    for shape in [(5, 3), (3, 5), (4, 4), (6, 6), (32, 6), (6, 32), (1, 1), (7, 1)]:
        w = 3.0 * np.random.default_rng(sum(shape)).standard_normal(shape)
        c = np.asarray(jax.jit(cayley.cayley)(jnp.asarray(w)))
        assert c.shape == shape
        p, q = shape
        gram = c.T @ c if p >= q else c @ c.T
        np.testing.assert_allclose(gram, np.eye(min(p, q)), atol=1e-13)
        if p == q:
            assert np.linalg.det(c) == pytest.approx(1.0, abs=1e-12)   # a rotation: never the eigenvalue -1


@settings(max_examples=4, deadline=None)
@given(p=st.integers(1, 9), q=st.integers(1, 9), seed=st.integers(0, 2 ** 31 - 1), size=st.floats(0.01, 30.0))
def test_cayley_orthonormal_for_any_matrix(p, q, seed, size):
    w = np.random.default_rng(seed).standard_normal((p, q))
    c = np.asarray(cayley.normalized_cayley(jnp.asarray(w), size))
    gram = c.T @ c if p >= q else c @ c.T
    np.testing.assert_allclose(gram, np.eye(min(p, q)), atol=1e-11)


def test_orthogonal_layer_is_an_isometry():
    params = random_params(cayley.init_orthogonal, 6, 0)
    a, b = random_points(2, 2, 6, 2.0)
    difference = cayley.orthogonal_apply(params, a) - cayley.orthogonal_apply(params, b)
    assert float(jnp.linalg.norm(difference)) == pytest.approx(float(jnp.linalg.norm(a - b)), rel=1e-13)


MONLIP_CASES = [(3, (4,), 'tanh'), (6, (3, 5, 7), 'softplus'), (6, (16, 16), 'sigmoid'),
                (2, (1, 1), 'tanh')]   # the last has N < m


@pytest.mark.parametrize('dim,widths,activation', MONLIP_CASES)
def test_monlipnet_lmi_monotonicity_and_lipschitz_bounds(dim, widths, activation):
    """2I - V - V^T - 2SS^T >= 0; <F(a)-F(b), a-b> >= mu|a-b|^2 and |F(a)-F(b)| <= nu|a-b| on random pairs;
    sym(J_F) >= mu I and |J_F| <= nu at random points."""
    mu, nu = 0.3, 2.0
    config = MonLipConfig(dim, widths, mu, nu, activation)
    params = random_params(monlipnet.init_monlipnet, config, dim)
    s, v = jax.jit(lambda p: monlipnet.stacked_weights(config, monlipnet.explicit_weights(config, p)))(params)
    lmi = 2 * np.eye(sum(widths)) - v - v.T - 2 * s @ s.T
    assert np.linalg.eigvalsh(np.asarray(lmi))[0] >= -1e-6

    a = random_points(9, 500, dim, 2.0)
    b = a + random_points(10, 500, dim, 1.0) * jnp.logspace(-3, 1, 500)[:, None]
    f = batched(lambda p, x: monlipnet.apply(config, p, x))
    df, dx = np.asarray(f(params, a) - f(params, b)), np.asarray(a - b)
    squared = np.sum(dx * dx, axis=1)
    assert np.all(np.sum(df * dx, axis=1) - mu * squared >= -TOL * squared)
    assert np.all(np.linalg.norm(df, axis=1) <= nu * np.sqrt(squared) * (1 + TOL))

    jacobians = np.asarray(batched(jax.jacfwd(lambda p, x: monlipnet.apply(config, p, x), argnums=1))(
        params, random_points(12, 300, dim, 2.0)))
    symmetric_min = np.linalg.eigvalsh(0.5 * (jacobians + jacobians.transpose(0, 2, 1)))[:, 0]
    assert symmetric_min.min() >= mu - TOL
    assert np.linalg.svd(jacobians, compute_uv=False)[:, 0].max() <= nu + TOL


BILIP_CASES = [(6, (16, 16), 1, 'tanh'), (6, (8,), 2, 'softplus'), (3, (4, 4, 4), 3, 'sigmoid')]


@pytest.mark.parametrize('dim,widths,depth,activation', BILIP_CASES)
def test_bilipnet_jacobian_singular_values_inside_certified_bounds(dim, widths, depth, activation):
    config = BiLipConfig(dim, widths, depth, 0.5, 5.0, activation)
    lower, upper = bilipnet.bilipnet_bounds(config)
    assert lower == pytest.approx(0.5, rel=1e-12) and upper == pytest.approx(5.0, rel=1e-12)
    params = random_params(bilipnet.init_bilipnet, config, depth)
    jacobians = batched(jax.jacfwd(lambda p, x: bilipnet.apply(config, p, x), argnums=1))(
        params, random_points(14, 300, dim, 2.0))
    singular = np.linalg.svd(np.asarray(jacobians), compute_uv=False)
    assert singular.min() >= lower * (1 - TOL)
    assert singular.max() <= upper * (1 + TOL)


def test_bilipnet_centered_is_exactly_zero_at_zero():
    config = BiLipConfig(6, (8, 8), 2, 0.5, 5.0, 'softplus')   # softplus(0) != 0: the subtraction does the work
    params = random_params(bilipnet.init_bilipnet, config, 0)
    plain, centered = jax.jit(lambda p, x: (bilipnet.apply(config, p, x), bilipnet.centered_explicit(
        config, bilipnet.explicit_weights(config, p), x)))(params, jnp.zeros(6))
    assert np.any(np.asarray(plain) != 0.0)
    assert np.all(np.asarray(centered) == 0.0)


def test_plnet_zero_growth_and_pl_inequality():
    config = BiLipConfig(6, (16, 16), 1, 0.7, 4.0, 'tanh')
    params = random_params(plnet.init_plnet, config, 3)
    assert float(jax.jit(lambda p: plnet.apply(config, p, jnp.zeros(6)))(params)) == 0.0
    a, b = plnet.plnet_bounds(config)
    x = random_points(5, 300, 6, 2.0)
    h = np.asarray(batched(lambda p, x: plnet.apply(config, p, x))(params, x))
    grad = np.asarray(batched(jax.grad(lambda p, x: plnet.apply(config, p, x), argnums=1))(params, x))
    squared = np.sum(np.asarray(x) ** 2, axis=1)
    assert np.all(h >= a * squared * (1 - TOL)) and np.all(h <= b * squared * (1 + TOL))
    lower = bilipnet.bilipnet_bounds(config)[0]
    assert np.all(0.5 * np.sum(grad ** 2, axis=1) >= lower ** 2 * h * (1 - TOL))


def test_plnet_is_a_sum_not_a_mean():
    config = BiLipConfig(6, (8,), 1, 0.7, 4.0, 'tanh')
    params = plnet.init_plnet(jax.random.PRNGKey(3), config)
    x = jnp.arange(6.0) / 6
    g, h = jax.jit(lambda p: (bilipnet.apply(config, p, x) - bilipnet.apply(config, p, jnp.zeros(6)),
                              plnet.apply(config, p, x)))(params)
    assert float(h) == pytest.approx(0.5 * float(jnp.sum(g ** 2)), rel=1e-14)


def test_activations_outside_slope_zero_one_or_nonsmooth_are_refused():
    for name in ('relu', 'gelu', 'silu', 'swish'):
        with pytest.raises(ValueError, match='not allowed'):
            MonLipConfig(3, (4,), 0.1, 1.0, name)


def test_bad_layer_configs_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match='mu'):
        MonLipConfig(3, (4,), 1.0, 1.0)
    with pytest.raises(ValueError, match='widths'):
        MonLipConfig(3, (), 0.1, 1.0)
    with pytest.raises(ValueError, match='depth'):
        BiLipConfig(3, (4,), 0, 0.1, 1.0)
    with pytest.raises(ValueError, match='hidden'):
        mlp.MLPConfig(3, (), 2)


def test_mlp_shapes_and_linear_last_layer():
    config = mlp.MLPConfig(4, (8, 8), 5)
    params = mlp.init_mlp(jax.random.PRNGKey(0), config)
    out = mlp.apply(config, params, jnp.ones(4))
    assert out.shape == (5,)
    # the last layer is affine: scaling its weights scales the output (minus the bias)
    scaled = dict(params, layer_2={'weight': 2 * params['layer_2']['weight'], 'bias': params['layer_2']['bias']})
    np.testing.assert_allclose(np.asarray(mlp.apply(config, scaled, jnp.ones(4))), 2 * np.asarray(out), rtol=1e-13)
