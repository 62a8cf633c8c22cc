"""Offline verification of a recorded session (`ninode replay SESSION.mcap --verify`, no ROS graph).

The controller named in the session's metadata (or `--controller FILE`) is loaded, its content hash checked against
the recorded one, and it is fed the recorded measurements in order through
the very function the controller node calls (see `verify_commands`). The maximum deviation of its forces from the
recorded commands is printed, then one `FAIL:` line per reason the recording does not verify, or `OK`. A
recording verifies only if nothing in it escapes the check: every recorded value finite; at least one tick compared;
lockstep: every measurement answered by its command, no measurement missing, the plant's applied forces equal to the
commands; realtime: every non-zero command recomputed from a recorded controller state, every applied force a
recorded command; every recorded plant step following the dynamics of the plant that ran
(`record.plant_step_problem`: a trajectory edited, fabricated or simulated on another plant does not); stamps
never going back and a republished stamp never carrying other values; no message skipped as inconsistent with the
session; the file complete (or `--allow-incomplete`) and its metadata consistent; the controller file the recorded
one; and its certificate holding for the plant that ran (the plant's recorded report, `record.check_plant`; a
plant different from the one certified is reported). Exit status: 0 verified, 1 not
verified, 2 verification impossible (unreadable file, no controller, no plant).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ninode_ros import interface
from ninode_ros.interface import CONTROLLER_STATE_TOPIC, JOINT_STATES_TOPIC
from ninode_ros.model import controllers
from ninode_ros.sessions.reader import NO_PLANT_REPORT, describe_rejected
from ninode_ros.sessions.record import plant_step_problem

VERIFY_TOLERANCE = 1e-9
MAX_TOLERANCE = 1.0          # N: a larger tolerance would verify anything


class ReplayError(ValueError):
    """A session that cannot be replayed or verified as asked; the message names the file and the problem."""


def checked_number(name: str, value, low: float, high: float, low_open: bool = False) -> float:
    """`value` as a float if it is finite and in [low, high] ((low, high] with low_open), else ReplayError naming
    the option: a NaN, an inf or an absurd value never reaches a sleep or a comparison."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ReplayError(f'{name} {value!r}: not a number') from None
    if not (math.isfinite(number) and low <= number <= high) or (low_open and number == low):
        interval = f'({low:g}, {high:g}]' if low_open else f'[{low:g}, {high:g}]'
        raise ReplayError(f'{name} {value!r}: must be a finite number in {interval}')
    return number


MAX_CANDIDATES = 200     # realtime: most measurements tried per tick (a held measurement is at most this old)
CANDIDATES_PER_TICK = 4  # realtime: candidate evaluations allowed on average per tick before the search gives up


def node_tick(params, h, z):
    """(compiled tick, x2_initial): the controller node's own tick (controllers.compile_tick)."""
    return controllers.compile_tick(params, h, z)


@dataclasses.dataclass(frozen=True)
class Verification:
    """force_deviation: max |recomputed force - recorded command| over the compared ticks (inf if none compared or
    any value involved is not finite); state_deviation: the same for x2 against /ninode_controller/state (None if not
    recorded); first_bad_tick: the first tick above the tolerance; failures: every other reason the recording does
    not verify, one line each (non-finite values naming their tick, pairing, missing or unverified messages, stamps
    going back, ...) -- independent of the tolerance."""

    mode: str
    ticks: int
    force_deviation: float
    state_deviation: float | None
    first_bad_tick: int | None
    note: str = ''
    measurement_rows: np.ndarray | None = None   # the measurement (distinct-stamp row) each compared tick used
    command_rows: np.ndarray | None = None       # the recorded command each compared tick produced
    failures: tuple[str, ...] = ()
    first_bad_state: int | None = None

    def passed(self, tolerance: float = VERIFY_TOLERANCE) -> bool:
        state_ok = self.state_deviation is None or self.state_deviation <= tolerance
        return self.ticks > 0 and self.force_deviation <= tolerance and state_ok and not self.failures


