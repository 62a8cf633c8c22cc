"""Guaranteed lower bounds on the Hessian of the potential of an MJCF model of the class (plant_sim.mjcf_class).

numpy and mujoco only (no JAX): the ROS plant node imports this module. Coordinates q = qpos - qpos_spring in joint
(= dof) order. The potential is V(q) = 1/2 q^T K_s q + V_g(q) - V_g(0) with V_g(q) = -sum_b m_b g . p_b(q), p_b the
centre of mass of body b. The guarantees, for EVERY q (not for sampled q):

    |d^2 V_g / dq_i dq_j (q)| <= B_ij          (gravity_hessian_bound_matrix)
    ||Hess V_g(q)||_2 <= b = ||B||_2           (gravity_hessian_bound)
    Hess V(q) >= K_s - b I = K                 (certified_stiffness; >= in the positive semidefinite order)
    lambda_min(Hess V(q)) >= eta = lambda_min(K_s) - b   (eta_bound)

so with eta > 0 (check_certifiable), V >= eta |q|^2 / 2 and |grad V|^2 / 2 >= eta V. The derivation is in
docs/model.md §1.5. The eigenvalue and norm computations are floating point: `eta_bound` subtracts a rounding
margin ROUNDING_RTOL * n * (||K_s||_2 + b) to keep the bound on the safe side.
"""
from __future__ import annotations

import mujoco
import numpy as np

from plant_sim.mjcf_class import MjcfClassError, body_name, effective_gravity, joint_name

ROUNDING_RTOL = 1e-13    # per joint, relative to ||K_s||_2 + b: covers eigvalsh / norm rounding (~n eps ||A||)
HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)


class MjcfBoundError(MjcfClassError):
    """The model is in the class but no global eta > 0 can be certified for it (the message gives the numbers)."""


def _check_tree(model: mujoco.MjModel) -> None:
    """The structure the bounds rely on: hinge/slide joints only, at most one joint per body, nq = nv = njnt."""
    for j in range(model.njnt):
        if model.jnt_type[j] not in (HINGE, SLIDE):
            raise MjcfClassError(f'{joint_name(model, j)} is not a hinge or slide joint')
    for b in range(model.nbody):
        if model.body_jntnum[b] > 1:
            raise MjcfClassError(f'{body_name(model, b)} has {model.body_jntnum[b]} joints: one joint per body')


def spring_stiffness(model: mujoco.MjModel) -> np.ndarray:
    """K_s (n x n): diag(joint stiffness) + sum over fixed tendons of k_t c_t c_t^T, c_t the tendon's coefficients
    over the joints (repeated joints summed). For a model of the class the spring energy is exactly 1/2 q^T K_s q
    (joint springs rest at springref; tendon springs rest at the tendon length there, without deadband)."""
    _check_tree(model)
    n = model.njnt
    k_s = np.zeros((n, n))
    dofs = np.asarray(model.jnt_dofadr)
    k_s[dofs, dofs] += np.asarray(model.jnt_stiffness, float)
    for t in range(model.ntendon):
        first, count = model.tendon_adr[t], model.tendon_num[t]
        c = np.zeros(n)
        np.add.at(c, dofs[model.wrap_objid[first:first + count]], model.wrap_prm[first:first + count])
        k_s += model.tendon_stiffness[t] * np.outer(c, c)
    return k_s


def _jointed_path(model: mujoco.MjModel, body: int) -> list[int]:
    """The joints on the path from the world to `body` (its own joint included), root first."""
    joints = []
    while body > 0:
        if model.body_jntnum[body]:
            joints.append(int(model.body_jntadr[body]))
        body = int(model.body_parentid[body])
    return joints[::-1]


