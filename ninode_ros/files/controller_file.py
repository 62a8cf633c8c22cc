"""A controller as a ROS 2 parameter file (node `ninode_controller`), with its content hash and certificate.

Layout (every name under `controller`):

    ninode_controller:
      ros__parameters:
        controller:
          format_version: 2
          type: 'ninode'               # the family: ninode, linear_ni, ppf, lstm (format 1 named it `kind`)
          content_hash: 'sha256 hex'   # over the family, config and the weights' float64 bytes; checked on load
          config: {n: 3, m: 6, rho: 0.9, widths: [16, 16], ...}        # the family's config fields
          weights:                     # the weights' nested names; each leaf array:
            g: {orthogonal_0: {weight: {shape: [6, 6], values: [0.1, ...]}, scale: {values: [1.7]}, ...}}
          certificate: {eta: 2.57904, gamma: 1.0, mu_hi: 1.445, margin: 0.1, holds: true}   # not for lstm
          plant: {eta: 2.57904, content_hash: '...', n: 3, stiffness: [25.0, -10.0, ...]}  # when saved with a plant
          metadata: {...}              # the caller's extra entries

Every value is a ROS parameter type (bool, integer, double, string, or a non-empty homogeneous array of one of them):
doubles are always written with a decimal point (repr, so they round-trip exactly), strings are quoted, scalars
(0-d weights) have `values` of length 1 and no `shape`, and arrays longer than CHUNK values are split into
`values_0`, `values_1`, ... (rcl's YAML parser is slow on long arrays).

`plant.stiffness` (the plant's stiffness matrix K, row-major; files written before it existed lack it) is what a
stiffness-scaled NINODE (config.design_stiffness, docs/model.md §5) is certified against when no plant is given; its
stored
`certificate.eta` is then eta_S = lambda_min(K_c^-1/2 K K_c^-1/2).
"""
from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

import jax
import numpy as np
import yaml

from ninode_ros.interface import CONTROLLER_NODE
from ninode_ros.model import controllers, ninode
from ninode_ros.model.certificate import (
    CertificateError,
    certificate,
    certificate_for_constant,
    check_certificate,
    unusable_weight,
)
from ninode_ros.model.jax_config import require_float64
from plant_sim.dynamics import plant_eta, plant_stiffness
from plant_sim.parameter_file import (
    MAX_FILE_BYTES,
    ParameterFileError,
    nested,
    output_file_problem,
    read_file_bytes,
    read_parameters,
)
from plant_sim.plant_file import PlantDescription

NODE_NAME = CONTROLLER_NODE
FORMAT_VERSION = 2
# The name of the family entry in each readable format version (format 1 called it `kind`).
FAMILY_KEY = {1: 'kind', 2: 'type'}
CHUNK = 8192
# Relative tolerance between a stored certificate and the one the stored weights give.
CERTIFICATE_TOLERANCE = 1e-9


class ControllerFileError(ValueError):
    """A controller file that cannot be used: the message names the file and the offending key."""


# ------------------------------------------------------------------------------------------------------ hashing

def _flat_weights(weights) -> list[tuple[tuple[str, ...], np.ndarray]]:
    """(path of dict keys, array) for every weight, in sorted path order."""
    out = []

    def walk(prefix, node):
        if isinstance(node, dict):
            for key in sorted(node):
                walk(prefix + (key,), node[key])
        else:
            out.append((prefix, np.asarray(node, dtype=np.float64)))

    walk((), weights)
    return out


def content_hash(params: controllers.ControllerParams) -> str:
    """sha256 over the kind, the config (canonical JSON) and every weight's name, shape and float64 bytes."""
    digest = hashlib.sha256()
    digest.update(json.dumps({'kind': params.kind, 'config': controllers.config_dict(params.config)},
                             sort_keys=True).encode())
    for path, array in _flat_weights(params.weights):
        digest.update('/'.join(path).encode())
        digest.update(json.dumps(list(array.shape)).encode())
        digest.update(np.ascontiguousarray(array, dtype='<f8').tobytes())
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------------------ writing

