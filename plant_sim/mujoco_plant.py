"""The chain as a MuJoCo model: MJCF generation, a MuJoCo C plant, and an MJX backend.

Each mass is a body directly under the world with one slide joint along x, so qpos = q (absolute positions), and a
motor actuator with gear 1 (ctrl = force on that mass). The spring forces, linear and cubic, are applied every step as
the generalised force `qfrc_applied = plant_sim.dynamics.spring_force(q)`, the single implementation of the spring law.
Optional damping is MuJoCo joint damping, which the Euler integrator treats implicitly (reproduced by plant_step).

MuJoCo's own warnings: `MujocoPlant.step` returns the warnings MuJoCo raised during the step (`MujocoWarning`s
read from the counters in `data.warning`, which it then sets back to zero; an empty tuple normally). MuJoCo checks
positions, velocities, accelerations (mj_checkPos/Vel/Acc) and controls: a NaN, an inf or a magnitude above
MJ_MAXVAL makes it warn and silently carry on -- for BADQPOS/BADQVEL/BADQACC after RESETTING the whole state to
qpos0 (zero positions and velocities, time 0), for BADCTRL after ignoring the controls. After those warnings
(`MujocoWarning.unstable`) the state does not continue the trajectory; a caller must not present it as the next state.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from plant_sim.chain import ChainDescription
from plant_sim.dynamics import spring_force


def chain_mjcf(chain: ChainDescription) -> str:
    """MJCF text of the chain: Euler integrator, no gravity, no contacts, slide joints, motors with gear 1."""
    bodies, motors = [], []
    for i, name in enumerate(chain.joint_names):
        bodies.append(
            f'    <body name="{name}" pos="0 0 0">\n'
            f'      <joint name="{name}" type="slide" axis="1 0 0" damping="{chain.damping[i]!r}"/>\n'
            f'      <inertial pos="0 0 0" mass="{chain.masses[i]!r}" diaginertia="1e-6 1e-6 1e-6"/>\n'
            f'      <geom type="box" size="0.02 0.02 0.02" pos="0 {0.06 * i!r} 0" contype="0" conaffinity="0"/>\n'
            f'    </body>')
        motors.append(f'    <motor name="{name}" joint="{name}" gear="1"/>')
    return (f'<mujoco model="mass_spring_chain_{chain.n}">\n'
            f'  <option timestep="{chain.timestep!r}" integrator="Euler" gravity="0 0 0">\n'
            f'    <flag contact="disable"/>\n'
            f'  </option>\n'
            f'  <worldbody>\n' + '\n'.join(bodies) + '\n  </worldbody>\n'
            '  <actuator>\n' + '\n'.join(motors) + '\n  </actuator>\n'
            '</mujoco>\n')


MJ_MAXVAL = 1e10     # MuJoCo's bound on qpos/qvel/qacc/ctrl magnitudes (mjMAXVAL): beyond it, see the module docstring
WARNING_KINDS = tuple(sorted((name for name in dir(mujoco.mjtWarning) if name.startswith('mjWARN_')),
                             key=lambda name: int(getattr(mujoco.mjtWarning, name))))
UNSTABLE_WARNINGS = frozenset({'mjWARN_BADQPOS', 'mjWARN_BADQVEL', 'mjWARN_BADQACC', 'mjWARN_BADCTRL'})


@dataclasses.dataclass(frozen=True)
class MujocoWarning:
    """One kind of MuJoCo warning raised during a step: `count` new occurrences, `text` MuJoCo's own message."""

    kind: str       # e.g. 'mjWARN_BADQACC'
    count: int
    text: str

    @property
    def unstable(self) -> bool:
        """MuJoCo reset the state (or ignored the controls): the state after the step does not continue the last."""
        return self.kind in UNSTABLE_WARNINGS


