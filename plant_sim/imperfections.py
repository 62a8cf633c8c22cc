"""What makes a real plant differ from its model: sensor noise, quantisation, measurement delay, force saturation and
an unmodelled (hidden) mode. Seeded, all off by default, the same functions in the plant node and the offline loop.

Per step k, with q_k, v_k the true state (the plant node and `ninode_ros.model.closed_loop.imperfect_rollout`
alike):

    reading m_k   = quantised(q_k + noise_k)              noise_k ~ N(0, diag(noise_std^2)), row k of noise_rows
    measured y_k  = m_{k - delay_steps}  (m_0 while k < delay_steps); the controller's input is y_k
    applied f_k   = clip(u_k, -force_saturation, force_saturation)   (the actuator; u_k the commanded force)
    hidden mode   = a mass m_h at position s, tied to joint j by a spring k_h and a damper c_h; it pulls joint j with
                    g_k = k_h (s_k - q_j,k) + c_h (sdot_k - v_j,k) and moves by semi-implicit Euler:
                    sdot_{k+1} = sdot_k - h g_k / m_h,  s_{k+1} = s_k + h sdot_{k+1};  s_0 = q_j,0, sdot_0 = v_j,0
    plant step    = (q, v)_{k+1} = plant_step(q_k, v_k, f_k + g_k e_j)  (the hidden pull is a generalised force)

`quantised`, `saturated`, `hidden_pull` and `hidden_mode_step` take the array module (numpy or jax.numpy) as `xp`:
one definition of each equation for the node (numpy) and the differentiable loop (JAX). `noise_rows` draws the noise
from numpy's PCG64 seeded with `seed`, one row of n per sample, so the node (one row per step) and the offline loop
(all rows at once) see the same numbers.

What the stability theorem covers (docs/model.md §4.10): the hidden mode (a passive mass-spring-damper that carries no
static force, so eta and K are unchanged) is covered; noise, quantisation, delay and saturation are not.

`imperfections_from_parameters(values, plant)` validates the plant node's `imperfections.*` parameters against the
plant (one-line ImperfectionError naming the parameter); `Imperfections.to_dict` / `imperfections_from_dict` are the
plant report's form (recorded with every session).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

PREFIX = 'imperfections.'
FIELDS = ('seed', 'noise_std', 'resolution', 'delay_steps', 'force_saturation', 'hidden_mode.joint',
          'hidden_mode.mass', 'hidden_mode.stiffness', 'hidden_mode.damping')
MAX_SEED = 2 ** 63 - 1
MAX_NOISE_STD = 10.0          # m (or rad): a sensor noisier than this is not a sensor
MAX_RESOLUTION = 10.0         # m (or rad)
MAX_DELAY_STEPS = 1000
MAX_FORCE_SATURATION = 1e10   # N: MuJoCo's own bound on controls
HIDDEN_MASS_RANGE = (1e-6, 1e6)
MAX_HIDDEN_STIFFNESS = 1e9
MAX_HIDDEN_DAMPING = 1e9
DESCRIPTIONS = {
    'seed': 'imperfections: seed of the sensor noise (PCG64)',
    'noise_std': 'imperfections: position-sensor noise std per joint (one number for all, or a list; 0 = none)',
    'resolution': 'imperfections: encoder resolution, positions are rounded to multiples of it (0 = none)',
    'delay_steps': 'imperfections: measurement delay in whole samples (0 = none)',
    'force_saturation': 'imperfections: actuator saturation |force| per joint, N (one number or a list; 0 = none)',
    'hidden_mode.joint': "imperfections: joint the hidden mass-spring hangs on ('' = no hidden mode)",
    'hidden_mode.mass': 'imperfections: hidden mode mass (kg, or kg m^2 on a hinge)',
    'hidden_mode.stiffness': 'imperfections: hidden mode spring stiffness (N/m or N m/rad)',
    'hidden_mode.damping': 'imperfections: hidden mode damping (N s/m or N m s/rad)',
}


class ImperfectionError(ValueError):
    """An imperfection parameter that is malformed or cannot work with the plant; the message names it."""


@dataclasses.dataclass(frozen=True)
class HiddenMode:
    """A mass `mass` tied to joint `joint` (index) by a spring `stiffness` and a damper `damping`, unseen by the
    controller."""

    joint: int
    mass: float
    stiffness: float
    damping: float = 0.0


@dataclasses.dataclass(frozen=True)
class Imperfections:
    """Every imperfection of one plant run; the default is none (the plant is its model). Per-joint tuples have the
    plant's n entries; zeros mean 'none' (a zero saturation entry: that joint is not saturated)."""

    seed: int = 0
    noise_std: tuple[float, ...] = ()
    resolution: float = 0.0
    delay_steps: int = 0
    force_saturation: tuple[float, ...] = ()
    hidden_mode: HiddenMode | None = None

    @property
    def active(self) -> bool:
        return (any(self.noise_std) or self.resolution > 0 or self.delay_steps > 0 or any(self.force_saturation)
                or self.hidden_mode is not None)

    @property
    def hides_the_plant(self) -> bool:
        """Whether the recorded /joint_states stop being the plant's own states under the delivered forces: sensor
        noise, quantisation or delay (readings, not states), or a hidden mode (dynamics the model lacks). Saturation
        alone does not: the recorded effort is the force delivered."""
        return bool(any(self.noise_std) or self.resolution > 0 or self.delay_steps > 0
                    or self.hidden_mode is not None)

    def outside_the_theorem(self) -> list[str]:
        """The imperfections present that the stability theorem does not cover (docs/model.md §4.10): all but the
        hidden mode."""
        present = [('sensor noise', any(self.noise_std)), ('quantisation', self.resolution > 0),
                   ('delay', self.delay_steps > 0), ('saturation', any(self.force_saturation))]
        return [name for name, on in present if on]

    def noise_array(self, n: int) -> np.ndarray:
        return np.asarray(self.noise_std, float) if self.noise_std else np.zeros(n)

    def saturation_array(self, n: int) -> np.ndarray:
        """Per-joint |force| bound, inf where there is none."""
        if not self.force_saturation:
            return np.full(n, np.inf)
        limits = np.asarray(self.force_saturation, float)
        return np.where(limits > 0, limits, np.inf)

    def to_dict(self) -> dict:
        mode = self.hidden_mode
        return {'seed': self.seed, 'noise_std': list(self.noise_std), 'resolution': self.resolution,
                'delay_steps': self.delay_steps, 'force_saturation': list(self.force_saturation),
                'hidden_mode': None if mode is None else dataclasses.asdict(mode)}

    def describe(self) -> str:
        """One line for the log; 'none' when inactive."""
        if not self.active:
            return 'none'
        parts = []
        if any(self.noise_std):
            parts.append(f'noise std {max(self.noise_std):.3g} (seed {self.seed})')
        if self.resolution:
            parts.append(f'resolution {self.resolution:.3g}')
        if self.delay_steps:
            parts.append(f'delay {self.delay_steps} sample{"s" if self.delay_steps > 1 else ""}')
        if any(self.force_saturation):
            parts.append(f'saturation {min(x for x in self.force_saturation if x):.3g} N')
        if self.hidden_mode is not None:
            m = self.hidden_mode
            parts.append(f'hidden mode on joint {m.joint + 1} of n (m {m.mass:.3g}, k {m.stiffness:.3g}, '
                         f'c {m.damping:.3g})')
        return ', '.join(parts)


