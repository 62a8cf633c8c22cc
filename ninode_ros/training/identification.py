"""Identify the chain (masses, spring constants, damping) from recorded positions, velocities and forces.

The plant is integrated by MuJoCo's Euler step (`plant_sim.dynamics.plant_step`):

    v' = v + h (f_spring(q) + u - d v) / (m + h d),      q' = q + h v'

Multiplying by (m + h d) / h and using
    f_spring(q)_i = -(kl_i D_i + kn_i D_i^3) + (kl_{i+1} D_{i+1} + kn_{i+1} D_{i+1}^3)
(D = spring_stretch(q)) gives, for every mass i and every recorded transition k -> k+1, an equation that is EXACTLY
linear in the parameters theta = (m, k_linear, k_cubic, d):

    m_i (v'_i - v_i)/h + d_i v'_i + kl_i D_i + kn_i D_i^3 - kl_{i+1} D_{i+1} - kn_{i+1} D_{i+1}^3 = u_i

So the step itself is the regression model (no finite-difference approximation): with the recorded float64 states and
the force that was applied during each step, least squares recovers the parameters to round-off, provided the data
excite them (forces not all zero, springs stretched enough for the cubic terms). The fit is bounded below by 0 (all
parameters are physical magnitudes); the regression matrix's conditioning is checked and an ill-posed fit is refused
with an IdentificationError naming what is missing.

MJCF plants (plant_sim.mjcf_plant.MjcfDescription, `identify_mjcf`): the model's geometry, masses, inertias, armature,
gravity and tendon damping are known (the recorded model); the joints' stiffness K and damping D and the stiffness
k_t of every fixed tendon with a spring are identified. MuJoCo's Euler step with eulerdamp (mj_Euler; the JAX plant
plant_sim.tree.tree_step is the same step),

    (M(q) + h D) (v' - v) / h = u - c(q, v) - K q - D v - J^T (k_t s_t(q) + d_t J v),     q' = q + h v'

(J the tendons' coefficients, s_t the tendon stretch, everything at the start of the step), rearranges to

    K q + D v' + J^T k_t s_t(q) = u - c(q, v) - M(q) (v' - v) / h - J^T d_t J v

which is exactly linear in (K, D, k_t) with known right-hand side (v instead of v' when eulerdamp is disabled); M, c
and the tendon lengths are MuJoCo C's own at each recorded state (`step_terms`), so on MuJoCo data the equations hold
to round-off. The same least squares, bounds and checks as for the chain; parameters named by joint / tendon name.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.optimize import lsq_linear

from ninode_ros.text import clip
from plant_sim.chain import ChainDescription, ChainDescriptionError, PlantDescriptionError
from plant_sim.dynamics import plant_eta, spring_stretch
from plant_sim.mjcf_plant import MjcfDescription, with_parameters
from plant_sim.tree import EULER, INTEGRATORS, fixed_tendon_matrix

PARAMETER_NAMES = ('masses', 'k_linear', 'k_cubic', 'damping')
# The identified parameters of an MJCF plant and the MjModel field each one is.
MJCF_PARAMETER_NAMES = ('joint_stiffness', 'joint_damping', 'tendon_stiffness')
MJCF_FIELDS = {'joint_stiffness': 'jnt_stiffness', 'joint_damping': 'dof_damping',
               'tendon_stiffness': 'tendon_stiffness'}
# A scaled regression matrix with a smaller singular-value ratio than this cannot pin down all parameters.
MAX_CONDITION_NUMBER = 1e9
# q_{k+1} = q_k + h v_{k+1} holds to round-off on MuJoCo Euler data; a larger violation (relative to the step size)
# means the samples are not consecutive plant steps or the timestep is wrong.
KINEMATIC_TOLERANCE = 1e-6


class IdentificationError(ValueError):
    """The recorded data cannot identify the plant (wrong shapes, too little excitation, inconsistent timestep)."""


@dataclasses.dataclass(frozen=True)
class Identification:
    """Result of `identify_chain` (or `identify_mjcf`).

    chain: the identified ChainDescription (timestep as given, initial state = the first recorded sample); for an
        MJCF plant the identified MjcfDescription (the recorded model with the identified stiffness and damping).
    eta: plant_eta(chain), the certificate constant of the identified plant.
    residual_rms: RMS of the force-equation residual (N); ~1e-12 on exact MuJoCo data.
    kinematic_residual: max_k |q_{k+1} - q_k - h v_{k+1}| / max(h |v_{k+1}|) over the transitions used.
    condition_number: of the column-scaled regression matrix.
    n_transitions: how many k -> k+1 transitions entered the fit.
    relative_errors: per parameter, |identified - reference| / |reference| (elementwise; absolute error where the
        reference is 0), when a reference chain was given; else None. Keys: PARAMETER_NAMES for a chain,
        MJCF_PARAMETER_NAMES for an MJCF plant.
    fitted: for an MJCF plant the parameters that were fitted ('joint_stiffness[shoulder]', ...); () for a chain.
    """

    chain: ChainDescription
    eta: float
    residual_rms: float
    kinematic_residual: float
    condition_number: float
    n_transitions: int
    with_damping: bool
    relative_errors: dict | None = None
    fitted: tuple[str, ...] = ()

    @property
    def plant(self):
        """The identified plant (the same as `chain`: a ChainDescription or an MjcfDescription)."""
        return self.chain

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The identified kinds of parameter: PARAMETER_NAMES for a chain; for an MJCF plant the stiffnesses,
        tendon_stiffness only for a model with a tendon spring (damping counted in either case; see with_damping)."""
        if isinstance(self.chain, ChainDescription):
            return PARAMETER_NAMES
        return tuple(n for n in MJCF_PARAMETER_NAMES if n != 'tendon_stiffness' or any(
            f.startswith('tendon_stiffness[') for f in self.fitted))

    def max_relative_error(self, names=None) -> float:
        """The largest relative error over the named parameters (default: every identified one)."""
        if self.relative_errors is None:
            raise IdentificationError('no reference chain was given, so there are no relative errors')
        damping = 'damping' if isinstance(self.chain, ChainDescription) else 'joint_damping'
        names = names or [n for n in self.parameter_names if n != damping or self.with_damping]
        return float(max(np.max(self.relative_errors[n], initial=0.0) for n in names))

    def to_dict(self) -> dict:
        out = {'chain': self.chain.to_dict(), 'eta': self.eta, 'residual_rms': self.residual_rms,
               'kinematic_residual': self.kinematic_residual, 'condition_number': self.condition_number,
               'n_transitions': self.n_transitions, 'with_damping': self.with_damping}
        if self.fitted:
            out['fitted'] = list(self.fitted)
        if self.relative_errors is not None:
            out['relative_errors'] = {k: [float(x) for x in v] for k, v in self.relative_errors.items()}
        return out


