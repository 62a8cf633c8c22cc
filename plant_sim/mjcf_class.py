"""The class of MuJoCo MJCF models the project certifies, and the loader that admits only models of that class.

A model is in the class when it is a tree of rigid bodies with n generalised coordinates, each a hinge or slide joint
with (optionally) a linear spring, plus (optionally) linear springs on fixed tendons (linear combinations of joints),
gravity, joint damping and armature, and one plain force motor per joint (gear 1, no limits). Everything that would
make the dynamics differ from

    M(q) qdd + C(q, qd) qd + D qd + grad V(q) = u,   V(q) = 1/2 q^T K_s q + V_g(q) - V_g(0)

is refused: other joint types, joint or tendon limits, friction loss, contacts, equality constraints, spatial tendons,
nonlinear or plastic springs, gravity compensation, fluid forces, mocap bodies, flexes, plugins, actuators other than
plain motors, and integrators other than Euler and RK4 (the implicit ones integrate damping implicitly; the JAX plant
would have to do the same).

Coordinates: q = qpos - qpos_spring (MuJoCo's springref, `jnt_qpos_spring` / `qpos_spring`), in the model's joint
order (= dof order, one dof per joint). So the rest configuration q = 0 is the spring reference, and `check_class`
checks that it is an equilibrium (gravity balanced there, tendon springs at their rest length).

Contacts: a model is admitted when contacts are disabled by the option flag (`<flag contact="disable"/>` or
constraint="disable"), or when it has no explicit contact pairs and no two distinct geoms can collide by their
contype/conaffinity bits. (Parent-child filtering and `exclude` are not relied on.)
"""
from __future__ import annotations

import math
import os
import re
from xml.etree import ElementTree

import mujoco
import numpy as np

from ninode_ros.text import clip
from plant_sim.chain import MAX_TIMESTEP, MIN_TIMESTEP, VALUE_RANGES, PlantDescriptionError
from plant_sim.parameter_file import ParameterFileError, read_file_bytes

MAX_MJCF_BYTES = 512 << 10   # 1000 joints take ~0.3 MiB; a plant report (at most 1 MiB) carries the text
MAX_JOINTS = 1000            # n: the dense n x n matrices of the bounds stay small
MESSAGE_CHARS = 200          # MuJoCo's compile messages are clipped to one line of this length
ALLOWED_INTEGRATORS = {int(mujoco.mjtIntegrator.mjINT_EULER): 'Euler', int(mujoco.mjtIntegrator.mjINT_RK4): 'RK4'}
# Enable flags that only switch on diagnostics (energy, forward-inverse comparison); any other is refused.
ALLOWED_ENABLE_FLAGS = int(mujoco.mjtEnableBit.mjENBL_ENERGY) | int(mujoco.mjtEnableBit.mjENBL_FWDINV)
# Disable flags that would switch off a part of the dynamics the certificate reads from the model.
REFUSED_DISABLE_FLAGS = {'mjDSBL_SPRING': 'springs', 'mjDSBL_ACTUATION': 'actuation'}
# Text that would make the plant depend on files other than its own text: an <include> element or any attribute
# named `file` (XML allows blanks around '='), searched case-insensitively in the whole text.
EXTERNAL_REFERENCES = {'<include': re.compile(r'<\s*include', re.IGNORECASE),
                       'file=': re.compile(r'\bfile\s*=', re.IGNORECASE)}
# Finite but absurd physical values are refused, as for the chain (plant_sim.chain.VALUE_RANGES): a 1e300 spring or
# mass, or a body 1e300 m away, describes no mechanical system and overflows the eta bound or the integrator.
MASS_RANGE = (0.0, VALUE_RANGES['masses'][1])       # kg; a body may be massless (MuJoCo refuses a massless subtree)
MAX_INERTIA = 1e9                                    # kg m^2, each principal inertia and each joint's armature
MAX_STIFFNESS = VALUE_RANGES['k_linear'][1]          # N/m or N m/rad, joints and tendons
MAX_DAMPING = VALUE_RANGES['damping'][1]
MAX_LENGTH = 1e6                                     # m: body, centre-of-mass and joint positions, springrefs
MAX_GRAVITY = 1e3                                    # m/s^2 (about 100 g)
# Bounds on the model MuJoCo would build, counted from the XML before it compiles anything: `<replicate count=N>`
# repeats its children N times, so a few hundred bytes nested three deep ask for 8 million bodies (minutes of
# compiling, gigabytes). Bodies, joints and all elements are counted with every replicate expanded.
MAX_BODIES = 2 * MAX_JOINTS
MAX_ELEMENTS = 50_000
# Markup the structure count could read differently from MuJoCo's parser (entities a DTD defines), or elements that
# generate bodies MuJoCo-side (composite, flexcomp: deformable or cable bodies, outside the class anyway).
REFUSED_MARKUP = {'<!DOCTYPE or <!ENTITY': re.compile(r'<!\s*(doctype|entity)', re.IGNORECASE),
                  '<composite': re.compile(r'<\s*composite\b', re.IGNORECASE),
                  '<flexcomp': re.compile(r'<\s*flexcomp\b', re.IGNORECASE)}