NONE = Imperfections()


# -- the equations (numpy or jax.numpy as xp) --------------------------------------------------------------------------
def quantised(reading, resolution, xp=np):
    """`reading` rounded to the nearest multiple of `resolution` (halves up); unchanged where resolution is 0."""
    step = xp.where(resolution > 0, resolution, 1.0)
    return xp.where(resolution > 0, step * xp.floor(reading / step + 0.5), reading)


def saturated(force, limits, xp=np):
    """The force the actuator delivers: `force` clipped to [-limits, limits] (limits inf: unchanged)."""
    return xp.clip(force, -limits, limits)


def hidden_pull(stiffness, damping, s, s_dot, q_joint, v_joint):
    """The hidden mode's force on its joint: k_h (s - q_j) + c_h (sdot - v_j) (minus that on the hidden mass)."""
    return stiffness * (s - q_joint) + damping * (s_dot - v_joint)


def hidden_mode_step(mass, pull, s, s_dot, h):
    """The hidden mass after one step of h under the reaction -pull (semi-implicit Euler, as MuJoCo steps the
    plant): (s', sdot')."""
    s_dot_next = s_dot - h * pull / mass
    return s + h * s_dot_next, s_dot_next


def noise_rows(imperfections: Imperfections, n: int):
    """A generator of the sensor noise: call it for row k (n numbers) of sample k. Zeros when there is no noise (no
    random numbers are drawn then)."""
    std = imperfections.noise_array(n)
    if not std.any():
        zero = np.zeros(n)
        return lambda: zero
    rng = np.random.Generator(np.random.PCG64(imperfections.seed))
    return lambda: std * rng.standard_normal(n)


