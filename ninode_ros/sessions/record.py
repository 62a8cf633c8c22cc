"""A recorded session as aligned arrays, the controller and the plant it names: what verification and analysis share.

Session pairing (`session_record`): measurements are the /joint_states messages (those the reader accepted) whose
stamp is later than every stamp before them, in order (`check_stamps`: a lockstep plant republishes an unanswered
state with the same stamp and the same values -- the first copy is kept; a repeat with other values, or a stamp set
back, is left out and reported). In lockstep mode command k answers measurement k; this is checked through the
plant's JointState.effort (state k+1 carries the force applied during step k, which must be command k bit for bit).
A recording with non-finite recorded values is refused by the metrics (AnalysisError naming the first one); every
malformed metadata value is a one-line AnalysisError, never a traceback.

The session cost J of a recording (`recorded_cost`, `SessionRecord.cost`) is computed here for `ninode analyze` and
the `ninode session` summary alike.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from ninode_ros import interface
from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.interface import (
    CONTROLLER_REPORT_TOPIC,
    CONTROLLER_STATE_TOPIC,
    CONTROLLER_STORAGE_TOPIC,
    CONTROLLER_TICK_TIME_TOPIC,
)
from ninode_ros.model import controllers
from ninode_ros.model.certificate import CertificateError, describe
from ninode_ros.model.objective import Trajectory, cost
from ninode_ros.sessions.controller_report import ControllerReportError, parse_controller_report
from ninode_ros.sessions.reader import (
    Float64Arrays,
    Float64Series,
    JointStates,
    MessageList,
    SessionFileError,
    describe_rejected,
)
from ninode_ros.text import clip
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import hidden_mode_rollout, plant_arrays, plant_eta, plant_step, plant_stiffness
from plant_sim.imperfections import NONE, delayed_rows, published_readings, saturated

MAX_CONTROLLER_STEP = 1.0      # s; a recorded controller step beyond it is malformed metadata
Q_WEIGHT = 1.0                 # the session cost J's weights (objective.cost's defaults)
R_WEIGHT = 0.1
# custom_data keys for the controller node's run settings (written by the session tool when it knows them).
KEY_CONTROLLER_MODE = 'ninode.controller_mode'
KEY_CONTROLLER_H = 'ninode.controller_h'
KEY_CONTROLLER_Z = 'ninode.controller_z'


class AnalysisError(ValueError):
    """A session that cannot be analysed as asked; the message names the file and what is missing."""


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


def one_plant_step_apart(stamp_ns, timestep: float) -> np.ndarray:
    """(M-1,) True where consecutive measurement stamps are one plant step apart (no state lost in between)."""
    return np.rint(np.diff(np.asarray(stamp_ns, np.int64)) * 1e-9 / timestep).astype(np.int64) == 1


# ------------------------------------------------------------------------------------------------ the cost J
def session_cost(q_next, v_next, forces, q_weight: float = Q_WEIGHT, r_weight: float = R_WEIGHT) -> float:
    """J = sum_k |x_{k+1}|^2_Q + |u_k|^2_R with x = (q, qdot): `objective.cost` on recorded arrays.
    q_next, v_next: (K, n) the states after each step; forces: (K, n) the force applied during each step."""

    q_next, v_next, forces = (np.asarray(a, float) for a in (q_next, v_next, forces))
    if not (q_next.shape == v_next.shape == forces.shape):
        raise AnalysisError(f'session_cost: shapes differ: q {q_next.shape}, v {v_next.shape}, u {forces.shape}')
    traj = Trajectory(q_next, v_next, forces, np.zeros((len(forces), 0)))
    return float(cost(traj, q_weight=q_weight, r_weight=r_weight))


def recorded_cost(stamp_ns, q, v, effort, timestep: float, across_gaps: bool = False) -> float:
    """J of a recorded run from its measurements (`check_stamps` rows, in order): `session_cost` over every
    measurement after the first -- the state after a step and the force the plant applied during it (its effort).

    across_gaps=False (`ninode analyze`, SessionRecord.cost): only measurements one plant step after the one before
    (a measurement that follows lost ones is left out); True (the `ninode session` summary): every recorded state
    after the first counts, lost ones or not. The two agree on a recording that lost no measurement."""
    q_next, v_next, applied = q[1:], v[1:], effort[1:]
    if not across_gaps:
        valid = one_plant_step_apart(stamp_ns, timestep)
        q_next, v_next, applied = q_next[valid], v_next[valid], applied[valid]
    return session_cost(q_next, v_next, applied)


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
    complete: bool = True       # False: the file was cut (killed recorder); its last messages may be missing
    imperfections: object = NONE   # what the plant added to its model (its report's plant_sim.imperfections)

    @property
    def transitions_valid(self) -> np.ndarray:
        """(M-1,) True where measurements k and k+1 are one plant step apart (no dropped state in between)."""
        return one_plant_step_apart(self.stamp_ns, self.chain.timestep)

    def cost(self, across_gaps: bool = False) -> float:
        """The session cost J of the recorded run (`recorded_cost`)."""
        return recorded_cost(self.stamp_ns, self.q, self.v, self.effort, self.chain.timestep, across_gaps)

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
        one to one -- checked bit for bit against the forces the plant reports it applied -- else (pairs, why not).
        A complete file may end with one unanswered measurement; a cut one with several (the recorder writes the
        messages in the order it received them, so the commands answering the last measurements of the last intact
        chunk can be in the chunk that the cut lost)."""
        if self.mode != 'lockstep':
            return 0, f'{self.path}: a {self.mode} session has no one-to-one measurement/command pairing'
        pairs = min(len(self.forces), len(self.q))
        if len(self.forces) > len(self.q) or (self.complete and len(self.q) - pairs > 1):
            return pairs, (f'{self.path}: lockstep session with {len(self.q)} distinct measurements but '
                           f'{len(self.forces)} commands: messages were lost in the recording')
        applied = self.effort[1:pairs + 1]
        delivered = delivered_forces(self.forces[:len(applied)], self.imperfections)
        mismatch = np.flatnonzero(np.any(_bits(applied) != _bits(delivered), axis=1))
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


