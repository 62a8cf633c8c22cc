"""The installed package resolves as `ros2 run ninode_ros <exe>` resolves it, and each executable starts its node.

ros2 run (ros2cli ros2pkg.api.get_executable_paths / ros2run): ament_index_python.get_package_prefix(pkg) ->
every file in <prefix>/lib/<pkg>/ that os.access(X_OK) allows -> the one named <exe>, run with its arguments.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix

from ninode_ros.ros.env import NODE_EXECUTABLES, Participant, node_executable, stop_process

from support import REPO, VENV, generated_controller


def ros2_run_executables(prefix: Path, package: str) -> dict:
    """What ros2 run sees: executable files under <prefix>/lib/<package>, dot-folders skipped."""
    found = {}
    for root, dirs, names in os.walk(prefix / 'lib' / package):
        dirs[:] = [d for d in dirs if not d.startswith('.')]
        for name in names:
            path = Path(root) / name
            if os.access(path, os.X_OK):
                found[name] = path
    return found


def test_package_prefix_is_found_through_the_ament_index(ros_env, monkeypatch):
    monkeypatch.setenv('AMENT_PREFIX_PATH', ros_env['AMENT_PREFIX_PATH'])
    prefix = Path(get_package_prefix('ninode_ros'))
    assert prefix == VENV
    executables = ros2_run_executables(prefix, 'ninode_ros')
    assert set(NODE_EXECUTABLES) <= set(executables), executables
    for name in NODE_EXECUTABLES:
        assert node_executable(name, env=ros_env) == executables[name]


def test_each_executable_starts_its_node(ros_env, tmp_path, plant_params):
    controller = generated_controller(tmp_path, 'ppf')
    argv = {
        'plant': ['--ros-args', '--params-file', str(plant_params), '-p', 'start_paused:=true'],
        'controller': ['--ros-args', '--params-file', str(controller), '-p', f'plant_params_file:={plant_params}'],
        'recorder': ['--ros-args', '-p', f'output:={tmp_path / "layout.mcap"}'],
    }
    node_names = {'plant': 'plant', 'controller': 'ninode_controller', 'recorder': 'recorder'}
    with Participant('probe', ros_env) as probe:
        procs = {exe: subprocess.Popen([str(node_executable(exe, env=ros_env))] + argv[exe], env=ros_env,
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                 for exe in NODE_EXECUTABLES}
        try:
            probe.wait_for(lambda: set(node_names.values()) <= set(probe.node.get_node_names())
                           or any(p.poll() is not None for p in procs.values()), 240, 'the three nodes')
            alive = {exe: p.poll() is None for exe, p in procs.items()}
        finally:
            codes = {exe: stop_process(p) for exe, p in procs.items()}
        outputs = {exe: p.stdout.read() for exe, p in procs.items()}
    assert all(alive.values()), outputs
    assert codes == {exe: 0 for exe in NODE_EXECUTABLES}, outputs      # SIGINT ends each cleanly
    assert (tmp_path / 'layout.mcap').is_file()


def test_nodes_run_the_installed_copy(ros_env, tmp_path):
    """Outside the source tree the node modules come from this prefix's site-packages (make install)."""
    code = ('import plant_sim.plant_node, ninode_ros.ros.controller_node, ninode_ros.ros.recorder_node as r;'
            'print(plant_sim.plant_node.__file__); print(ninode_ros.ros.controller_node.__file__); print(r.__file__)')
    env = {k: v for k, v in ros_env.items() if k != 'PYTHONPATH'}
    result = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, env=env, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    site = VENV / 'lib'
    for line in result.stdout.split():
        assert Path(line).is_relative_to(site) and 'site-packages' in line, line


def test_launch_file_is_installed_and_imports_without_launch():
    """share/ninode_ros/launch/closed_loop.launch.py is valid Python; without `launch` it says what to use."""
    import importlib.util
    path = VENV / 'share' / 'ninode_ros' / 'launch' / 'closed_loop.launch.py'
    assert path.is_file()
    spec = importlib.util.spec_from_file_location('closed_loop_launch', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if module.LAUNCH_IMPORT_ERROR is None:     # a real ROS install: the description builds
        assert module.generate_launch_description().entities
    else:
        with pytest.raises(ImportError, match='ninode session'):
            module.generate_launch_description()


def test_every_installed_plant_file_loads_from_the_share_directory():
    """The plant files installed in share/ninode_ros/params load there, as `ros2 run ninode_ros plant --ros-args
    --params-file $(ros2 pkg prefix ninode_ros)/share/ninode_ros/params/<plant>.yaml` reads them: an MJCF plant file
    names its model relative to itself, so the model must be installed next to it."""
    from plant_sim.plant_file import load_plant

    installed = VENV / 'share' / 'ninode_ros' / 'params'
    plants = sorted(path for path in installed.glob('plant_*.yaml'))
    assert {p.name for p in plants} == {p.name for p in (REPO / 'params').glob('plant_*.yaml')}
    for path in plants:
        assert load_plant(path).n >= 1, path
