"""`ninode experiment paper --out DIR [--quick]`: the paper's comparison (docs/model.md §8), every controller at
every r; `ninode experiment plant --plant FILE --out DIR` (or `paper --plant FILE`): the same comparison on any
plant file (a chain or an MJCF model, plant_sim.plant_file.load_plant).

For each r in (1/8, 1/4, 1/2, 1, 2, 4): q0 = r (1, 2, 3), v0 = 0, x2_0 = 0, h = 2 ms, 5000 steps (10 s),
J = sum_k x_{k+1}^T x_{k+1} + 0.1 u_k^T u_k with x = (q, qdot). On another plant: q0 = r * its initial_positions,
v0 = r * its initial_velocities (the paper's chain has (1, 2, 3) and 0), h = its timestep, the cost as above (reading
'qv'). Rows:

* ninode, linear_ni, ppf, lstm: trained on J at that r (one controller per r; `inits` initialisations per r
  trained side by side in one vmapped population, the best kept), certified kinds checked after training (the NI
  controllers have m = max(6, 2n) states, controllers.make_config);
* lqr_full_state: discrete LQR on the linearised plant (lqr.linearise: the Jacobians of plant_step at the origin;
  sees q and qdot), run on the nonlinear plant; uncertified;
* lqg_output_feedback: the same LQR gain on a steady-state Kalman filter's estimate from the measured q only (the
  NINODE's information; the observer starts from x_hat = 0, its measurement noise tuned per r over decades,
  lqg.tuned_lqg), run on the nonlinear plant; uncertified;
* open_loop_optimum: the optimised force sequence, warm-started from the LQR's (the lower bound on every J);
* zero: no control.

Outputs in DIR: results.json (the rows), results.md (table, ratios to the lower bound, q_final_ratio, J against the
number of gradient steps, timings), training.json (every trained member's J at every iterate: training_curves),
trajectories.png, cost_vs_r.png, params/<kind>_r<r>.yaml (every trained controller, ROS 2 parameter files).
`--quick` trains for a few steps at two r (what the tests run); the full run is what results/paper/ holds.
`--stiffness-scaled` trains the stiffness-scaled NINODE (docs/model.md §5, certified against the plant's stiffness
matrix) in place of the paper's; results/paper_stiffness_scaled/ holds that full run.
"""
from __future__ import annotations

import dataclasses
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ninode_ros.files import controller_file
from ninode_ros.model import closed_loop, controllers, objective
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.model.ninode import STIFFNESS_SCALED
from ninode_ros.sessions import plots
from ninode_ros.text import finite_json
from ninode_ros.training import engine, lqg, lqr, open_loop
from ninode_ros.training.engine import initial_direction
from ninode_ros.training.job import evaluation_metadata
from plant_sim.chain import ChainDescription, paper_chain
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness

PAPER_R = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0)
TRAINED_KINDS = ('ninode', 'linear_ni', 'ppf', 'lstm')
REFERENCE_ROWS = ('lqr_full_state', 'lqg_output_feedback', 'open_loop_optimum', 'zero')
# What each row's controller measures and whether it carries a certificate (results.md, section "Rows").
ROW_FEEDBACK = {'ninode': 'q', 'linear_ni': 'q', 'ppf': 'q', 'lstm': 'q', 'lqr_full_state': 'q and qdot',
                'lqg_output_feedback': 'q', 'open_loop_optimum': 'nothing (a force sequence per r)',
                'zero': 'nothing'}
CERTIFIED_KINDS = ('ninode', 'linear_ni', 'ppf')
PAPER_PLANT_NAME = "the paper's 3-mass chain"


