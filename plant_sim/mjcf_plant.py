"""A plant described by a MuJoCo MJCF model: the description that plant files, plant reports and recordings carry.

A plant file names the model instead of a chain:

    plant:
      ros__parameters:
        model:
          mjcf: arm_3link.xml               # relative to the plant file
          initial_positions: [0.8, -0.4, 0.3]   # q0 = qpos - springref (default 0)
          initial_velocities: [0.0, 0.0, 0.0]   # v0 (default 0)

The description is the model's TEXT (one self-contained MJCF file: no <include>, no mesh, height field, texture or
skin files, so nothing outside the text changes the plant) with the initial state; its content hash is the sha256
of the text. The model must be in the class that plant_sim.mjcf_class checks (hinge and slide joints, one gear-1
motor per joint, no contacts, constraints or limits, linear springs, optional gravity and damping, Euler or RK4):
every MjcfDescription instance holds a model that passed those checks and has a positive certified eta
(plant_sim.mjcf_bounds). Coordinates: q = qpos - springref (joint order), v = qvel; the joint names are the model's.
"""
from __future__ import annotations

import ctypes
import dataclasses
import functools
import hashlib
import math
from pathlib import Path

import mujoco
import numpy as np

from ninode_ros.text import clip
from plant_sim.chain import VALUE_RANGES, PlantDescriptionError
from plant_sim.mjcf_bounds import certified_stiffness, check_certifiable
from plant_sim.mjcf_class import compile_mjcf_text, read_mjcf_text
from plant_sim.step_stability import mjcf_step_problem

MAX_STATE_MAGNITUDE = VALUE_RANGES['initial_positions'][1]   # |q0|, |v0| entries, as for the chain
MODEL_FIELDS = ('mjcf', 'initial_positions', 'initial_velocities')


class MjcfDescriptionError(PlantDescriptionError):
    """An MJCF plant description that cannot be used; the message names the file or field and the problem."""


def _state(name: str, value, n: int) -> tuple[float, ...]:
    if value is None:
        return (0.0,) * n
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, '__len__'):
        raise MjcfDescriptionError(f'model.{name}: expected a list of {n} doubles, got {clip(repr(value), 80)}')
    if len(value) != n:
        raise MjcfDescriptionError(f'model.{name}: {len(value)} entries, the model has {n} joints')
    out = []
    for i, x in enumerate(value):
        if isinstance(x, (bool, int, str, bytes)) or not isinstance(x, (float, np.floating)):
            hint = ' (write doubles with a decimal point, e.g. 1.0)' if isinstance(x, int) else ''
            raise MjcfDescriptionError(f'model.{name}[{i}] = {clip(repr(x), 80)}: expected a double{hint}')
        if not (math.isfinite(x) and abs(x) <= MAX_STATE_MAGNITUDE):
            raise MjcfDescriptionError(f'model.{name}[{i}] = {x!r}: must be finite and at most {MAX_STATE_MAGNITUDE:g}'
                                       ' in magnitude')
        out.append(float(x))
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class MjcfDescription:
    """A validated MJCF plant: its model text compiles, is in the class and has a positive eta bound; the initial
    state has one finite entry per joint. `source` (where the text came from) is informational, not hashed."""

    mjcf_text: str
    initial_positions: tuple[float, ...] | None = None     # None: zeros
    initial_velocities: tuple[float, ...] | None = None
    source: str = 'model'

    def __post_init__(self):
        model = compile_mjcf_text(self.mjcf_text, self.source)
        object.__setattr__(self, '_eta', check_certifiable(model))   # the proved eta, > 0 (MjcfBoundError if not)
        problem = mjcf_step_problem(model)
        if problem is not None:
            raise MjcfDescriptionError(problem)
        object.__setattr__(self, '_model', model)
        n = model.njnt
        object.__setattr__(self, 'initial_positions', _state('initial_positions', self.initial_positions, n))
        object.__setattr__(self, 'initial_velocities', _state('initial_velocities', self.initial_velocities, n))

    @property
    def model(self) -> mujoco.MjModel:
        """The compiled model (shared: do not modify it; MujocoPlant compiles its own)."""
        return self._model

    @property
    def n(self) -> int:
        return self._model.njnt

    @property
    def timestep(self) -> float:
        return float(self._model.opt.timestep)

    @property
    def joint_names(self) -> list[str]:
        return [mujoco.mj_id2name(self._model, mujoco.mjtObj.mjOBJ_JOINT, i) or f'joint_{i}' for i in range(self.n)]

    @property
    def spring_reference(self) -> np.ndarray:
        """qpos at q = 0 (the joints' springref), so qpos = spring_reference + q."""
        return np.asarray(self._model.qpos_spring, float).copy()

    @property
    def eta(self) -> float:
        """plant_sim.mjcf_bounds.eta_bound of the model: a proved lower bound on inf_q lambda_min(Hessian of V)."""
        return self._eta

    @functools.cached_property
    def stiffness(self) -> np.ndarray:
        """plant_sim.mjcf_bounds.certified_stiffness: K with Hessian V(q) >= K for every q (for the stiffness-scaled
        variant)."""
        return certified_stiffness(self._model)

    def content_hash(self) -> str:
        """sha256 of the model text: the plant's physics is its text (the initial state is not hashed)."""
        return hashlib.sha256(b'mjcf\0' + self.mjcf_text.encode('utf-8')).hexdigest()

    def to_dict(self) -> dict:
        """The description with the model text inline (plant reports and recordings carry this)."""
        return {'mjcf_text': self.mjcf_text, 'initial_positions': list(self.initial_positions),
                'initial_velocities': list(self.initial_velocities)}

    def with_initial_state(self, q0, v0=None) -> MjcfDescription:
        v0 = [0.0] * self.n if v0 is None else v0
        return dataclasses.replace(self, initial_positions=tuple(float(x) for x in q0),
                                   initial_velocities=tuple(float(x) for x in v0))


