"""A controller on many members of a plant family at once: the closed loops vmapped over plants, and what they did.

`family_metrics(params, members, q0, v0, n_steps)` runs `closed_loop.rollout` -- the one rollout of training, the
experiment and replay -- for every member (chains or MJCF members, stacked by plant_sim.batches.stacked_plants and
vmapped, in batches of BATCH_MEMBERS so memory stays ~ BATCH_MEMBERS x n_steps states), and returns per member:

* J (objective.cost, the training cost) and |q(T)| / |q0| (objective.q_final_ratio);
* the fitted convergence rate: minus the least-squares slope of log max|q| over consecutive 1 s windows (1/s;
  positive = converging; the window maximum makes it independent of the oscillation's phase);
* the largest rise of W = H1 + H2 - q^T C2 (certified_loop.lyapunov, Theorem 2's Lyapunov function) between two
  consecutive samples, relative to W(0) (NaN for the LSTM, which has no storage). The theorem is about the
  continuous-time loop; the sampled loop (RK4 controller step, ZOH, semi-implicit plant step) follows it to the
  integrator's accuracy, so a small positive rise is integration error, not a broken certificate;
* whether the member is inside the certificate (certificate.certificate against the member's own eta and K).

`summary` reduces one metric to median, 95th percentile and worst over a subset of members.

`imperfection_sweep(params, plant, n_steps, hidden_mode)` runs one plant with one imperfection at a time (sensor
noise, quantisation, delay, saturation, a hidden mode: plant_sim.imperfections, the plant node's equations) and
returns J and |q(T)|/|q0| per setting; THEOREM_COVERS says which of them the stability theorem covers.
"""
from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ninode_ros.model import certificate as certificate_module
from ninode_ros.model import objective
from ninode_ros.model.certified_loop import lyapunov
from ninode_ros.model.closed_loop import imperfect_rollout_jit, rollout
from plant_sim import imperfections as imp
from plant_sim.batches import member_axes, stacked_plants
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness
from plant_sim.family import weakest_member

BATCH_MEMBERS = 100
RATE_WINDOW_S = 1.0


def rate_window_steps(timestep: float) -> int:
    """The steps of one RATE_WINDOW_S window of the convergence-rate fit (at least 1); the fit needs two windows,
    so family_metrics refuses fewer than 2 * rate_window_steps(timestep) steps."""
    return max(1, round(RATE_WINDOW_S / timestep))


@partial(jax.jit, static_argnames=('n_steps', 'window'))
def _batch_metrics(params, plants, q0, v0, n_steps: int, window: int):
    def one(plant):
        traj = rollout(params, plant, q0, v0, n_steps)
        j = objective.cost(traj)
        ratio = objective.q_final_ratio(traj, q0)
        windows = n_steps // window
        peaks = jnp.max(jnp.linalg.norm(traj.q[:windows * window], axis=-1).reshape(windows, window), axis=1)
        t = (jnp.arange(windows) + 0.5) * window * plants.timestep
        log_peaks = jnp.log(jnp.maximum(peaks, 1e-300))
        slope = jnp.sum((t - t.mean()) * (log_peaks - log_peaks.mean())) / jnp.sum((t - t.mean()) ** 2)
        if params.kind in certificate_module.UNCERTIFIED_KINDS:
            rise = jnp.nan
        else:
            x2_0 = jnp.zeros(params.config.state_dim)
            qs = jnp.concatenate([q0[None], traj.q])
            vs = jnp.concatenate([v0[None], traj.v])
            x2s = jnp.concatenate([x2_0[None], traj.x2])
            w = jax.vmap(lambda q, v, x2: lyapunov(params, plant, q, v, x2))(qs, vs, x2s)
            rise = jnp.max(jnp.diff(w)) / w[0]
        return j, ratio, -slope, rise

    return jax.vmap(one, in_axes=(member_axes(plants),))(plants)


