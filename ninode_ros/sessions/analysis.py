"""`ninode analyze SESSION.mcap [...] --out DIR`: report.md, report.json and PNG plots of recorded sessions.

Per session (report.json `sessions[i]`):
* J: the session cost sum_k x_{k+1}^T Q x_{k+1} + u_k^T R u_k, x = (q, qdot), Q = I, R = 0.1 I -- the training cost
  (`objective.cost`, the one implementation) on the recorded plant states and the force the plant applied during
  each step (JointState.effort of the state the step ended in): `SessionRecord.cost` (sessions.record, which the
  `ninode session` summary uses too), over the measurements one plant step after the one before.
* q_final_ratio: |q_final| / |q_0| (`objective.q_final_ratio`).
* convergence_rate (1/s): lambda of the least-squares fit log|q(t)| = a - lambda t over the session.
* W_max_increase: the closed-loop storage W = H1 + H2 - q^T C2 (`certified_loop.lyapunov`, docs/model.md §4)
  recomputed at every measurement from the recorded plant state and the recorded controller state (H1 with the
  recorded plant description; H2, C2 from the controller loaded from the session's parameter file), and its largest
  rise above its running minimum, max_j (W_j - min_{i<=j} W_i), relative to W_0. For a certified controller the
  continuous-time W never increases, but the sampled W of the plant's integrator does not have to: MuJoCo's
  semi-implicit Euler only conserves a modified energy on the chain (docs/model.md §7.6: plant alone 1.7 % of the
  energy at r <= 1, 5 % at r = 4; closed loop 0.6 % to 3.1 %), and on an MJCF plant whose M(q) depends on the
  configuration it is not symplectic at all (the 3-link arm's sampled W rises by about 25 % of W0 with a certified
  controller, in lockstep, where the recording is the offline loop exactly). So the rise is judged against the same
  loop without the ROS transport: W_offline_rise is the rise along `closed_loop.rollout_at_controller_step` (the
  controller ticking at the session's recorded step h -- once per plant step in lockstep, every k plant steps or k
  times per plant step in a realtime session at another rate_hz -- zero-order hold, the plant's own integrator) from
  the first recorded state over the same number of plant steps, and W_tolerance = max(W_TOLERANCE,
  W_offline_rise + W_MARGIN): 5 % of W_0 at least, and otherwise what the integrator itself produces plus 2.5 % of
  W_0 for what timing in realtime may add. A larger rise under a
  certified controller means energy entered the loop from outside the guarantee (timing fault, wrong plant, a
  controller that is not the one certified). W_within_tolerance = W_max_increase <= W_tolerance. Where the offline
  loop's W is not finite (an uncertified controller that diverges), or the recorded h is not a whole multiple or
  fraction of the plant's timestep (no fixed loop to compare with), W_offline_rise is null and W_tolerance is
  W_TOLERANCE.
* timing: tick periods (differences of the controller's publish times = source timestamps) and their jitter
  histogram; measurement-to-command latency (command publish time - publish time of the measurement it answered);
  late ticks (period > LATE_FACTOR x nominal, nominal = the controller step h in realtime, the median period in
  lockstep where no schedule exists; idle ticks, before the plant's first measurement or zero-force ticks after
  its last, are counted apart); in realtime the measurement a tick used is the one
  `verify.verify_commands` matches to it; dropped messages (measurement stamp gaps, commands missing for answered
  measurements, controller diagnostics missing for computed ticks).
* command_deviation: max |recomputed - recorded command| (`verify.verify_commands`, the node's own tick function).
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
The pairing of measurements and commands is sessions.record's (`session_record`).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from ninode_ros.model import closed_loop, controllers
from ninode_ros.model.certified_loop import lyapunov
from ninode_ros.sessions.reader import SessionFileError, describe_rejected, read_session
from ninode_ros.sessions.record import (  # noqa: F401 -- session_cost: the J of recorded arrays, a metric too
    Q_WEIGHT,
    R_WEIGHT,
    AnalysisError,
    SessionController,
    SessionRecord,
    check_plant,
    load_session_controller,
    plant_step_problem,
    session_cost,
    session_record,
)
from ninode_ros.sessions.verify import ReplayError, verify_commands
from ninode_ros.text import clip, finite_json
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness

W_TOLERANCE = 0.05     # the least tolerance on W's rise, / W0
W_MARGIN = 0.025       # added to the offline loop's own rise, / W0
LATE_FACTOR = 1.5


# ------------------------------------------------------------------------------------------------ pure metrics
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
def _storage_trace(params, plant_arrays, q, v, x2):

    return jax.vmap(lambda qk, vk, xk: lyapunov(params, plant_arrays, qk, vk, xk))(q, v, x2)


def storage_trace(params, plant_arrays, q, v, x2) -> np.ndarray:
    """W_k = H1(q_k, v_k) + H2(x2_k) - q_k^T C2(x2_k) for every row (`certified_loop.lyapunov`, float64).
    q, v: (K, n) plant states; x2: (K, m) the controller state paired with each."""
    q, v, x2 = (np.asarray(a, float) for a in (q, v, x2))
    if q.shape != v.shape or q.shape[0] != x2.shape[0]:
        raise AnalysisError(f'storage_trace: q {q.shape}, v {v.shape} and x2 {x2.shape} do not pair row by row')
    return np.asarray(_storage_trace(params, plant_arrays, q, v, x2))


def offline_storage_rise(params, plant_arrays, q0, v0, n_steps: int, controller_h: float | None = None) -> float:
    """max_storage_increase of W along the sampled-data loop the nodes run, without the transport:
    `closed_loop.rollout_at_controller_step` (the controller ticking every controller_h, by default once per plant
    step, zero-order hold, the plant's own integrator) from (q0, v0, x2 = 0) over n_steps plant steps. This is the
    rise the integrator alone produces on this plant and controller from that state: a lockstep recording that
    reproduces the loop has exactly this rise. AnalysisError if the loop's W is not finite, or if controller_h is not
    a whole multiple or fraction of the plant's timestep (no fixed loop to compare with)."""
    q0, v0 = np.asarray(q0, float), np.asarray(v0, float)
    x20 = np.asarray(controllers.initial_state(params), float)
    if n_steps < 1:
        return 0.0
    controller_h = float(plant_arrays.timestep) if controller_h is None else float(controller_h)
    try:
        traj = closed_loop.rollout_at_controller_step(params, plant_arrays, q0, v0, int(n_steps), controller_h)
    except ValueError as e:
        raise AnalysisError(f'offline loop: {e}') from e
    w = storage_trace(params, plant_arrays, np.vstack([q0, traj.q]), np.vstack([v0, traj.v]),
                      np.vstack([x20, traj.x2]))
    return max_storage_increase(w)


def storage_tolerance(offline_rise: float) -> float:
    """The largest rise of W (/ W0) a session may show under a certified controller: max(W_TOLERANCE, offline_rise +
    W_MARGIN), offline_rise from `offline_storage_rise` on the same plant, controller, first state and length."""
    return max(W_TOLERANCE, float(offline_rise) + W_MARGIN)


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

    if record.non_finite:
        raise AnalysisError(f'{record.path}: {record.non_finite[0]}: the metrics need finite recorded values')
    chain = record.chain
    cost = record.cost()
    q0_norm = float(np.linalg.norm(record.q[0]))
    q_final_ratio = float(np.linalg.norm(record.q[-1]) / q0_norm) if q0_norm > 0 else None
    fit = convergence_fit(record.t, record.q)

    w = w_t = None
    w_increase = w_offline = None
    w_tolerance = W_TOLERANCE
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
        arrays = plant_arrays(chain)
        w = storage_trace(controller.params, arrays, record.q[rows], record.v[rows], x2)
        w_t = record.t[rows]
        w_increase = max_storage_increase(w)
        try:
            w_offline = offline_storage_rise(controller.params, arrays, record.q[0], record.v[0], len(rows) - 1,
                                             controller_h=record.h)
            w_tolerance = storage_tolerance(w_offline)
        except AnalysisError:       # the offline loop diverged (an uncertified controller): the least tolerance
            w_offline = None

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
        'W_max_increase': w_increase, 'W_offline_rise': w_offline,
        'W_tolerance': None if w_increase is None else w_tolerance,
        'W_within_tolerance': None if w_increase is None else bool(w_increase <= w_tolerance),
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

    return plant_eta(chain), plant_stiffness(chain)


def analyze_session(path, controller_file=None, use_controller: bool = True) -> SessionAnalysis:
    """Read, pair and analyse one session file (the controller from its metadata, or `controller_file`)."""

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
    matplotlib.use('Agg')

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
                tolerance = a.summary['W_tolerance']
                line, = ax.plot(a.w_t, a.w / a.w[0], lw=1,
                                label=f'{_label(a, j)} (max rise {a.summary["W_max_increase"]:.2%})')
                ax.axhline(1.0 + tolerance, color=line.get_color(), ls=':',
                           label=f'W0 (1 + {tolerance:.1%}): its tolerance')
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


def format_number(value, spec='.4g') -> str:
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
    ('W max rise of the offline loop / W0', 'W_offline_rise'), ('W tolerance / W0', 'W_tolerance'),
    ('W rise within tolerance', 'W_within_tolerance'), ('duration (sim s)', 'duration_s'),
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
    return clip(str(text), 300).replace('|', '\\|').replace('\n', ' ')


def report_markdown(analyses: list[SessionAnalysis], plots: list[str]) -> str:
    lines = ['# Session report', '']
    lines.append('| | ' + ' | '.join(_markdown_text(_label(a, j)) for j, a in enumerate(analyses)) + ' |')
    lines.append('|---|' + '---|' * len(analyses))
    for title, key in REPORT_ROWS:
        cells = (_markdown_text(format_number(a.summary.get(key))) for a in analyses)
        lines.append(f'| {title} | ' + ' | '.join(cells) + ' |')
    lines += ['', '## Notes', '',
              '* J is the training cost on the recorded plant states and the forces the plant applied '
              '(x = (q, qdot), Q = I, R = 0.1 I).',
              '* W = H1 + H2 - q^T C2 is recomputed from the recorded plant and controller states with the controller '
              'file. "W max rise" is max_j (W_j - min_{i<=j} W_i) / W0. For a certified controller W cannot grow in '
              'continuous time, but the plant integrator\'s sampled W can (docs/model.md §7.6). "W max rise of the '
              'offline loop" is the same rise along the loop simulated without ROS (closed_loop.rollout) from the '
              'first recorded state over as many steps; the tolerance is the larger of '
              f'{W_TOLERANCE:.0%} of W0 and that rise + {W_MARGIN:.1%} of W0. A larger rise is flagged as energy '
              'entering the loop from outside the guarantee.',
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
    document = {'w_tolerance_least': W_TOLERANCE, 'w_margin': W_MARGIN, 'late_factor': LATE_FACTOR,
                'q_weight': Q_WEIGHT, 'r_weight': R_WEIGHT,
                'sessions': [a.summary for a in analyses], 'plots': plots}
    (out / 'report.json').write_text(finite_json(document, indent=2) + '\n')
    (out / 'report.md').write_text(report_markdown(analyses, plots))
    return document
