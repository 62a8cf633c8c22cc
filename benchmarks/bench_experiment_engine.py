"""The experiment on the sweep engine against the experiment in one process, in the same run.

Runs training.experiment.run_experiment on the same plan twice: (a) every training task in this process, one
population per kind (what `ninode experiment` did before it ran on Ray), and (b) on a local Ray instance with W
workers, each kind's population split into W tasks (what `ninode experiment` does now). Prints both wall times,
their ratio, and the largest relative difference of J between the two runs' rows (the members are independent, so
only the float rounding of a different population size can move them).

Default plan: the paper's six r values, all four kinds, the experiment's three NINODE initialisations, 60 gradient
steps per kind (the full run has 500), 300 open-loop iterations; --steps changes the steps. --full runs the whole
`ninode experiment paper` plan instead (500 steps, 3000 open-loop iterations, the substep check: about an hour for
both runs on a 2-core machine), --stiffness-scaled its other variant.

    .venv/bin/python benchmarks/bench_experiment_engine.py [--steps 60 | --full] [--stiffness-scaled] [--workers 2]
        [--kinds ninode lstm]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ninode_ros.model.jax_config import configure_jax  # noqa: E402

configure_jax()

from ninode_ros.sweeps.driver import RayPool  # noqa: E402
from ninode_ros.training.experiment import FULL_PLAN, TRAINED_KINDS, run_experiment  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--steps', type=int, default=60)
    parser.add_argument('--workers', type=int, default=2)
    parser.add_argument('--kinds', nargs='+', default=list(TRAINED_KINDS))
    parser.add_argument('--full', action='store_true', help="the whole plan of `ninode experiment paper`")
    parser.add_argument('--stiffness-scaled', action='store_true', help='the stiffness-scaled NINODE variant')
    parser.add_argument('--save', type=Path, default=None, help='write both runs\' rows to this JSON file')
    args = parser.parse_args()
    plan = dataclasses.replace(FULL_PLAN, kinds=tuple(args.kinds), stiffness_scaled=args.stiffness_scaled)
    if not args.full:
        overrides = tuple((kind, (('steps', args.steps),)) for kind in TRAINED_KINDS)
        plan = dataclasses.replace(plan, train_overrides=overrides, open_loop_iterations=300, substep_check=0)
    quiet = dict(progress=False, log=lambda *a: None)
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        alone = run_experiment(plan, Path(folder) / 'in_process', **quiet)
        in_process = time.perf_counter() - started
        print(f'in one process, one population per kind: {in_process:.1f} s', flush=True)
        started = time.perf_counter()
        with RayPool(workers=args.workers) as pool:
            engine = run_experiment(dataclasses.replace(plan, split=pool.cpus), Path(folder) / 'ray',
                                    map_tasks=pool.map, **quiet)
        on_ray = time.perf_counter() - started
    print(f'on Ray, {args.workers} workers, each population split in {args.workers}: {on_ray:.1f} s (Ray start '
          f'included) = {on_ray / in_process:.2f}x the in-process time')
    differences = sorted(((abs(a['J'] - b['J']) / abs(b['J']), a['controller'], a['r']) for a, b in zip(engine, alone)),
                         reverse=True)
    worst, controller, r = differences[0]
    print(f'largest relative J difference between the two runs: {worst:.2e} ({controller} at r = {r:g}) over '
          f'{len(alone)} rows; rows that differ by more than 1e-9: '
          + (', '.join(f'{c} r={r:g} ({d:.1e})' for d, c, r in differences if d > 1e-9) or 'none'))
    if args.save:
        args.save.write_text(json.dumps({'in_process': alone, 'engine': engine}, indent=1) + '\n')


if __name__ == '__main__':
    main()