def family_metrics(params, members, q0, v0, n_steps: int) -> dict:
    """Per-member arrays (module docstring): 'J', 'q_ratio', 'rate', 'w_rise', 'certified', 'eta'."""
    if not members:
        raise ValueError('family_metrics: no members')
    q0, v0 = jnp.asarray(q0, float), jnp.asarray(v0, float)
    window = rate_window_steps(members[0].timestep)
    if n_steps < 2 * window:
        raise ValueError(f'family_metrics: {n_steps} steps; the convergence rate needs at least two '
                         f'{RATE_WINDOW_S:g} s windows ({2 * window} steps)')
    parts = []
    for start in range(0, len(members), BATCH_MEMBERS):
        batch = members[start:start + BATCH_MEMBERS]
        padded = batch + [batch[-1]] * (BATCH_MEMBERS - len(batch)) if len(members) > BATCH_MEMBERS else batch
        out = _batch_metrics(params, stacked_plants(padded), q0, v0, n_steps, window)
        parts.append([np.asarray(x)[:len(batch)] for x in out])
    j, ratio, rate, rise = (np.concatenate([p[k] for p in parts]) for k in range(4))
    etas = np.array([plant_eta(m) for m in members])
    certificates = [certificate_module.certificate(params, eta, plant_stiffness(m)) for eta, m in zip(etas, members)]
    return {'J': j, 'q_ratio': ratio, 'rate': rate, 'w_rise': rise,
            'certified': np.array([c is not None and c.holds for c in certificates]), 'eta': etas}


def summary(values, mask=None, larger_is_worse: bool = True) -> dict:
    """{'count', 'median', 'p95', 'worst'} of values[mask]. J, |q(T)|/|q0| and the W rise are better small (worst =
    the largest, p95 = the 95th percentile); the convergence rate is better large (larger_is_worse=False: worst =
    the smallest, p95 = the 5th percentile, the value 95 % of members do better than). NaN statistics for an empty
    subset."""
    values = np.asarray(values, float)
    chosen = values if mask is None else values[np.asarray(mask, bool)]
    if chosen.size == 0:
        return {'count': 0, 'median': float('nan'), 'p95': float('nan'), 'worst': float('nan')}
    return {'count': int(chosen.size), 'median': float(np.median(chosen)),
            'p95': float(np.percentile(chosen, 95 if larger_is_worse else 5)),
            'worst': float(np.max(chosen) if larger_is_worse else np.min(chosen))}


METRICS = (('J', 'J', True), ('q_ratio', r'\|q(T)\| / \|q0\|', True), ('rate', 'convergence rate (1/s)', False),
           ('w_rise', 'largest W rise / W(0)', True))     # (key, label, larger is worse)


def robustness_report(family_label: str, family, results: dict, n_steps: int, samples: int, duration_s: float) -> dict:
    """The report of family_metrics results (controller label -> metrics) on `samples` members of `family` over
    n_steps (duration_s): per controller, the METRICS summaries over the members inside its certificate and over
    those outside, and every member's values; JSON-ready."""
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
    return {'family': family_label, 'nominal_plant': str(family.plant_file), 'seed': family.seed,
            'scale': {k: list(v) for k, v in family.scale.items()}, 'samples': samples,
            'eta_family': plant_eta(weakest_member(family)), 'duration_s': duration_s, 'n_steps': n_steps,
            'initial_positions': list(family.nominal.initial_positions), 'controllers': controllers}


def robustness_markdown(report: dict) -> str:
    """robustness_report as markdown: one table row per controller and metric."""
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


