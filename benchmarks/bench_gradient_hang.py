"""How often the NINODE gradient on a large MJCF chain never returns (prints counts; asserts nothing).

    .venv/bin/python benchmarks/bench_gradient_hang.py [--n 30] [--horizon 20] [--runs 5] [--limit 30]

Each run is a fresh process: the stiffness-scaled NINODE with the training defaults (m = 2n, rank-4 J/R above
m = 16) on bench_scale's linear MJCF chain of n masses, bench_scale.training_gradient through a `--horizon`-step
closed loop, compiled first, then called once; a call still running `--limit` seconds later counts as hung (a call
that returns takes well under a second at n = 30). Set XLA_FLAGS or edit model.jax_config to compare settings.
docs/performance.md ("A hang at n = 30") has the figures, the diagnosis (jaxlib 0.10.2's LAPACK kernels waiting
on XLA's thread pool) and the fix (no LAPACK call in a training step: plant_sim.linear_algebra).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

ONE_RUN = '''
import os, sys, tempfile, threading, time
from pathlib import Path
sys.path[:0] = [{repo!r}, {benchmarks!r}]
from ninode_ros.model.jax_config import configure_jax
configure_jax()
import jax
import bench_scale
from plant_sim.plant_file import load_plant
plant = load_plant(bench_scale.chain_plant_file(Path(tempfile.mkdtemp()), {n}))
params = bench_scale.make_controller('ninode', plant)
compiled = bench_scale.training_gradient('ninode', plant, {horizon}).lower(params).compile()
threading.Timer({limit}, lambda: (print('hung', flush=True), os._exit(0))).start()
start = time.perf_counter()
jax.block_until_ready(compiled(params))
print(f'returned {{time.perf_counter() - start:.3f}}', flush=True)
os._exit(0)
'''


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--n', type=int, default=30, help='masses in the chain (default 30)')
    parser.add_argument('--horizon', type=int, default=20, help='closed-loop steps (default 20)')
    parser.add_argument('--runs', type=int, default=5, help='fresh processes (default 5)')
    parser.add_argument('--limit', type=float, default=30.0, help='seconds a call may run (default 30)')
    args = parser.parse_args()
    code = ONE_RUN.format(repo=str(REPO), benchmarks=str(REPO / 'benchmarks'), n=args.n, horizon=args.horizon,
                          limit=args.limit)
    hung = 0
    for run in range(args.runs):
        result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                                timeout=args.limit + 600)
        outcome = (result.stdout.strip().splitlines() or [f'failed (exit {result.returncode}): '
                                                            f'{result.stderr.strip()[-300:]}'])[-1]
        hung += outcome == 'hung'
        print(f'run {run + 1}: {outcome}', flush=True)
    print(f'n = {args.n}, horizon {args.horizon}: {hung} of {args.runs} runs hung (no result after {args.limit:g} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
