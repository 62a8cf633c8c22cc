"""`ninode robustness --controller C [--controller C2 ...] --family F.yaml [--samples N] --out DIR`: every controller
on the same sampled members of a plant family (training.robustness), side by side.

Writes DIR/report.json (per controller: the summaries of J, |q(T)|/|q0|, the convergence rate and the largest W rise,
over the members inside the controller's certificate and over those outside it, and every member's values),
DIR/report.md (the tables) and DIR/robustness.png (the distributions). Members are drawn from the family's seed, so
two runs with the same arguments report the same numbers. The initial state is the nominal plant's.

Exit status: 0 when written; 2 for a file that cannot be read or arguments out of range (one line, nothing written).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.sessions.plots import plot_robustness
from ninode_ros.training.robustness import family_metrics, summary
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import plant_eta
from plant_sim.family import MAX_SAMPLES, load_family, sample_members, softest_member

EXIT_WRITTEN, EXIT_BAD_INPUT = 0, 2
MAX_DURATION_S = 600.0
METRICS = (('J', 'J', True), ('q_ratio', r'\|q(T)\| / \|q0\|', True), ('rate', 'convergence rate (1/s)', False),
           ('w_rise', 'largest W rise / W(0)', True))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--controller', type=Path, action='append', required=True,
                        help='controller file (repeat to compare several on the same members)')
    parser.add_argument('--family', type=Path, required=True, help='plant family file (plant_sim.family)')
    parser.add_argument('--samples', type=int, default=1000, help='members drawn from the family (default 1000)')
    parser.add_argument('--duration', type=float, default=10.0, help='closed-loop seconds per member (default 10)')
    parser.add_argument('--out', type=Path, required=True, help='folder for report.md, report.json, robustness.png')


def fail(message: str) -> int:
    print(f'ninode robustness: {message}', file=sys.stderr)
    return EXIT_BAD_INPUT


def run(args) -> int:
    configure_jax()
    if not 1 <= args.samples <= MAX_SAMPLES:
        return fail(f'--samples {args.samples}: expected 1 to {MAX_SAMPLES}')
    if not (np.isfinite(args.duration) and 0.0 < args.duration <= MAX_DURATION_S):
        return fail(f'--duration {args.duration}: expected a number of seconds in (0, {MAX_DURATION_S:g}]')
    try:
        family = load_family(args.family)
        controllers = [(path, load_controller(path)[0]) for path in args.controller]
    except (PlantDescriptionError, ControllerFileError) as e:
        return fail(str(e))
    for path, params in controllers:
        if params.config.n != family.n:
            return fail(f'{path}: a controller for n = {params.config.n} masses, the family has {family.n}')
    n_steps = round(args.duration / family.nominal.timestep)
    members = sample_members(family, args.samples)
    q0, v0 = np.asarray(family.nominal.initial_positions), np.asarray(family.nominal.initial_velocities)
    try:
        results = {str(path): family_metrics(params, members, q0, v0, n_steps) for path, params in controllers}
    except ValueError as e:
        return fail(str(e))
    report = robustness_report(args, family, results, n_steps)
    args.out.mkdir(parents=True, exist_ok=True)
    markdown = report_markdown(report)
    (args.out / 'report.json').write_text(json.dumps(report, indent=1, allow_nan=True) + '\n')
    (args.out / 'report.md').write_text(markdown)
    plot_robustness(args.out / 'robustness.png', results)
    print(markdown, end='')
    print(f'wrote {args.out / "report.md"}, report.json, robustness.png')
    return EXIT_WRITTEN


def robustness_report(args, family, results: dict, n_steps: int) -> dict:
    controllers = {}
    for name, r in results.items():
        certified = r['certified']
        entry = {'members_certified': int(certified.sum()), 'members_outside': int((~certified).sum())}
        for key, _, larger_is_worse in METRICS:
            entry[key] = {'certified': summary(r[key], certified, larger_is_worse),
                          'outside': summary(r[key], ~certified, larger_is_worse)}
        entry['members'] = {key: [float(x) for x in r[key]] for key in ('J', 'q_ratio', 'rate', 'w_rise', 'eta')}
        entry['members']['certified'] = [bool(x) for x in certified]
        controllers[name] = entry
    return {'family': str(args.family), 'nominal_plant': str(family.plant_file), 'seed': family.seed,
            'scale': {k: list(v) for k, v in family.scale.items()}, 'samples': args.samples,
            'eta_family': plant_eta(softest_member(family)), 'duration_s': args.duration, 'n_steps': n_steps,
            'initial_positions': list(family.nominal.initial_positions), 'controllers': controllers}


def report_markdown(report: dict) -> str:
    lines = [f'# Robustness over {report["samples"]} members of {report["family"]}', '',
             f'Nominal plant {report["nominal_plant"]}; ranges {report["scale"]}; seed {report["seed"]}; '
             f'eta_family = {report["eta_family"]:.6g}; {report["duration_s"]:g} s from q0 = '
             f'{report["initial_positions"]}.', '',
             '| controller | members (certified / outside) | metric | median | p95 | worst | outside: worst |',
             '|---|---|---|---|---|---|---|']
    for name, entry in report['controllers'].items():
        counts = f'{entry["members_certified"]} / {entry["members_outside"]}'
        for key, label, _ in METRICS:
            s, o = entry[key]['certified'], entry[key]['outside']
            lines.append(f'| {Path(name).name} | {counts} | {label} | {s["median"]:.4g} | {s["p95"]:.4g} | '
                         f'{s["worst"]:.4g} | {o["worst"]:.4g} |')
    lines += ['', 'p95: the 95th percentile (for the rate, the 5th: 95 % of members converge faster); worst: the '
              'largest (for the rate, the smallest). "certified": members inside the controller\'s certificate; an '
              'uncertified controller (LSTM) has every member outside.', '']
    return '\n'.join(lines)
