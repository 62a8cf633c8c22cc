"""The package builds as ROS users build it: `colcon build` in a workspace, and pip into a venv (make install)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from support import REPO

NODES = ('plant', 'controller', 'recorder')


def _copy_sources(dst: Path) -> None:
    ignore = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', '*.egg-info', '__pycache__',
                                    'sessions', 'results', '.pytest_cache', '.hypothesis')
    shutil.copytree(REPO, dst, ignore=ignore)


def _assert_ament_layout(prefix: Path) -> None:
    assert (prefix / 'share/ament_index/resource_index/packages/ninode_ros').is_file()
    assert (prefix / 'share/ninode_ros/package.xml').is_file()
    assert (prefix / 'share/ninode_ros/params/plant_3mass.yaml').is_file()
    for node in NODES:
        exe = prefix / 'lib/ninode_ros' / node
        assert exe.is_file() and os.access(exe, os.X_OK), exe


def test_colcon_build_installs_ros2_run_layout(tmp_path):
    ws = tmp_path / 'ws'
    _copy_sources(ws / 'src' / 'ninode_ros')
    env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix)
    colcon = Path(sys.prefix) / 'bin' / 'colcon'
    result = subprocess.run([str(colcon), 'build'], cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    prefix = ws / 'install' / 'ninode_ros'
    _assert_ament_layout(prefix)
    # ros2 run resolves the package prefix through the ament index on AMENT_PREFIX_PATH
    env['AMENT_PREFIX_PATH'] = f'{prefix}:{sys.prefix}'
    env['PYTHONPATH'] = str(prefix / 'lib/python3.11/site-packages')
    found = subprocess.run([sys.executable, '-c', "from ament_index_python import get_package_prefix as g;"
                            "print(g('ninode_ros'))"], env=env, capture_output=True, text=True, timeout=60)
    assert found.stdout.strip() == str(prefix), found.stderr
    # the colcon-installed command line runs from the install space
    help_ = subprocess.run([str(prefix / 'lib/ninode_ros/ninode'), '--help'], env=env, capture_output=True, text=True,
                           timeout=60, cwd=tmp_path)
    assert help_.returncode == 0 and 'certify' in help_.stdout, help_.stderr


def test_venv_install_has_ros2_run_layout():
    """`make install` (pip, non-editable) gives the venv the same layout; wrappers start the console scripts."""
    prefix = Path(sys.prefix)
    if not (prefix / 'lib/ninode_ros').is_dir():
        pytest.fail(f'{prefix} has no lib/ninode_ros: run `make install` (make test does)')
    _assert_ament_layout(prefix)
    for node in NODES:
        text = (prefix / 'lib/ninode_ros' / node).read_text()
        assert f'bin/{node}' in text
        assert (prefix / 'bin' / node).is_file()
