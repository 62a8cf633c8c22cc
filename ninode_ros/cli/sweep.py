"""`ninode sweep SPEC.yaml --out DIR [--workers N | --address ADDRESS] [--retries K]`: train every trial of a sweep
spec (ninode_ros.sweeps.spec) as Ray tasks (ninode_ros.sweeps.driver). Rerunning the same command continues: the
finished trials are kept, the rest resume from their checkpoints. Exit 0 when every trial finished, 1 if one failed
(listed in DIR/results.md), 130 after Ctrl-C, 2 for a bad spec or an unreachable cluster."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ninode_ros.sweeps.driver import RayUnavailable, SweepInterrupted, run_sweep
from ninode_ros.sweeps.spec import load_spec
from plant_sim.parameter_file import output_folder_problem

MAX_WORKERS = 1024
MAX_RETRIES = 100


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('spec', help='sweep spec (YAML: plants or families, kinds, r, seeds, training)')
    parser.add_argument('--out', required=True, help='output folder (rerun with the same one to continue)')
    parser.add_argument('--workers', type=int, default=None,
                        help='CPUs of the local Ray instance, one trial each (default: all of this machine\'s)')
    parser.add_argument('--address', default=None,
                        help='join the Ray cluster at this address (`ray start --head` prints it) instead of starting '
                             'a local instance')
    parser.add_argument('--retries', type=int, default=3,
                        help='times a trial whose worker died is run again, from its last checkpoint (default 3)')


def engine_flags_error(args) -> str | None:
    """What is wrong with --workers / --address (the engine's flags, shared with `ninode experiment`), or None."""
    if args.workers is not None and args.address is not None:
        return '--workers is for the local instance; a cluster (--address) has its own'
    if args.workers is not None and not 1 <= args.workers <= MAX_WORKERS:
        return f'--workers {args.workers}: expected 1 to {MAX_WORKERS}'
    return None


def run(args) -> int:
    if (error := engine_flags_error(args)) is not None:
        print(f'ninode sweep: error: {error}', file=sys.stderr)
        return 2
    if not 0 <= args.retries <= MAX_RETRIES:
        print(f'ninode sweep: error: --retries {args.retries}: expected 0 to {MAX_RETRIES}', file=sys.stderr)
        return 2
    out = Path(args.out)
    if (problem := output_folder_problem(out)) is not None:
        print(f'ninode sweep: error: --out {problem}', file=sys.stderr)
        return 2
    spec = load_spec(args.spec)
    try:
        outcome = run_sweep(spec, out, address=args.address, workers=args.workers, retries=args.retries)
    except RayUnavailable as e:
        print(f'ninode sweep: error: {e}', file=sys.stderr)
        return 2
    except SweepInterrupted as e:
        print(f'ninode sweep: {e}', file=sys.stderr)
        return 130
    except KeyboardInterrupt:       # Ctrl-C outside the trial loop (starting or stopping Ray, the summary)
        print(f'ninode sweep: interrupted: the finished trials are in {out}; rerun the same command to run the rest',
              file=sys.stderr)
        return 130
    print(f'{len(outcome.rows)} of {len(spec.trials)} trials finished ({outcome.kept} kept from an earlier run, '
          f'{outcome.ran} run now); {len(outcome.failed)} failed. Summary: {out / "results.md"}')
    return 1 if outcome.failed else 0
