"""`ninode experiment family`: a NINODE trained on a family's nominal plant against the same NINODE trained on the
whole family, with the baselines (linear NI, PPF, LSTM, trained on the nominal plant), all measured on the same
held-out members of the family.

Training is a sweep (driver.run_sweep: one checkpointed trial per controller, retried when its worker dies, kept
when the same command runs again). Its trials are those of two specs the experiment writes, DIR/spec_nominal.yaml
(the nominal plant x every kind) and DIR/spec_family.yaml (the family x ninode), so `ninode sweep` on either file
trains the same controllers. The sweep's outputs are in DIR/sweep/.

The evaluation is training.robustness.family_metrics on `samples` members drawn from the family's own seed; the
training batches are drawn from (seed, step), so the evaluation members are not training members. Each controller
is also run on the nominal plant itself over the same duration. Writes DIR/report.json, DIR/report.md (the
comparison, the issue's targets as met / not met with their numbers, then every controller's member table) and
DIR/robustness.png.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import yaml

from ninode_ros.files.controller_file import load_controller
from ninode_ros.sessions.plots import plot_robustness
from ninode_ros.sweeps.driver import SweepOutcome, run_sweep
from ninode_ros.sweeps.spec import SweepSpec, load_spec
from ninode_ros.text import finite_json
from ninode_ros.training.engine import DEFAULT_NOMINAL_WEIGHT
from ninode_ros.training.experiment import TRAINED_KINDS
from ninode_ros.training.robustness import family_metrics, robustness_markdown, robustness_report, summary
from plant_sim.family import PlantFamily, check_sample_count, load_family, sample_members

SWEEP_DIR = 'sweep'
CONVERGED_RATIO = 1e-2        # |q(T)| / |q0| every certified member must reach (the family issue's target)
P95_TARGET = 0.8              # family-trained / nominal-trained 95th-percentile J, at most
NOMINAL_TARGET = 1.1          # family-trained / nominal-trained J on the nominal plant, at most


@dataclasses.dataclass(frozen=True)
class FamilyExperimentPlan:
    """kinds: trained on the nominal plant (ninode is also trained on the family); steps, horizon: the training's
    (None: each kind's default); family_batch: members per gradient step for the family-trained NINODE; seeds: one
    controller per kind and seed (no selection among them: every one is reported); samples, duration_s: the
    held-out evaluation; variant: the NINODE's, 'stiffness_scaled' or 'paper'; nominal_weight: the family-trained
    NINODE's weight of the nominal plant in every batch (engine.TrainConfig.nominal_weight)."""

    kinds: tuple = TRAINED_KINDS
    steps: int | None = None
    horizon: int | None = None
    family_batch: int = 8
    seeds: tuple = (0,)
    samples: int = 1000
    duration_s: float = 10.0
    variant: str = 'stiffness_scaled'
    nominal_weight: float = DEFAULT_NOMINAL_WEIGHT


QUICK_FAMILY_PLAN = FamilyExperimentPlan(steps=10, horizon=1000, family_batch=4, samples=100)


def write_specs(family_file, family: PlantFamily, out_dir, plan: FamilyExperimentPlan) -> SweepSpec:
    """DIR/spec_nominal.yaml and DIR/spec_family.yaml, and the sweep of both (their trials, nominal first); family is
    family_file loaded."""
    family_file = Path(family_file).resolve()
    training = {k: v for k, v in (('steps', plan.steps), ('horizon', plan.horizon)) if v is not None}
    common = {'seeds': list(plan.seeds), 'ninode_variant': plan.variant, 'training': training}
    nominal = {'plants': [str(Path(family.plant_file).resolve())], 'kinds': list(plan.kinds), **common}
    trained_on_family = {'families': [str(family_file)], 'kinds': ['ninode'], 'family_batch': plan.family_batch,
                         **common}
    if plan.nominal_weight:
        trained_on_family['training'] = {**training, 'nominal_weight': plan.nominal_weight}
    trials = []
    for name, doc in (('spec_nominal.yaml', nominal), ('spec_family.yaml', trained_on_family)):
        path = Path(out_dir) / name
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        trials += load_spec(path).trials
    return SweepSpec(f'{Path(out_dir) / "spec_nominal.yaml"} and spec_family.yaml', tuple(trials))


def controller_label(kind: str, trained_on: str, seed: int) -> str:
    """The one name of a controller in the report: kind, 'family' or 'nominal' (what it was trained on), seed."""
    return f'{kind} ({trained_on}-trained, seed {seed})'


def row_label(row: dict) -> str:
    return controller_label(row['controller'], 'family' if row['family'] is not None else 'nominal', row['seed'])


def run_family_experiment(family_file, out_dir, plan: FamilyExperimentPlan = FamilyExperimentPlan(),
                          address: str | None = None, workers: int | None = None, log=print) -> dict:
    """Train (the sweep), evaluate and write everything into out_dir (module docstring); returns the report.
    SweepInterrupted on Ctrl-C (finished trials are kept), RayUnavailable for an unreachable cluster, FamilyError
    for a family file that cannot be used, RuntimeError when a trial failed (its error is in the sweep folder)."""
    family = load_family(family_file)          # a file that cannot be used is refused before anything is written
    check_sample_count(family, plan.samples)   # and so is a held-out sample that would not fit in memory
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    spec = write_specs(family_file, family, out_dir, plan)
    outcome: SweepOutcome = run_sweep(spec, out_dir / SWEEP_DIR, address=address, workers=workers, log=log)
    if outcome.failed:
        raise RuntimeError(f'{len(outcome.failed)} training trial(s) failed ({", ".join(outcome.failed)}); see '
                           f'{out_dir / SWEEP_DIR}/trials/*/error.txt, then run the same command again')
    n_steps = round(plan.duration_s / family.nominal.timestep)
    members = sample_members(family, plan.samples)
    q0 = np.asarray(family.nominal.initial_positions)
    v0 = np.asarray(family.nominal.initial_velocities)
    results, nominal_j, files = {}, {}, {}
    for row in outcome.rows:
        label = row_label(row)
        params, _ = load_controller(out_dir / SWEEP_DIR / row['params_file'])
        results[label] = family_metrics(params, members, q0, v0, n_steps)
        nominal_j[label] = float(family_metrics(params, [family.nominal], q0, v0, n_steps)['J'][0])
        files[label] = str(Path(SWEEP_DIR) / row['params_file'])
    report = robustness_report(str(family_file), family, results, n_steps, plan.samples, plan.duration_s)
    report['plan'] = dataclasses.asdict(plan)
    for label, entry in report['controllers'].items():
        entry['params_file'] = files[label]
        entry['J_nominal_plant'] = nominal_j[label]
        entry['diverged'] = diverged_count(results[label])
    report['comparison'] = comparisons(results, nominal_j, plan.seeds)
    report['targets'] = targets(report, results)
    (out_dir / 'report.json').write_text(finite_json(report) + '\n')
    (out_dir / 'report.md').write_text(family_markdown(report, family))
    plot_robustness(out_dir / 'robustness.png', results)
    return report


def comparisons(results: dict, nominal_j: dict, seeds) -> list[dict]:
    """Per seed: the family-trained NINODE against the nominal-trained one on the same members, all of them (also
    those outside the nominal-trained one's certificate, if the family reaches softer springs); ratios < 1: the
    family-trained is better."""
    out = []
    for seed in seeds:
        family_label, nominal_label = (controller_label('ninode', t, seed) for t in ('family', 'nominal'))
        if family_label not in results or nominal_label not in results:
            continue
        f, n = results[family_label], results[nominal_label]
        entry = {'seed': int(seed), 'family_trained': family_label, 'nominal_trained': nominal_label}
        for stat in ('median', 'p95', 'worst'):
            a, b = summary(f['J'])[stat], summary(n['J'])[stat]         # over every member, the same for both
            entry[f'J_{stat}'] = [a, b, a / b]
        entry['J_nominal_plant'] = [nominal_j[family_label], nominal_j[nominal_label],
                                    nominal_j[family_label] / nominal_j[nominal_label]]
        out.append(entry)
    return out


def diverged_count(metrics: dict) -> int:
    """How many members' closed loops diverged (J not finite)."""
    return int(np.sum(~np.isfinite(metrics['J'])))


def targets(report: dict, results: dict) -> list[dict]:
    """The family issue's targets: each {'target' (what is asked), 'value' (measured), 'limit', 'met'}; and for a
    controller without a certificate, what its worst member did ('met' None: nothing is asked of it)."""
    out = []
    for label, r in results.items():
        certified = r['certified']
        if certified.any():
            worst = float(np.max(r['q_ratio'][certified]))
            out.append({'target': f'{label}: every certified member reaches |q(T)| <= {CONVERGED_RATIO:g} |q0| '
                                  f'(largest W rise {float(np.max(r["w_rise"][certified])):.3g} W(0))',
                        'value': worst, 'limit': CONVERGED_RATIO, 'met': bool(worst <= CONVERGED_RATIO)})
        else:
            finite = r['J'][np.isfinite(r['J'])]
            worst_j = float(finite.max()) if finite.size else float('nan')
            out.append({'target': f'{label} (no certificate): worst member; {diverged_count(r)} of {r["J"].size} '
                                  f'diverged, worst finite J {worst_j:.4g}',
                        'value': float(np.nanmax(r['q_ratio'])), 'limit': None, 'met': None})
    for entry in report['comparison']:
        for key, what, limit in (('J_p95', '95th-percentile J', P95_TARGET),
                                 ('J_nominal_plant', 'J on the nominal plant', NOMINAL_TARGET)):
            ratio = entry[key][2]
            out.append({'target': f'{what}, family-trained / nominal-trained NINODE (seed {entry["seed"]})',
                        'value': ratio, 'limit': limit, 'met': bool(ratio <= limit)})
    return out


def family_markdown(report: dict, family: PlantFamily) -> str:
    plan = report['plan']
    default = "each kind's default"
    lines = [f'# Nominal-trained against family-trained, on {report["samples"]} held-out members of '
             f'{report["family"]}', '',
             f'Training: {", ".join(plan["kinds"])} on the nominal plant {report["nominal_plant"]}, and ninode on the '
             f'family ({plan["family_batch"]} members per step, nominal plant weight {plan["nominal_weight"]:g}); '
             f'steps {plan["steps"] or default}, '
             f'horizon {plan["horizon"] or default}, seeds {plan["seeds"]}, NINODE variant {plan["variant"]}'
             + (' (certified against eta_S and K)' if plan['variant'] == 'stiffness_scaled' else '') + '. '
             f'Evaluation: {report["duration_s"]:g} s from q0 = {report["initial_positions"]} on members drawn from '
             f'the family\'s seed {family.seed} (not the training batches).', '']
    for entry in report['comparison']:
        lines += [f'## Family-trained against nominal-trained NINODE (seed {entry["seed"]})', '',
                  '| | family-trained | nominal-trained | ratio |', '|---|---|---|---|']
        for key, label in (('J_median', 'J median'), ('J_p95', 'J 95th percentile'), ('J_worst', 'J worst'),
                           ('J_nominal_plant', 'J on the nominal plant')):
            a, b, ratio = entry[key]
            lines.append(f'| {label} | {a:.5g} | {b:.5g} | {ratio:.3g} |')
        lines.append('')
    lines += ['## Targets', '']
    for t in report['targets']:
        if t['met'] is None:
            lines.append(f'- {t["target"]}: worst |q(T)|/|q0| {t["value"]:.3g}')
        else:
            lines.append(f'- {t["target"]}: {t["value"]:.3g}, target <= {t["limit"]:g}: '
                         f'{"met" if t["met"] else "NOT met"}')
    lines += ['', '## Every controller on the members', '']
    table = robustness_markdown(report).split('\n', 2)[2]       # without its own title line
    lines.append(table.strip())
    lines += ['', '| controller | controller file | J on the nominal plant | diverged members |', '|---|---|---|---|']
    for label, entry in report['controllers'].items():
        lines.append(f'| {label} | {entry["params_file"]} | {entry["J_nominal_plant"]:.5g} | {entry["diverged"]} |')
    return '\n'.join(lines) + '\n'

