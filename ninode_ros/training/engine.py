"""Training controllers on the closed-loop cost by backpropagation through the whole 5000-step rollout.

    loss(params) = mean_i J_i(params) / J_norm,i,   J_i = objective.cost(closed_loop.rollout(params, chain, q0_i,
    v0_i))

over a set of initial states (the experiment uses one state per controller), normalised by the zero-control cost
J_open (default), by r^2 = |q0|^2/|(1,2,3)|^2, or not at all; the history records the raw J. Optimiser: Adam with a
linear-warmup + cosine-decay learning rate and global-norm gradient clipping (optax); a step whose loss or gradient
is not finite is undone and retried at half the length (member_step). The returned params are the best seen (lowest
loss at an evaluated step).

Every certified family (ninode, linear_ni, ppf) is certified for every weight value, so training is unconstrained
in the weights and every iterate is certified; `train` re-checks the certificate of what it returns.

`train_population` trains P independent controllers (same kind and config, each with its own initial states,
optimiser state and clipping) in one vmapped computation: on a CPU the per-step work of one small controller is
overhead-bound, so P of them cost far less than P times one. `train` is the population of one.

Training for a plant family (`FamilyTraining`, `ninode train --family`): each step rolls every initial state out on
a fresh batch of members (FamilyTraining.members_at_step(step), stacked with a leading member axis, vmapped), and
the loss is the mean over members of the member's mean normalised cost -- or, with TrainConfig.member_cvar = a in
(0, 1), the mean over the worst fraction a of the batch (a CVaR). With TrainConfig.nominal_weight = w > 0 the
nominal plant is put in front of every batch (member 0) and the loss is w * its loss + (1 - w) * the risk over the
drawn members: the family's gain need not cost the nominal plant's performance. The normalisers are the nominal
plant's. Every iterate is certified against the family's weakest member, which certifies it for every member
(plant_sim.family). The returned params are the best on one fixed batch, the validation batch (the members drawn
for step `steps`, which the final evaluation uses too), evaluated every TrainConfig.validation_every steps and after
the last: a step's own loss is that of a random batch, and the lowest of 500 of them names the luckiest batch, not
the best controller.

Reproducibility: the computation is deterministic (a family's batches are drawn from its seed and the step number),
so a run is fixed by the initial params (seeded), the initial states and the TrainConfig. Checkpoints (npz: params,
optimiser state, best params, step, history) are written every `checkpoint_every` steps and at the end; resuming from
one gives the same result as an uninterrupted run (test_training checks it bit for bit).
"""
from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import time
import zipfile
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from ninode_ros.model import certificate, closed_loop, controllers, ninode, objective
from ninode_ros.text import clip
from plant_sim.batches import member_axes, stacked_plants
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import ChainArrays, diagonal_masses, plant_eta, plant_stiffness

NORMALISERS = ('open_loop', 'r2', 'none')
CHECKPOINT_NAME = 'checkpoint.npz'
# what a member's history holds, one entry per gradient step (train_population's docstring)
HISTORY_KEYS = ('step', 'loss', 'J', 'grad_norm', 'finite', 'learning_rate', 'step_scale', 'seconds')


# What `ninode train --family` and `ninode experiment family` give the nominal plant unless told otherwise
# (TrainConfig.nominal_weight): at 0.8 the family design on the 3-mass family met both targets, 0.38x the
# nominal design's 95th-percentile J and 1.02x its J on the nominal plant (results/README.md, family_3mass); at 0 its
# nominal J was 2.38x.
DEFAULT_NOMINAL_WEIGHT = 0.8
# Upper bounds for training values from files and flags (a finite but absurd value is refused, not run until memory
# or patience runs out: a horizon of 10^9 steps was killed for memory). `ninode train`, `ninode experiment` and
# sweep specs use the same ones.
MAX_STEPS = 100_000          # gradient steps
MAX_HORIZON = 100_000        # rollout steps (200 s at 2 ms); memory grows with it
MAX_LEARNING_RATE = 10.0     # Adam's peak rate (the experiment's are 1e-2 to 5e-2)
MAX_SEED = 2 ** 31 - 1
R_RANGE = (1e-9, 1e6)        # the scale r of an initial state r * q0