def deviation(computed, recorded) -> float:
    """max |computed - recorded|, inf when the shapes differ or any value is not finite (never NaN, never skipped)."""
    computed, recorded = np.asarray(computed, float), np.asarray(recorded, float)
    if computed.shape != recorded.shape or not (np.all(np.isfinite(computed)) and np.all(np.isfinite(recorded))):
        return math.inf
    return float(np.max(np.abs(computed - recorded))) if computed.size else 0.0


def controller_z(params, record):
    """The z the node used: the recorded one, else None (z_dim = 0) or zeros (the node's default). ReplayError when
    the recorded z does not fit the controller."""
    z_dim = getattr(params.config, 'z_dim', 0)
    if record.z is not None:
        if np.shape(record.z) != (z_dim,):
            raise ReplayError(f'{record.path}: the recorded z has shape {np.shape(record.z)}, the controller takes '
                              f'{z_dim} values')
        return record.z
    return None if z_dim == 0 else np.zeros(z_dim)


class _Comparison:
    """Deviations collected tick by tick; the first non-finite one is named."""

    def __init__(self, tolerance: float):
        self.tolerance = tolerance
        self.force, self.state, self.first_bad, self.first_bad_state = [], [], None, None
        self.non_finite = None

    def add(self, tick: int, force, recorded_force, x2=None, recorded_x2=None) -> None:
        d = deviation(force, recorded_force)
        self.force.append(d)
        if self.non_finite is None and not np.all(np.isfinite(force)):
            self.non_finite = f'tick {tick}: the recomputed command {np.asarray(force).tolist()} is not finite'
        if self.first_bad is None and not d <= self.tolerance:
            self.first_bad = tick
        if recorded_x2 is not None:
            s = deviation(x2, recorded_x2)
            self.state.append(s)
            if self.first_bad_state is None and not s <= self.tolerance:
                self.first_bad_state = tick

    def unmatched(self, tick: int) -> None:
        """A tick with no measurement to compute it from."""
        self.force.append(math.inf)
        if self.first_bad is None:
            self.first_bad = tick


def _verify_lockstep(record, tick, x2, states, comparison: _Comparison, failures: list, cut: bool = False):
    pairs, problem = record.lockstep_pairing()
    if problem is not None:
        failures.append(problem)
    left_out = 0
    if cut and states is not None and len(states) < pairs:
        left_out, pairs = pairs - len(states), len(states)
    gaps = np.flatnonzero(~record.transitions_valid[:pairs])
    if gaps.size:
        failures.append(f'{gaps.size} measurements are not one plant step after the one before (first: measurement '
                        f'{int(gaps[0]) + 1}): lockstep measurements were lost')
    if states is not None and len(states) < pairs:
        failures.append(f'{len(states)} controller states recorded for {pairs} ticks: states were lost')
        states = None
    for k in range(pairs):
        x2_next, force, _ = tick(x2, record.q[k])
        x2 = np.asarray(x2_next)
        comparison.add(k, np.asarray(force), record.forces[k], x2, None if states is None else states[k])
    rows = np.arange(pairs, dtype=np.int64)
    note = f'{pairs} measurements answered one to one'
    if left_out:
        note += f' ({left_out} trailing tick(s) of the cut file without their controller state left out)'
    return rows, rows.copy(), note


def _nondecreasing(name: str, times, failures: list) -> None:
    back = np.flatnonzero(np.diff(np.asarray(times, np.int64)) < 0)
    if back.size:
        failures.append(f'{name} publish times go backwards ({back.size} times, first after message {int(back[0])}): '
                        'realtime ticks cannot be paired with their measurements')