# Attributes that hold names (of this element or of one it refers to), not numbers: the only ones whose blank-separated
# words may read as 'nan' or 'inf'.
NAME_ATTRIBUTES = frozenset({
    'name', 'class', 'childclass', 'prefix', 'model', 'key', 'target', 'objname', 'refname', 'material', 'mesh',
    'texture', 'hfield', 'plugin', 'instance', 'jointinparent', 'slidersite', 'cranksite', 'actuator', 'body',
    'body1', 'body2', 'joint', 'joint1', 'joint2', 'site', 'site1', 'site2', 'geom', 'geom1', 'geom2', 'tendon',
    'tendon1', 'tendon2'})
EQUILIBRIUM_RTOL = 1e-9      # |grad V(0)| allowed, relative to 1 + the scale of gravity's generalised forces


class MjcfClassError(PlantDescriptionError):
    """An MJCF file or model outside the certified class; the one-line message names what is wrong and where."""


def read_mjcf_text(path) -> str:
    """The text of the MJCF file at `path`. Refuses (MjcfClassError) without reading it: a path that is not a regular
    file (directory, FIFO, device) or one over MAX_MJCF_BYTES (plant_sim.parameter_file.read_file_bytes); after
    reading: bytes that are not UTF-8 or contain NUL."""
    path = os.fspath(path)
    try:
        data = read_file_bytes(path, MAX_MJCF_BYTES, 'an MJCF file')
    except ParameterFileError as error:
        raise MjcfClassError(str(error)) from None
    nul = data.find(b'\0')
    if nul >= 0:
        raise MjcfClassError(f'MJCF file {path!r} contains a NUL byte at offset {nul}')
    try:
        return data.decode('utf-8')
    except UnicodeDecodeError as error:
        raise MjcfClassError(f'MJCF file {path!r} is not UTF-8 (byte offset {error.start})') from None


def compile_mjcf_text(text: str, source: str = 'MJCF model') -> mujoco.MjModel:
    """The compiled model of a self-contained MJCF text, guaranteed to be in the class (`check_class` passed).

    The text is the whole plant: one that refers to other files (`<include>`, or any `file=` attribute: meshes,
    height fields, textures, skins) is refused, so nothing but these characters -- which a plant report and a
    recording carry -- decides the dynamics, and the model that is checked is the model that is compiled (from the
    string, never again from a path). Refuses (MjcfClassError naming `source`): text over MAX_MJCF_BYTES, a NUL
    character, external references, MuJoCo's compile error (clipped to one line), anything `check_class` refuses."""
    if not isinstance(text, str):
        raise MjcfClassError(f'{source}: expected MJCF text, got {type(text).__name__}')
    if len(text.encode('utf-8', errors='replace')) > MAX_MJCF_BYTES:
        raise MjcfClassError(f'{source}: more than {MAX_MJCF_BYTES} bytes of MJCF')
    if '\0' in text:
        raise MjcfClassError(f'{source}: contains a NUL character')
    for reference, pattern in EXTERNAL_REFERENCES.items():
        if pattern.search(text):
            raise MjcfClassError(f'{source}: {reference!r}: a plant model must be one self-contained MJCF file '
                                 '(no includes, meshes, height fields, textures or skins)')
    check_expanded_size(text, source)
    try:
        model = mujoco.MjModel.from_xml_string(text)
    except ValueError as error:
        raise MjcfClassError(f'MuJoCo cannot compile {source}: {clip(str(error), MESSAGE_CHARS, one_line=True)}') \
            from None
    assets = {'meshes': model.nmesh, 'height fields': model.nhfield, 'textures': model.ntex, 'skins': model.nskin}
    loaded = [f'{count} {name}' for name, count in assets.items() if count]
    if loaded:
        raise MjcfClassError(f'{source}: the model loads {", ".join(loaded)}: a plant model must be self-contained')
    check_class(model)
    return model