def regression_matrix(positions, velocities, timestep: float, with_damping: bool = True):
    """The linear model of MuJoCo's Euler step: A (N*n, p) with A @ theta = forces.reshape(-1).

    positions, velocities: (N+1, n) consecutive plant states; row k and k+1 are joined by one step of `timestep`.
    theta = (masses, k_linear, k_cubic[, damping]), p = 3n or 4n. Row k*n + i is the equation of mass i, step k.
    """
    q = np.asarray(positions, float)
    v = np.asarray(velocities, float)
    n_steps, n = q.shape[0] - 1, q.shape[1]
    acceleration = (v[1:] - v[:-1]) / timestep                      # (N, n)
    stretch = spring_stretch(q[:-1])                                # (N, n), D_i at the start of the step
    blocks = [np.zeros((n_steps, n, n)) for _ in range(4 if with_damping else 3)]
    idx = np.arange(n)
    blocks[0][:, idx, idx] = acceleration                           # m_i a_i
    blocks[1][:, idx, idx] = stretch                                # + kl_i D_i
    blocks[2][:, idx, idx] = stretch ** 3                           # + kn_i D_i^3
    blocks[1][:, idx[:-1], idx[1:]] = -stretch[:, 1:]               # - kl_{i+1} D_{i+1}
    blocks[2][:, idx[:-1], idx[1:]] = -stretch[:, 1:] ** 3          # - kn_{i+1} D_{i+1}^3
    if with_damping:
        blocks[3][:, idx, idx] = v[1:]                              # + d_i v'_i
    return np.concatenate(blocks, axis=2).reshape(n_steps * n, -1)


