"""The closed loop plant + controller as the stability certificate sees it (docs/model.md §4.2, §4, §7.5).

Positive position feedback: the plant gets u1 = y2 = C2(x2), the controller gets u2 = y1 = q. These functions exist
to CHECK the guarantee (tests, diagnostics); training and the nodes use closed_loop.py and plant_sim.

* `closed_loop_field`: the continuous-time vector field on (q, v, x2).
* `lyapunov`: W = H1(q, v) + H2(x2) - q^T C2(x2) (Theorem 2's Lyapunov function).
* `dissipative_step` / `dissipative_rollout`: the discrete loop of docs/model.md §7.5 (controller discrete-gradient
step with q held,
  u = C2(x2_next), energy-consistent chain step with u held), along which W never increases (to solver tolerance).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ninode_ros.model import controllers
from ninode_ros.model.integrators import chain_discrete_gradient_step
from plant_sim.dynamics import ChainArrays, plant_energy, spring_force
from plant_sim.linear_algebra import solve_positive_definite
from plant_sim.tree import bias_force, mass_matrix, passive_force


def plant_acceleration(chain, q, v, force):
    """The plant's continuous-time acceleration qdd(q, v, force): for the chain (spring_force(q) - c v + force) / m;
    for an MJCF plant (plant_sim.dynamics.MjcfArrays) M(q)^-1 (force + qfrc_passive - qfrc_bias) of its tree."""
    if isinstance(chain, ChainArrays):
        return (spring_force(chain.k_linear, chain.k_cubic, q) - chain.damping * v + force) / chain.masses
    tree = chain.tree
    return solve_positive_definite(mass_matrix(tree, q), force + passive_force(tree, q, v) - bias_force(tree, q, v))


def closed_loop_field(params, chain, state: jnp.ndarray) -> jnp.ndarray:
    """d/dt (q, v, x2) with q' = v, v' = plant_acceleration(q, v, C2(x2)), x2' = controller field(x2, q).
    chain: ChainArrays or MjcfArrays (plant_sim.dynamics.plant_arrays)."""
    n = params.config.n
    q, v, x2 = state[:n], state[n:2 * n], state[2 * n:]
    force = controllers.output(params, x2)
    return jnp.concatenate([v, plant_acceleration(chain, q, v, force), controllers.vector_field(params, x2, q)])


def origin_jacobian(params, chain) -> jnp.ndarray:
    """The closed loop's Jacobian at the origin (2n + m square): Hurwitz when the certificate holds."""
    n = params.config.n
    origin = jnp.zeros(2 * n + params.config.state_dim)
    return jax.jacfwd(lambda s: closed_loop_field(params, chain, s))(origin)


def lyapunov(params, chain, q, v, x2):
    """W = V(q) + 1/2 v^T M(q) v + H2(x2) - q^T C2(x2) (chain or MJCF plant: plant_sim.dynamics.plant_energy)."""
    return plant_energy(chain, q, v) + controllers.storage(params, x2) - q @ controllers.output(params, x2)


def dissipative_step(params, chain: ChainArrays, q, v, x2, h, plant_iterations: int = 10):
    """One step of the exactly dissipative loop (docs/model.md §7.5); params must use the 'discrete_gradient'
    integrator.

    Returns (q_next, v_next, x2_next, force) with W(q_next, v_next, x2_next) <= W(q, v, x2) up to solver tolerance.
    """
    if params.config.integrator != 'discrete_gradient':
        raise ValueError(f'dissipative_step: the controller uses integrator {params.config.integrator!r}; W is only '
                         "guaranteed not to increase with 'discrete_gradient'")
    x2_next, force = controllers.step(params, x2, q, None, h)
    q_next, v_next = chain_discrete_gradient_step(chain, q, v, force, h, plant_iterations)
    return q_next, v_next, x2_next, force


def dissipative_rollout(params, chain: ChainArrays, q0, v0, n_steps: int, h):
    """n_steps of `dissipative_step` from (q0, v0, x2 = 0): returns (q, v, x2, w), each with n_steps + 1 rows
    (the initial state first)."""
    prepared = controllers.prepare(params)
    x20 = controllers.initial_state(params)

    def body(carry, _):
        q, v, x2 = carry
        q, v, x2, _force = dissipative_step(prepared, chain, q, v, x2, h)
        return (q, v, x2), (q, v, x2, lyapunov(prepared, chain, q, v, x2))

    q0, v0 = jnp.asarray(q0, float), jnp.asarray(v0, float)
    _, (qs, vs, x2s, ws) = jax.lax.scan(body, (q0, v0, x20), None, length=n_steps)
    w0 = lyapunov(prepared, chain, q0, v0, x20)
    return (jnp.concatenate([q0[None], qs]), jnp.concatenate([v0[None], vs]), jnp.concatenate([x20[None], x2s]),
            jnp.concatenate([w0[None], ws]))