def check_expanded_size(text: str, source: str = 'MJCF model') -> None:
    """Refuse (MjcfClassError naming `source` and the count) an MJCF text whose model would have more than MAX_BODIES
    bodies, MAX_JOINTS joints or MAX_ELEMENTS elements once every `<replicate>` is expanded, before MuJoCo compiles
    it; and text with a DTD (entities could make this count and MuJoCo's parser see different elements), a
    `<composite>` or a `<flexcomp>`. XML that Python's parser cannot read is refused too: what is counted is what
    MuJoCo compiles. So is a number that is not finite ('nan', 'inf', '1e400') in any attribute but a name
    (NAME_ATTRIBUTES): MuJoCo compiles it, at most with a warning on standard error."""
    for markup, pattern in REFUSED_MARKUP.items():
        if pattern.search(text):
            raise MjcfClassError(f'{source}: {markup} is refused in a plant model')
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as error:
        raise MjcfClassError(f'{source}: not well-formed XML ({clip(str(error), MESSAGE_CHARS, one_line=True)})') \
            from None
    counts = {'body': 0, 'joint': 0, 'all': 0}
    limits = {'body': MAX_BODIES, 'joint': MAX_JOINTS, 'all': MAX_ELEMENTS}
    stack = [(root, 1)]                  # (element, how many copies of it the replicates around it make)
    while stack:
        element, copies = stack.pop()
        tag = element.tag.lower() if isinstance(element.tag, str) else ''
        _check_finite_attributes(element, tag, source)
        counts['all'] += copies
        if tag in ('body', 'joint', 'freejoint'):
            counts['body' if tag == 'body' else 'joint'] += copies
        for kind, limit in limits.items():
            if counts[kind] > limit:
                what = {'body': 'bodies', 'joint': 'joints', 'all': 'elements'}[kind]
                raise MjcfClassError(f'{source}: the model would have more than {limit} {what} (every <replicate> '
                                     'expanded)')
        inner = copies
        if tag == 'replicate':
            try:
                inner = copies * max(1, int(element.get('count', '1').strip()))
            except ValueError:
                pass                     # MuJoCo refuses the count itself
        stack.extend((child, inner) for child in element)


_C_NAN = re.compile(r'[+-]?nan(\([0-9a-z_]*\))?', re.IGNORECASE)
_C_HEX = re.compile(r'[+-]?0x', re.IGNORECASE)


def c_number(word: str) -> float | None:
    """The number C's strtod reads from the whole word -- MuJoCo's reading of an attribute word -- or None when it
    is no number (a keyword, or a malformed number MuJoCo refuses itself). Beyond Python's float(): C99's
    'nan(n-chars)' (NaN; float() refused 'nan(1)', which MuJoCo compiled into a NaN) and hexadecimal floats
    ('0x1p-1' is 0.5; one too large for a double is inf)."""
    if _C_NAN.fullmatch(word):
        return math.nan
    try:
        return float(word)
    except ValueError:
        pass
    if _C_HEX.match(word):
        try:
            return float.fromhex(word)
        except OverflowError:
            return math.copysign(math.inf, -1.0 if word.startswith('-') else 1.0)
        except ValueError:
            return None
    return None


def _check_finite_attributes(element, tag: str, source: str) -> None:
    for attribute, value in element.attrib.items():
        if attribute.lower() in NAME_ATTRIBUTES:
            continue
        for word in value.split():
            number = c_number(word)
            if number is not None and not np.isfinite(number):
                raise MjcfClassError(f'{source}: <{clip(tag, 40, one_line=True)}> {clip(attribute, 40, one_line=True)}'
                                     f'={clip(value, 60, one_line=True)!r}: {word!r} is not a finite number')


def load_model(path) -> mujoco.MjModel:
    """compile_mjcf_text of the text read_mjcf_text reads from `path` (the same guarantees and refusals)."""
    return compile_mjcf_text(read_mjcf_text(path), repr(os.fspath(path)))