@dataclasses.dataclass(frozen=True)
class Plan:
    """What one experiment run does: the r values, the trained kinds, per-kind training overrides (merged over
    engine.DEFAULT_TRAIN_CONFIGS), the initialisations per r (seed, NINODE initial log_scale: None = the default
    engine.INITIAL_LOG_SCALE; ignored by the other kinds), the open-loop optimiser's iteration cap, whether the
    NINODE is the stiffness-scaled variant (docs/model.md §5; controller config design_stiffness = the plant's K), and
    the horizon (steps of every rollout: training, evaluation and the reference rows; a train_overrides horizon of
    a kind wins for that kind's training)."""

    r_values: tuple[float, ...] = PAPER_R
    kinds: tuple[str, ...] = TRAINED_KINDS
    train_overrides: tuple[tuple[str, tuple[tuple[str, object], ...]], ...] = ()
    inits: tuple[tuple[int, float | None], ...] = ((0, 2.5), (1, 2.5), (2, 3.0))
    open_loop_iterations: int = 3000
    trajectory_r: float = 1.0
    substep_check: int = 16
    stiffness_scaled: bool = False
    horizon: int = engine.TrainConfig().horizon
    split: int = 1

    def train_values(self, kind: str) -> dict:

        values = {'horizon': self.horizon, **engine.train_config_values(kind)}
        values.update(dict(dict(self.train_overrides).get(kind, ())))
        return values

    def controller_overrides(self, kind: str) -> dict:

        return dict(STIFFNESS_SCALED) if kind == 'ninode' and self.stiffness_scaled else {}


FULL_PLAN = Plan()
QUICK_PLAN = Plan(
    r_values=(0.25, 1.0),
    train_overrides=tuple((kind, (('steps', 40), ('warmup_steps', 5)) + ((('learning_rate', 0.06),) if kind == 'ninode'
                                                                    else ())) for kind in TRAINED_KINDS),
    inits=((0, 2.5),),
    open_loop_iterations=300,
    substep_check=0,
)


def _r_name(r: float) -> str:
    return f'{r:g}'.replace('.', 'p')


