"""Which NINODE `ninode init` and `ninode train` make: the stiffness-scaled variant by default (docs/model.md §5;
every plant this project loads gives its certified K), the paper's with --paper-variant."""
from __future__ import annotations

import argparse

from ninode_ros.model.ninode import STIFFNESS_SCALED


def add_variant_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument('--stiffness-scaled', action='store_true',
                       help='ninode: the stiffness-scaled variant, certified against the plant\'s K (docs/model.md §5; '
                       'the default for --kind ninode)')
    group.add_argument('--paper-variant', action='store_true',
                       help='ninode: the paper\'s NINODE, certified against eta alone (docs/model.md §3)')


def variant_config(args, kind: str) -> dict:
    """The controller config fields the variant sets: ninode.STIFFNESS_SCALED for --kind ninode without
    --paper-variant, else none. ValueError (the message names the flag) for --stiffness-scaled or --paper-variant
    with another kind."""
    if kind != 'ninode':
        for flag in ('stiffness_scaled', 'paper_variant'):
            if getattr(args, flag):
                raise ValueError(f'--{flag.replace("_", "-")} is for --kind ninode, not {kind}')
        return {}
    return {} if args.paper_variant else dict(STIFFNESS_SCALED)
