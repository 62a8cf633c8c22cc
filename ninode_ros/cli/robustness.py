"""`ninode robustness --controller C [--controller C2 ...] --family F.yaml [--samples N] --out DIR`: every controller
on the same sampled members of a plant family (training.robustness), side by side.

`ninode robustness --controller C [...] --plant P.yaml --out DIR`: every controller on one plant with one imperfection
at a time (training.robustness.imperfection_sweep: sensor noise, quantisation, delay, saturation, a hidden mode --
the plant file's own hidden mode if it has one, else DEFAULT_HIDDEN_MODE on the last joint -- and all the plant
file's imperfections at once). Writes DIR/report.json
(every row), DIR/report.md (J and |q(T)|/|q0| per setting and controller, and what the theorem covers) and
DIR/imperfections.png (J against each imperfection's size).

Writes DIR/report.json (per controller: the summaries of J, |q(T)|/|q0|, the convergence rate and the largest W rise,
over the members inside the controller's certificate and over those outside it, and every member's values),
DIR/report.md (the tables) and DIR/robustness.png (the distributions). Members are drawn from the family's seed, so
two runs with the same arguments report the same numbers. The initial state is the nominal plant's.

Exit status: 0 when written; 2 for a file that cannot be read or arguments out of range (one line, nothing written).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.sessions.plots import plot_imperfections, plot_robustness
from ninode_ros.training.robustness import (
    DEFAULT_HIDDEN_MODE,
    NOISE_SEEDS,
    THEOREM_COVERS,
    family_metrics,
    imperfection_sweep,
    summary,
)
from plant_sim.chain import ChainDescription, PlantDescriptionError
from plant_sim.dynamics import plant_eta
from plant_sim.family import MAX_SAMPLES, load_family, sample_members, softest_member
from plant_sim.imperfections import HiddenMode, ImperfectionError, check_hidden_mode_step
from plant_sim.plant_file import load_imperfections, load_plant

EXIT_WRITTEN, EXIT_BAD_INPUT = 0, 2
MAX_DURATION_S = 600.0
METRICS = (('J', 'J', True), ('q_ratio', r'\|q(T)\| / \|q0\|', True), ('rate', 'convergence rate (1/s)', False),
           ('w_rise', 'largest W rise / W(0)', True))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--controller', type=Path, action='append', required=True,
                        help='controller file (repeat to compare several on the same members)')
    plants = parser.add_mutually_exclusive_group(required=True)
    plants.add_argument('--family', type=Path, help='plant family file (plant_sim.family)')
    plants.add_argument('--plant', type=Path, help='plant file: sweep sensor noise, quantisation, delay, saturation '
                        'and a hidden mode on it (plant_sim.imperfections)')
    parser.add_argument('--samples', type=int, default=1000, help='members drawn from the family (default 1000)')
    parser.add_argument('--duration', type=float, default=10.0, help='closed-loop seconds per member (default 10)')
    parser.add_argument('--out', type=Path, required=True,
                        help='folder for report.md, report.json and robustness.png (imperfections.png with --plant)')


def fail(message: str) -> int:
    print(f'ninode robustness: {message}', file=sys.stderr)
    return EXIT_BAD_INPUT


def run(args) -> int:
    configure_jax()
    if not 1 <= args.samples <= MAX_SAMPLES:
        return fail(f'--samples {args.samples}: expected 1 to {MAX_SAMPLES}')
    if not (np.isfinite(args.duration) and 0.0 < args.duration <= MAX_DURATION_S):
        return fail(f'--duration {args.duration}: expected a number of seconds in (0, {MAX_DURATION_S:g}]')
    if args.plant is not None:
        return run_imperfections(args)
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
    return write_report(args.out, report, report_markdown(report), 'robustness.png',
                        lambda path: plot_robustness(path, results))


def write_report(out: Path, report: dict, markdown: str, figure: str, plot) -> int:
    """DIR/report.json, DIR/report.md and DIR/<figure> (drawn by plot(path)); the markdown also printed."""
    out.mkdir(parents=True, exist_ok=True)
    (out / 'report.json').write_text(json.dumps(report, indent=1, allow_nan=True) + '\n')
    (out / 'report.md').write_text(markdown)
    plot(out / figure)
    print(markdown, end='')
    print(f'wrote {out / "report.md"}, report.json, {figure}')
    return EXIT_WRITTEN


def run_imperfections(args) -> int:
    """--plant: the imperfection sweep of every controller on the plant, written to args.out."""
    try:
        plant = load_plant(args.plant)
        if not isinstance(plant, ChainDescription):
            return fail(f'{args.plant}: the imperfection sweep runs on chains; MJCF plants get imperfections in the '
                        'plant node only')
        own = load_imperfections(args.plant, plant)
        controllers = [(path, load_controller(path, plant)[0]) for path in args.controller]
    except (PlantDescriptionError, ControllerFileError, ImperfectionError) as e:
        return fail(str(e))
    for path, params in controllers:
        if params.config.n != plant.n:
            return fail(f'{path}: a controller for n = {params.config.n} masses, the plant has {plant.n}')
    mode = own.hidden_mode if own.hidden_mode is not None else HiddenMode(joint=plant.n - 1, **DEFAULT_HIDDEN_MODE)
    try:
        check_hidden_mode_step(mode, plant.timestep)
    except ImperfectionError as e:
        return fail(str(e))
    n_steps = round(args.duration / plant.timestep)
    results = {str(path): imperfection_sweep(params, plant, n_steps, mode, own) for path, params in controllers}
    report = {'plant': str(args.plant), 'plant_imperfections': own.to_dict(), 'duration_s': args.duration,
              'n_steps': n_steps,
              'initial_positions': list(plant.initial_positions), 'hidden_mode': dataclasses.asdict(mode),
              'noise_seeds': NOISE_SEEDS, 'theorem_covers': THEOREM_COVERS, 'controllers': results}
    return write_report(args.out, report, imperfections_markdown(report), 'imperfections.png',
                        lambda path: plot_imperfections(path, results))


def imperfections_markdown(report: dict) -> str:
    names = list(report['controllers'])
    mode = report['hidden_mode']
    lines = [f'# Imperfections on {report["plant"]}', '',
             f'{report["duration_s"]:g} s from q0 = {report["initial_positions"]}; one imperfection at a time '
             f'(plant_sim.imperfections, the plant node\'s equations). Each cell: J (true states, delivered forces) '
             f'and |q(T)|/|q0|; noise: the median J and the worst |q(T)|/|q0| of {report["noise_seeds"]} seeds. '
             f'Hidden mode: {mode["mass"]:g} kg on joint {mode["joint"] + 1}, k = {mode["stiffness"]:g}, '
             f'c = {mode["damping"]:g}. "all": every imperfection of the plant file at once '
             f'({report["plant_imperfections"]}). '
             '"diverged": a non-finite state.', '',
             '| imperfection | value | ' + ' | '.join(Path(n).stem for n in names) + ' |',
             '|---|---|' + '---|' * len(names)]
    for i, first in enumerate(report['controllers'][names[0]]):
        cells = []
        for name in names:
            r = report['controllers'][name][i]
            cells.append(f'{r["J"]:.4g} ({r["q_ratio"]:.2g})' if r['finite'] else 'diverged')
        value = f'{first["value"]:g}'
        value = f'k = {value}' if first['imperfection'] == 'hidden_mode' else value
        lines.append(f'| {first["imperfection"]} | {value} | ' + ' | '.join(cells) + ' |')
    lines += ['', 'Saturation values are fractions of each controller\'s own peak |force| per joint in the '
              'imperfection-free loop.', '', '## What the stability theorem covers', '',
              '| imperfection | covered |', '|---|---|']
    lines += [f'| {k} | {v} |' for k, v in report['theorem_covers'].items()]
    return '\n'.join(lines) + '\n'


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
