"""Dynamics of a MuJoCo kinematic tree of hinge and slide joints as pure JAX functions (training's plant model).

The class (checked by plant_sim.mjcf_class): hinge and slide joints only, at most one joint per body (a body without a
joint is welded to its parent), no contacts, equality constraints, limits or frictionloss; joint springs (stiffness,
springref), joint damping, armature, fixed tendons (linear in qpos) with stiffness/springlength (deadband), damping and
armature (within one kinematic tree); gravity; integrator Euler or RK4. One joint is one dof: nq = nv = njnt, joint j
is dof j.

State: q = qpos - springref (MuJoCo's jnt_qpos_spring), v = qvel, both in MuJoCo's dof order; `force` is the
generalised force on each dof (a motor with gear 1 per joint: ctrl of the joint's motor = force on that joint).

Formulation: spatial vectors in the world frame (Featherstone), motion [omega; velocity of the body point at the
world origin], force [torque about the world origin; force]. Forward kinematics runs level by level down the tree
(all bodies of one depth at once); everything after it is vectorised over bodies with two constant 0/1 matrices that
encode the tree (which dofs move which bodies). The mass matrix is the composite-rigid-body algorithm, the bias force
recursive Newton-Euler, both as matrix products over all bodies; qacc is a Cholesky solve. A tree of slides only has a
constant M and bias force: tree_rollout then factorises M once per rollout instead of once per step.

MuJoCo's disable flags: gravity (mjDSBL_GRAVITY) and eulerdamp are honoured; the spring and damper disable flags are
not (the class has them enabled).

JAX: TreeArrays is a NamedTuple (a pytree) whose array fields are the leaves (differentiable, vmappable); its field
`structure` is a TreeStructure, registered with jax.tree_util.register_static: a pytree with no leaves whose value
(Python tuples: parents, joint types, levels, integrator) goes into the treedef, so it is never traced and a jitted
function is retraced only for a different tree structure.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from plant_sim.linear_algebra import inverse_without_pivoting, solve_positive_definite

EULER = 'euler'
RK4 = 'rk4'
INTEGRATORS = {int(mujoco.mjtIntegrator.mjINT_EULER): EULER, int(mujoco.mjtIntegrator.mjINT_RK4): RK4}


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class TreeStructure:
    """The tree's static structure (hashable; never traced). Body 0 is the world, as in MuJoCo."""

    body_parent: tuple[int, ...]            # MuJoCo's body_parentid (world: 0)
    body_dof: tuple[int, ...]               # the dof of the body's joint; -1 for a welded body and the world
    dof_body: tuple[int, ...]               # MuJoCo's dof_bodyid
    dof_is_hinge: tuple[bool, ...]          # True: hinge, False: slide
    levels: tuple[tuple[int, ...], ...]     # the bodies at depth 1, 2, ... (the world is depth 0)
    integrator: str                         # EULER or RK4
    implicit_damping: bool                  # Euler's eulerdamp (MuJoCo's default; off with mjDSBL_EULERDAMP)

    @property
    def nv(self) -> int:
        return len(self.dof_body)

    @property
    def nbody(self) -> int:
        return len(self.body_parent)


