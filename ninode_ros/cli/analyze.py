"""`ninode analyze SESSION.mcap [...] --out DIR`: report.md, report.json and PNG plots (sessions.analysis)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ninode_ros.model.jax_config import configure_jax
from ninode_ros.sessions.analysis import analyze_session, format_number, write_report
from ninode_ros.sessions.reader import one_line_warnings
from ninode_ros.sessions.record import AnalysisError
from ninode_ros.sessions.verify import ReplayError
from plant_sim.parameter_file import output_folder_problem


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('sessions', nargs='+', type=Path, help='recorded sessions (.mcap)')
    parser.add_argument('--out', type=Path, required=True, help='folder for report.md, report.json and the plots')
    parser.add_argument('--controller', type=Path,
                        help='controller parameter file for W (default: the one each session names)')
    parser.add_argument('--no-storage', action='store_true', help='skip W (no controller file needed)')


def run(args) -> int:
    with one_line_warnings('ninode analyze'):
        return _run(args)


def _run(args) -> int:

    configure_jax()
    if (problem := output_folder_problem(args.out)) is not None:     # before the work, not after it
        print(f'ninode analyze: --out {problem}', file=sys.stderr)
        return 2
    analyses = []
    for path in args.sessions:
        try:
            analyses.append(analyze_session(path, args.controller, use_controller=not args.no_storage))
        except (AnalysisError, ReplayError) as e:
            print(f'ninode analyze: {e}', file=sys.stderr)
            return 2
        except MemoryError:
            print(f'ninode analyze: {path}: not enough memory to analyse the session', file=sys.stderr)
            return 2
    try:
        document = write_report(analyses, args.out)
    except OSError as e:
        print(f'ninode analyze: --out {args.out}: cannot write the report ({e.strerror})', file=sys.stderr)
        return 2
    for s in document['sessions']:
        flags = [f'{name} = {s[key]}' for name, key in (('skipped', 'rejected_total'),
                                                        ('stamps backwards', 'stamps_backwards'),
                                                        ('conflicting republished', 'conflicting_republished'))
                 if s.get(key)]
        flags += [f'plant mismatch: {s["plant_mismatch"]}'] if s.get('plant_mismatch') else []
        flags += [f'certificate: {s["certificate_failure"]}'] if s.get('certificate_failure') else []
        flags += [f'plant steps: {s["plant_step_problem"]}'] if s.get('plant_step_problem') else []
        flags += [f'{s["plant_report_problem"]}'] if s.get('plant_report_problem') else []
        flags += ['incomplete file'] if s.get('incomplete') else []
        flags += [f'{len(s["file_problems"])} file problems'] if s.get('file_problems') else []
        print(f'{s["path"]}: J = {s["J"]:.6g}, |q_f|/|q_0| = {format_number(s["q_final_ratio"])}, rate = '
              f'{s["convergence_rate"]:.4g} 1/s, W rise = {format_number(s["W_max_increase"])}, '
              f'late = {s["late_ticks"]}, '
              f'dropped = {s["dropped_messages"]}' + ''.join(f'; {f}' for f in flags))
    print(f'wrote {args.out / "report.md"}, {args.out / "report.json"} and {len(document["plots"])} plots')
    return 0
