"""Sweep throughput on the local Ray engine: trials per hour against the number of workers.

Runs `ninode sweep SPEC --out <fresh folder> --workers W` for each W (default 1 and 2; default spec
params/sweep_example.yaml: 2 plants x 2 kinds x 2 seeds, 40 gradient steps through the 5000-step loop) and prints,
per W: the wall time, trials per hour, the ratio to W = 1 measured in the same run, the time to the first finished
trial (Ray's start plus the first compile), and the mean and spread of the trials' own training seconds (which
include each worker's compile; the compilation cache in the sweep's folder is empty at the start of every run).
Then, with --rerun, the same command again into the last folder: every trial is kept and nothing is trained.

    .venv/bin/python benchmarks/bench_sweep.py [--spec params/sweep_example.yaml] [--workers 1 2] [--rerun]
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run(spec: Path, out: Path, workers: int) -> dict:
    started = time.perf_counter()
    first = None
    process = subprocess.Popen([sys.executable, '-m', 'ninode_ros.cli', 'sweep', str(spec), '--out', str(out),
                                '--workers', str(workers)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    for line in process.stdout:
        if first is None and re.match(r'\[1/\d+\]', line):
            first = time.perf_counter() - started
    if process.wait() != 0:
        raise SystemExit(f'bench_sweep: the sweep with {workers} workers exited {process.returncode}')
    wall = time.perf_counter() - started
    rows = json.loads((out / 'results.json').read_text())
    seconds = [row['train_seconds'] for row in rows]
    return {'workers': workers, 'trials': len(rows), 'wall_s': wall, 'first_s': first,
            'trials_per_hour': 3600.0 * len(rows) / wall, 'train_s': seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--spec', type=Path, default=REPO / 'params' / 'sweep_example.yaml')
    parser.add_argument('--workers', type=int, nargs='+', default=[1, 2])
    parser.add_argument('--rerun', action='store_true', help='then rerun into the last folder (all kept)')
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as folder:
        for workers in args.workers:
            out = Path(folder) / f'w{workers}'
            results.append(run(args.spec, out, workers))
            r = results[-1]
            print(f'{workers} worker(s): {r["trials"]} trials in {r["wall_s"]:.1f} s = {r["trials_per_hour"]:.0f} '
                  f'trials/hour ({r["trials_per_hour"] / results[0]["trials_per_hour"]:.2f}x the first), first '
                  f'trial after {r["first_s"]:.1f} s, trial training {min(r["train_s"]):.1f}-{max(r["train_s"]):.1f} s '
                  f'(mean {sum(r["train_s"]) / len(r["train_s"]):.1f})', flush=True)
        if args.rerun:
            started = time.perf_counter()
            subprocess.run([sys.executable, '-m', 'ninode_ros.cli', 'sweep', str(args.spec), '--out', str(out)],
                           cwd=REPO, check=True, capture_output=True)
            print(f'rerun into the finished folder: {time.perf_counter() - started:.1f} s (every trial kept)')


if __name__ == '__main__':
    main()
