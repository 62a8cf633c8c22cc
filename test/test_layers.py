"""Guarantees of the layers (math §2, §5.3 item 1): Cayley orthonormality, the MonLipNet LMI, monotonicity and
Lipschitz bounds, BiLipNet Jacobian singular values inside the certified bounds, PLNet zero and growth bounds.

The certificates hold for EVERY parameter value, so the checks run on randomised parameters (not just the init)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ninode_ros import bilipnet, cayley, mlp, monlipnet, plnet
from ninode_ros.bilipnet import BiLipConfig
from ninode_ros.monlipnet import MonLipConfig

TOL = 1e-9


def randomized(params, key, scale=0.5):
    """params with every leaf perturbed by N(0, scale^2): biases and Cayley scales away from their init values."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        treedef, [leaf + scale * jax.random.normal(k, jnp.shape(leaf)) for leaf, k in zip(leaves, keys)])


def random_points(key, count, dim, scale=2.0):
    return scale * jax.random.normal(key, (count, dim))


@pytest.mark.parametrize('shape', [(5, 3), (3, 5), (4, 4), (6, 6), (32, 6), (6, 32), (1, 1), (7, 1)])
def test_cayley_has_orthonormal_columns_or_rows(shape):
    w = 3.0 * jax.random.normal(jax.random.PRNGKey(sum(shape)), shape)
    c = np.asarray(cayley.cayley(w))
    assert c.shape == shape
    p, q = shape
    gram = c.T @ c if p >= q else c @ c.T
    np.testing.assert_allclose(gram, np.eye(min(p, q)), atol=1e-13)
    if p == q:
        assert np.linalg.det(c) == pytest.approx(1.0, abs=1e-12)   # a rotation: never the eigenvalue -1


@settings(max_examples=10, deadline=None)
@given(p=st.integers(1, 9), q=st.integers(1, 9), seed=st.integers(0, 2 ** 31 - 1), size=st.floats(0.01, 30.0))
def test_cayley_orthonormal_for_any_matrix(p, q, seed, size):
    c = np.asarray(cayley.normalized_cayley(jax.random.normal(jax.random.PRNGKey(seed), (p, q)), size))
    gram = c.T @ c if p >= q else c @ c.T
    np.testing.assert_allclose(gram, np.eye(min(p, q)), atol=1e-11)


def test_inverse_positive_real_is_the_inverse():
    for m in (1, 4, 16):
        key_u, key_v = jax.random.split(jax.random.PRNGKey(m))
        u = 4.0 * jax.random.normal(key_u, (m, m))
        v = 2.0 * jax.random.normal(key_v, (m + 3, m))
        a = jnp.eye(m) + u - u.T + v.T @ v
        np.testing.assert_allclose(np.asarray(cayley.inverse_positive_real(a)) @ np.asarray(a), np.eye(m), atol=1e-11)


def test_orthogonal_layer_is_an_isometry():
    params = randomized(cayley.init_orthogonal(jax.random.PRNGKey(0), 6), jax.random.PRNGKey(1))
    a, b = random_points(jax.random.PRNGKey(2), 2, 6)
    difference = cayley.orthogonal_apply(params, a) - cayley.orthogonal_apply(params, b)
    assert float(jnp.linalg.norm(difference)) == pytest.approx(float(jnp.linalg.norm(a - b)), rel=1e-13)


MONLIP_CASES = [(3, (4,), 'tanh'), (6, (8, 8), 'tanh'), (6, (3, 5, 7), 'softplus'), (6, (16, 16), 'sigmoid'),
                (2, (1, 1), 'tanh'), (5, (2,), 'softplus')]   # the last two have N < m


@pytest.mark.parametrize('dim,widths,activation', MONLIP_CASES)
def test_monlipnet_lmi(dim, widths, activation):
    config = MonLipConfig(dim, widths, 0.3, 2.0, activation)
    params = randomized(monlipnet.init_monlipnet(jax.random.PRNGKey(dim), config), jax.random.PRNGKey(7))
    s, v = monlipnet.stacked_weights(config, monlipnet.explicit_weights(config, params))
    lmi = 2 * np.eye(sum(widths)) - v - v.T - 2 * s @ s.T
    assert np.linalg.eigvalsh(np.asarray(lmi))[0] >= -1e-6


@pytest.mark.parametrize('dim,widths,activation', MONLIP_CASES)
def test_monlipnet_is_monotone_and_lipschitz_on_random_pairs(dim, widths, activation):
    mu, nu = 0.3, 2.0
    config = MonLipConfig(dim, widths, mu, nu, activation)
    params = randomized(monlipnet.init_monlipnet(jax.random.PRNGKey(dim), config), jax.random.PRNGKey(8), 1.0)
    a = random_points(jax.random.PRNGKey(9), 500, dim)
    b = a + random_points(jax.random.PRNGKey(10), 500, dim, 1.0) * jnp.logspace(-3, 1, 500)[:, None]
    f = jax.vmap(lambda x: monlipnet.apply(config, params, x))
    df, dx = f(a) - f(b), a - b
    squared = jnp.sum(dx * dx, axis=1)
    assert np.all(np.asarray(jnp.sum(df * dx, axis=1) - mu * squared) >= -TOL * np.asarray(squared))
    assert np.all(np.asarray(jnp.linalg.norm(df, axis=1)) <= nu * np.asarray(jnp.sqrt(squared)) * (1 + TOL))


