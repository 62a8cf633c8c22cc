"""Chain description: a line of masses joined by hardening springs, loaded from a ROS 2 parameter file.

wall - k_1 - m_1 - k_2 - m_2 - ... - k_n - m_n, each mass pushed by its own force, positions measured.
Spring i stretches by Delta_i = q_i - q_{i-1} (q_0 = 0, the wall) and pulls back with k_linear_i*Delta +
k_cubic_i*Delta^3.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import yaml

from ninode_ros.interface import PLANT_NODE
from ninode_ros.text import clip
from plant_sim.parameter_file import ParameterFileError, fully_qualified, nested, read_parameters
from plant_sim.step_stability import chain_step_problem

MIN_TIMESTEP = 1e-6
MAX_TIMESTEP = 0.1
MAX_PLANT_FILE_BYTES = 1 << 20    # a plant file is copied into every recording; 1000 masses take ~0.2 MiB
MAX_MASSES = 1000                 # n: the dense n x n stiffness matrix and MuJoCo model stay small
# Physical values outside these ranges are refused: finite but absurd numbers (1e308 springs, 1e-300 kg masses)
# overflow the eigenvalue computation or make MuJoCo refuse the model, and describe no mechanical system.
VALUE_RANGES = {'masses': (1e-9, 1e9), 'k_linear': (1e-9, 1e12), 'k_cubic': (0.0, 1e12), 'damping': (0.0, 1e12),
                'initial_positions': (-1e6, 1e6), 'initial_velocities': (-1e6, 1e6)}
PLANT_NODE_NAME = PLANT_NODE
FAMILY_NODE_NAME = 'plant_family'     # the node name a family file's entries are read for (plant_sim.family)


def stiffness_matrix(k_linear) -> np.ndarray:
    """K = D^T diag(k_l) D (n x n, tridiagonal: K_ii = k_i + k_(i+1), K_i,i+1 = -k_(i+1)), the Hessian of the chain's
    V at q = 0 and a lower bound of it everywhere (the springs harden). Built entry by entry, not by the products."""
    k = np.asarray(k_linear, float)
    n = k.shape[0]
    out = np.diag(k + np.append(k[1:], 0.0))
    out[np.arange(n - 1), np.arange(1, n)] = -k[1:]
    out[np.arange(1, n), np.arange(n - 1)] = -k[1:]
    return out


class PlantDescriptionError(ValueError):
    """A plant description (a chain or an MJCF model, plant_sim.plant_file) that cannot be used; the message names
    the file or field and the problem."""


class ChainDescriptionError(PlantDescriptionError):
    """A chain description that cannot describe a physical, simulable chain. The message names the field."""


@dataclasses.dataclass(frozen=True)
class ChainDescription:
    """A validated chain: every instance satisfies the checks of `validate` (n >= 1, positive masses, ...)."""

    masses: tuple[float, ...]
    k_linear: tuple[float, ...]
    k_cubic: tuple[float, ...]
    damping: tuple[float, ...]
    timestep: float
    initial_positions: tuple[float, ...]
    initial_velocities: tuple[float, ...]

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == 'timestep':
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    object.__setattr__(self, f.name, float(value))
            else:   # programmatic construction: any real numbers (files go through chain_from_dict, which is strict)
                if isinstance(value, (list, tuple)) and all(isinstance(x, (int, float, np.integer, np.floating))
                                                            and not isinstance(x, bool) for x in value):
                    value = tuple(float(x) for x in value)
                object.__setattr__(self, f.name, _floats(f.name, value, None))
        validate(self)

    @property
    def n(self) -> int:
        return len(self.masses)

    @property
    def joint_names(self) -> list[str]:
        return [f'mass_{i + 1}' for i in range(self.n)]

    def to_dict(self) -> dict:
        """Plain dict of the fields (lists of floats), the layout of the `chain` parameter namespace."""
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
                         else getattr(self, f.name)) for f in dataclasses.fields(self)}

    def content_hash(self) -> str:
        """sha256 of the physical description (initial state excluded): two files describing the same plant match."""
        physical = {k: v for k, v in self.to_dict().items() if not k.startswith('initial_')}
        return hashlib.sha256(json.dumps(physical, sort_keys=True).encode()).hexdigest()

    def with_initial_state(self, q0, v0=None) -> ChainDescription:
        v0 = [0.0] * self.n if v0 is None else v0
        return dataclasses.replace(self, initial_positions=tuple(float(x) for x in q0),
                                   initial_velocities=tuple(float(x) for x in v0))


def _floats(name: str, value, n: int | None) -> tuple[float, ...]:
    """The entries of a list of doubles (floats or numpy floats; never a string, a bool or an integer, which a
    parameter file would have to spell as 1.0)."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, '__len__'):
        raise ChainDescriptionError(f'chain.{name}: expected a list of numbers, got {clip(repr(value), 80)}')
    if len(value) > MAX_MASSES:
        raise ChainDescriptionError(f'chain.{name}: {len(value)} entries, more than the {MAX_MASSES} masses a chain '
                                    'may have')
    for i, x in enumerate(value):
        if isinstance(x, (bool, int, str, bytes)) or not isinstance(x, (float, np.floating)):
            hint = ' (write doubles with a decimal point, e.g. 1.0)' if isinstance(x, int) else ''
            raise ChainDescriptionError(f'chain.{name}[{i}] = {clip(repr(x), 80)}: expected a double{hint}')
    out = tuple(float(x) for x in value)
    if n is not None and len(out) != n:
        raise ChainDescriptionError(f'chain.{name}: has {len(out)} entries, expected {n} (one per mass)')
    for i, x in enumerate(out):
        if not math.isfinite(x):
            raise ChainDescriptionError(f'chain.{name}[{i}] = {x} is not finite')
    return out