def r_values_problem(r_values) -> str | None:
    """'--r [...]: every r must be from 1e-09 to 1e+06' when a value of r_values (None: not given) is outside
    R_RANGE or not a number, else None."""
    low, high = R_RANGE
    if r_values is None or all(low <= r <= high for r in r_values):
        return None
    return f'--r {list(r_values)}: every r must be from {low:g} to {high:g}'


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """steps: gradient steps; learning_rate: peak Adam rate, reached after warmup_steps, then cosine decay to
    learning_rate * end_lr_fraction at `steps`; clip_norm: global gradient-norm clip; horizon: rollout length (5000
    = 10 s at h = 2 ms); normaliser: 'open_loop' | 'r2' | 'none'; q_weight, r_weight, reading: the cost
    (objective.cost);
    remat_block: rematerialise the rollout in blocks of this many steps (0: store everything); checkpoint_every:
    gradient steps between checkpoints (0: only at the end, when a checkpoint_dir is given); member_cvar: with a
    plant family, 0 = the mean cost over the batch of members, a in (0, 1) = the mean over its worst fraction a;
    nominal_weight: with a plant family, the weight w in [0, 1] of the nominal plant's loss (the drawn members get
    1 - w; module docstring); validation_every: with a plant family, gradient steps between evaluations of the
    iterate on the validation batch, which choose the returned params (module docstring; each costs about a third
    of a gradient step on a batch of the same size)."""

    steps: int = 500
    learning_rate: float = 1e-2
    warmup_steps: int = 20
    end_lr_fraction: float = 0.02
    clip_norm: float = 1.0
    horizon: int = 5000
    normaliser: str = 'open_loop'
    q_weight: float = 1.0
    r_weight: float = 0.1
    reading: str = 'qv'
    remat_block: int = 0
    checkpoint_every: int = 0
    member_cvar: float = 0.0
    nominal_weight: float = 0.0
    validation_every: int = 10

    def __post_init__(self):
        for name, low, high in (('steps', 0, MAX_STEPS), ('horizon', 1, MAX_HORIZON), ('warmup_steps', 0, MAX_STEPS),
                                ('remat_block', 0, MAX_HORIZON), ('checkpoint_every', 0, MAX_STEPS),
                                ('validation_every', 1, MAX_STEPS)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not low <= value <= high:
                raise ValueError(f'train config: {name} = {value!r}; needs an integer from {low} to {high}')
        for name, low, high in (('learning_rate', 0.0, MAX_LEARNING_RATE), ('clip_norm', 0.0, 1e12),
                                ('end_lr_fraction', 0.0, 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not low < value <= high:
                raise ValueError(f'train config: {name} = {value!r}; needs {low:g} < {name} <= {high:g}')
        for name in ('q_weight', 'r_weight'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0.0 <= value <= 1e12:
                raise ValueError(f'train config: {name} = {value!r}; needs 0 <= {name} <= 1e12')
        if self.normaliser not in NORMALISERS:
            raise ValueError(f'train config: normaliser = {self.normaliser!r}; allowed {list(NORMALISERS)}')
        if not 0.0 <= self.member_cvar < 1.0:
            raise ValueError(f'train config: member_cvar = {self.member_cvar!r}; needs 0 <= member_cvar < 1 (0: the '
                             'mean over the members)')
        if not 0.0 <= self.nominal_weight <= 1.0:
            raise ValueError(f'train config: nominal_weight = {self.nominal_weight!r}; needs 0 <= nominal_weight <= 1')
        if self.reading not in objective.READINGS:
            raise ValueError(f'train config: reading = {self.reading!r}; allowed {list(objective.READINGS)}')

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f'train config: unknown field(s) {unknown}; known: {sorted(known)}')
        return cls(**values)


# The experiment's controller configurations (merged over the family defaults; `ninode train` uses them too).
# NINODE: one MonLip sub-layer of width 8 in both BiLipNets and a 16-unit J/R network: ~2.5x faster gradients than
# the family default ((16, 16), (32, 32)) at the same J after training (measured while tuning, see the report).
DEFAULT_CONTROLLER_CONFIGS = {
    'ninode': {'widths': (8,), 'jr_hidden': (16,)},
    'linear_ni': {},
    'ppf': {},
    'lstm': {'hidden': 32},
}
# Initial NINODE scale s = exp(log_scale) (a weight: every value is certified). It sets the controller's bandwidth
# (x2' scales with s^2); from s = 1 training spends most of its steps speeding the controller up (at r = 1 after 100
# steps: J = 1.8e5 from log_scale 0, 4.4e4 from 1, 2.8e4 from 2, 1.8e4 from 3; log_scale 4 diverged).
# Named controllers (benchmarks, demo): name -> (family, config overrides merged over DEFAULT_CONTROLLER_CONFIGS).
NAMED_CONTROLLERS = {'ninode': ('ninode', {}), 'ninode_scaled': ('ninode', dict(ninode.STIFFNESS_SCALED)),
                     'linear_ni': ('linear_ni', {}), 'ppf': ('ppf', {}), 'lstm': ('lstm', {})}
INITIAL_LOG_SCALE = {'ninode': 2.5}
DEFAULT_TRAIN_CONFIGS = {
    'ninode': {'steps': 500, 'learning_rate': 0.04, 'warmup_steps': 20},
    'linear_ni': {'steps': 500, 'learning_rate': 0.1, 'warmup_steps': 20},
    'ppf': {'steps': 500, 'learning_rate': 0.1, 'warmup_steps': 20},
    'lstm': {'steps': 500, 'learning_rate': 0.01, 'warmup_steps': 20},
}


def paper_direction(n: int) -> np.ndarray:
    """(1, 2, ..., n): q0 = r (1, 2, 3) stretches every spring of the chain by r."""
    return np.arange(1.0, n + 1.0)


def initial_direction(plant, plant_name: str = 'plant') -> tuple[np.ndarray, np.ndarray]:
    """(q_dir, v_dir) = the plant description's initial_positions and initial_velocities: the experiment starts at
    r (q_dir, v_dir). PlantDescriptionError naming plant_name if the initial positions are all zero (then there is
    nothing to regulate and |q(T)| / |q0| is undefined)."""
    q_dir = np.asarray(plant.initial_positions, float)
    v_dir = np.asarray(plant.initial_velocities, float)
    if not np.any(q_dir != 0.0):
        raise PlantDescriptionError(f'{plant_name}: initial_positions are all zero; the experiment starts from r times '
                                    'them (set model.initial_positions or chain.initial_positions)')
    return q_dir, v_dir


def controller_config(kind: str, n: int, overrides: dict | None = None) -> dict:
    """The config dict for controllers.init_controller: n, the experiment's defaults, then `overrides`."""
    return {'n': n, **DEFAULT_CONTROLLER_CONFIGS[kind], **(overrides or {})}


def train_config_values(kind: str) -> dict:
    return dict(DEFAULT_TRAIN_CONFIGS[kind])


def initial_controller(kind: str, config: dict, seed: int, eta: float, log_scale: float | None = None,
                       stiffness=None):
    """controllers.init_controller with seed `seed`, and for the NINODE the initial scale log_scale (default
    INITIAL_LOG_SCALE; the certificate does not depend on it: gamma and mu_hi scale together). stiffness: the plant's
    stiffness matrix, for a config with design_stiffness."""

    params = controllers.init_controller(kind, config, seed, eta, stiffness)
    if log_scale is None:
        log_scale = INITIAL_LOG_SCALE.get(kind)
    if log_scale is not None:
        if 'log_scale' not in params.weights:
            raise ValueError(f'{kind}: has no log_scale weight')
        weights = dict(params.weights)
        weights['log_scale'] = jnp.asarray(float(log_scale))
        params = controllers.ControllerParams(params.kind, params.config, weights)
    return params


def learning_rate_schedule(config: TrainConfig):
    """Linear warmup from 0 to learning_rate over warmup_steps, cosine decay to end_lr_fraction * learning_rate."""
    total = max(config.steps, config.warmup_steps + 1)
    return optax.warmup_cosine_decay_schedule(0.0, config.learning_rate, config.warmup_steps, total,
                                              config.learning_rate * config.end_lr_fraction)


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """clip_by_global_norm -> Adam(schedule). (Non-finite steps are handled by the training loop: see member_step.)"""
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), optax.adam(learning_rate_schedule(config)))


def initial_state_arrays(initial_states, n: int):
    """(q0s, v0s) of shape (B, n) from q0s (B, n) / (n,) or a pair (q0s, v0s); v0 defaults to 0."""
    if isinstance(initial_states, tuple):
        q0s, v0s = initial_states
    else:
        q0s, v0s = initial_states, None
    q0s = np.atleast_2d(np.asarray(q0s, float))
    v0s = np.zeros_like(q0s) if v0s is None else np.atleast_2d(np.asarray(v0s, float))
    if q0s.shape[1] != n or v0s.shape != q0s.shape:
        raise ValueError(f'initial states must have shape (B, {n}), got q0 {q0s.shape}, v0 {v0s.shape}')
    return q0s, v0s


def zero_control_cost(chain: ChainArrays, q0, v0, horizon: int, q_weight=1.0, r_weight=0.1, reading='qv') -> float:
    """J of the uncontrolled chain (all forces 0): the 'zero' row and the default normaliser."""
    traj = closed_loop.open_loop_trajectory(chain, q0, v0, jnp.zeros((horizon, np.shape(q0)[-1])))
    return float(objective.cost(traj, diagonal_masses(chain), q_weight, r_weight, reading))


def normalisers(chain: ChainArrays, q0s, v0s, config: TrainConfig) -> np.ndarray:
    """The per-initial-state loss normaliser J_norm,i (see TrainConfig.normaliser)."""
    if config.normaliser == 'none':
        return np.ones(len(q0s))
    if config.normaliser == 'r2':
        direction = paper_direction(q0s.shape[1])
        return np.array([(q0 @ q0 + v0 @ v0) / (direction @ direction) for q0, v0 in zip(q0s, v0s)])
    return np.array([zero_control_cost(chain, q0, v0, config.horizon, config.q_weight, config.r_weight,
                                       config.reading) for q0, v0 in zip(q0s, v0s)])


def family_batch(family, chain, step: int, config: TrainConfig):
    """The plants of training step `step` as one batch (plant_sim.batches.stacked_plants): the members
    family.members_at_step(step), with the nominal plant `chain` in front (member 0) when config.nominal_weight > 0
    (loss_and_costs weighs it apart)."""
    members = list(family.members_at_step(step))
    return stacked_plants([chain] + members if config.nominal_weight > 0 else members)


class FamilyTraining(NamedTuple):
    """Training for a plant family: members_at_step(k) -> the members drawn for step k (a list of plants or plant
    arrays of one structure, the same count every step); weakest: the family's weakest member
    (plant_sim.family.weakest_member, as plant arrays), what every iterate is certified against."""

    members_at_step: object
    weakest: object


def rollout_costs(params, chain: ChainArrays, q0s, v0s, config: TrainConfig):
    """Raw J for each initial state (shape (B,)) under `params`, the same closed_loop.rollout and cost; for a batch
    of members (plant_sim.batches.stacked_plants) shape (members, B)."""
    axes = member_axes(chain)
    if axes is not None:                                                 # a batch of family members
        return jax.vmap(lambda member: rollout_costs(params, member, q0s, v0s, config), in_axes=(axes,))(chain)
    traj = jax.vmap(lambda q0, v0: closed_loop.rollout(params, chain, q0, v0, config.horizon,
                                                       checkpoint_every=config.remat_block))(q0s, v0s)
    return objective.cost(traj, diagonal_masses(chain), config.q_weight, config.r_weight, config.reading)


def member_risk(member_losses, cvar: float):
    """The mean of member_losses (cvar = 0), or the mean of its worst ceil(cvar * count) entries (a CVaR)."""
    if cvar == 0.0:
        return jnp.mean(member_losses)
    worst = max(1, int(np.ceil(cvar * member_losses.shape[0])))
    return jnp.mean(jnp.sort(member_losses)[-worst:])


def loss_and_costs(params, chain, q0s, v0s, norms, config: TrainConfig):
    """(loss, J per initial state). For a batch of members: loss = member_risk of each member's mean normalised cost,
    J = the mean over the members; with config.nominal_weight = w > 0 member 0 is the nominal plant (family_batch),
    loss = w * its loss + (1 - w) * the risk over the others and J = the mean over the others."""
    costs = rollout_costs(params, chain, q0s, v0s, config)
    if costs.ndim == 1:
        return jnp.mean(costs / norms), costs
    if config.nominal_weight == 0.0:
        return member_risk(jnp.mean(costs / norms, axis=1), config.member_cvar), jnp.mean(costs, axis=0)
    nominal, drawn = costs[0], costs[1:]                   # family_batch put the nominal plant first
    w = config.nominal_weight
    drawn_risk = member_risk(jnp.mean(drawn / norms, axis=1), config.member_cvar)
    return w * jnp.mean(nominal / norms) + (1.0 - w) * drawn_risk, jnp.mean(drawn, axis=0)


class MemberState(NamedTuple):
    """One population member's training state (a pytree; the checkpoint holds every leaf).

    params/opt_state: current iterate; previous_*: the iterate before the last step (the rollback point);
    best_params/best_loss: the lowest-loss params evaluated so far (what training returns); step_scale: multiplies
    every Adam update, halved at each rollback."""

    params: object
    opt_state: object
    previous_params: object
    previous_opt_state: object
    best_params: object
    best_loss: jnp.ndarray
    step_scale: jnp.ndarray


def _tree_where(condition, on_true, on_false):
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), on_true, on_false)


