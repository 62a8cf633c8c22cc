"""Every node's parameters come from one table: `ros2 param describe` shows a description for each, every one is
read-only (they act at start), use_sim_time included; the module docstrings name every row of the table; the
controller's controller_file shows the file that runs when it came by --params-file; unknown parameters of the
recorder are refused in one line (exit 2) like the other nodes'.
"""
import re
import subprocess
import sys

import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters

from ninode_ros.ros import controller_node, recorder_node
from ninode_ros.ros.env import Participant, node_executable, stop_process
from plant_sim import plant_node

TABLES = [(plant_node, plant_node.PLANT_PARAMETERS), (controller_node, controller_node.CONTROLLER_PARAMETERS),
          (recorder_node, recorder_node.RECORDER_PARAMETERS)]


@pytest.mark.parametrize('module, table', TABLES, ids=lambda x: getattr(x, '__name__', ''))
def test_docstring_names_every_parameter_of_the_table(module, table):
    doc = module.__doc__
    for spec in table:
        listed = rf'(?m)^\s+(?:[\w.]+,\s)*{re.escape(spec.name)}[\s,]'     # '  name  text' or '  a, name  text'
        pattern = re.escape(spec.name) if spec.name.startswith(('chain.', 'model.')) else listed
        assert re.search(pattern, doc), f'{module.__name__}: {spec.name} missing from the docstring table'
        assert spec.description and spec.read_only, spec


def node_commands(ros_env, tmp_path, plant_params, controller_file):
    return {
        'plant': [str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file', str(plant_params),
                  '-p', 'start_paused:=true'],
        'ninode_controller': [str(node_executable('controller', env=ros_env)), '--ros-args', '--params-file',
                              str(controller_file), '-p', f'plant_params_file:={plant_params}'],
        'recorder': [str(node_executable('recorder', env=ros_env)), '--ros-args',
                     '-p', f'output:={tmp_path / "params.mcap"}'],
    }


def test_every_parameter_is_described_and_read_only(ros_env, tmp_path, plant_params, controller_file):
    commands = node_commands(ros_env, tmp_path, plant_params, controller_file)
    procs = {name: subprocess.Popen(cmd, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name, cmd in commands.items()}
    try:
        with Participant('probe', ros_env) as probe:
            for name in commands:
                listed = probe.call(ListParameters, f'/{name}/list_parameters', ListParameters.Request(),
                                    timeout=240).result.names
                assert 'use_sim_time' in listed
                described = probe.call(DescribeParameters, f'/{name}/describe_parameters',
                                       DescribeParameters.Request(names=listed), timeout=30).descriptors
                assert len(described) == len(listed)
                for descriptor in described:
                    assert descriptor.description, f'{name}: {descriptor.name} has no description'
                    assert descriptor.read_only, f'{name}: {descriptor.name} is not read-only'
                refused = probe.call(SetParameters, f'/{name}/set_parameters', SetParameters.Request(parameters=[
                    Parameter(name='use_sim_time', value=ParameterValue(type=ParameterType.PARAMETER_BOOL,
                                                                        bool_value=True))]), timeout=30)
                assert not refused.results[0].successful, name
            shown = probe.call(GetParameters, '/ninode_controller/get_parameters',
                               GetParameters.Request(names=['controller_file', 'use_sim_time']), timeout=30).values
            assert shown[0].string_value == str(controller_file)
            assert shown[1].bool_value is False
    finally:
        codes = {name: stop_process(proc) for name, proc in procs.items()}
    for name, proc in procs.items():
        out = proc.stdout.read()
        assert codes[name] == 0, f'{name}: {out[-2000:]}'


@pytest.mark.parametrize('override, message', [
    ('flush_perod:=0.2', "unknown parameter 'flush_perod'"),
    # an absurd depth started (no subscription exists before a publisher does) and would fail at the first one
    ('queue_depth:=9999999999', 'queue_depth = 9999999999: must be in [1, 100000]'),
    # a name rcl refuses passed the entry's format check and would raise a traceback at subscription time
    ("topics:=['/a b:std_msgs/msg/String']", "topics = '/a b': not a valid topic name: topic name must not contain "
                                             "characters other than alphanumerics"),
    ("topics:=['/a//b:std_msgs/msg/String']", "topics = '/a//b': not a valid topic name: topic name must not "
                                              "contain repeated '/'"),
    # a file where the output's folder must be was a FileExistsError traceback
    ('output:=/dev/null/x.mcap', 'output /dev/null/x.mcap: cannot make its folder /dev/null (File exists)'),
])
def test_recorder_refuses_an_unknown_or_bad_parameter_in_one_line(ros_env, tmp_path, override, message):
    result = subprocess.run([sys.executable, '-m', 'ninode_ros.ros.recorder_node', '--ros-args',
                             '-p', f'output:={tmp_path / "x.mcap"}', '-p', override],
                            env=ros_env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = (result.stdout + result.stderr).strip().splitlines()
    assert lines == [lines[0]] and lines[0].startswith(f'recorder: error: {message}'), lines
    assert not (tmp_path / 'x.mcap').exists()