def _verify_realtime(record, tick, x2, states, comparison: _Comparison, failures: list, cut: bool = False):
    for name, times in ((JOINT_STATES_TOPIC, record.measurement_publish_ns), ('command', record.command_publish_ns),
                        (CONTROLLER_STATE_TOPIC, record.state_publish_ns)):
        _nondecreasing(name, times, failures)
    command_index = np.searchsorted(record.command_publish_ns, record.state_publish_ns, side='right') - 1
    answered = record.command_publish_ns[np.maximum(command_index, 0)]
    newest_rows = np.searchsorted(record.measurement_publish_ns, answered, side='right') - 1
    before = np.flatnonzero(command_index < 0)
    if before.size:
        failures.append(f'{before.size} controller states were published before any command (first: state '
                        f'{int(before[0])})')
    repeated = np.flatnonzero(np.diff(command_index) == 0)
    if repeated.size:
        failures.append(f'{repeated.size} controller states pair with the same command as the state before (first: '
                        f'state {int(repeated[0]) + 1}): commands were lost')
    budget = CANDIDATES_PER_TICK * len(command_index) + 1000
    gave_up = False
    rows, command_rows = [], []
    oldest = 0
    for j, (c, newest) in enumerate(zip(command_index, newest_rows)):
        if c < 0:
            continue
        if comparison.first_bad is not None:
            break           # x2 is no longer the node's: the remaining ticks cannot be compared
        # the controller uses its latest measurement, so the stamps it uses never go back: try the one the
        # previous tick used (held), then from the newest published before the command back towards it
        best = None
        newer = range(int(newest), max(oldest, int(newest) - MAX_CANDIDATES), -1)
        for row in ([oldest] if oldest <= newest else []) + list(newer):
            budget -= 1
            x2_next, force, _ = tick(x2, record.q[row])
            d = deviation(force, record.forces[c])
            if best is None or d < best[0]:
                best = (d, np.asarray(x2_next), row, np.asarray(force))
            if d <= comparison.tolerance:
                break
        if budget < 0:
            gave_up = True
            failures.append('the search for the measurement each tick used gave up (more than '
                            f'{CANDIDATES_PER_TICK} candidates per tick): the ticks do not pair with the measurements')
            break
        command_rows.append(int(c))
        if best is None:
            failures.append(f'tick {j}: no measurement was published before its command')
            comparison.unmatched(j)
            rows.append(-1)
        else:
            x2, oldest = best[1], best[2]
            comparison.add(j, best[3], record.forces[c], x2, states[j])
            rows.append(best[2])
    computed = set(command_rows)
    unverified = [i for i in np.flatnonzero(np.any(record.forces != 0.0, axis=1)) if int(i) not in computed]
    if unverified and comparison.first_bad is None and not gave_up:
        failures.append(f'{len(unverified)} non-zero commands were not recomputed (no controller state recorded for '
                        f'them; first: command {int(unverified[0])})')
    commands = {row.tobytes() for row in np.ascontiguousarray(record.forces)} | \
        {np.zeros(record.forces.shape[1]).tobytes()}
    foreign = [k for k in range(1, len(record.effort)) if np.ascontiguousarray(record.effort[k]).tobytes()
               not in commands]
    if foreign:
        failures.append(f'{len(foreign)} measurements report an applied force that is no recorded command (first: '
                        f'measurement {foreign[0]})')
    note = (f'{len(command_rows)} computed ticks, each matched to the measurement it used (the previous '
            "tick's, or a newer one published before its command; the recording does not name it)")
    return np.asarray(rows, np.int64), np.asarray(command_rows, np.int64), note


