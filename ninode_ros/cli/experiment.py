"""`ninode experiment paper --out DIR`: the paper's comparison (training.experiment) with its settings from flags;
`ninode experiment plant --plant FILE --out DIR`: the same comparison on any plant file (a chain or an MJCF model),
from r times the file's initial state. `paper --plant FILE` is accepted too and runs the same as `plant`.
`ninode experiment family --family FILE --out DIR`: a NINODE trained on the family's nominal plant against one
trained on the family, with the baselines, on held-out members (sweeps.family_experiment).

The controllers are trained on the sweep engine (sweeps.driver.RayPool): each kind's population is split into one
task per CPU of a local Ray instance (--workers, default 1: one population per kind, the committed runs'
computation; a split population trains the same members with other rounding, so its rows differ at full length)
or of the cluster at --address."""
from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

from ninode_ros.cli.sweep import engine_flags_error
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.sweeps.driver import RayPool, RayUnavailable, SweepInterrupted
from ninode_ros.sweeps.family_experiment import (
    QUICK_FAMILY_PLAN,
    SWEEP_DIR,
    FamilyExperimentPlan,
    run_family_experiment,
)
from ninode_ros.sweeps.spec import MAX_FAMILY_BATCH, MAX_HORIZON, MAX_SEED, MAX_STEPS
from ninode_ros.training.engine import DEFAULT_NOMINAL_WEIGHT, r_values_problem
from ninode_ros.training.experiment import FULL_PLAN, QUICK_PLAN, TRAINED_KINDS, run_experiment
from plant_sim.family import MAX_SAMPLES
from plant_sim.parameter_file import output_folder_problem
from plant_sim.plant_file import load_plant


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('name', choices=['paper', 'plant', 'family'],
                        help="which experiment: 'paper' (the paper's 3-mass comparison; with --plant on that plant), "
                             "'plant' (the same rows on the plant of --plant, required: q0 = r * its "
                             "initial_positions, qdot0 = r * its initial_velocities) or 'family' (nominal-trained "
                             'against family-trained NINODE and the baselines on held-out members of --family)')
    parser.add_argument('--out', required=True, help='output folder')
    parser.add_argument('--quick', action='store_true', help='a few training steps at two r (minutes)')
    parser.add_argument('--plant', default=None,
                        help="plant parameter file, a chain or an MJCF model (default for 'paper': the paper's chain)")
    parser.add_argument('--r', type=float, nargs='+', default=None, help='override the r values')
    parser.add_argument('--kinds', nargs='+', choices=TRAINED_KINDS, default=None, help='trained kinds to run')
    parser.add_argument('--steps', type=int, default=None, help='override the gradient steps of every kind')
    parser.add_argument('--horizon', type=int, default=None,
                        help='steps of every rollout (training, evaluation, reference rows; default 5000)')
    parser.add_argument('--open-loop-iterations', type=int, default=None,
                        help='cap on the L-BFGS iterations of the open-loop optimum per r (default 3000; --quick 300)')
    parser.add_argument('--stiffness-scaled', action='store_true',
                        help='train the stiffness-scaled NINODE (docs/model.md §5) in place of the paper\'s')
    parser.add_argument('--workers', type=int, default=None,
                        help='CPUs of the local Ray instance that trains the controllers (default 1: each kind one '
                             'population, as the committed runs were trained); with N, each kind\'s population is '
                             'split into N tasks, which is faster but not the same rows (the rounding of another '
                             'population size grows over the steps: docs/performance.md, "Sweeps"); for family: '
                             'the trials run N at a time')
    parser.add_argument('--address', default=None,
                        help='train on the Ray cluster at this address (HOST:PORT) instead of a local instance')
    parser.add_argument('--quiet', action='store_true', help='no progress bars')
    family = parser.add_argument_group("for 'family'")
    family.add_argument('--family', default=None, help='plant family file (required for family)')
    family.add_argument('--samples', type=int, default=None,
                        help='held-out members the controllers are measured on (default 1000; --quick 100)')
    family.add_argument('--family-batch', type=int, default=None,
                        help='members per gradient step of the family-trained NINODE (default 8; --quick 4)')
    family.add_argument('--family-nominal-weight', type=float, default=None,
                        help='weight in [0, 1] of the nominal plant in every batch of the family-trained NINODE '
                        f'(default {DEFAULT_NOMINAL_WEIGHT}; 0: the drawn members alone)')
    family.add_argument('--seeds', type=int, nargs='+', default=None,
                        help='one controller per kind and seed, each reported (default 0)')


MAX_OPEN_LOOP_ITERATIONS = 100_000    # L-BFGS iterations of the lower bound per r (the full plan takes 3000)
FAMILY_ONLY = ('family', 'samples', 'family_batch', 'seeds', 'family_nominal_weight')
NOT_FOR_FAMILY = ('plant', 'r', 'open_loop_iterations')