@pytest.mark.parametrize('dim,widths,activation', MONLIP_CASES[:4])
def test_monlipnet_jacobian_bounds(dim, widths, activation):
    mu, nu = 0.3, 2.0
    config = MonLipConfig(dim, widths, mu, nu, activation)
    params = randomized(monlipnet.init_monlipnet(jax.random.PRNGKey(dim), config), jax.random.PRNGKey(11), 1.0)
    jacobians = np.asarray(jax.vmap(jax.jacfwd(lambda x: monlipnet.apply(config, params, x)))(
        random_points(jax.random.PRNGKey(12), 300, dim)))
    symmetric_min = np.linalg.eigvalsh(0.5 * (jacobians + jacobians.transpose(0, 2, 1)))[:, 0]
    largest = np.linalg.svd(jacobians, compute_uv=False)[:, 0]
    assert symmetric_min.min() >= mu - TOL
    assert largest.max() <= nu + TOL


BILIP_CASES = [(6, (16, 16), 1, 'tanh'), (6, (8,), 2, 'softplus'), (3, (4, 4, 4), 2, 'sigmoid'),
               (4, (32,), 3, 'tanh')]


@pytest.mark.parametrize('dim,widths,depth,activation', BILIP_CASES)
def test_bilipnet_jacobian_singular_values_inside_certified_bounds(dim, widths, depth, activation):
    config = BiLipConfig(dim, widths, depth, 0.5, 5.0, activation)
    lower, upper = bilipnet.bilipnet_bounds(config)
    assert lower == pytest.approx(0.5, rel=1e-12) and upper == pytest.approx(5.0, rel=1e-12)
    params = randomized(bilipnet.init_bilipnet(jax.random.PRNGKey(depth), config), jax.random.PRNGKey(13), 1.0)
    jacobians = jax.vmap(jax.jacfwd(lambda x: bilipnet.apply(config, params, x)))(
        random_points(jax.random.PRNGKey(14), 300, dim))
    singular = np.linalg.svd(np.asarray(jacobians), compute_uv=False)
    assert singular.min() >= lower * (1 - TOL)
    assert singular.max() <= upper * (1 + TOL)


def test_bilipnet_centered_is_exactly_zero_at_zero():
    config = BiLipConfig(6, (8, 8), 2, 0.5, 5.0, 'softplus')   # softplus(0) != 0: the subtraction does the work
    params = randomized(bilipnet.init_bilipnet(jax.random.PRNGKey(0), config), jax.random.PRNGKey(1), 1.0)
    explicit = bilipnet.explicit_weights(config, params)
    assert np.any(np.asarray(bilipnet.apply_explicit(config, explicit, jnp.zeros(6))) != 0.0)
    assert np.all(np.asarray(bilipnet.centered_explicit(config, explicit, jnp.zeros(6))) == 0.0)


def test_plnet_zero_growth_and_pl_inequality():
    config = BiLipConfig(6, (16, 16), 1, 0.7, 4.0, 'tanh')
    params = randomized(plnet.init_plnet(jax.random.PRNGKey(3), config), jax.random.PRNGKey(4), 1.0)
    assert float(plnet.apply(config, params, jnp.zeros(6))) == 0.0
    a, b = plnet.plnet_bounds(config)
    x = random_points(jax.random.PRNGKey(5), 300, 6)
    h = np.asarray(jax.vmap(lambda x: plnet.apply(config, params, x))(x))
    grad = np.asarray(jax.vmap(jax.grad(lambda x: plnet.apply(config, params, x)))(x))
    squared = np.sum(np.asarray(x) ** 2, axis=1)
    assert np.all(h >= a * squared * (1 - TOL)) and np.all(h <= b * squared * (1 + TOL))
    lower = bilipnet.bilipnet_bounds(config)[0]
    assert np.all(0.5 * np.sum(grad ** 2, axis=1) >= lower ** 2 * h * (1 - TOL))


def test_plnet_is_a_sum_not_a_mean():
    config = BiLipConfig(6, (8,), 1, 0.7, 4.0, 'tanh')
    params = plnet.init_plnet(jax.random.PRNGKey(3), config)
    x = jnp.arange(6.0) / 6
    g = bilipnet.apply(config, params, x) - bilipnet.apply(config, params, jnp.zeros(6))
    assert float(plnet.apply(config, params, x)) == pytest.approx(0.5 * float(jnp.sum(g ** 2)), rel=1e-14)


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
