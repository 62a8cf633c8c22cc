"""`ninode demo` (what `make demo` runs): the package end to end on the paper's 3-mass chain.

1. The plant and its certificate constant eta.
2. Offline, on MuJoCo C: the committed trained NINODE (the paper's and the stiffness-scaled one) and PPF
   controllers (or, if a file is missing, a randomly initialised certified one), each for 10 s from q0 = (1, 2, 3):
   certificate, cost J, final |q|.
3. A full ROS 2 session (plant, controller and recorder as three processes, lockstep) with the trained NINODE,
   recorded to MCAP, then `ninode replay --verify` of that recording: the logged commands are reproduced offline
   from the controller file the session names.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

from ninode_ros.cli import main as ninode
from ninode_ros.files import controller_file
from ninode_ros.model import controllers
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.model.objective import Trajectory, cost
from ninode_ros.training import engine
from plant_sim.dynamics import plant_eta, plant_stiffness
from plant_sim.mujoco_plant import MujocoPlant
from plant_sim.parameter_file import output_folder_problem
from plant_sim.plant_file import load_plant

PARAMS = Path(__file__).resolve().parents[1] / 'params'
# run in this order, each from params/<name>_3mass_r1.yaml (else a random engine.NAMED_CONTROLLERS[name])
DEMO_CONTROLLERS = ('ninode', 'ninode_scaled', 'ppf')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--plant', type=Path, default=None, help='plant file (default params/plant_3mass.yaml)')
    parser.add_argument('--out', type=Path, default=Path('sessions'), help='where the demo session is recorded')
    parser.add_argument('--duration', type=float, default=10.0, help='seconds simulated in each run')
    parser.add_argument('--no-ros', action='store_true', help='skip the ROS session (offline part only)')


def params_dir() -> Path:
    """params/ of the source tree, or share/ninode_ros/params of the install prefix."""
    if (PARAMS / 'plant_3mass.yaml').is_file():
        return PARAMS
    try:
        return Path(get_package_share_directory('ninode_ros')) / 'params'
    except (PackageNotFoundError, OSError):     # AMENT_PREFIX_PATH unset (venv not activated): this install's share
        return Path(sys.prefix) / 'share' / 'ninode_ros' / 'params'


def controller_for(name: str, chain, directory: Path, seed: int = 0):
    """(params, description, path): the committed trained file params/<name>_3mass_r1.yaml, else a random certified
    controller of engine.NAMED_CONTROLLERS[name] (path None)."""

    path = directory / f'{name}_3mass_r1.yaml'
    if path.is_file():
        params, _ = controller_file.load_controller(path, plant=chain)
        return params, f'trained ({path.name})', path
    kind, config = engine.NAMED_CONTROLLERS[name]
    params = controllers.init_controller(kind, {'n': chain.n, **config}, jax.random.PRNGKey(seed), plant_eta(chain),
                                         plant_stiffness(chain))
    return params, 'randomly initialised (no trained file found)', None


def run_on_mujoco(params, chain, duration: float):
    """Closed loop on MuJoCo C with the shared controller step: (J, |q_final| / |q0|)."""
    plant = MujocoPlant(chain)
    tick, x2 = controllers.compile_tick(params, chain.timestep)   # the controller node's own compiled tick
    q0 = plant.q
    qs, vs, us = [], [], []
    for _ in range(round(duration / chain.timestep)):
        x2, force, _ = tick(x2, plant.q)
        force = np.asarray(force)
        plant.step(force)
        qs.append(plant.q)
        vs.append(plant.v)
        us.append(force)
    traj = Trajectory(q=np.array(qs), v=np.array(vs), force=np.array(us), x2=None)
    return float(cost(traj)), float(np.linalg.norm(qs[-1]) / np.linalg.norm(q0))


def run(args) -> int:
    configure_jax()
    directory = params_dir()
    plant_file = args.plant or directory / 'plant_3mass.yaml'
    chain = load_plant(plant_file)
    steps = round(args.duration / chain.timestep) if math.isfinite(args.duration) else 0
    if not (math.isfinite(args.duration) and 1 <= steps <= engine.MAX_HORIZON):
        print(f'ninode demo: error: --duration {args.duration:g}: expected seconds giving 1 to {engine.MAX_HORIZON} '
              f'steps of the plant\'s {chain.timestep:g} s timestep', file=sys.stderr)
        return 2
    if not args.no_ros and (problem := output_folder_problem(args.out)) is not None:
        print(f'ninode demo: error: --out {problem}', file=sys.stderr)
        return 2
    eta = plant_eta(chain)
    print(f'plant {plant_file}: {chain.n} masses {list(chain.masses)} kg, k_linear {list(chain.k_linear)}, '
          f'k_cubic {list(chain.k_cubic)}, eta = lambda_min(K) = {eta:.6f}, q0 = {list(chain.initial_positions)}')
    ninode_file = None
    for name in DEMO_CONTROLLERS:
        params, how, path = controller_for(name, chain, directory)
        ninode_file = path if name == 'ninode' else ninode_file
        cert = controllers.certificate(params, eta, plant_stiffness(chain))
        t0 = time.perf_counter()
        J, ratio = run_on_mujoco(params, chain, args.duration)
        print(f'{name:13s} {how}: certificate gamma = {cert.gamma:.4g}, mu_hi = {cert.mu_hi:.4g}, '
              f'margin 1 - mu_hi/(sqrt({cert.constant}) gamma) = {cert.margin:.4f} '
              f'({"holds" if cert.holds else "FAILS"}); '
              f'MuJoCo {args.duration:g} s: J = {J:.6g}, |q(T)|/|q0| = {ratio:.3g} '
              f'({time.perf_counter() - t0:.1f} s wall)', flush=True)
    if args.no_ros:
        return 0
    if ninode_file is None:   # no trained file: run the session with a random certified NINODE
        args.out.mkdir(parents=True, exist_ok=True)
        ninode_file = args.out / 'ninode_random_init.yaml'
        controller_file.save_controller(ninode_file, controller_for('ninode', chain, directory)[0], plant=chain)
    name = 'demo_' + time.strftime('%Y%m%d_%H%M%S')
    print(f'\nROS 2 session: ninode session --mode lockstep --duration {args.duration:g} --plant {plant_file} '
          f'--controller {ninode_file} --out {args.out} --name {name}', flush=True)
    status = ninode(['session', '--mode', 'lockstep', '--duration', str(args.duration), '--plant', str(plant_file),
                     '--controller', str(ninode_file), '--out', str(args.out), '--name', name])
    if status != 0:
        return status
    recording = args.out / f'{name}.mcap'
    print(f'\nninode replay {recording} --verify', flush=True)
    return ninode(['replay', str(recording), '--verify'])