def run(args) -> int:
    for name in FAMILY_ONLY if args.name != 'family' else NOT_FOR_FAMILY:
        if getattr(args, name) is not None:
            flag = '--' + name.replace('_', '-')
            print(f'ninode experiment: error: {flag} is not an option of `{args.name}`' +
                  (" (it is for `family`)" if args.name != 'family' else ''), file=sys.stderr)
            return 2
    for flag, values in (('--r', args.r), ('--kinds', args.kinds), ('--seeds', args.seeds)):
        if values is not None and len(set(values)) != len(values):
            print(f'ninode experiment: error: {flag} {" ".join(map(str, values))}: a value is listed twice (each is '
                  'trained and reported once)', file=sys.stderr)
            return 2
    if (error := engine_flags_error(args)) is not None:
        print(f'ninode experiment: error: {error}', file=sys.stderr)
        return 2
    if (problem := output_folder_problem(args.out)) is not None:
        print(f'ninode experiment: error: --out {problem}', file=sys.stderr)
        return 2
    if args.name == 'family':
        return run_family(args)
    if args.name == 'plant' and not args.plant:
        print('ninode experiment: error: `plant` needs --plant FILE (a plant parameter file)', file=sys.stderr)
        return 2
    problem = out_of_range((('--open-loop-iterations', args.open_loop_iterations, 1, MAX_OPEN_LOOP_ITERATIONS),
                            ('--steps', args.steps, 0, MAX_STEPS), ('--horizon', args.horizon, 1, MAX_HORIZON)))
    problem = problem or r_values_problem(args.r)
    if problem:
        print(f'ninode experiment: error: {problem}', file=sys.stderr)
        return 2
    configure_jax()

    plan = QUICK_PLAN if args.quick else FULL_PLAN
    if args.r is not None:
        plan = dataclasses.replace(plan, r_values=tuple(args.r),
                                   trajectory_r=1.0 if 1.0 in args.r else float(args.r[0]))
    if args.kinds is not None:
        plan = dataclasses.replace(plan, kinds=tuple(args.kinds))
    if args.stiffness_scaled:
        plan = dataclasses.replace(plan, stiffness_scaled=True)
    if args.horizon is not None:
        plan = dataclasses.replace(plan, horizon=args.horizon)
    if args.open_loop_iterations is not None:
        plan = dataclasses.replace(plan, open_loop_iterations=args.open_loop_iterations)
    if args.steps is not None:
        overrides = {kind: dict(dict(plan.train_overrides).get(kind, ())) for kind in TRAINED_KINDS}
        for kind in overrides:
            overrides[kind]['steps'] = args.steps
        plan = dataclasses.replace(plan, train_overrides=tuple((k, tuple(v.items())) for k, v in overrides.items()))
    chain = load_plant(args.plant) if args.plant else None
    command = 'ninode ' + ' '.join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ['experiment'] else None
    try:
        with RayPool(args.address, local_workers(args)) as pool:
            plan = dataclasses.replace(plan, split=pool.cpus)
            rows = run_experiment(plan, args.out, chain, progress=not args.quiet, command=command,
                                  plant_name=args.plant, map_tasks=pool.map)
    except RayUnavailable as e:
        print(f'ninode experiment: error: {e}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('ninode experiment: interrupted (nothing is kept: run it again)', file=sys.stderr)
        return 130
    print((Path(args.out) / 'results.md').read_text())
    return 0 if rows else 1


def local_workers(args) -> int | None:
    """The local Ray instance's CPUs: --workers, 1 by default (one task at a time); None with --address."""
    return 1 if args.workers is None and args.address is None else args.workers


def out_of_range(checks) -> str | None:
    """'FLAG VALUE: expected LOW to HIGH' for the first (flag, value, low, high) whose value is given and outside
    [low, high], else None."""
    for flag, value, low, high in checks:
        if value is not None and not low <= value <= high:
            return f'{flag} {value}: expected {low} to {high}'
    return None


def run_family(args) -> int:
    """`ninode experiment family`: the plan from the flags, the experiment, its report printed."""
    if not args.family:
        print('ninode experiment: error: `family` needs --family FILE (a plant family file)', file=sys.stderr)
        return 2
    checks = (('--samples', args.samples, 1, MAX_SAMPLES), ('--family-batch', args.family_batch, 1, MAX_FAMILY_BATCH),
              ('--steps', args.steps, 0, MAX_STEPS), ('--horizon', args.horizon, 1, MAX_HORIZON))
    checks += tuple(('--seeds', seed, 0, MAX_SEED) for seed in args.seeds or ())
    problem = out_of_range(checks)
    if problem:
        print(f'ninode experiment: error: {problem}', file=sys.stderr)
        return 2
    weight = args.family_nominal_weight
    if weight is not None and not 0.0 <= weight <= 1.0:
        print(f'ninode experiment: error: --family-nominal-weight {weight}: expected 0 to 1', file=sys.stderr)
        return 2
    if args.kinds is not None and 'ninode' not in args.kinds:
        print(f'ninode experiment: error: --kinds {" ".join(args.kinds)}: `family` compares NINODEs, so the kinds '
              'include ninode', file=sys.stderr)
        return 2
    configure_jax()
    plan = QUICK_FAMILY_PLAN if args.quick else FamilyExperimentPlan()
    changes = {'kinds': None if args.kinds is None else tuple(args.kinds), 'steps': args.steps,
               'horizon': args.horizon, 'family_batch': args.family_batch, 'samples': args.samples,
               'seeds': None if args.seeds is None else tuple(args.seeds),
               'variant': 'stiffness_scaled' if args.stiffness_scaled else 'paper', 'nominal_weight': weight}
    plan = dataclasses.replace(plan, **{k: v for k, v in changes.items() if v is not None})
    try:
        run_family_experiment(args.family, args.out, plan, address=args.address, workers=local_workers(args))
    except RayUnavailable as e:
        print(f'ninode experiment: error: {e}', file=sys.stderr)
        return 2
    except SweepInterrupted as e:
        print(f'ninode experiment: {e}', file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f'ninode experiment: interrupted: the finished trials are kept in {Path(args.out) / SWEEP_DIR}; run the '
              'same command again to go on', file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f'ninode experiment: {e}', file=sys.stderr)
        return 1
    print((Path(args.out) / 'report.md').read_text())
    return 0
