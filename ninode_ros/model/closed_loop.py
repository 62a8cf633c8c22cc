"""The sampled-data closed loop (controller + chain) and its quadratic cost: THE rollout used everywhere.

Per step k (zero-order hold, controller period = plant timestep h; `rollout_at_controller_step` for a controller
that ticks at another whole multiple or fraction of it, as a node with its own rate_hz does):
    read q_k;  (x2_{k+1}, u_k) = step(params, x2_k, q_k, z, h);  (q, v)_{k+1} = plant_step(q_k, v_k, u_k)
Cost (paper eq. (loss)):  J = sum_{k=0}^{N-1} x_{k+1}^T Q x_{k+1} + u_k^T R u_k  with x = (q, qdot) by default
(Q = q_weight I, R = r_weight I), or x = (q, p), p = M qdot, with reading='qp'.

Training, the experiment, the LQR reference, the ROS lockstep test and replay all go through `simulate` (the one
scan over plant_step) and `cost`; the open-loop reference drives the same plant_step with a force sequence
(`open_loop_trajectory`). Everything here is a pure JAX function: jit it with
`n_steps` static (see `rollout_jit`), vmap it over initial states (`rollout_batch`), differentiate it w.r.t. params.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp

from ninode_ros.model import controllers
from ninode_ros.model.objective import Trajectory
from plant_sim import imperfections as imp
from plant_sim.dynamics import ChainArrays, plant_step, plant_step_with_hidden_mode


def simulate(policy: Callable, policy_state0, chain: ChainArrays, q0, v0, n_steps: int,
             checkpoint_every: int = 0) -> Trajectory:
    """Run `policy(state, q, v) -> (state_next, force)` against the chain for n_steps (lax.scan over plant_step).

    The policy is called with the measured state before the plant moves and its force is held for one timestep.
    `checkpoint_every` > 0 (a divisor of n_steps) rematerialises the forward pass in blocks of that many steps during
    reverse-mode differentiation (memory ~ n_steps/block + block instead of n_steps); values are identical.
    """
    q0 = jnp.asarray(q0, float)
    v0 = jnp.asarray(v0, float)

    def body(carry, _):
        state, q, v = carry
        state_next, force = policy(state, q, v)
        q_next, v_next = plant_step(chain, q, v, force)
        return (state_next, q_next, v_next), Trajectory(q_next, v_next, force, state_next)

    carry0 = (policy_state0, q0, v0)
    if checkpoint_every and checkpoint_every < n_steps:
        if n_steps % checkpoint_every:
            raise ValueError(f'checkpoint_every={checkpoint_every} must divide n_steps={n_steps}')

        @jax.checkpoint
        def block(carry, _):
            return jax.lax.scan(body, carry, None, length=checkpoint_every)

        _, traj = jax.lax.scan(block, carry0, None, length=n_steps // checkpoint_every)
        return jax.tree.map(lambda a: a.reshape((n_steps,) + a.shape[2:]), traj)
    _, traj = jax.lax.scan(body, carry0, None, length=n_steps)
    return traj


def controller_policy(params, z=None, h: float | None = None, chain: ChainArrays | None = None,
                      substeps: int = 1):
    """The position-feedback policy of a controller: (x2, q, v) -> controllers.step(prepared, x2, q, z, h).

    The controller only sees q (v is ignored). `controllers.prepare` (the weight-only work: the NINODE's Cayley maps,
    the linear controllers' matrices) runs once here, outside the scan, instead of once per step: identical numbers,
    ~6x less time for a NINODE gradient through 5000 steps. Gradients flow through it to params.
    substeps > 1 (a diagnostic) advances the controller by `substeps` steps of h/substeps per sample, q still held
    for the whole sample and the force taken after the last one: J barely changing with it shows that a trained
    controller's performance is that of its continuous-time dynamics, not an artefact of the step size.
    """

    if h is None:
        h = chain.timestep
    prepared = controllers.prepare(params)

    def policy(x2, q, v):
        del v  # NI controllers (and the LSTM baseline) only see the measured positions
        if substeps == 1:
            return controllers.step(prepared, x2, q, z, h)
        x2, force = controllers.step(prepared, x2, q, z, h / substeps)
        return jax.lax.fori_loop(1, substeps, lambda _, c: controllers.step(prepared, c[0], q, z, h / substeps),
                                 (x2, force))

    return policy


def initial_positions(params, q0) -> jnp.ndarray:
    """q0 as a float array of the controller's size n; ValueError naming the shapes otherwise."""
    q0 = jnp.asarray(q0, float)
    if q0.shape != (params.config.n,):
        raise ValueError(f'rollout: q0 must have shape ({params.config.n},), got {q0.shape}')
    return q0


def rollout(params, chain: ChainArrays, q0, v0, n_steps: int, h: float | None = None, z=None,
            checkpoint_every: int = 0, substeps: int = 1) -> Trajectory:
    """The closed loop of a controller (ControllerParams) and the chain from (q0, v0, x2_0 = 0) over n_steps.

    h is the controller's step (defaults to the plant timestep; the loop is designed for h = timestep, ZOH). z is the
    optional extra controller input, held constant (None when unused). checkpoint_every: see `simulate`;
    substeps: see `controller_policy` (1 = the experiment's loop).
    """

    q0 = initial_positions(params, q0)
    policy = controller_policy(params, z, h, chain, substeps)
    return simulate(policy, controllers.initial_state(params), chain, q0, v0, n_steps, checkpoint_every)


rollout_jit = jax.jit(rollout, static_argnames=('n_steps', 'h', 'checkpoint_every', 'substeps'))


MAX_STEP_RATIO = 1000       # controller step / plant timestep (or its inverse) that rollout_at_controller_step takes


def controller_period_in_plant_steps(controller_h: float, plant_h: float) -> tuple[int, int]:
    """(hold, substeps) of a controller with step controller_h on a plant with timestep plant_h: the controller
    ticks once every `hold` plant steps (controller_h = hold * plant_h), or `substeps` times per plant step with q
    held (controller_h = plant_h / substeps); one of them is 1. ValueError when neither ratio is a whole number (to
    1e-9 relative): such a loop has no fixed sampled-data form; ValueError too beyond MAX_STEP_RATIO either way (a
    recording's h of 1e-300 s would ask for 1e297 controller steps per plant step)."""
    if not (controller_h > 0 and plant_h > 0 and math.isfinite(controller_h) and math.isfinite(plant_h)):
        raise ValueError(f'controller step {controller_h} s and plant timestep {plant_h} s must be positive and finite')
    for ratio, as_hold in ((controller_h / plant_h, True), (plant_h / controller_h, False)):
        if ratio > MAX_STEP_RATIO:
            raise ValueError(f'the controller step {controller_h:g} s is more than {MAX_STEP_RATIO} times '
                             f'{"longer" if as_hold else "shorter"} than the plant timestep {plant_h:g} s')
        whole = round(ratio)
        if whole >= 1 and abs(ratio - whole) <= 1e-9 * ratio:
            return (whole, 1) if as_hold else (1, whole)
    raise ValueError(f'the controller step {controller_h:g} s is not a whole multiple or fraction of the plant '
                     f'timestep {plant_h:g} s')


def held_rollout(params, chain: ChainArrays, q0, v0, n_steps: int, h: float, hold: int, z=None) -> Trajectory:
    """The closed loop over n_steps plant steps with a controller of step h that ticks once every `hold` plant steps
    (at k = 0, hold, 2 hold, ...) and holds its force in between; hold = 1 is `rollout` with that h. Trajectory.x2
    is the controller state after each plant step. Pure and jittable (n_steps, h, hold static)."""
    q0 = initial_positions(params, q0)
    tick = controller_policy(params, z, h, chain)

    def held(state, q, v):
        x2, force, phase = state
        x2, force = jax.lax.cond(phase == 0, lambda: tick(x2, q, v), lambda: (x2, force))
        return (x2, force, (phase + 1) % hold), force

    state0 = (controllers.initial_state(params), jnp.zeros(params.config.n), jnp.asarray(0))
    traj = simulate(held, state0, chain, q0, v0, n_steps)
    return traj._replace(x2=traj.x2[0])


held_rollout_jit = jax.jit(held_rollout, static_argnames=('n_steps', 'h', 'hold'))


def rollout_at_controller_step(params, chain: ChainArrays, q0, v0, n_steps: int, controller_h: float,
                               z=None) -> Trajectory:
    """The closed loop over n_steps plant steps with the controller at its own step controller_h (a node running
    at rate_hz = 1 / controller_h against the plant's timestep), compiled: it ticks once every `hold` plant steps
    with its force held in between (held_rollout), or `substeps` times per plant step (rollout's substeps), as
    controller_period_in_plant_steps says. With controller_h = the plant timestep it is `rollout`, step for step.
    Needs a concrete chain (not inside jit). ValueError for a step that is neither."""
    hold, substeps = controller_period_in_plant_steps(float(controller_h), float(chain.timestep))
    if hold == 1:
        return rollout_jit(params, chain, q0, v0, n_steps=int(n_steps), z=z, substeps=substeps)
    return held_rollout_jit(params, chain, q0, v0, n_steps=int(n_steps), h=float(controller_h), hold=hold, z=z)


@partial(jax.jit, static_argnames=('n_steps', 'h', 'checkpoint_every'))
def rollout_batch(params, chain: ChainArrays, q0s, v0s, n_steps: int, h: float | None = None, z=None,
                  checkpoint_every: int = 0) -> Trajectory:
    """`rollout` vmapped over initial states q0s, v0s of shape (B, n); every field gets a leading axis B."""
    return jax.vmap(lambda q0, v0: rollout(params, chain, q0, v0, n_steps, h, z, checkpoint_every))(q0s, v0s)


def open_loop_trajectory(chain: ChainArrays, q0, v0, forces) -> Trajectory:
    """The chain driven by a fixed force sequence (N, n), as a Trajectory (x2 empty): the same plant_step per step,
    with the forces scanned as inputs (so the gradient w.r.t. the forces costs O(N), not O(N^2))."""
    forces = jnp.asarray(forces, float)

    def body(carry, force):
        q, v = carry
        q_next, v_next = plant_step(chain, q, v, force)
        return (q_next, v_next), (q_next, v_next)

    _, (qs, vs) = jax.lax.scan(body, (jnp.asarray(q0, float), jnp.asarray(v0, float)), forces)
    return Trajectory(qs, vs, forces, jnp.zeros(forces.shape[:-1] + (0,)))


def imperfect_rollout(params, chain: ChainArrays, imperfections, q0, v0, n_steps: int, noise=None,
                      saturation=None, z=None) -> Trajectory:
    """The closed loop of `rollout` on a plant with imperfections (plant_sim.imperfections: the same equations, in
    the same order, as the plant node), from (q0, v0, x2_0 = 0): the controller sees y_k (noisy, quantised, delayed),
    the plant gets the saturated force plus the hidden mode's pull. The Trajectory holds the TRUE states and the
    applied (saturated) forces, so `objective.cost` of it is the J the plant really incurred.

    noise: the (n_steps, n) sensor noise (default `noise_sequence(imperfections, n, n_steps)`, zeros when none);
    saturation: the per-joint force bound (default from imperfections, inf where none). `imperfect_rollout_jit` takes
    n_steps and imperfections static and noise and saturation traced, so a sweep over noise levels or saturation
    bounds compiles once per (delay, resolution, hidden mode).
    """
    n = params.config.n
    q0 = jnp.asarray(q0, float)
    v0 = jnp.asarray(v0, float)
    if noise is None:
        noise = imp.noise_sequence(imperfections, n, n_steps)
    noise = jnp.asarray(noise, float)
    if noise.shape != (n_steps, n):
        raise ValueError(f'imperfect_rollout: noise must have shape ({n_steps}, {n}), got {noise.shape}')
    limits = jnp.asarray(imperfections.saturation_array(n) if saturation is None else saturation, float)
    resolution = jnp.asarray(imperfections.resolution, float)
    mode = imperfections.hidden_mode
    delay = imperfections.delay_steps
    policy = controller_policy(params, z, None, chain)

    def reading(q, noise_k):
        return imp.quantised(q + noise_k, resolution, jnp)

    def body(carry, noise_k):
        x2, q, v, buffer, s, s_dot = carry
        buffer = jnp.concatenate([buffer[1:], reading(q, noise_k)[None]])
        x2_next, command = policy(x2, buffer[0], v)
        force = imp.saturated(command, limits, jnp)
        if mode is None:
            q_next, v_next = plant_step(chain, q, v, force)
        else:
            q_next, v_next, s, s_dot = plant_step_with_hidden_mode(chain, mode, q, v, s, s_dot, force)
        return (x2_next, q_next, v_next, buffer, s, s_dot), Trajectory(q_next, v_next, force, x2_next)

    first = reading(q0, noise[0])
    buffer0 = jnp.broadcast_to(first, (delay + 1, n))
    j = mode.joint if mode is not None else 0
    carry0 = (controllers.initial_state(params), q0, v0, buffer0, q0[j], v0[j])
    _, traj = jax.lax.scan(body, carry0, noise)
    return traj


imperfect_rollout_jit = jax.jit(imperfect_rollout, static_argnames=('imperfections', 'n_steps'))