def member_step(state: MemberState, chain: ChainArrays, q0s, v0s, norms, config: TrainConfig, track_best: bool = True):
    """One member's training step: MemberState -> (MemberState', loss, costs, grad_norm, finite).

    loss/costs are those of the params before the step; with track_best they replace the best params when their loss
    is lower (keep_better), without (family training) the best is left to the validation batch. When the loss or
    gradient is not finite (the rollout or its gradient blew up: BPTT through 5000 steps can explode where the
    controller's sampled dynamics get stiff), the step is undone: params and optimiser state go back to the previous
    iterate and step_scale is halved, so the retried step is half as long (deterministic, so resuming from a
    checkpoint still reproduces the run)."""
    optimizer = make_optimizer(config)
    (loss, costs), grads = jax.value_and_grad(loss_and_costs, has_aux=True)(state.params, chain, q0s, v0s, norms,
                                                                           config)
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    safe_grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
    updates, opt_state = optimizer.update(safe_grads, state.opt_state, state.params)
    stepped = optax.apply_updates(state.params, jax.tree.map(lambda u: state.step_scale * u, updates))
    new_state = MemberState(
        params=_tree_where(finite, stepped, state.previous_params),
        opt_state=_tree_where(finite, opt_state, state.previous_opt_state),
        previous_params=_tree_where(finite, state.params, state.previous_params),
        previous_opt_state=_tree_where(finite, state.opt_state, state.previous_opt_state),
        best_params=state.best_params,
        best_loss=state.best_loss,
        step_scale=jnp.where(finite, state.step_scale, 0.5 * state.step_scale))
    if track_best:
        new_state = keep_better(new_state, state.params, loss)
    return new_state, loss, costs, grad_norm, finite


