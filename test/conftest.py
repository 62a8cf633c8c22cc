"""Shared test set-up: float64 JAX, and an isolated ROS 2 environment for every process a test starts."""
import itertools
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)

from ninode_ros.jax_config import configure_jax  # noqa: E402

configure_jax()

# Each test that starts ROS processes takes its own domain id; pytest workers and parallel CI runs are separated
# by the pid (domain ids 0..101 are valid for Fast DDS on Linux with the default port mapping).
_domain_ids = itertools.count((os.getpid() * 7) % 60 + 1)


@pytest.fixture
def ros_env(tmp_path):
    """Environment for processes that start rclpy: loopback discovery, a private ROS_DOMAIN_ID, logs in tmp_path."""
    env = dict(os.environ)
    env.update({
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
        'ROS_DOMAIN_ID': str(next(_domain_ids) % 100 + 1),
        'ROS_LOG_DIR': str(tmp_path / 'ros_log'),
        'ROS_HOME': str(tmp_path / 'ros_home'),
        'AMENT_PREFIX_PATH': str(VENV),
        'PYTHONUNBUFFERED': '1',
    })
    return env


@pytest.fixture
def plant_params():
    return REPO / 'params' / 'plant_3mass.yaml'
