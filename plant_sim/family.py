"""Plant families: one nominal plant and a range for each physical parameter; the certificate constant of the family.

A family file is a ROS 2 parameter file for the node `plant_family`, read with rcl's parser like every plant file
(plant_sim.parameter_file: one file, one meaning):

    plant_family:
      ros__parameters:
        plant: plant_3mass.yaml          # the nominal plant file, relative to this file (a chain)
        seed: 0                          # members are drawn from numpy's Generator(seed)
        scale:
          masses: [0.5, 2.0]             # member masses = nominal masses x factors drawn uniformly from [0.5, 2.0]
          k_linear: [1.0, 2.0]           # one factor per entry, independently; a parameter without a range is fixed
          k_cubic: [1.0, 1.0]            # (optional, like damping)
          damping: [0.0, 3.0]

A range is [low, high] with 0 <= low <= high <= MAX_SCALE (low > 0 for masses and k_linear, so every member is a
valid chain); every corner member (each parameter at either end) must itself be a valid plant (load_family checks
each corner of a chain or an MJCF family in one loop; a member that is not is named by its factors).

The certificate constant of the family (docs/model.md §4.9). The certificate depends on the plant only through its
stiffness matrix K = D^T diag(k_linear) D (eta = lambda_min(K); the stiffness-scaled NINODE's eta_S =
lambda_min(K_c^{-1/2} K K_c^{-1/2})), not on the masses, the damping or the hardening cubic springs. K is linear in
k_linear with positive semidefinite terms, so the member with every k_linear at the low end of its range -- the
softest member -- has the Loewner-smallest K of the family: K(member) >= K(softest), hence eta and eta_S of every
member are at least the softest member's, and the softest member belongs to the family. A certificate against the
softest member therefore holds for every member, and the family constants are exact (attained), not bounds.

MJCF plants (the nominal plant file names `model.mjcf`): the scaled fields are instead

        scale:
          masses: [0.8, 1.5]             # every body's mass AND rotational inertia x one factor per body (a denser
                                         # body, centre of mass unchanged); one factor per body, world excluded
          joint_stiffness: [0.9, 1.1]    # one factor per joint
          tendon_stiffness: [0.9, 1.1]   # one factor per fixed tendon (its spring)
          joint_damping: [0.5, 2.0]      # one factor per joint

and the member is the compiled nominal model with those arrays scaled (MjcfMember; MuJoCo's derived constants
recomputed by mj_setConst). The constants are the proved bounds of plant_sim.mjcf_bounds at the family's weakest
corner (docs/model.md §4.9): K_s is linear in the joint and tendon stiffnesses with positive semidefinite terms, and
the gravity Hessian bound B is linear in the body masses with nonnegative entries, so every member has K_s >=
K_s(corner) and ||B|| <= ||B(corner)|| for the corner with every stiffness at its low end and every mass at its high
end:
eta(member) >= eta(corner) and K(member) = K_s - ||B|| I >= K(corner). These are bounds, like the nominal plant's,
not attained minima. A masses range is refused when some body's own weight pulls a joint at q = 0 (the equilibrium
would then move with the mass ratios), and the weakest corner must itself have a positive eta.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
from pathlib import Path

import mujoco
import numpy as np

from ninode_ros.text import clip
from plant_sim.chain import FAMILY_NODE_NAME, MAX_PLANT_FILE_BYTES, ChainDescription, PlantDescriptionError
from plant_sim.mjcf_bounds import MjcfBoundError, certified_stiffness, check_certifiable
from plant_sim.mjcf_class import EQUILIBRIUM_RTOL, MjcfClassError, body_name, effective_gravity, joint_name
from plant_sim.parameter_file import ParameterFileError, fully_qualified, nested, read_parameters
from plant_sim.plant_file import load_plant
from plant_sim.step_stability import mjcf_step_problem

SCALED_FIELDS = ('masses', 'k_linear', 'k_cubic', 'damping')          # a chain family
MJCF_SCALED_FIELDS = ('masses', 'joint_stiffness', 'tendon_stiffness', 'joint_damping')   # an MJCF family
POSITIVE_FIELDS = ('masses', 'k_linear')      # a zero factor would make a member that is not a plant
MAX_SCALE = 1e6
MAX_SEED = 2**63 - 1
MAX_SAMPLES = 1_000_000
MAX_MEMBERS_BYTES = 4 << 30      # the members one sample may hold (plus what their closed loops need, in batches)
MEMBER_OVERHEAD_BYTES = 2048     # per member: the dataclass, its dict and tuples (measured: 944 bytes for n = 3)
BYTES_PER_ENTRY = 48             # per factor or initial-state entry (a Python float in a tuple: 32)
# The corner every certificate of a family is checked against (weakest_member): field -> 0 (low end) / 1 (high end).
WEAKEST_CHAIN_CORNER = {'k_linear': 0}
WEAKEST_MJCF_CORNER = {'joint_stiffness': 0, 'tendon_stiffness': 0, 'masses': 1}


class FamilyError(PlantDescriptionError):
    """A family file that cannot be used; the message names the file and the key."""


@dataclasses.dataclass(frozen=True, eq=False)
class MjcfMember:
    """A member of an MJCF family: the nominal compiled model with body masses and inertias, joint and tendon
    stiffnesses and joint damping scaled by `factors` (scaled_model), its proved eta (> 0) and the nominal initial
    state. What plant_sim.dynamics reads of an MJCF plant: `model` (rebuilt from the shared nominal model on each
    access, so a member holds its factors, not a model copy), `eta`, `stiffness` (the certified K of that model) and
    `timestep`. It has no model text, so it is simulated and certified, not written to a plant file. Its content
    hash names the nominal model's text and the factors (member_hash)."""

    nominal_model: mujoco.MjModel
    factors: dict
    eta: float
    initial_positions: tuple[float, ...]
    initial_velocities: tuple[float, ...]
    hash: str

    @property
    def model(self) -> mujoco.MjModel:
        return scaled_model(self.nominal_model, self.factors['masses'], self.factors['joint_stiffness'],
                            self.factors['tendon_stiffness'], self.factors['joint_damping'])

    @property
    def stiffness(self) -> np.ndarray:
        return certified_stiffness(self.model)

    def content_hash(self) -> str:
        return self.hash

    @property
    def n(self) -> int:
        return self.nominal_model.njnt

    @property
    def timestep(self) -> float:
        return float(self.nominal_model.opt.timestep)