def keep_better(state: MemberState, params, loss) -> MemberState:
    """state with best_params/best_loss := params/loss when loss is finite and below best_loss (else unchanged)."""
    better = jnp.isfinite(loss) & (loss < state.best_loss)
    return state._replace(best_params=_tree_where(better, params, state.best_params),
                          best_loss=jnp.where(better, loss, state.best_loss))


@partial(jax.jit, static_argnames=('config', 'track_best'))
def population_step(state: MemberState, chain: ChainArrays, q0s, v0s, norms, config: TrainConfig,
                    track_best: bool = True):
    """member_step for every member (leading axis of state, q0s, v0s, norms), jitted once per config and shapes."""
    return jax.vmap(partial(member_step, config=config, track_best=track_best),
                    in_axes=(0, None, 0, 0, 0))(state, chain, q0s, v0s, norms)


@jax.jit
def population_keep_better(state: MemberState, losses) -> MemberState:
    """keep_better for every member with its current params and its entry of `losses`."""
    return jax.vmap(lambda member, loss: keep_better(member, member.params, loss))(state, losses)


@partial(jax.jit, static_argnames=('config',))
def population_loss(params, chain: ChainArrays, q0s, v0s, norms, config: TrainConfig):
    """(loss, costs) of every member's params (no gradient)."""
    return jax.vmap(loss_and_costs, in_axes=(0, None, 0, 0, 0, None))(params, chain, q0s, v0s, norms, config)


