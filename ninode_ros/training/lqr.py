"""Discrete-time full-state LQR on the linearised sampled plant: the reference a position-feedback NI controller
is compared against (it sees q AND qdot, and is optimal for the linearised plant with the experiment's cost).

Any plant of plant_sim.dynamics (the chain's ChainArrays or an MJCF plant's MjcfArrays): the linearisation is that
of plant_step itself (the one step every row runs: the chain's semi-implicit Euler, or MuJoCo's integrator for an
MJCF model) at the origin, taken with jax.jacfwd, so it is exact for the linear part of the plant:
x_{k+1} = A x_k + B u_k with x = (q, qdot). No continuous-time model is discretised anywhere.
The experiment's cost counts x_{k+1} with u_k, stage cost (A x + B u)^T Q (A x + B u) + u^T R u, i.e. an LQR with
state weight A^T Q A, input weight R + B^T Q B and cross term A^T Q B; solve_discrete_are solves it exactly, and
on the linear chain the infinite-horizon cost from x_0 is x_0^T P x_0.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ninode_ros.model.closed_loop import simulate
from ninode_ros.model.objective import Trajectory
from plant_sim.dynamics import ChainArrays, diagonal_masses, plant_step


class LQRSolution(NamedTuple):
    """u_k = -gain @ (q_k, qdot_k) (or (q_k, p_k) for reading 'qp'); P the Riccati solution (cost-to-go x^T P x)."""

    gain: np.ndarray        # (n, 2n), acting on (q, qdot)
    riccati: np.ndarray     # (2n, 2n), for the reading's coordinates
    a: np.ndarray           # (2n, 2n) linearised plant in (q, qdot)
    b: np.ndarray           # (2n, n)


def plant_dof(plant) -> int:
    """n, the number of degrees of freedom (= inputs) of a plant_arrays pytree (ChainArrays or MjcfArrays)."""
    if isinstance(plant, ChainArrays):
        return int(np.shape(plant.masses)[0])
    return int(np.shape(plant.tree.qpos_spring)[0])




def linearise(chain):
    """(A, B) of plant_step at q = v = u = 0, in x = (q, qdot): the forward-mode Jacobians (jax.jacfwd) of the JAX
    step of any plant (ChainArrays or MjcfArrays), jitted. A is (2n, 2n), B is (2n, n)."""
    return _linearise_jit(chain, plant_dof(chain))


@functools.partial(jax.jit, static_argnums=(1,))
def _linearise_jit(chain, n: int):
    def step_xu(xu):
        q, v = plant_step(chain, xu[:n], xu[n:2 * n], xu[2 * n:])
        return jnp.concatenate([q, v])

    jacobian = jax.jacfwd(step_xu)(jnp.zeros(3 * n))
    return jacobian[:, :2 * n], jacobian[:, 2 * n:]


def reading_transform(chain, reading: str) -> np.ndarray:
    """T with y = T (q, qdot) the cost's reading: I for 'qv', diag(1, M) for 'qp' (diagonal masses only: the chain).
    ValueError for 'qp' on an MJCF plant (its M(q) is neither diagonal nor constant) or an unknown reading."""
    n = plant_dof(chain)
    if reading == 'qv':
        return np.eye(2 * n)
    if reading == 'qp':
        masses = diagonal_masses(chain)
        if masses is None:
            raise ValueError("reading 'qp' needs a plant with constant diagonal masses (the chain); an MJCF plant's "
                             "M(q) is not, use reading 'qv'")
        return np.diag(np.concatenate([np.ones(n), np.asarray(masses, float)]))  # (q, p) = T (q, qdot)
    raise ValueError(f"reading must be 'qv' or 'qp', got {reading!r}")


def solve_lqr(chain, q_weight: float = 1.0, r_weight: float = 0.1, reading: str = 'qv') -> LQRSolution:
    """Infinite-horizon discrete LQR for J = sum_k x_{k+1}^T Q x_{k+1} + u_k^T R u_k on the linearised plant (any
    plant_arrays pytree; reading 'qp' only for the chain, see reading_transform). On an exactly linear plant the cost
    of lqr_rollout from x_0 over an infinite horizon is x_0^T P x_0 (P = riccati, in the reading's coordinates)."""
    t = reading_transform(chain, reading)
    a, b = (np.asarray(m) for m in linearise(chain))
    n = b.shape[1]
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


def lqr_rollout(solution: LQRSolution, chain, q0, v0, n_steps: int) -> Trajectory:
    """The nonlinear plant (any plant_arrays pytree) under u_k = -K (q_k, qdot_k), through the same
    closed_loop.simulate as every controller."""
    gain = jnp.asarray(solution.gain)

    def policy(state, q, v):
        return state, -gain @ jnp.concatenate([q, v])

    return simulate(policy, jnp.zeros(0), chain, q0, v0, n_steps)


lqr_rollout_jit = jax.jit(lqr_rollout, static_argnames=('n_steps',))
