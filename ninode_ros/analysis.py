"""`ninode analyze SESSION.mcap [...] --out DIR`: report.md, report.json and PNG plots of recorded sessions.

Per session (report.json `sessions[i]`):
* J: the session cost sum_k x_{k+1}^T Q x_{k+1} + u_k^T R u_k, x = (q, qdot), Q = I, R = 0.1 I -- the training cost
  (`closed_loop.cost`, the one implementation) on the recorded plant states and the force the plant applied during
  each step (JointState.effort of the state the step ended in).
* q_final_ratio: |q_final| / |q_0| (`closed_loop.q_final_ratio`).
* convergence_rate (1/s): lambda of the least-squares fit log|q(t)| = a - lambda t over the session.
* W_max_increase: the closed-loop storage W = H1 + H2 - q^T C2 (`certified_loop.lyapunov`, docs/model.md §4)
  recomputed at every measurement from the recorded plant state and the recorded controller state (H1 with the
  recorded plant description; H2, C2 from the controller loaded from the session's parameter file), and its largest
  rise above its running minimum, max_j (W_j - min_{i<=j} W_i), relative to W_0. For a certified controller the
  continuous-time W never increases; MuJoCo's semi-implicit Euler only conserves a modified energy, so the sampled W
  oscillates by a bounded amount (docs/model.md §7.6: plant alone 1.7 % of the energy at r <= 1, 5 % at r = 4; closed
  loop 0.6 % to 3.1 %). Hence `W_TOLERANCE` = 5 % of W_0, the bound docs/model.md §7.6 sets for MuJoCo/MJX
  trajectories; a larger rise under a certified controller means energy entered the loop from outside the guarantee
  (timing fault, wrong plant, a controller that is not the one certified).
* timing: tick periods (differences of the controller's publish times = source timestamps) and their jitter
  histogram; measurement-to-command latency (command publish time - publish time of the measurement it answered);
  late ticks (period > LATE_FACTOR x nominal, nominal = the controller step h in realtime, the median period in
  lockstep where no schedule exists; idle ticks, before the plant's first measurement or zero-force ticks after
  its last, are counted apart); in realtime the measurement a tick used is the one
  `replay.verify_commands` matches to it; dropped messages (measurement stamp gaps, commands missing for answered
  measurements, controller diagnostics missing for computed ticks).
* command_deviation: max |recomputed - recorded command| (`replay.verify_commands`, the node's own tick function).
* messages (all topics), duration_s (sim time spanned by the measurements), wall_duration_s.
* The plant that ran (`check_plant`): plant_report (content_hash, eta, n of the plant's own recorded report, null when
  none was recorded), plant_report_problem ('no plant report recorded', a malformed report, ...), plant_mismatch
  (the reported plant against the plant the controller file was certified for and against the recording's plant
  description; null when they agree), certified / certificate_failure (the certificate re-checked against the plant
  that ran: the report's eta and K, else the recorded description).
* plant_step_problem: null when every recorded plant step follows the dynamics of the plant that ran
  (`plant_step_problem`: state k+1 = plant_step(state k, applied force) to 1e-9 relative; MuJoCo agrees with
  plant_step to ~1e-15), else why not: the states were not produced by that plant.
* What the reader left out or found wrong (`session_findings`): rejected_messages (topic -> count),
  rejected_reasons, file_problems (malformed or contradictory metadata), incomplete; and from the pairing
  stamps_backwards, conflicting_republished and stamp_problems. None of them stops the analysis; the measurements
  are the consistent ones.

Session pairing (`session_record`): measurements are the /joint_states messages (those the reader accepted) whose
stamp is later than every stamp before them, in order (`check_stamps`: a lockstep plant republishes an unanswered
state with the same stamp and the same values -- the first copy is kept; a repeat with other values, or a stamp set
back, is left out and reported). In lockstep mode command k answers measurement k; this is checked through the
plant's JointState.effort (state k+1 carries the force applied during step k, which must be command k bit for bit).
A recording with non-finite recorded values is refused by the metrics (AnalysisError naming the first one); every
malformed metadata value is a one-line AnalysisError, never a traceback.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import jax
import numpy as np

Q_WEIGHT = 1.0
R_WEIGHT = 0.1
W_TOLERANCE = 0.05
LATE_FACTOR = 1.5
MAX_CONTROLLER_STEP = 1.0      # s; a recorded controller step beyond it is malformed metadata
# custom_data keys for the controller node's run settings (written by the session tool when it knows them).
KEY_CONTROLLER_MODE = 'ninode.controller_mode'
KEY_CONTROLLER_H = 'ninode.controller_h'
KEY_CONTROLLER_Z = 'ninode.controller_z'


class AnalysisError(ValueError):
    """A session that cannot be analysed as asked; the message names the file and what is missing."""


# ------------------------------------------------------------------------------------------------ pure metrics
def session_cost(q_next, v_next, forces, q_weight: float = Q_WEIGHT, r_weight: float = R_WEIGHT) -> float:
    """J = sum_k |x_{k+1}|^2_Q + |u_k|^2_R with x = (q, qdot): `closed_loop.cost` on recorded arrays.
    q_next, v_next: (K, n) the states after each step; forces: (K, n) the force applied during each step."""
    from ninode_ros.closed_loop import Trajectory, cost

    q_next, v_next, forces = (np.asarray(a, float) for a in (q_next, v_next, forces))
    if not (q_next.shape == v_next.shape == forces.shape):
        raise AnalysisError(f'session_cost: shapes differ: q {q_next.shape}, v {v_next.shape}, u {forces.shape}')
    traj = Trajectory(q_next, v_next, forces, np.zeros((len(forces), 0)))
    return float(cost(traj, q_weight=q_weight, r_weight=r_weight))


def convergence_fit(t, q) -> tuple[float, float]:
    """(rate, intercept) of the least-squares fit log|q(t)| = intercept - rate t (rate in 1/s; > 0 converges).
    Samples with q = 0 exactly (log undefined) or not finite are left out; needs two distinct times."""
    t = np.asarray(t, float)
    norm = np.linalg.norm(np.asarray(q, float), axis=-1)
    keep = np.isfinite(norm) & np.isfinite(t) & (norm > 0)
    if keep.sum() < 2 or np.ptp(t[keep]) == 0:
        raise AnalysisError('convergence_fit: needs at least two samples with q != 0 at distinct times')
    slope, intercept = np.polyfit(t[keep], np.log(norm[keep]), 1)
    return float(-slope), float(intercept)


def max_storage_increase(w) -> float:
    """max_j (W_j - min_{i<=j} W_i) / W_0: the largest rise of W above any earlier value, relative to W_0 (>= 0)."""
    w = np.asarray(w, float)
    if w.size == 0 or not np.all(np.isfinite(w)):
        raise AnalysisError('max_storage_increase: W is empty or not finite')
    if w[0] <= 0:
        raise AnalysisError(f'max_storage_increase: W_0 = {w[0]} must be positive (the loop started at rest?)')
    return float(np.max(w - np.minimum.accumulate(w)) / w[0])


@jax.jit
def _storage_trace(params, chain_arrays, q, v, x2):
    from ninode_ros.certified_loop import lyapunov

    return jax.vmap(lambda qk, vk, xk: lyapunov(params, chain_arrays, qk, vk, xk))(q, v, x2)


def storage_trace(params, chain_arrays, q, v, x2) -> np.ndarray:
    """W_k = H1(q_k, v_k) + H2(x2_k) - q_k^T C2(x2_k) for every row (`certified_loop.lyapunov`, float64).
    q, v: (K, n) plant states; x2: (K, m) the controller state paired with each."""
    q, v, x2 = (np.asarray(a, float) for a in (q, v, x2))
    if q.shape != v.shape or q.shape[0] != x2.shape[0]:
        raise AnalysisError(f'storage_trace: q {q.shape}, v {v.shape} and x2 {x2.shape} do not pair row by row')
    return np.asarray(_storage_trace(params, chain_arrays, q, v, x2))


def stamp_gaps(stamp_ns, timestep: float) -> int:
    """Measurements missing between consecutive distinct stamps: sum over gaps of round(dt / h) - 1."""
    steps = np.rint(np.diff(np.asarray(stamp_ns, np.int64)) * 1e-9 / timestep).astype(np.int64)
    return int(np.sum(np.maximum(steps - 1, 0)))


def tick_timing(publish_time_ns, nominal_period: float | None = None, late_factor: float = LATE_FACTOR) -> dict:
    """Tick periods (s) from the controller's publish times; nominal = given period or the median; late ticks =
    periods > late_factor x nominal; jitter = period - nominal."""
    periods = np.diff(np.asarray(publish_time_ns, np.int64)) * 1e-9
    if periods.size == 0:
        return {'periods': periods, 'nominal_period_s': nominal_period, 'late_ticks': 0, 'jitter_std_s': None,
                'period_p50_s': None, 'period_p99_s': None, 'period_max_s': None}
    nominal = float(np.median(periods)) if nominal_period is None else float(nominal_period)
    jitter = periods - nominal
    return {'periods': periods, 'nominal_period_s': nominal, 'late_ticks': int(np.sum(periods > late_factor * nominal)),
            'jitter_std_s': float(np.std(jitter)), 'period_p50_s': float(np.percentile(periods, 50)),
            'period_p99_s': float(np.percentile(periods, 99)), 'period_max_s': float(periods.max())}


def latest_before(times_ns, query_ns) -> np.ndarray:
    """For each query time, the index of the last entry of the sorted `times_ns` at or before it (-1 if none)."""
    return np.searchsorted(np.asarray(times_ns, np.int64), np.asarray(query_ns, np.int64), side='right') - 1


# ------------------------------------------------------------------------------------------------ session pairing
@dataclasses.dataclass(frozen=True)
class StampCheck:
    """How a topic's JointState stamps, in recording order, make measurements.

    rows: the messages that are measurements -- each the first with a stamp later than every stamp before it;
    republished: identical republications of the latest measurement (a lockstep plant resends an unanswered state);
    conflicting: messages repeating the latest measurement's stamp with other values (a forged or second plant);
    backwards: messages stamped before the latest measurement (a stamp set back: a plant reset, two plants, forgery).
    """

    rows: np.ndarray
    republished: int
    conflicting: np.ndarray
    backwards: np.ndarray


def _bits(a) -> np.ndarray:
    """float64 values as their bit patterns (NaN equals itself, -0.0 differs from 0.0: recorded bytes compared)."""
    return np.ascontiguousarray(np.asarray(a, np.float64)).view(np.uint64)


def check_stamps(stamp_ns, positions, velocities, efforts) -> StampCheck:
    """The measurements of a /joint_states series (see StampCheck); pure."""
    stamp_ns = np.asarray(stamp_ns, np.int64)
    if stamp_ns.size == 0:
        return StampCheck(np.zeros(0, np.int64), 0, np.zeros(0, np.int64), np.zeros(0, np.int64))
    latest = np.concatenate([[np.iinfo(np.int64).min], np.maximum.accumulate(stamp_ns)[:-1]])
    new = stamp_ns > latest
    rows = np.flatnonzero(new)
    repeats = np.flatnonzero(stamp_ns == latest)
    owner = rows[np.cumsum(new)[repeats] - 1]                    # the measurement each repeat repeats
    differ = np.zeros(len(repeats), bool)
    for values in (positions, velocities, efforts):
        if len(repeats):
            differ |= np.any(_bits(values[repeats]) != _bits(values[owner]), axis=1)
    return StampCheck(rows=rows, republished=int(np.sum(~differ)), conflicting=repeats[differ],
                      backwards=np.flatnonzero(stamp_ns < latest))


def _first_non_finite(what: str, values, label) -> str | None:
    """'<what> <label(row)>: <column> is nan' for the first row holding a NaN or inf, else None."""
    values = np.asarray(values, float)
    bad = ~np.isfinite(values)
    if not bad.any():
        return None
    row, column = np.argwhere(bad)[0]
    return f'{label(int(row))}: {what}[{int(column)}] is {float(values[row, column])!r}'


@dataclasses.dataclass(frozen=True)
class SessionRecord:
    """A session's closed loop as aligned arrays.

    Measurements (M rows, `check_stamps` rows in order): stamp_ns, t (s), q, v, effort (force applied during the step
    that ended in this state), measurement_publish_ns (first publication), plus every publication of every stamp
    (all_stamp_ns, all_publish_ns) for latency pairing.
    Commands (K rows, in order): forces, command_publish_ns, command_log_ns.
    Controller diagnostics (one row per computed tick): x2, storage, tick_time, state_publish_ns.
    mode: 'lockstep' or 'realtime' (from the session metadata, else inferred from the effort pairing); h: the
    controller step (s); chain: the recorded plant description (the plant report's chain when the metadata has none).
    Integrity: backwards_stamps / conflicting_republished (message indices in /joint_states, see StampCheck),
    non_finite (one line per kind of recorded value -- measurement, command, controller state -- holding NaN/inf).
    """

    path: Path
    mode: str
    h: float
    z: object
    chain: object
    stamp_ns: np.ndarray
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    effort: np.ndarray
    measurement_publish_ns: np.ndarray
    all_stamp_ns: np.ndarray
    all_publish_ns: np.ndarray
    forces: np.ndarray
    command_publish_ns: np.ndarray
    command_log_ns: np.ndarray
    x2: np.ndarray | None
    storage: np.ndarray | None
    tick_time: np.ndarray | None
    state_publish_ns: np.ndarray | None
    messages: int
    wall_duration_s: float
    duplicate_measurements: int
    metadata: object
    backwards_stamps: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    conflicting_republished: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    non_finite: tuple[str, ...] = ()
    chain_source: str = 'the recorded plant description'

    @property
    def transitions_valid(self) -> np.ndarray:
        """(M-1,) True where measurements k and k+1 are one plant step apart (no dropped state in between)."""
        return np.rint(np.diff(self.stamp_ns) * 1e-9 / self.chain.timestep).astype(np.int64) == 1

    def stamp_problems(self) -> list[str]:
        """One line per kind of stamp inconsistency (empty for a consistent recording)."""
        out = []
        if len(self.backwards_stamps):
            out.append(f'/joint_states stamps go backwards: {len(self.backwards_stamps)} messages stamped before the '
                       f'latest measurement (first: message {int(self.backwards_stamps[0])})')
        if len(self.conflicting_republished):
            out.append(f'/joint_states repeats a stamp with different values {len(self.conflicting_republished)} '
                       f'times (first: message {int(self.conflicting_republished[0])})')
        return out

    def lockstep_pairing(self) -> tuple[int, str | None]:
        """Lockstep: (the number of (measurement k, command k) pairs, None) when the commands answer the measurements
        one to one -- checked bit for bit against the forces the plant reports it applied -- else (pairs, why not)."""
        if self.mode != 'lockstep':
            return 0, f'{self.path}: a {self.mode} session has no one-to-one measurement/command pairing'
        pairs = min(len(self.forces), len(self.q))
        if len(self.forces) > len(self.q) or len(self.q) - pairs > 1:
            return pairs, (f'{self.path}: lockstep session with {len(self.q)} distinct measurements but '
                           f'{len(self.forces)} commands: messages were lost in the recording')
        applied = self.effort[1:pairs + 1]
        mismatch = np.flatnonzero(np.any(_bits(applied) != _bits(self.forces[:len(applied)]), axis=1))
        if mismatch.size:
            return pairs, (f'{self.path}: command {int(mismatch[0])} is not the force the plant applied in the '
                           'following step: the recording lost or reordered messages')
        return pairs, None

    def lockstep_pairs(self) -> int:
        """`lockstep_pairing`'s pairs; AnalysisError if the commands do not answer the measurements one to one."""
        pairs, problem = self.lockstep_pairing()
        if problem is not None:
            raise AnalysisError(problem)
        return pairs


PLANT_STEP_TOLERANCE = 1e-9    # relative; MuJoCo's step and plant_dynamics.plant_step agree to ~1e-15 per step


def plant_step_problem(record: SessionRecord, chain) -> str | None:
    """Why the recorded states do not follow `chain`'s own step (plant_sim.dynamics.plant_step, MuJoCo's Euler) under
    the forces the plant reports applying -- state k+1 = plant_step(state k, effort of state k+1) for every pair of
    consecutive plant steps with finite values -- or None when they do (to PLANT_STEP_TOLERANCE, relative). A
    trajectory that fails it was not produced by that plant: fabricated, edited, or simulated on another plant."""
    from plant_sim.dynamics import chain_arrays, plant_step
    if chain.n != record.q.shape[1] or len(record.q) < 2:
        return None if len(record.q) < 2 else f'the plant has {chain.n} masses, the states {record.q.shape[1]}'
    with np.errstate(all='ignore'):
        q, v = (np.asarray(a) for a in plant_step(chain_arrays(chain), record.q[:-1], record.v[:-1],
                                                   record.effort[1:]))
        error = np.maximum(np.max(np.abs(q - record.q[1:]) / np.maximum(1.0, np.abs(record.q[1:])), axis=1),
                           np.max(np.abs(v - record.v[1:]) / np.maximum(1.0, np.abs(record.v[1:])), axis=1))
    finite = np.all(np.isfinite(np.hstack([record.q, record.v, record.effort])), axis=1)
    checked = record.transitions_valid & finite[:-1] & finite[1:]
    bad = np.flatnonzero(checked & ~(error <= PLANT_STEP_TOLERANCE))
    if not bad.size:
        return None
    return (f'{bad.size} recorded plant steps do not follow the dynamics of the plant {chain.content_hash()[:12]} '
            f'(first: measurement {int(bad[0]) + 1}, relative deviation {float(error[bad[0]]):.3e} > '
            f'{PLANT_STEP_TOLERANCE:g}): the states were not produced by it')


def _controller_settings(path, custom: dict, chain, commands: int, measurements: int, effort, forces):
    """(mode, h, z) from the session's custom_data (AnalysisError naming a malformed value), mode inferred when
    not recorded: lockstep when there is one command per distinct measurement and state k+1 was produced by
    command k exactly."""
    from ninode_ros.session_reader import clip
    mode = custom.get(KEY_CONTROLLER_MODE)
    if mode is None:
        pairs = min(commands, measurements - 1)
        lockstep = commands in (measurements - 1, measurements) and pairs > 0 and \
            bool(np.all(_bits(effort[1:pairs + 1]) == _bits(forces[:pairs])))
        mode = 'lockstep' if lockstep else 'realtime'
    elif mode not in ('lockstep', 'realtime'):
        raise AnalysisError(f'{path}: {KEY_CONTROLLER_MODE} = {clip(mode, 40)!r}: expected lockstep or realtime')
    h = chain.timestep
    if KEY_CONTROLLER_H in custom:
        try:
            h = float(custom[KEY_CONTROLLER_H])
        except ValueError:
            h = math.nan
        if not (math.isfinite(h) and 0 < h <= MAX_CONTROLLER_STEP):
            raise AnalysisError(f'{path}: {KEY_CONTROLLER_H} = {clip(custom[KEY_CONTROLLER_H], 40)!r}: expected a '
                                f'step in (0, {MAX_CONTROLLER_STEP:g}] s')
    z = None
    if KEY_CONTROLLER_Z in custom:
        text = custom[KEY_CONTROLLER_Z]
        try:
            z = json.loads(text) if len(text) <= 100_000 else None
            z = np.asarray(z, float)
        except (ValueError, TypeError, RecursionError):
            z = None
        if z is None or z.ndim != 1 or not np.all(np.isfinite(z)):
            raise AnalysisError(f'{path}: {KEY_CONTROLLER_Z} = {clip(text, 60)!r}: expected a JSON list of finite '
                                'numbers')
    return mode, h, z


def _recorded_chain(session):
    """(chain, where it comes from): the recording's plant description, else the plant's own report."""
    from ninode_ros.session_reader import SessionFileError, clip
    from plant_sim.chain import ChainDescriptionError
    try:
        return session.metadata.plant_chain(), 'the recorded plant description'
    except (SessionFileError, ChainDescriptionError) as e:
        if session.plant_report is not None:
            return session.plant_report.chain, 'the plant report (the recording\'s plant description is unusable)'
        raise AnalysisError(f'{session.path}: {clip(str(e), 300)}') from None


def session_record(session) -> SessionRecord:
    """Align a session's topics (see the module docstring). AnalysisError names what the session lacks.
    Messages the reader left out (Session.rejected) are not part of the record; stamps going backwards and
    republished stamps with other values are left out of the measurements and listed (see StampCheck)."""
    from ninode_ros import mcap_schema as ms
    from ninode_ros.session_reader import Float64Arrays, Float64Series, JointStates, clip, describe_rejected

    path = session.path
    for topic in (ms.JOINT_STATES_TOPIC, ms.COMMANDS_TOPIC):
        if topic not in session.topics or len(session.topics[topic]) == 0:
            why = [describe_rejected(session.rejected, [topic])] + list(session.problems[:1])
            if not session.recovery.complete:
                why.append(f'the file is incomplete ({session.recovery.problem})')
            why = '; '.join(w for w in why if w)
            raise AnalysisError(clip(f'{path}: no {topic} messages recorded' + (f' ({why})' if why else ''), 800))
    js, cmd = session.joint_states, session.commands
    if not isinstance(js, JointStates) or not isinstance(cmd, Float64Arrays):
        raise AnalysisError(f'{path}: /joint_states recorded as {clip(js.type, 60)!r} and commands as '
                            f'{clip(cmd.type, 60)!r}: expected sensor_msgs/msg/JointState and '
                            'std_msgs/msg/Float64MultiArray')
    chain, chain_source = _recorded_chain(session)
    if js.positions.shape[1] != chain.n or js.velocities.shape != js.positions.shape:
        raise AnalysisError(f'{path}: /joint_states carries {js.positions.shape[1]} positions and '
                            f'{js.velocities.shape[1]} velocities for a {chain.n}-mass plant')
    if js.efforts.shape != js.positions.shape:
        raise AnalysisError(f'{path}: /joint_states carries no applied forces (effort) for the {chain.n} joints')
    stamps = check_stamps(js.stamp_ns, js.positions, js.velocities, js.efforts)
    first = stamps.rows
    consistent = np.setdiff1d(np.arange(len(js)), np.concatenate([stamps.backwards, stamps.conflicting]))
    order = consistent[np.argsort(js.publish_time[consistent], kind='stable')]
    effort, forces = js.efforts[first], cmd.forces
    if forces.shape[1] != chain.n:
        raise AnalysisError(f'{path}: commands have {forces.shape[1]} entries for a {chain.n}-mass plant')
    mode, h, z = _controller_settings(path, session.metadata.custom_data, chain, len(forces), len(first), effort,
                                      forces)
    diag = {name: session.topics.get(name) for name in ('/ninode_controller/state', '/ninode_controller/storage',
                                                         '/ninode_controller/tick_time')}
    state = diag['/ninode_controller/state']
    x2 = state.data if isinstance(state, Float64Arrays) and len(state) else None
    non_finite = [problem for problem in (
        _first_non_finite('position', js.positions[first], lambda k: f'measurement {k} (t = {js.t[first][k]:.6g} s)'),
        _first_non_finite('velocity', js.velocities[first], lambda k: f'measurement {k} (t = {js.t[first][k]:.6g} s)'),
        _first_non_finite('effort', js.efforts[first], lambda k: f'measurement {k} (t = {js.t[first][k]:.6g} s)'),
        _first_non_finite('force', forces, lambda k: f'command {k}'),
        None if x2 is None else _first_non_finite('x2', x2, lambda k: f'controller state {k}')) if problem]
    log_times = [s.log_time for s in session.topics.values() if len(s)]
    all_log = np.concatenate(log_times)
    storage, tick_time = diag['/ninode_controller/storage'], diag['/ninode_controller/tick_time']
    return SessionRecord(
        path=path, mode=mode, h=h, z=z, chain=chain, stamp_ns=js.stamp_ns[first], t=js.t[first],
        q=js.positions[first], v=js.velocities[first], effort=effort, measurement_publish_ns=js.publish_time[first],
        all_stamp_ns=js.stamp_ns[order], all_publish_ns=js.publish_time[order],
        forces=forces, command_publish_ns=cmd.publish_time, command_log_ns=cmd.log_time,
        x2=x2,
        storage=storage.data if isinstance(storage, Float64Series) else None,
        tick_time=tick_time.data if isinstance(tick_time, Float64Series) else None,
        state_publish_ns=state.publish_time if x2 is not None else None,
        messages=int(sum(len(s) for s in session.topics.values())),
        wall_duration_s=float((all_log.max() - all_log.min()) * 1e-9),
        duplicate_measurements=stamps.republished, metadata=session.metadata,
        backwards_stamps=stamps.backwards, conflicting_republished=stamps.conflicting,
        non_finite=tuple(non_finite), chain_source=chain_source)


# ------------------------------------------------------------------------------------------------ the controller
@dataclasses.dataclass(frozen=True)
class SessionController:
    """The controller file a session is checked against. hash_matches: its identity equals what the session recorded
    (the content hash; the file's sha256 where the session recorded no content hash; True when it recorded neither,
    see `recorded_identity`). plant_hash / plant_eta / plant_stiffness / certificate: the plant the file says the
    controller was certified for (param_file.load_controller's metadata; None when the file records no plant)."""

    params: object
    path: Path
    content_hash: str
    recorded_hash: str | None
    hash_matches: bool
    plant_hash: str | None = None
    plant_eta: float | None = None
    plant_stiffness: object = None
    certificate: object = None
    recorded_identity: str = 'content hash'      # 'content hash', 'file sha256' or 'nothing'

    def describe(self) -> str:
        from ninode_ros.session_reader import clip
        path = clip(str(self.path))
        if self.recorded_identity == 'nothing':
            return f'{path} (hash {self.content_hash[:12]}; the session records no controller hash)'
        if self.recorded_identity == 'file sha256':
            return (f'{path} (hash {self.content_hash[:12]}; file sha256 '
                    + ('= recorded)' if self.hash_matches else 'DIFFERS from the recorded one: not the controller '
                       'that ran)'))
        if self.hash_matches:
            return f'{path} (hash {self.content_hash[:12]} = recorded)'
        return (f'{path} (hash {self.content_hash[:12]} DIFFERS from the recorded {clip(self.recorded_hash[:12])}: '
                'not the controller that ran)')


def load_session_controller(session, override=None) -> SessionController:
    """The controller the session ran: `override` if given, else the parameter file named in the session metadata;
    its content hash compared with the recorded one (param_file.load_controller refuses a corrupted file)."""
    import hashlib

    from ninode_ros.param_file import ControllerFileError, load_controller
    from ninode_ros.session_reader import clip

    meta = session.metadata
    path = override if override is not None else meta.controller_params_file
    if path is None:
        raise AnalysisError(f'{session.path}: the session names no controller parameter file; pass --controller')
    path = Path(path)
    try:
        present = path.is_file()
    except (OSError, ValueError) as e:       # a name too long, a NUL byte: a recording can hold anything
        raise AnalysisError(f'{session.path}: controller parameter file {clip(str(path))} cannot be checked '
                            f'({clip(str(e), 100)}); pass --controller') from None
    if not present:
        raise AnalysisError(f'{session.path}: controller parameter file {clip(str(path))} (named in the session) not '
                            'found; pass --controller')
    try:
        params, info = load_controller(path)
        data = path.read_bytes()
    except ControllerFileError as e:
        raise AnalysisError(clip(str(e), 400)) from None
    except OSError as e:
        raise AnalysisError(f'{clip(str(path))}: cannot read ({e.strerror})') from None
    recorded = meta.controller_content_hash
    if recorded is not None:
        identity, matches = 'content hash', recorded == info['content_hash']
    elif meta.controller_sha256 is not None:
        identity, matches = 'file sha256', meta.controller_sha256 == hashlib.sha256(data).hexdigest()
    else:
        identity, matches = 'nothing', True
    return SessionController(params=params, path=path, content_hash=info['content_hash'], recorded_hash=recorded,
                             hash_matches=matches, plant_hash=info.get('plant_hash'), plant_eta=info.get('plant_eta'),
                             plant_stiffness=info.get('plant_stiffness'), certificate=info.get('certificate'),
                             recorded_identity=identity)


# ------------------------------------------------------------------------------------------------ the plant that ran
@dataclasses.dataclass(frozen=True)
class PlantCheck:
    """The plant that ran -- the plant's own recorded report -- against the plant the controller file was certified
    for and the plant the recording's metadata describes.

    report: the recorded PlantReport (None: see report_problem, e.g. 'no plant report recorded');
    mismatches: one line per disagreement (hash and eta named);
    certificate: the controller's certificate re-checked against the plant that ran (the report's eta and K; the
    recorded plant description when there is no report); None without a controller or for lstm;
    certificate_failure: why that certificate does not hold (None when it holds or there is none);
    running: the plant that ran as far as the recording tells (the report's chain, else the described one, or None);
    checked_against: which of the two that is."""

    report: object
    report_problem: str | None
    mismatches: tuple[str, ...]
    certificate: object
    certificate_failure: str | None
    checked_against: str | None
    running: object = None

    def summary(self) -> dict:
        """The report.json fields: plant_report (hash, eta, n), plant_report_problem, plant_mismatch."""
        report = None if self.report is None else {'content_hash': self.report.content_hash,
                                                   'eta': self.report.eta, 'n': self.report.chain.n}
        return {'plant_report': report, 'plant_report_problem': self.report_problem,
                'plant_mismatch': '; '.join(self.mismatches) or None,
                'certificate_failure': self.certificate_failure}


def _plant_text(chain) -> str:
    from plant_sim.dynamics import plant_eta
    return f'{chain.content_hash()[:12]}, eta = {plant_eta(chain):.6g}'


def check_plant(session, controller: SessionController | None) -> PlantCheck:
    """Compare the plant that ran with the plant certified and the plant described (see PlantCheck); pure."""
    from ninode_ros import controllers
    from ninode_ros.certificate import CertificateError, describe
    from ninode_ros.session_reader import SessionFileError
    from plant_sim.chain import ChainDescriptionError
    from plant_sim.dynamics import plant_eta, plant_stiffness

    report = session.plant_report
    try:
        described = session.metadata.plant_chain()
    except (SessionFileError, ChainDescriptionError):
        described = None
    mismatches = []
    if report is not None and described is not None and report.content_hash != described.content_hash():
        mismatches.append(f'the plant that ran ({_plant_text(report.chain)}) is not the plant the recording\'s '
                          f'metadata describes ({_plant_text(described)})')
    running = report.chain if report is not None else described
    checked_against = ('the plant report' if report is not None else
                       'the recorded plant description' if described is not None else None)
    certificate = failure = None
    if controller is not None and running is not None:
        if controller.plant_hash is not None and controller.plant_hash != running.content_hash():
            eta = f', eta = {controller.plant_eta:.6g}' if isinstance(controller.plant_eta, float) else ''
            mismatches.append(f'{checked_against}: the plant ({_plant_text(running)}) is not the plant the '
                              f'controller was certified for ({controller.plant_hash[:12]}{eta})')
        n = controller.params.config.n
        if n != running.n:
            failure = f'the controller is for {n} masses, {checked_against} has {running.n}'
        else:
            try:
                certificate = controllers.certificate(controller.params, plant_eta(running), plant_stiffness(running))
            except (CertificateError, ValueError) as e:
                failure = f'the certificate cannot be checked against {checked_against}: {e}'
            if certificate is not None and not certificate.holds:
                failure = f'the certificate does not hold for {checked_against}: {describe(certificate)}'
    return PlantCheck(report=report, report_problem=session.plant_report_problem, mismatches=tuple(mismatches),
                      certificate=certificate, certificate_failure=failure, checked_against=checked_against,
                      running=running)


def describe_plant(check: PlantCheck) -> list[str]:
    """Lines for a console: the plant that ran, what it was compared with, and every mismatch."""
    if check.report is not None:
        lines = [f'plant: the plant report names the chain {_plant_text(check.report.chain)}']
    else:
        lines = [f'plant: {check.report_problem}' + (f'; {check.checked_against} is used' if check.checked_against
                                                     else '')]
    if check.report is not None and check.report_problem:
        lines.append(f'plant report: {check.report_problem}')
    lines += [f'plant mismatch: {m}' for m in check.mismatches]
    if check.certificate is not None and check.certificate_failure is None:
        from ninode_ros.certificate import describe
        lines.append(f'certificate against {check.checked_against}: holds ({describe(check.certificate)})')
    return lines


# ------------------------------------------------------------------------------------------------ per-session analysis
@dataclasses.dataclass
class SessionAnalysis:
    record: SessionRecord
    summary: dict                 # the report.json entry
    w: np.ndarray | None          # W at each measurement (None without a controller state)
    w_t: np.ndarray | None
    periods: np.ndarray
    latency: np.ndarray
    fit: tuple[float, float]


def controller_states_at_measurements(record: SessionRecord, x2_initial) -> tuple[np.ndarray, np.ndarray]:
    """(rows of measurements, x2 at each): the controller state in force when each measurement was taken.
    Lockstep: x2 before answering measurement k = x2_initial for k = 0, else the state after answering k-1.
    Realtime: the last state the controller published before the measurement was published."""
    if record.x2 is None:
        raise AnalysisError(f'{record.path}: no /ninode_controller/state recorded, W cannot be recomputed')
    x2_initial = np.asarray(x2_initial, float)
    if record.x2.shape[1] != x2_initial.shape[0]:
        raise AnalysisError(f'{record.path}: /ninode_controller/state carries {record.x2.shape[1]} values, the '
                            f'controller\'s state has {x2_initial.shape[0]}')
    if record.mode == 'lockstep':
        pairs = record.lockstep_pairs()
        if len(record.x2) != len(record.forces) or np.any(np.all(record.forces == 0.0, axis=1)):
            raise AnalysisError(f'{record.path}: {len(record.x2)} controller states for {len(record.forces)} '
                                'commands (zero-force ticks or lost messages): W pairing impossible')
        rows = np.arange(min(pairs + 1, len(record.q)))
        x2 = np.vstack([x2_initial[None], record.x2[:len(rows) - 1]])
        return rows, x2
    index = latest_before(record.state_publish_ns, record.measurement_publish_ns)
    x2 = np.vstack([x2_initial[None], record.x2])[index + 1]
    return np.arange(len(record.q)), x2


def session_findings(session) -> dict:
    """The report.json fields about what the reader left out or found wrong (none of them stops the analysis)."""
    from ninode_ros.session_reader import describe_rejected
    return {'session_id': session.metadata.session_id,
            'rejected_messages': {topic: r.count for topic, r in sorted(session.rejected.items())},
            'rejected_total': session.rejected_count(),
            'rejected_reasons': describe_rejected(session.rejected),
            'file_problems': list(session.problems),
            'incomplete': None if session.recovery.complete else session.recovery.problem}


def analyze_record(record: SessionRecord, controller: SessionController | None, session=None) -> SessionAnalysis:
    """Every metric of one session (see the module docstring). Without a controller W is not computed. With the
    `session` the record came from, the summary also reports the plant check and what the reader left out.
    AnalysisError for a record holding non-finite values (every metric needs finite data; replay --verify names
    them)."""
    from ninode_ros import controllers
    from ninode_ros.replay import ReplayError, verify_commands
    from plant_sim.dynamics import chain_arrays

    if record.non_finite:
        raise AnalysisError(f'{record.path}: {record.non_finite[0]}: the metrics need finite recorded values')
    chain = record.chain
    valid = record.transitions_valid
    q_next, v_next, applied = record.q[1:][valid], record.v[1:][valid], record.effort[1:][valid]
    cost = session_cost(q_next, v_next, applied)
    q0_norm = float(np.linalg.norm(record.q[0]))
    q_final_ratio = float(np.linalg.norm(record.q[-1]) / q0_norm) if q0_norm > 0 else None
    fit = convergence_fit(record.t, record.q)

    w = w_t = None
    w_increase = None
    certified = None
    verification = None
    verification_problem = None
    plant = check_plant(session, controller) if session is not None else None
    if controller is not None:
        try:
            verification = verify_commands(record, controller.params)
        except ReplayError as e:
            verification_problem = str(e)
        if plant is not None:
            certified = bool(plant.certificate is not None and plant.certificate.holds)
        else:
            cert = controllers.certificate(controller.params, *_plant_constants(chain))
            certified = bool(cert is not None and cert.holds)
        rows, x2 = controller_states_at_measurements(record, controllers.initial_state(controller.params))
        w = storage_trace(controller.params, chain_arrays(chain), record.q[rows], record.v[rows], x2)
        w_t = record.t[rows]
        w_increase = max_storage_increase(w)

    zero = np.all(record.forces == 0.0, axis=1)
    computed = int(np.sum(~zero))
    # realtime: ticks while the plant was not running -- before its first measurement, or after its last one once
    # the controller has only zero force left (stale measurement) -- are idle ticks, counted apart from the timing
    # and zero-force statistics
    published = record.command_publish_ns
    last_computed = published[~zero].max() if computed else published[0]
    end = max(record.measurement_publish_ns[-1], last_computed)
    running = (published >= record.measurement_publish_ns[0]) & (published <= end)
    timing = tick_timing(record.command_publish_ns[running], record.h if record.mode == 'realtime' else None)
    if record.mode == 'lockstep':
        pairs = record.lockstep_pairs()
        # the publication of stamp k that the controller answered: the last one before the command went out
        answered = latest_before(record.all_publish_ns, record.command_publish_ns[:pairs])
        ok = answered >= 0
        latency = (record.command_publish_ns[:pairs][ok] - record.all_publish_ns[answered[ok]]) * 1e-9
        missing_commands = max(0, len(record.q) - 1 - len(record.forces))
    elif verification is not None:
        # realtime: the measurement each computed tick used, as found by the verification
        ok = verification.measurement_rows >= 0
        latency = (record.command_publish_ns[verification.command_rows[ok]]
                   - record.measurement_publish_ns[verification.measurement_rows[ok]]) * 1e-9
        missing_commands = 0
    else:
        # realtime without the controller: assume each tick used the newest measurement published before it
        used = latest_before(record.all_publish_ns, record.command_publish_ns)
        ok = used >= 0
        latency = (record.command_publish_ns[ok] - record.all_publish_ns[used[ok]]) * 1e-9
        missing_commands = 0
    diag_missing = 0 if record.x2 is None else max(0, computed - len(record.x2))
    dropped = stamp_gaps(record.stamp_ns, chain.timestep) + missing_commands + diag_missing
    summary = {
        'path': str(record.path), 'mode': record.mode,
        'controller': None if controller is None else str(controller.path),
        'controller_hash_matches': None if controller is None else controller.hash_matches,
        'certified': certified,
        'J': cost, 'q_final_ratio': q_final_ratio, 'convergence_rate': fit[0],
        'command_deviation': None if verification is None else verification.force_deviation,
        'commands_reproduced': None if verification is None else verification.passed(),
        'verification_failures': None if verification is None else list(verification.failures),
        'verification_problem': verification_problem,
        'zero_force_ticks': int(np.sum(zero & running)), 'idle_ticks': int(np.sum(~running)),
        'W_max_increase': w_increase, 'W_tolerance': W_TOLERANCE,
        'W_within_tolerance': None if w_increase is None else bool(w_increase <= W_TOLERANCE),
        'W0': None if w is None else float(w[0]), 'W_final': None if w is None else float(w[-1]),
        'late_ticks': timing['late_ticks'], 'dropped_messages': int(dropped), 'messages': record.messages,
        'duration_s': float(record.t[-1] - record.t[0]), 'wall_duration_s': record.wall_duration_s,
        'measurements': int(len(record.q)), 'commands': int(len(record.forces)),
        'duplicate_measurements': record.duplicate_measurements,
        'stamps_backwards': int(len(record.backwards_stamps)),
        'conflicting_republished': int(len(record.conflicting_republished)),
        'stamp_problems': record.stamp_problems(),
        'tick_period_nominal_s': timing['nominal_period_s'], 'tick_period_p50_s': timing['period_p50_s'],
        'tick_period_p99_s': timing['period_p99_s'], 'tick_period_max_s': timing['period_max_s'],
        'tick_jitter_std_s': timing['jitter_std_s'],
        'latency_p50_s': float(np.percentile(latency, 50)) if latency.size else None,
        'latency_p99_s': float(np.percentile(latency, 99)) if latency.size else None,
        'latency_max_s': float(latency.max()) if latency.size else None,
        'compute_p50_s': float(np.percentile(record.tick_time, 50)) if record.tick_time is not None
        and len(record.tick_time) else None,
        'compute_max_s': float(np.max(record.tick_time)) if record.tick_time is not None
        and len(record.tick_time) else None,
        'plant_content_hash': record.chain.content_hash(),
        'plant_source': record.chain_source,
    }
    if plant is not None:
        summary.update(plant.summary())
    summary['plant_step_problem'] = plant_step_problem(record, plant.running if plant is not None and plant.running
                                                       is not None else chain)
    if session is not None:
        summary.update(session_findings(session))
    return SessionAnalysis(record=record, summary=summary, w=w, w_t=w_t, periods=timing['periods'], latency=latency,
                           fit=fit)


def _plant_constants(chain) -> tuple:
    """(eta, stiffness matrix) of the recorded plant: what controllers.certificate checks against."""
    from plant_sim.dynamics import plant_eta, plant_stiffness

    return plant_eta(chain), plant_stiffness(chain)


def analyze_session(path, controller_file=None, use_controller: bool = True) -> SessionAnalysis:
    """Read, pair and analyse one session file (the controller from its metadata, or `controller_file`)."""
    from ninode_ros.session_reader import SessionFileError, read_session

    try:
        session = read_session(path)
    except SessionFileError as e:
        raise AnalysisError(str(e)) from None
    record = session_record(session)
    controller = load_session_controller(session, controller_file) if use_controller else None
    return analyze_record(record, controller, session)


# ------------------------------------------------------------------------------------------------ report
def _label(analysis: SessionAnalysis, index: int) -> str:
    return f'[{index}] {analysis.record.path.name}'


def write_plots(analyses: list[SessionAnalysis], out: Path) -> list[str]:
    """PNG plots of all sessions side by side (one column per session, or overlaid); returns the file names."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = []
    cols = len(analyses)
    fig, axes = plt.subplots(2, cols, figsize=(5 * cols, 6), squeeze=False, sharex='col')
    for j, a in enumerate(analyses):
        r = a.record
        for i in range(r.q.shape[1]):
            axes[0, j].plot(r.t, r.q[:, i], label=f'q{i + 1}')
            axes[1, j].plot(r.t[1:], r.effort[1:, i], label=f'u{i + 1}')
        axes[0, j].set_title(_label(a, j), fontsize=9)
        axes[0, j].set_ylabel('position (m)')
        axes[1, j].set_ylabel('applied force (N)')
        axes[1, j].set_xlabel('sim time (s)')
        axes[0, j].legend(fontsize=7)
        axes[1, j].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'positions_forces.png', dpi=90)
    plt.close(fig)
    names.append('positions_forces.png')

    fig, ax = plt.subplots(figsize=(7, 4))
    for j, a in enumerate(analyses):
        r = a.record
        line, = ax.semilogy(r.t, np.linalg.norm(r.q, axis=1), label=_label(a, j), lw=1)
        rate, intercept = a.fit
        ax.semilogy(r.t, np.exp(intercept - rate * r.t), '--', color=line.get_color(),
                    label=f'fit: rate {rate:.3g} 1/s')
    ax.set_xlabel('sim time (s)')
    ax.set_ylabel('|q| (m)')
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'convergence.png', dpi=90)
    plt.close(fig)
    names.append('convergence.png')

    if any(a.w is not None for a in analyses):
        fig, ax = plt.subplots(figsize=(7, 4))
        for j, a in enumerate(analyses):
            if a.w is not None:
                ax.plot(a.w_t, a.w / a.w[0], label=f'{_label(a, j)} (max rise {a.summary["W_max_increase"]:.2%})',
                        lw=1)
        ax.axhline(1.0 + W_TOLERANCE, color='red', ls=':', label=f'W0 (1 + {W_TOLERANCE:.0%}) tolerance')
        ax.set_xlabel('sim time (s)')
        ax.set_ylabel('W / W0')
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / 'storage.png', dpi=90)
        plt.close(fig)
        names.append('storage.png')

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for j, a in enumerate(analyses):
        if a.periods.size:
            nominal = a.summary['tick_period_nominal_s']
            axes[0].hist((a.periods - nominal) * 1e3, bins=50, histtype='step', label=_label(a, j))
        if a.latency.size:
            axes[1].hist(a.latency * 1e3, bins=50, histtype='step', label=_label(a, j))
    axes[0].set_xlabel('tick period - nominal (ms)')
    axes[0].set_ylabel('ticks')
    axes[0].set_yscale('log')
    axes[1].set_xlabel('measurement-to-command latency (ms)')
    axes[1].set_yscale('log')
    for ax in axes:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'timing.png', dpi=90)
    plt.close(fig)
    names.append('timing.png')
    return names


def _fmt(value, spec='.4g') -> str:
    if value is None:
        return '-'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, float):
        return format(value, spec)
    return str(value)


REPORT_ROWS = [  # (row title -- no "|", it would split the markdown table --, report.json key)
    ('mode', 'mode'), ('controller hash matches recording', 'controller_hash_matches'), ('certified', 'certified'),
    ('max abs(recomputed - recorded command)', 'command_deviation'),
    ('commands reproduced (<= 1e-9)', 'commands_reproduced'), ('J (Q = I, R = 0.1 I)', 'J'),
    ('norm(q_final) / norm(q_0)', 'q_final_ratio'), ('convergence rate (1/s)', 'convergence_rate'), ('W0', 'W0'),
    ('W final', 'W_final'), ('W max rise / W0', 'W_max_increase'),
    (f'W rise <= {W_TOLERANCE:.0%} of W0', 'W_within_tolerance'), ('duration (sim s)', 'duration_s'),
    ('wall duration (s)', 'wall_duration_s'), ('messages', 'messages'), ('measurements', 'measurements'),
    ('commands', 'commands'), ('dropped messages', 'dropped_messages'),
    ('skipped messages (inconsistent with the session)', 'rejected_total'),
    ('stamps going backwards', 'stamps_backwards'), ('republished stamps with other values', 'conflicting_republished'),
    ('republished measurements', 'duplicate_measurements'), ('idle ticks (plant not running)', 'idle_ticks'),
    ('zero-force ticks (plant running)', 'zero_force_ticks'),
    ('late ticks', 'late_ticks'), ('tick period p50 (s)', 'tick_period_p50_s'),
    ('tick period p99 (s)', 'tick_period_p99_s'), ('tick period max (s)', 'tick_period_max_s'),
    ('tick jitter std (s)', 'tick_jitter_std_s'), ('latency p50 (s)', 'latency_p50_s'),
    ('latency p99 (s)', 'latency_p99_s'), ('latency max (s)', 'latency_max_s'), ('compute p50 (s)', 'compute_p50_s'),
    ('compute max (s)', 'compute_max_s')]


def _markdown_text(text) -> str:
    """A recorded string in markdown: cut to a sane length, "|" escaped, on one line."""
    from ninode_ros.session_reader import clip
    return clip(str(text), 300).replace('|', '\\|').replace('\n', ' ')


def report_markdown(analyses: list[SessionAnalysis], plots: list[str]) -> str:
    lines = ['# Session report', '']
    lines.append('| | ' + ' | '.join(_markdown_text(_label(a, j)) for j, a in enumerate(analyses)) + ' |')
    lines.append('|---|' + '---|' * len(analyses))
    for title, key in REPORT_ROWS:
        lines.append(f'| {title} | ' + ' | '.join(_markdown_text(_fmt(a.summary.get(key))) for a in analyses) + ' |')
    lines += ['', '## Notes', '',
              '* J is the training cost on the recorded plant states and the forces the plant applied '
              '(x = (q, qdot), Q = I, R = 0.1 I).',
              '* W = H1 + H2 - q^T C2 is recomputed from the recorded plant and controller states with the controller '
              'file. "W max rise" is max_j (W_j - min_{i<=j} W_i) / W0. For a certified controller W cannot grow in '
              f'continuous time; MuJoCo\'s semi-implicit Euler makes the sampled W oscillate by a few % of W0 '
              f'(docs/model.md §7.5), so a rise above {W_TOLERANCE:.0%} of W0 is flagged as growth beyond integration '
              'error.',
              f'* Late tick: a tick period longer than {LATE_FACTOR} x nominal (the controller step in realtime mode, '
              'the median period in lockstep mode). Latency: controller publish time - publish time of the measurement '
              'it answered (source timestamps). Dropped: measurement stamp gaps + missing commands + missing '
              'controller diagnostics.', '']
    for j, a in enumerate(analyses):
        s = a.summary
        lines.append(f'* {_markdown_text(_label(a, j))}: {_markdown_text(s["path"])}; controller '
                     f'{_markdown_text(s["controller"] or "-")}; plant hash {s["plant_content_hash"][:12]} '
                     f'(from {s["plant_source"]})')
        if s['certified'] and s['W_within_tolerance'] is False:
            lines.append(f'  * **W grew by {s["W_max_increase"]:.2%} of W0 under a certified controller: beyond '
                         'integration error.**')
        report = s.get('plant_report')
        if report is not None:
            lines.append(f'  * plant that ran (its report): chain {report["content_hash"][:12]}, eta = '
                         f'{report["eta"]:.6g}')
        notes = [('plant report', s.get('plant_report_problem')), ('**plant mismatch**', s.get('plant_mismatch')),
                 ('**certificate**', s.get('certificate_failure')), ('skipped', s.get('rejected_reasons')),
                 ('**plant steps**', s.get('plant_step_problem')),
                 ('**incomplete file**', s.get('incomplete')), ('verification', s.get('verification_problem'))]
        notes += [('**stamps**', p) for p in s.get('stamp_problems') or []]
        notes += [('**verification failed**', p) for p in s.get('verification_failures') or []]
        notes += [('**file problem**', p) for p in s.get('file_problems') or []]
        lines += [f'  * {title}: {_markdown_text(text)}' for title, text in notes if text]
    lines.append('')
    for name in plots:
        lines.append(f'![{name}]({name})')
    return '\n'.join(lines) + '\n'


def write_report(analyses: list[SessionAnalysis], out) -> dict:
    """Write report.md, report.json and the plots into `out`; returns the JSON document."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plots = write_plots(analyses, out)
    document = {'w_tolerance': W_TOLERANCE, 'late_factor': LATE_FACTOR, 'q_weight': Q_WEIGHT, 'r_weight': R_WEIGHT,
                'sessions': [a.summary for a in analyses], 'plots': plots}
    (out / 'report.json').write_text(json.dumps(document, indent=2, allow_nan=True) + '\n')
    (out / 'report.md').write_text(report_markdown(analyses, plots))
    return document


# ------------------------------------------------------------------------------------------------ command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('sessions', nargs='+', type=Path, help='recorded sessions (.mcap)')
    parser.add_argument('--out', type=Path, required=True, help='folder for report.md, report.json and the plots')
    parser.add_argument('--controller', type=Path,
                        help='controller parameter file for W (default: the one each session names)')
    parser.add_argument('--no-storage', action='store_true', help='skip W (no controller file needed)')


def run(args) -> int:
    from ninode_ros.session_reader import one_line_warnings
    with one_line_warnings('ninode analyze'):
        return _run(args)


def _run(args) -> int:
    from ninode_ros.jax_config import configure_jax
    from ninode_ros.replay import ReplayError

    configure_jax()
    analyses = []
    for path in args.sessions:
        try:
            analyses.append(analyze_session(path, args.controller, use_controller=not args.no_storage))
        except (AnalysisError, ReplayError) as e:
            print(f'ninode analyze: {e}', file=sys.stderr)
            return 2
        except MemoryError:
            print(f'ninode analyze: {path}: not enough memory to analyse the session', file=sys.stderr)
            return 2
    try:
        document = write_report(analyses, args.out)
    except OSError as e:
        print(f'ninode analyze: --out {args.out}: cannot write the report ({e.strerror})', file=sys.stderr)
        return 2
    for s in document['sessions']:
        flags = [f'{name} = {s[key]}' for name, key in (('skipped', 'rejected_total'),
                                                        ('stamps backwards', 'stamps_backwards'),
                                                        ('conflicting republished', 'conflicting_republished'))
                 if s.get(key)]
        flags += [f'plant mismatch: {s["plant_mismatch"]}'] if s.get('plant_mismatch') else []
        flags += [f'certificate: {s["certificate_failure"]}'] if s.get('certificate_failure') else []
        flags += [f'plant steps: {s["plant_step_problem"]}'] if s.get('plant_step_problem') else []
        flags += [f'{s["plant_report_problem"]}'] if s.get('plant_report_problem') else []
        flags += ['incomplete file'] if s.get('incomplete') else []
        flags += [f'{len(s["file_problems"])} file problems'] if s.get('file_problems') else []
        print(f'{s["path"]}: J = {s["J"]:.6g}, |q_f|/|q_0| = {_fmt(s["q_final_ratio"])}, rate = '
              f'{s["convergence_rate"]:.4g} 1/s, W rise = {_fmt(s["W_max_increase"])}, late = {s["late_ticks"]}, '
              f'dropped = {s["dropped_messages"]}' + ''.join(f'; {f}' for f in flags))
    print(f'wrote {args.out / "report.md"}, {args.out / "report.json"} and {len(document["plots"])} plots')
    return 0
