"""Controller parameter files: exact round trip, ROS-compatible values, content hash, and refusal of corrupted files
with the offending key named."""
import dataclasses
import json
import math
import subprocess
import sys

import jax
import numpy as np
import pytest
import yaml

from ninode_ros.files.controller_file import (
    CHUNK,
    NODE_NAME,
    ControllerFileError,
    content_hash,
    load_controller,
    save_controller,
)
from ninode_ros.model import controllers
from plant_sim.chain import load_chain

from support import CHAIN, ETA, REPO, SMALL, leaves_equal, randomized, run_cli, with_weight

CONFIGS = {'ninode': SMALL, 'linear_ni': {}, 'ppf': {}, 'lstm': {'hidden': 8}}


def random_controller(kind, seed=0, **config):
    params = controllers.init_controller(kind, {'n': 3, **CONFIGS[kind], **config}, seed, ETA)
    return controllers.ControllerParams(kind, params.config, randomized(params.weights, seed, 0.3))


def section(doc):
    return doc[NODE_NAME]['ros__parameters']['controller']


@pytest.mark.parametrize('kind', controllers.KINDS)
def test_round_trip_is_exact(kind, tmp_path):
    params = random_controller(kind, 1)
    path = tmp_path / 'controller.yaml'
    save_controller(path, params, plant=CHAIN, metadata={'note': 'trained 1.0e3 steps', 'losses': [1.5, 0.25],
                                                         'epochs': 3, 'ok': True})
    loaded, metadata = load_controller(path, plant=CHAIN)
    assert loaded.kind == kind and loaded.config == params.config
    assert jax.tree_util.tree_structure(loaded.weights) == jax.tree_util.tree_structure(params.weights)
    assert leaves_equal(loaded.weights, params.weights)
    assert metadata['content_hash'] == content_hash(params)
    assert metadata['plant_hash'] == CHAIN.content_hash() and metadata['plant_eta'] == ETA
    assert metadata['extra'] == {'note': 'trained 1.0e3 steps', 'losses': [1.5, 0.25], 'epochs': 3, 'ok': True}
    assert metadata['certificate'] == controllers.certificate(params, ETA)
    # writing the loaded controller gives the same file
    again = tmp_path / 'again.yaml'
    save_controller(again, loaded, plant=CHAIN, metadata=metadata['extra'])
    assert again.read_text() == path.read_text()


def test_substeps_travel_in_the_file_and_committed_files_keep_their_hash(tmp_path):
    """A NINODE with substeps = 3 comes back with 3 (and another hash than at 1); a committed file, written before
    the field existed, has no substeps key, loads with 1 and still matches the content hash it stores."""
    params = random_controller('ninode', 2, substeps=3)
    save_controller(tmp_path / 'c.yaml', params, plant=CHAIN)
    loaded, metadata = load_controller(tmp_path / 'c.yaml', plant=CHAIN)
    assert loaded.config.substeps == 3 and metadata['content_hash'] == content_hash(params)
    assert content_hash(params) != content_hash(random_controller('ninode', 2))
    committed = REPO / 'params' / 'ninode_scaled_3mass_r1.yaml'
    assert 'substeps' not in committed.read_text()
    loaded, metadata = load_controller(committed)
    assert loaded.config.substeps == 1 and metadata['content_hash'] == content_hash(loaded)


def test_values_are_ros_parameter_types(tmp_path):
    """Doubles with a decimal point, integer shapes, quoted hashes, no nulls, no empty or over-long arrays."""
    path = tmp_path / 'c.yaml'
    save_controller(path, random_controller('ninode', widths=(16, 16), jr_hidden=(32, 32)), plant=CHAIN)
    doc = yaml.safe_load(path.read_text())

    def walk(node, name):
        if isinstance(node, dict):
            for key, value in node.items():
                assert isinstance(key, str) and key.replace('_', 'a').isalnum(), f'{name}.{key}'
                walk(value, f'{name}.{key}')
        elif isinstance(node, list):
            assert 0 < len(node) <= CHUNK and len({type(v) for v in node}) == 1, name
            if name.endswith('shape'):
                assert all(isinstance(v, int) for v in node)
            if '.weights.' in name and 'values' in name:
                assert all(isinstance(v, float) for v in node)
        else:
            assert node is not None and isinstance(node, (bool, int, float, str)), name

    walk(doc, 'root')
    assert isinstance(section(doc)['config']['rho'], float) and isinstance(section(doc)['config']['m'], int)
    assert isinstance(section(doc)['config']['gamma0'], float)   # 1.0, not 1
    assert "content_hash: '" in path.read_text()


def test_long_arrays_are_chunked(tmp_path):
    params = random_controller('lstm', hidden=64)   # recurrent weight 256 x 64 = 16384 values
    path = tmp_path / 'lstm.yaml'
    save_controller(path, params)
    entry = section(yaml.safe_load(path.read_text()))['weights']['recurrent_weight']
    assert set(entry) == {'shape', 'values_0', 'values_1'}
    assert leaves_equal(load_controller(path)[0].weights, params.weights)


