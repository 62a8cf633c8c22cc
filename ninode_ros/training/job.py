"""One controller trained end to end: the unit that `ninode train` runs once and `ninode sweep` runs per trial.

A TrainingJob names everything that fixes the result (engine.py: a run is deterministic given the initial params,
the initial states and the TrainConfig): the kind, the plant (or a plant family), the initial states, the seed, the
controller config overrides and the training values. `run_job` builds the seeded initial controller, trains it
(checkpointing into checkpoint_dir when given, resuming from it with resume=True), evaluates it from every initial
state on the nominal plant, and checks its certificate against the plant it is designed for (the plant, or the
family's weakest member, which certifies it for every member: plant_sim.family). Nothing is written but the
checkpoints; the caller saves the controller (`controller_metadata` is what its file records).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from ninode_ros.model import controllers
from ninode_ros.model.certificate import Certificate, describe
from ninode_ros.training import engine
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness
from plant_sim.family import PlantFamily, sample_members, weakest_member


@dataclasses.dataclass(frozen=True)
class TrainingJob:
    """kind: 'ninode' | 'linear_ni' | 'ppf' | 'lstm'; plant: the nominal plant description (J, normalisers, and the
    certificate unless family is given); q0s, v0s: (B, n) initial states, one controller trained on all of them;
    controller_overrides: merged over engine.DEFAULT_CONTROLLER_CONFIGS[kind]; train_values: merged over
    engine.DEFAULT_TRAIN_CONFIGS[kind]; family: train on family_batch members per step (engine.FamilyTraining);
    initial_params: start from these weights (a controller of this kind, certified against certified_plant) instead
    of a seeded initialisation; controller_overrides and seed are then unused."""

    kind: str
    plant: object
    q0s: np.ndarray
    v0s: np.ndarray
    seed: int = 0
    controller_overrides: dict = dataclasses.field(default_factory=dict)
    train_values: dict = dataclasses.field(default_factory=dict)
    family: PlantFamily | None = None
    family_batch: int = 8
    initial_params: controllers.ControllerParams | None = None

    @property
    def certified_plant(self):
        """The plant the certificate is checked against: the family's weakest member, else the plant."""
        return self.plant if self.family is None else weakest_member(self.family)

    def config(self) -> engine.TrainConfig:
        """The TrainConfig (ValueError naming the field for a bad value)."""
        return engine.TrainConfig.from_dict({**engine.train_config_values(self.kind), **self.train_values})


class JobError(ValueError):
    """A training job that cannot start (a bad training value or initial controller): one line, raised by run_job
    before any training, so a caller can report it as bad input without catching errors from training itself."""


@dataclasses.dataclass(frozen=True)
class JobResult:
    """params: the best controller seen; history: engine.train_population's; J, q_final_ratio: per initial state on
    the nominal plant; certificate: against job.certified_plant (None for an uncertified kind); seconds: this call's
    wall time; resumed_from_step: the checkpoint's step it continued from (0 for a fresh start)."""

    params: controllers.ControllerParams
    history: dict
    config: engine.TrainConfig
    J: list
    q_final_ratio: list
    certificate: Certificate | None
    seconds: float
    resumed_from_step: int


def check_initial_params(job: TrainingJob, params) -> None:
    """JobError (one line) unless `params` can start `job`: its kind and size, and for a certified kind a
    certificate against job.certified_plant (training keeps it; one that does not hold would fail only at the end)."""
    if params.kind != job.kind or params.config.n != job.plant.n:
        raise JobError(f'the initial controller is a {params.kind} for n = {params.config.n}; this training is a '
                       f'{job.kind} for n = {job.plant.n}')
    certified = job.certified_plant
    cert = controllers.certificate(params, plant_eta(certified), plant_stiffness(certified))
    if cert is not None and not cert.holds:
        where = 'the family\'s weakest member' if job.family is not None else 'the plant'
        raise JobError(f'the initial controller is not certified against {where}: {describe(cert)}')


