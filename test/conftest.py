"""Shared test set-up: float64 JAX, and an isolated ROS 2 environment for every process a test starts."""
import itertools
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)

from ninode_ros.jax_config import configure_jax  # noqa: E402
from ninode_ros.ros_env import LENT_DOMAIN_VARIABLE, MAX_DOMAIN_ID, DomainInUse, hold_domain  # noqa: E402

configure_jax()

# Each test that starts ROS processes holds a domain id of its own for its duration (ninode_ros.ros_env.hold_domain:
# a lock file per id on this machine), so a second copy of the suite, a `ninode session` or anything else that takes
# its id the same way never shares it; the children the test starts get it lent (LENT_DOMAIN_VARIABLE).
_next_domain = itertools.count(os.getpid() % MAX_DOMAIN_ID)


def _claim_test_domain():
    for _ in range(MAX_DOMAIN_ID):
        candidate = 1 + next(_next_domain) % MAX_DOMAIN_ID
        try:
            return candidate, hold_domain(candidate)
        except DomainInUse:
            continue
    raise RuntimeError(f'every ROS domain id 1..{MAX_DOMAIN_ID} is held by another process')


@pytest.fixture
def ros_env(tmp_path):
    """Environment for processes that start rclpy: loopback discovery, a ROS_DOMAIN_ID this test holds, logs in
    tmp_path."""
    domain, lock = _claim_test_domain()
    env = dict(os.environ)
    env.update({
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
        'ROS_DOMAIN_ID': str(domain),
        LENT_DOMAIN_VARIABLE: f'{domain}:{os.getpid()}',
        'ROS_LOG_DIR': str(tmp_path / 'ros_log'),
        'ROS_HOME': str(tmp_path / 'ros_home'),
        'AMENT_PREFIX_PATH': str(VENV),
        'PYTHONUNBUFFERED': '1',
    })
    yield env
    lock.close()


# Markers (registered in setup.cfg): `ros` -- the test starts ROS 2 processes (it uses one of these fixtures, which
# hold a domain or record sessions with node processes); `slow` -- set on the test itself (> 10 s of CPU).
# `make test-quick` runs `-m "not ros and not slow"`; `make test` (CI) runs everything.
ROS_FIXTURES = {'ros_env', 'recorded', 'report', 'perturbed_session'}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if ROS_FIXTURES & set(getattr(item, 'fixturenames', ())):
            item.add_marker(pytest.mark.ros)


@pytest.fixture
def plant_params():
    return REPO / 'params' / 'plant_3mass.yaml'