# -- imperfections of one plant (plant_sim.imperfections) --------------------------------------------------------------
NOISE_STDS = (1e-4, 1e-3, 1e-2, 1e-1)        # m
RESOLUTIONS = (1e-4, 1e-3, 1e-2)             # m
DELAYS = (1, 2, 3, 4, 5)                     # samples
SATURATION_FRACTIONS = (1.0, 0.5, 0.25, 0.1)  # of the nominal loop's peak |force| per joint
NOISE_SEEDS = 5
DEFAULT_HIDDEN_MODE = {'mass': 0.005, 'stiffness': 50.0, 'damping': 0.0}   # on the last joint
# What the stability theorem says about each imperfection (docs/model.md §4.10).
THEOREM_COVERS = {
    'none': 'yes, for a certified controller (the LSTM has no certificate, so nothing is covered for it)',
    'hidden_mode': 'yes: a passive mode that carries no static force leaves eta and K unchanged',
    'noise_std': 'no: the theorem is about the noise-free loop (asymptotic stability says nothing of a noise floor)',
    'resolution': 'no: quantisation is a bounded measurement error, like noise',
    'delay_steps': 'no: a delayed measurement is not colocated position feedback',
    'saturation': 'no: a saturated actuator is not the linear force input of the theorem',
    'all': 'no, as soon as one of the uncovered imperfections is present',
}


def imperfection_sweep(params, plant, n_steps: int, hidden_mode, combined=None) -> list[dict]:
    """The controller's closed loop (closed_loop.imperfect_rollout, the plant node's equations) on `plant` (a chain
    or an MJCF plant) with one imperfection at a time: none; sensor noise NOISE_STDS (NOISE_SEEDS seeds each: J
    median and worst, |q(T)|/|q0| worst); quantisation RESOLUTIONS; delay DELAYS; saturation at SATURATION_FRACTIONS
    of the nominal loop's peak |force| per joint; `hidden_mode` (plant_sim.imperfections.HiddenMode); and, when
    given, the `combined` Imperfections all at once (a plant file's: row 'all', value = its seed). One row per
    setting: {'imperfection', 'value', 'J', 'J_worst', 'q_ratio', 'finite'}; J is the true cost (true states,
    delivered forces)."""
    arrays = plant_arrays(plant)
    q0, v0 = jnp.asarray(plant.initial_positions, float), jnp.asarray(plant.initial_velocities, float)
    n = plant.n

    def runs(imperfections, noises=(None,), saturation=None):
        trajs = [imperfect_rollout_jit(params, arrays, imperfections, q0, v0, n_steps, noise, saturation)
                 for noise in noises]
        js = np.array([float(objective.cost(t)) for t in trajs])
        ratios = np.array([float(objective.q_final_ratio(t, q0)) for t in trajs])
        return trajs[0], js, ratios

    def row(name, value, js, ratios):
        finite = bool(np.all(np.isfinite(js)) and np.all(np.isfinite(ratios)))
        return {'imperfection': name, 'value': value, 'J': float(np.median(js)), 'J_worst': float(np.max(js)),
                'q_ratio': float(np.max(ratios)), 'finite': finite}

    nominal, js, ratios = runs(imp.NONE)
    rows = [row('none', 0.0, js, ratios)]
    for std in NOISE_STDS:
        setting = imp.Imperfections(noise_std=(std,) * n)
        noises = [imp.noise_sequence(dataclasses.replace(setting, seed=seed), n, n_steps)
                  for seed in range(NOISE_SEEDS)]
        rows.append(row('noise_std', std, *runs(imp.NONE, noises)[1:]))
    for resolution in RESOLUTIONS:
        rows.append(row('resolution', resolution, *runs(imp.Imperfections(resolution=resolution))[1:]))
    for delay in DELAYS:
        rows.append(row('delay_steps', delay, *runs(imp.Imperfections(delay_steps=delay))[1:]))
    peak = np.max(np.abs(np.asarray(nominal.force)), axis=0)
    for fraction in SATURATION_FRACTIONS:
        limits = np.maximum(fraction * peak, 1e-12)
        rows.append(row('saturation', fraction, *runs(imp.NONE, saturation=limits)[1:]))
    rows.append(row('hidden_mode', hidden_mode.stiffness, *runs(imp.Imperfections(hidden_mode=hidden_mode))[1:]))
    if combined is not None and combined.active:
        rows.append(row('all', combined.seed, *runs(combined)[1:]))
    return rows