def mjcf_from_parameters(fields: dict, base_directory) -> MjcfDescription:
    """The description from a plant file's `model` namespace: {'mjcf': path, 'initial_positions': [...], ...};
    a relative `mjcf` path is relative to `base_directory` (the plant file's directory)."""
    if not isinstance(fields, dict):
        raise MjcfDescriptionError(f'model: expected a mapping, got {type(fields).__name__}')
    unknown = sorted(set(fields) - set(MODEL_FIELDS))
    if unknown:
        raise MjcfDescriptionError(f'model: unknown field(s) {clip(repr(unknown), 80)}; known: {list(MODEL_FIELDS)}')
    mjcf = fields.get('mjcf')
    if not isinstance(mjcf, str) or not mjcf:
        raise MjcfDescriptionError(f'model.mjcf: expected the path of an MJCF file, got {clip(repr(mjcf), 80)}')
    path = Path(base_directory, mjcf)
    text = read_mjcf_text(path)
    return MjcfDescription(text, fields.get('initial_positions'), fields.get('initial_velocities'), source=str(path))


def mjcf_from_dict(doc) -> MjcfDescription:
    """The description from its to_dict() form (plant reports, recordings); MjcfDescriptionError if malformed."""
    if not isinstance(doc, dict):
        raise MjcfDescriptionError(f'MJCF description: expected a mapping, got {type(doc).__name__}')
    unknown = sorted(set(doc) - {'mjcf_text', 'initial_positions', 'initial_velocities'})
    if unknown:
        raise MjcfDescriptionError(f'MJCF description: unknown field(s) {clip(repr(unknown), 80)}')
    return MjcfDescription(doc.get('mjcf_text'), doc.get('initial_positions'), doc.get('initial_velocities'),
                           source='MJCF description')


# ------------------------------------------------------------------------------------------------ changed parameters
# MuJoCo's XML writer prints numbers with a global precision (6 significant digits unless set; 17 round-trip every
# double) and leaves out an attribute within DBL_EPSILON of its default (mjXUtil::SameVector).
XML_PRECISION = 17
XML_DEFAULT_TOLERANCE = float(np.finfo(float).eps)
CHANGEABLE_FIELDS = ('jnt_stiffness', 'dof_damping', 'tendon_stiffness')


def _libmujoco() -> ctypes.CDLL:
    """The MuJoCo library the bindings use (loading it again gives the same, already loaded, library)."""
    found = sorted(Path(mujoco.__file__).parent.glob('libmujoco.so*')) + sorted(
        Path(mujoco.__file__).parent.glob('libmujoco*.dylib'))
    if not found:
        raise MjcfDescriptionError('cannot find the MuJoCo library to set its XML precision')
    return ctypes.CDLL(str(found[0]))


def full_precision_xml(spec: mujoco.MjSpec) -> str:
    """spec.to_xml() with every number written to 17 significant digits (MuJoCo's default writes 6); MuJoCo's global
    XML precision is set back to what it was before returning."""
    lib = _libmujoco()
    get_precision, set_precision = lib._mjPRIVATE__get_xml_precision, lib._mjPRIVATE__set_xml_precision
    get_precision.restype, set_precision.argtypes = ctypes.c_int, [ctypes.c_int]
    before = get_precision()
    set_precision(XML_PRECISION)
    try:
        return spec.to_xml()
    finally:
        set_precision(before)