def validate(chain: ChainDescription) -> None:
    """Raise ChainDescriptionError naming the first field that is wrong."""
    n = len(chain.masses)
    if n < 1:
        raise ChainDescriptionError('chain.masses: needs at least one mass')
    for name in ('masses', 'k_linear', 'k_cubic', 'damping', 'initial_positions', 'initial_velocities'):
        _floats(name, getattr(chain, name), n)
    for i, m in enumerate(chain.masses):
        if m <= 0:
            raise ChainDescriptionError(f'chain.masses[{i}] = {m} must be positive')
    for name in ('k_linear', 'k_cubic', 'damping'):
        for i, k in enumerate(getattr(chain, name)):
            if k < 0:
                raise ChainDescriptionError(f'chain.{name}[{i}] = {k} must be non-negative')
    if n > MAX_MASSES:
        raise ChainDescriptionError(f'chain.masses: {n} masses, more than {MAX_MASSES}')
    for name, (low, high) in VALUE_RANGES.items():
        for i, x in enumerate(getattr(chain, name)):
            if x != 0.0 and not low <= x <= high:
                raise ChainDescriptionError(f'chain.{name}[{i}] = {x!r} out of range [{low:g}, {high:g}]')
    for i, k in enumerate(chain.k_linear):
        if k == 0:
            raise ChainDescriptionError(f'chain.k_linear[{i}] = 0: every spring needs positive linear stiffness '
                                        '(otherwise the chain has no unique rest position and eta = 0)')
    h = chain.timestep
    if not (isinstance(h, float) and math.isfinite(h) and MIN_TIMESTEP <= h <= MAX_TIMESTEP):
        raise ChainDescriptionError(f'chain.timestep = {h!r} out of range [{MIN_TIMESTEP}, {MAX_TIMESTEP}] s')
    problem = chain_step_problem(chain.masses, stiffness_matrix(chain.k_linear), chain.damping, h)
    if problem is not None:
        raise ChainDescriptionError(f'chain.timestep: {problem}')