class _Dumper(yaml.SafeDumper):
    """Quotes every string that is not a plain identifier, so that ROS never reads a string as a number or a bool."""


_PLAIN_WORD = re.compile(r'[A-Za-z_][A-Za-z0-9_]*\Z')
_YAML_WORDS = {'true', 'false', 'yes', 'no', 'on', 'off', 'null', 'y', 'n', 'nan', 'inf'}


def _represent_str(dumper, value):
    plain = _PLAIN_WORD.match(value) and value.lower() not in _YAML_WORDS
    return dumper.represent_scalar('tag:yaml.org,2002:str', value, style=None if plain else "'")


_Dumper.add_representer(str, _represent_str)


def _array_entry(name: str, array: np.ndarray) -> dict:
    if array.size == 0:
        raise ControllerFileError(f'weight {name}: has no entries (shape {array.shape}); ROS parameter files cannot '
                                  'hold empty arrays')
    if not np.all(np.isfinite(array)):
        raise ControllerFileError(f'weight {name}: is not finite')
    values = [float(v) for v in array.ravel()]
    entry = {} if array.ndim == 0 else {'shape': [int(d) for d in array.shape]}
    if len(values) <= CHUNK:
        entry['values'] = values
    else:
        for i in range(0, len(values), CHUNK):
            entry[f'values_{i // CHUNK}'] = values[i:i + CHUNK]
    return entry


def _check_metadata_value(key: str, value):
    scalar_types = (bool, int, float, str)
    if isinstance(value, scalar_types):
        if isinstance(value, float) and not math.isfinite(value):
            raise ControllerFileError(f'metadata.{key}: {value} is not finite')
        return value
    if isinstance(value, (list, tuple)) and value and len({type(v) for v in value}) == 1 \
            and isinstance(value[0], scalar_types):
        return [_check_metadata_value(key, v) for v in value]
    raise ControllerFileError(f'metadata.{key}: {value!r} is not a ROS parameter value (bool, int, float, str or a '
                              'non-empty list of one of them)')


def controller_document(params: controllers.ControllerParams, plant: PlantDescription | None = None,
                        metadata: dict | None = None) -> dict:
    """The parameter-file document (a dict ready for YAML) of a controller."""
    if not isinstance(params, controllers.ControllerParams):
        raise TypeError(f'save_controller: expected ControllerParams, got {type(params).__name__}')
    if not jax.config.read('jax_enable_x64'):
        # float32 weights and a float32 certificate would not match the float64 check every reader makes.
        raise ControllerFileError('save_controller needs float64: call ninode_ros.model.jax_config.configure_jax() '
                                  'before creating or training the controller')
    weights = {}
    for path, array in _flat_weights(params.weights):
        node = weights
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = _array_entry('.'.join(path), array)
    section = {'format_version': FORMAT_VERSION, FAMILY_KEY[FORMAT_VERSION]: params.kind,
               'content_hash': content_hash(params), 'config': controllers.config_dict(params.config),
               'weights': weights}
    if plant is not None:
        if plant.n != params.config.n:
            raise ControllerFileError(f'plant has {plant.n} masses but the controller is for n = {params.config.n}')
        cert = certificate(params, plant_eta(plant), plant_stiffness(plant))
    else:   # the design constant (eta, or eta_S for the stiffness-scaled NINODE)
        eta_design = getattr(params.config, 'eta_design', None)
        cert = certificate_for_constant(params, eta_design) if eta_design is not None else None
    if cert is not None:
        section['certificate'] = {'eta': cert.eta, 'gamma': cert.gamma, 'mu_hi': cert.mu_hi, 'margin': cert.margin,
                                  'holds': cert.holds}
    if plant is not None:
        section['plant'] = {'eta': plant_eta(plant), 'content_hash': plant.content_hash(), 'n': plant.n,
                            'stiffness': [float(v) for v in plant_stiffness(plant).ravel()]}
    if metadata:
        section['metadata'] = {str(k): _check_metadata_value(str(k), v) for k, v in metadata.items()}
    return {NODE_NAME: {'ros__parameters': {'controller': section}}}