def run_experiment(plan: Plan, out_dir, chain=None, progress: bool = True, log=print,
                   command: str | None = None, plant_name: str | None = None, map_tasks=None) -> list[dict]:
    """Run the plan on `chain` (any plant description: a ChainDescription or an MjcfDescription; None = the
    paper's chain) from r times its initial state, write every output into out_dir, return the rows (also in
    results.json). plant_name (default: the paper's chain, or the description's source) is what results.md
    names. PlantDescriptionError for a plant with zero initial positions.

    map_tasks(tasks) -> results: runs a list of (function, arguments) training tasks (train_members, plan.split per
    kind) and returns their results in order; None runs them in this process (run_in_process). `ninode
    experiment` passes the sweep engine's (sweeps.driver.ray_map: one Ray task each)."""

    started = time.perf_counter()
    out_dir = Path(out_dir)
    if plant_name is None:
        plant_name = PAPER_PLANT_NAME if chain is None else str(getattr(chain, 'source', 'a chain'))
    chain = paper_chain() if chain is None else chain
    direction, v_direction = initial_direction(chain, plant_name)
    (out_dir / 'params').mkdir(parents=True, exist_ok=True)
    arrays = plant_arrays(chain)
    eta, stiffness = plant_eta(chain), plant_stiffness(chain)
    n = chain.n
    rows: list[dict] = []
    trajectories: dict = {}
    training: dict = {}
    timings: dict = {'command': command, 'plant': plant_name, 'n': n, 'timestep': float(chain.timestep),
                     'horizon': plan.horizon, 'initial_positions': direction.tolist(),
                     'initial_velocities': v_direction.tolist()}

    def add_row(r, name, j, ratio, seconds=None, params_file=None, **extra):
        rows.append({'r': float(r), 'controller': name, 'J': float(j), 'q_final_ratio': float(ratio),
                     'train_seconds': None if seconds is None else float(seconds), 'params_file': params_file,
                     **extra})

    # references: zero control, LQR, LQG, open-loop optimum
    solution = lqr.solve_lqr(arrays)
    lqr_radius = lqg.spectral_radius(lqr.closed_loop_matrix(solution))
    timings['open_loop_seconds'] = 0.0
    horizon = plan.horizon
    for r in plan.r_values:
        q0, v0 = jnp.asarray(r * direction), jnp.asarray(r * v_direction)
        zero = closed_loop.open_loop_trajectory(arrays, q0, v0, jnp.zeros((horizon, n)))
        add_row(r, 'zero', objective.cost(zero), objective.q_final_ratio(zero, q0))
        lqr_traj = lqr.lqr_rollout_jit(solution, arrays, q0, v0, n_steps=horizon)
        add_row(r, 'lqr_full_state', objective.cost(lqr_traj), objective.q_final_ratio(lqr_traj, q0),
                spectral_radius=lqr_radius)
        lqg_solution, lqg_traj, lqg_j = lqg.tuned_lqg(arrays, q0, v0, horizon, lqr_solution=solution)
        estimate_error = np.asarray(lqg_traj.x2[-1]) - np.concatenate([lqg_traj.q[-1], lqg_traj.v[-1]])
        add_row(r, 'lqg_output_feedback', lqg_j, objective.q_final_ratio(lqg_traj, q0),
                certified=None, spectral_radius=lqr_radius,
                observer_spectral_radius=lqg.spectral_radius(lqg.observer_matrix(lqg_solution)),
                final_estimate_error=float(np.linalg.norm(estimate_error)),
                process_noise=float(lqg_solution.process_noise[n, n]),
                measurement_noise=float(lqg_solution.measurement_noise[0, 0]))
        result = open_loop.optimise_forces(arrays, q0, v0, horizon, max_iterations=plan.open_loop_iterations)
        timings['open_loop_seconds'] += result.seconds
        ol_traj = closed_loop.open_loop_trajectory(arrays, q0, v0, result.forces)
        add_row(r, 'open_loop_optimum', result.J, objective.q_final_ratio(ol_traj, q0), seconds=result.seconds,
                iterations=result.iterations, grad_norm=result.grad_norm, warm_start_J=result.J_initial)
        log(f'r = {r:g}: J_zero = {rows[-4]["J"]:.6g}, J_lqr = {rows[-3]["J"]:.6g}, J_lqg = {rows[-2]["J"]:.6g}, '
            f'J_open_loop_opt = {result.J:.6g} ({result.iterations} L-BFGS iterations, {result.seconds:.1f} s)')

    # trained controllers: one population per kind (every r x every initialisation, trained side by side), split
    # into plan.split tasks per kind, all of them run by map_tasks (the engine: in this process, or Ray workers)
    populations, tasks = {}, []
    for kind in plan.kinds:
        config = engine.TrainConfig.from_dict(plan.train_values(kind))
        controller_config = engine.controller_config(kind, n, plan.controller_overrides(kind))
        uses_log_scale = kind in engine.INITIAL_LOG_SCALE
        members = [(r, seed, log_scale if uses_log_scale else None) for r in plan.r_values
                   for seed, log_scale in plan.inits]
        initial = [engine.initial_controller(kind, controller_config, seed, eta, log_scale, stiffness)
                   for _, seed, log_scale in members]
        # families with a deterministic initialisation (ppf) give identical members: train each distinct one once
        distinct = {}
        for index, ((r, _, _), params) in enumerate(zip(members, initial)):
            distinct.setdefault((r, controller_file.content_hash(params)), index)
        kept = sorted(distinct.values())
        members, initial = [members[i] for i in kept], [initial[i] for i in kept]
        states = [(np.array([r * direction]), np.array([r * v_direction])) for r, _, _ in members]
        chunks = np.array_split(np.arange(len(members)), min(max(1, plan.split), len(members)))
        populations[kind] = (config, members, [len(chunk) for chunk in chunks], uses_log_scale)
        for part, chunk in enumerate(chunks):
            tasks.append((train_members, ([initial[i] for i in chunk], arrays, [states[i] for i in chunk], config,
                                          progress, f'{kind} x{len(chunk)}'
                                          + (f' ({part + 1}/{len(chunks)})' if len(chunks) > 1 else ''))))
    outputs = iter((map_tasks or run_in_process)(tasks))
    for kind in plan.kinds:
        config, members, sizes, uses_log_scale = populations[kind]
        trained, histories, seconds = [], [], 0.0
        for _ in sizes:
            part_trained, part_histories, part_seconds = next(outputs)
            trained += part_trained
            histories += part_histories
            seconds += part_seconds
        timings[f'{kind}_train_seconds'] = seconds
        timings[f'{kind}_steps'] = config.steps
        timings[f'{kind}_population'] = len(members)
        timings[f'{kind}_tasks'] = len(sizes)
        training[kind] = training_curves(members, histories)
        for r in plan.r_values:
            candidates = []
            for index, ((r_m, seed, log_scale), params, history) in enumerate(zip(members, trained, histories)):
                if r_m == r:
                    j, ratio, traj = engine.evaluate(params, arrays, r * direction, r * v_direction, config)
                    candidates.append((j if np.isfinite(j) else np.inf, index, seed, log_scale, params, ratio, traj,
                                       history))
            j, _, seed, log_scale, params, ratio, traj, history = min(candidates, key=lambda c: c[0])
            cert = controllers.certificate(params, eta, stiffness)
            extra = {}
            if plan.substep_check > 1 and cert is not None:
                # the same controller integrated with plan.substep_check steps per sample (q still held): J should
                # not move if the trained performance is that of the continuous-time controller
                fine = closed_loop.rollout_jit(params, arrays, r * direction, r * v_direction,
                                               n_steps=config.horizon, substeps=plan.substep_check)
                extra[f'J_controller_substeps_{plan.substep_check}'] = float(objective.cost(fine))
            path = out_dir / 'params' / f'{kind}_r{_r_name(r)}.yaml'
            plant = chain.with_initial_state(r * direction, r * v_direction)
            trained_by = ('ninode experiment paper' if plant_name == PAPER_PLANT_NAME else
                          f'ninode experiment plant --plant {plant_name}')
            controller_file.save_controller(path, params, plant=plant, metadata={
                'trained_by': trained_by, 'r': float(r), 'seed': int(seed), 'steps': config.steps,
                'learning_rate': config.learning_rate, 'horizon': config.horizon, **evaluation_metadata(j, ratio),
                'best_step': int(history['best_step']),
                **({} if not uses_log_scale else {'initial_log_scale': float(
                    engine.INITIAL_LOG_SCALE[kind] if log_scale is None else log_scale)})})
            add_row(r, kind, j, ratio, seconds=seconds / len(plan.r_values),
                    params_file=str(path.relative_to(out_dir)), seed=int(seed),
                    certified=None if cert is None else bool(cert.holds),
                    certificate_margin=None if cert is None else float(cert.margin),
                    all_inits_J=[float(c[0]) for c in sorted(candidates, key=lambda c: c[1])], **extra)
            if r == plan.trajectory_r:
                trajectories[kind] = np.asarray(traj.q)
        log(f'{kind}: ' + ', '.join(f'r = {row["r"]:g}: J = {row["J"]:.6g}' for row in rows
                                    if row['controller'] == kind) + f' ({seconds:.0f} s for {len(members)} '
                                                                    f'controllers x {config.steps} steps)')

    timings['total_seconds'] = time.perf_counter() - started
    write_outputs(out_dir, rows, timings, plan, chain, trajectories, direction, training)
    return rows


