"""`ninode train --from-mcap SESSION.mcap [...]`: identify the plant from recordings, fine-tune on it, certify on it.

1. Identify the plant from every recorded plant step of the sessions (`identification.identify_sessions`: exact
   linear least squares on MuJoCo's Euler step with the forces the plant applied). A chain: masses, springs and
   damping; an MJCF plant: the joints' stiffness and damping and the tendon springs, the rest of the recorded model
   (geometry, inertia, gravity) known -- the identified plant is the recorded model with the identified values.
2. Start from the controller the (first) session ran -- the parameter file its metadata names -- or a given file.
   For the certified kinds the design constant is re-targeted to the identified plant: the same weights with
   config.eta_design = eta_identified (every certified family bounds its gain by rho * eta_design, so the controller
   is certified, with margin 1 - rho, for the identified plant whatever the recorded one was); for the
   stiffness-scaled NINODE, eta_design = eta_S of the identified stiffness matrix against its design stiffness.
3. Train (`engine.train`, the training cost and optimiser) on the identified chain from the initial states found
   in the recordings (the first measurement of each session).
4. Write the parameter file with the identified plant (`controller_file.save_controller(plant=identified)`): its
   certificate is computed against the identified eta, and it records where it came from in its metadata. With
   --identified-plant OUT.yaml the identified plant is written as a plant file (`save_plant`; an MJCF plant's model
   text next to it, OUT.xml).

Recordings are data, not trusted: a session the reader cannot read, whose /joint_states stamps go backwards or
repeat a stamp with other values (a plant reset, two plants, a forgery), or that holds a non-finite recorded value is
refused with one line naming the file and the problem (exit status 2) -- training never runs on part of a session
chosen silently. Messages the reader left out as inconsistent with the session (another length, frame_id or
session id; `Session.rejected`) are not data of the session: training goes on without them and says how many, as it
says every metadata problem the reader found (`Session.problems`) and a suspect plant report.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import yaml

from ninode_ros.files.controller_file import content_hash, save_controller
from ninode_ros.model import controllers
from ninode_ros.model.certificate import checked_constant, describe
from ninode_ros.model.controllers import ControllerParams
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.sessions.reader import (
    NO_PLANT_REPORT,
    SessionFileError,
    describe_rejected,
    one_line_warnings,
    read_session,
)
from ninode_ros.sessions.record import AnalysisError, load_session_controller, session_record
from ninode_ros.training import engine
from ninode_ros.training.identification import (
    Identification,
    IdentificationError,
    format_identification,
    identify_sessions,
)
from plant_sim.chain import PLANT_NODE_NAME, ChainDescription, save_chain
from plant_sim.dynamics import plant_arrays, plant_stiffness
from plant_sim.mjcf_plant import MjcfDescription


class OfflineTrainingError(ValueError):
    """Recordings that cannot be trained from as asked; the message names the file and the problem."""


@dataclasses.dataclass(frozen=True)
class FineTuneResult:
    """params: the trained controller (certified against identification.eta for certified kinds);
    start_params: what training started from (after re-targeting); identification; initial_states (q0s, v0s);
    history: engine.train's history; cost_before/cost_after: mean training cost of start_params / params on the
    identified plant over the initial states; recorded_plant: the first session's recorded plant description."""

    params: object
    start_params: object
    original_params: object
    identification: Identification
    initial_states: tuple
    history: dict
    cost_before: float
    cost_after: float
    sources: tuple
    recorded_plant: object
    notes: tuple = ()             # one line per session about messages left out or the plant report


def retarget(params, eta: float, stiffness=None):
    """The same weights designed for a plant constant `eta` (config.eta_design = eta) for the certified kinds, or for
    the stiffness-scaled NINODE the plant's eta_S against its design stiffness (needs the plant's stiffness matrix);
    unchanged for kinds without a design constant (lstm)."""

    if not hasattr(params.config, 'eta_design'):
        return params
    design = checked_constant(params, eta, stiffness)
    return ControllerParams(params.kind, dataclasses.replace(params.config, eta_design=float(design)), params.weights)


