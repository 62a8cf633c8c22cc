"""A controller on many members of a plant family at once: the closed loops vmapped over plants, and what they did.

`family_metrics(params, members, q0, v0, n_steps)` runs `closed_loop.rollout` -- the one rollout of training, the
experiment and replay -- for every member (chains stacked into one ChainArrays and vmapped, in batches of
BATCH_MEMBERS so memory stays ~ BATCH_MEMBERS x n_steps states), and returns per member:

* J (objective.cost, the training cost) and |q(T)| / |q0| (objective.q_final_ratio);
* the fitted convergence rate: minus the least-squares slope of log max|q| over consecutive 1 s windows (1/s;
  positive = converging; the window maximum makes it independent of the oscillation's phase);
* the largest rise of W = H1 + H2 - q^T C2 (certified_loop.lyapunov, Theorem 2's Lyapunov function) between two
  consecutive samples, relative to W(0) (NaN for the LSTM, which has no storage). The theorem is about the
  continuous-time loop; the sampled loop (RK4 controller step, ZOH, semi-implicit plant step) follows it to the
  integrator's accuracy, so a small positive rise is integration error, not a broken certificate;
* whether the member is inside the certificate (certificate.certificate against the member's own eta and K).

`summary` reduces one metric to median, 95th percentile and worst over a subset of members.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ninode_ros.model import certificate as certificate_module
from ninode_ros.model import objective
from ninode_ros.model.certified_loop import lyapunov
from ninode_ros.training.closed_loop import rollout
from plant_sim.dynamics import ChainArrays, plant_arrays, plant_eta, plant_stiffness

BATCH_MEMBERS = 100
RATE_WINDOW_S = 1.0


def stacked_chains(members) -> ChainArrays:
    """The members (ChainDescriptions of one size and timestep) as one ChainArrays with a leading member axis."""
    arrays = [plant_arrays(m) for m in members]
    timesteps = {a.timestep for a in arrays}
    if len(timesteps) != 1:
        raise ValueError(f'stacked_chains: the members have different timesteps {sorted(timesteps)}')
    return ChainArrays(*(np.stack([getattr(a, f) for a in arrays]) for f in ('masses', 'k_linear', 'k_cubic',
                                                                             'damping')), timesteps.pop())


@partial(jax.jit, static_argnames=('n_steps', 'window'))
def _batch_metrics(params, chains: ChainArrays, q0, v0, n_steps: int, window: int):
    def one(masses, k_linear, k_cubic, damping):
        chain = ChainArrays(masses, k_linear, k_cubic, damping, chains.timestep)
        traj = rollout(params, chain, q0, v0, n_steps)
        j = objective.cost(traj)
        ratio = objective.q_final_ratio(traj, q0)
        windows = n_steps // window
        peaks = jnp.max(jnp.linalg.norm(traj.q[:windows * window], axis=-1).reshape(windows, window), axis=1)
        t = (jnp.arange(windows) + 0.5) * window * chains.timestep
        log_peaks = jnp.log(jnp.maximum(peaks, 1e-300))
        slope = jnp.sum((t - t.mean()) * (log_peaks - log_peaks.mean())) / jnp.sum((t - t.mean()) ** 2)
        if params.kind in certificate_module.UNCERTIFIED_KINDS:
            rise = jnp.nan
        else:
            x2_0 = jnp.zeros(params.config.state_dim)
            qs = jnp.concatenate([q0[None], traj.q])
            vs = jnp.concatenate([v0[None], traj.v])
            x2s = jnp.concatenate([x2_0[None], traj.x2])
            w = jax.vmap(lambda q, v, x2: lyapunov(params, chain, q, v, x2))(qs, vs, x2s)
            rise = jnp.max(jnp.diff(w)) / w[0]
        return j, ratio, -slope, rise

    return jax.vmap(one)(chains.masses, chains.k_linear, chains.k_cubic, chains.damping)


def family_metrics(params, members, q0, v0, n_steps: int) -> dict:
    """Per-member arrays (module docstring): 'J', 'q_ratio', 'rate', 'w_rise', 'certified', 'eta'."""
    if not members:
        raise ValueError('family_metrics: no members')
    q0, v0 = jnp.asarray(q0, float), jnp.asarray(v0, float)
    window = max(1, round(RATE_WINDOW_S / members[0].timestep))
    if n_steps < 2 * window:
        raise ValueError(f'family_metrics: {n_steps} steps; the convergence rate needs at least two '
                         f'{RATE_WINDOW_S:g} s windows ({2 * window} steps)')
    parts = []
    for start in range(0, len(members), BATCH_MEMBERS):
        batch = members[start:start + BATCH_MEMBERS]
        padded = batch + [batch[-1]] * (BATCH_MEMBERS - len(batch)) if len(members) > BATCH_MEMBERS else batch
        out = _batch_metrics(params, stacked_chains(padded), q0, v0, n_steps, window)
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
