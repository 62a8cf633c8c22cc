"""`ninode session --plant P --controller C`: plant, controller and recorder as ROS 2 processes (ros.session)."""
from __future__ import annotations

import argparse
import datetime
import os
import sys
from pathlib import Path

from ninode_ros.ros.env import MAX_DOMAIN_ID, DomainInUse
from ninode_ros.ros.session import (
    argument_problem,
    claim_domain,
    controller_problem,
    run_on_domain,
    session_domain_id,
)
from plant_sim.chain import PlantDescriptionError
from plant_sim.plant_file import load_plant


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--plant', required=True, type=Path, help='plant parameter file (params/plant_3mass.yaml)')
    parser.add_argument('--controller', required=True, type=Path, help='controller parameter file')
    parser.add_argument('--duration', type=float, default=10.0, help='sim seconds to run (default 10)')
    parser.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep')
    parser.add_argument('--out', type=Path, default=Path('sessions'), help='output folder (default sessions/)')
    parser.add_argument('--name', help='session name (default session_<UTC time>); the file is <out>/<name>.mcap')
    parser.add_argument('--rate-hz', type=float, default=None,
                        help='controller rate (default 1 / plant timestep; lockstep always uses the timestep)')
    parser.add_argument('--real-time-factor', type=float, default=1.0,
                        help='realtime: sim seconds per wall second (<= 0: as fast as possible)')
    parser.add_argument('--use-sim-time', action='store_true', help='realtime: the controller ticks on /clock')
    parser.add_argument('--strict', action='store_true', help='refuse a plant other than the one the controller '
                        'was made for (content hash)')
    parser.add_argument('--allow-uncertified', action='store_true', help='run a controller without a certificate')
    parser.add_argument('--domain-id', type=int, default=None,
                        help=f'ROS_DOMAIN_ID 0..{MAX_DOMAIN_ID} (overrides the environment\'s; default: the '
                        'environment\'s, else one derived from the process id)')
    parser.add_argument('--no-wait-for-controller', dest='wait_for_controller', action='store_false',
                        help='the plant steps from the unpause on (zero force until the controller\'s first command) '
                        'instead of waiting until the controller reports ready (the default)')
    parser.add_argument('--separate-hosts', action='store_true',
                        help='run each node on a host of its own: a network namespace on a private bridge, unicast '
                        'discovery (ROS_STATIC_PEERS), no shared memory -- the multi-machine set-up rehearsed on '
                        'this one (root only)')
    parser.add_argument('--startup-timeout', type=float, default=180.0, help='s to wait for the nodes to connect')


def run(args) -> int:
    try:
        chain = load_plant(args.plant)
    except PlantDescriptionError as e:
        print(f'ninode session: --plant: {e}', file=sys.stderr)
        return 2
    if not args.controller.is_file():
        print(f'ninode session: --controller: {args.controller} does not exist', file=sys.stderr)
        return 2
    problem = argument_problem(args) or controller_problem(args.controller, chain, args.allow_uncertified)
    if problem:
        print(f'ninode session: {problem}', file=sys.stderr)
        return 2
    name = args.name or 'session_' + datetime.datetime.now(datetime.UTC).strftime('%Y%m%d_%H%M%S')
    args.out.mkdir(parents=True, exist_ok=True)
    mcap_path = args.out / f'{name}.mcap'
    if mcap_path.exists():
        print(f'ninode session: {mcap_path} exists (choose another --name)', file=sys.stderr)
        return 2
    log_dir = args.out / f'{name}.logs'
    try:
        domain_id, note = session_domain_id(args.domain_id)
    except ValueError as e:
        print(f'ninode session: {e}', file=sys.stderr)
        return 2
    if note:
        print(f'ninode session: {note}', file=sys.stderr)
    try:
        domain_id, domain_lock = claim_domain(domain_id, chosen=args.domain_id is not None
                                              or bool(os.environ.get('ROS_DOMAIN_ID', '').strip()))
    except DomainInUse as e:
        print(f'ninode session: {e}', file=sys.stderr)
        return 2
    try:
        return run_on_domain(args, chain, name, mcap_path, log_dir, domain_id)
    finally:
        domain_lock.close()