def joint_name(model: mujoco.MjModel, j: int) -> str:
    """'joint <index> (<name>)', or 'joint <index>' for an unnamed joint: how messages name a joint."""
    return _named(model, mujoco.mjtObj.mjOBJ_JOINT, 'joint', j)


def body_name(model: mujoco.MjModel, b: int) -> str:
    return _named(model, mujoco.mjtObj.mjOBJ_BODY, 'body', b)


def tendon_name(model: mujoco.MjModel, t: int) -> str:
    return _named(model, mujoco.mjtObj.mjOBJ_TENDON, 'tendon', t)


def actuator_name(model: mujoco.MjModel, a: int) -> str:
    return _named(model, mujoco.mjtObj.mjOBJ_ACTUATOR, 'actuator', a)


def _named(model, kind, word: str, index: int) -> str:
    name = mujoco.mj_id2name(model, kind, int(index))
    return f'{word} {index} ({clip(name, 60, one_line=True)!r})' if name else f'{word} {index}'


def effective_gravity(model: mujoco.MjModel) -> np.ndarray:
    """The gravity vector MuJoCo applies: opt.gravity, or 0 when gravity is disabled by the option flag."""
    if model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
        return np.zeros(3)
    return np.array(model.opt.gravity, float)


def check_class(model: mujoco.MjModel) -> None:
    """Returns only if `model` is in the class described in the module docstring; otherwise raises MjcfClassError
    with a one-line message naming the first problem found (and the joint, body, tendon or actuator)."""
    _check_options(model)
    _check_world(model)
    _check_joints(model)
    _check_tendons(model)
    _check_actuators(model)
    _check_contacts(model)
    _check_ranges(model)            # after the class checks (their messages are more specific), before any bound
    _check_equilibrium(model)


def _check_options(model) -> None:
    opt = model.opt
    if int(opt.integrator) not in ALLOWED_INTEGRATORS:
        name = mujoco.mjtIntegrator(int(opt.integrator)).name
        raise MjcfClassError(f'integrator {name} is refused: only Euler and RK4 (implicit and discrete integrators '
                             'treat damping implicitly, which the JAX plant does not reproduce)')
    if not MIN_TIMESTEP <= opt.timestep <= MAX_TIMESTEP:
        raise MjcfClassError(f'timestep {float(opt.timestep)!r} is outside [{MIN_TIMESTEP:g}, {MAX_TIMESTEP:g}] s')
    for flag, what in REFUSED_DISABLE_FLAGS.items():
        if opt.disableflags & int(getattr(mujoco.mjtDisableBit, flag)):
            raise MjcfClassError(f'{what} are disabled ({flag}): the certificate needs them as the model states them')
    if opt.disableactuator:
        raise MjcfClassError(f'actuator groups are disabled (disableactuator={opt.disableactuator}): every joint '
                             'needs its motor')
    extra = int(opt.enableflags) & ~ALLOWED_ENABLE_FLAGS
    if extra:
        names = [bit.name for bit in mujoco.mjtEnableBit if bit.name != 'mjNENABLE' and int(bit) & extra]
        raise MjcfClassError(f'enable flags {names} are refused (only energy and fwdinv are allowed)')
    if opt.density != 0 or opt.viscosity != 0 or np.any(np.asarray(opt.wind) != 0):
        raise MjcfClassError(f'fluid forces are refused: density {float(opt.density)!r}, viscosity '
                             f'{float(opt.viscosity)!r}, wind {np.asarray(opt.wind, float).tolist()} must be 0')
    if not np.all(np.isfinite(opt.gravity)):
        raise MjcfClassError(f'gravity {np.asarray(opt.gravity, float).tolist()} is not finite')


