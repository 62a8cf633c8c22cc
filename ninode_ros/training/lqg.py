"""Output-feedback LQG: the classic engineer's answer with the NINODE's information (measured positions only).

The design is that of the linearised sampled plant (lqr.linearise: x_{k+1} = A x_k + B u_k, x = (q, qdot)), measured
y_k = C x_k = q_k:

* the discrete LQR gain K of the experiment's cost (lqr.solve_lqr, the full-state row's gain);
* a steady-state Kalman filter for process noise w_k ~ (0, W) on x_{k+1} and measurement noise ~ (0, V) on y_k:
  Pi solves the filter DARE  Pi = A Pi A^T - A Pi C^T (C Pi C^T + V)^-1 C Pi A^T + W  and the filter gain is
  L = Pi C^T (C Pi C^T + V)^-1.

Defaults: W = process_noise * diag(0 on q, I on qdot) (the unknown forces act on the velocities), V =
measurement_noise * I on q, process_noise = 1, measurement_noise = 1e-4. The experiment tunes V per initial state
over decades 1e-6 ... 1e4 (`tuned_lqg`), as an engineer would tune the filter. On the paper chain (and the 3-link arm)
this observer's error contracts by ~0.74 (0.78) per 2 ms step while the LQR loop contracts by 0.997 (0.994): the
observer is ~100 (~40) times faster than the closed loop it serves, without being dead-beat.

The loop per step k (the same timing as every controller of closed_loop.simulate: the force of step k is computed
from q_k, read before the plant moves, and held for one step):

    x_hat_k|k   = x_hat_k|k-1 + L (q_k - C x_hat_k|k-1)          (measurement update with the measured q_k)
    u_k         = -K x_hat_k|k
    x_hat_k+1|k = A x_hat_k|k + B u_k                            (prediction with the linear model)

from x_hat_0|-1 = 0: the observer does NOT know the initial state (exactly as the NINODE does not). On an exactly
linear plant the prediction error e_k = x_k - x_hat_k|k-1 obeys e_{k+1} = A (I - L C) e_k whatever u is, so it
converges to 0 geometrically (observer_spectral_radius < 1). The loop is uncertified: nothing here bounds its
behaviour on the nonlinear plant.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from ninode_ros.model import objective
from ninode_ros.model.closed_loop import simulate
from ninode_ros.model.objective import Trajectory
from ninode_ros.training import lqr

DEFAULT_PROCESS_NOISE = 1.0
DEFAULT_MEASUREMENT_NOISE = 1e-4


class LQGSolution(NamedTuple):
    """The LQR gain (lqr.LQRSolution: gain K acting on (q, qdot), Riccati P, and the linearisation A, B) and the
    steady-state Kalman filter: observer_gain L (2n, n), its Riccati solution Pi (the prior error covariance) and
    the noise covariances it was designed for."""

    lqr: lqr.LQRSolution
    observer_gain: np.ndarray        # (2n, n) L
    observer_riccati: np.ndarray     # (2n, 2n) Pi
    process_noise: np.ndarray        # (2n, 2n) W
    measurement_noise: np.ndarray    # (n, n) V


def measurement_matrix(n: int) -> np.ndarray:
    """C = [I 0]: the measured output y = C (q, qdot) = q."""
    return np.hstack([np.eye(n), np.zeros((n, n))])


def design_lqg(arrays, q_weight: float = 1.0, r_weight: float = 0.1, process_noise: float = DEFAULT_PROCESS_NOISE,
               measurement_noise: float = DEFAULT_MEASUREMENT_NOISE,
               lqr_solution: lqr.LQRSolution | None = None) -> LQGSolution:
    """The LQG output-feedback design for the plant `arrays` (ChainArrays or MjcfArrays): lqr.solve_lqr's gain for
    the cost (reading 'qv'; or the given lqr_solution) and the steady-state Kalman filter for W = process_noise *
    diag(0, I) (velocities), V = measurement_noise * I (positions). Guarantees A - B K and A (I - L C) have spectral
    radius < 1 (the linearised loop and the observer are stable); ValueError for non-positive noise levels."""
    if not (process_noise > 0 and measurement_noise > 0):
        raise ValueError(f'LQG: process_noise and measurement_noise must be > 0, got {process_noise!r}, '
                         f'{measurement_noise!r}')
    solution = lqr.solve_lqr(arrays, q_weight, r_weight) if lqr_solution is None else lqr_solution
    a = np.asarray(solution.a)
    n = solution.b.shape[1]
    c = measurement_matrix(n)
    w = process_noise * np.diag(np.concatenate([np.zeros(n), np.ones(n)]))
    v = measurement_noise * np.eye(n)
    pi = scipy.linalg.solve_discrete_are(a.T, c.T, w, v)
    pi = 0.5 * (pi + pi.T)
    gain = np.linalg.solve(c @ pi @ c.T + v, c @ pi).T          # L = Pi C^T (C Pi C^T + V)^-1 (symmetric S)
    return LQGSolution(lqr=solution, observer_gain=gain, observer_riccati=pi, process_noise=w,
                       measurement_noise=v)


def observer_matrix(solution: LQGSolution) -> np.ndarray:
    """A (I - L C): the prediction error's dynamics e_{k+1} = A (I - L C) e_k on the linearised plant."""
    a, gain = solution.lqr.a, solution.observer_gain
    n = gain.shape[1]
    return a @ (np.eye(2 * n) - gain @ measurement_matrix(n))


