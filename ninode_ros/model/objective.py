"""The closed-loop cost J that every comparison uses, one implementation: training minimises it, the experiment
reports it, the session summary and `ninode analyze` compute it on recorded trajectories.

J = sum_k x_{k+1}^T Q x_{k+1} + u_k^T R u_k with x = (q, qdot) (or (q, M qdot)), Q = I, R = 0.1 I by default.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

READINGS = ('qv', 'qp')


class Trajectory(NamedTuple):
    """A closed-loop run of N steps. Row k holds the state AFTER step k and the force applied DURING step k:

    q[k], v[k] = q_{k+1}, qdot_{k+1}  (shape (N, n));  force[k] = u_k  (N, n);  x2[k] = x2_{k+1}  (N, m).
    The initial state is not stored (it is the caller's q0, v0, x2_0); q[-1] is the final position q(N h).
    """

    q: jnp.ndarray
    v: jnp.ndarray
    force: jnp.ndarray
    x2: jnp.ndarray


def state_reading(traj: Trajectory, masses=None, reading: str = 'qv'):
    """The cost's plant state x_{k+1}: (q, qdot) for 'qv', (q, M qdot) for 'qp'. Shape (..., N, 2n)."""
    if reading == 'qv':
        second = traj.v
    elif reading == 'qp':
        if masses is None:
            raise ValueError("reading='qp' needs the masses")
        second = traj.v * masses
    else:
        raise ValueError(f'reading must be one of {READINGS}, got {reading!r}')
    return jnp.concatenate([traj.q, second], axis=-1)


def cost(traj: Trajectory, masses=None, q_weight: float = 1.0, r_weight: float = 0.1, reading: str = 'qv'):
    """J = sum_k x_{k+1}^T Q x_{k+1} + u_k^T R u_k with Q = q_weight I, R = r_weight I. Sums over the last two axes,
    so a batch of trajectories gives a batch of costs."""
    x = state_reading(traj, masses, reading)
    return q_weight * jnp.sum(x ** 2, axis=(-2, -1)) + r_weight * jnp.sum(traj.force ** 2, axis=(-2, -1))


def q_final_ratio(traj: Trajectory, q0):
    """|q(N h)| / |q0|: how far the chain still is from rest at the end, relative to where it started."""
    return jnp.linalg.norm(traj.q[..., -1, :], axis=-1) / jnp.linalg.norm(jnp.asarray(q0, float), axis=-1)