def _check_ranges(model) -> None:
    """MjcfClassError naming the first value (and its body, joint or tendon) outside the physical ranges above."""
    gravity = np.asarray(model.opt.gravity, float)
    if np.all(np.isfinite(gravity)) and np.max(np.abs(gravity)) > MAX_GRAVITY:
        raise MjcfClassError(f'gravity {gravity.tolist()}: a component above {MAX_GRAVITY:g} m/s^2 in magnitude')
    checks = [(b, body_name, 'mass', model.body_mass[b], MASS_RANGE) for b in range(1, model.nbody)]
    checks += [(b, body_name, 'inertia', i, (0.0, MAX_INERTIA)) for b in range(1, model.nbody)
               for i in model.body_inertia[b]]
    checks += [(b, body_name, what, x, (-MAX_LENGTH, MAX_LENGTH)) for b in range(1, model.nbody)
               for what, values in (('pos', model.body_pos[b]), ('centre of mass', model.body_ipos[b])) for x in values]
    for j in range(model.njnt):
        dof = model.jnt_dofadr[j]
        checks += [(j, joint_name, 'stiffness', model.jnt_stiffness[j], (0.0, MAX_STIFFNESS)),
                   (j, joint_name, 'damping', model.dof_damping[dof], (0.0, MAX_DAMPING)),
                   (j, joint_name, 'armature', model.dof_armature[dof], (0.0, MAX_INERTIA)),
                   (j, joint_name, 'springref', model.qpos_spring[model.jnt_qposadr[j]], (-MAX_LENGTH, MAX_LENGTH))]
        checks += [(j, joint_name, 'pos', x, (-MAX_LENGTH, MAX_LENGTH)) for x in model.jnt_pos[j]]
    for t in range(model.ntendon):
        checks += [(t, tendon_name, 'stiffness', model.tendon_stiffness[t], (0.0, MAX_STIFFNESS)),
                   (t, tendon_name, 'damping', model.tendon_damping[t], (0.0, MAX_DAMPING))]
    for index, name_of, what, value, (low, high) in checks:
        value = float(value)
        if not low <= value <= high:     # also NaN; the class checks above named what they could more precisely
            raise MjcfClassError(f'{name_of(model, index)} has {what} {value!r}: outside [{low:g}, {high:g}]')


def _check_world(model) -> None:
    if model.njnt == 0:
        raise MjcfClassError('the model has no joints')
    if model.njnt > MAX_JOINTS:
        raise MjcfClassError(f'the model has {model.njnt} joints, more than {MAX_JOINTS}')
    if model.nmocap:
        raise MjcfClassError(f'the model has {model.nmocap} mocap bodies: externally moved bodies are refused')
    if model.neq:
        raise MjcfClassError(f'the model has {model.neq} equality constraints: constraints are refused')
    if model.nflex:
        raise MjcfClassError(f'the model has {model.nflex} flexes: deformable bodies are refused')
    if model.nplugin:
        raise MjcfClassError(f'the model has {model.nplugin} plugins: plugins are refused')
    for b in range(model.nbody):
        if model.body_gravcomp[b] != 0:
            raise MjcfClassError(f'{body_name(model, b)} has gravcomp {float(model.body_gravcomp[b])!r}: gravity '
                                 'compensation is refused')
        if model.body_jntnum[b] > 1:
            raise MjcfClassError(f'{body_name(model, b)} has {model.body_jntnum[b]} joints: one joint per body; split '
                                 'it into a chain of child bodies with one joint each')


def _check_joints(model) -> None:
    allowed = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
    for j in range(model.njnt):
        name = joint_name(model, j)
        kind = int(model.jnt_type[j])
        if kind not in allowed:
            raise MjcfClassError(f'{name} is a {mujoco.mjtJoint(kind).name} joint: only hinge and slide joints')
        if model.jnt_limited[j]:
            raise MjcfClassError(f'{name} has a range (limited): joint limits are refused')
        if model.jnt_actfrclimited[j]:
            raise MjcfClassError(f'{name} limits its actuator force (actuatorfrclimited): refused')
        if model.jnt_actgravcomp[j]:
            raise MjcfClassError(f'{name} has actuatorgravcomp: gravity compensation is refused')
        if not model.jnt_stiffness[j] >= 0:
            raise MjcfClassError(f'{name} has stiffness {float(model.jnt_stiffness[j])!r}: must be >= 0')
        if np.any(model.jnt_stiffnesspoly[j] != 0):
            poly = model.jnt_stiffnesspoly[j].tolist()
            raise MjcfClassError(f'{name} has nonlinear stiffness (stiffnesspoly {poly}): only linear springs')
        if model.jnt_springyield[j] != 0 or model.jnt_plasticadr[j] != -1:
            raise MjcfClassError(f'{name} has a plastic spring (springyield): refused')
        if not np.isfinite(model.qpos_spring[model.jnt_qposadr[j]]):
            raise MjcfClassError(f'{name} has springref {float(model.qpos_spring[model.jnt_qposadr[j]])!r}: not finite')
        dof = model.jnt_dofadr[j]
        if not model.dof_damping[dof] >= 0:
            raise MjcfClassError(f'{name} has damping {float(model.dof_damping[dof])!r}: must be >= 0')
        if np.any(model.dof_dampingpoly[dof] != 0):
            raise MjcfClassError(f'{name} has nonlinear damping (dampingpoly): only linear damping')
        if not model.dof_armature[dof] >= 0:
            raise MjcfClassError(f'{name} has armature {float(model.dof_armature[dof])!r}: must be >= 0')
        if model.dof_frictionloss[dof] != 0:
            raise MjcfClassError(f'{name} has frictionloss {float(model.dof_frictionloss[dof])!r}: friction is refused')