def recorded_initial_states(records) -> tuple[np.ndarray, np.ndarray]:
    """(q0s, v0s): the first measurement of each session, duplicates removed (order kept)."""
    rows = []
    for r in records:
        row = np.concatenate([r.q[0], r.v[0]])
        if not any(np.array_equal(row, other) for other in rows):
            rows.append(row)
    states = np.array(rows)
    n = records[0].q.shape[1]
    return states[:, :n], states[:, n:]


def fine_tune_from_sessions(sessions, config=None, start_controller=None, with_damping: bool = True,
                            progress: bool = True, train_overrides: dict | None = None) -> FineTuneResult:
    """Steps 1-3 of the module docstring on the session files `sessions`. config: a engine.TrainConfig, or None
    for the defaults of the controller's kind (engine.train_config_values) updated with `train_overrides`."""

    paths = [Path(p) for p in sessions]
    if not paths:
        raise OfflineTrainingError('--from-mcap: no session files given')
    try:
        loaded = [read_session(p) for p in paths]
        records = [session_record(s) for s in loaded]
        controller = load_session_controller(loaded[0], start_controller)
    except (SessionFileError, AnalysisError) as e:
        raise OfflineTrainingError(str(e)) from None
    notes = []
    for session, record in zip(loaded, records):
        problems = record.stamp_problems() + list(record.non_finite)
        if problems:
            raise OfflineTrainingError(f'{record.path}: {problems[0]}: refusing to train on this recording')
        skipped = describe_rejected(session.rejected)
        if skipped:
            notes.append(f'{record.path}: {skipped}')
        if session.plant_report_problem is not None and session.plant_report_problem != NO_PLANT_REPORT:
            notes.append(f'{record.path}: plant report: {session.plant_report_problem}')
        notes += [f'{record.path}: file problem: {problem}' for problem in session.problems]
    if start_controller is None:
        others = {s.metadata.controller_content_hash for s in loaded}
        if len(others) > 1:
            hashes = sorted(h[:12] for h in others if h)
            raise OfflineTrainingError(f'the sessions ran different controllers ({hashes}); pass the controller '
                                       'to start from')
    plants = {r.chain.content_hash() for r in records}
    if len(plants) > 1:
        raise OfflineTrainingError(f'the sessions were recorded on {len(plants)} different plants; identify one plant '
                                   'at a time')
    try:
        identification = identify_sessions(records, with_damping=with_damping)
    except IdentificationError as e:
        raise OfflineTrainingError(f'identification from {[str(p) for p in paths]}: {e}') from None
    if controller.params.config.n != identification.chain.n:
        parts = 'masses' if isinstance(identification.chain, ChainDescription) else 'joints'
        raise OfflineTrainingError(f'{controller.path}: controller for n = {controller.params.config.n}, the recorded '
                                   f'plant has {identification.chain.n} {parts}')
    identified = plant_arrays(identification.chain)
    if config is None:
        try:
            config = engine.TrainConfig.from_dict({**engine.train_config_values(controller.params.kind),
                                                     **(train_overrides or {})})
        except ValueError as e:
            raise OfflineTrainingError(str(e)) from None
    elif train_overrides:
        raise OfflineTrainingError('give either a TrainConfig or train_overrides, not both')
    start = retarget(controller.params, identification.eta, plant_stiffness(identification.chain))
    q0s, v0s = recorded_initial_states(records)
    params, history = engine.train(start, identified, (q0s, v0s), config, progress=progress,
                                     description='fine-tune')
    cost_before = float(np.mean(engine.rollout_costs(start, identified, q0s, v0s, config)))
    cost_after = float(np.mean(engine.rollout_costs(params, identified, q0s, v0s, config)))
    return FineTuneResult(params=params, start_params=start, original_params=controller.params,
                          identification=identification, initial_states=(q0s, v0s), history=history,
                          cost_before=cost_before, cost_after=cost_after, sources=tuple(str(p) for p in paths),
                          recorded_plant=records[0].chain, notes=tuple(notes))


def save_result(result: FineTuneResult, out, plant_out=None) -> None:
    """Write the trained controller (certificate against the identified eta) and, if asked, the identified plant."""

    metadata = {'created_by': 'ninode train --from-mcap', 'identified_from': list(result.sources),
                'identified_eta': result.identification.eta,
                'identification_residual_rms': result.identification.residual_rms,
                'fine_tuned_from': content_hash(result.original_params),
                'train_steps': len(result.history['step']), 'cost_before': result.cost_before,
                'cost_after': result.cost_after}
    save_controller(out, result.params, plant=result.identification.chain, metadata=metadata)
    if plant_out is not None:
        save_plant(result.identification.chain, plant_out)


