"""Discrete-time full-state LQR on the linearised sampled plant: the reference a position-feedback NI controller
is compared against (it sees q AND qdot, and is optimal for the linearised chain with the experiment's cost).

The linearisation is that of plant_step itself (MuJoCo's semi-implicit Euler) at the origin, taken with
jax.jacfwd, so it is exact for the linear part of the chain: x_{k+1} = A x_k + B u_k with x = (q, qdot).
The experiment's cost counts x_{k+1} with u_k, stage cost (A x + B u)^T Q (A x + B u) + u^T R u, i.e. an LQR with
state weight A^T Q A, input weight R + B^T Q B and cross term A^T Q B; solve_discrete_are solves it exactly, and
on the linear chain the infinite-horizon cost from x_0 is x_0^T P x_0.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ninode_ros.model.objective import Trajectory
from ninode_ros.training.closed_loop import simulate
from plant_sim.dynamics import ChainArrays, plant_step


class LQRSolution(NamedTuple):
    """u_k = -gain @ (q_k, qdot_k) (or (q_k, p_k) for reading 'qp'); P the Riccati solution (cost-to-go x^T P x)."""

    gain: np.ndarray        # (n, 2n), acting on (q, qdot)
    riccati: np.ndarray     # (2n, 2n), for the reading's coordinates
    a: np.ndarray           # (2n, 2n) linearised plant in (q, qdot)
    b: np.ndarray           # (2n, n)


def linearise(chain: ChainArrays):
    """(A, B) of plant_step at q = v = u = 0, in x = (q, qdot): exact Jacobians of the JAX step."""
    n = np.asarray(chain.masses).shape[0]

    def step_x(x, u):
        q, v = plant_step(chain, x[:n], x[n:], u)
        return jnp.concatenate([q, v])

    x0, u0 = jnp.zeros(2 * n), jnp.zeros(n)
    a = np.asarray(jax.jacfwd(step_x, argnums=0)(x0, u0))
    b = np.asarray(jax.jacfwd(step_x, argnums=1)(x0, u0))
    return a, b


def solve_lqr(chain: ChainArrays, q_weight: float = 1.0, r_weight: float = 0.1, reading: str = 'qv') -> LQRSolution:
    """Infinite-horizon discrete LQR for J = sum_k x_{k+1}^T Q x_{k+1} + u_k^T R u_k on the linearised chain."""
    a, b = linearise(chain)
    n = b.shape[1]
    if reading == 'qv':
        t = np.eye(2 * n)
    elif reading == 'qp':
        t = np.diag(np.concatenate([np.ones(n), np.asarray(chain.masses, float)]))  # (q, p) = T (q, qdot)
    else:
        raise ValueError(f"reading must be 'qv' or 'qp', got {reading!r}")
    # In the reading's coordinates y = T x: A_y = T A T^-1, B_y = T B; the gain is mapped back to (q, qdot).
    ay, by = t @ a @ np.linalg.inv(t), t @ b
    qm, rm = q_weight * np.eye(2 * n), r_weight * np.eye(n)
    q_bar = ay.T @ qm @ ay
    r_bar = rm + by.T @ qm @ by
    s_bar = ay.T @ qm @ by
    p = scipy.linalg.solve_discrete_are(ay, by, q_bar, r_bar, s=s_bar)
    gain_y = np.linalg.solve(r_bar + by.T @ p @ by, by.T @ p @ ay + s_bar.T)
    return LQRSolution(gain=gain_y @ t, riccati=p, a=a, b=b)


def closed_loop_matrix(solution: LQRSolution) -> np.ndarray:
    """A - B K of the linearised loop; its eigenvalues lie strictly inside the unit circle for a stabilising LQR."""
    return solution.a - solution.b @ solution.gain


def lqr_rollout(solution: LQRSolution, chain: ChainArrays, q0, v0, n_steps: int) -> Trajectory:
    """The nonlinear chain under u_k = -K (q_k, qdot_k), through the same closed_loop.simulate as every controller."""
    gain = jnp.asarray(solution.gain)

    def policy(state, q, v):
        return state, -gain @ jnp.concatenate([q, v])

    return simulate(policy, jnp.zeros(0), chain, q0, v0, n_steps)


lqr_rollout_jit = jax.jit(lqr_rollout, static_argnames=('n_steps',))
