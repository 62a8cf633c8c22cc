"""`ninode init --plant PLANT.yaml --out CONTROLLER.yaml [--kind K] [--seed N] [--m M] [--paper-variant]`: write a
randomly initialised controller, certified for the plant (margin 1 - rho for the certified kinds). A NINODE is the
stiffness-scaled variant (docs/model.md §5) unless --paper-variant asks for the paper's."""
from __future__ import annotations

import sys

from ninode_ros.cli.variant import add_variant_arguments, variant_config
from ninode_ros.files.controller_file import ControllerFileError, save_controller
from ninode_ros.model.certificate import certificate
from ninode_ros.model.controllers import init_controller
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.training.engine import MAX_SEED
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import plant_eta, plant_stiffness
from plant_sim.parameter_file import output_file_problem
from plant_sim.plant_file import files_read, load_plant

KINDS = ('ninode', 'linear_ni', 'ppf', 'lstm')
KINDS_WITH_M = ('ninode', 'linear_ni')


def add_arguments(parser) -> None:
    parser.add_argument('--plant', required=True, help='plant parameter file (node plant, namespace chain)')
    parser.add_argument('--out', required=True, help='controller parameter file to write')
    parser.add_argument('--kind', default='ninode', choices=KINDS, help='controller family (default ninode)')
    parser.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    parser.add_argument('--m', type=int, default=None,
                        help='controller state size m >= n (ninode, linear_ni; default 6)')
    add_variant_arguments(parser)


def run(args) -> int:
    configure_jax()
    if not 0 <= args.seed <= MAX_SEED:
        print(f'ninode init: --seed {args.seed}: expected 0 to {MAX_SEED}', file=sys.stderr)
        return 2
    try:
        chain = load_plant(args.plant)
    except PlantDescriptionError as e:
        print(f'ninode init: {e}', file=sys.stderr)
        return 2
    if (problem := output_file_problem(args.out, files_read(args.plant))) is not None:
        print(f'ninode init: --out {problem}', file=sys.stderr)
        return 2
    config = {'n': chain.n}
    if args.m is not None:
        if args.kind not in KINDS_WITH_M:
            print(f'ninode init: --m does not apply to {args.kind} (ppf: m = 2n; lstm: state = 2 * hidden)',
                  file=sys.stderr)
            return 2
        config['m'] = args.m
    try:
        config.update(variant_config(args, args.kind))
    except ValueError as e:
        print(f'ninode init: {e}', file=sys.stderr)
        return 2
    eta, stiffness = plant_eta(chain), plant_stiffness(chain)
    try:
        params = init_controller(args.kind, config, args.seed, eta, stiffness)
        save_controller(args.out, params, plant=chain, metadata={'created_by': 'ninode init', 'seed': args.seed})
    except (ValueError, ControllerFileError) as e:
        print(f'ninode init: {e}', file=sys.stderr)
        return 2
    except OSError as e:
        print(f'ninode init: cannot write {args.out} ({e.strerror})', file=sys.stderr)
        return 2
    cert = certificate(params, eta, stiffness)
    summary = 'no certificate (no stability guarantee)' if cert is None else \
        (f'{cert.constant} = {cert.eta:.6f}, gamma = {cert.gamma:.6f}, mu_hi = {cert.mu_hi:.6f}, '
         f'margin = {cert.margin:.6f}')
    print(f'wrote {args.out}: {args.kind} controller (seed {args.seed}); {summary}')
    return 0
