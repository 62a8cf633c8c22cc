"""The open-loop optimal force sequence for one initial state: the lower bound row of the experiment.

Every controller, whatever its structure, produces some force sequence u_0..u_{N-1} from a given initial state, and
J depends on that sequence only. So min over all sequences of J (this module) is a lower bound on the J of every
controller from the same initial state. Gradient methods find a local minimum; we warm-start from the LQR's forces
(within 0.01% of the optimum at r = 1/8, 2.6% at r = 4) and run L-BFGS (optax, exact JAX gradients through the same
plant_step) to a tight gradient tolerance, so in practice the bound is tight. A local minimum that was not global
would make the row an upper estimate of the bound; `OpenLoopResult.converged` and the gradient norm say how well
the optimiser did.
"""
from __future__ import annotations

import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ninode_ros.model.closed_loop import open_loop_trajectory
from ninode_ros.model.objective import cost
from ninode_ros.training.lqr import lqr_rollout_jit, solve_lqr
from plant_sim.dynamics import diagonal_masses


class OpenLoopResult(NamedTuple):
    forces: np.ndarray        # (N, n) the optimised sequence
    J: float                  # its cost (same objective.cost as every controller)
    J_initial: float          # cost of the warm start
    iterations: int
    grad_norm: float          # |dJ/dforces| at the end
    converged: bool           # scaled gradient norm reached gtol
    seconds: float


def optimise_forces(chain, q0, v0, n_steps: int, initial_forces=None, q_weight=1.0, r_weight=0.1,
                    reading='qv', max_iterations: int = 3000, gtol: float = 1e-10) -> OpenLoopResult:
    """Minimise J over the (n_steps, n) force sequence with L-BFGS (optax.lbfgs, zoom line search, one jitted loop),
    warm-started from the LQR's forces on the nonlinear plant (or from `initial_forces`). chain: any plant_arrays
    pytree (ChainArrays or MjcfArrays; reading 'qp' needs the chain's diagonal masses).

    The objective is J / J_initial (O(1) conditioning); iteration stops at max_iterations or when the scaled gradient
    norm is below gtol. Never returns a sequence worse than the warm start.
    """
    q0 = jnp.asarray(q0, float)
    v0 = jnp.asarray(v0, float)
    if initial_forces is None:
        solution = solve_lqr(chain, q_weight, r_weight, reading)
        initial_forces = lqr_rollout_jit(solution, chain, q0, v0, n_steps=n_steps).force
    initial_forces = jnp.asarray(initial_forces, float)
    masses = diagonal_masses(chain)     # None for an MJCF plant (reading 'qp' is refused there by solve_lqr/cost)

    def total(forces):
        return cost(open_loop_trajectory(chain, q0, v0, forces), masses, q_weight, r_weight, reading)

    j_initial = float(jax.jit(total)(initial_forces))
    start = time.perf_counter()
    forces, iterations, grad_norm = _lbfgs(total, initial_forces, 1.0 / j_initial, max_iterations, gtol)
    forces = np.asarray(forces)
    seconds = time.perf_counter() - start
    j = float(jax.jit(total)(jnp.asarray(forces)))
    if not np.isfinite(j) or j > j_initial:
        forces, j = np.asarray(initial_forces), j_initial
    return OpenLoopResult(forces=forces, J=j, J_initial=j_initial, iterations=int(iterations),
                          grad_norm=float(grad_norm) * j_initial, converged=bool(grad_norm <= gtol), seconds=seconds)


@partial(jax.jit, static_argnums=(0, 3))
def _lbfgs(total, x0, scale, max_iterations, gtol):
    """L-BFGS on scale * total(x) from x0; returns (x, iterations, |scaled gradient|)."""
    def objective(x):
        return scale * total(x)

    opt = optax.lbfgs(memory_size=20)
    value_and_grad = optax.value_and_grad_from_state(objective)

    def keep_going(carry):
        _, state, k = carry
        return (k == 0) | ((k < max_iterations) & (optax.tree.norm(optax.tree.get(state, 'grad')) > gtol))

    def iteration(carry):
        x, state, k = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=objective)
        return optax.apply_updates(x, updates), state, k + 1

    x, state, k = jax.lax.while_loop(keep_going, iteration, (x0, opt.init(x0), 0))
    return x, k, optax.tree.norm(optax.tree.get(state, 'grad'))
