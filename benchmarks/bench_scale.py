"""How the controllers scale with the plant (prints a table; asserts nothing).

    .venv/bin/python benchmarks/bench_scale.py [--sizes 3 10 30 100] [--kinds linear_ni ninode] [--horizon 5000]
                                               [--lockstep-seconds 2] [--no-lockstep] [--realtime-seconds 10]
                                               [--no-gradient] [--no-examples] [--chain-form]

Plants: the linear chain as MJCF with n = 3, 10, 30, 100 masses (plant_sim.mjcf_chain.linear_chain_mjcf, the
3-mass values repeated, q0 a ramp; with --chain-form the same chains as chain.* plant files, k_cubic 0, simulated by
plant_sim.dynamics' chain path instead of the articulated-body tree), the 3-link arm and the 10-link beam (params/).
For each plant and controller kind (the training defaults of ninode_ros.training.engine, m = max(6, 2n), the
stiffness-scaled NINODE):
  tick p50/p99   the compiled controller step (controllers.step), 2000 calls in a loop, in this process
  grad/s         gradient steps/s of the normalised cost through the `--horizon`-step closed loop (engine.loss_and_costs
                 under jax.value_and_grad, jitted; compile time shown separately)
  lockstep/s     `ninode session --mode lockstep` steps/s (plant + controller + recorder processes) for
                 --lockstep-seconds of sim time, from the session's own summary line
  realtime       with --realtime-seconds S: `ninode session --mode realtime --duration S` at the plant's own rate
                 (500 Hz for every plant here), normal priority, with the recorder: the share of controller releases
                 on time and the node's compute p50/p99 (µs), from the session's summary line
A controller whose parameter file would exceed the file limit is reported as such (it cannot be run as a node).
"""
from __future__ import annotations

import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ninode_ros.files.controller_file import ControllerFileError, save_controller  # noqa: E402
from ninode_ros.model import controllers  # noqa: E402
from ninode_ros.model.jax_config import configure_jax  # noqa: E402
from ninode_ros.model.ninode import STIFFNESS_SCALED  # noqa: E402
from ninode_ros.training import engine  # noqa: E402
from plant_sim.chain import ChainDescription, save_chain  # noqa: E402
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness  # noqa: E402
from plant_sim.mjcf_chain import linear_chain_mjcf, repeated_chain  # noqa: E402
from plant_sim.plant_file import load_plant  # noqa: E402

TICKS = 2000


def chain_plant_file(folder: Path, n: int, chain_form: bool = False) -> Path:
    """The n-mass linear chain's plant file: MJCF (model.mjcf), or with chain_form a chain.* file of the same
    masses, springs (k_cubic 0), timestep and q0."""
    chain = repeated_chain(n)
    masses, k_linear = chain['masses'], chain['k_linear']
    q0 = [round(3.0 * (i + 1) / n, 6) for i in range(n)]
    path = folder / f'plant_chain_{n}.yaml'
    if chain_form:
        save_chain(ChainDescription(masses=tuple(masses), k_linear=tuple(k_linear), k_cubic=(0.0,) * n,
                                    damping=(0.0,) * n, timestep=0.002, initial_positions=tuple(q0),
                                    initial_velocities=(0.0,) * n), path)
        return path
    (folder / f'chain_{n}.xml').write_text(linear_chain_mjcf(masses, k_linear, 0.002, f'chain_{n}'))
    path.write_text(f'plant:\n  ros__parameters:\n    model:\n      mjcf: chain_{n}.xml\n'
                    f'      initial_positions: [{", ".join(map(repr, q0))}]\n')
    return path


def make_controller(kind: str, plant):
    overrides = STIFFNESS_SCALED if kind == 'ninode' else {}
    config = engine.controller_config(kind, plant.n, overrides)
    return engine.initial_controller(kind, config, 0, plant_eta(plant), stiffness=plant_stiffness(plant))


def tick_times(params, n: int) -> tuple[float, float]:
    prepared = controllers.prepare(params)
    step = jax.jit(lambda x2, q: controllers.step(prepared, x2, q, None, 0.002))
    x2, q = controllers.initial_state(params), jnp.full(n, 0.1)
    jax.block_until_ready(step(x2, q))
    times = []
    for _ in range(TICKS):
        start = time.perf_counter()
        x2, force = step(x2, q)
        jax.block_until_ready(force)
        times.append(time.perf_counter() - start)
    return float(np.percentile(times, 50) * 1e6), float(np.percentile(times, 99) * 1e6)


def training_gradient(kind: str, plant, horizon: int):
    """The jitted value_and_grad of the normalised training cost (engine.loss_and_costs) of a `kind` controller over
    `horizon` closed-loop steps from the plant's initial positions (the training defaults otherwise)."""
    arrays = plant_arrays(plant)
    config = engine.TrainConfig.from_dict({**engine.train_config_values(kind), 'horizon': horizon})
    q0s = np.array([plant.initial_positions])
    v0s = np.zeros_like(q0s)
    norms = engine.normalisers(arrays, q0s, v0s, config)
    return jax.jit(jax.value_and_grad(lambda p: engine.loss_and_costs(p, arrays, q0s, v0s, norms, config)[0]))