def mjcf_model_path(plant_out) -> Path:
    """Where save_plant writes an MJCF plant's model text for the plant file `plant_out`: <stem>.xml beside it."""
    path = Path(plant_out)
    return path.with_name(path.stem + '.xml')


def save_plant(plant, path) -> tuple[Path, ...]:
    """Write `plant` as a plant parameter file at `path` and return the files written: a chain with
    plant_sim.chain.save_chain; an MJCF plant as its model text at mjcf_model_path(path) and a file naming it
    (model.mjcf, relative) with the initial state, so plant_file.load_plant(path) gives back the same description
    (same text, so the same content hash; the same initial state: floats are written exactly)."""
    path = Path(path)
    if not isinstance(plant, MjcfDescription):
        save_chain(plant, path)
        return (path,)
    model_path = mjcf_model_path(path)
    if model_path == path:
        raise OfflineTrainingError(f'{path}: the plant file would overwrite its own model text; name it .yaml')
    model_path.write_text(plant.mjcf_text, encoding='utf-8')
    fields = {'mjcf': model_path.name, 'initial_positions': [float(x) for x in plant.initial_positions],
              'initial_velocities': [float(x) for x in plant.initial_velocities]}
    document = {PLANT_NODE_NAME: {'ros__parameters': {'model': fields}}}
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    return model_path, path


# ------------------------------------------------------------------------------------------------ command line
def add_from_mcap_arguments(parser) -> None:
    """The options `ninode train` adds for training from recordings: --from-mcap, --fixed-damping and
    --identified-plant."""
    parser.add_argument('--from-mcap', nargs='+', type=Path, metavar='SESSION.mcap',
                        help='identify the plant from these recorded sessions and fine-tune the controller they ran '
                             '(or the --init controller) on it; the certificate uses the identified eta')
    parser.add_argument('--fixed-damping', action='store_true',
                        help='with --from-mcap: fix the damping at 0 instead of identifying it')
    parser.add_argument('--identified-plant', type=Path, metavar='PLANT.yaml',
                        help='with --from-mcap: also write the identified plant as a plant parameter file')


def run_from_mcap(sessions, out, config=None, start_controller=None, with_damping: bool = True, plant_out=None,
                  progress: bool = True, train_overrides: dict | None = None) -> int:
    """The `ninode train --from-mcap` command: fine-tune, print identification and costs, write `out`. Returns the
    exit status (2 with a message naming the problem when the recordings cannot be used).
    config / train_overrides: as in fine_tune_from_sessions (overrides: TrainConfig field -> value, e.g. steps)."""

    configure_jax()

    try:
        with one_line_warnings('ninode train --from-mcap'):
            result = fine_tune_from_sessions(sessions, config, start_controller, with_damping, progress,
                                             train_overrides)
    except OfflineTrainingError as e:
        print(f'ninode train --from-mcap: {e}', file=sys.stderr)
        return 2
    except MemoryError:
        print('ninode train --from-mcap: not enough memory to read the sessions', file=sys.stderr)
        return 2
    for note in result.notes:
        print(f'note: {note}')
    ident = result.identification
    print(format_identification(ident, result.recorded_plant))
    if ident.relative_errors is not None:
        print(f'largest relative error against the recorded plant description: {ident.max_relative_error():.3e}')
    print(f'training cost on the identified plant: {result.cost_before:.6g} (start) -> {result.cost_after:.6g}')
    save_result(result, out, plant_out)
    cert = controllers.certificate(result.params, ident.eta, plant_stiffness(ident.chain))
    print(f'wrote {out}' + (f': certificate {describe(cert)}' if cert is not None else ' (no certificate: lstm)'))
    if plant_out is not None:
        model_text = f' and its model {mjcf_model_path(plant_out)}' if isinstance(ident.chain, MjcfDescription) else ''
        print(f'wrote {plant_out} (identified plant){model_text}')
    return 0

