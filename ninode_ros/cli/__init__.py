"""The `ninode` command: one subcommand per module of this package, each exposing `add_arguments(parser)` and
`run(args) -> int`."""
from __future__ import annotations

import argparse
import importlib
import sys

from ninode_ros.text import clip

# subcommand -> (module, one-line help). Modules are imported only when their subcommand runs.
SUBCOMMANDS = {
    'certify': ('ninode_ros.cli.certify', 'print the certificate of a controller file against a plant'),
    'init': ('ninode_ros.cli.init', 'write a randomly initialised certified controller'),
    'train': ('ninode_ros.cli.train', 'train a controller (or fine-tune from MCAP recordings)'),
    'experiment': ('ninode_ros.cli.experiment', "run the paper's comparison"),
    'session': ('ninode_ros.cli.session', 'run plant, controller and recorder as ROS 2 processes'),
    'replay': ('ninode_ros.cli.replay', 'replay a recorded session, or verify its commands offline'),
    'analyze': ('ninode_ros.cli.analyze', 'report and plots for recorded sessions'),
    'robustness': ('ninode_ros.cli.robustness', 'controllers on sampled members of a plant family'),
    'sweep': ('ninode_ros.cli.sweep', 'train a grid of controllers as Ray tasks (local or on a cluster)'),
    'demo': ('ninode_ros.cli.demo', 'the package demo (make demo)'),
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
    try:
        return int(args._run(args) or 0)
    except Exception as e:       # noqa: BLE001 -- only the project's bad-input errors end here; others re-raise
        if not is_input_error(e):
            raise
        print(f'ninode {args.command}: error: {one_line(e)}', file=sys.stderr)
        return 2


# The project's errors that mean "this input cannot be used" (each message names the file, field or number). A
# subcommand that lets one escape still ends with one line and exit 2, never a traceback.
INPUT_ERRORS = {'plant_sim.chain.PlantDescriptionError', 'plant_sim.parameter_file.ParameterFileError',
                'plant_sim.plant_report.PlantReportError', 'ninode_ros.files.controller_file.ControllerFileError',
                'ninode_ros.model.certificate.CertificateError', 'ninode_ros.sessions.reader.SessionFileError',
                'ninode_ros.sessions.schema.SessionDescriptionError', 'ninode_ros.sessions.record.AnalysisError',
                'ninode_ros.training.identification.IdentificationError',
                'ninode_ros.training.offline.OfflineTrainingError', 'ninode_ros.sessions.cdr.CdrError',
                'ninode_ros.sessions.verify.ReplayError', 'ninode_ros.cli.train.TrainConfigError',
                'ninode_ros.sessions.writer.SessionWriteError', 'ninode_ros.sweeps.spec.SweepSpecError'}
MAX_MESSAGE_CHARS = 500


def is_input_error(error: BaseException) -> bool:
    return any(f'{cls.__module__}.{cls.__qualname__}' in INPUT_ERRORS for cls in type(error).__mro__)


def one_line(error: BaseException) -> str:
    """The error's message on one line, at most MAX_MESSAGE_CHARS characters (saying how long it was)."""
    return clip(str(error), MAX_MESSAGE_CHARS, one_line=True)