class TreeArrays(NamedTuple):
    """Everything the dynamics need from a compiled mujoco.MjModel; arrays as in MjModel (body arrays include the
    world, row 0), joint arrays indexed by dof (= joint), tendon coefficients as a dense (ntendon, nv) matrix."""

    body_pos: jax.Array             # (nbody, 3) position in the parent's frame
    body_quat: jax.Array            # (nbody, 4) orientation in the parent's frame (w, x, y, z)
    body_ipos: jax.Array            # (nbody, 3) centre of mass in the body frame
    body_iquat: jax.Array           # (nbody, 4) principal inertia frame in the body frame
    body_mass: jax.Array            # (nbody,)
    body_inertia: jax.Array         # (nbody, 3) principal moments of inertia about the centre of mass
    jnt_pos: jax.Array              # (nv, 3) joint anchor in the body frame
    jnt_axis: jax.Array             # (nv, 3) unit joint axis in the body frame
    qpos0: jax.Array                # (nv,) qpos of the model's reference configuration (joint `ref`)
    qpos_spring: jax.Array          # (nv,) springref (jnt_qpos_spring): q = qpos - qpos_spring
    jnt_stiffness: jax.Array        # (nv,)
    dof_damping: jax.Array          # (nv,)
    dof_armature: jax.Array         # (nv,)
    tendon_coef: jax.Array          # (ntendon, nv) fixed tendon length = tendon_coef @ qpos
    tendon_stiffness: jax.Array     # (ntendon,)
    tendon_lengthspring: jax.Array  # (ntendon, 2) spring rest lengths [lower, upper] (a deadband between them)
    tendon_damping: jax.Array       # (ntendon,)
    tendon_armature: jax.Array      # (ntendon,)
    gravity: jax.Array              # (3,) zero when the model disables gravity
    timestep: jax.Array             # ()
    structure: TreeStructure


class TreePoses(NamedTuple):
    """World-frame poses; each field equals the mjData field of the same name after mj_kinematics."""

    xpos: jax.Array     # (nbody, 3) body frame origins
    xmat: jax.Array     # (nbody, 3, 3) body frame orientations
    xipos: jax.Array    # (nbody, 3) centres of mass
    ximat: jax.Array    # (nbody, 3, 3) principal inertia frames
    xanchor: jax.Array  # (nv, 3) joint anchors
    xaxis: jax.Array    # (nv, 3) joint axes


# ------------------------------------------------------------------------------------------------ from the MjModel

def tree_levels(body_parent) -> tuple[tuple[int, ...], ...]:
    """Bodies grouped by depth below the world (depth 1 first); every parent is in the level before its children."""
    depth = [0] * len(body_parent)
    for body in range(1, len(body_parent)):      # MuJoCo orders bodies so that a parent precedes its children
        depth[body] = depth[body_parent[body]] + 1
    return tuple(tuple(b for b in range(1, len(body_parent)) if depth[b] == d) for d in range(1, max(depth) + 1))


def fixed_tendon_matrix(model: mujoco.MjModel) -> np.ndarray:
    """(ntendon, nv) coefficients of the fixed tendons: ten_length = matrix @ qpos (each wrap a joint and its coef)."""
    matrix = np.zeros((model.ntendon, model.nv))
    for tendon in range(model.ntendon):
        for wrap in range(model.tendon_adr[tendon], model.tendon_adr[tendon] + model.tendon_num[tendon]):
            if model.wrap_type[wrap] != mujoco.mjtWrap.mjWRAP_JOINT:
                raise ValueError(f'tendon {tendon} is not a fixed tendon (wrap {wrap} is not a joint)')
            matrix[tendon, model.jnt_dofadr[model.wrap_objid[wrap]]] += model.wrap_prm[wrap]
    return matrix


def check_tendon_armature(model: mujoco.MjModel) -> None:
    """Raise ValueError for tendon armature on a tendon whose joints lie in different kinematic trees: MuJoCo keeps
    only the inertia matrix's tree-sparse entries, so its coupling across trees is not coef^T armature coef."""
    matrix = fixed_tendon_matrix(model)
    for tendon in np.flatnonzero(model.tendon_armature):
        if len(set(model.dof_treeid[matrix[tendon] != 0])) > 1:
            raise ValueError(f'tendon {tendon} has armature and joints in more than one kinematic tree')