def initial_member_state(params, config: TrainConfig) -> MemberState:
    """The state before the first step. Every leaf is made strongly typed (initialisers may return weakly typed
    arrays), so that the state a step returns has the same signature as the one it took: population_step compiles
    once, not once per changed leaf."""
    opt_state = make_optimizer(config).init(params)
    state = MemberState(params, opt_state, params, opt_state, params, jnp.asarray(jnp.inf), jnp.asarray(1.0))
    return jax.tree.map(lambda leaf: jnp.asarray(leaf, dtype=jnp.asarray(leaf).dtype), state)


def stack(trees):
    """A list of pytrees with equal structure -> one pytree with a leading population axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def unstack(tree, size: int):
    return [jax.tree.map(lambda leaf, i=i: leaf[i], tree) for i in range(size)]


def _save_checkpoint(path: Path, step: int, state, histories) -> None:
    """npz of every leaf of `state` (params, opt_state, best params, best loss), the step and the histories (json)."""
    leaves = jax.tree.leaves(state)
    arrays = {f'leaf_{i}': np.asarray(leaf) for i, leaf in enumerate(leaves)}
    tmp = path.with_suffix('.tmp.npz')
    np.savez(tmp, step=np.asarray(step), n_leaves=np.asarray(len(leaves)),
             histories=np.asarray(json.dumps(histories)), **arrays)
    os.replace(tmp, path)


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed into this run; the message names the file and what is wrong."""


def checkpoint_step(checkpoint_dir) -> int:
    """The step of the checkpoint in checkpoint_dir (0 if there is none): where a resumed run continues.
    CheckpointError if the file is not a readable checkpoint."""
    path = Path(checkpoint_dir) / CHECKPOINT_NAME
    if not path.exists():
        return 0
    return _read_checkpoint(path, lambda data, headers: _checkpoint_step(path, data))


MAX_CHECKPOINT_ARRAY_BYTES = 256 << 20     # any one array of a checkpoint, as its header declares it