def identify_chain(positions, velocities, forces, timestep: float, *, with_damping: bool = True,
                   damping=None, reference: ChainDescription | None = None,
                   valid_transitions=None) -> Identification:
    """Least-squares identification of the chain from one recorded trajectory.

    positions, velocities: (N+1, n) plant states q_k, v_k (recorded measurements, in order);
    forces: (N, n), forces[k] = the force applied during the step from state k to state k+1;
    timestep: the plant step h (s). with_damping=False fixes the damping to `damping` (default 0) instead of fitting it.
    reference: the true chain when known (e.g. the session's recorded plant description), for relative errors.
    valid_transitions: optional bool mask (N,) of the transitions to use (e.g. False across a dropped sample).
    Guarantee: on data produced by plant_step / MuJoCo Euler with the given forces, the identified parameters equal the
    true ones up to round-off whenever the check on conditioning passes.
    """
    return identify_trajectories([(positions, velocities, forces, valid_transitions)], timestep,
                                 with_damping=with_damping, damping=damping, reference=reference)


def _checked_trajectory(index: int, positions, velocities, forces, valid_transitions, timestep: float):
    where = f'trajectory {index}: ' if index else ''
    q = np.asarray(positions, float)
    v = np.asarray(velocities, float)
    u = np.asarray(forces, float)
    if q.ndim != 2 or q.shape[0] < 2:
        raise IdentificationError(f'{where}positions: expected shape (N+1, n) with N >= 1, got {q.shape}')
    n = q.shape[1]
    if v.shape != q.shape:
        raise IdentificationError(f'{where}velocities: shape {v.shape} differs from positions {q.shape}')
    if u.shape != (q.shape[0] - 1, n):
        raise IdentificationError(f'{where}forces: expected shape {(q.shape[0] - 1, n)} (one per transition), '
                                  f'got {u.shape}')
    for name, a in (('positions', q), ('velocities', v), ('forces', u)):
        if not np.all(np.isfinite(a)):
            raise IdentificationError(f'{where}{name}: contains non-finite values')
    mask = np.ones(q.shape[0] - 1, bool) if valid_transitions is None else np.asarray(valid_transitions, bool)
    if mask.shape != (q.shape[0] - 1,):
        raise IdentificationError(f'{where}valid_transitions: expected shape {(q.shape[0] - 1,)}, got {mask.shape}')
    if mask.any():
        step_size = np.abs(timestep * v[1:][mask]).max()
        kinematic = np.abs(q[1:] - q[:-1] - timestep * v[1:])[mask].max() / max(step_size, 1e-300)
    else:
        kinematic = 0.0
    if kinematic > KINEMATIC_TOLERANCE:
        raise IdentificationError(
            f'{where}the samples do not follow q_(k+1) = q_k + h v_(k+1) with h = {timestep} (relative violation '
            f'{kinematic:.3g}): wrong timestep, or samples that are not consecutive plant steps (dropped messages?)')
    return q, v, u, mask, kinematic


