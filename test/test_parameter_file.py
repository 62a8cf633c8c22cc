"""One reading of a parameter file: plant_sim.parameter_file gives exactly what a real rclpy node gets.

The reference is a real rclpy Node started with `--ros-args --params-file F` (in a subprocess on a private domain):
its parameter overrides are what the plant and controller nodes act on. Compared on every committed file in
params/ and on generated adversarial files (wildcards before and after the node entry, several entries for one
node, namespaced names, nested namespaces, duplicate keys, YAML forms PyYAML and rcl read differently).
"""
import json
import math
import os
import random
import subprocess
import sys
import textwrap

import pytest

from plant_sim.chain import ChainDescriptionError, load_chain
from plant_sim.parameter_file import (
    MAX_SEQUENCE_LENGTH,
    ParameterFileError,
    load_plain_yaml,
    node_entry_applies,
    output_file_problem,
    output_folder_problem,
    read_parameters,
)

from support import PARAMS, PLANT

RCLPY_READER = textwrap.dedent('''
    import json, sys
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    out = []
    for path, name, namespace in json.loads(sys.argv[1]):
        context = Context()
        try:
            rclpy.init(context=context, args=['--ros-args', '--params-file', path])
        except Exception as e:
            out.append({'error': type(e).__name__})
            continue
        try:
            node = Node(name, namespace=namespace, context=context, start_parameter_services=False,
                        enable_rosout=False)
            values = {k: (list(p.value) if isinstance(p.value, (list, tuple)) or hasattr(p.value, 'tolist')
                          else p.value) for k, p in node._parameter_overrides.items()}
            node.destroy_node()
            out.append({'values': values})
        except Exception as e:
            out.append({'error': type(e).__name__})
        finally:
            rclpy.shutdown(context=context)
    print(json.dumps(out))
''')


