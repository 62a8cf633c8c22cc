"""One trial of a sweep, run wherever the engine puts it (a Ray worker, or this process). No Ray here.

The trial's folder holds its checkpoints (engine.py: checkpoint.npz every checkpoint_every steps, written
atomically) and attempts.jsonl, one line per start (pid, host, the step it resumed from). A trial started again
after its worker died resumes from its last checkpoint, and because training is deterministic it ends with the
same controller, bit for bit, as an uninterrupted run. The trial writes nothing else: it returns its row and its
controller file's text, and the driver, which owns the sweep's outputs, writes them.
"""
from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import numpy as np

from ninode_ros.files import controller_file
from ninode_ros.model.jax_config import configure_jax, use_compilation_cache
from ninode_ros.sweeps.spec import Trial, trial_plant
from ninode_ros.training import engine, job
from ninode_ros.training.engine import initial_direction

ATTEMPTS_NAME = 'attempts.jsonl'
CACHE_DIR = 'jax_cache'         # in the sweep's folder, one subfolder per host (model.jax_config)


def attempts(trial_dir) -> list[dict]:
    """The starts recorded in trial_dir (oldest first; [] if none)."""
    path = Path(trial_dir) / ATTEMPTS_NAME
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_trial(trial: Trial, trial_dir, cache_dir=None) -> dict:
    """Train the trial's controller (resuming from trial_dir's checkpoint if there is one) and return
    {'row': its results row, 'controller': its parameter file's text}. The row has the experiment's schema
    (r, controller, J, q_final_ratio, train_seconds, params_file, seed, certified, certificate_margin) plus plant,
    family, trial, key, steps, best_step, resumed_from_step and training (the trial's training values).
    cache_dir: JAX's compilation cache is kept in cache_dir/<host> (None: no cache)."""
    configure_jax()
    if cache_dir is not None:
        use_compilation_cache(Path(cache_dir) / socket.gethostname())
    trial_dir = Path(trial_dir)
    trial_dir.mkdir(parents=True, exist_ok=True)
    plant, family = trial_plant(trial)
    q_dir, v_dir = initial_direction(plant, trial.label)
    training_job = job.TrainingJob(trial.kind, plant, np.array([trial.r * q_dir]), np.array([trial.r * v_dir]),
                                   trial.seed, trial.controller_overrides(), dict(trial.train_values), family,
                                   trial.family_batch)
    resumed = engine.checkpoint_step(trial_dir)
    with open(trial_dir / ATTEMPTS_NAME, 'a') as f:
        f.write(json.dumps({'pid': os.getpid(), 'host': socket.gethostname(), 'resumed_from_step': resumed,
                            'started': time.time()}) + '\n')
    result = job.run_job(training_job, checkpoint_dir=trial_dir, resume=True, progress=False)
    metadata = job.controller_metadata(training_job, result, 'ninode sweep', family_file=trial.family_file)
    metadata.update({'r': float(trial.r), 'sweep_trial': trial.name})
    params_file = f'params/{trial.name}.yaml'
    text = controller_file.controller_text(result.params, plant=training_job.certified_plant, metadata=metadata,
                                           path=params_file)
    cert = result.certificate
    seconds = result.history['seconds'][-1] if result.history['seconds'] else result.seconds
    row = {'r': float(trial.r), 'controller': trial.kind, 'J': float(result.J[0]),
           'q_final_ratio': float(result.q_final_ratio[0]), 'train_seconds': float(seconds),
           'params_file': params_file, 'seed': int(trial.seed),
           'certified': None if cert is None else bool(cert.holds),
           'certificate_margin': None if cert is None else float(cert.margin),
           'plant': trial.label if trial.family_file is None else None,
           'family': trial.label if trial.family_file is not None else None,
           'trial': trial.name, 'key': trial.key(), 'steps': int(result.config.steps),
           'best_step': int(result.history['best_step']), 'resumed_from_step': int(result.resumed_from_step),
           'training': dict(trial.train_values)}
    return {'row': row, 'controller': text}