def identify_trajectories(trajectories, timestep: float, *, with_damping: bool = True, damping=None,
                          reference: ChainDescription | None = None) -> Identification:
    """`identify_chain` over several recordings of the same chain at once: `trajectories` is a list of
    (positions (N_i+1, n), velocities (N_i+1, n), forces (N_i, n), valid_transitions (N_i,) or None); the equations of
    all their transitions form one least-squares problem. The identified initial state is that of the first."""
    if not (np.isfinite(timestep) and timestep > 0):
        raise IdentificationError(f'timestep = {timestep!r} must be positive')
    if not trajectories:
        raise IdentificationError('no trajectories to identify from')
    checked = [_checked_trajectory(i, *t, timestep) for i, t in enumerate(trajectories)]
    n = checked[0][0].shape[1]
    if any(c[0].shape[1] != n for c in checked):
        raise IdentificationError(f'trajectories have different numbers of masses: {[c[0].shape[1] for c in checked]}')
    used = sum(int(c[3].sum()) for c in checked)
    if used < 4:
        raise IdentificationError(f'only {used} usable transitions; need at least 4')
    if not with_damping:
        fixed_d = np.zeros(n) if damping is None else np.asarray(damping, float)
        if fixed_d.shape != (n,):
            raise IdentificationError(f'damping: expected {n} values, got shape {fixed_d.shape}')
    blocks, targets = [], []
    for q, v, u, mask, _ in checked:
        a_all = regression_matrix(q, v, timestep, with_damping)
        blocks.append(a_all.reshape(q.shape[0] - 1, n, -1)[mask].reshape(-1, a_all.shape[1]))
        target = u[mask].reshape(-1)
        if not with_damping:
            target = target - (v[1:][mask] * fixed_d).reshape(-1)
        targets.append(target)
    a_full, target = np.concatenate(blocks), np.concatenate(targets)
    if not np.any(target):
        raise IdentificationError('the recorded forces are all zero: nothing sets the scale of the parameters '
                                  '(identification needs a controlled or excited session)')
    scale = np.linalg.norm(a_full, axis=0)
    names = [f'{p}[{i}]' for p in PARAMETER_NAMES[:4 if with_damping else 3] for i in range(n)]
    missing = [names[j] for j in np.flatnonzero(scale == 0)]
    if missing:
        raise IdentificationError(f'the data never excite {missing} (all regressors zero)')
    a_scaled = a_full / scale
    singular = np.linalg.svd(a_scaled, compute_uv=False)
    condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else np.inf
    if condition > MAX_CONDITION_NUMBER:
        raise IdentificationError(f'the regression is ill-conditioned (condition number {condition:.3g} > '
                                  f'{MAX_CONDITION_NUMBER:g}): the recording does not excite every parameter')
    fit = lsq_linear(a_scaled, target, bounds=(0.0, np.inf), method='bvls', tol=1e-15)
    theta = fit.x / scale
    residual = a_full @ theta - target
    values = dict(zip(PARAMETER_NAMES, theta.reshape(-1, n)))
    if not with_damping:
        values['damping'] = fixed_d
    q0, v0 = checked[0][0][0], checked[0][1][0]
    try:
        chain = ChainDescription(masses=values['masses'], k_linear=values['k_linear'], k_cubic=values['k_cubic'],
                                 damping=values['damping'], timestep=float(timestep),
                                 initial_positions=q0, initial_velocities=v0)
    except ChainDescriptionError as e:
        raise IdentificationError(f'the identified parameters are not a physical chain ({e})') from None
    errors = relative_errors(chain, reference) if reference is not None else None
    return Identification(chain=chain, eta=plant_eta(chain), residual_rms=float(np.sqrt(np.mean(residual ** 2))),
                          kinematic_residual=float(max(c[4] for c in checked)), condition_number=condition,
                          n_transitions=used, with_damping=with_damping, relative_errors=errors)


