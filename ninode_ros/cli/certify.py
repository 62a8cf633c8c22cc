"""`ninode certify CONTROLLER.yaml --plant PLANT.yaml`: print the controller's certificate against the plant.

Exit status: 0 when the certificate holds; 1 when it does not (or the controller family has none); 2 when a file is
unreadable or malformed.
"""
from __future__ import annotations

import sys

from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.model.certificate import certificate, describe
from ninode_ros.model.jax_config import configure_jax
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import plant_eta, plant_stiffness
from plant_sim.plant_file import load_plant

EXIT_HOLDS, EXIT_FAILS, EXIT_BAD_FILE = 0, 1, 2


def add_arguments(parser) -> None:
    parser.add_argument('controller', help='controller parameter file (ninode init / ninode train output)')
    parser.add_argument('--plant', required=True, help='plant parameter file (node plant, namespace chain)')


def run(args) -> int:
    configure_jax()

    try:
        chain = load_plant(args.plant)
        params, metadata = load_controller(args.controller)
    except (PlantDescriptionError, ControllerFileError) as e:
        print(f'ninode certify: {e}', file=sys.stderr)
        return EXIT_BAD_FILE
    if params.config.n != chain.n:
        print(f'ninode certify: the controller is for n = {params.config.n} masses, the plant has {chain.n}',
              file=sys.stderr)
        return EXIT_BAD_FILE
    eta = plant_eta(chain)
    cert = certificate(params, eta, plant_stiffness(chain))
    print(f'controller: {args.controller} (kind {params.kind}, content hash {metadata["content_hash"][:16]})')
    same_plant = metadata['plant_hash'] == chain.content_hash()
    print(f'plant:      {args.plant} (content hash {chain.content_hash()[:16]}; '
          f'{"the" if same_plant else "not the"} plant the controller was saved with)')
    if cert is None:
        print(f'eta = {eta:.6f}')
        print(f'no certificate: a {params.kind} controller has no stability guarantee')
        return EXIT_FAILS
    name = cert.constant
    if name != 'eta':
        print(f'eta    = {eta:.6f}   (the plant\'s; this stiffness-scaled NINODE is checked against {name})')
    print(f'{name:<6} = {cert.eta:.6f}')
    print(f'gamma  = {cert.gamma:.6f}')
    print(f'mu_hi  = {cert.mu_hi:.6f}')
    print(f'margin = {cert.margin:.6f}   (1 - mu_hi / (sqrt({name}) gamma))')
    if cert.holds:
        print('certificate holds: the closed loop is globally asymptotically stable')
        return EXIT_HOLDS
    print(f'certificate FAILS: mu_hi >= sqrt({name}) gamma ({describe(cert)})', file=sys.stderr)
    print('certificate fails')
    return EXIT_FAILS