def tree_structure(model: mujoco.MjModel) -> TreeStructure:
    """The static structure of `model`; raises ValueError for a joint other than hinge/slide or two joints on a body,
    or an integrator other than Euler/RK4 (the rest of the class is plant_sim.mjcf_class's to check)."""
    if not np.all(np.isin(model.jnt_type, [mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE])):
        raise ValueError('only hinge and slide joints are supported')
    if np.any(model.body_jntnum > 1):
        raise ValueError('a body has more than one joint')
    if int(model.opt.integrator) not in INTEGRATORS:
        raise ValueError(f'integrator {mujoco.mjtIntegrator(model.opt.integrator).name} is not Euler or RK4')
    body_parent = tuple(int(p) for p in model.body_parentid)
    body_dof = tuple(int(model.jnt_dofadr[model.body_jntadr[b]]) if model.body_jntnum[b] else -1
                     for b in range(model.nbody))
    return TreeStructure(
        body_parent=body_parent, body_dof=body_dof, dof_body=tuple(int(b) for b in model.dof_bodyid),
        dof_is_hinge=tuple(bool(t == mujoco.mjtJoint.mjJNT_HINGE) for t in model.jnt_type),
        levels=tree_levels(body_parent), integrator=INTEGRATORS[int(model.opt.integrator)],
        implicit_damping=not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP)


def tree_arrays(model: mujoco.MjModel) -> TreeArrays:
    """The model's parameters as float64 JAX arrays plus its static structure (see TreeArrays). Enable float64 in
    JAX first (jax_enable_x64; ninode_ros.model.jax_config does), or the arrays are float32."""
    check_tendon_armature(model)
    gravity_off = model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    lengthspring = np.asarray(model.tendon_lengthspring, float).reshape(model.ntendon, 2)
    arrays = dict(
        body_pos=model.body_pos, body_quat=model.body_quat, body_ipos=model.body_ipos, body_iquat=model.body_iquat,
        body_mass=model.body_mass, body_inertia=model.body_inertia, jnt_pos=model.jnt_pos, jnt_axis=model.jnt_axis,
        qpos0=model.qpos0, qpos_spring=model.qpos_spring, jnt_stiffness=model.jnt_stiffness,
        dof_damping=model.dof_damping, dof_armature=model.dof_armature, tendon_coef=fixed_tendon_matrix(model),
        tendon_stiffness=model.tendon_stiffness, tendon_lengthspring=lengthspring,
        tendon_damping=model.tendon_damping, tendon_armature=model.tendon_armature,
        gravity=np.zeros(3) if gravity_off else model.opt.gravity, timestep=model.opt.timestep)
    return TreeArrays(**{k: jnp.asarray(np.array(a, dtype=np.float64)) for k, a in arrays.items()},
                      structure=tree_structure(model))


# ------------------------------------------------------------------------------------------------ static tree maps

def moved_by(structure: TreeStructure) -> np.ndarray:
    """(nbody - 1, nv) 0/1 matrix: entry [b - 1, j] = 1 when dof j moves body b (its body is b or an ancestor of b)."""
    matrix = np.zeros((structure.nbody - 1, structure.nv))
    for body in range(1, structure.nbody):
        ancestor = body
        while ancestor:
            if structure.body_dof[ancestor] >= 0:
                matrix[body - 1, structure.body_dof[ancestor]] = 1.0
            ancestor = structure.body_parent[ancestor]
    return matrix


def dof_supports(structure: TreeStructure) -> np.ndarray:
    """(nv, nv) bool: entry [j, i] when dof j moves the body of dof i (j is i or a dof above it); j <= i then."""
    return moved_by(structure)[np.asarray(structure.dof_body) - 1].T > 0


# ------------------------------------------------------------------------------------------------ small geometry

def quat_to_mat(quat):
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) in MuJoCo's (w, x, y, z) convention."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def axis_angle_to_mat(axis, angle):
    """Rotation matrices (..., 3, 3) by `angle` (...,) about unit `axis` (..., 3) (Rodrigues)."""
    skew = skew_matrix(axis)
    s, c = jnp.sin(angle)[..., None, None], jnp.cos(angle)[..., None, None]
    return jnp.eye(3) + s * skew + (1 - c) * skew @ skew


def rotate(mat, vec):
    """mat @ vec over leading axes: (..., 3, 3), (..., 3) -> (..., 3)."""
    return jnp.einsum('...ij,...j->...i', mat, vec)


def skew_matrix(vec):
    """[vec]x, the (..., 3, 3) matrix with [vec]x w = vec x w."""
    x, y, z = vec[..., 0], vec[..., 1], vec[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)], -2)