def gradient_rate(params, plant, horizon: int, repeats: int = 3) -> tuple[float, float]:
    """(compile + first call s, gradient steps/s) of training_gradient over `horizon` steps."""
    loss = training_gradient(params.kind, plant, horizon)
    start = time.perf_counter()
    jax.block_until_ready(loss(params))
    first = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(loss(params))
    return first, repeats / (time.perf_counter() - start)


def run_session(plant_file: Path, controller_file: Path, mode: str, seconds: float, folder: Path):
    """`ninode session --mode MODE` (it holds a free ROS domain of its own): (summary text, exit status)."""
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    result = subprocess.run([str(REPO / '.venv' / 'bin' / 'ninode'), 'session', '--plant', str(plant_file),
                             '--controller', str(controller_file), '--mode', mode, '--duration', str(seconds),
                             '--out', str(folder), '--name', f'{controller_file.stem}_{mode}'],
                            env=env, capture_output=True, text=True, timeout=900)
    return result.stdout, result.returncode


def lockstep_rate(plant_file: Path, controller_file: Path, seconds: float, folder: Path) -> str:
    """steps/s of `ninode session --mode lockstep`."""
    text, status = run_session(plant_file, controller_file, 'lockstep', seconds, folder)
    match = re.search(r'\((\d+) steps/s\)', text)
    return match.group(1) if match else f'failed (exit {status})'


def realtime_figures(plant_file: Path, controller_file: Path, seconds: float, folder: Path) -> str:
    """'on-time % (compute p50/p99 µs)' of `ninode session --mode realtime`."""
    text, status = run_session(plant_file, controller_file, 'realtime', seconds, folder)
    late = re.search(r'controller: (\d+) ticks, (\d+) late \(([\d.]+) %\).*?compute p50 (\d+) us / p99 (\d+) us',
                     text)
    if not late:
        return f'failed (exit {status})'
    return f'{100 - float(late.group(3)):.2f} % ({late.group(4)}/{late.group(5)})'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--sizes', type=int, nargs='+', default=[3, 10, 30, 100])
    parser.add_argument('--kinds', nargs='+', default=['linear_ni', 'ninode'], choices=['linear_ni', 'ninode', 'ppf'])
    parser.add_argument('--horizon', type=int, default=5000)
    parser.add_argument('--lockstep-seconds', type=float, default=2.0)
    parser.add_argument('--no-lockstep', action='store_true')
    parser.add_argument('--no-examples', action='store_true', help='only the chains')
    parser.add_argument('--no-gradient', action='store_true', help='skip the training gradient')
    parser.add_argument('--chain-form', action='store_true',
                        help='the chains as chain.* plant files (the pure-JAX chain path), not MJCF')
    parser.add_argument('--realtime-seconds', type=float, default=0.0,
                        help='also run a realtime session this long (default 0: none)')
    args = parser.parse_args()
    configure_jax()
    folder = Path(tempfile.mkdtemp(prefix='bench_scale_'))
    form = 'chain.*' if args.chain_form else 'MJCF'
    plant_files = [(f'chain {form}', chain_plant_file(folder, n, args.chain_form)) for n in args.sizes]
    if not args.no_examples:
        plant_files += [('arm_3link', REPO / 'params' / 'plant_arm_3link.yaml'),
                        ('beam_10link', REPO / 'params' / 'plant_beam_10link.yaml')]
    print(f'{"plant":<14} {"n":>4} {"kind":<10} {"m":>4} {"tick p50 us":>11} {"tick p99 us":>11} '
          f'{"compile s":>9} {"grad/s":>8} {"lockstep/s":>10} {"realtime on time (p50/p99 us)":>30}', flush=True)
    for name, plant_file in plant_files:
        plant = load_plant(plant_file)
        for kind in args.kinds:
            params = make_controller(kind, plant)
            m = getattr(params.config, 'm', 2 * plant.n)
            p50, p99 = tick_times(params, plant.n)
            first, rate = (math.nan, math.nan) if args.no_gradient else gradient_rate(params, plant, args.horizon)
            controller_file = folder / f'{kind}_{plant_file.stem}.yaml'
            try:
                save_controller(controller_file, params, plant=plant)
                lockstep = '-' if args.no_lockstep else lockstep_rate(plant_file, controller_file,
                                                                     args.lockstep_seconds, folder)
                realtime = '-' if not args.realtime_seconds else realtime_figures(plant_file, controller_file,
                                                                                 args.realtime_seconds, folder)
            except ControllerFileError:
                lockstep = realtime = 'file too big'
            print(f'{name:<14} {plant.n:>4} {kind:<10} {m:>4} {p50:>11.0f} {p99:>11.0f} {first:>9.1f} {rate:>8.2f} '
                  f'{lockstep:>10} {realtime:>30}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
