"""Speed of the MJCF tree dynamics (plant_sim.tree) against MuJoCo C and MJX, for every params/*.xml model.

For each model: MuJoCo C steps/s (mujoco.rollout, the C loop, one thread); plant_sim.tree rollout steps/s (a jitted
lax.scan of tree_step over 5000 steps) and gradient steps/s (jitted value_and_grad of a quadratic cost of a
5000-step rollout w.r.t. a constant force input); the same two figures for MJX (mujoco.mjx.put_model, mjx.step in a
lax.scan) over fewer steps (MJX_STEPS, it is much slower on a CPU), and the ratio tree/MJX of steps per second.
Compile times are excluded from the rates (one warm-up call) and printed apart. JAX on the CPU, float64.

    .venv/bin/python benchmarks/bench_mjcf_dynamics.py [--steps 5000] [--mjx-steps 500] [--repeats 3]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ninode_ros.model.jax_config import configure_jax  # noqa: E402

configure_jax()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import mujoco.rollout  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from plant_sim.tree import tree_arrays, tree_rollout  # noqa: E402


def best_seconds(fn, repeats: int) -> tuple[float, float]:
    """(seconds of the first call, compile included; best seconds of `repeats` further calls)."""
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return first, min(times)


def random_forces(model: mujoco.MjModel, steps: int) -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.1, 0.1, (steps, model.nv))


def ctrl_of_forces(model: mujoco.MjModel, forces: np.ndarray) -> np.ndarray:
    """Controls of the joints' gear-1 motors that apply the generalised forces `forces` (..., nv)."""
    return forces[..., model.jnt_dofadr[model.actuator_trnid[:, 0]]]


def mujoco_c_rate(model: mujoco.MjModel, steps: int, repeats: int) -> float:
    data = mujoco.MjData(model)
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    control = ctrl_of_forces(model, random_forces(model, steps))[None]
    _, seconds = best_seconds(lambda: mujoco.rollout.rollout(model, data, state[None], control), repeats)
    return steps / seconds


def quadratic_cost(qs, vs):
    return jnp.mean(jnp.sum(qs ** 2, axis=-1) + 0.01 * jnp.sum(vs ** 2, axis=-1))


def tree_rates(model: mujoco.MjModel, steps: int, repeats: int) -> dict:
    tree = tree_arrays(model)
    q0, forces = jnp.full(model.nv, 0.01), jnp.asarray(random_forces(model, steps))
    rollout = jax.jit(tree_rollout)

    def cost(u):
        return quadratic_cost(*tree_rollout(tree, q0, jnp.zeros(model.nv), forces + u))

    gradient = jax.jit(jax.value_and_grad(cost))
    first, seconds = best_seconds(lambda: rollout(tree, q0, jnp.zeros(model.nv), forces), repeats)
    grad_first, grad_seconds = best_seconds(lambda: gradient(jnp.zeros(model.nv)), repeats)
    qs, _ = rollout(tree, q0, jnp.zeros(model.nv), forces)
    return dict(rate=steps / seconds, compile=first - seconds, grad_rate=steps / grad_seconds,
                grad_compile=grad_first - grad_seconds, qs=np.asarray(qs))


def mjx_rates(model: mujoco.MjModel, steps: int, repeats: int, with_gradient: bool) -> dict:
    mjx_model = mjx.put_model(model)
    actuated_dof = jnp.asarray(model.jnt_dofadr[model.actuator_trnid[:, 0]])
    qpos0 = jnp.full(model.nv, 0.01) + model.qpos_spring
    forces = jnp.asarray(random_forces(model, steps))

    def rollout(u):
        def body(data, force):
            stepped = mjx.step(mjx_model, data.replace(ctrl=(force + u)[actuated_dof]))
            # MJX 3.17 under float64 returns some tendon index arrays as int64 that make_data made int32
            stepped = jax.tree_util.tree_map(lambda new, old: new.astype(old.dtype), stepped, data)
            return stepped, (stepped.qpos - model.qpos_spring, stepped.qvel)

        start = mjx.make_data(mjx_model).replace(qpos=qpos0)
        return jax.lax.scan(body, start, forces)[1]

    forward = jax.jit(rollout)
    zero = jnp.zeros(model.nv)
    first, seconds = best_seconds(lambda: forward(zero), repeats)
    result = dict(rate=steps / seconds, compile=first - seconds, qs=np.asarray(forward(zero)[0]))
    if with_gradient:
        gradient = jax.jit(jax.value_and_grad(lambda u: quadratic_cost(*rollout(u))))
        grad_first, grad_seconds = best_seconds(lambda: gradient(zero), repeats)
        result.update(grad_rate=steps / grad_seconds, grad_compile=grad_first - grad_seconds)
    return result