class MujocoPlant:
    """The plant simulated by MuJoCo C: the chain (its MJCF from chain_mjcf, springs applied as qfrc_applied) or an
    MJCF plant (plant_sim.mjcf_plant.MjcfDescription: its own model, whose springs MuJoCo applies). `step(force)`
    applies the force for one timestep (zero-order hold; ctrl = force, one gear-1 motor per joint) and returns the
    MuJoCo warnings of that step (see the module docstring). Positions are q = qpos - springref (the chain's
    springref is 0)."""

    def __init__(self, chain):
        self.chain = chain
        self._is_chain = isinstance(chain, ChainDescription)
        text = chain_mjcf(chain) if self._is_chain else chain.mjcf_text
        self.model = mujoco.MjModel.from_xml_string(text)
        self.data = mujoco.MjData(self.model)
        self._reference = np.asarray(self.model.qpos_spring, float).copy()
        if self._is_chain:
            self._k_linear = np.asarray(chain.k_linear, float)
            self._k_cubic = np.asarray(chain.k_cubic, float)
        self.reset()

    def reset(self, q0=None, v0=None) -> None:
        """Back to the plant's initial state (or the given one), time 0."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self._reference + np.asarray(self.chain.initial_positions if q0 is None else q0, float)
        self.data.qvel[:] = self.chain.initial_velocities if v0 is None else v0
        mujoco.mj_forward(self.model, self.data)
        self.data.warning.number[:] = 0

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos - self._reference

    @property
    def v(self) -> np.ndarray:
        return self.data.qvel.copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def step(self, force, extra_force=None) -> tuple[MujocoWarning, ...]:
        """One timestep with `force` (n finite numbers, else ValueError) on the actuators, plus `extra_force` (n
        numbers, optional) as a generalised force on the joints (a hidden mode's pull: plant_sim.imperfections);
        returns the warnings MuJoCo raised in it."""
        force = np.asarray(force, float)
        if force.shape != (self.chain.n,) or not np.all(np.isfinite(force)):
            raise ValueError(f'force must be {self.chain.n} finite numbers, got {force!r}')
        self.data.ctrl[:] = force
        if self._is_chain:
            self.data.qfrc_applied[:] = spring_force(self._k_linear, self._k_cubic, self.data.qpos)
            if extra_force is not None:
                self.data.qfrc_applied += extra_force
        elif extra_force is not None:
            self.data.qfrc_applied[:] = extra_force
        mujoco.mj_step(self.model, self.data)
        counts = self.data.warning.number
        if not counts.any():      # the common case: no warning, nothing allocated
            return ()
        return self._take_warnings(counts)

    def _take_warnings(self, counts) -> tuple[MujocoWarning, ...]:
        """The warnings counted during the step, then the counters set back to zero (so that every later occurrence
        shows: a reset inside mj_step clears the counters itself and counts 1 again)."""
        out = tuple(MujocoWarning(kind, int(counts[i]), mujoco.mju_warningText(
                        int(getattr(mujoco.mjtWarning, kind)), int(self.data.warning.lastinfo[i])))
                    for i, kind in enumerate(WARNING_KINDS) if counts[i])
        counts[:] = 0
        return out

    def rollout(self, forces) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities after each force in `forces` (N, n), from the current state."""
        qs, vs = [], []
        for f in np.asarray(forces, float):
            self.step(f)
            qs.append(self.q)
            vs.append(self.v)
        return np.array(qs), np.array(vs)


class MjxPlant:
    """The same MJCF stepped by MJX (JAX), with the same spring forces: the generic path for MJCF plants.

    About 500x slower than plant_sim.dynamics.plant_step on a CPU; use it to cross-check, not to train.
    """

    def __init__(self, chain: ChainDescription):
        from mujoco import mjx  # lazy: MJX loads JAX; the plant node uses only the C MuJoCo plant
        self.chain = chain
        self.model = mujoco.MjModel.from_xml_string(chain_mjcf(chain))
        self.mjx_model = mjx.put_model(self.model)
        self._mjx = mjx

    def rollout(self, q0, v0, forces):
        """(q, v) after each force of `forces` (N, n) from (q0, v0); jitted lax.scan over mjx.step."""
        import jax  # lazy: as above, JAX only for the MJX plant
        import jax.numpy as jnp  # lazy: as above
        mjx = self._mjx
        k_l = jnp.asarray(self.chain.k_linear)
        k_n = jnp.asarray(self.chain.k_cubic)
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=jnp.asarray(q0), qvel=jnp.asarray(v0))

        def body(d, force):
            d = d.replace(ctrl=force, qfrc_applied=spring_force(k_l, k_n, d.qpos))
            d = mjx.step(self.mjx_model, d)
            return d, (d.qpos, d.qvel)

        _, (qs, vs) = jax.jit(lambda d, f: jax.lax.scan(body, d, f))(data, jnp.asarray(forces))
        return qs, vs