def test_rcl_parses_the_file(tmp_path, ros_env):
    """The ROS node reads the same file with --params-file: rcl's parser must accept it, with the same types."""
    path = tmp_path / 'c.yaml'
    params = random_controller('ninode')
    save_controller(path, params, plant=CHAIN)
    script = f'''
import json, rclpy
from rclpy.node import Node
rclpy.init(args=['--ros-args', '--params-file', {str(path)!r}])
node = Node({NODE_NAME!r}, automatically_declare_parameters_from_overrides=True)
p = node.get_parameters_by_prefix('controller')
print(json.dumps({{k: [type(v.value).__name__, str(v.value)[:40]] for k, v in p.items()}}))
node.destroy_node()
rclpy.shutdown()
'''
    result = subprocess.run([sys.executable, '-c', script], env=ros_env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    parameters = json.loads(result.stdout.strip().splitlines()[-1])
    assert parameters['type'] == ['str', 'ninode']
    assert parameters['content_hash'][1] == content_hash(params)[:40]
    assert parameters['config.rho'][0] == 'float' and parameters['config.m'][0] == 'int'
    assert parameters['certificate.holds'] == ['bool', 'True']
    assert parameters['weights.log_scale.values'][0] in ('list', 'array')
    assert parameters['weights.g.orthogonal_0.weight.shape'][0] in ('list', 'array')


@pytest.fixture
def saved(tmp_path):
    path = tmp_path / 'controller.yaml'
    save_controller(path, random_controller('ninode', 2), plant=CHAIN)
    return path


def corrupt(path, edit):
    doc = yaml.safe_load(path.read_text())
    edit(section(doc))
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def refused(path, match, plant=None):
    with pytest.raises(ControllerFileError, match=match):
        load_controller(path, plant=plant)


def test_missing_keys_are_refused(saved):
    corrupt(saved, lambda s: s['weights']['g']['monlip_0']['q'].pop('scale'))
    refused(saved, r'controller\.weights\.g\.monlip_0\.q\.scale is missing')


def test_missing_config_field_is_refused(saved):
    corrupt(saved, lambda s: s['config'].pop('tau_g'))
    refused(saved, r"controller\.ninode config: missing field\(s\) \['tau_g'\]")


def test_wrong_shape_is_refused(saved):
    def edit(s):
        s['weights']['jr']['layer_0']['weight']['shape'] = [4, 12]
    corrupt(saved, edit)
    refused(saved, r'controller\.weights\.jr\.layer_0\.weight\.shape = \[4, 12\] but the config needs \[8, 6\]')


def test_wrong_number_of_values_is_refused(saved):
    corrupt(saved, lambda s: s['weights']['g']['orthogonal_0']['bias']['values'].pop())
    refused(saved, r'controller\.weights\.g\.orthogonal_0\.bias: 5 values for shape \[6\]')


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused(saved, bad):
    def edit(s):
        s['weights']['c']['monlip_0']['bias']['values'][1] = bad
    corrupt(saved, edit)
    refused(saved, r'controller\.weights\.c\.monlip_0\.bias\.values\[1\] = .* is not finite')


@pytest.mark.parametrize('key,value,match', [
    ('values', 3, r'values\[0\] = 3 must be a double'),
    ('values', 'x', r'values\[0\] = .x. must be a double'),
])
def test_wrong_value_types_are_refused(saved, key, value, match):
    def edit(s):
        s['weights']['log_scale'][key] = [value]
    corrupt(saved, edit)
    refused(saved, r'controller\.weights\.log_scale\.' + match)


@pytest.mark.parametrize('field,value,match', [
    ('rho', 1, r'rho: expected a floating-point number'),
    ('m', 6.0, r'config\.m: expected an integer'),
    ('widths', 8, r'config\.widths: expected a list'),
    ('activation', 'relu', r'not allowed'),
    ('rho', 1.5, r'rho = 1\.5 must be in \(0, 1\)'),
])
def test_bad_config_values_are_refused(saved, field, value, match):
    def edit(s):
        s['config'][field] = value
    corrupt(saved, edit)
    refused(saved, match)


def test_changed_weights_fail_the_content_hash(saved):
    def edit(s):
        s['weights']['jr']['layer_1']['bias']['values'][0] += 1e-12
    corrupt(saved, edit)
    refused(saved, r'controller\.content_hash = .* \(the file was changed after it was written\)')


@pytest.mark.parametrize('path, value', [(('c', 'monlip_0', 'bias'), 1e300), (('log_scale',), 700.0)])
def test_a_file_with_absurd_weights_is_refused_even_with_a_matching_hash(tmp_path, path, value):
    """An attacker can recompute the content hash; the weights themselves must be usable (certificate.unusable_weight):
    refused at load, so by certify, the nodes, training and replay alike, in one line naming the weight."""
    params = controllers.init_controller('ninode', {'n': 3, **SMALL}, 0, ETA)
    saved = tmp_path / 'absurd.yaml'
    save_controller(saved, with_weight(params, path, value), plant=CHAIN)
    refused(saved, path[-1] + r"'\]" + ' has an entry of magnitude')
    result = run_cli('certify', saved, '--plant', REPO / 'params' / 'plant_3mass.yaml')
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert 'magnitude' in result.stderr


def test_tampered_certificate_is_refused(saved):
    def edit(s):
        s['certificate']['margin'] = 0.5
    corrupt(saved, edit)
    refused(saved, r'controller\.certificate\.margin = 0\.5 but the weights give 0\.0999')


def test_unknown_type_and_version_are_refused(saved, tmp_path):
    corrupt(saved, lambda s: s.update(type='pid'))
    refused(saved, r"controller\.type = 'pid'")
    other = tmp_path / 'v.yaml'
    save_controller(other, random_controller('ppf'))
    corrupt(other, lambda s: s.update(format_version=7))
    refused(other, r'controller\.format_version = 7')


def test_a_format_1_file_names_the_family_kind_and_still_loads(saved):
    params, metadata = load_controller(saved)
    def to_format_1(s):
        s['format_version'] = 1
        s['kind'] = s.pop('type')
    corrupt(saved, to_format_1)
    old, old_metadata = load_controller(saved)
    assert old.kind == params.kind and old_metadata['content_hash'] == metadata['content_hash']
    corrupt(saved, lambda s: s.update(format_version=2))     # format 2 with the old name: refused, named
    refused(saved, r'controller\.type is missing')


def test_not_a_controller_file_is_refused(tmp_path, plant_params):
    refused(plant_params, r'no parameters for node /ninode_controller')
    garbage = tmp_path / 'bad.yaml'
    garbage.write_text('ninode_controller: [1, 2\n')
    refused(garbage, 'malformed YAML')
    refused(tmp_path / 'missing.yaml', 'cannot read')


def test_certificate_violated_against_a_plant_is_refused(saved, plant_params):
    assert load_controller(saved, plant=load_chain(plant_params))[1]['certificate'].holds
    soft = dataclasses.replace(CHAIN, k_linear=(5.0, 10.0, 20.0))   # eta 1.30 < 0.81 * 2.58
    refused(saved, r'certificate against the plant .* fails: certificate violated.*margin = -0\.2', plant=soft)
    four_masses = dataclasses.replace(CHAIN, masses=(0.02,) * 4, k_linear=(1.0,) * 4, k_cubic=(0.0,) * 4,
                                      damping=(0.0,) * 4, initial_positions=(0.0,) * 4, initial_velocities=(0.0,) * 4)
    refused(saved, r'controller\.config\.n = 3 but the plant has 4 masses', plant=four_masses)


def test_saving_refuses_non_finite_weights(tmp_path):
    params = random_controller('ppf')
    params.weights['log_omega'] = params.weights['log_omega'].at[0].set(np.nan)
    with pytest.raises(ControllerFileError, match='weight log_omega: is not finite'):
        save_controller(tmp_path / 'x.yaml', params)
    with pytest.raises(ControllerFileError, match='metadata.note'):
        save_controller(tmp_path / 'y.yaml', random_controller('ppf'), metadata={'note': None})


def test_loading_a_controller_with_jax_in_float32_says_so_instead_of_a_hash_mismatch():
    """Without configure_jax() the weights would round to float32 and the content hash would not match: the error
    must name the cause (it used to say the file was changed after it was written)."""
    script = ('from ninode_ros.files.controller_file import load_controller\n'
              "load_controller('params/ninode_3mass_r1.yaml')\n")
    result = subprocess.run([sys.executable, '-c', script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith('RuntimeError: load_controller(params/ninode_3mass_r1.yaml): JAX is in float32'), last
    assert 'content_hash' not in result.stderr


def test_the_file_is_read_once_so_its_hash_and_weights_are_of_one_text(tmp_path, monkeypatch):
    """load_controller parses the bytes it read and hashes those (metadata 'file_sha256'): a file replaced by another
    controller right after the read gives the first file's weights and the first file's sha256, never the weights of
    one file with the hash of the other (what an old recording's file-sha256 check compares)."""
    import hashlib

    from ninode_ros.files import controller_file
    first, second = tmp_path / 'first.yaml', tmp_path / 'second.yaml'
    save_controller(first, random_controller('linear_ni', seed=1))
    save_controller(second, random_controller('linear_ni', seed=2))
    first_bytes, second_bytes = first.read_bytes(), second.read_bytes()
    real_read = controller_file.read_file_bytes

    def read_then_replace(path, limit):
        data = real_read(path, limit)
        first.write_bytes(second_bytes)          # the file changes as soon as it has been read
        return data

    monkeypatch.setattr(controller_file, 'read_file_bytes', read_then_replace)
    params, info = load_controller(first)
    assert first.read_bytes() == second_bytes
    assert info['file_sha256'] == hashlib.sha256(first_bytes).hexdigest()
    assert info['content_hash'] == content_hash(random_controller('linear_ni', seed=1))
    assert leaves_equal(params.weights, random_controller('linear_ni', seed=1).weights)
