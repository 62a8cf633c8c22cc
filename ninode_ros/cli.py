"""The `ninode` command: one subcommand per module, each exposing `add_arguments(parser)` and `run(args) -> int`."""
from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help). Modules are imported only when their subcommand runs.
SUBCOMMANDS = {
    'certify': ('ninode_ros.certify_cli', 'print the certificate of a controller file against a plant'),
    'init': ('ninode_ros.init_cli', 'write a randomly initialised certified controller'),
    'train': ('ninode_ros.train_cli', 'train a controller (or fine-tune from MCAP recordings)'),
    'experiment': ('ninode_ros.experiment', "run the paper's comparison"),
    'session': ('ninode_ros.session', 'run plant, controller and recorder as ROS 2 processes'),
    'replay': ('ninode_ros.replay', 'replay a recorded session, or verify its commands offline'),
    'analyze': ('ninode_ros.analysis', 'report and plots for recorded sessions'),
    'demo': ('ninode_ros.demo', 'the package demo (make demo)'),
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog='ninode', description='Certified NINODE controllers on ROS 2.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    # Only the chosen subcommand's module is imported (they pull in JAX, rclpy, matplotlib).
    chosen = next((a for a in argv if not a.startswith('-')), None)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    args = parser.parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == '__main__':
    sys.exit(main())