def rclpy_readings(cases, env):
    """What a real rclpy node of each (path, name, namespace) gets from its --params-file."""
    result = subprocess.run([sys.executable, '-c', RCLPY_READER, json.dumps(cases)], env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def our_reading(path, name, namespace):
    fqn = (namespace.rstrip('/') if namespace != '/' else '') + '/' + name
    try:
        return {'values': read_parameters(path, fqn)}
    except ParameterFileError:
        return None


ENTRY_NAMES = ['/**', 'plant', '/plant', '/**/plant', '/*', '/robot/plant', '/*/plant', 'ninode_controller',
               '/robot/*', 'other']


def adversarial_file(rng: random.Random, index: int) -> str:
    """A params file of 1-5 entries in random order, each setting the same parameters to values that say which
    entry they came from, plus YAML forms PyYAML and rcl read differently."""
    entries = [rng.choice(ENTRY_NAMES) for _ in range(rng.randint(1, 5))]
    lines = [f'# adversarial file {index}']
    for position, entry in enumerate(entries):
        k = [0.25 * (position + 1), 1.0 + position, 2.0]
        body = ['    chain:', f'      k_linear: {k}', f'      from_entry_{position}: {position}',
                f'    shared: {float(position)}']
        if rng.random() < 0.3:
            body.append(rng.choice(['    odd: 1e3', '    odd: yes', '    odd: 010', "    odd: '1.0'", '    odd: .inf',
                                    '    odd: [1, 2]', '    odd: 0x1F', '    odd: ~']))
        if entry == '/robot/plant' and rng.random() < 0.5:     # the nested-namespace spelling of the same node
            lines += ['robot:', '  plant:', '    ros__parameters:'] + ['  ' + b for b in body]
        else:
            lines += [f'{entry}:', '  ros__parameters:'] + body
    return '\n'.join(lines) + '\n'


def test_reading_equals_rclpy_on_committed_and_adversarial_files(tmp_path, ros_env):
    cases = []
    for path in sorted(PARAMS.glob('*.yaml')):
        cases += [(str(path), 'plant', '/'), (str(path), 'ninode_controller', '/')]
    rng = random.Random(20261215)
    for i in range(60):
        path = tmp_path / f'adversarial_{i}.yaml'
        path.write_text(adversarial_file(rng, i))
        for name, namespace in (('plant', '/'), ('plant', '/robot'), ('ninode_controller', '/')):
            cases.append((str(path), name, namespace))
    reference = rclpy_readings(cases, ros_env)
    compared = with_values = 0
    for case, expected in zip(cases, reference):
        ours = our_reading(*case)
        if 'error' in expected:          # rclpy refused the file: so must we
            assert ours is None, (case, expected)
            continue
        if ours is None:                 # we refuse only where the node would get nothing or the file is unsafe
            assert expected['values'] == {}, (case, expected)
            continue
        assert ours['values'] == expected['values'], (case, open(case[0]).read())
        compared += 1
        with_values += bool(expected['values'])
    assert compared >= 100 and with_values >= 80, (compared, with_values)


def test_the_bypass_file_is_read_as_the_plant_node_reads_it(tmp_path):
    """The appended `/**` entry comes after `plant`: rcl applies it last, so the chain is the soft one."""
    path = tmp_path / 'bypass.yaml'
    path.write_text(PLANT.read_text()
                    + '/**:\n  ros__parameters:\n    chain:\n      k_linear: [0.75, 0.5, 1.0]\n')
    assert load_chain(path).k_linear == (0.75, 0.5, 1.0)


@pytest.mark.parametrize('entry, fqn, applies', [
    ('/**', '/plant', True), ('/**', '/a/b/plant', True), ('plant', '/plant', True), ('/plant', '/plant', True),
    ('/**/plant', '/plant', True), ('/**/plant', '/x/y/plant', True), ('/*', '/plant', True),
    ('/*', '/robot/plant', False), ('/*/plant', '/robot/plant', True), ('/*/plant', '/plant', False),
    ('robot/plant', '/robot/plant', True), ('plant', '/robot/plant', False), ('plantx', '/plant', False),
])
def test_entry_matching_rule(entry, fqn, applies):
    assert node_entry_applies(entry, fqn) is applies


@pytest.mark.parametrize('text, message', [
    ('plant:\n  ros__parameters:\n    a: &x [1.0]\n    b: *x\n', 'aliases'),
    ('a: &a [1.0, 1.0]\nb: &b [*a, *a]\nplant:\n  ros__parameters:\n    c: *b\n', 'aliases'),
    ('plant:\n  ros__parameters:\n' + ''.join('  ' * (i + 2) + f'k{i}:\n' for i in range(100)) + '  ' * 102
     + 'v: 1.0\n', 'nested deeper'),
    ('plant:\n  ros__parameters:\n    a: ' + '[' * 5000 + ']' * 5000 + '\n', 'malformed YAML'),
    ('plant:\n  ros__parameters:\n    a: [' + ', '.join(['1.5'] * (MAX_SEQUENCE_LENGTH + 1)) + ']\n', 'list longer'),
    ('plant:\n  ros__parameters:\n    a: [1, 2.5]\n', 'rcl cannot parse'),
    ('plant: [unclosed\n', 'malformed YAML'),
    ('"pl.nt":\n  ros__parameters:\n    a: 1.0\n', 'node name'),
])
def test_unsafe_or_malformed_files_are_refused_fast(tmp_path, text, message):
    path = tmp_path / 'bad.yaml'
    path.write_text(text)
    with pytest.raises(ParameterFileError, match=message):
        read_parameters(path, '/plant')


def test_binary_huge_and_special_files_are_refused(tmp_path):
    binary = tmp_path / 'binary.yaml'
    binary.write_bytes(b'plant:\n  ros__parameters:\n    a: "\xff\xfe"\n')
    nul = tmp_path / 'nul.yaml'
    nul.write_bytes(b'plant:\n  ros__parameters:\n    a: 1.0\n\0')
    huge = tmp_path / 'huge.yaml'
    huge.write_text(PLANT.read_text() + '#' + 'x' * (2 << 20) + '\n')
    for path, message in ((binary, 'not UTF-8'), (nul, 'NUL byte'), ('/dev/zero', 'not a regular file'),
                          (tmp_path, 'not a regular file'), (tmp_path / 'missing.yaml', 'cannot read')):
        with pytest.raises(ParameterFileError, match=message):
            read_parameters(path, '/plant')
    with pytest.raises(ChainDescriptionError, match='bytes, more than'):   # a plant file is copied into recordings
        load_chain(huge)


@pytest.mark.parametrize('value, message', [
    ('[1, 2, 3]', 'expected a double'), ("['0.02', '0.01', '0.03']", 'expected a double'),
    ('[true, false, true]', 'expected a double'), ('{a: 1.0}', 'expected a list'), ('1e3', 'expected a list'),
    ('[1e308, 0.01, 0.03]', 'out of range'), ('[1e-300, 0.01, 0.03]', 'out of range'),
    ('[.inf, 0.01, 0.03]', 'not finite'), ('[.nan, 0.01, 0.03]', 'not finite'),
])
def test_coerced_or_absurd_chain_values_are_refused(tmp_path, value, message):
    text = PLANT.read_text().replace('masses: [0.02, 0.01, 0.03]', f'masses: {value}')
    path = tmp_path / 'plant.yaml'
    path.write_text(text)
    with pytest.raises(ChainDescriptionError, match=message):
        load_chain(path)


@pytest.mark.parametrize('text, value', [
    ('12', 12), ('-3', -3), ('0', 0), ('1.5', 1.5), ('1e-2', 0.01), ('1e3', 1000.0), ('.5', 0.5), ('-.inf', -math.inf),
    ('true', True), ('False', False), ('~', None), ('abc', 'abc'),
    # YAML 1.1's other readings stay strings: a typed field refuses them by name instead of reading another number
    ('0x10', '0x10'), ('010', '010'), ('0o17', '0o17'), ('1_000', '1_000'), ('1:30', '1:30'), ('yes', 'yes'),
    ('off', 'off'), ('2001-01-01', '2001-01-01'),
])
def test_a_file_only_this_project_reads_has_one_plain_reading_of_each_scalar(text, value):
    assert load_plain_yaml(f'key: {text}\n'.encode(), 'f.yaml') == {'key': value}


@pytest.mark.parametrize('text, message', [
    ('training:\n  steps: 2\n  steps: 50000\n', "f.yaml: line 3: duplicate key 'steps'"),
    ('training:\n  <<: {horizon: 77}\n', r'f.yaml: line 2: merge keys \(<<\)'),
    ('training:\n  ? [a, b]\n  : 1\n', 'f.yaml: line 2: a key must be a plain scalar'),
    ('a: [1,\n', 'f.yaml: malformed YAML'),
    (b'a: \xff\n', 'invalid leading UTF-8'),
])
def test_duplicate_merge_and_unusable_keys_are_refused_on_one_line(text, message):
    with pytest.raises(ParameterFileError, match=message) as refused:
        load_plain_yaml(text if isinstance(text, bytes) else text.encode(), 'f.yaml')
    assert '\n' not in str(refused.value)


def test_an_output_path_that_cannot_be_written_is_named_before_any_work(tmp_path):
    fifo = tmp_path / 'fifo'
    os.mkfifo(fifo)
    (tmp_path / 'file.yaml').write_text('old')
    assert 'a FIFO' in output_file_problem(fifo)                       # opening it would block
    assert 'a folder' in output_file_problem(tmp_path)
    assert 'does not exist' in output_file_problem(tmp_path / 'missing' / 'x.yaml')
    assert output_file_problem(tmp_path / 'file.yaml') is None and output_file_problem(tmp_path / 'new.yaml') is None


def test_an_output_folder_that_cannot_be_written_is_named_before_any_work(tmp_path):
    (tmp_path / 'file').write_text('old')
    locked = tmp_path / 'locked'
    locked.mkdir(mode=0o500)
    assert 'exists and is not a folder' in output_folder_problem(tmp_path / 'file')
    assert 'is not a folder' in output_folder_problem(tmp_path / 'file' / 'below')     # cannot be made
    assert output_folder_problem(tmp_path) is None and output_folder_problem(tmp_path / 'new' / 'deeper') is None
    if os.geteuid() != 0:                                                                # root may write anywhere
        assert 'not writable' in output_folder_problem(locked / 'new')
