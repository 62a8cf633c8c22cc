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
import sys
from pathlib import Path

import numpy as np

from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.sessions.plots import plot_imperfections, plot_robustness
from ninode_ros.text import finite_json
from ninode_ros.training.engine import MAX_HORIZON
from ninode_ros.training.robustness import (
    DEFAULT_HIDDEN_MODE,
    NOISE_SEEDS,
    RATE_WINDOW_S,
    THEOREM_COVERS,
    family_metrics,
    imperfection_sweep,
    rate_window_steps,
    robustness_markdown,
    robustness_report,
)
from plant_sim.chain import PlantDescriptionError
from plant_sim.family import MAX_SAMPLES, load_family, sample_members
from plant_sim.imperfections import HiddenMode, ImperfectionError, check_hidden_mode_step
from plant_sim.parameter_file import output_folder_problem, same_file
from plant_sim.plant_file import load_imperfections, load_plant

EXIT_WRITTEN, EXIT_BAD_INPUT = 0, 2
MAX_DURATION_S = 600.0
MIN_STEPS = 10                    # closed-loop steps per member, at the plant's timestep
MAX_MEMBER_STEPS = 200_000_000    # over all members: 40x the default 1000 members x 10 s at 2 ms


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


def steps_problem(duration: float, timestep: float, samples: int, rate_windows: bool = False) -> str | None:
    """Why `duration` s of closed loop per member cannot be run (None if it can): fewer than MIN_STEPS steps of the
    plant's timestep, more than engine.MAX_HORIZON (each member's trajectory is kept), or more than MAX_MEMBER_STEPS
    closed-loop steps over all `samples` members (hours of computing); with rate_windows (the family report, which
    fits a convergence rate), shorter than the two RATE_WINDOW_S windows that fit needs."""
    n_steps = round(duration / timestep)
    if not MIN_STEPS <= n_steps <= MAX_HORIZON:
        return (f'--duration {duration:g}: {n_steps} steps of the plant\'s {timestep:g} s timestep; expected '
                f'{MIN_STEPS} to {MAX_HORIZON}')
    window = rate_window_steps(timestep)
    if rate_windows and n_steps < 2 * window:
        return (f'--duration {duration:g}: the convergence rate is fitted over {RATE_WINDOW_S:g} s windows and needs '
                f'at least two ({2 * window * timestep:g} s, {2 * window} steps of the plant\'s {timestep:g} s)')
    if samples * n_steps > MAX_MEMBER_STEPS:
        return (f'--samples {samples} x --duration {duration:g} s = {samples * n_steps:.3g} closed-loop steps, more '
                f'than {MAX_MEMBER_STEPS:.0e}')
    return None


def controllers_problem(paths) -> str | None:
    """Why the --controller list cannot be one report (None if it can): a file given twice (however spelt; the
    report is keyed by controller and kept one of them silently) or two files with one name (the tables label a
    column by the file's name without its extension)."""
    seen = {}
    for path in paths:
        for other in seen.values():
            if same_file(path, other):
                return f'--controller {path}: given twice (as {other})'
        if Path(path).stem in seen:
            return (f'--controller {path} and {seen[Path(path).stem]}: two files named {Path(path).stem}; the '
                    'report labels each controller by its file name (rename one)')
        seen[Path(path).stem] = path
    return None


def fail(message: str) -> int:
    print(f'ninode robustness: {message}', file=sys.stderr)
    return EXIT_BAD_INPUT


def run(args) -> int:
    configure_jax()
    if not 1 <= args.samples <= MAX_SAMPLES:
        return fail(f'--samples {args.samples}: expected 1 to {MAX_SAMPLES}')
    if not (np.isfinite(args.duration) and 0.0 < args.duration <= MAX_DURATION_S):
        return fail(f'--duration {args.duration}: expected a number of seconds in (0, {MAX_DURATION_S:g}]')
    if (problem := output_folder_problem(args.out)) is not None:
        return fail(f'--out {problem}')
    if (problem := controllers_problem(args.controller)) is not None:
        return fail(problem)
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
    if (problem := steps_problem(args.duration, family.nominal.timestep, args.samples, rate_windows=True)) is not None:
        return fail(problem)
    n_steps = round(args.duration / family.nominal.timestep)
    try:
        members = sample_members(family, args.samples)
    except PlantDescriptionError as e:       # FamilyError: more members than fit in memory
        return fail(f'--samples {args.samples}: {e}')
    q0, v0 = np.asarray(family.nominal.initial_positions), np.asarray(family.nominal.initial_velocities)
    try:
        results = {str(path): family_metrics(params, members, q0, v0, n_steps) for path, params in controllers}
    except ValueError as e:
        return fail(str(e))
    report = robustness_report(str(args.family), family, results, n_steps, args.samples, args.duration)
    return write_report(args.out, report, robustness_markdown(report), 'robustness.png',
                        lambda path: plot_robustness(path, results))


def write_report(out: Path, report: dict, markdown: str, figure: str, plot) -> int:
    """DIR/report.json, DIR/report.md and DIR/<figure> (drawn by plot(path)); the markdown also printed."""
    out.mkdir(parents=True, exist_ok=True)
    (out / 'report.json').write_text(finite_json(report) + '\n')
    (out / 'report.md').write_text(markdown)
    plot(out / figure)
    print(markdown, end='')
    print(f'wrote {out / "report.md"}, report.json, {figure}')
    return EXIT_WRITTEN


def run_imperfections(args) -> int:
    """--plant: the imperfection sweep of every controller on the plant, written to args.out."""
    try:
        plant = load_plant(args.plant)
    except PlantDescriptionError as e:
        return fail(str(e))
    if (problem := steps_problem(args.duration, plant.timestep, 1)) is not None:
        return fail(problem)
    try:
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