def delivered_forces(commands, imperfections):
    """The forces the plant's actuators deliver for these commands: saturated where the plant saturates
    (plant_sim.imperfections), else the commands themselves."""
    if not imperfections.force_saturation:
        return commands
    return saturated(np.asarray(commands, float), imperfections.saturation_array(np.shape(commands)[-1]))


def relative_deviation(q, v, recorded_q, recorded_v) -> np.ndarray:
    """Per row, the largest deviation of (q, v) from the recorded values, relative to max(1, |recorded|): the
    measure PLANT_STEP_TOLERANCE bounds."""
    def worst(a, b):
        return np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)), axis=1)
    return np.maximum(worst(q, recorded_q), worst(v, recorded_v))


def plant_step_problem(record: SessionRecord, chain, imperfections=None) -> str | None:
    """Why the recorded states do not follow `chain`'s own step (plant_sim.dynamics.plant_step, MuJoCo's Euler) under
    the forces the plant reports applying -- state k+1 = plant_step(state k, effort of state k+1) for every pair of
    consecutive plant steps with finite values -- or None when they do (to PLANT_STEP_TOLERANCE, relative). A
    trajectory that fails it was not produced by that plant: fabricated, edited, or simulated on another plant.

    A plant with imperfections (its report's; plant_sim.imperfections) records readings, not states: then the run is
    rebuilt -- the true states from the initial state under the recorded efforts with the hidden mode, the readings
    from them with the seeded noise, quantisation and delay -- and compared with the recorded ones over the
    consecutive steps from sim time 0. After a gap or a reset the hidden state cannot be rebuilt: measurements after
    one are a problem too (unverifiable, so never passed as verified). `imperfections` None: the record's."""
    if chain.n != record.q.shape[1] or len(record.q) < 2:
        return None if len(record.q) < 2 else f'the plant has {chain.n} masses, the states {record.q.shape[1]}'
    imperfections = record.imperfections if imperfections is None else imperfections
    if imperfections.active:
        return _imperfect_plant_problem(record, chain, imperfections)
    with np.errstate(all='ignore'):
        q, v = (np.asarray(a) for a in plant_step(plant_arrays(chain), record.q[:-1], record.v[:-1],
                                                   record.effort[1:]))
        error = relative_deviation(q, v, record.q[1:], record.v[1:])
    finite = np.all(np.isfinite(np.hstack([record.q, record.v, record.effort])), axis=1)
    checked = record.transitions_valid & finite[:-1] & finite[1:]
    bad = np.flatnonzero(checked & ~(error <= PLANT_STEP_TOLERANCE))
    if not bad.size:
        return None
    return (f'{bad.size} recorded plant steps do not follow the dynamics of the plant {chain.content_hash()[:12]} '
            f'(first: measurement {int(bad[0]) + 1}, relative deviation {float(error[bad[0]]):.3e} > '
            f'{PLANT_STEP_TOLERANCE:g}): the states were not produced by it')