def controller_text(params: controllers.ControllerParams, plant: PlantDescription | None = None,
                    metadata: dict | None = None, path='the controller file') -> str:
    """The parameter file's text (see save_controller). ControllerFileError, naming path, for a file larger than the
    MAX_FILE_BYTES every reader accepts: a file no node could load is never made."""
    text = yaml.dump(controller_document(params, plant, metadata), Dumper=_Dumper, sort_keys=False,
                     default_flow_style=None, width=120)
    size = len(text.encode('utf-8'))
    if size > MAX_FILE_BYTES:
        raise ControllerFileError(f'{path}: the controller file would have {size} bytes, more than the '
                                  f'{MAX_FILE_BYTES} a parameter file may have (a smaller controller: fewer states m '
                                  'or narrower layers)')
    return text


def save_controller(path, params: controllers.ControllerParams, plant: PlantDescription | None = None,
                    metadata: dict | None = None) -> None:
    """Write params as a ROS 2 parameter file. With a plant, the certificate is computed against the plant (its eta,
    or its stiffness matrix for the stiffness-scaled NINODE) and the plant's eta, stiffness matrix and content hash
    are recorded; without one, against the config's eta_design. ControllerFileError (nothing written) for a file
    larger than the MAX_FILE_BYTES every reader accepts, or a path that cannot be written
    (plant_sim.parameter_file.output_file_problem: a FIFO would block)."""
    problem = output_file_problem(path)
    if problem is not None:
        raise ControllerFileError(problem)
    Path(path).write_text(controller_text(params, plant, metadata, path))


# ------------------------------------------------------------------------------------------------------ reading

def _get(mapping: dict, key: str, where: str, types, path):
    if not isinstance(mapping, dict) or key not in mapping:
        raise ControllerFileError(f'{path}: {where}.{key} is missing')
    value = mapping[key]
    if types is float:
        ok = isinstance(value, float)
    elif types is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, types)
    if not ok:
        raise ControllerFileError(f'{path}: {where}.{key} = {value!r} has the wrong type '
                                  f'(expected {getattr(types, "__name__", types)})')
    if isinstance(value, float) and not math.isfinite(value):
        raise ControllerFileError(f'{path}: {where}.{key} = {value} is not finite')
    return value


def _read_array(entry, where: str, expected_shape: tuple, path) -> np.ndarray:
    if not isinstance(entry, dict):
        raise ControllerFileError(f'{path}: {where} must be a mapping with shape and values, got {entry!r}')
    allowed = {'shape', 'values'} | {k for k in entry if k.startswith('values_')}
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise ControllerFileError(f'{path}: {where} has unknown key(s) {unknown}')
    if expected_shape == ():
        if 'shape' in entry:
            raise ControllerFileError(f'{path}: {where}.shape: a scalar weight has no shape (expected none)')
        shape = ()
    else:
        shape = _get(entry, 'shape', where, list, path)
        if not all(isinstance(d, int) and not isinstance(d, bool) for d in shape):
            raise ControllerFileError(f'{path}: {where}.shape = {shape!r} must be a list of integers')
        if tuple(shape) != tuple(expected_shape):
            raise ControllerFileError(f'{path}: {where}.shape = {shape} but the config needs {list(expected_shape)}')
    if 'values' in entry:
        chunks = ['values']
        if any(k.startswith('values_') for k in entry):
            raise ControllerFileError(f'{path}: {where} has both values and values_<i>')
    else:
        chunks = [f'values_{i}' for i in range(sum(1 for k in entry if k.startswith('values_')))]
        if not chunks:
            raise ControllerFileError(f'{path}: {where}.values is missing')
    values = []
    for chunk in chunks:
        part = _get(entry, chunk, where, list, path)
        for i, v in enumerate(part):
            if not isinstance(v, float):
                raise ControllerFileError(f'{path}: {where}.{chunk}[{i}] = {v!r} must be a double (written with a '
                                          'decimal point)')
            if not math.isfinite(v):
                raise ControllerFileError(f'{path}: {where}.{chunk}[{i}] = {v} is not finite')
        values.extend(part)
    size = int(np.prod(expected_shape, dtype=int))
    if len(values) != size:
        raise ControllerFileError(f'{path}: {where}: {len(values)} values for shape {list(expected_shape)} '
                                  f'({size} expected)')
    return np.asarray(values, dtype=np.float64).reshape(expected_shape)