def training_curves(members, histories) -> list[dict]:
    """One entry per trained member ((r, seed, log_scale) of `members`, its engine history): r, seed,
    initial_log_scale (None where the kind has none), J = the member's J (mean over its initial states; the experiment
    trains each on one) at iterates 0, 1, ..., steps: entry k is the params after k gradient steps (the last is the
    final evaluation; an undone step leaves the next iterate equal to this one), None where J was not finite,
    best_step, rollbacks, seconds (its population's wall time)."""

    curves = []
    for (r, seed, log_scale), history in zip(members, histories):
        values = [float(np.mean(costs)) for costs in history['J']] + [float(np.mean(history['final_J']))]
        curves.append({'r': float(r), 'seed': int(seed), 'initial_log_scale': None if log_scale is None
                       else float(log_scale), 'J': [j if np.isfinite(j) else None for j in values],
                       'best_step': int(history['best_step']), 'rollbacks': int(history['rollbacks']),
                       'seconds': float(history['seconds'][-1]) if history['seconds'] else 0.0})
    return curves


def best_j_curve(curves, r: float) -> np.ndarray:
    """best_j_curve(curves, r)[S] is the J the experiment would keep at r had it stopped after S gradient steps of
    the same schedule: the smallest J over every initialisation at r and every iterate 0..S (inf where none is
    finite; a shorter curve keeps its last best). One running minimum, S = 0 .. the longest curve's steps; empty
    when no curve is at r. A run with TrainConfig.steps = S has its own learning-rate schedule (the cosine decays
    over its own length), so this is the truncated run, not that one."""

    at_r = [np.array([np.inf if j is None else j for j in curve['J']], float) for curve in curves if curve['r'] == r]
    if not at_r:
        return np.zeros(0)
    length = max(len(values) for values in at_r)
    padded = [np.pad(np.minimum.accumulate(values), (0, length - len(values)), mode='edge') for values in at_r]
    return np.min(padded, axis=0)