def _check_tendons(model) -> None:
    joint_wrap = int(mujoco.mjtWrap.mjWRAP_JOINT)
    qpos = np.array(model.qpos_spring, float)
    for t in range(model.ntendon):
        name = tendon_name(model, t)
        first, count = model.tendon_adr[t], model.tendon_num[t]
        if np.any(model.wrap_type[first:first + count] != joint_wrap):
            raise MjcfClassError(f'{name} is a spatial tendon: only fixed tendons (joint coefficients)')
        if model.tendon_limited[t]:
            raise MjcfClassError(f'{name} has a range (limited): tendon limits are refused')
        if model.tendon_actfrclimited[t]:
            raise MjcfClassError(f'{name} limits its actuator force (actuatorfrclimited): refused')
        if model.tendon_frictionloss[t] != 0:
            raise MjcfClassError(f'{name} has frictionloss {float(model.tendon_frictionloss[t])!r}: friction refused')
        if not model.tendon_stiffness[t] >= 0:
            raise MjcfClassError(f'{name} has stiffness {float(model.tendon_stiffness[t])!r}: must be >= 0')
        if not model.tendon_damping[t] >= 0:
            raise MjcfClassError(f'{name} has damping {float(model.tendon_damping[t])!r}: must be >= 0')
        if np.any(model.tendon_stiffnesspoly[t] != 0) or np.any(model.tendon_dampingpoly[t] != 0):
            raise MjcfClassError(f'{name} has nonlinear stiffness or damping (stiffnesspoly/dampingpoly): refused')
        if model.tendon_springyield[t] != 0 or model.tendon_plasticadr[t] != -1:
            raise MjcfClassError(f'{name} has a plastic spring (springyield): refused')
        if model.tendon_armature[t] != 0:
            raise MjcfClassError(f'{name} has armature {float(model.tendon_armature[t])!r}: tendon armature is refused')
        joints = model.wrap_objid[first:first + count]
        coefs = model.wrap_prm[first:first + count]
        if not np.all(np.isfinite(coefs)):
            raise MjcfClassError(f'{name} has a coefficient that is not finite')
        length_at_rest = float(np.dot(coefs, qpos[model.jnt_qposadr[joints]]))
        low, high = (float(x) for x in model.tendon_lengthspring[t])
        scale = 1.0 + abs(length_at_rest)
        if model.tendon_stiffness[t] > 0 and (abs(low - length_at_rest) > 1e-12 * scale
                                               or abs(high - length_at_rest) > 1e-12 * scale):
            raise MjcfClassError(f'{name} has spring length [{low!r}, {high!r}] but its length at the spring '
                                 f'reference (q = 0) is {length_at_rest!r}: set springlength to it (no deadband)')