def _read_weights(node, template, where: str, path):
    if isinstance(template, dict):
        if not isinstance(node, dict):
            raise ControllerFileError(f'{path}: {where} must be a mapping, got {node!r}')
        unknown = sorted(set(node) - set(template))
        if unknown:
            raise ControllerFileError(f'{path}: {where} has unknown weight(s) {unknown}')
        out = {}
        for key in template:
            if key not in node:
                raise ControllerFileError(f'{path}: {where}.{key} is missing')
            out[key] = _read_weights(node[key], template[key], f'{where}.{key}', path)
        return out
    return _read_array(node, where, tuple(template.shape), path)


def _stored_certificate_check(section: dict, params, path):
    cert_section = section.get('certificate')
    if params.kind not in controllers.certificate_module.CERTIFIED_FAMILIES:
        if cert_section is not None:
            raise ControllerFileError(f'{path}: controller.certificate: a {params.kind} controller has no certificate')
        return None
    if cert_section is None:
        raise ControllerFileError(f'{path}: controller.certificate is missing')
    where = 'controller.certificate'
    stored = {name: _get(cert_section, name, where, float, path) for name in ('eta', 'gamma', 'mu_hi', 'margin')}
    holds = _get(cert_section, 'holds', where, bool, path)
    if stored['eta'] <= 0:
        raise ControllerFileError(f'{path}: {where}.eta = {stored["eta"]} must be positive')
    cert = certificate_for_constant(params, stored['eta'])
    for name, value in stored.items():
        actual = getattr(cert, name)
        if not abs(actual - value) <= CERTIFICATE_TOLERANCE * max(1.0, abs(actual)):
            raise ControllerFileError(f'{path}: {where}.{name} = {value!r} but the weights give {actual!r}')
    if holds != cert.holds:
        raise ControllerFileError(f'{path}: {where}.holds = {holds} but the weights give {cert.holds}')
    return cert


def controller_section(path, data: bytes | None = None) -> dict:
    """The `controller` mapping that the node ninode_controller gets from a parameter file, read as rcl reads it
    (plant_sim.parameter_file: rcl's parser, rclpy's precedence, size and structure limits); `data`: the file's bytes
    when the caller has read them. ControllerFileError if the file cannot be read that way or has no controller
    section."""
    try:
        parameters = nested(read_parameters(path, '/' + NODE_NAME, data=data))
    except ParameterFileError as e:
        raise ControllerFileError(str(e)) from None
    return _get(parameters, 'controller', f'{NODE_NAME}.ros__parameters', dict, path)