def best_j_within(curves, r: float, steps: int) -> float:
    """best_j_curve at `steps` (its last value beyond the longest curve; inf when no curve is at r)."""

    curve = best_j_curve(curves, r)
    return float(curve[min(steps, len(curve) - 1)]) if len(curve) else np.inf


def steps_within(curves, r: float, tolerance: float, curve=None) -> int | None:
    """The fewest gradient steps after which the kept J (best_j_curve) is within `tolerance` (relative) of the whole
    run's; None when no iterate at r is finite."""

    curve = best_j_curve(curves, r) if curve is None else curve
    if not len(curve) or not np.isfinite(curve[-1]):
        return None
    return int(np.argmax(curve <= curve[-1] * (1.0 + tolerance)))


def train_members(initial, arrays, states, config, progress: bool, description: str):
    """One training task of the experiment: engine.train_population of these members, with its wall time. Returns
    (params list as numpy leaves, histories, seconds), so that it can travel from a worker process."""
    configure_jax()
    start = time.perf_counter()
    trained, histories = engine.train_population(initial, arrays, states, config, progress=progress,
                                                 description=description)
    seconds = time.perf_counter() - start
    return [jax.tree.map(np.asarray, params) for params in trained], histories, seconds


def run_in_process(tasks):
    """The engine without workers: each (function, arguments) task called here, in order."""
    return [function(*arguments) for function, arguments in tasks]


def lower_bound(rows, r):
    return next(row['J'] for row in rows if row['controller'] == 'open_loop_optimum' and row['r'] == r)


CONVERGENCE_FRACTIONS = (0.2, 0.4, 0.6, 0.8)
CONVERGENCE_TOLERANCE = 0.02


def convergence_lines(training: dict, r_values) -> list[str]:
    """results.md's section on J against the number of gradient steps (training_curves per kind)."""

    lines = ['', '## J against the number of gradient steps', '',
             'J kept at r (the best iterate over every initialisation) had training stopped after S of its steps, '
             'as a ratio to the J of the whole run: the iterates of the same run, whose learning-rate schedule was '
             f'set for the whole length. Last column: the fewest steps within {CONVERGENCE_TOLERANCE:.0%} of it.', '']
    for kind, curves in training.items():
        length = max(len(curve['J']) for curve in curves) - 1
        marks = sorted({max(1, round(length * fraction)) for fraction in CONVERGENCE_FRACTIONS})
        lines += [f'{kind}:', '', '| r | ' + ' | '.join(f'S = {s}' for s in marks)
                  + f' | steps within {CONVERGENCE_TOLERANCE:.0%} |', '|---' * (len(marks) + 2) + '|']
        for r in r_values:
            curve = best_j_curve(curves, r)
            if not len(curve):
                continue
            final = curve[-1]
            ratios = [curve[min(s, len(curve) - 1)] / final if np.isfinite(final) else np.nan for s in marks]
            needed = steps_within(curves, r, CONVERGENCE_TOLERANCE, curve)
            lines.append(f'| {r:g} | ' + ' | '.join(f'{x:.4g}' for x in ratios)
                         + f' | {"-" if needed is None else needed} |')
        lines.append('')
    return lines[:-1]