def noise_sequence(imperfections: Imperfections, n: int, samples: int) -> np.ndarray:
    """Rows 0..samples-1 of noise_rows, as one (samples, n) array."""
    row = noise_rows(imperfections, n)
    return np.array([row() for _ in range(samples)]).reshape(samples, n)


def published_readings(imperfections: Imperfections, q_true) -> np.ndarray:
    """The positions the plant node publishes when its true positions are q_true[k] at steps k = 0, 1, ... from its
    start: reading k = quantised(q_true[k] + noise row k), published delay_steps samples late (the first reading
    until the delay line has filled). Row k is what /joint_states carries at step k."""
    q_true = np.asarray(q_true, float)
    count, n = q_true.shape
    readings = quantised(q_true + noise_sequence(imperfections, n, count), imperfections.resolution)
    return readings[delayed_rows(count, imperfections.delay_steps)]


def delayed_rows(count: int, delay_steps: int) -> np.ndarray:
    """Row of a per-step array published at steps 0..count-1 with a delay of delay_steps samples."""
    return np.maximum(np.arange(count) - delay_steps, 0)


# -- validation --------------------------------------------------------------------------------------------------------
def _number(name: str, value, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ImperfectionError(f'{PREFIX}{name} = {value!r}: must be a number')
    value = float(value)
    if not (math.isfinite(value) and low <= value <= high):
        raise ImperfectionError(f'{PREFIX}{name} = {value!r}: must be in [{low:g}, {high:g}]')
    return value


def _per_joint(name: str, value, n: int, high: float) -> tuple[float, ...]:
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ImperfectionError(f'{PREFIX}{name}: {len(value)} values for {n} joints (give one number for all, '
                                    f'or {n})')
        values = tuple(_number(f'{name}[{i}]', v, 0.0, high) for i, v in enumerate(value))
    else:
        values = (_number(name, value, 0.0, high),) * n
    return values if any(values) else ()


def _integer(name: str, value, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ImperfectionError(f'{PREFIX}{name} = {value!r}: must be an integer')
    if not 0 <= value <= high:
        raise ImperfectionError(f'{PREFIX}{name} = {value}: must be in [0, {high}]')
    return value


def imperfections_from_parameters(values: dict, joint_names, timestep: float) -> Imperfections:
    """The Imperfections that `values` (field name without the prefix -> value; absent or None = default) give for a
    plant with these joints and timestep. ImperfectionError (one line, naming the parameter) when a value is
    malformed, absurd, or would make the hidden mode's explicit step unstable."""
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise ImperfectionError(f'unknown parameter {PREFIX}{unknown[0]} (known: {", ".join(FIELDS)})')
    get = {k: v for k, v in values.items() if v is not None}.get
    n = len(joint_names)
    seed = _integer('seed', get('seed', 0), MAX_SEED)
    noise = _per_joint('noise_std', get('noise_std', 0.0), n, MAX_NOISE_STD)
    resolution = _number('resolution', get('resolution', 0.0), 0.0, MAX_RESOLUTION)
    delay = _integer('delay_steps', get('delay_steps', 0), MAX_DELAY_STEPS)
    saturation = _per_joint('force_saturation', get('force_saturation', 0.0), n, MAX_FORCE_SATURATION)
    joint = get('hidden_mode.joint', '')
    mode_fields = [f for f in ('mass', 'stiffness', 'damping') if get(f'hidden_mode.{f}') is not None]
    if not isinstance(joint, str):
        raise ImperfectionError(f'{PREFIX}hidden_mode.joint = {joint!r}: must be a joint name')
    mode = None
    if joint:
        if joint not in joint_names:
            raise ImperfectionError(f'{PREFIX}hidden_mode.joint = {joint!r}: the plant has no such joint (joints: '
                                    f'{", ".join(list(joint_names)[:8])}{", ..." if n > 8 else ""})')
        for f in ('mass', 'stiffness'):
            if get(f'hidden_mode.{f}') is None:
                raise ImperfectionError(f'{PREFIX}hidden_mode.{f} is required with hidden_mode.joint')
        mass = _number('hidden_mode.mass', get('hidden_mode.mass'), *HIDDEN_MASS_RANGE)
        stiffness = _number('hidden_mode.stiffness', get('hidden_mode.stiffness'), 0.0, MAX_HIDDEN_STIFFNESS)
        damping = _number('hidden_mode.damping', get('hidden_mode.damping', 0.0), 0.0, MAX_HIDDEN_DAMPING)
        mode = HiddenMode(list(joint_names).index(joint), mass, stiffness, damping)
        check_hidden_mode_step(mode, timestep)
    elif mode_fields:
        raise ImperfectionError(f'{PREFIX}hidden_mode.{mode_fields[0]} is set but hidden_mode.joint is not')
    return Imperfections(seed, noise, resolution, delay, saturation, mode)


def check_hidden_mode_step(mode: HiddenMode, timestep: float) -> None:
    """Refuse a hidden mode that the explicit step would integrate unstably or inaccurately: its natural frequency
    sqrt(k/m) times h must stay below 0.5, and its damping rate c h / m below 0.5."""
    omega_h = timestep * math.sqrt(mode.stiffness / mode.mass)
    if omega_h >= 0.5:
        raise ImperfectionError(f'{PREFIX}hidden_mode: h sqrt(k/m) = {omega_h:.3g} with timestep {timestep:g} s; '
                                'must be < 0.5 (a softer spring or a heavier mass)')
    if timestep * mode.damping / mode.mass >= 0.5:
        raise ImperfectionError(f'{PREFIX}hidden_mode: h c/m = {timestep * mode.damping / mode.mass:.3g}; must be '
                                '< 0.5 (less damping or a heavier mass)')


def imperfections_from_dict(doc, joint_names, timestep: float) -> Imperfections:
    """The inverse of Imperfections.to_dict (a plant report's `imperfections`; None = none), validated as the
    parameters are."""
    if doc is None:
        return NONE
    if not isinstance(doc, dict):
        raise ImperfectionError('imperfections: expected a mapping')
    mode = doc.get('hidden_mode')
    values = {k: doc.get(k) for k in ('seed', 'resolution', 'delay_steps')}
    values['noise_std'] = doc.get('noise_std') or 0.0
    values['force_saturation'] = doc.get('force_saturation') or 0.0
    if mode is not None:
        if not isinstance(mode, dict) or not isinstance(mode.get('joint'), int) or isinstance(mode.get('joint'), bool) \
                or not 0 <= mode['joint'] < len(joint_names):
            raise ImperfectionError(f'imperfections: hidden_mode {str(mode)[:60]} must name a joint index')
        values['hidden_mode.joint'] = list(joint_names)[mode['joint']]
        for f in ('mass', 'stiffness', 'damping'):
            values[f'hidden_mode.{f}'] = mode.get(f)
    unknown = sorted(set(doc) - {'seed', 'noise_std', 'resolution', 'delay_steps', 'force_saturation', 'hidden_mode'})
    if unknown:
        raise ImperfectionError(f'imperfections: unknown field {str(unknown[0])[:60]!r}')
    return imperfections_from_parameters(values, joint_names, timestep)
