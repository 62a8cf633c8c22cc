"""The compiled training step calls no LAPACK kernel (docs/performance.md, "A hang at n = 30").

jaxlib 0.10.2's LAPACK kernels, batched by XLA inside the vmapped rollout, sometimes never returned (the NINODE
gradient at n >= 30). plant_sim.linear_algebra replaces them with Gauss-Jordan in plain JAX; these tests pin that it
agrees with LAPACK, that its derivative does, and that no training step of any kind on any plant kind lowers to a
LAPACK custom call, which is the property that keeps the hang away (checked on the compiled text, not by timing).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.model.cayley import cayley
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.training import engine
from plant_sim.dynamics import plant_arrays, plant_eta
from plant_sim.linear_algebra import inverse_without_pivoting, solve_positive_definite
from plant_sim.plant_file import load_plant

from support import PARAMS

configure_jax()


def positive_real(seed: int, size: int) -> np.ndarray:
    """I + (skew) + V^T V: the Cayley map's I + Z, symmetric part >= I, far from symmetric."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(size, size))
    v = rng.normal(size=(max(size // 2, 1), size))
    return np.eye(size) + 3.0 * (u - u.T) + v.T @ v


def positive_definite(seed: int, size: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(size, size))
    return a @ a.T / size + np.diag(rng.uniform(0.1, 2.0, size))


@pytest.mark.parametrize('size', [1, 2, 3, 7, 16, 33, 60])
def test_the_inverse_matches_lapack_on_both_classes(size):
    for matrix in (positive_real(size, size), positive_definite(size, size)):
        inverse = np.asarray(inverse_without_pivoting(jnp.asarray(matrix)))
        reference = np.linalg.inv(matrix)
        assert np.max(np.abs(inverse - reference)) <= 1e-12 * np.max(np.abs(reference))
        assert np.max(np.abs(inverse @ matrix - np.eye(size))) < 1e-11


@pytest.mark.parametrize('size', [1, 4, 25])
def test_the_derivative_matches_lapacks(size):
    matrix, direction = positive_real(size, size), positive_definite(size + 100, size)
    ours = jax.jvp(inverse_without_pivoting, (jnp.asarray(matrix),), (jnp.asarray(direction),))[1]
    theirs = jax.jvp(jnp.linalg.inv, (jnp.asarray(matrix),), (jnp.asarray(direction),))[1]
    assert np.max(np.abs(np.asarray(ours) - np.asarray(theirs))) <= 1e-12 * np.max(np.abs(np.asarray(theirs)))
    weights = jnp.asarray(np.random.default_rng(size).normal(size=(size, size)))
    grad_ours = jax.grad(lambda a: jnp.sum(weights * inverse_without_pivoting(a)))(jnp.asarray(matrix))
    grad_theirs = jax.grad(lambda a: jnp.sum(weights * jnp.linalg.inv(a)))(jnp.asarray(matrix))
    assert np.allclose(grad_ours, grad_theirs, rtol=1e-11, atol=1e-13)


def test_the_solve_matches_cholesky_and_a_non_square_input_is_refused():
    matrix, rhs = positive_definite(5, 12), np.arange(12.0)
    assert np.allclose(solve_positive_definite(jnp.asarray(matrix), jnp.asarray(rhs)),
                       np.linalg.solve(matrix, rhs), rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match='square'):
        inverse_without_pivoting(jnp.ones((2, 3)))


@pytest.mark.parametrize('shape', [(6, 6), (9, 4), (3, 8)])
def test_cayley_is_still_orthonormal(shape):
    w = 2.0 * jax.random.normal(jax.random.PRNGKey(shape[0] * 10 + shape[1]), shape)
    out = np.asarray(cayley(w))
    gram = out.T @ out if shape[0] >= shape[1] else out @ out.T
    assert np.max(np.abs(gram - np.eye(min(shape)))) < 1e-13


def lapack_calls(compiled_text: str) -> list[str]:
    """The LAPACK custom-call targets named in an optimised HLO text."""
    targets = {line.split('custom_call_target="')[1].split('"')[0]
               for line in compiled_text.splitlines() if 'custom_call_target="' in line}
    return sorted(target for target in targets if 'lapack' in target.lower())


def test_the_probe_sees_a_lapack_call():
    text = jax.jit(lambda a: jnp.linalg.inv(a) + jnp.linalg.norm(a, ord=2)).lower(jnp.eye(3)).compile().as_text()
    assert {'lapack_dgesdd_ffi', 'lapack_dgetrf_ffi'} <= set(lapack_calls(text)), lapack_calls(text)


def lowered_training_step(kind: str, plant_file: str, overrides: dict) -> str:
    """The optimised HLO text of engine.population_step for two members of `kind` on the plant of `plant_file`."""
    plant = load_plant(PARAMS / plant_file)
    arrays = plant_arrays(plant)
    n = len(plant.initial_positions)
    config = engine.TrainConfig.from_dict({**engine.train_config_values(kind), 'horizon': 8})
    controller_config = engine.controller_config(kind, n, overrides)
    members = [engine.initial_controller(kind, controller_config, seed, plant_eta(arrays)) for seed in (0, 1)]
    state = jax.vmap(lambda p: engine.initial_member_state(p, config))(engine.stack(members))
    q0s = jnp.asarray(np.tile(plant.initial_positions, (2, 1, 1)))
    norms = jnp.asarray(np.stack([engine.normalisers(arrays, q0s[0], jnp.zeros_like(q0s[0]), config)] * 2))
    lowered = engine.population_step.lower(state, arrays, q0s, jnp.zeros_like(q0s), norms, config)
    return lowered.compile().as_text()


KINDS = [('ninode', {}), ('linear_ni', {}), ('ppf', {}), ('lstm', {}),
         ('linear_ni', {'integrator': 'discrete_gradient'})]
PLANTS = ['plant_3mass.yaml', 'plant_chain_3mass_linear.yaml', 'plant_arm_3link.yaml']
# Compiling a NINODE step or one on an MJCF plant takes 7-19 s here: those are slow (test/conftest.py).
TRAINING_STEPS = [pytest.param(kind, overrides, plant, id=f'{kind}-{i}-{plant}',
                               marks=[pytest.mark.slow] if kind == 'ninode' or plant != PLANTS[0] else [])
                  for i, (kind, overrides) in enumerate(KINDS) for plant in PLANTS]


@pytest.mark.parametrize('kind, overrides, plant_file', TRAINING_STEPS)
def test_no_training_step_calls_lapack(kind, overrides, plant_file):
    assert lapack_calls(lowered_training_step(kind, plant_file, overrides)) == []