def identify_sessions(records, *, with_damping: bool = True, reference: ChainDescription | None = None
                      ) -> Identification:
    """Identify the chain from recorded sessions (sessions.record.SessionRecord, e.g. `session_record(read_session(
    path))`): every transition between consecutive plant steps, with the force the plant reports it applied
    (JointState.effort of the state the step ended in) -- so lockstep and realtime sessions both work.
    reference defaults to the first session's recorded plant description. All sessions must share one timestep.
    Sessions of an MJCF plant (all of one model) are identified by `identify_mjcf` with that model as the known part.
    A session whose plant report has imperfections that hide the plant (plant_sim.imperfections.hides_the_plant) is
    refused: its recorded states are not the plant's."""
    records = list(records)
    if not records:
        raise IdentificationError('no sessions to identify from')
    for r in records:
        if r.imperfections.hides_the_plant:
            raise IdentificationError(
                f'{r.path}: recorded on a plant with imperfections ({r.imperfections.describe()}): its states are '
                'sensor readings or include a mode the model lacks, so a fit to them would misjudge the plant and '
                'the certificate computed from it; identify from a recording without noise, quantisation, delay or '
                'hidden mode')
    if isinstance(records[0].chain, MjcfDescription):
        models = {r.chain.content_hash() for r in records}
        if len(models) != 1 or not all(isinstance(r.chain, MjcfDescription) for r in records):
            raise IdentificationError('the sessions were recorded on different plants; identify one model at a time')
        trajectories = [(r.q, r.v, r.effort[1:], r.transitions_valid) for r in records]
        return identify_mjcf(trajectories, records[0].chain, with_damping=with_damping,
                             reference=records[0].chain if reference is None else reference)
    timesteps = {r.chain.timestep for r in records}
    if len(timesteps) != 1:
        raise IdentificationError(f'sessions recorded at different timesteps {sorted(timesteps)}')
    trajectories = [(r.q, r.v, r.effort[1:], r.transitions_valid) for r in records]
    reference = records[0].chain if reference is None else reference
    return identify_trajectories(trajectories, timesteps.pop(), with_damping=with_damping, reference=reference)


def relative_errors(identified, reference) -> dict:
    """Per parameter (masses, k_linear, k_cubic, damping; for MJCF plants MJCF_PARAMETER_NAMES over every joint /
    tendon): |identified - reference| / |reference| elementwise, the absolute error where the reference value is 0."""
    if isinstance(identified, MjcfDescription) or isinstance(reference, MjcfDescription):
        return mjcf_relative_errors(identified, reference)
    if identified.n != reference.n:
        raise IdentificationError(f'identified chain has {identified.n} masses, the reference {reference.n}')
    out = {}
    for name in PARAMETER_NAMES:
        got, want = np.asarray(getattr(identified, name)), np.asarray(getattr(reference, name))
        denom = np.where(want == 0, 1.0, np.abs(want))
        out[name] = np.abs(got - want) / denom
    return out


def format_identification(result: Identification, reference=None) -> str:
    """Human-readable table: identified value (and reference, relative error) per parameter."""
    if isinstance(result.chain, MjcfDescription):
        return format_mjcf_identification(result, reference)
    lines = [f'identified chain from {result.n_transitions} transitions: residual RMS {result.residual_rms:.3g} N, '
             f'condition number {result.condition_number:.3g}, eta = {result.eta:.6g}']
    for name in PARAMETER_NAMES:
        got = getattr(result.chain, name)
        line = f'  {name:9s} ' + ' '.join(f'{x:12.6g}' for x in got)
        if name == 'damping' and not result.with_damping:
            line += '  (fixed, not fitted)'
        elif reference is not None and result.relative_errors is not None:
            line += '   reference ' + ' '.join(f'{x:10.6g}' for x in getattr(reference, name))
            line += '   rel. error ' + ' '.join(f'{x:9.2e}' for x in result.relative_errors[name])
        lines.append(line)
    return '\n'.join(lines)


