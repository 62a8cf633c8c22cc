"""The chain's physics as pure functions: spring forces, energies, stiffness, eta, and MuJoCo's Euler step in JAX.

`spring_force` is the single implementation of the spring law; the MuJoCo plant, the JAX plant, training and the
tests all call it. Every function works on numpy arrays (returns numpy) and on JAX arrays (traceable, differentiable).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from plant_sim.chain import ChainDescription, stiffness_matrix
from plant_sim.imperfections import hidden_mode_step, hidden_pull


def _xp(*arrays):
    """numpy for numpy inputs, jax.numpy as soon as one input is a JAX array or tracer."""
    for a in arrays:
        if type(a).__module__.startswith('jax'):
            import jax.numpy as jnp  # lazy: only for JAX inputs; the plant node uses numpy and never loads JAX
            return jnp
    return np


class ChainArrays(NamedTuple):
    """The chain as arrays (a JAX pytree). Fields as in ChainDescription."""

    masses: np.ndarray
    k_linear: np.ndarray
    k_cubic: np.ndarray
    damping: np.ndarray
    timestep: float


class MjcfArrays(NamedTuple):
    """An MJCF plant as a JAX pytree: its tree (plant_sim.tree.TreeArrays) and the certificate constants proved from
    its model (plant_sim.mjcf_bounds; eta and the certified K, read by plant_eta/plant_stiffness outside traced
    code), and its timestep."""

    tree: object
    eta: float
    stiffness: np.ndarray
    timestep: float


def plant_arrays(plant):
    """The plant as a JAX pytree for plant_step: ChainArrays for a ChainDescription, MjcfArrays for an MJCF plant
    (plant_sim.mjcf_plant.MjcfDescription)."""
    if isinstance(plant, ChainDescription):
        return ChainArrays(np.asarray(plant.masses, float), np.asarray(plant.k_linear, float),
                           np.asarray(plant.k_cubic, float), np.asarray(plant.damping, float), float(plant.timestep))
    from plant_sim.tree import tree_arrays  # lazy: JAX, for MJCF plants in training only (never in the plant node)
    return MjcfArrays(tree_arrays(plant.model), float(plant.eta), np.asarray(plant.stiffness, float),
                      float(plant.timestep))


def spring_stretch(q):
    """Delta_i = q_i - q_{i-1} with q_0 = 0 (the wall). Works on the last axis."""
    xp = _xp(q)
    zero = xp.zeros_like(q[..., :1])
    return q - xp.concatenate([zero, q[..., :-1]], axis=-1)


def spring_force(k_linear, k_cubic, q):
    """Generalised spring force on each mass, -grad V(q) = -D^T (k_l*Delta + k_n*Delta^3). Shape of q."""
    xp = _xp(q, k_linear, k_cubic)
    delta = spring_stretch(q)
    tension = k_linear * delta + k_cubic * delta ** 3
    # mass i is pulled back by its own spring i and forward by spring i+1 (none after the last mass).
    next_tension = xp.concatenate([tension[..., 1:], xp.zeros_like(tension[..., :1])], axis=-1)
    return -tension + next_tension


def potential_energy(k_linear, k_cubic, q):
    """V(q) = sum_i k_l,i Delta_i^2 / 2 + k_n,i Delta_i^4 / 4."""
    delta = spring_stretch(q)
    return (0.5 * k_linear * delta ** 2 + 0.25 * k_cubic * delta ** 4).sum(axis=-1)


def diagonal_masses(plant):
    """The chain's masses (its M is diagonal and constant), None for an MJCF plant (MjcfArrays: M(q) depends on q);
    what the cost's 'qp' reading multiplies velocities by (objective.state_reading refuses 'qp' without it)."""
    return plant.masses if isinstance(plant, ChainArrays) else None


def kinetic_energy(masses, v):
    """1/2 v^T M v = 1/2 p^T M^-1 p with p = M v."""
    return 0.5 * (masses * v ** 2).sum(axis=-1)


def plant_energy(plant, q, v):
    """The plant's storage H1(q, p) = V(q) + 1/2 p^T M(q)^-1 p, evaluated from positions and velocities (V(0) = 0).
    plant: ChainArrays or MjcfArrays (plant_arrays)."""
    if isinstance(plant, ChainArrays):
        return potential_energy(plant.k_linear, plant.k_cubic, q) + kinetic_energy(plant.masses, v)
    from plant_sim.tree import tree_energy  # lazy: JAX, MJCF plants only (as plant_arrays)
    return tree_energy(plant.tree, q, v)


