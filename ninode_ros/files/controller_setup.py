"""What the controller node decides before it touches ROS: its parameter values checked, the controller file and the
plant file read and checked against each other, the plant constant the certificate is checked on, the step h and
the extra input z.

    setup = controller_setup(ControllerSettings(controller_file='params/ninode.yaml',
                                                plant_params_file='params/plant_3mass.yaml'))

`controller_setup` is pure apart from reading the two files: it logs nothing (the lines the node logs are in
`setup.log`, in order) and imports no ROS. ninode_ros.ros.controller_node reads the parameters, calls it, logs its
lines and then compiles the step and creates its topics; the parameters are described in that module's docstring.
Call ninode_ros.model.jax_config.configure_jax() first (float64: the certificate's numbers depend on it).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.interface import MAX_QOS_DEPTH
from ninode_ros.model import controllers
from ninode_ros.model.certificate import (
    CERTIFIED_FAMILIES,
    Certificate,
    CertificateError,
    check_certificate,
    describe,
    stiffness_scaled,
)
from plant_sim.chain import PlantDescriptionError
from plant_sim.dynamics import plant_eta
from plant_sim.plant_file import PlantDescription, load_plant

MODES = ('realtime', 'lockstep')
DEFAULT_MAX_ABS_POSITION = 1000.0   # m: the paper's chain moves a few metres; a reading beyond 1 km is a fault
MAX_SESSION_ID_LENGTH = 256         # as plant_sim.plant_report accepts
MAX_RATE_HZ = 1_000_000.0           # the largest rate_hz: a 1 us period, already 100x shorter than one tick (~100 us)
NO_CONTROLLER_FILE = ('no controller file: pass it as --ros-args --params-file <controller.yaml> (a file written by '
                      'ninode init / ninode train) or set the parameter controller_file')


class ControllerSetupError(ValueError):
    """The controller cannot start: a one-line message naming the parameter, file or numbers at fault.

    `log`: the (level, line) pairs decided before the refusal (e.g. a plant hash warning), in order, for the caller
    to log before it reports the refusal -- as the node did when it decided these things itself."""

    def __init__(self, message: str, log: tuple[tuple[str, str], ...] = ()):
        super().__init__(message)
        self.log = tuple(log)


@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    """The node's parameter values (plain Python values; the defaults are the node's). controller_file '' means
    none was found: `controller_file_problem` is then the refusal (the node's --params-file discovery says why;
    default NO_CONTROLLER_FILE). z: None (zeros) or a sequence of numbers."""
    controller_file: str = ''
    plant_params_file: str = ''
    plant_eta: float = 0.0
    strict: bool = False
    require_certificate: bool = True
    mode: str = 'realtime'
    rate_hz: float = 500.0
    measurement_timeout: float = 0.05
    z: object = None
    qos_depth: int = 1000
    session_id: str = ''
    max_abs_position: float = DEFAULT_MAX_ABS_POSITION
    controller_file_problem: str = ''


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerSetup:
    """Everything the node needs after its parameters: the controller (params, metadata as load_controller returns
    it), the plant file's chain (None without plant_params_file), the plant constant `eta` (and `stiffness` matrix,
    without a plant file, for a stiffness-scaled NINODE) the certificate was checked on and where it came from
    (`eta_source`), the certificate (None for an uncertified kind), the step h, z (None when z_dim is 0), the joint
    names, the read-only parameters describing the controller (`config_parameters`: name -> value as the file
    stores them), and `log`: the (level 'warn' or 'info', line) pairs for the node to log, in order."""
    settings: ControllerSettings
    controller_file: str
    plant_file: str
    params: controllers.ControllerParams
    metadata: dict
    chain: PlantDescription | None
    eta: float
    eta_source: str
    stiffness: np.ndarray | None
    certificate: Certificate | None
    certified_kind: bool
    stiffness_scaled: bool
    recorded_plant_hash: str | None
    content_hash: str
    n: int
    joint_names: tuple[str, ...]
    h: float
    z: np.ndarray | None
    z_dim: int
    config_parameters: dict
    log: tuple[tuple[str, str], ...]

    @property
    def warnings(self) -> tuple[str, ...]:
        return tuple(line for level, line in self.log if level == 'warn')

    @property
    def infos(self) -> tuple[str, ...]:
        return tuple(line for level, line in self.log if level == 'info')


def declared_config_parameters(params, metadata, section_extra: dict) -> dict:
    """The read-only parameters that describe the running controller: name -> value (as the file stores them)."""
    out = {'controller.format_version': section_extra['format_version'], 'controller.type': params.kind,
           'controller.content_hash': metadata['content_hash']}
    for name, value in controllers.config_dict(params.config).items():
        out[f'controller.config.{name}'] = value
    for group in ('certificate', 'plant'):
        for name, value in (section_extra.get(group) or {}).items():
            out[f'controller.{group}.{name}'] = value
    return {k: v for k, v in out.items() if not (isinstance(v, list) and not v)}


def _shown(value):
    """A parameter value as a refusal names it: a sequence (a ROS array parameter is an array.array) as a list."""
    if isinstance(value, (str, bytes)):
        return repr(value)
    try:
        return list(value)
    except TypeError:
        return value


def check_settings(s: ControllerSettings) -> None:
    """ControllerSetupError naming the first parameter out of its range (in the order the node checks them)."""
    if s.mode not in MODES:
        raise ControllerSetupError(f'mode = {s.mode!r}: must be one of {list(MODES)}')
    if not (math.isfinite(s.rate_hz) and 0 < s.rate_hz <= MAX_RATE_HZ):
        raise ControllerSetupError(f'rate_hz = {s.rate_hz}: must be in (0, {MAX_RATE_HZ:g}] (a tick period of at '
                                   f'least {1e6 / MAX_RATE_HZ:g} us)')
    if not (math.isfinite(s.measurement_timeout) and s.measurement_timeout > 0):
        raise ControllerSetupError(f'measurement_timeout = {s.measurement_timeout}: must be positive')
    if not 1 <= s.qos_depth <= MAX_QOS_DEPTH:
        raise ControllerSetupError(f'qos_depth = {s.qos_depth}: must be in [1, {MAX_QOS_DEPTH}]')
    if not (math.isfinite(s.plant_eta) and s.plant_eta >= 0):
        raise ControllerSetupError(f'plant_eta = {s.plant_eta}: must be positive (or 0 = unset)')
    if not s.max_abs_position > 0:
        raise ControllerSetupError(f'max_abs_position = {s.max_abs_position}: must be > 0 m (inf = no bound)')
    if len(s.session_id) > MAX_SESSION_ID_LENGTH:
        raise ControllerSetupError(f'session_id: {len(s.session_id)} characters, at most {MAX_SESSION_ID_LENGTH}')


def controller_setup(settings: ControllerSettings) -> ControllerSetup:
    """Check the settings, read the controller file (and the plant file) and decide how the controller runs.

    Guarantee: it returns a setup whose controller file validated (load_controller: shapes, finite weights, content
    hash, stored certificate; with a plant file also n and the certificate against that plant) and whose certificate
    holds for the plant constant it names (`eta`, `stiffness`, `eta_source`: the plant file's, else the parameter
    plant_eta, else the eta -- or, for a stiffness-scaled NINODE, the stiffness matrix -- recorded in the controller
    file, with a warning), or whose kind is uncertified and allowed (require_certificate false, warned); with strict,
    the plant file's hash is the recorded one (without strict a mismatch is warned). Otherwise it raises
    ControllerSetupError with a one-line message naming the parameter, file or numbers at fault (the lines decided
    before the refusal in its `log`). h: the plant timestep in lockstep with a plant file (rate_hz ignored, warned
    when they differ), else 1 / rate_hz; z: zeros of the controller's z_dim by default, else exactly z_dim finite
    numbers."""
    check_settings(settings)
    log: list[tuple[str, str]] = []

    def refuse(message: str) -> ControllerSetupError:
        return ControllerSetupError(message, tuple(log))

    controller_file = settings.controller_file
    if not controller_file:
        raise refuse(settings.controller_file_problem or NO_CONTROLLER_FILE)
    plant_file, strict, eta_param = settings.plant_params_file, settings.strict, settings.plant_eta

    # -- the controller file, validated against the plant --------------------------------------------------------
    chain = None
    if plant_file:
        try:
            chain = load_plant(plant_file)
        except PlantDescriptionError as e:
            raise refuse(f'plant_params_file: {e}') from None
    try:
        params, metadata = load_controller(controller_file, plant=chain)
    except ControllerFileError as e:
        raise refuse(str(e)) from None
    cert = metadata['certificate']
    scaled = stiffness_scaled(params)
    stiffness = None          # the plant's stiffness matrix when there is no plant file (stiffness-scaled NINODE)
    if chain is not None:
        eta, eta_source = plant_eta(chain), f'plant_params_file {plant_file}'
        if eta_param > 0:
            log.append(('warn', f'plant_eta = {eta_param} ignored: the certificate is checked against '
                                f'plant_params_file {plant_file} (eta = {eta:.6g})'))
        recorded = metadata['plant_hash']
        if recorded is not None and recorded != chain.content_hash():
            message = (f'plant {plant_file} (hash {chain.content_hash()[:12]}) is not the plant the controller '
                       f'was made for (hash {recorded[:12]})')
            if strict:
                raise refuse(message + ' and strict is set')
            log.append(('warn', message))
        elif recorded is None and strict:
            raise refuse(f'strict: {controller_file} records no plant hash to compare with')
    elif scaled:
        if eta_param > 0:
            raise refuse(f'{controller_file}: a stiffness-scaled NINODE is certified against the '
                         "plant's stiffness matrix, not plant_eta: set plant_params_file")
        if metadata['plant_stiffness'] is None:
            raise refuse(f'{controller_file}: a stiffness-scaled NINODE needs the plant\'s '
                         'stiffness matrix: set plant_params_file (the file records none)')
        eta, stiffness = metadata['plant_eta'], metadata['plant_stiffness']
        eta_source = f'controller.plant.stiffness recorded in {controller_file}'
        log.append(('warn', 'no plant_params_file: checking the certificate against the recorded plant stiffness '
                            'matrix'))
    elif eta_param > 0:
        eta, eta_source = eta_param, 'parameter plant_eta'
    elif metadata['plant_eta'] is not None:
        eta, eta_source = metadata['plant_eta'], f'controller.plant.eta recorded in {controller_file}'
        log.append(('warn', f'no plant_params_file or plant_eta: checking the certificate against the recorded '
                            f'plant eta {eta}'))
    else:
        raise refuse('no plant eta to check the certificate against: set plant_params_file or plant_eta')
    if strict and chain is None:
        raise refuse('strict needs plant_params_file (to compare the plant hash)')
    certified_kind = params.kind in CERTIFIED_FAMILIES
    if certified_kind:
        if chain is None:         # with a plant file load_controller checked it against the plant already
            try:
                cert = check_certificate(params, eta, stiffness)
            except CertificateError as e:
                against = f'eta = {eta}' if stiffness is None else 'the plant stiffness matrix'
                raise refuse(f'{controller_file}: certificate against {against} ({eta_source}) fails: {e}') from None
        log.append(('info', f'certificate holds: {describe(cert)} ({eta_source})'))
    elif settings.require_certificate:
        raise refuse(f'{controller_file}: a {params.kind} controller has no stability certificate; '
                     'set require_certificate:=false to run it anyway')
    else:
        log.append(('warn', f'{params.kind} controller: NO stability certificate (require_certificate is false)'))

    # -- the step and the extra input ----------------------------------------------------------------------------
    n = params.config.n
    rate_hz = settings.rate_hz
    if settings.mode == 'lockstep' and chain is not None:
        if abs(1.0 / rate_hz - chain.timestep) > 1e-9 * chain.timestep:
            log.append(('warn', f'lockstep: rate_hz = {rate_hz} ignored, h = the plant timestep {chain.timestep} s'))
        h = chain.timestep
    else:
        h = 1.0 / rate_hz
    z_dim = getattr(params.config, 'z_dim', 0)
    if settings.z is None:
        z = None if z_dim == 0 else np.zeros(z_dim)
    else:
        try:
            z = np.asarray(settings.z, float)
        except (TypeError, ValueError):
            z = None
        if z is None or z.shape != (z_dim,) or not np.all(np.isfinite(z)):
            raise refuse(f'z = {_shown(settings.z)}: the controller needs {z_dim} finite extra inputs')
    return ControllerSetup(
        settings=settings, controller_file=controller_file, plant_file=plant_file, params=params, metadata=metadata,
        chain=chain, eta=eta, eta_source=eta_source, stiffness=stiffness, certificate=cert,
        certified_kind=certified_kind, stiffness_scaled=scaled, recorded_plant_hash=metadata['plant_hash'],
        content_hash=metadata['content_hash'], n=n,
        joint_names=tuple(chain.joint_names if chain is not None else [f'mass_{i + 1}' for i in range(n)]),
        h=h, z=z, z_dim=z_dim, config_parameters=declared_config_parameters(params, metadata, metadata['section']),
        log=tuple(log))