def declared_array(data, name: str) -> tuple[tuple, np.dtype]:
    """(shape, dtype) that the header of array `name` of an opened npz declares, read without reading the array
    (a zip member of a few bytes can declare, or inflate to, terabytes)."""
    with data.zip.open(f'{name}.npy') as member:
        version = np.lib.format.read_magic(member)
        header = (np.lib.format.read_array_header_1_0 if version == (1, 0) else
                  np.lib.format.read_array_header_2_0)(member)
    return header[0], header[2]


def _read_checkpoint(path: Path, read):
    """read(data, headers) on the opened npz (no pickles; headers: name -> (shape, dtype) that each array's header
    declares), after checking that no array declares more than MAX_CHECKPOINT_ARRAY_BYTES; any failure to read it
    becomes one CheckpointError."""
    try:
        with np.load(path, allow_pickle=False) as data:
            headers = {name: declared_array(data, name) for name in data.files}
            for name, (shape, dtype) in headers.items():
                size = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if size > MAX_CHECKPOINT_ARRAY_BYTES:
                    raise CheckpointError(f'{path}: array {name} declares {size} bytes, more than a checkpoint holds '
                                          f'({MAX_CHECKPOINT_ARRAY_BYTES})')
            return read(data, headers)
    except CheckpointError:
        raise
    except (OSError, ValueError, KeyError, TypeError, EOFError, RecursionError, MemoryError,
            zipfile.BadZipFile) as e:
        raise CheckpointError(f'{path}: not a readable training checkpoint ({type(e).__name__}: '
                              f'{clip(str(e), 120, one_line=True)})') from None


def _checkpoint_step(path: Path, data) -> int:
    step = data['step']
    if step.shape != () or step.dtype.kind not in 'iu' or not 0 <= int(step) <= MAX_STEPS:
        raise CheckpointError(f'{path}: step {clip(repr(step.tolist()), 40)} is not an integer from 0 to {MAX_STEPS}')
    return int(step)


def _load_checkpoint(path: Path, template, validated: bool = False):
    """(step, state, histories) from a checkpoint whose leaves match `template`'s structure, shapes and dtypes and
    could have been written by train_population: params (current, previous and best) usable by the certificate,
    optimiser states finite, step scales in (0, 1], histories one per member with one entry per step taken, and
    each member's best loss the lowest finite loss its history records (so a resumed run keeps, and reports, the
    iterate that training chose), which holds validation losses exactly when `validated` (a family run's).
    CheckpointError naming the file and the problem otherwise."""

    def read(data, headers):
        step = _checkpoint_step(path, data)
        leaves_t, treedef = jax.tree.flatten(template)
        n_leaves = data['n_leaves']
        if n_leaves.shape != () or int(n_leaves) != len(leaves_t):
            raise CheckpointError(f'{path}: checkpoint has {n_leaves.tolist()} arrays, this run needs '
                                  f'{len(leaves_t)} (different controller kind, config or population?)')
        leaves = []
        for i, leaf_t in enumerate(leaves_t):
            (shape, dtype), wanted = headers[f'leaf_{i}'], jnp.asarray(leaf_t).dtype
            if shape != np.shape(leaf_t) or dtype != wanted:        # checked before the array is read
                raise CheckpointError(f'{path}: array {i} is {dtype}{list(shape)}, this run needs '
                                      f'{wanted}{list(np.shape(leaf_t))}')
            leaves.append(jnp.asarray(data[f'leaf_{i}']))
        state = jax.tree.unflatten(treedef, leaves)
        for field in ('params', 'previous_params', 'best_params'):
            if (bad := certificate.unusable_weight(getattr(state, field))) is not None:
                raise CheckpointError(f'{path}: {field}: weight {bad}')
        for field in ('opt_state', 'previous_opt_state'):
            if not all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(getattr(state, field))):
                raise CheckpointError(f'{path}: {field} holds a value that is not finite')
        scales = np.asarray(state.step_scale)
        if not np.all((scales > 0) & (scales <= 1)):
            raise CheckpointError(f'{path}: a step scale is outside (0, 1]: {clip(repr(scales.tolist()), 60)}')
        histories = json.loads(str(data['histories']))
        size = int(np.shape(leaves_t[0])[0]) if leaves_t and np.ndim(leaves_t[0]) else 1
        if (not isinstance(histories, list) or len(histories) != size
                or not all(isinstance(h, dict) and all(isinstance(h.get(key), list) and len(h[key]) == step
                                                       for key in HISTORY_KEYS)
                           and all(isinstance(t, (int, float)) and math.isfinite(t) for t in h['seconds'])
                           for h in histories)):
            raise CheckpointError(f'{path}: its histories are not {size} member histories of {step} steps each')
        if validated != all('validation' in history for history in histories):
            raise CheckpointError(f'{path}: checkpoint of a training {"without" if validated else "with"} a '
                                  'validation batch (another kind of run, or a family run from before family '
                                  'training kept one); start from a fresh checkpoint folder')
        best_losses = np.atleast_1d(np.asarray(state.best_loss))
        for i, history in enumerate(histories):
            if (problem := _history_problem(history, float(best_losses[i]))) is not None:
                raise CheckpointError(f'{path}: member {i}: {problem}')
        return step, state, histories

    return _read_checkpoint(path, read)


