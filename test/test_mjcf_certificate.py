"""The certificate on MJCF plants: a random certified NINODE (both variants) on each example plant gives a closed
loop whose Jacobian at the origin is Hurwitz and whose Lyapunov function W never rises along the continuous loop.

Where the exactly dissipative discrete loop (docs/model.md §7.5) does not apply -- it is written for the chain's
constant diagonal M; an MJCF plant's M(q) depends on q -- W is checked along the continuous closed loop
(certified_loop.closed_loop_field, M(q) and the bias force of plant_sim.tree) integrated by classic RK4 with a step
far below the loop's time scales: W may then rise only by RK4's local error, bounded here by W_RISE_TOLERANCE x W(0)
per step (measured rises are ~1e-12 of W(0))."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.model import certified_loop, controllers
from ninode_ros.model.ninode import STIFFNESS_SCALED
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness
from plant_sim.plant_file import load_plant

from support import PARAMS

EXAMPLES = ('plant_arm_3link.yaml', 'plant_beam_10link.yaml', 'plant_chain_3mass_linear.yaml')
RK4_STEP = 1e-4                  # s: 20x below the plants' 2 ms timestep
STEPS = 1500                     # 0.15 s of the loop, where W falls fastest
W_RISE_TOLERANCE = 1e-9          # per step, relative to W(0)


def rk4_w_trace(params, arrays, q0, v0):
    """W along RK4 steps of the continuous closed loop from (q0, v0, x2 = 0)."""
    n = params.config.n
    field = jax.tree_util.Partial(certified_loop.closed_loop_field, params, arrays)

    def step(state, _):
        k1 = field(state)
        k2 = field(state + 0.5 * RK4_STEP * k1)
        k3 = field(state + 0.5 * RK4_STEP * k2)
        k4 = field(state + RK4_STEP * k3)
        state = state + RK4_STEP / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        w = certified_loop.lyapunov(params, arrays, state[:n], state[n:2 * n], state[2 * n:])
        return state, w

    state0 = jnp.concatenate([q0, v0, controllers.initial_state(params)])
    w0 = certified_loop.lyapunov(params, arrays, q0, v0, controllers.initial_state(params))
    _, ws = jax.lax.scan(step, state0, None, length=STEPS)
    return jnp.concatenate([w0[None], ws])


@pytest.mark.slow
@pytest.mark.parametrize('scaled', [False, True], ids=['paper', 'stiffness_scaled'])
@pytest.mark.parametrize('plant_file', EXAMPLES)
def test_a_random_certified_ninode_is_stable_on_each_mjcf_example(plant_file, scaled):
    plant = load_plant(PARAMS / plant_file)
    eta, stiffness = plant_eta(plant), plant_stiffness(plant)
    config = {'n': plant.n, **(STIFFNESS_SCALED if scaled else {})}
    raw = controllers.init_controller('ninode', config, 3, eta, stiffness)
    certificate = controllers.certificate(raw, eta, stiffness)
    assert certificate.holds, certificate
    params = controllers.prepare(raw)
    arrays = plant_arrays(plant)
    jacobian = np.asarray(jax.jit(certified_loop.origin_jacobian)(params, arrays))
    assert np.linalg.eigvals(jacobian).real.max() < 0
    q0 = jnp.asarray(plant.initial_positions)
    ws = np.asarray(jax.jit(rk4_w_trace)(params, arrays, q0, jnp.zeros_like(q0)))
    assert ws[0] > 0 and np.all(np.isfinite(ws))
    assert np.diff(ws).max() <= W_RISE_TOLERANCE * ws[0], np.diff(ws).max() / ws[0]
    assert ws[-1] < ws[0]
