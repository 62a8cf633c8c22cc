"""`ninode train`: train one controller on the closed-loop cost and write it as a ROS 2 parameter file.

    ninode train --plant params/plant_3mass.yaml --kind ninode --r 1.0 --steps 400 --seed 0 \
        --out params/ninode_3mass_r1.yaml --checkpoint-dir /tmp/ckpt [--resume] [--config CONFIG.yaml]

Initial states: the plant file's initial state, or q0 = r q_file, v0 = r v_file for each --r (q_file, v_file: the
plant file's initial_positions and initial_velocities, as `ninode experiment` scales them; several --r train one
controller on all of them). A training in which no iterate had a finite cost writes nothing and exits 1.
CONFIG.yaml may hold `controller:` (the family's config fields, merged over the defaults of
engine.DEFAULT_CONTROLLER_CONFIGS) and `training:` (TrainConfig fields, merged over engine.DEFAULT_TRAIN_CONFIGS);
--steps, --lr, --horizon override it. The output records the architecture, the
weights, the certificate against the plant, the plant's eta and hash, and the training metadata.
A NINODE is the stiffness-scaled variant (docs/model.md §5: controller config `design_stiffness: plant`, the plant's
certified K as the design stiffness) unless --paper-variant asks for the paper's.

--family FAMILY.yaml in place of --plant trains for a plant family (plant_sim.family; engine.FamilyTraining): every
step on a fresh batch of --family-batch members drawn from the family's seed and the step, the cost their mean
(--family-cvar a: the mean of the worst fraction a), the controller designed for and certified against the family's
weakest member (so for every member), the initial state the nominal plant's. The file records the certificate
against that member; J is reported on the nominal plant. --family-nominal-weight w puts the nominal plant in every
batch with weight w (the drawn members share 1 - w; default engine.DEFAULT_NOMINAL_WEIGHT, 0.8): a family design
that keeps the nominal plant's performance. The controller written is the iterate with the lowest loss on one fixed
validation batch (the members drawn for the step after the last), evaluated every `validation_every` steps (a field
of the --config file's training section, default 10) and at the end.

--init C.yaml starts from that controller's weights instead of a seeded initialisation (fine-tuning, e.g. a nominal
design for a family); its kind must be --kind and it must be certified against the plant (or the family's weakest
member) already: training keeps the certificate, it cannot create one. Its architecture and variant are kept; the one
`controller:` field --config may change with it is the NINODE's `substeps` (how the step is integrated, docs/model.md
§7.2): fine-tuning a controller whose 2 ms RK4 step diverged, with a few substeps.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ninode_ros.cli.variant import add_variant_arguments, variant_config
from ninode_ros.files import controller_file
from ninode_ros.model.certificate import describe
from ninode_ros.model.controllers import with_config_values
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.training import engine, job, offline
from plant_sim.chain import PlantDescriptionError
from plant_sim.family import load_family, weakest_member
from plant_sim.parameter_file import (
    ParameterFileError,
    load_plain_yaml,
    output_file_problem,
    read_file_bytes,
    same_file,
)
from plant_sim.plant_file import files_read, load_plant

MAX_FAMILY_BATCH = 4096


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--plant', help='plant parameter file (node plant, namespace chain); required unless '
                        '--from-mcap')
    parser.add_argument('--family', help='plant family file (plant_sim.family) in place of --plant: train for every '
                        'member')
    parser.add_argument('--family-batch', type=int, default=8, help='members per training step (default 8)')
    parser.add_argument('--family-cvar', type=float, default=0.0,
                        help='0: the mean cost over the batch (default); a in (0, 1): the mean of its worst fraction')
    parser.add_argument('--kind', choices=['ninode', 'linear_ni', 'ppf', 'lstm'], help='required unless --from-mcap')
    parser.add_argument('--family-nominal-weight', type=float, default=None,
                        help='weight w in [0, 1] of the nominal plant in every batch (the drawn members get 1 - w; '
                        f'default {engine.DEFAULT_NOMINAL_WEIGHT}; 0: the drawn members alone)')
    parser.add_argument('--init', type=Path, default=None,
                        help='the controller file to start from (fine-tuning; its kind and architecture are kept); '
                        'with --from-mcap default: the one the first session ran')
    parser.add_argument('--r', type=float, nargs='+', default=None,
                        help='initial-state scale(s): q0 = r * the plant file\'s initial_positions (its velocities '
                             'scaled alike, as ninode experiment does); default: the plant file\'s initial state')
    parser.add_argument('--config', default=None, help='YAML with optional `controller:` and `training:` mappings')
    parser.add_argument('--steps', type=int, default=None, help='gradient steps (overrides the config)')
    parser.add_argument('--lr', type=float, default=None, help='peak learning rate (overrides the config)')
    parser.add_argument('--horizon', type=int, default=None, help='rollout length in steps (default 5000 = 10 s)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the initial weights')
    add_variant_arguments(parser)
    parser.add_argument('--out', required=True, help='output controller parameter file')
    parser.add_argument('--checkpoint-dir', default=None, help='where to write checkpoint.npz (and resume from)')
    parser.add_argument('--resume', action='store_true', help='continue from the checkpoint in --checkpoint-dir')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    offline.add_from_mcap_arguments(parser)


class TrainConfigError(ValueError):
    """A --config file that cannot be used; the message names the file and the problem."""


def load_train_config_file(path) -> tuple[dict, dict]:
    """(controller config overrides, training config overrides) from a YAML file (both optional mappings)."""
    if path is None:
        return {}, {}
    try:        # bounded like a parameter file: size, nesting, list lengths, no aliases
        doc = load_plain_yaml(read_file_bytes(path), path) or {}
    except ParameterFileError as e:
        raise TrainConfigError(str(e).splitlines()[0][:300]) from None
    if not isinstance(doc, dict) or set(doc) - {'controller', 'training'}:
        raise TrainConfigError(f'{path}: expected a mapping with optional keys controller and training')
    controller, training = doc.get('controller') or {}, doc.get('training') or {}
    if not isinstance(controller, dict) or not isinstance(training, dict):
        raise TrainConfigError(f'{path}: controller and training must be mappings')
    return controller, training


def run(args) -> int:
    configure_jax()
    inputs = [args.config, *(args.from_mcap or ())]
    for source in (args.plant, args.family):
        inputs += files_read(source) if source is not None else ()
    if args.identified_plant is not None and same_file(args.identified_plant, args.out):
        print(f'ninode train: --identified-plant {args.identified_plant}: is also --out (two results, one file)',
              file=sys.stderr)
        return 2
    for flag, path in (('--out', args.out), ('--identified-plant', args.identified_plant)):
        if path is not None and (problem := output_file_problem(path, inputs)) is not None:
            print(f'ninode train: {flag} {problem}', file=sys.stderr)      # before the training, not after it
            return 2
    if args.from_mcap:
        return run_from_recordings(args)
    if (args.plant is None) == (args.family is None) or args.kind is None:
        print('ninode train: --kind and one of --plant or --family are required (or train from recordings with '
              '--from-mcap)', file=sys.stderr)
        return 2
    if not 1 <= args.family_batch <= MAX_FAMILY_BATCH:
        print(f'ninode train: --family-batch {args.family_batch}: expected 1 to {MAX_FAMILY_BATCH}', file=sys.stderr)
        return 2
    if not 0 <= args.seed <= engine.MAX_SEED:
        print(f'ninode train: --seed {args.seed}: expected 0 to {engine.MAX_SEED}', file=sys.stderr)
        return 2
    problem = engine.r_values_problem(args.r)
    if problem:
        print(f'ninode train: {problem}', file=sys.stderr)
        return 2
    family = None
    if args.family:
        try:
            family = load_family(args.family)
        except PlantDescriptionError as e:
            print(f'ninode train: {e}', file=sys.stderr)
            return 2
        chain, certified_plant = family.nominal, weakest_member(family)
    else:
        chain = certified_plant = load_plant(args.plant)
    controller_overrides, training_overrides = load_train_config_file(args.config)
    if family is not None:
        weight = engine.DEFAULT_NOMINAL_WEIGHT if args.family_nominal_weight is None else args.family_nominal_weight
        training_overrides = {**training_overrides, 'member_cvar': args.family_cvar, 'nominal_weight': weight}
    elif args.family_nominal_weight is not None or args.family_cvar:
        print('ninode train: --family-cvar and --family-nominal-weight are for --family', file=sys.stderr)
        return 2
    initial_params = None
    if args.init is not None:
        if set(controller_overrides) - {'substeps'} or args.stiffness_scaled or args.paper_variant:
            print('ninode train: --init keeps the file\'s architecture and variant: no `controller:` in --config '
                  'but substeps, no --stiffness-scaled / --paper-variant', file=sys.stderr)
            return 2
        try:
            initial_params, _ = controller_file.load_controller(args.init)
        except (controller_file.ControllerFileError, OSError) as e:
            print(f'ninode train: --init {args.init}: {str(e).splitlines()[0][:300]}', file=sys.stderr)
            return 2
        try:          # substeps is how the step is integrated, not the architecture: fine-tuning may change it
            initial_params = with_config_values(initial_params, controller_overrides)
        except ValueError as e:
            print(f'ninode train: --config: {e}', file=sys.stderr)
            return 2
    try:
        if initial_params is None:
            controller_overrides = {**controller_overrides, **variant_config(args, args.kind)}
    except ValueError as e:
        print(f'ninode train: {e}', file=sys.stderr)
        return 2
    train_values = dict(training_overrides)
    for name, value in (('steps', args.steps), ('learning_rate', args.lr), ('horizon', args.horizon)):
        if value is not None:
            train_values[name] = value
    if args.r is None:
        q0s = np.array([chain.initial_positions])
        v0s = np.array([chain.initial_velocities])
    else:
        try:
            q_dir, v_dir = engine.initial_direction(chain, args.plant or args.family)
        except PlantDescriptionError as e:
            print(f'ninode train: --r: {e}', file=sys.stderr)
            return 2
        q0s, v0s = np.array([r * q_dir for r in args.r]), np.array([r * v_dir for r in args.r])
    training_job = job.TrainingJob(args.kind, chain, q0s, v0s, args.seed, controller_overrides, train_values,
                                   family, args.family_batch, initial_params)
    try:
        result = job.run_job(training_job, checkpoint_dir=args.checkpoint_dir, resume=args.resume,
                             progress=not args.quiet)
    except job.JobError as e:                  # raised before any training: a bad value or initial controller
        print(f'ninode train: {e}', file=sys.stderr)
        return 2
    if result.history['best_step'] < 0:
        print(f'ninode train: no iterate had a finite cost (J = {result.J[0]:.6g} from q0 = '
              f'{np.round(q0s[0], 6).tolist()}: the closed loop diverges or overflows); nothing written to {args.out}',
              file=sys.stderr)
        return 1
    metadata = job.controller_metadata(training_job, result, 'ninode train', family_file=args.family)
    if initial_params is not None:
        metadata['initialised_from'] = f'{args.init} ({controller_file.content_hash(initial_params)[:12]})'
    if args.r is not None:
        metadata['r'] = [float(r) for r in args.r]
    controller_file.save_controller(args.out, result.params, plant=certified_plant, metadata=metadata)
    for q0, j, ratio in zip(q0s, result.J, result.q_final_ratio):
        print(f'q0 = {np.round(q0, 6).tolist()}: J = {j:.6g}, |q(T)|/|q0| = {ratio:.3g}')
    cert = result.certificate
    print(describe(cert) if cert is not None else f'{args.kind}: no stability certificate (not an NI controller)')
    undone = result.history['rollbacks']
    print(f'wrote {args.out} ({result.seconds:.1f} s of training, best step {result.history["best_step"]}'
          + (f'; {undone} of {len(result.history["finite"])} steps undone: the loop or its gradient overflowed, '
             'docs/model.md §7.2' if undone else '')
          + ')')
    return 0


def run_from_recordings(args) -> int:
    """`ninode train --from-mcap ...`: identify the plant from the sessions, fine-tune, write --out."""
    _, training_overrides = load_train_config_file(args.config)
    overrides = {**training_overrides, **{name: value for name, value in (('steps', args.steps),
                 ('learning_rate', args.lr), ('horizon', args.horizon)) if value is not None}}
    return offline.run_from_mcap(args.from_mcap, args.out, start_controller=args.init,
                                          with_damping=not args.fixed_damping, plant_out=args.identified_plant,
                                          progress=not args.quiet, train_overrides=overrides)
