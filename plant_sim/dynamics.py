"""The chain's physics as pure functions: spring forces, energies, stiffness, eta, and MuJoCo's Euler step in JAX.

`spring_force` is the single implementation of the spring law; the MuJoCo plant, the JAX plant, training and the
tests all call it. Every function works on numpy arrays (returns numpy) and on JAX arrays (traceable, differentiable).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from plant_sim.chain import ChainDescription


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


def chain_arrays(chain: ChainDescription) -> ChainArrays:
    return ChainArrays(np.asarray(chain.masses, float), np.asarray(chain.k_linear, float),
                       np.asarray(chain.k_cubic, float), np.asarray(chain.damping, float), float(chain.timestep))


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


def kinetic_energy(masses, v):
    """1/2 v^T M v = 1/2 p^T M^-1 p with p = M v."""
    return 0.5 * (masses * v ** 2).sum(axis=-1)


def plant_energy(chain: ChainArrays, q, v):
    """The plant's storage H1(q, p) = V(q) + 1/2 p^T M^-1 p, evaluated from positions and velocities."""
    return potential_energy(chain.k_linear, chain.k_cubic, q) + kinetic_energy(chain.masses, v)


def stiffness_matrix(k_linear) -> np.ndarray:
    """K = D^T diag(k_l) D, the Hessian of V at 0 (a lower bound of the Hessian everywhere: springs harden)."""
    k = np.asarray(k_linear, float)
    n = k.shape[0]
    d = np.eye(n) - np.eye(n, k=-1)
    return d.T @ np.diag(k) @ d


def plant_eta(chain) -> float:
    """The certificate constant eta = lambda_min(K): V(q) >= eta|q|^2/2 and |grad V|^2/2 >= eta V(q) for all q.
    chain: ChainDescription or ChainArrays."""
    return float(np.linalg.eigvalsh(plant_stiffness(chain))[0])


def plant_stiffness(chain) -> np.ndarray:
    """The certificate's stiffness matrix K = stiffness_matrix(k_linear) (n x n, positive definite): the springs
    harden (k_cubic >= 0), so V(q) >= q^T K q / 2 and q^T grad V(q) >= q^T K q for all q. The stiffness-scaled
    NINODE (docs/model.md §5) is certified against it; plant_eta is its smallest eigenvalue. chain: ChainDescription or
    ChainArrays."""
    return stiffness_matrix(np.asarray(chain.k_linear))


def plant_step(chain: ChainArrays, q, v, force):
    """One step of MuJoCo's Euler integrator for the chain (joint damping implicit, as MuJoCo's eulerdamp does).

    v' = v + h (M + h D)^-1 (f_spring(q) + force - D v),   q' = q + h v'.
    """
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