def _imperfect_plant_problem(record: SessionRecord, chain, imperfections) -> str | None:
    h_ns = chain.timestep * 1e9
    steps = np.asarray(record.stamp_ns, float) / h_ns
    run = np.flatnonzero(np.abs(steps - np.arange(len(steps))) > 1e-3)     # where stamp k is no longer k h
    count = int(run[0]) if run.size else len(steps)
    finite = np.all(np.isfinite(record.effort[1:count]), axis=1)
    if not finite.all():
        count = int(np.flatnonzero(~finite)[0]) + 1
    unchecked = (f'; {len(steps) - count} measurements from measurement {count} on cannot be checked (a gap, a reset '
                 'or a non-finite force before them: the hidden state of a plant with imperfections cannot be rebuilt '
                 'across it)') if count < len(steps) else ''
    if count < 2:
        return unchecked[2:] or None
    with np.errstate(all='ignore'):
        qs, vs = hidden_mode_rollout(plant_arrays(chain), imperfections.hidden_mode, chain.initial_positions,
                                     chain.initial_velocities, record.effort[1:count])
        q_true = np.vstack([chain.initial_positions, np.asarray(qs)])
        v_true = np.vstack([chain.initial_velocities, np.asarray(vs)])
        expected_q = published_readings(imperfections, q_true)
        expected_v = v_true[delayed_rows(count, imperfections.delay_steps)]
        error = relative_deviation(expected_q, expected_v, record.q[:count], record.v[:count])
    bad = np.flatnonzero(~(error <= PLANT_STEP_TOLERANCE))
    if not bad.size:
        return unchecked[2:] or None
    return (f'{bad.size} of the first {count} recorded measurements do not follow the plant '
            f'{chain.content_hash()[:12]} with its imperfections ({imperfections.describe()}; first: measurement '
            f'{int(bad[0])}, relative deviation {float(error[bad[0]]):.3e} > {PLANT_STEP_TOLERANCE:g}): the states '
            'were not produced by it' + unchecked)


def recorded_controller_settings(session) -> dict[str, str]:
    """The controller's mode, h and z as the recorded controller report states them (the last valid report of the
    session on interface.CONTROLLER_REPORT_TOPIC), in the custom_data keys the recorder writes on close -- so that a
    recording cut before its closing record (a killed recorder) still says how its controller ran. Empty when no
    valid report was recorded; the closing record's keys, when present, take precedence (the caller merges)."""
    series = session.topics.get(CONTROLLER_REPORT_TOPIC)
    if not isinstance(series, MessageList):
        return {}
    report, session_id = None, session.metadata.session_id
    for message in series.messages:
        try:
            candidate = parse_controller_report(getattr(message, 'data', None))
        except ControllerReportError:
            continue
        if session_id is None or candidate['session_id'] == session_id:
            report = candidate
    if report is None:
        return {}
    out = {KEY_CONTROLLER_MODE: report['mode'], KEY_CONTROLLER_H: repr(float(report['h']))}
    if report.get('z'):
        out[KEY_CONTROLLER_Z] = json.dumps(report['z'])
    return out


def _controller_settings(path, custom: dict, chain, commands: int, measurements: int, effort, delivered):
    """(mode, h, z) from the session's custom_data (AnalysisError naming a malformed value), mode inferred when
    not recorded: lockstep when there is one command per distinct measurement and state k+1 was produced by
    command k exactly (`delivered`: the commands as the actuators deliver them, delivered_forces)."""
    mode = custom.get(KEY_CONTROLLER_MODE)
    if mode is None:
        pairs = min(commands, measurements - 1)
        lockstep = commands in (measurements - 1, measurements) and pairs > 0 and \
            bool(np.all(_bits(effort[1:pairs + 1]) == _bits(delivered[:pairs])))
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
    try:
        return session.metadata.plant_chain(), 'the recorded plant description'
    except (SessionFileError, PlantDescriptionError) as e:
        if session.plant_report is not None:
            return session.plant_report.chain, 'the plant report (the recording\'s plant description is unusable)'
        raise AnalysisError(f'{session.path}: {clip(str(e), 300)}') from None