def spectral_radius(matrix) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(matrix)))))


def lqg_policy(solution: LQGSolution):
    """The LQG loop as a closed_loop.simulate policy (x_hat_k|k-1, q, v) -> (x_hat_k+1|k, u_k); v is ignored (the
    controller measures q only)."""
    a, b = jnp.asarray(solution.lqr.a), jnp.asarray(solution.lqr.b)
    k, gain = jnp.asarray(solution.lqr.gain), jnp.asarray(solution.observer_gain)
    n = gain.shape[1]

    def policy(x_hat, q, v):
        del v   # output feedback: only the measured positions
        x_filtered = x_hat + gain @ (q - x_hat[:n])
        force = -k @ x_filtered
        return a @ x_filtered + b @ force, force

    return policy


def lqg_rollout(solution: LQGSolution, arrays, q0, v0, n_steps: int) -> Trajectory:
    """The nonlinear plant under the LQG loop from the true state (q0, v0) and the observer's x_hat_0|-1 = 0, through
    the same closed_loop.simulate (one lax.scan over plant_step) as every row. Trajectory.x2[k] is the observer's
    prediction x_hat_k+1|k of (q[k], v[k]); objective.cost gives the same J as for every row."""
    n = solution.observer_gain.shape[1]
    return simulate(lqg_policy(solution), jnp.zeros(2 * n), arrays, q0, v0, n_steps)


lqg_rollout_jit = jax.jit(lqg_rollout, static_argnames=('n_steps',))

# The measurement noise levels an experiment tries (decades 1e-6 ... 1e4, the default among them).
MEASUREMENT_NOISE_GRID = tuple(10.0 ** k for k in range(-6, 5))


def tuned_lqg(arrays, q0, v0, n_steps: int, lqr_solution: lqr.LQRSolution | None = None,
              grid=MEASUREMENT_NOISE_GRID, cost=None) -> tuple[LQGSolution, Trajectory, float]:
    """(design, its trajectory, J): of the designs for each measurement noise V of `grid` (process noise the
    default), the one whose rollout from (q0, v0) over n_steps has the lowest finite J -- the observer tuned for that
    initial state, as the trained controllers are trained for theirs. The trajectory is that rollout, so a caller
    never rolls the chosen design out again. From x_hat = 0 a fast observer (small V) peaks: its first velocity
    estimates are the jump of the position estimate over one step. cost: Trajectory -> J (objective.cost's
    default)."""
    cost = objective.cost if cost is None else cost
    solution = lqr.solve_lqr(arrays) if lqr_solution is None else lqr_solution
    best = None
    for measurement_noise in grid:
        design = design_lqg(arrays, measurement_noise=measurement_noise, lqr_solution=solution)
        trajectory = lqg_rollout_jit(design, arrays, q0, v0, n_steps=n_steps)
        value = float(cost(trajectory))
        if np.isfinite(value) and (best is None or value < best[2]):
            best = (design, trajectory, value)
    if best is None:
        raise ValueError('LQG: every measurement noise of the grid gives a non-finite cost from this initial state')
    return best