def scaled_model(model: mujoco.MjModel, mass_factors, stiffness_factors, tendon_factors,
                 damping_factors) -> mujoco.MjModel:
    """A copy of `model` with body_mass and body_inertia of body b (1..nbody-1) x mass_factors[b - 1], jnt_stiffness
    x stiffness_factors, tendon_stiffness x tendon_factors and dof_damping x damping_factors (one dof per joint), and
    MuJoCo's derived constants (subtree masses, inverse weights, dof_M0, actuator_acc0) recomputed; nothing else
    differs, and the nominal model is not modified."""
    member = copy.copy(model)
    mass_factors = np.concatenate([[1.0], np.asarray(mass_factors, float)])
    member.body_mass[:] = model.body_mass * mass_factors
    member.body_inertia[:] = model.body_inertia * mass_factors[:, None]
    member.jnt_stiffness[:] = model.jnt_stiffness * np.asarray(stiffness_factors, float)
    member.tendon_stiffness[:] = model.tendon_stiffness * np.asarray(tendon_factors, float)
    member.dof_damping[:] = model.dof_damping * np.asarray(damping_factors, float)
    mujoco.mj_setConst(member, mujoco.MjData(member))
    return member


def member_hash(nominal_hash: str, factors: dict) -> str:
    """sha256 of the nominal plant's content hash and each field's factors (name and float64 bytes, sorted by name)."""
    digest = hashlib.sha256(b'mjcf-member\0' + nominal_hash.encode())
    for name in sorted(factors):
        digest.update(name.encode() + b'\0' + np.ascontiguousarray(factors[name], dtype=np.float64).tobytes())
    return digest.hexdigest()