def cross_motion(velocity, motion):
    """Spatial cross product velocity x motion for motion vectors [omega; v] (..., 6)."""
    w, v = velocity[..., :3], velocity[..., 3:]
    w2, v2 = motion[..., :3], motion[..., 3:]
    return jnp.concatenate([jnp.cross(w, w2), jnp.cross(w, v2) + jnp.cross(v, w2)], axis=-1)


def cross_force(velocity, force):
    """Spatial cross product velocity x* force for a motion [omega; v] and a force [torque; f] (..., 6)."""
    w, v = velocity[..., :3], velocity[..., 3:]
    n, f = force[..., :3], force[..., 3:]
    return jnp.concatenate([jnp.cross(w, n) + jnp.cross(v, f), jnp.cross(w, f)], axis=-1)


# ------------------------------------------------------------------------------------------------ kinematics

def joint_displacement(tree: TreeArrays, q):
    """qpos - qpos0 (MuJoCo's joint displacement from the reference configuration), qpos = q + springref."""
    return q + tree.qpos_spring - tree.qpos0


def local_transforms(tree: TreeArrays, q):
    """Each body's pose in its parent's frame at q, (rot (nbody, 3, 3), pos (nbody, 3)): the body offset
    (body_pos, body_quat), then its joint: a hinge turns about the anchor jnt_pos by qpos - qpos0, a slide shifts along
    jnt_axis by qpos - qpos0 (MuJoCo's mj_kinematics); a welded body (and the world, row 0) only has the offset."""
    s = tree.structure
    dof = np.asarray(s.body_dof)                                                  # -1: no joint, the padding row
    displacement = jnp.concatenate([joint_displacement(tree, q), jnp.zeros(1)])[dof]
    joint_pos = jnp.concatenate([tree.jnt_pos, jnp.zeros((1, 3))])[dof]
    joint_axis = jnp.concatenate([tree.jnt_axis, jnp.array([[0.0, 0.0, 1.0]])])[dof]
    hinge = np.append(np.asarray(s.dof_is_hinge, float), 0.0)[dof]
    offset_rot = quat_to_mat(tree.body_quat)
    joint_rot = axis_angle_to_mat(joint_axis, displacement * hinge)
    joint_shift = joint_pos - rotate(joint_rot, joint_pos) + (displacement * (1.0 - hinge))[:, None] * joint_axis
    return offset_rot @ joint_rot, tree.body_pos + rotate(offset_rot, joint_shift)


def forward_kinematics(tree: TreeArrays, q) -> TreePoses:
    """World poses at q, equal (to rounding) to mjData's xpos, xmat, xipos, ximat, xanchor, xaxis after
    mj_kinematics: each body's local transform composed down the tree, one depth level at a time."""
    s = tree.structure
    local_rot, local_pos = local_transforms(tree, q)
    rot, pos = [jnp.eye(3)[None]], [jnp.zeros((1, 3))]
    for depth, level in enumerate(s.levels):
        above = (0,) if depth == 0 else s.levels[depth - 1]
        parent = np.asarray([above.index(s.body_parent[b]) for b in level])
        bodies = np.asarray(level)
        parent_rot, parent_pos = rot[-1][parent], pos[-1][parent]
        rot.append(parent_rot @ local_rot[bodies])
        pos.append(parent_pos + rotate(parent_rot, local_pos[bodies]))
    order = np.argsort(np.concatenate([[0]] + [np.asarray(level) for level in s.levels]))   # level order -> body id
    xmat, xpos = jnp.concatenate(rot)[order], jnp.concatenate(pos)[order]
    dof_body = np.asarray(s.dof_body)
    slide = 1.0 - np.asarray(s.dof_is_hinge, float)
    xaxis = rotate(xmat[dof_body], tree.jnt_axis)
    slide_shift = (slide * joint_displacement(tree, q))[:, None] * xaxis          # a slide's anchor stays behind
    xanchor = xpos[dof_body] + rotate(xmat[dof_body], tree.jnt_pos) - slide_shift
    return TreePoses(xpos=xpos, xmat=xmat, xipos=xpos + rotate(xmat, tree.body_ipos),
                     ximat=xmat @ quat_to_mat(tree.body_iquat), xanchor=xanchor, xaxis=xaxis)