def _history_problem(history: dict, best_loss: float) -> str | None:
    """None when `history` (one member's, from a checkpoint) is one train_population writes for a member whose best
    loss is `best_loss`: every loss a number (NaN only at a step marked not finite), every 'finite' a bool, and
    best_loss the lowest finite loss it records (the validation losses in a family run; +inf before any); else what
    is wrong."""
    if not all(isinstance(flag, bool) for flag in history['finite']):
        return "its history's 'finite' entries are not all true or false"
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and (math.isfinite(x) or not finite)
               for x, finite in zip(history['loss'], history['finite'])):
        return 'its history has a loss that is not a number, or not finite at a step it marks finite'
    losses = history['loss']
    if 'validation' in history:
        entries = history['validation']
        if not (isinstance(entries, list) and all(isinstance(e, list) and len(e) == 2
                                                  and all(isinstance(x, (int, float)) for x in e) for e in entries)):
            return "its history's validation entries are not [step, loss] pairs"
        losses = [loss for _, loss in entries]
    lowest = min((x for x in losses if math.isfinite(x)), default=math.inf)
    if best_loss != lowest:
        return f'best loss {best_loss!r} is not the lowest finite loss of its history ({lowest!r})'
    return None


def train_population(params_list, chain: ChainArrays, initial_states_list, config: TrainConfig = TrainConfig(),
                     checkpoint_dir=None, resume: bool = False, progress: bool = True, description: str = 'train',
                     stop_at: int | None = None, family: FamilyTraining | None = None):
    """Train len(params_list) independent controllers; member i on initial_states_list[i] ((B, n) q0s or (q0s, v0s)).

    family: train on its members instead of `chain` (module docstring); `chain` is then the nominal plant (the
    normalisers), the validation batch is family_batch(family, chain, config.steps, config) (it chooses the best
    params: evaluated at every step k with k % config.validation_every == 0, before that step's update, and after
    the last step) and the certificate check is against family.weakest.

    stop_at: end this call after that many gradient steps of the schedule (a checkpoint is written there), as an
    interruption would; a later call with resume=True and the same arguments continues to config.steps.

    Returns (params_list, histories): each member's best params and its history, a dict of lists 'step', 'loss'
    (normalised), 'J' (raw J per initial state), 'grad_norm', 'finite' (False: the step was undone), 'learning_rate'
    (nominal, at the loop step), 'step_scale' (see member_step),
    'seconds' (wall time since the start, across resumes), plus 'best_loss', 'best_step', 'final_J',
    'normalisers', 'rollbacks'; with a family also 'validation': [step, loss on the validation batch] per evaluation
    (the last at step config.steps), and best_loss/best_step are the validation's.
    """

    size = len(params_list)
    if size == 0 or len(initial_states_list) != size:
        raise ValueError('train_population: need one set of initial states per controller')
    n = params_list[0].config.n
    states = [initial_state_arrays(s, n) for s in initial_states_list]
    if len({s[0].shape for s in states}) != 1:
        raise ValueError('train_population: every member needs the same number of initial states')
    q0s = jnp.asarray(np.stack([s[0] for s in states]))
    v0s = jnp.asarray(np.stack([s[1] for s in states]))
    norms = jnp.asarray(np.stack([normalisers(chain, s[0], s[1], config) for s in states]))

    state = jax.vmap(lambda p: initial_member_state(p, config))(stack(params_list))
    histories = [{**{key: [] for key in HISTORY_KEYS}, **({'validation': []} if family is not None else {})}
                 for _ in range(size)]
    validation = None if family is None else family_batch(family, chain, config.steps, config)
    start_step, seconds_before = 0, 0.0
    checkpoint = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir is not None else None
    if checkpoint is not None:
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        if resume and checkpoint.exists():
            start_step, state, histories = _load_checkpoint(checkpoint, state, validated=family is not None)
            seconds_before = histories[0]['seconds'][-1] if histories[0]['seconds'] else 0.0

    schedule = learning_rate_schedule(config)
    started = time.perf_counter()
    end_step = config.steps if stop_at is None else min(stop_at, config.steps)
    bar = tqdm(range(start_step, end_step), desc=description, disable=not progress, dynamic_ncols=True,
               initial=start_step, total=config.steps)
    for step in bar:
        scales = np.asarray(state.step_scale)
        plants = chain
        if family is not None:
            plants = family_batch(family, chain, step, config)
            if step % config.validation_every == 0:
                state = _validate(state, validation, q0s, v0s, norms, config, step, histories)
        state, loss, costs, grad_norm, finite = population_step(state, plants, q0s, v0s, norms, config,
                                                                track_best=family is None)
        loss, costs, grad_norm, finite = np.asarray(loss), np.asarray(costs), np.asarray(grad_norm), np.asarray(finite)
        elapsed = seconds_before + time.perf_counter() - started
        for i, history in enumerate(histories):
            history['step'].append(step)
            history['loss'].append(float(loss[i]))
            history['J'].append([float(c) for c in costs[i]])
            history['grad_norm'].append(float(grad_norm[i]))
            history['finite'].append(bool(finite[i]))
            history['learning_rate'].append(float(schedule(step)))
            history['step_scale'].append(float(scales[i]))
            history['seconds'].append(elapsed)
        bar.set_postfix_str('J=' + ','.join(f'{np.mean(c):.4g}' for c in costs))
        if checkpoint is not None and config.checkpoint_every and (step + 1) % config.checkpoint_every == 0:
            _save_checkpoint(checkpoint, step + 1, state, histories)
    bar.close()
    if checkpoint is not None:
        _save_checkpoint(checkpoint, max(end_step, start_step), state, histories)

    # The last iterate has not been evaluated yet: one more evaluation decides between it and the best so far.
    final_loss, final_costs = population_loss(state.params, chain if family is None else validation, q0s, v0s, norms,
                                              config)
    if family is not None:
        for i, history in enumerate(histories):
            history['validation'].append([config.steps, float(final_loss[i])])
    state = population_keep_better(state, final_loss)

    members = unstack(state.best_params, size)
    check_certificates(members, chain if family is None else family.weakest)
    for i, history in enumerate(histories):
        if family is None:
            steps, losses = np.arange(len(history['loss']) + 1), np.asarray(history['loss'] + [float(final_loss[i])])
        else:
            steps, losses = (np.asarray(column) for column in zip(*history['validation']))
        finite = np.where(np.isfinite(losses), losses, np.inf)
        history['best_loss'] = float(state.best_loss[i])
        history['best_step'] = int(steps[np.argmin(finite)]) if np.isfinite(finite).any() else -1
        history['final_J'] = [float(c) for c in np.asarray(final_costs[i])]
        history['normalisers'] = [float(x) for x in np.asarray(norms[i])]
        history['rollbacks'] = int(sum(1 for finite in history['finite'] if not finite))
    return members, histories