# ------------------------------------------------------------------------------------------------ MJCF plants
def step_terms(model: mujoco.MjModel, positions, velocities) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What MuJoCo C computes at the start of a step from each state (q_k, v_k) (N, n): the mass matrix M(q_k)
    (N, n, n, armature included; mj_fullM), the bias force c(q_k, v_k) (N, n; qfrc_bias: Coriolis, centrifugal,
    gravity) and the tendon lengths (N, ntendon) -- mj_fwdPosition and mj_fwdVelocity at qpos = springref + q_k,
    qvel = v_k, the same computations mj_step makes from that state."""
    data = mujoco.MjData(model)
    reference = np.asarray(model.qpos_spring, float)
    count = len(positions)
    inertia = np.zeros((count, model.nv, model.nv))
    bias = np.zeros((count, model.nv))
    lengths = np.zeros((count, model.ntendon))
    for k in range(count):
        data.qpos[:] = reference + positions[k]
        data.qvel[:] = velocities[k]
        mujoco.mj_fwdPosition(model, data)
        mujoco.mj_fwdVelocity(model, data)
        mujoco.mj_fullM(model, data, inertia[k])
        bias[k] = data.qfrc_bias
        lengths[k] = data.ten_length
    return inertia, bias, lengths


def _element_name(model: mujoco.MjModel, kind, index: int) -> str:
    name = mujoco.mj_id2name(model, kind, int(index))
    return clip(name, 40, one_line=True) if name else str(index)


def mjcf_parameters(description: MjcfDescription, with_damping: bool = True) -> tuple[tuple[str, int, str], ...]:
    """The parameters identify_mjcf fits, in the regression's column order, as (kind, index, label): every joint's
    stiffness, every joint's damping (with_damping), then the stiffness of every fixed tendon that has a spring in
    the model (tendon_stiffness > 0); labels like 'joint_stiffness[shoulder]' (the index for an unnamed element)."""
    model = description.model
    joints = [_element_name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    out = [('joint_stiffness', j, f'joint_stiffness[{joints[j]}]') for j in range(model.njnt)]
    if with_damping:
        out += [('joint_damping', j, f'joint_damping[{joints[j]}]') for j in range(model.njnt)]
    out += [('tendon_stiffness', t, f'tendon_stiffness[{_element_name(model, mujoco.mjtObj.mjOBJ_TENDON, t)}]')
            for t in range(model.ntendon) if model.tendon_stiffness[t] > 0]
    return tuple(out)


def _check_identifiable_model(description) -> None:
    if not isinstance(description, MjcfDescription):
        raise IdentificationError(f'expected an MJCF plant description, got {type(description).__name__}')
    if INTEGRATORS.get(int(description.model.opt.integrator)) != EULER:
        name = mujoco.mjtIntegrator(description.model.opt.integrator).name
        raise IdentificationError(f'the model integrates with {name}: identification needs MuJoCo\'s Euler step '
                                  '(the regression is linear in the parameters only for it)')


def mjcf_regression(description: MjcfDescription, positions, velocities, forces, with_damping: bool = True,
                    damping=None) -> tuple[np.ndarray, np.ndarray]:
    """The linear model of MuJoCo's Euler step of `description`'s model (module docstring): (A (N*n, p), y (N*n,))
    with A @ theta = y for theta the true values of mjcf_parameters(description, with_damping) (in that order).

    positions, velocities: (N+1, n) consecutive plant states; forces: (N, n) the force applied during each step.
    Row k*n + i is dof i's equation for step k. Everything not in theta -- inertia, armature, gravity, tendon damping,
    the stiffness of tendons without a spring (0) -- is the model's; with_damping=False fixes the joint damping at
    `damping` (default 0) and moves it to y. Guarantee: on data from plant_sim.tree.tree_step or MuJoCo's mj_step of
    this model, A @ theta - y is round-off."""
    _check_identifiable_model(description)
    model = description.model
    q, v, u = (np.asarray(a, float) for a in (positions, velocities, forces))
    h = description.timestep
    q0, v0, v1 = q[:-1], v[:-1], v[1:]
    inertia, bias, lengths = step_terms(model, q0, v0)
    rest = np.asarray(model.tendon_lengthspring, float).reshape(model.ntendon, 2)
    stretch = lengths - np.clip(lengths, rest[:, 0], rest[:, 1])                  # beyond the deadband, signed
    coef = fixed_tendon_matrix(model)                                             # (ntendon, n)
    tendon_damping = (v0 @ coef.T) * np.asarray(model.tendon_damping)             # d_t J v  (N, ntendon)
    eulerdamp = not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    damped = v1 if eulerdamp else v0                                              # v' with eulerdamp, else v
    target = u - bias - np.einsum('kij,kj->ki', inertia, (v1 - v0) / h) - tendon_damping @ coef
    if not with_damping:
        fixed = np.zeros(model.nv) if damping is None else np.asarray(damping, float)
        if fixed.shape != (model.nv,):
            raise IdentificationError(f'damping: expected {model.nv} values, got shape {fixed.shape}')
        target = target - damped * fixed
    parameters = mjcf_parameters(description, with_damping)
    columns = np.zeros((len(q0), model.nv, len(parameters)))
    for column, (kind, index, _) in enumerate(parameters):
        if kind == 'joint_stiffness':
            columns[:, index, column] = q0[:, index]                             # K_j q_j
        elif kind == 'joint_damping':
            columns[:, index, column] = damped[:, index]                         # D_j v'_j
        else:
            columns[:, :, column] = stretch[:, index, None] * coef[index]        # J_t^T k_t s_t
    return columns.reshape(len(q0) * model.nv, -1), target.reshape(-1)


def _parameter_values(model: mujoco.MjModel, parameters) -> np.ndarray:
    return np.array([float(getattr(model, MJCF_FIELDS[kind])[index]) for kind, index, _ in parameters])


def identify_mjcf(trajectories, description: MjcfDescription, *, with_damping: bool = True, damping=None,
                  reference: MjcfDescription | None = None) -> Identification:
    """Least-squares identification of an MJCF plant's joint stiffness, joint damping and tendon-spring stiffness
    (mjcf_parameters) from recordings of it: `trajectories` is a list of (positions (N_i+1, n), velocities
    (N_i+1, n), forces (N_i, n), valid_transitions (N_i,) or None) as for identify_trajectories; `description` is
    the plant they were recorded on, whose model gives everything else (inertia, geometry, gravity, timestep).

    Returns an Identification whose plant (`chain`) is with_parameters(description, identified values) with the
    first trajectory's first state as initial state, its eta that plant's proved bound; with_damping=False fixes the
    joint damping at `damping` (default 0). reference: the true plant when known, for relative errors.
    Guarantee: on data of MuJoCo's Euler step of the model with the given forces, the identified parameters equal the
    true ones up to round-off whenever the checks pass; IdentificationError (one line, naming the parameter) for too
    few transitions, a parameter the data never excite, an ill-conditioned fit, or values that are not a
    certifiable plant."""
    _check_identifiable_model(description)
    timestep = description.timestep
    if not trajectories:
        raise IdentificationError('no trajectories to identify from')
    checked = [_checked_trajectory(i, *t, timestep) for i, t in enumerate(trajectories)]
    n = description.n
    if any(c[0].shape[1] != n for c in checked):
        raise IdentificationError(f'the model has {n} joints, the trajectories {[c[0].shape[1] for c in checked]}')
    parameters = mjcf_parameters(description, with_damping)
    labels = [label for _, _, label in parameters]
    used = sum(int(c[3].sum()) for c in checked)
    if used < 4 or used * n < len(parameters):
        raise IdentificationError(f'only {used} usable transitions for {len(parameters)} parameters; need at least '
                                  f'{max(4, -(-len(parameters) // n))}')
    blocks, targets = [], []
    for q, v, u, mask, _ in checked:
        a_all, y_all = mjcf_regression(description, q, v, u, with_damping, damping)
        blocks.append(a_all.reshape(len(mask), n, -1)[mask].reshape(-1, len(parameters)))
        targets.append(y_all.reshape(len(mask), n)[mask].reshape(-1))
    a_full, target = np.concatenate(blocks), np.concatenate(targets)
    scale = np.linalg.norm(a_full, axis=0)
    missing = [labels[j] for j in np.flatnonzero(scale == 0)]
    if missing:
        raise IdentificationError(f'the data never excite {missing} (all regressors zero: that joint or tendon never '
                                  'moved away from its spring reference)')
    a_scaled = a_full / scale
    _, singular, vt = np.linalg.svd(a_scaled, full_matrices=False)
    condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else np.inf
    if condition > MAX_CONDITION_NUMBER:
        weakest = labels[int(np.argmax(np.abs(vt[-1])))]
        raise IdentificationError(f'the regression is ill-conditioned (condition number {condition:.3g} > '
                                  f'{MAX_CONDITION_NUMBER:g}): the recording does not determine {weakest}')
    fit = lsq_linear(a_scaled, target, bounds=(0.0, np.inf), method='bvls', tol=1e-15)
    theta = fit.x / scale
    model = description.model
    values = {'joint_stiffness': np.asarray(model.jnt_stiffness, float).copy(),
              'joint_damping': (np.zeros(n) if damping is None else np.asarray(damping, float)).copy(),
              'tendon_stiffness': np.asarray(model.tendon_stiffness, float).copy()}
    for (kind, index, _), value in zip(parameters, theta):
        values[kind][index] = value
    q0, v0 = checked[0][0][0], checked[0][1][0]
    try:
        identified = with_parameters(description, joint_stiffness=values['joint_stiffness'],
                                     joint_damping=values['joint_damping'],
                                     tendon_stiffness=values['tendon_stiffness']).with_initial_state(q0, v0)
    except PlantDescriptionError as e:
        raise IdentificationError(f'the identified parameters are not a certifiable MJCF plant ({e})') from None
    residual = a_full @ _parameter_values(identified.model, parameters) - target     # of the plant returned
    errors = mjcf_relative_errors(identified, reference) if reference is not None else None
    return Identification(chain=identified, eta=float(identified.eta),
                          residual_rms=float(np.sqrt(np.mean(residual ** 2))),
                          kinematic_residual=float(max(c[4] for c in checked)), condition_number=condition,
                          n_transitions=used, with_damping=with_damping, relative_errors=errors,
                          fitted=tuple(labels))


def mjcf_relative_errors(identified: MjcfDescription, reference: MjcfDescription) -> dict:
    """Per MJCF_PARAMETER_NAMES kind, over every joint (tendon): |identified - reference| / |reference|, the absolute
    error where the reference value is 0. Both must be MJCF plants with the same joints and tendons."""
    if not (isinstance(identified, MjcfDescription) and isinstance(reference, MjcfDescription)):
        raise IdentificationError(f'cannot compare a {type(identified).__name__} with a {type(reference).__name__}')
    a, b = identified.model, reference.model
    if (a.njnt, a.ntendon) != (b.njnt, b.ntendon):
        raise IdentificationError(f'the identified model has {a.njnt} joints and {a.ntendon} tendons, the reference '
                                  f'{b.njnt} and {b.ntendon}')
    out = {}
    for kind, field in MJCF_FIELDS.items():
        got, want = np.asarray(getattr(a, field), float), np.asarray(getattr(b, field), float)
        out[kind] = np.abs(got - want) / np.where(want == 0, 1.0, np.abs(want))
    return out


def format_mjcf_identification(result: Identification, reference: MjcfDescription | None = None) -> str:
    """format_identification for an MJCF plant: per kind of parameter the identified values by joint / tendon name
    (and the reference's, the relative errors)."""
    model = result.chain.model
    lines = [f'identified MJCF plant from {result.n_transitions} transitions: residual RMS '
             f'{result.residual_rms:.3g} (generalised force), condition number {result.condition_number:.3g}, '
             f'eta = {result.eta:.6g}']
    kinds = [('joint_stiffness', mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
             ('joint_damping', mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
             ('tendon_stiffness', mujoco.mjtObj.mjOBJ_TENDON, model.ntendon)]
    for kind, obj, count in kinds:
        if not count:
            continue
        got = getattr(model, MJCF_FIELDS[kind])
        line = f'  {kind:16s} ' + ' '.join(f'{_element_name(model, obj, i)}={x:.10g}' for i, x in enumerate(got))
        if kind == 'joint_damping' and not result.with_damping:
            line += '  (fixed, not fitted)'
        elif kind == 'tendon_stiffness' and kind not in result.parameter_names:
            line += '  (no tendon spring: not fitted)'
        elif reference is not None and result.relative_errors is not None:
            line += '   reference ' + ' '.join(f'{x:.10g}' for x in getattr(reference.model, MJCF_FIELDS[kind]))
            line += '   rel. error ' + ' '.join(f'{x:9.2e}' for x in result.relative_errors[kind])
        lines.append(line)
    return '\n'.join(lines)
