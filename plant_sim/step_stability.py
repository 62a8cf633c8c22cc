"""Whether the plant's own time step can simulate it: MuJoCo's Euler step, linearised at the equilibrium q = 0, v = 0
with zero force, must not grow any state (spectral radius <= 1). The certificate is a statement about the
continuous-time plant; a plant whose fastest mode is too fast for its timestep (for an undamped mode of angular
frequency w, semi-implicit Euler is stable only for w h < 2) blows up in the plant node, in training and in every
report whatever the controller. Such a plant is refused at load with its numbers, so that no command certifies,
trains on or reports NaN for a plant it cannot simulate.

This is a necessary condition checked at the equilibrium. Away from it the cubic springs of a chain stiffen and an
articulated body's inertia changes, which this check does not bound.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np
from scipy.linalg import eigvalsh_tridiagonal

GROWTH_TOLERANCE = 1e-6      # an undamped stable mode has radius 1 exactly; finite differences are this close


def chain_fastest_frequency(masses, stiffness) -> float:
    """w_max = sqrt(lambda_max(M^-1 K)) of a chain (rad/s): M = diag(masses), K = `stiffness`, the chain's
    tridiagonal stiffness matrix at q = 0 (plant_sim.chain.stiffness_matrix), through the symmetric tridiagonal
    M^-1/2 K M^-1/2 (its diagonal and first off-diagonal are read from K)."""
    m = np.asarray(masses, float)
    k = np.asarray(stiffness, float)
    diagonal = np.diag(k) / m
    off = np.diag(k, 1) / np.sqrt(m[:-1] * m[1:])
    top = eigvalsh_tridiagonal(diagonal, off, select='i', select_range=(len(m) - 1, len(m) - 1))[0]
    return math.sqrt(max(float(top), 0.0))


def chain_step_problem(masses, stiffness, damping, h: float) -> str | None:
    """None when the chain's step (MuJoCo's Euler, damping implicit: v' = (M + hD)^-1 (M v - h K q), q' = q + h v')
    holds the equilibrium, else step_problem's line with the growth and the fastest mode. Below h w_max < 2 it holds:
    without damping every mode is on the unit circle, and implicit damping only dissipates (test_step_stability
    checks radius <= 1 on random damped chains below the bound), so the 2n x 2n eigenvalue problem is solved only
    when h w_max >= 2, where damping may still hold the step (one mass: stable while h^2 k < 4 m + 2 h c)."""
    fastest = chain_fastest_frequency(masses, stiffness)
    if h * fastest < 2.0:
        return None
    return step_problem(_radius(chain_step_matrix(masses, stiffness, damping, h)), h, fastest)


def chain_step_matrix(masses, stiffness, damping, h: float) -> np.ndarray:
    """The 2n x 2n matrix of the chain's step at q = 0 acting on (q, v) (chain_step_problem's step, zero force)."""
    m, k, c = (np.asarray(x, float) for x in (masses, stiffness, damping))
    n = len(m)
    inverse = 1.0 / (m + h * c)                                  # (M + hD)^-1, diagonal
    v_from_q = -h * inverse[:, None] * k
    v_from_v = np.diag(inverse * m)
    return np.block([[np.eye(n) + h * v_from_q, h * v_from_v], [v_from_q, v_from_v]])


def mjcf_step_growth(model: mujoco.MjModel) -> float:
    """Spectral radius of MuJoCo's own step of `model` (whichever integrator it names: mjd_transitionFD does not
    take RK4) at qpos = its springref, zero velocity and zero control, by centred differences of mj_step in each of
    the 2 nv state coordinates (hinge and slide joints only, so qpos has nv entries and perturbs additively)."""
    nv, eps = model.nv, 1e-6
    data = mujoco.MjData(model)
    transition = np.zeros((2 * nv, 2 * nv))
    for column in range(2 * nv):
        stepped = []
        for sign in (1.0, -1.0):
            mujoco.mj_resetData(model, data)
            data.qpos[:] = model.qpos_spring
            if column < nv:
                data.qpos[column] += sign * eps
            else:
                data.qvel[column - nv] = sign * eps
            mujoco.mj_step(model, data)
            stepped.append(np.concatenate([data.qpos - model.qpos_spring, data.qvel]))
        transition[:, column] = (stepped[0] - stepped[1]) / (2 * eps)
    return _radius(transition)


def mjcf_step_problem(model: mujoco.MjModel) -> str | None:
    """None when MuJoCo's step of `model` holds its equilibrium (mjcf_step_growth), else step_problem's line."""
    return step_problem(mjcf_step_growth(model), float(model.opt.timestep))


def _radius(matrix: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def step_problem(growth: float, timestep: float, fastest: float | None = None) -> str | None:
    """None when the step holds the equilibrium (growth <= 1 + GROWTH_TOLERANCE), else one line with the numbers."""
    if growth <= 1.0 + GROWTH_TOLERANCE:
        return None
    speed = '' if fastest is None else (f'; its fastest mode is {fastest:.6g} rad/s, and Euler needs timestep < '
                                        f'2 / {fastest:.6g} = {2.0 / fastest:.3g} s for it')
    return (f'the timestep {timestep:g} s cannot simulate this plant: its Euler step grows the state by '
            f'{growth:.6g} per step at the equilibrium{speed} (stiffer springs or lighter masses than the '
            'timestep allows)')
