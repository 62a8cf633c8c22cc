"""Training speed: gradient steps per second through the 5000-step closed loop, for every controller kind.

For each kind (the experiment's configuration, engine.DEFAULT_CONTROLLER_CONFIGS; `ninode_scaled` = the
stiffness-scaled NINODE of `--stiffness-scaled`) it times the jitted training
update (value and gradient of J through the 5000-step rollout, clipping, Adam) for one controller and for a
population of P controllers trained side by side (the experiment trains 6 r x k initialisations per kind), after
one warm-up call (compile time reported separately). Then it prints the wall time of the full experiment as recorded
in results/paper/timings.json and results/paper_stiffness_scaled/timings.json (the two committed runs of
`ninode experiment paper`), or times the quick experiment with --quick-experiment.

--scaling P1 P2 ... times the update of each kind for each population size instead (controller-steps/s: where
batching stops paying, the step is compute-bound) and prints the compiled update's loops: the instructions of each
while body (XLA CPU runs each as one thunk per iteration, so their count per closed-loop step is the overhead a
bigger batch amortises).

    .venv/bin/python benchmarks/bench_training.py [--population 6] [--repeats 3] [--kinds ninode lstm]
    [--quick-experiment] [--scaling 1 6 18 36]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ninode_ros.model.jax_config import configure_jax  # noqa: E402

configure_jax()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ninode_ros.training import engine  # noqa: E402
from plant_sim.chain import paper_chain  # noqa: E402
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness  # noqa: E402


def update_arguments(name: str, population: int):
    """(state, plant arrays, q0s, v0s, norms, config) of the experiment's training update for `population` members."""
    kind, overrides = engine.NAMED_CONTROLLERS[name]
    chain = paper_chain()
    arrays, eta = plant_arrays(chain), plant_eta(chain)
    config = engine.TrainConfig.from_dict(engine.train_config_values(kind))
    members = [engine.initial_controller(kind, engine.controller_config(kind, chain.n, overrides), seed, eta,
                                           stiffness=plant_stiffness(chain))
               for seed in range(population)]
    state = jax.vmap(lambda p: engine.initial_member_state(p, config))(engine.stack(members))
    q0s = np.stack([[[1.0, 2.0, 3.0]]] * population)
    v0s = np.zeros_like(q0s)
    norms = np.stack([engine.normalisers(arrays, q0s[0], v0s[0], config)] * population)
    return state, arrays, q0s, v0s, norms, config


def time_updates(name: str, population: int, repeats: int) -> tuple[float, float]:
    """(compile + first call seconds, seconds per update) of the vmapped training update for `population` members."""
    state, arrays, q0s, v0s, norms, config = update_arguments(name, population)
    start = time.perf_counter()
    state = jax.block_until_ready(engine.population_step(state, arrays, q0s, v0s, norms, config))[0]
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        state = jax.block_until_ready(engine.population_step(state, arrays, q0s, v0s, norms, config))[0]
        times.append(time.perf_counter() - start)
    return first, float(np.median(times))


def while_body_sizes(name: str, population: int) -> list[int]:
    """Instructions in each while-loop body of the compiled update (largest first), from its optimised HLO text."""
    state, arrays, q0s, v0s, norms, config = update_arguments(name, population)
    text = engine.population_step.lower(state, arrays, q0s, v0s, norms, config).compile().as_text()
    bodies = set(re.findall(r'body=%?([\w.\-]+)', text))
    sizes, current = {}, None
    for line in text.splitlines():
        header = re.match(r'^%?([\w.\-]+) .*\{$', line)
        if header and header.group(1) in bodies:
            current, sizes[current] = header.group(1), 0
        elif line.startswith('}'):
            current = None
        elif current is not None and ' = ' in line:
            sizes[current] += 1
    return sorted(sizes.values(), reverse=True)


def scaling(kinds, populations, repeats: int) -> None:
    print(f'{"kind":13s} {"population":>10s} {"compile s":>10s} {"steps/s":>8s} {"ctrl-steps/s":>13s}')
    for kind in kinds:
        for population in populations:
            first, seconds = time_updates(kind, population, repeats)
            print(f'{kind:13s} {population:10d} {first:10.1f} {1 / seconds:8.3f} {population / seconds:13.3f}',
                  flush=True)
        print(f'{kind}: instructions per while body of the compiled update (population {populations[0]}): '
              f'{while_body_sizes(kind, populations[0])}', flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--population', type=int, default=6)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--kinds', nargs='+', choices=list(engine.NAMED_CONTROLLERS),
                        default=list(engine.NAMED_CONTROLLERS))
    parser.add_argument('--quick-experiment', action='store_true', help='also time `ninode experiment paper --quick`')
    parser.add_argument('--scaling', type=int, nargs='+', metavar='P',
                        help='only time each kind at these population sizes (and print its loop bodies)')
    args = parser.parse_args()
    print(f'gradient steps through the 5000-step closed loop (h = 2 ms), float64, {os.cpu_count()} CPU(s), '
          f'load average {os.getloadavg()[0]:.1f}')
    if args.scaling:
        if min(args.scaling) < 1:
            parser.error('--scaling: population sizes must be at least 1')
        scaling(args.kinds, args.scaling, args.repeats)
        return 0
    print(f'{"kind":13s} {"compile s":>10s} {"1 ctrl: steps/s":>16s} '
          f'{f"{args.population} ctrls: steps/s":>18s} {"ctrl-steps/s":>13s}')
    for kind in args.kinds:
        first, single = time_updates(kind, 1, args.repeats)
        _, batch = time_updates(kind, args.population, args.repeats)
        print(f'{kind:13s} {first:10.1f} {1 / single:16.3f} {1 / batch:18.3f} {args.population / batch:13.3f}',
              flush=True)
    for folder in ('paper', 'paper_stiffness_scaled'):
        timings_file = REPO / 'results' / folder / 'timings.json'
        if timings_file.exists():
            timings = json.loads(timings_file.read_text())
            print(f'full experiment (results/{folder}/timings.json): {timings["total_seconds"]:.0f} s wall time')
        else:
            print(f'full experiment: no results/{folder}/timings.json')
    if args.quick_experiment:
        from ninode_ros import cli

        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            cli.main(['experiment', 'paper', '--out', out, '--quick', '--quiet'])
            print(f'quick experiment: {time.perf_counter() - start:.0f} s wall time')
    return 0


if __name__ == '__main__':
    sys.exit(main())
