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
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import lsq_linear

from plant_sim.chain import ChainDescription, ChainDescriptionError
from plant_sim.dynamics import plant_eta, spring_stretch

PARAMETER_NAMES = ('masses', 'k_linear', 'k_cubic', 'damping')
# A scaled regression matrix with a smaller singular-value ratio than this cannot pin down all parameters.
MAX_CONDITION_NUMBER = 1e9
# q_{k+1} = q_k + h v_{k+1} holds to round-off on MuJoCo Euler data; a larger violation (relative to the step size)
# means the samples are not consecutive plant steps or the timestep is wrong.
KINEMATIC_TOLERANCE = 1e-6


class IdentificationError(ValueError):
    """The recorded data cannot identify the chain (wrong shapes, too little excitation, inconsistent timestep)."""


@dataclasses.dataclass(frozen=True)
class Identification:
    """Result of `identify_chain`.

    chain: the identified ChainDescription (timestep as given, initial state = the first recorded sample).
    eta: plant_eta(chain), the certificate constant of the identified plant.
    residual_rms: RMS of the force-equation residual (N); ~1e-12 on exact MuJoCo data.
    kinematic_residual: max_k |q_{k+1} - q_k - h v_{k+1}| / max(h |v_{k+1}|) over the transitions used.
    condition_number: of the column-scaled regression matrix.
    n_transitions: how many k -> k+1 transitions entered the fit.
    relative_errors: per parameter, |identified - reference| / |reference| (elementwise; absolute error where the
        reference is 0), when a reference chain was given; else None.
    """

    chain: ChainDescription
    eta: float
    residual_rms: float
    kinematic_residual: float
    condition_number: float
    n_transitions: int
    with_damping: bool
    relative_errors: dict | None = None

    def max_relative_error(self, names=None) -> float:
        """The largest relative error over the named parameters (default: every identified one)."""
        if self.relative_errors is None:
            raise IdentificationError('no reference chain was given, so there are no relative errors')
        names = names or [n for n in PARAMETER_NAMES if n != 'damping' or self.with_damping]
        return float(max(np.max(self.relative_errors[n]) for n in names))

    def to_dict(self) -> dict:
        out = {'chain': self.chain.to_dict(), 'eta': self.eta, 'residual_rms': self.residual_rms,
               'kinematic_residual': self.kinematic_residual, 'condition_number': self.condition_number,
               'n_transitions': self.n_transitions, 'with_damping': self.with_damping}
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
    reference defaults to the first session's recorded plant description. All sessions must share one timestep."""
    records = list(records)
    if not records:
        raise IdentificationError('no sessions to identify from')
    timesteps = {r.chain.timestep for r in records}
    if len(timesteps) != 1:
        raise IdentificationError(f'sessions recorded at different timesteps {sorted(timesteps)}')
    trajectories = [(r.q, r.v, r.effort[1:], r.transitions_valid) for r in records]
    reference = records[0].chain if reference is None else reference
    return identify_trajectories(trajectories, timesteps.pop(), with_damping=with_damping, reference=reference)


def relative_errors(identified: ChainDescription, reference: ChainDescription) -> dict:
    """Per parameter (masses, k_linear, k_cubic, damping): |identified - reference| / |reference| elementwise,
    the absolute error where the reference value is 0."""
    if identified.n != reference.n:
        raise IdentificationError(f'identified chain has {identified.n} masses, the reference {reference.n}')
    out = {}
    for name in PARAMETER_NAMES:
        got, want = np.asarray(getattr(identified, name)), np.asarray(getattr(reference, name))
        denom = np.where(want == 0, 1.0, np.abs(want))
        out[name] = np.abs(got - want) / denom
    return out


def format_identification(result: Identification, reference: ChainDescription | None = None) -> str:
    """Human-readable table: identified value (and reference, relative error) per parameter."""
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
