"""`ninode experiment paper --out DIR`: the paper's comparison (training.experiment) with its settings from flags;
`ninode experiment plant --plant FILE --out DIR`: the same comparison on any plant file (a chain or an MJCF model),
from r times the file's initial state. `paper --plant FILE` is accepted too and runs the same as `plant`.

The controllers are trained on the sweep engine (sweeps.driver.RayPool): each kind's population is split into one
task per CPU of a local Ray instance (--workers, default 1: one population per kind, the committed runs'
computation) or of the cluster at --address."""
from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

from ninode_ros.cli.sweep import engine_flags_error
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.sweeps.driver import RayPool, RayUnavailable
from ninode_ros.training.experiment import FULL_PLAN, QUICK_PLAN, TRAINED_KINDS, run_experiment
from plant_sim.plant_file import load_plant


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('name', choices=['paper', 'plant'],
                        help="which experiment: 'paper' (the paper's 3-mass comparison; with --plant on that plant) "
                             "or 'plant' (the same rows on the plant of --plant, required: q0 = r * its "
                             'initial_positions, qdot0 = r * its initial_velocities)')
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
                             'split into N tasks')
    parser.add_argument('--address', default=None,
                        help='train on the Ray cluster at this address (HOST:PORT) instead of a local instance')
    parser.add_argument('--quiet', action='store_true', help='no progress bars')


def run(args) -> int:
    if args.name == 'plant' and not args.plant:
        print('ninode experiment: error: `plant` needs --plant FILE (a plant parameter file)', file=sys.stderr)
        return 2
    if args.horizon is not None and args.horizon < 1:
        print(f'ninode experiment: error: --horizon {args.horizon}: must be at least 1', file=sys.stderr)
        return 2
    if args.open_loop_iterations is not None and args.open_loop_iterations < 1:
        print(f'ninode experiment: error: --open-loop-iterations {args.open_loop_iterations}: must be at least 1',
              file=sys.stderr)
        return 2
    if args.steps is not None and args.steps < 0:
        print(f'ninode experiment: error: --steps {args.steps}: must be at least 0', file=sys.stderr)
        return 2
    if args.r is not None and not all(r > 0 and r < float('inf') for r in args.r):
        print(f'ninode experiment: error: --r {args.r}: every r must be positive and finite', file=sys.stderr)
        return 2
    if (error := engine_flags_error(args)) is not None:
        print(f'ninode experiment: error: {error}', file=sys.stderr)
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
        workers = 1 if args.workers is None and args.address is None else args.workers
        with RayPool(args.address, workers) as pool:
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