def unbalanced_weights(model: mujoco.MjModel) -> list[str]:
    """The bodies whose own weight pulls some joint at q = 0 (beyond the class's equilibrium tolerance): gravity is
    balanced there only by the mass ratios, which a masses range would change. [] when every body's weight alone
    is balanced (e.g. every centre of mass straight below its joints), or without gravity."""
    gravity = effective_gravity(model)
    if not gravity.any():
        return []
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos_spring
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    out = []
    jacobian = np.zeros((3, model.nv))
    for b in range(1, model.nbody):
        mujoco.mj_jacBodyCom(model, data, jacobian, None, b)
        pull = model.body_mass[b] * jacobian.T @ gravity
        reach = 1.0 + float(np.max(np.linalg.norm(data.xipos[b] - data.xanchor[:model.njnt], axis=1), initial=0.0))
        if np.max(np.abs(pull), initial=0.0) > EQUILIBRIUM_RTOL * (1.0 + float(np.linalg.norm(gravity))
                                                                  * float(model.body_mass[b]) * reach):
            j = int(np.argmax(np.abs(pull)))
            out.append(f'{body_name(model, b)} (pulls {joint_name(model, j)} by {float(pull[j]):.3g})')
    return out


@dataclasses.dataclass(frozen=True)
class PlantFamily:
    """A validated family: the nominal plant (a chain or an MJCF plant), a factor range per scaled field ((1, 1)
    when fixed; the fields are SCALED_FIELDS for a chain, MJCF_SCALED_FIELDS for an MJCF plant), a seed."""

    nominal: object
    scale: dict
    seed: int
    plant_file: Path

    @property
    def n(self) -> int:
        return self.nominal.n

    def content_hash(self) -> str:
        """sha256 of what the family is, from the loaded values: the nominal plant's content hash, each scaled field's
        factor range and the seed. Two files that describe the same family match (comments, key order and the nominal
        file's name do not count), and the hash is of what was loaded, never of a second read of the file."""
        identity = {'nominal': self.nominal.content_hash(), 'seed': self.seed,
                    'scale': {name: [float(low), float(high)] for name, (low, high) in sorted(self.scale.items())}}
        return hashlib.sha256(b'family\0' + json.dumps(identity, sort_keys=True).encode()).hexdigest()

    @property
    def is_mjcf(self) -> bool:
        return not isinstance(self.nominal, ChainDescription)

    @property
    def fields(self) -> tuple[str, ...]:
        return MJCF_SCALED_FIELDS if self.is_mjcf else SCALED_FIELDS

    def field_size(self, name: str) -> int:
        """How many factors the field takes: for an MJCF plant one per body (world excluded) for masses and one per
        fixed tendon for tendon_stiffness; otherwise one per joint."""
        if self.is_mjcf and name == 'masses':
            return self.nominal.model.nbody - 1
        if self.is_mjcf and name == 'tendon_stiffness':
            return self.nominal.model.ntendon
        return self.n

    def member(self, factors: dict):
        """The member with each scaled field = nominal x factors[field] (an array of field_size(field) factors): a
        ChainDescription, or an MjcfMember (MjcfBoundError if its eta bound is not positive). A member that is not a
        valid plant (a chain field out of range, a step that grows the state) raises FamilyError naming its factors
        (describe_factors) and the problem."""
        if self.is_mjcf:
            factors = {name: np.array(factors[name], float) for name in MJCF_SCALED_FIELDS}
            model = scaled_model(self.nominal.model, factors['masses'], factors['joint_stiffness'],
                                 factors['tendon_stiffness'], factors['joint_damping'])
            problem = mjcf_step_problem(model)
            if problem is not None:
                raise FamilyError(f'the member with {describe_factors(factors)} is not a valid plant: {problem}')
            return MjcfMember(self.nominal.model, factors, check_certifiable(model), self.nominal.initial_positions,
                              self.nominal.initial_velocities, member_hash(self.nominal.content_hash(), factors))
        fields = {name: tuple(float(x) for x in np.asarray(getattr(self.nominal, name)) * np.asarray(factors[name]))
                  for name in SCALED_FIELDS}
        try:
            return dataclasses.replace(self.nominal, **fields)
        except PlantDescriptionError as e:
            raise FamilyError(f'the member with {describe_factors(factors)} is not a valid plant: {e}') from None

    def factors_at(self, ends: dict) -> dict:
        """Factors with every entry of field f at ends[f] (0: low, 1: high; a field not in ends: 1, nominal)."""
        return {name: np.full(self.field_size(name), self.scale[name][ends[name]] if name in ends else 1.0)
                for name in self.fields}