def mjx_cells(tree: dict, mjx_result: dict | None, mjx_steps: int) -> str:
    """The table's MJX columns: rates, tree/MJX ratios and the largest deviation of MJX's positions from the tree's."""
    if mjx_result is None:
        return f'{"-":>11} {"-":>10} {"-":>9} {"-":>13} {"-":>17}'
    deviation = np.max(np.abs(mjx_result['qs'] - tree['qs'][:mjx_steps]))
    if 'grad_rate' in mjx_result:
        gradient = f'{mjx_result["grad_rate"]:10.0f}', f'{tree["grad_rate"] / mjx_result["grad_rate"]:13.1f}'
    else:
        gradient = f'{"(skipped)":>10}', f'{"-":>13}'
    return (f'{mjx_result["rate"]:11.0f} {gradient[0]} {tree["rate"] / mjx_result["rate"]:9.1f} {gradient[1]} '
            f'{deviation:17.2e}')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--steps', type=int, default=5000)
    parser.add_argument('--mjx-steps', type=int, default=500)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--mjx-grad-max-nv', type=int, default=3,
                        help='MJX gradients only for models with at most this many dofs: XLA takes minutes to compile '
                             'them beyond (beam_10link: 2 min on 2 cores, 2026-12-17)')
    args = parser.parse_args()
    paths = sorted((REPO / 'params').glob('*.xml'))
    print(f'JAX {jax.__version__} on {jax.devices()[0].platform}, MuJoCo {mujoco.__version__}; tree: {args.steps} '
          f'steps per rollout; MJX: {args.mjx_steps} steps per rollout (fewer: it is slow on a CPU), rates per step')
    header = (f'{"model":24} {"nv":>4} {"C steps/s":>10} {"tree steps/s":>12} {"tree grad/s":>11} '
              f'{"MJX steps/s":>11} {"MJX grad/s":>10} {"tree/MJX":>9} {"grad tree/MJX":>13} {"max|q_MJX-q_tree|":>17}')
    rows, compiles = [header, '-' * len(header)], []
    for path in paths:
        model = mujoco.MjModel.from_xml_path(str(path))
        c_rate = mujoco_c_rate(model, args.steps, args.repeats)
        tree = tree_rates(model, args.steps, args.repeats)
        compiles.append(f'{path.stem}: tree {tree["compile"]:.1f} s, tree gradient {tree["grad_compile"]:.1f} s')
        try:
            mjx_result = mjx_rates(model, args.mjx_steps, args.repeats, model.nv <= args.mjx_grad_max_nv)
        except NotImplementedError as error:        # a feature MJX does not support
            mjx_result = None
            compiles[-1] += f'; MJX: not supported ({error})'
        if mjx_result is not None:
            compiles[-1] += f'; MJX {mjx_result["compile"]:.1f} s'
            if 'grad_compile' in mjx_result:
                compiles[-1] += f', MJX gradient {mjx_result["grad_compile"]:.1f} s'
        cells = mjx_cells(tree, mjx_result, args.mjx_steps)
        rows.append(f'{path.stem:24} {model.nv:4d} {c_rate:10.0f} {tree["rate"]:12.0f} {tree["grad_rate"]:11.0f} '
                    + cells)
        print(rows[-1], flush=True)
    print('\n' + '\n'.join(rows))
    print('\ncompile times (first call less a warm call):\n  ' + '\n  '.join(compiles))


if __name__ == '__main__':
    main()