def load_controller(path, plant: PlantDescription | None = None):
    """Read a controller file: returns (params, metadata), metadata = {'content_hash', 'certificate' (Certificate or
    None), 'plant_eta', 'plant_hash', 'plant_stiffness' (n x n array; None when saved without a plant or before the
    file format recorded it), 'extra' (the caller's metadata), 'file_sha256' (of the bytes parsed: the file is read
    once, so this hash and the params are of the same bytes even if the file changes meanwhile)}.

    Refuses (ControllerFileError naming the key) a missing or mistyped key, a weight of the wrong shape, with NaN/inf or
    beyond what floating point computes the network with (certificate.unusable_weight),
    a content hash or stored certificate that does not match the weights, and, when `plant` is given, a controller for
    another n or whose certificate does not hold against the plant. RuntimeError when JAX is not in float64
    (jax_config.configure_jax), where the weights would round.
    """
    require_float64(f'load_controller({path})')
    try:
        data = read_file_bytes(path, MAX_FILE_BYTES)
    except ParameterFileError as e:
        raise ControllerFileError(str(e)) from None
    section = controller_section(path, data)
    version = _get(section, 'format_version', 'controller', int, path)
    if version not in FAMILY_KEY:
        raise ControllerFileError(f'{path}: controller.format_version = {version}, this reader knows '
                                  f'{sorted(FAMILY_KEY)}')
    family_key = FAMILY_KEY[version]
    kind = _get(section, family_key, 'controller', str, path)
    if kind not in controllers.KINDS:
        raise ControllerFileError(f'{path}: controller.{family_key} = {kind!r}; known: {list(controllers.KINDS)}')
    try:
        config = controllers.make_config(kind, _get(section, 'config', 'controller', dict, path), strict=True)
    except ValueError as e:
        raise ControllerFileError(f'{path}: controller.{e}') from None
    family = controllers.FAMILIES[kind]
    template = jax.eval_shape(lambda: family.init(jax.random.PRNGKey(0), config))
    weights = _read_weights(_get(section, 'weights', 'controller', dict, path), template, 'controller.weights', path)
    params = controllers.ControllerParams(kind, config, jax.tree_util.tree_map(jax.numpy.asarray, weights))
    if (bad := unusable_weight(params)) is not None:
        raise ControllerFileError(f'{path}: controller.weights: {bad}')
    stored_hash = _get(section, 'content_hash', 'controller', str, path)
    actual_hash = content_hash(params)
    if stored_hash != actual_hash:
        raise ControllerFileError(f'{path}: controller.content_hash = {stored_hash} but the kind, config and weights '
                                  f'hash to {actual_hash} (the file was changed after it was written)')
    cert = _stored_certificate_check(section, params, path)
    plant_section = section.get('plant')
    plant_eta_stored = plant_hash = plant_stiffness_stored = None
    if plant_section is not None:
        plant_eta_stored = _get(plant_section, 'eta', 'controller.plant', float, path)
        plant_hash = _get(plant_section, 'content_hash', 'controller.plant', str, path)
        plant_n = _get(plant_section, 'n', 'controller.plant', int, path)
        if plant_n != config.n:
            raise ControllerFileError(f'{path}: controller.plant.n = {plant_n} but controller.config.n = {config.n}')
        if 'stiffness' in plant_section:
            entries = _get(plant_section, 'stiffness', 'controller.plant', list, path)
            if not all(isinstance(v, float) for v in entries):
                raise ControllerFileError(f'{path}: controller.plant.stiffness must be a list of doubles')
            try:
                plant_stiffness_stored = ninode.check_stiffness(entries, plant_n, 'controller.plant.stiffness')
            except ValueError as e:
                raise ControllerFileError(f'{path}: {e}') from None
    extra = section.get('metadata', {})
    if not isinstance(extra, dict):
        raise ControllerFileError(f'{path}: controller.metadata must be a mapping')
    if plant is not None:
        if plant.n != config.n:
            raise ControllerFileError(f'{path}: controller.config.n = {config.n} but the plant has {plant.n} masses')
        if kind in controllers.certificate_module.CERTIFIED_FAMILIES:
            try:
                cert = check_certificate(params, plant_eta(plant), plant_stiffness(plant))
            except CertificateError as e:
                raise ControllerFileError(f'{path}: certificate against the plant (hash {plant.content_hash()[:12]}) '
                                          f'fails: {e}') from None
    metadata = {'content_hash': actual_hash, 'certificate': cert, 'plant_eta': plant_eta_stored,
                'plant_hash': plant_hash, 'plant_stiffness': plant_stiffness_stored, 'extra': extra,
                'section': section, 'file_sha256': hashlib.sha256(data).hexdigest()}
    return params, metadata
