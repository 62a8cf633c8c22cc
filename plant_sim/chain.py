"""Chain description: a line of masses joined by hardening springs, loaded from a ROS 2 parameter file.

wall - k_1 - m_1 - k_2 - m_2 - ... - k_n - m_n, each mass pushed by its own force, positions measured.
Spring i stretches by Delta_i = q_i - q_{i-1} (q_0 = 0, the wall) and pulls back with k_linear_i*Delta + k_cubic_i*Delta^3.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import yaml

MIN_TIMESTEP = 1e-6
MAX_TIMESTEP = 0.1
PLANT_NODE_NAME = 'plant'


class ChainDescriptionError(ValueError):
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
            else:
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

    def with_initial_state(self, q0, v0=None) -> 'ChainDescription':
        v0 = [0.0] * self.n if v0 is None else v0
        return dataclasses.replace(self, initial_positions=tuple(float(x) for x in q0),
                                   initial_velocities=tuple(float(x) for x in v0))


def _floats(name: str, value, n: int | None) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__'):
        raise ChainDescriptionError(f'chain.{name}: expected a list of numbers, got {value!r}')
    try:
        out = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ChainDescriptionError(f'chain.{name}: expected a list of numbers, got {value!r}') from None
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
    for i, k in enumerate(chain.k_linear):
        if k == 0:
            raise ChainDescriptionError(f'chain.k_linear[{i}] = 0: every spring needs positive linear stiffness '
                                        '(otherwise the chain has no unique rest position and eta = 0)')
    h = chain.timestep
    if not (isinstance(h, float) and math.isfinite(h) and MIN_TIMESTEP <= h <= MAX_TIMESTEP):
        raise ChainDescriptionError(f'chain.timestep = {h!r} out of range [{MIN_TIMESTEP}, {MAX_TIMESTEP}] s')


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
        raise ChainDescriptionError(f'chain: unknown field(s) {unknown}; known: {sorted(known)}')
    masses = _floats('masses', d['masses'], None)
    n = len(masses)
    if n < 1:
        raise ChainDescriptionError('chain.masses: needs at least one mass')
    ts = d['timestep']
    if isinstance(ts, bool) or not isinstance(ts, (int, float)):
        raise ChainDescriptionError(f'chain.timestep: expected a number, got {ts!r}')
    return ChainDescription(
        masses=masses,
        k_linear=_floats('k_linear', d['k_linear'], n),
        k_cubic=_floats('k_cubic', d['k_cubic'], n),
        damping=_floats('damping', d.get('damping', [0.0] * n), n),
        timestep=float(ts),
        initial_positions=_floats('initial_positions', d.get('initial_positions', [0.0] * n), n),
        initial_velocities=_floats('initial_velocities', d.get('initial_velocities', [0.0] * n), n),
    )


def ros_parameters(doc: dict, node_name: str, path: str = '<params>') -> dict:
    """The `ros__parameters` mapping that applies to `node_name` in a ROS 2 params document.

    Entries for `/**` are merged first, then `node_name`, `/node_name` and `/**/node_name` (later wins), as rcl does.
    """
    if not isinstance(doc, dict):
        raise ChainDescriptionError(f'{path}: not a ROS 2 parameter file (top level must be a mapping of node names)')
    merged: dict = {}
    found = False
    for key in ('/**', node_name, '/' + node_name, '/**/' + node_name):
        entry = doc.get(key)
        if entry is None:
            continue
        if not isinstance(entry, dict) or 'ros__parameters' not in entry:
            raise ChainDescriptionError(f'{path}: entry {key!r} has no ros__parameters mapping')
        _deep_merge(merged, entry['ros__parameters'] or {})
        found = True
    if not found:
        raise ChainDescriptionError(f'{path}: no parameters for node {node_name!r} (expected a top-level key '
                                    f'{node_name!r} or "/**" with ros__parameters)')
    return merged


def _deep_merge(dst: dict, src: dict) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _deep_merge(dst[k], v)
        else:
            dst[k] = v


def load_yaml(path) -> dict:
    try:
        with open(path) as f:
            return yaml.safe_load(f)
    except OSError as e:
        raise ChainDescriptionError(f'{path}: cannot read ({e.strerror})') from None
    except yaml.YAMLError as e:
        raise ChainDescriptionError(f'{path}: malformed YAML ({e})') from None


def load_chain(path, node_name: str = PLANT_NODE_NAME) -> ChainDescription:
    """Load and validate the chain description from a ROS 2 parameter file (namespace `chain` of node `plant`)."""
    params = ros_parameters(load_yaml(path), node_name, str(path))
    if 'chain' not in params:
        raise ChainDescriptionError(f'{path}: node {node_name!r} has no `chain` parameters')
    try:
        return chain_from_dict(params['chain'])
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