def verify_commands(record, params, tolerance: float = VERIFY_TOLERANCE, tick=None, cut: bool = False) -> Verification:
    """Recompute the session's commands with `params` through `node_tick` and compare with the recorded ones.

    Lockstep: one tick per distinct measurement, in order, from x2 = 0 (command k answers measurement k; the pairing
    is checked against the plant's applied forces). Realtime: the controller ticked on a timer with the latest
    measurement it had, which the recording does not name; each computed tick (one /ninode_controller/state
    message) is matched to the measurement that reproduces its force, searched newest first among those published
    before its command and not older than the previous tick's, and x2 is carried along the recomputed chain (the
    search stops at the first tick that does not reproduce: x2 is no longer the node's after it).
    Every way the recording could escape the comparison is a failure (see Verification and the module docstring).
    tick: a `node_tick(params, record.h, z)` result to reuse (compiling it is most of the cost).
    cut: the file was cut (and that is accepted): the topics end at slightly different ticks, so lockstep compares
    the ticks that have every message and says how many trailing ones it left out.
    ReplayError: the controller does not fit the recording (masses, z), or a realtime session without states.
    """
    n = params.config.n
    if record.q.shape[1] != n or record.forces.shape[1] != n:
        raise ReplayError(f'{record.path}: the controller is for {n} masses, the recording has {record.q.shape[1]}')
    if record.mode != 'lockstep' and record.x2 is None:
        raise ReplayError(f'{record.path}: a realtime session needs /ninode_controller/state to pair ticks')
    z = controller_z(params, record)
    tick, x2 = node_tick(params, record.h, z) if tick is None else tick
    failures = list(record.non_finite) + record.stamp_problems()
    states = record.x2
    if states is not None and states.shape[1] != np.shape(x2)[0]:
        failures.append(f'/ninode_controller/state carries {states.shape[1]} values, the controller state has '
                        f'{np.shape(x2)[0]}')
        if record.mode != 'lockstep':
            raise ReplayError(f'{record.path}: {failures[-1]}: realtime ticks cannot be paired')
        states = None
    comparison = _Comparison(tolerance)
    verify = _verify_lockstep if record.mode == 'lockstep' else _verify_realtime
    rows, command_rows, note = verify(record, tick, x2, states, comparison, failures, cut)
    if comparison.non_finite is not None:
        failures.append(comparison.non_finite)
    if not comparison.force:
        failures.append('no tick was compared: the recording holds nothing to verify')
    if comparison.first_bad_state is not None:
        failures.append(f'recomputed controller states deviate from the recorded ones (first at tick '
                        f'{comparison.first_bad_state})')
    return Verification(mode=record.mode, ticks=len(comparison.force),
                        force_deviation=max(comparison.force) if comparison.force else math.inf,
                        state_deviation=max(comparison.state) if comparison.state else None,
                        first_bad_tick=comparison.first_bad, note=note, measurement_rows=rows,
                        command_rows=command_rows, failures=tuple(failures),
                        first_bad_state=comparison.first_bad_state)


def verdict(session, record, controller, result: Verification, tolerance: float, allow_incomplete: bool,
            plant) -> list[str]:
    """Every reason the session does not verify (empty: it does), one line each, most important first."""

    reasons = []
    if not controller.hash_matches:
        reasons.append(f'the controller file is not the one the session recorded ({controller.recorded_identity} '
                       'differs)')
    if result.first_bad_tick is not None:
        reasons.append(f'recomputed commands deviate from the recorded ones (first at tick {result.first_bad_tick}; '
                       f'max {result.force_deviation:.3e} > tolerance {tolerance:g})')
    reasons += list(result.failures)
    if plant.certificate_failure is not None:
        reasons.append(plant.certificate_failure)
    dynamics = plant_step_problem(record, plant.running) if plant.running is not None else None
    if dynamics is not None:
        reasons.append(dynamics)
    if plant.report is None and plant.report_problem is not None and plant.report_problem != NO_PLANT_REPORT:
        reasons.append(f'the plant report is unusable: {plant.report_problem}')
    elif plant.report is not None and plant.report_problem is not None:
        reasons.append(f'the plant report is suspect: {plant.report_problem}')
    loop_topics = [interface.JOINT_STATES_TOPIC, interface.COMMANDS_TOPIC, CONTROLLER_STATE_TOPIC]
    skipped = describe_rejected({t: r for t, r in session.rejected.items()
                                 if t in loop_topics or t.startswith('(channel')})
    if skipped:
        reasons.append(f'{skipped}: they were not verified')
    if not session.recovery.complete and not allow_incomplete:
        reasons.append(f'the recording is incomplete ({session.recovery.problem}); {session.recovery.messages} '
                       'messages were read and checked -- pass --allow-incomplete to accept a cut recording')
    reasons += [f'the file is inconsistent: {problem}' for problem in session.problems]
    return reasons