def _check_actuators(model) -> None:
    if model.nu != model.njnt:
        raise MjcfClassError(f'the model has {model.nu} actuators for {model.njnt} joints: exactly one motor per joint')
    plain_gear = np.array([1.0, 0, 0, 0, 0, 0])
    actuated = {}
    for a in range(model.nu):
        name = actuator_name(model, a)
        if model.actuator_trntype[a] != int(mujoco.mjtTrn.mjTRN_JOINT):
            kind = mujoco.mjtTrn(int(model.actuator_trntype[a])).name
            raise MjcfClassError(f'{name} acts through {kind}: only motors on a joint (no tendon, site or body '
                                 'transmissions)')
        j = int(model.actuator_trnid[a, 0])
        if j in actuated:
            raise MjcfClassError(f'{joint_name(model, j)} has two actuators ({actuator_name(model, actuated[j])} '
                                 f'and {name}): exactly one per joint')
        actuated[j] = a
        if not np.array_equal(model.actuator_gear[a], plain_gear):
            raise MjcfClassError(f'{name} has gear {model.actuator_gear[a].tolist()}: must be [1, 0, 0, 0, 0, 0]')
        if model.actuator_gaintype[a] != int(mujoco.mjtGain.mjGAIN_FIXED) or model.actuator_gainprm[a, 0] != 1:
            gain = mujoco.mjtGain(int(model.actuator_gaintype[a])).name
            raise MjcfClassError(f'{name} is not a plain motor (gain type {gain}, gain '
                                 f'{float(model.actuator_gainprm[a, 0])!r}): need fixed gain 1')
        bias_none = model.actuator_biastype[a] == int(mujoco.mjtBias.mjBIAS_NONE)
        bias_zero = (model.actuator_biastype[a] == int(mujoco.mjtBias.mjBIAS_AFFINE)
                     and np.all(model.actuator_biasprm[a] == 0))
        if not (bias_none or bias_zero):
            raise MjcfClassError(f'{name} has a bias force ({mujoco.mjtBias(int(model.actuator_biastype[a])).name}): '
                                 'position/velocity servos are refused, only plain motors')
        if model.actuator_dyntype[a] != int(mujoco.mjtDyn.mjDYN_NONE):
            raise MjcfClassError(f'{name} has activation dynamics '
                                 f'({mujoco.mjtDyn(int(model.actuator_dyntype[a])).name}): only plain motors')
        if model.actuator_ctrllimited[a]:
            raise MjcfClassError(f'{name} has ctrllimited: control limits are refused')
        if model.actuator_forcelimited[a]:
            raise MjcfClassError(f'{name} has forcelimited: force limits are refused')
        if (model.actuator_damping[a] != 0 or model.actuator_armature[a] != 0
                or np.any(model.actuator_dampingpoly[a] != 0)):
            raise MjcfClassError(f'{name} has damping or armature: only plain motors')
        if model.actuator_delay[a] != 0 or np.any(model.actuator_history[a] != 0):
            raise MjcfClassError(f'{name} has a delay or history: only plain motors')


def _check_contacts(model) -> None:
    flags = int(model.opt.disableflags)
    if flags & (int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)):
        return
    if model.npair:
        raise MjcfClassError(f'the model has {model.npair} explicit contact pairs: disable contacts '
                             '(<flag contact="disable"/>)')
    contype = np.asarray(model.geom_contype, np.int64)
    conaffinity = np.asarray(model.geom_conaffinity, np.int64)
    for bit in range(32):
        types = np.flatnonzero((contype >> bit) & 1)
        affinities = np.flatnonzero((conaffinity >> bit) & 1)
        # two distinct geoms a, b can collide when contype_a & conaffinity_b != 0 for some bit
        pairs = [(int(a), int(b)) for a in types[:2] for b in affinities[:2] if a != b]
        if pairs:
            a, b = pairs[0]
            raise MjcfClassError(f'geoms {a} and {b} can collide (contype/conaffinity bit {bit}): disable contacts '
                                 '(<flag contact="disable"/>) or set contype="0" conaffinity="0" on every geom')


def _check_equilibrium(model) -> None:
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos_spring
    data.qvel[:] = 0
    data.ctrl[:] = 0
    mujoco.mj_forward(model, data)
    residual = data.qfrc_passive - data.qfrc_bias       # = -grad V(0) at qvel = 0
    gravity = np.linalg.norm(effective_gravity(model))
    anchors = data.xanchor[:model.njnt]
    reach = max(float(np.max(np.linalg.norm(data.xipos[b] - anchors, axis=1))) for b in range(model.nbody))
    scale = 1.0 + gravity * float(np.sum(model.body_mass)) * (1.0 + reach)
    if not np.all(np.isfinite(residual)) or np.max(np.abs(residual)) > EQUILIBRIUM_RTOL * scale:
        shown = clip(np.array2string(residual, precision=3, max_line_width=10 ** 6), 120)
        raise MjcfClassError(f'q = 0 is not an equilibrium: net force {shown} at the spring reference; set springref '
                             'so gravity is balanced or turn the model')