def results_markdown(rows, timings, plan: Plan, training: dict | None = None) -> str:
    r_values = sorted({row['r'] for row in rows})
    names = [k for k in TRAINED_KINDS if any(row['controller'] == k for row in rows)] + list(REFERENCE_ROWS)
    by = {(row['r'], row['controller']): row for row in rows}
    plant = timings.get('plant', PAPER_PLANT_NAME)
    h_ms = 1000.0 * timings.get('timestep', 0.002)
    horizon = timings.get('horizon', plan.horizon)
    seconds = horizon * h_ms / 1000.0
    if plant == PAPER_PLANT_NAME:
        lines = ['# NINODE paper experiment (3-mass chain, h = 2 ms, 5000 steps, Q = I, R = 0.1 I, x = (q, qdot))', '']
        if horizon != 5000:
            lines[0] = lines[0].replace('5000 steps', f'{horizon} steps')
    else:
        lines = [f'# NINODE experiment on {plant} (n = {timings.get("n")}, h = {h_ms:g} ms, {horizon} steps, Q = I, '
                 'R = 0.1 I, x = (q, qdot))', '',
                 f'Plant: {plant}. Initial states: q0 = r ({", ".join(f"{x:g}" for x in timings["initial_positions"])})'
                 f', qdot0 = r ({", ".join(f"{x:g}" for x in timings["initial_velocities"])}).', '']
    if plan.stiffness_scaled:
        lines += ['NINODE: the stiffness-scaled variant (docs/model.md §5): C2 = K_c^{1/2} C_bar2 with K_c = K, '
                  'the plant\'s stiffness matrix; certified by mu_hi < sqrt(eta_S) gamma, '
                  'eta_S = lambda_min(K_c^-1/2 K K_c^-1/2) (= 1 on this plant).', '']
    lines += ['## Final cost J', '', '| r | ' + ' | '.join(names) + ' |', '|---' * (len(names) + 1) + '|']
    for r in r_values:
        lines.append(f'| {r:g} | ' + ' | '.join(f'{by[(r, k)]["J"]:.5g}' if (r, k) in by else '-' for k in names)
                     + ' |')
    lines += ['', '## J / J(open-loop optimum)', '', '| r | ' + ' | '.join(names) + ' |',
              '|---' * (len(names) + 1) + '|']
    for r in r_values:
        bound = lower_bound(rows, r)
        lines.append(f'| {r:g} | ' + ' | '.join(f'{by[(r, k)]["J"] / bound:.4g}' if (r, k) in by else '-'
                                                 for k in names) + ' |')
    lines += ['', f'## |q({seconds:g} s)| / |q0|', '', '| r | ' + ' | '.join(names) + ' |',
              '|---' * (len(names) + 1) + '|']
    for r in r_values:
        lines.append(f'| {r:g} | ' + ' | '.join(f'{by[(r, k)]["q_final_ratio"]:.3g}' if (r, k) in by else '-'
                                                 for k in names) + ' |')
    certified = [row for row in rows if row.get('certified') is not None]
    substep_key = f'J_controller_substeps_{plan.substep_check}'
    lines += ['', '## Certificates (margin = 1 - mu_hi / (sqrt(eta) gamma) > 0'
              + (', with eta_S for the NINODE)' if plan.stiffness_scaled else ')'), '']
    if plan.substep_check > 1:
        lines += [f'J(substeps) = J with the controller integrated in {plan.substep_check} steps per {h_ms:g} ms '
                  'sample (q held): a check that the trained performance is that of the continuous-time controller, '
                  'not a step-size artefact.', '']
    lines += ['| r | controller | certified | margin | J | J(substeps) | params file |',
              '|---|---|---|---|---|---|---|']
    for row in sorted(certified, key=lambda row: (row['controller'], row['r'])):
        fine = f'{row[substep_key]:.6g}' if substep_key in row else '-'
        lines.append(f'| {row["r"]:g} | {row["controller"]} | {row["certified"]} | {row["certificate_margin"]:.4g} '
                     f'| {row["J"]:.6g} | {fine} | {row["params_file"]} |')
    lines += ['', '## Rows', '', '| controller | measures | certified |', '|---|---|---|']
    for name in names:
        if name in CERTIFIED_KINDS:
            status = 'yes: certificate checked after training (above)'
        elif name in ('open_loop_optimum', 'zero'):
            status = '- (no feedback)'
        else:
            status = 'no (uncertified)'
        lines.append(f'| {name} | {ROW_FEEDBACK.get(name, "?")} | {status} |')
    if training:
        lines += convergence_lines(training, r_values)
    lqg_rows = [row for row in rows if row['controller'] == 'lqg_output_feedback']
    if lqg_rows:
        row = lqg_rows[0]
        lines += ['', f'lqg_output_feedback: the LQR gain on a steady-state Kalman filter of the linearised plant '
                  f'(W = {row["process_noise"]:g} I on qdot, V = {row["measurement_noise"]:g} I on q; estimate '
                  f'x_hat_0 = 0): spectral radius of A (I - L C) {row["observer_spectral_radius"]:.4g}, of A - B K '
                  f'{row["spectral_radius"]:.4g}.']
    lines += ['', '## Run', '']
    for kind in plan.kinds:
        if f'{kind}_train_seconds' in timings:
            per_r = timings[f'{kind}_population'] // len(plan.r_values)
            tasks = timings.get(f'{kind}_tasks', 1)
            split = f' in {tasks} tasks' if tasks > 1 else ''
            lines.append(f'- {kind}: {timings[f"{kind}_population"]} controllers trained side by side{split} ({per_r} '
                         f'initialisation(s) per r, the best per r kept) x {timings[f"{kind}_steps"]} gradient steps '
                         f'in {timings[f"{kind}_train_seconds"]:.0f} s of task time (train_seconds of a row = this / '
                         'number of r)')
    lines.append(f'- open-loop optimum (L-BFGS, <= {plan.open_loop_iterations} iterations per r): '
                 f'{timings["open_loop_seconds"]:.0f} s')
    lines.append(f'- total wall time: {timings["total_seconds"]:.0f} s on {platform.machine()} '
                 f'({os.cpu_count()} CPUs)')
    if timings.get('command'):
        lines.append(f'- command: `{timings["command"]}`')
    return '\n'.join(lines) + '\n'