def chain_from_dict(d: dict) -> ChainDescription:
    """Build a validated chain from the `chain` namespace of a parameter file (damping and initial state optional)."""
    if not isinstance(d, dict):
        raise ChainDescriptionError(f'chain: expected a mapping, got {type(d).__name__}')
    for key in ('masses', 'k_linear', 'k_cubic', 'timestep'):
        if key not in d:
            raise ChainDescriptionError(f'chain.{key}: missing')
    known = {f.name for f in dataclasses.fields(ChainDescription)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ChainDescriptionError(f'chain: unknown field(s) {clip(repr(unknown), 80)}; known: {sorted(known)}')
    masses = _floats('masses', d['masses'], None)
    n = len(masses)
    if n < 1:
        raise ChainDescriptionError('chain.masses: needs at least one mass')
    ts = d['timestep']
    if isinstance(ts, bool) or not isinstance(ts, float):
        raise ChainDescriptionError(f'chain.timestep: expected a double (e.g. 0.002), got {clip(repr(ts), 80)}')
    return ChainDescription(
        masses=masses,
        k_linear=_floats('k_linear', d['k_linear'], n),
        k_cubic=_floats('k_cubic', d['k_cubic'], n),
        damping=_floats('damping', d.get('damping', [0.0] * n), n),
        timestep=float(ts),
        initial_positions=_floats('initial_positions', d.get('initial_positions', [0.0] * n), n),
        initial_velocities=_floats('initial_velocities', d.get('initial_velocities', [0.0] * n), n),
    )


def chain_parameters(path, node_fqn: str = '/' + PLANT_NODE_NAME) -> dict:
    """The `chain` parameters the plant node named `node_fqn` gets from a parameter file, read as rcl reads them
    (plant_sim.parameter_file): a nested mapping {'masses': [...], ...}. ChainDescriptionError naming the file."""
    try:
        params = nested(read_parameters(path, node_fqn, MAX_PLANT_FILE_BYTES))
    except ParameterFileError as e:
        raise ChainDescriptionError(str(e)) from None
    if not isinstance(params.get('chain'), dict):
        raise ChainDescriptionError(f'{path}: node {node_fqn} has no `chain` parameters')
    return params['chain']


def load_chain(path, node_name: str = PLANT_NODE_NAME, namespace: str = '/') -> ChainDescription:
    """Load and validate the chain the plant node `namespace/node_name` simulates from a ROS 2 parameter file
    (namespace `chain`): the same values rcl gives that node, or ChainDescriptionError naming the file and field."""
    chain = chain_parameters(path, fully_qualified(node_name, namespace))
    try:
        return chain_from_dict(chain)
    except ChainDescriptionError as e:
        raise ChainDescriptionError(f'{path}: {e}') from None


def chain_params_document(chain: ChainDescription, node_name: str = PLANT_NODE_NAME, extra: dict | None = None) -> dict:
    """The ROS 2 parameter-file document for a chain (floats written so that they round-trip exactly)."""
    params = {'chain': chain.to_dict()}
    params.update(extra or {})
    return {node_name: {'ros__parameters': params}}


def save_chain(chain: ChainDescription, path, node_name: str = PLANT_NODE_NAME, extra: dict | None = None) -> None:
    Path(path).write_text(yaml.safe_dump(chain_params_document(chain, node_name, extra), sort_keys=False))


def paper_chain(r: float = 1.0) -> ChainDescription:
    """The paper's 3-mass chain with initial state q0 = r*(1, 2, 3), v0 = 0."""
    return ChainDescription(masses=(0.02, 0.01, 0.03), k_linear=(15.0, 10.0, 20.0), k_cubic=(5.0, 2.0, 3.0),
                            damping=(0.0, 0.0, 0.0), timestep=0.002,
                            initial_positions=(1.0 * r, 2.0 * r, 3.0 * r), initial_velocities=(0.0, 0.0, 0.0))
