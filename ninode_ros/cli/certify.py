"""`ninode certify CONTROLLER.yaml --plant PLANT.yaml | --family FAMILY.yaml`: print the controller's certificate
against the plant, or against every member of a plant family (plant_sim.family: the certificate against the family's
weakest member -- for a chain the softest, whose stiffness matrix is the Loewner minimum of the family's; for an MJCF
family the corner of softest springs and heaviest bodies, whose proved bounds are below every member's -- holds for
every member).

Exit status: 0 when the certificate holds (for every member of the family); 1 when it does not (or the controller
family has none); 2 when a file is unreadable or malformed.
"""
from __future__ import annotations

import sys

from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.model.certificate import certificate, describe
from ninode_ros.model.jax_config import configure_jax
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import plant_eta, plant_stiffness
from plant_sim.family import load_family, weakest_member, weakest_member_description
from plant_sim.imperfections import NONE, ImperfectionError
from plant_sim.plant_file import load_imperfections, load_plant

EXIT_HOLDS, EXIT_FAILS, EXIT_BAD_FILE = 0, 1, 2


def add_arguments(parser) -> None:
    parser.add_argument('controller', help='controller parameter file (ninode init / ninode train output)')
    plant = parser.add_mutually_exclusive_group(required=True)
    plant.add_argument('--plant', help='plant parameter file (node plant: chain.* or model.*)')
    plant.add_argument('--family', help='plant family file (node plant_family: a nominal plant and ranges); the '
                       'certificate must hold for every member')


def run(args) -> int:
    configure_jax()

    try:
        family = load_family(args.family) if args.family else None
        chain = weakest_member(family) if family else load_plant(args.plant)
        imperfections = NONE if family else load_imperfections(args.plant, chain)
        params, metadata = load_controller(args.controller)
    except (PlantDescriptionError, ControllerFileError, ImperfectionError) as e:
        print(f'ninode certify: {e}', file=sys.stderr)
        return EXIT_BAD_FILE
    if params.config.n != chain.n:
        print(f'ninode certify: the controller is for n = {params.config.n} masses, the plant has {chain.n}',
              file=sys.stderr)
        return EXIT_BAD_FILE
    eta = plant_eta(chain)
    cert = certificate(params, eta, plant_stiffness(chain))
    print(f'controller: {args.controller} (kind {params.kind}, content hash {metadata["content_hash"][:16]})')
    if family is None:
        same_plant = metadata['plant_hash'] == chain.content_hash()
        print(f'plant:      {args.plant} (content hash {chain.content_hash()[:16]}; '
              f'{"the" if same_plant else "not the"} plant the controller was saved with)')
    else:
        ranges = '; '.join(f'{name} x [{low:g}, {high:g}]' for name, (low, high) in family.scale.items()
                           if (low, high) != (1.0, 1.0))
        print(f'family:     {args.family} (nominal plant {family.plant_file}; {ranges or "no ranges"}; checked '
              f'against its weakest member, {weakest_member_description(family)})')
    if cert is None:
        print(f'eta = {eta:.6f}')
        print(f'no certificate: a {params.kind} controller has no stability guarantee')
        return EXIT_FAILS
    name = cert.constant
    if name != 'eta':
        whose = 'family' if family else 'plant'
        print(f'eta    = {eta:.6f}   (the {whose}\'s; this stiffness-scaled NINODE is checked against {name})')
    print(f'{name:<6} = {cert.eta:.6f}')
    print(f'gamma  = {cert.gamma:.6f}')
    print(f'mu_hi  = {cert.mu_hi:.6f}')
    print(f'margin = {cert.margin:.6f}   (1 - mu_hi / (sqrt({name}) gamma))')
    if cert.holds:
        print('certificate holds: the closed loop is globally asymptotically stable'
              + (' for every member of the family' if family else ''))
        if imperfections.active:
            outside = imperfections.outside_the_theorem()
            print(f'imperfections in the plant file: {imperfections.describe()}. The guarantee covers '
                  + ('its hidden mode' if imperfections.hidden_mode is not None else 'none of them')
                  + (f', not its {", ".join(outside)}' if outside else '') + ' (docs/model.md §4.10)')
        return EXIT_HOLDS
    print(f'certificate FAILS: mu_hi >= sqrt({name}) gamma ({describe(cert)})', file=sys.stderr)
    print('certificate fails')
    return EXIT_FAILS