def plant_eta(chain) -> float:
    """The certificate constant eta: V(q) >= eta|q|^2/2 and |grad V|^2/2 >= eta V(q) for all q. For a chain
    lambda_min(K) (ChainDescription or ChainArrays); for an MJCF plant its description's proved bound
    (plant_sim.mjcf_bounds.eta_bound)."""
    if not isinstance(chain, (ChainDescription, ChainArrays)):    # MjcfDescription or MjcfArrays
        return float(chain.eta)
    return float(np.linalg.eigvalsh(plant_stiffness(chain))[0])


def plant_stiffness(chain) -> np.ndarray:
    """The certificate's stiffness matrix K = stiffness_matrix(k_linear) (n x n, positive definite): the springs
    harden (k_cubic >= 0), so V(q) >= q^T K q / 2 and q^T grad V(q) >= q^T K q for all q. The stiffness-scaled
    NINODE (docs/model.md §5) is certified against it; plant_eta is its smallest eigenvalue. chain: ChainDescription or
    ChainArrays. An MJCF plant: its description's certified K (plant_sim.mjcf_bounds.certified_stiffness).
    """
    if not isinstance(chain, (ChainDescription, ChainArrays)):
        return np.asarray(chain.stiffness, float)
    return stiffness_matrix(np.asarray(chain.k_linear))


def plant_step(chain, q, v, force):
    """One step of MuJoCo's integrator: for the chain (ChainArrays) MuJoCo's Euler with joint damping implicit (as
    MuJoCo's eulerdamp does), for an MJCF plant (MjcfArrays) plant_sim.tree.tree_step (the model's own integrator).

    Chain: v' = v + h (M + h D)^-1 (f_spring(q) + force - D v),   q' = q + h v'.
    q, v, force: (n,) or a batch (..., n) of independent steps.
    """
    if not isinstance(chain, ChainArrays):
        from plant_sim.tree import tree_step  # lazy: JAX, MJCF plants only (as plant_arrays)
        if np.ndim(q) > 1:      # a batch of states (..., n), as the chain's formula takes them
            import jax  # lazy: as above
            step = functools.partial(tree_step, chain.tree)
            for _ in range(np.ndim(q) - 1):
                step = jax.vmap(step)
            return step(q, v, force)
        return tree_step(chain.tree, q, v, force)
    h = chain.timestep
    total = spring_force(chain.k_linear, chain.k_cubic, q) + force - chain.damping * v
    v_next = v + h * total / (chain.masses + h * chain.damping)
    q_next = q + h * v_next
    return q_next, v_next


def plant_rollout(chain: ChainArrays, q0, v0, forces):
    """States after each force of `forces` (shape (N, n)) under plant_step; returns (q, v) of shape (N, n). JAX."""
    import jax  # lazy: the plant node imports this module and must start without JAX

    def body(carry, force):
        q, v = plant_step(chain, *carry, force)
        return (q, v), (q, v)

    _, (qs, vs) = jax.lax.scan(body, (q0, v0), forces)
    return qs, vs


def hidden_mode_rollout(chain: ChainArrays, mode, q0, v0, forces):
    """`plant_rollout` with a hidden mode (plant_sim.imperfections.HiddenMode, or None: plain plant_rollout) pulling
    on its joint: the true states of a plant with imperfections under the forces its actuators applied, from its
    initial state. The equations and their order are those of the plant node and closed_loop.imperfect_rollout."""
    import jax  # lazy: as plant_rollout
    import jax.numpy as jnp  # lazy: as plant_rollout

    if mode is None:
        return plant_rollout(chain, q0, v0, forces)

    def body(carry, force):
        q, v, s, s_dot = plant_step_with_hidden_mode(chain, mode, *carry, force)
        return (q, v, s, s_dot), (q, v)

    q0, v0 = jnp.asarray(q0, float), jnp.asarray(v0, float)
    _, (qs, vs) = jax.lax.scan(body, (q0, v0, q0[mode.joint], v0[mode.joint]), jnp.asarray(forces, float))
    return qs, vs


def plant_step_with_hidden_mode(chain: ChainArrays, mode, q, v, s, s_dot, force):
    """One plant_step under `force` (a JAX array) plus the hidden mode's pull on its joint, and the hidden mass's own
    step, in the plant node's order: (q', v', s', sdot'). The one step of hidden_mode_rollout and
    closed_loop.imperfect_rollout."""
    j = mode.joint
    pull = hidden_pull(mode.stiffness, mode.damping, s, s_dot, q[j], v[j])
    s_next, s_dot_next = hidden_mode_step(mode.mass, pull, s, s_dot, chain.timestep)
    q_next, v_next = plant_step(chain, q, v, force.at[j].add(pull))
    return q_next, v_next, s_next, s_dot_next