def _validate(state: MemberState, validation, q0s, v0s, norms, config: TrainConfig, step: int, histories):
    """state with each member's best params updated by its current params' loss on the validation batch (noted in
    its history as [step, loss])."""
    losses, _ = population_loss(state.params, validation, q0s, v0s, norms, config)
    for i, history in enumerate(histories):
        history['validation'].append([step, float(losses[i])])
    return population_keep_better(state, losses)


def check_certificates(members, chain: ChainArrays) -> None:
    """Raise certificate.CertificateError if a trained controller of a certified kind is not certified."""

    eta, stiffness = plant_eta(chain), plant_stiffness(chain)
    for params in members:
        if params.kind not in certificate.UNCERTIFIED_KINDS:
            certificate.check_certificate(params, eta, stiffness)


def train(params, chain: ChainArrays, initial_states, config: TrainConfig = TrainConfig(), checkpoint_dir=None,
          resume: bool = False, progress: bool = True, description: str = 'train', stop_at: int | None = None,
          family: FamilyTraining | None = None):
    """Train one controller on the mean normalised cost over `initial_states`; returns (best params, history).
    initial_states: q0s (B, n) (v0 = 0) or a pair (q0s, v0s). See train_population for the rest."""
    members, histories = train_population([params], chain, [initial_states], config, checkpoint_dir, resume,
                                          progress, description, stop_at, family)
    return members[0], histories[0]


def evaluate(params, chain: ChainArrays, q0, v0=None, config: TrainConfig = TrainConfig()):
    """(J, q_final_ratio, trajectory) of one controller from one initial state (no gradient)."""
    q0 = jnp.asarray(q0, float)
    v0 = jnp.zeros_like(q0) if v0 is None else jnp.asarray(v0, float)
    traj = closed_loop.rollout_jit(params, chain, q0, v0, n_steps=config.horizon)
    j = objective.cost(traj, diagonal_masses(chain), config.q_weight, config.r_weight, config.reading)
    return float(j), float(objective.q_final_ratio(traj, q0)), traj