def write_outputs(out_dir: Path, rows, timings, plan: Plan, chain, trajectories, direction=None,
                  training: dict | None = None) -> None:
    """results.json, timings.json, training.json (where `training` is given: training_curves per kind), results.md
    and the two figures; direction: the q0 of r = 1 (default (1, .., n))."""
    (out_dir / 'results.json').write_text(finite_json(rows) + '\n')
    (out_dir / 'timings.json').write_text(finite_json(timings) + '\n')
    if training is not None:
        (out_dir / 'training.json').write_text(finite_json(training, indent=None) + '\n')
    (out_dir / 'results.md').write_text(results_markdown(rows, timings, plan, training))
    direction = engine.paper_direction(chain.n) if direction is None else np.asarray(direction, float)
    q0 = plan.trajectory_r * direction
    shown = {k: trajectories[k] for k in ('lstm', 'ninode') if k in trajectories}
    unit = 'm' if isinstance(chain, ChainDescription) else 'm or rad'     # an MJCF plant's joints: slide or hinge
    if shown:
        plots.plot_trajectories(out_dir / 'trajectories.png', chain.timestep, q0, shown, plan.trajectory_r, unit=unit)
    plots.plot_cost_vs_r(out_dir / 'cost_vs_r.png', rows, extra=('lqr_full_state', 'lqg_output_feedback'),
                         direction=direction)