def session_record(session) -> SessionRecord:
    """Align a session's topics (see the module docstring). AnalysisError names what the session lacks.
    Messages the reader left out (Session.rejected) are not part of the record; stamps going backwards and
    republished stamps with other values are left out of the measurements and listed (see StampCheck)."""

    path = session.path
    for topic in (interface.JOINT_STATES_TOPIC, interface.COMMANDS_TOPIC):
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
    custom = dict(recorded_controller_settings(session), **session.metadata.custom_data)
    imperfections = (session.plant_report.imperfections if session.plant_report is not None
                     and session.plant_report.content_hash == chain.content_hash() else NONE)
    mode, h, z = _controller_settings(path, custom, chain, len(forces), len(first), effort,
                                      delivered_forces(forces, imperfections))
    diag = {name: session.topics.get(name) for name in (CONTROLLER_STATE_TOPIC, CONTROLLER_STORAGE_TOPIC,
                                                         CONTROLLER_TICK_TIME_TOPIC)}
    state = diag[CONTROLLER_STATE_TOPIC]
    x2 = state.data if isinstance(state, Float64Arrays) and len(state) else None
    non_finite = [problem for problem in (
        _first_non_finite('position', js.positions[first], lambda k: f'measurement {k} (t = {js.t[first][k]:.6g} s)'),
        _first_non_finite('velocity', js.velocities[first], lambda k: f'measurement {k} (t = {js.t[first][k]:.6g} s)'),
        _first_non_finite('effort', js.efforts[first], lambda k: f'measurement {k} (t = {js.t[first][k]:.6g} s)'),
        _first_non_finite('force', forces, lambda k: f'command {k}'),
        None if x2 is None else _first_non_finite('x2', x2, lambda k: f'controller state {k}')) if problem]
    log_times = [s.log_time for s in session.topics.values() if len(s)]
    all_log = np.concatenate(log_times)
    storage, tick_time = diag[CONTROLLER_STORAGE_TOPIC], diag[CONTROLLER_TICK_TIME_TOPIC]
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
        non_finite=tuple(non_finite), chain_source=chain_source, complete=session.recovery.complete,
        imperfections=imperfections)


# ------------------------------------------------------------------------------------------------ the controller
@dataclasses.dataclass(frozen=True)
class SessionController:
    """The controller file a session is checked against. hash_matches: its identity equals what the session recorded
    (the content hash; the file's sha256 where the session recorded no content hash; True when it recorded neither,
    see `recorded_identity`). plant_hash / plant_eta / plant_stiffness / certificate: the plant the file says the
    controller was certified for (controller_file.load_controller's metadata; None when the file records no plant)."""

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
    its content hash compared with the recorded one (controller_file.load_controller refuses a corrupted file)."""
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
    if not present and override is not None:
        what = 'not found' if not path.exists() else 'not a regular file'
        raise AnalysisError(f'--controller {clip(str(path))}: {what}')
    if not present:
        raise AnalysisError(f'{session.path}: controller parameter file {clip(str(path))} (named in the session) not '
                            'found; pass --controller')
    try:
        params, info = load_controller(path)      # reads the file once: its params and file_sha256 are of one text
    except ControllerFileError as e:
        raise AnalysisError(clip(str(e), 400)) from None
    recorded = meta.controller_content_hash
    if recorded is not None:
        identity, matches = 'content hash', recorded == info['content_hash']
    elif meta.controller_sha256 is not None:
        identity, matches = 'file sha256', meta.controller_sha256 == info['file_sha256']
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
    return f'{chain.content_hash()[:12]}, eta = {plant_eta(chain):.6g}'


def check_plant(session, controller: SessionController | None) -> PlantCheck:
    """Compare the plant that ran with the plant certified and the plant described (see PlantCheck); pure."""

    report = session.plant_report
    try:
        described = session.metadata.plant_chain()
    except (SessionFileError, PlantDescriptionError):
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
        lines.append(f'certificate against {check.checked_against}: holds ({describe(check.certificate)})')
    return lines


# ------------------------------------------------------------------------------------------------ per-session analysis