def _range(where: str, name: str, value) -> tuple[float, float]:
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(x, float) for x in value)):
        raise FamilyError(f'{where}: scale.{name} = {clip(repr(value), 80)}: expected [low, high], two doubles '
                          '(e.g. [0.5, 2.0])')
    low, high = value
    if not (math.isfinite(low) and math.isfinite(high) and 0.0 <= low <= high <= MAX_SCALE):
        raise FamilyError(f'{where}: scale.{name} = [{low!r}, {high!r}]: needs 0 <= low <= high <= {MAX_SCALE:g}')
    if name in POSITIVE_FIELDS and low == 0.0:
        raise FamilyError(f'{where}: scale.{name} = [{low!r}, {high!r}]: low must be positive (a member with zero '
                          f'{name} is not a chain)')
    return low, high


def load_family(path) -> PlantFamily:
    """The family described by a family file (module docstring); FamilyError (one line naming the file and the key)
    for anything else: a key that is not plant, seed or scale.<field>, a range that is not [low, high] within
    bounds, a nominal plant that is not a plant file, or a corner member that is not a valid plant."""
    where = str(path)
    try:
        params = nested(read_parameters(path, fully_qualified(FAMILY_NODE_NAME), MAX_PLANT_FILE_BYTES))
    except ParameterFileError as e:
        raise FamilyError(str(e)) from None
    unknown = sorted(set(params) - {'plant', 'seed', 'scale'})
    if unknown:
        raise FamilyError(f'{where}: unknown key(s) {clip(repr(unknown), 80)} under '
                          f'{FAMILY_NODE_NAME}.ros__parameters; known: plant, seed, scale.<field>')
    if not isinstance(params.get('plant'), str) or not params['plant']:
        raise FamilyError(f'{where}: plant: missing or not a file name (the nominal plant file, relative to the '
                          'family file)')
    seed = params.get('seed', 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise FamilyError(f'{where}: seed = {clip(repr(seed), 40)}: expected an integer in [0, 2^63 - 1]')
    scale = params.get('scale', {})
    if not isinstance(scale, dict):
        raise FamilyError(f'{where}: scale: expected scale.<field>: [low, high] entries')
    plant_file = Path(path).parent / params['plant']
    if plant_file.resolve() == Path(path).resolve():
        raise FamilyError(f'{where}: plant: names the family file itself, not a plant file')
    try:
        nominal = load_plant(plant_file)
    except PlantDescriptionError as e:
        raise FamilyError(f'{where}: plant: {e}') from None
    fields = SCALED_FIELDS if isinstance(nominal, ChainDescription) else MJCF_SCALED_FIELDS
    unknown = sorted(set(scale) - set(fields))
    if unknown:
        kind = 'a chain' if fields is SCALED_FIELDS else 'an MJCF plant'
        raise FamilyError(f'{where}: scale: unknown field(s) {clip(repr(unknown), 80)} for {kind}; known: '
                          f'{list(fields)}')
    ranges = {name: _range(where, name, scale[name]) if name in scale else (1.0, 1.0) for name in fields}
    family = PlantFamily(nominal=nominal, scale=ranges, seed=seed, plant_file=plant_file)
    if family.is_mjcf:
        _check_mjcf_family(where, family)
    for ends in itertools.product((0, 1), repeat=len(family.fields)):   # every corner is a valid plant
        try:
            family.member(family.factors_at(dict(zip(family.fields, ends))))
        except FamilyError as e:
            raise FamilyError(f'{where}: {e}') from None
    return family


def describe_factors(factors: dict) -> str:
    """'masses x 2, joint_stiffness x [0.8, 1, 1.2]': each field's factors, one number when they are all equal."""
    parts = []
    for name, values in factors.items():
        values = np.asarray(values, float)
        if values.size and not np.all(values == 1.0):
            rounded = [float(f'{v:.3g}') for v in values]
            shown = f'{values[0]:g}' if np.all(values == values[0]) else clip(str(rounded), 60)
            parts.append(f'{name} x {shown}')
    return ', '.join(parts) or 'the nominal factors'


def _check_mjcf_family(where: str, family: PlantFamily) -> None:
    """A masses range keeps q = 0 an equilibrium only if each body's weight is balanced on its own; the weakest
    corner needs a positive eta (then every member has one: module docstring). load_family then checks every
    corner's step (family.member checks each member it makes; corners at load, so that a family too stiff for its
    timestep is refused before any work)."""
    if family.scale['masses'] != (1.0, 1.0):
        unbalanced = unbalanced_weights(family.nominal.model)
        if unbalanced:
            raise FamilyError(f'{where}: scale.masses: at q = 0 the weight of {clip(", ".join(unbalanced), 120)} is '
                              'balanced only by other bodies; scaling masses independently would move the equilibrium')
    try:
        weakest_member(family)
    except (MjcfBoundError, MjcfClassError) as e:
        raise FamilyError(f'{where}: the weakest member ({weakest_member_description(family, short=True)}) has no '
                          f'certified eta: {e}') from None


def weakest_member(family: PlantFamily):
    """The member every certificate of the family is checked against. A chain family: the member with every k_linear
    at the low end of its range (the other fields nominal), whose stiffness matrix is the Loewner minimum of the
    family's, so its eta and eta_S are the family's, exactly. An MJCF family: the corner with every joint stiffness
    low and every mass high (damping nominal), whose proved eta and K are at most every member's (module
    docstring)."""
    if family.is_mjcf:
        return family.member(family.factors_at(WEAKEST_MJCF_CORNER))
    return family.member(family.factors_at(WEAKEST_CHAIN_CORNER))


def weakest_member_description(family: PlantFamily, short: bool = False) -> str:
    """Which member the family's certificate is checked against (its factors), and, unless short, why that member
    covers the rest; one line."""
    corner = WEAKEST_MJCF_CORNER if family.is_mjcf else WEAKEST_CHAIN_CORNER
    every = family.factors_at(corner)
    factors = describe_factors({name: every[name] for name in corner})
    why = 'proved eta and K' if family.is_mjcf else 'eta and eta_S'
    return factors if short else f'{factors}: every member\'s {why} are at least that member\'s'


def member_bytes(family: PlantFamily) -> int:
    """An upper estimate of the memory one sampled member holds: its factors and initial state as Python objects
    (a chain member's are tuples of floats, about 32 bytes per entry) plus a fixed overhead (MEMBER_OVERHEAD_BYTES;
    an MJCF member holds no model copy)."""
    entries = sum(family.field_size(name) for name in family.fields) + 2 * family.n
    return MEMBER_OVERHEAD_BYTES + BYTES_PER_ENTRY * entries


def check_sample_count(family: PlantFamily, count: int) -> None:
    """FamilyError (one line) when `count` members would not fit MAX_MEMBERS_BYTES, naming the largest count that
    does: callers check before they start work that the sample would stop (training, a long sweep)."""
    need = count * member_bytes(family)
    if need > MAX_MEMBERS_BYTES:
        fits = MAX_MEMBERS_BYTES // member_bytes(family)
        raise FamilyError(f'{count} samples of this family (n = {family.n}) would hold about {need / 2**30:.1f} GiB '
                          f'of members; at most {fits} fit the {MAX_MEMBERS_BYTES / 2**30:g} GiB this tool allows')


def sample_members(family: PlantFamily, count: int, seed=None) -> list:
    """`count` members drawn independently: each entry of each scaled field = nominal x U[low, high], from
    numpy's Generator(seed) (the family's seed when None; a tuple of integers, e.g. (family seed, training step),
    seeds one stream per tuple). Same seed, same members."""
    if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count <= MAX_SAMPLES:
        raise FamilyError(f'samples = {clip(repr(count), 40)}: expected an integer in [0, {MAX_SAMPLES}]')
    check_sample_count(family, count)
    rng = np.random.default_rng(family.seed if seed is None else seed)
    members = []
    for _ in range(count):
        factors = {name: rng.uniform(*family.scale[name], size=family.field_size(name)) for name in family.fields}
        members.append(family.member(factors))
    return members
