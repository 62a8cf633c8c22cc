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
valid chain); every corner member (each parameter at either end) must itself be a valid chain.

The certificate constant of the family (docs/model.md §4.9). The certificate depends on the plant only through its
stiffness matrix K = D^T diag(k_linear) D (eta = lambda_min(K); the stiffness-scaled NINODE's eta_S =
lambda_min(K_c^{-1/2} K K_c^{-1/2})), not on the masses, the damping or the hardening cubic springs. K is linear in
k_linear with positive semidefinite terms, so the member with every k_linear at the low end of its range -- the
softest member -- has the Loewner-smallest K of the family: K(member) >= K(softest), hence eta and eta_S of every
member are at least the softest member's, and the softest member belongs to the family. A certificate against the
softest member therefore holds for every member, and the family constants are exact (attained), not bounds.

MJCF plants: a family of an MJCF model is refused for now (its constants are proved bounds, plant_sim.mjcf_bounds,
whose worst corner over body masses is not yet derived).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np

from ninode_ros.text import clip
from plant_sim.chain import MAX_PLANT_FILE_BYTES, ChainDescription, PlantDescriptionError
from plant_sim.parameter_file import ParameterFileError, fully_qualified, nested, read_parameters
from plant_sim.plant_file import load_plant

FAMILY_NODE_NAME = 'plant_family'
SCALED_FIELDS = ('masses', 'k_linear', 'k_cubic', 'damping')
POSITIVE_FIELDS = ('masses', 'k_linear')      # a zero factor would make a member that is not a chain
MAX_SCALE = 1e6
MAX_SEED = 2**63 - 1
MAX_SAMPLES = 1_000_000


class FamilyError(PlantDescriptionError):
    """A family file that cannot be used; the message names the file and the key."""


@dataclasses.dataclass(frozen=True)
class PlantFamily:
    """A validated family: the nominal chain, a factor range per scaled field ((1, 1) when fixed), a seed."""

    nominal: ChainDescription
    scale: dict
    seed: int
    plant_file: Path

    @property
    def n(self) -> int:
        return self.nominal.n

    def member(self, factors: dict) -> ChainDescription:
        """The chain with each scaled field = nominal x factors[field] (an array, one factor per entry)."""
        fields = {name: tuple(float(x) for x in np.asarray(getattr(self.nominal, name)) * np.asarray(factors[name]))
                  for name in SCALED_FIELDS}
        return dataclasses.replace(self.nominal, **fields)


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
    bounds, a nominal plant that is not a chain file, or a corner member that is not a valid chain."""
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
    unknown = sorted(set(scale) - set(SCALED_FIELDS))
    if unknown:
        raise FamilyError(f'{where}: scale: unknown field(s) {clip(repr(unknown), 80)}; known: {list(SCALED_FIELDS)}')
    ranges = {name: _range(where, name, scale[name]) if name in scale else (1.0, 1.0) for name in SCALED_FIELDS}
    plant_file = Path(path).parent / params['plant']
    if plant_file.resolve() == Path(path).resolve():
        raise FamilyError(f'{where}: plant: names the family file itself, not a plant file')
    try:
        nominal = load_plant(plant_file)
    except PlantDescriptionError as e:
        raise FamilyError(f'{where}: plant: {e}') from None
    if not isinstance(nominal, ChainDescription):
        raise FamilyError(f'{where}: plant: {plant_file} is an MJCF plant; families of MJCF plants are not supported '
                          'yet (only chains: their family constant is exact, plant_sim.family)')
    family = PlantFamily(nominal=nominal, scale=ranges, seed=seed, plant_file=plant_file)
    for ends in itertools.product((0, 1), repeat=len(SCALED_FIELDS)):   # every corner is a valid chain
        factors = {name: np.full(family.n, ranges[name][end]) for name, end in zip(SCALED_FIELDS, ends)}
        try:
            family.member(factors)
        except PlantDescriptionError as e:
            corner = ', '.join(f'{name} x {ranges[name][end]:g}' for name, end in zip(SCALED_FIELDS, ends))
            raise FamilyError(f'{where}: the member with {corner} is not a valid chain ({e})') from None
    return family


def softest_member(family: PlantFamily) -> ChainDescription:
    """The member with every k_linear at the low end of its range (the other fields nominal): its stiffness matrix is
    the Loewner minimum of the family's, so its eta and eta_S are the family's (module docstring)."""
    factors = {name: np.ones(family.n) for name in SCALED_FIELDS}
    factors['k_linear'] = np.full(family.n, family.scale['k_linear'][0])
    return family.member(factors)


def sample_members(family: PlantFamily, count: int, seed=None) -> list[ChainDescription]:
    """`count` members drawn independently: each entry of each scaled field = nominal x U[low, high], from
    numpy's Generator(seed) (the family's seed when None; a tuple of integers, e.g. (family seed, training step),
    seeds one stream per tuple). Same seed, same members."""
    if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count <= MAX_SAMPLES:
        raise FamilyError(f'samples = {clip(repr(count), 40)}: expected an integer in [0, {MAX_SAMPLES}]')
    rng = np.random.default_rng(family.seed if seed is None else seed)
    members = []
    for _ in range(count):
        factors = {name: rng.uniform(*family.scale[name], size=family.n) for name in SCALED_FIELDS}
        members.append(family.member(factors))
    return members