def _requested(name: str, values, count: int, current) -> np.ndarray:
    if values is None:
        return np.asarray(current, float).copy()
    out = np.asarray(values, float)
    if out.shape != (count,):
        raise MjcfDescriptionError(f'{name}: expected {count} values, got shape {out.shape}')
    if not np.all(np.isfinite(out) & (out >= 0)):
        raise MjcfDescriptionError(f'{name}: {clip(repr(out.tolist()), 80)}: every value must be finite and >= 0')
    return out


def as_written(values) -> np.ndarray:
    """What MuJoCo's XML writer makes of `values`: it leaves out an attribute within DBL_EPSILON of its default (0
    for stiffness and damping), so a value of that magnitude becomes 0; every other value is written exactly."""
    values = np.asarray(values, float)
    return np.where(np.abs(values) <= XML_DEFAULT_TOLERANCE, 0.0, values)


def model_differences(a: mujoco.MjModel, b: mujoco.MjModel) -> list[str]:
    """The names of the MjModel arrays and MjOption fields that differ between a and b (NaN equal to NaN)."""
    out = []
    for owner, x, y in (('', a, b), ('opt.', a.opt, b.opt)):
        for name in dir(x):
            if name.startswith('_'):
                continue
            first, second = getattr(x, name), getattr(y, name)
            if not isinstance(first, (np.ndarray, int, float)) or callable(first):
                continue
            first, second = np.asarray(first), np.asarray(second)
            same = first.shape == second.shape and np.array_equal(
                first, second, equal_nan=bool(np.issubdtype(first.dtype, np.floating)))
            if not same:
                out.append(owner + name)
    return out


def with_parameters(description: MjcfDescription, joint_stiffness=None, joint_damping=None,
                    tendon_stiffness=None) -> MjcfDescription:
    """The description with the joints' stiffness (n values), the joints' damping (n) and the fixed tendons'
    stiffness (ntendon) replaced by the given values (None: unchanged), the initial state kept.

    The text is the model rebuilt by mujoco.MjSpec (from_string, the attributes set on each joint / tendon by its
    compiled id, to_xml at 17 significant digits), so comments and layout are MuJoCo's, not the original's.
    Guarantee: the new text compiles to a model equal to the original in every MjModel array and option except
    jnt_stiffness, dof_damping and tendon_stiffness, which are exactly as_written(requested) -- the requested values,
    those of magnitude <= DBL_EPSILON written as 0 (MuJoCo's writer) -- else MjcfDescriptionError (also for a value
    within DBL_EPSILON of a nonzero <default> class value, which the writer would leave out). The new model must be in
    the class with a positive eta, as every description (MjcfDescriptionError / MjcfClassError otherwise)."""
    model = description.model
    wanted = {'jnt_stiffness': _requested('joint_stiffness', joint_stiffness, model.njnt, model.jnt_stiffness),
              'dof_damping': _requested('joint_damping', joint_damping, model.nv, model.dof_damping),
              'tendon_stiffness': _requested('tendon_stiffness', tendon_stiffness, model.ntendon,
                                             model.tendon_stiffness)}
    spec = mujoco.MjSpec.from_string(description.mjcf_text)
    spec.compile()                                    # gives every element its compiled id
    for joint in spec.joints:
        for attribute, field in (('stiffness', 'jnt_stiffness'), ('damping', 'dof_damping')):
            coefficients = np.array(getattr(joint, attribute), float)
            coefficients[0] = wanted[field][joint.id]    # hinge/slide: one dof per joint, dof id = joint id
            setattr(joint, attribute, coefficients)
    for tendon in spec.tendons:
        coefficients = np.array(tendon.stiffness, float)
        coefficients[0] = wanted['tendon_stiffness'][tendon.id]
        tendon.stiffness = coefficients
    text = full_precision_xml(spec)
    changed = MjcfDescription(text, description.initial_positions, description.initial_velocities,
                              source=description.source)
    others = [name for name in model_differences(model, changed.model) if name not in CHANGEABLE_FIELDS]
    if others:
        raise MjcfDescriptionError(f'{description.source}: rebuilding the model with MjSpec changed {others[:5]}')
    for field, values in wanted.items():
        got = np.asarray(getattr(changed.model, field), float)
        if not np.array_equal(got, as_written(values)):
            raise MjcfDescriptionError(f'{description.source}: the rebuilt model has {field} {got.tolist()}, '
                                       f'not the requested {values.tolist()}')
    return changed