def run_job(job: TrainingJob, checkpoint_dir=None, resume: bool = False, progress: bool = True,
            description: str | None = None) -> JobResult:
    """Train job's controller. Guarantees: the same job gives the same params bit for bit, fresh or resumed from any
    of its checkpoints; a certified kind's result is certified against job.certified_plant (engine.train raises
    CertificateError otherwise). JobError, before any training, for a bad training value (naming the field), an
    initial controller that cannot start the job (check_initial_params) or, with resume, a checkpoint that cannot be
    resumed into it (engine.CheckpointError's message)."""
    try:
        config = job.config()
    except ValueError as e:
        raise JobError(str(e)) from e
    certified = job.certified_plant
    params = job.initial_params
    if params is None:
        try:                                   # a bad `controller:` field surfaces here, before any training
            controller_config = engine.controller_config(job.kind, job.plant.n, job.controller_overrides)
            params = engine.initial_controller(job.kind, controller_config, job.seed, plant_eta(certified),
                                               stiffness=plant_stiffness(certified))
        except ValueError as e:
            raise JobError(str(e)) from e
    else:
        check_initial_params(job, params)
    arrays = plant_arrays(job.plant)
    family_training = None
    if job.family is not None:
        family = job.family
        family_training = engine.FamilyTraining(
            members_at_step=lambda step: sample_members(family, job.family_batch, seed=(family.seed, step)),
            weakest=plant_arrays(certified))
    try:
        resumed = engine.checkpoint_step(checkpoint_dir) if resume and checkpoint_dir is not None else 0
        start = time.perf_counter()
        params, history = engine.train(params, arrays, (job.q0s, job.v0s), config, checkpoint_dir=checkpoint_dir,
                                       resume=resume, progress=progress,
                                       description=description or f'train {job.kind}', family=family_training)
    except engine.CheckpointError as e:          # raised while loading the checkpoint, before any step
        raise JobError(str(e)) from e
    seconds = time.perf_counter() - start
    results = [engine.evaluate(params, arrays, q0, v0, config) for q0, v0 in zip(job.q0s, job.v0s)]
    cert = controllers.certificate(params, plant_eta(certified), plant_stiffness(certified))
    return JobResult(params, history, config, [j for j, _, _ in results], [ratio for _, ratio, _ in results], cert,
                     seconds, resumed)


def evaluation_metadata(j, ratio) -> dict:
    """What a trained controller's file records about its evaluation: J and q_final_ratio (a number, or a list with
    one entry per initial state) when every value is finite; otherwise (a loop diverged: the plant's integrator can,
    far from the origin, even under a certified controller) one line saying which values, so that the file is still
    written and the training is not lost (a controller file holds only finite numbers)."""
    scalar = np.ndim(j) == 0
    j_values, ratio_values = (np.ravel(np.asarray(values, float)) for values in (j, ratio))
    if np.all(np.isfinite(j_values)) and np.all(np.isfinite(ratio_values)):
        if scalar:
            return {'J': float(j_values[0]), 'q_final_ratio': float(ratio_values[0])}
        return {'J': j_values.tolist(), 'q_final_ratio': ratio_values.tolist()}
    j_shown, ratio_shown = ((float(v[0]) if scalar else v.tolist()) for v in (j_values, ratio_values))
    return {'evaluation': f'diverged: J = {j_shown}, |q(T)|/|q0| = {ratio_shown}'}


def controller_metadata(job: TrainingJob, result: JobResult, trained_by: str, family_file=None) -> dict:
    """What a trained controller's file records about its training (controller_file metadata values); family_file:
    the family file's name as the user gave it."""
    config = result.config
    metadata = {'trained_by': trained_by, 'seed': int(job.seed), 'steps': config.steps,
                'learning_rate': config.learning_rate, 'horizon': config.horizon, 'reading': config.reading,
                'normaliser': config.normaliser, 'train_seconds': round(result.seconds, 3),
                'best_step': int(result.history['best_step']), 'steps_undone': int(result.history['rollbacks']),
                'initial_positions': [float(x) for x in np.ravel(job.q0s)],
                'initial_velocities': [float(x) for x in np.ravel(job.v0s)],
                **evaluation_metadata(result.J, result.q_final_ratio)}
    if job.family is not None:
        metadata.update({'family': str(family_file or job.family.plant_file), 'family_batch': int(job.family_batch),
                         'family_cvar': float(config.member_cvar),
                         'family_nominal_weight': float(config.nominal_weight),
                         'family_validation_every': int(config.validation_every),
                         'certified_against': 'weakest member of the family'})
    return metadata