def gravity_hessian_bound_matrix(model: mujoco.MjModel) -> np.ndarray:
    """B (n x n, symmetric, entrywise >= 0) with |d^2 V_g / dq_i dq_j (q)| <= B_ij for every q.

    For hinges i (ancestor-or-equal of) j and a body b below j: d^2 p_b / dq_i dq_j = w_i x (w_j x (p_b - o_j)), so
    |m_b g . d^2 p_b| <= m_b |g| |p_b - o_j|, and |p_b - o_j| <= the path length o_j -> o_(next jointed body) -> ...
    -> p_b, each leg fixed in one rigid body (distances measured at qpos0). Second derivatives in a slide and a
    slide or a hinge below it vanish. A slide below a hinge, with mass at or below the slide and gravity nonzero,
    makes the Hessian unbounded (p_b - o_i grows with the slide): MjcfBoundError. With gravity 0 (or disabled), B = 0.
    Bodies of mass 0 contribute nothing."""
    _check_tree(model)
    n = model.njnt
    bound = np.zeros((n, n))
    gravity = float(np.linalg.norm(effective_gravity(model)))
    if gravity == 0:
        return bound
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    dofs = np.asarray(model.jnt_dofadr)
    for b in range(1, model.nbody):
        mass = float(model.body_mass[b])
        if mass == 0:
            continue
        path = _jointed_path(model, b)
        hinges_above = [j for j in path if model.jnt_type[j] == HINGE]
        for position, j in enumerate(path):
            if model.jnt_type[j] == SLIDE and any(model.jnt_type[i] == HINGE for i in path[:position]):
                raise MjcfBoundError(
                    f'{joint_name(model, j)} slides below a hinge and {body_name(model, b)} (mass {mass!r}) moves with '
                    'it under gravity: the gravity Hessian grows with the slide, no global eta bound')
        # path = slides (root side) then hinges; legs between consecutive hinge anchors, then to the COM
        anchors = [data.xanchor[j] for j in hinges_above] + [data.xipos[b]]
        legs = [float(np.linalg.norm(anchors[k + 1] - anchors[k])) for k in range(len(hinges_above))]
        for position_j, j in enumerate(hinges_above):
            reach = sum(legs[position_j:])          # >= |p_b - o_j| in every configuration
            for i in hinges_above[:position_j + 1]:
                bound[dofs[i], dofs[j]] += mass * gravity * reach
                if i != j:
                    bound[dofs[j], dofs[i]] += mass * gravity * reach
    return bound


def gravity_hessian_bound(model: mujoco.MjModel) -> float:
    """b = ||B||_2 >= ||Hess V_g(q)||_2 for every q (0 <= |H| <= B entrywise gives ||H||_2 <= || |H| ||_2 <= ||B||_2,
    Perron-Frobenius), inflated by a relative 1e-14 n for the rounding of the norm."""
    bound = gravity_hessian_bound_matrix(model)
    if not bound.any():
        return 0.0
    return float(np.linalg.norm(bound, 2)) * (1 + 1e-14 * model.njnt)


def certified_stiffness(model: mujoco.MjModel) -> np.ndarray:
    """K = K_s - b I, with Hess V(q) >= K (positive semidefinite order) for every q: the stiffness-scaled variant's
    matrix. Positive definite exactly when eta_bound(model) > 0 (up to the rounding margin)."""
    return spring_stiffness(model) - gravity_hessian_bound(model) * np.eye(model.njnt)


def eta_bound(model: mujoco.MjModel) -> float:
    """eta = lambda_min(K_s) - b - rounding margin <= lambda_min(Hess V(q)) for every q. May be <= 0 (then no
    certificate; see check_certifiable)."""
    k_s = spring_stiffness(model)
    b = gravity_hessian_bound(model)
    margin = ROUNDING_RTOL * model.njnt * (float(np.linalg.norm(k_s, 2)) + b)
    return float(np.linalg.eigvalsh(k_s)[0]) - b - margin


def check_certifiable(model: mujoco.MjModel) -> float:
    """eta_bound(model), guaranteed > 0; otherwise MjcfBoundError with lambda_min(K_s), b and eta in the message."""
    eta = eta_bound(model)
    if not eta > 0:
        b = gravity_hessian_bound(model)
        lam = float(np.linalg.eigvalsh(spring_stiffness(model))[0])
        why = 'springs too soft for the gravity load' if b > 0 else 'some motion is not held by a spring'
        raise MjcfBoundError(f'lambda_min of the spring stiffness {lam:.6g} is not above the gravity bound {b:.6g}: '
                             f'{why}; eta bound {eta:.6g}')
    return eta