def motion_subspaces(tree: TreeArrays, poses: TreePoses):
    """(nv, 6) spatial motion of each dof per unit velocity: hinge [axis; anchor x axis], slide [0; axis]."""
    hinge = np.asarray(tree.structure.dof_is_hinge, float)[:, None]
    angular = hinge * poses.xaxis
    return jnp.concatenate([angular, jnp.cross(poses.xanchor, angular) + (1 - hinge) * poses.xaxis], axis=-1)


def body_spatial_inertias(tree: TreeArrays, poses: TreePoses):
    """(nbody - 1, 6, 6) world-frame spatial inertia of each body (not the world) about the world origin:
    [[I_c - m [c]x^2, m [c]x], [-m [c]x, m 1]] with c the centre of mass and I_c the rotated inertia."""
    mass = tree.body_mass[1:, None, None]
    com = skew_matrix(poses.xipos[1:])
    rot = poses.ximat[1:]
    inertia_com = rot @ (tree.body_inertia[1:, :, None] * jnp.swapaxes(rot, -1, -2))
    top = jnp.concatenate([inertia_com - mass * com @ com, mass * com], axis=-1)
    bottom = jnp.concatenate([-mass * com, mass * jnp.broadcast_to(jnp.eye(3), com.shape)], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def tendon_armature_matrix(tree: TreeArrays):
    """(nv, nv) inertia of the tendons' armature, coef^T diag(tendon_armature) coef."""
    return tree.tendon_coef.T @ (tree.tendon_armature[:, None] * tree.tendon_coef)


# ------------------------------------------------------------------------------------------------ dynamics terms

class RigidBodyTerms(NamedTuple):
    """What the mass matrix and the bias force share at one q: dof motions and body inertias, world frame."""

    subspace: jax.Array     # (nv, 6) motion_subspaces
    inertia: jax.Array      # (nbody - 1, 6, 6) body_spatial_inertias


def rigid_body_terms(tree: TreeArrays, q) -> RigidBodyTerms:
    poses = forward_kinematics(tree, q)
    return RigidBodyTerms(motion_subspaces(tree, poses), body_spatial_inertias(tree, poses))


def composite_mass_matrix(tree: TreeArrays, terms: RigidBodyTerms):
    """M from the composite rigid body algorithm: M[j, i] = S_j . (I_subtree(i) S_i) for dof j moving i's body
    (symmetric), plus joint armature and tendon armature."""
    composite = jnp.einsum('bj,bkl->jkl', moved_by(tree.structure), terms.inertia)   # the subtree below each dof
    projected = terms.subspace @ jnp.einsum('jkl,jl->jk', composite, terms.subspace).T   # [j, i] = S_j . I_i S_i
    upper = jnp.where(dof_supports(tree.structure), projected, 0.0)
    return (upper + upper.T - jnp.diag(jnp.diag(upper)) + jnp.diag(tree.dof_armature)
            + tendon_armature_matrix(tree))


def newton_euler_bias(tree: TreeArrays, terms: RigidBodyTerms, v):
    """c(q, v) by recursive Newton-Euler with zero joint acceleration and the base accelerating at -gravity: body
    velocities and accelerations summed down the tree, body forces summed up it, projected on each dof's motion."""
    moves = moved_by(tree.structure)
    joint_velocity = terms.subspace * v[:, None]
    velocity = moves @ joint_velocity                                                  # (nbody - 1, 6)
    joint_body_velocity = velocity[np.asarray(tree.structure.dof_body) - 1]
    base = jnp.concatenate([jnp.zeros(3), -tree.gravity])
    acceleration = base + moves @ cross_motion(joint_body_velocity, joint_velocity)
    momentum = rotate(terms.inertia, velocity)
    body_force = rotate(terms.inertia, acceleration) + cross_force(velocity, momentum)
    return jnp.sum(terms.subspace * (moves.T @ body_force), axis=-1)


def mass_matrix(tree: TreeArrays, q):
    """The joint-space inertia matrix M(q) (nv, nv), equal to mujoco.mj_fullM (joint and tendon armature included)."""
    return composite_mass_matrix(tree, rigid_body_terms(tree, q))


def bias_force(tree: TreeArrays, q, v):
    """Coriolis, centrifugal and gravity generalised force c(q, v), equal to mjData.qfrc_bias."""
    return newton_euler_bias(tree, rigid_body_terms(tree, q), v)


def tendon_lengths(tree: TreeArrays, q):
    """Fixed tendon lengths (ntendon,), equal to mjData.ten_length: tendon_coef @ qpos."""
    return tree.tendon_coef @ (q + tree.qpos_spring)


def tendon_spring_stretch(tree: TreeArrays, q):
    """How far each tendon is beyond its deadband [lower, upper] of springlength (0 inside it), signed."""
    length = tendon_lengths(tree, q)
    # max(x - upper, 0) + min(x - lower, 0), not x - clip(x, lower, upper): the same values, and at a zero-width
    # deadband (lower == upper, a linear spring) the derivative at the rest length is 1 (JAX splits a tie evenly:
    # 1/2 + 1/2), where clip's is 1/4 -- a wrong Jacobian exactly at q = 0 for the linearisation.
    lower, upper = tree.tendon_lengthspring[:, 0], tree.tendon_lengthspring[:, 1]
    return jnp.maximum(length - upper, 0.0) + jnp.minimum(length - lower, 0.0)


def passive_force(tree: TreeArrays, q, v):
    """Joint springs -k q, joint damping -b v, tendon springs and tendon damping mapped by the coefficients: equal to
    mjData.qfrc_passive (springs and dampers only; the class has no fluid or gravity compensation)."""
    tendon = -tree.tendon_stiffness * tendon_spring_stretch(tree, q) - tree.tendon_damping * (tree.tendon_coef @ v)
    return -tree.jnt_stiffness * q - tree.dof_damping * v + tree.tendon_coef.T @ tendon


def raw_potential_energy(tree: TreeArrays, q):
    """MuJoCo's mjData.energy[0] at q: -sum m g . com + joint springs k q^2 / 2 + tendon springs k stretch^2 / 2."""
    poses = forward_kinematics(tree, q)
    gravity = -jnp.sum(tree.body_mass * (poses.xipos @ tree.gravity))
    springs = 0.5 * jnp.sum(tree.jnt_stiffness * q ** 2)
    tendons = 0.5 * jnp.sum(tree.tendon_stiffness * tendon_spring_stretch(tree, q) ** 2)
    return gravity + springs + tendons


def potential_energy(tree: TreeArrays, q):
    """V(q) = mjData.energy[0](q) - mjData.energy[0](0): spring and gravity potential with V(0) = 0."""
    return raw_potential_energy(tree, q) - raw_potential_energy(tree, jnp.zeros_like(q))


def kinetic_energy(tree: TreeArrays, q, v):
    """T(q, v) = v^T M(q) v / 2, equal to mjData.energy[1] (armature included)."""
    return 0.5 * v @ mass_matrix(tree, q) @ v


def tree_energy(tree: TreeArrays, q, v):
    """Total energy V(q) + T(q, v) (MuJoCo's energy[0] + energy[1] less its value at q = 0)."""
    return potential_energy(tree, q) + kinetic_energy(tree, q, v)


# ------------------------------------------------------------------------------------------------ integration

def integrator_inertia(tree: TreeArrays):
    """(nv, nv) what the integrator adds to M before solving for qacc: h diag(dof_damping) for Euler with eulerdamp
    (MuJoCo's implicit joint damping), zero for RK4 or with eulerdamp disabled."""
    implicit = tree.structure.integrator == EULER and tree.structure.implicit_damping
    return jnp.diag(tree.timestep * tree.dof_damping) if implicit else jnp.zeros((tree.structure.nv,) * 2)


def acceleration(tree: TreeArrays, q, v, force):
    """The integrator's qacc = (M + integrator_inertia)^-1 (force + qfrc_passive - qfrc_bias) (no constraints in
    the class): mjData.qacc for RK4, the eulerdamp-corrected acceleration mj_Euler advances with for Euler. The
    solve calls no LAPACK (plant_sim.linear_algebra), so a vmapped, compiled rollout cannot hang in it."""
    terms = rigid_body_terms(tree, q)
    inertia = composite_mass_matrix(tree, terms) + integrator_inertia(tree)
    total = force + passive_force(tree, q, v) - newton_euler_bias(tree, terms, v)
    return solve_positive_definite(inertia, total)


def has_constant_inertia(structure: TreeStructure) -> bool:
    """True when no joint is a hinge: nothing rotates, so M and the bias force (gravity only) are constant."""
    return not any(structure.dof_is_hinge)


def constant_inertia_acceleration(tree: TreeArrays):
    """For a tree of slides only (has_constant_inertia): the function (q, v, force) -> acceleration(tree, q, v,
    force) with (M + integrator_inertia)^-1 and the bias force evaluated once, here: each step is a matmul."""
    zero = jnp.zeros(tree.structure.nv)
    inverse = inverse_without_pivoting(mass_matrix(tree, zero) + integrator_inertia(tree))
    bias = bias_force(tree, zero, zero)

    def accelerate(q, v, force):
        return inverse @ (force + passive_force(tree, q, v) - bias)

    return accelerate


def euler_update(accelerate, h, q, v, force):
    """MuJoCo's mj_Euler given the integrator's acceleration: v' = v + h a(q, v, force), then q' = q + h v'."""
    v_next = v + h * accelerate(q, v, force)
    return q + h * v_next, v_next


def rk4_update(accelerate, h, q, v, force):
    """MuJoCo's mj_RungeKutta(m, d, 4): classic 4th-order Runge-Kutta on (qpos, qvel) with the force held over the
    step and every term explicit; the weighted stage velocities advance q, the weighted accelerations v."""
    a1 = accelerate(q, v, force)
    v2 = v + 0.5 * h * a1
    a2 = accelerate(q + 0.5 * h * v, v2, force)
    v3 = v + 0.5 * h * a2
    a3 = accelerate(q + 0.5 * h * v2, v3, force)
    v4 = v + h * a3
    a4 = accelerate(q + h * v3, v4, force)
    q_next = q + h * (v / 6 + v2 / 3 + v3 / 3 + v4 / 6)
    v_next = v + h * (a1 / 6 + a2 / 3 + a3 / 3 + a4 / 6)
    return q_next, v_next


def integrator_update(structure: TreeStructure):
    return euler_update if structure.integrator == EULER else rk4_update


def tree_step(tree: TreeArrays, q, v, force):
    """One mj_step of the model's integrator (Euler with eulerdamp, or RK4) from (q, v) under the generalised force
    `force` (= data.ctrl of the joints' motors): returns (q', v'), equal to MuJoCo's to rounding."""
    def accelerate(q, v, force):
        return acceleration(tree, q, v, force)

    return integrator_update(tree.structure)(accelerate, tree.timestep, q, v, force)


def tree_rollout(tree: TreeArrays, q0, v0, forces):
    """States after each force of `forces` (N, nv) under tree_step; returns (q, v), each (N, nv). A jax.lax.scan;
    each step is rematerialised in reverse mode (jax.checkpoint), so a gradient needs O(N nv) memory. A tree of
    slides only factorises its constant M once for the whole rollout (constant_inertia_acceleration)."""
    if has_constant_inertia(tree.structure):
        accelerate = constant_inertia_acceleration(tree)
    else:
        def accelerate(q, v, force):
            return acceleration(tree, q, v, force)
    update = integrator_update(tree.structure)

    @jax.checkpoint
    def body(carry, force):
        q, v = update(accelerate, tree.timestep, *carry, force)
        return (q, v), (q, v)

    _, (qs, vs) = jax.lax.scan(body, (q0, v0), forces)
    return qs, vs
