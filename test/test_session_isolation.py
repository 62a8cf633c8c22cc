"""Sessions never share a domain by accident, and a bad --domain-id is refused with one line.

* --domain-id out of range: exit 2, one line; --domain-id over the environment's ROS_DOMAIN_ID: said which wins.
* the domain a session holds (lock file) cannot be taken by a second session: exit 2 naming the holder's pid.
* a domain where a plant already runs (not one of ours) is refused (exit 2) before the plant is unpaused: before
  the nodes start when discovery has seen it by then, else when the session's nodes connect.
* two sessions started together with no domain chosen run on different domains, each recording only its own
  messages.
"""
import os
import subprocess
import time

import pytest

from ninode_ros.ros.env import LENT_DOMAIN_VARIABLE, node_executable, stop_process
from ninode_ros.ros.session import session_domain_id
from ninode_ros.sessions.reader import read_session

from support import NINODE, PLANT, TRAINED_NINODE, TRAINED_PPF


def session_command(tmp_path, name, *extra, duration=2.0):
    return [str(NINODE), 'session', '--duration', str(duration), '--mode', 'lockstep', '--plant',
            str(PLANT), '--controller', str(TRAINED_PPF), '--out',
            str(tmp_path / 'sessions'), '--name', name, *extra]


def one_line_refusal(result, fragment):
    assert result.returncode == 2, result.stdout + result.stderr
    lines = [line for line in result.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and fragment in lines[0] and 'Traceback' not in result.stderr, result.stderr


def test_domain_id_out_of_range_is_one_line(ros_env, tmp_path):
    for bad in ('200', '-1', '102'):
        result = subprocess.run(session_command(tmp_path, f'bad_{bad}', '--domain-id', bad), env=ros_env,
                                capture_output=True, text=True, timeout=60)
        one_line_refusal(result, 'out of range')
    env = dict(ros_env, ROS_DOMAIN_ID='seven')
    result = subprocess.run(session_command(tmp_path, 'bad_env'), env=env, capture_output=True, text=True, timeout=60)
    one_line_refusal(result, "ROS_DOMAIN_ID='seven'")


def test_domain_id_flag_wins_over_the_environment_and_says_so():
    assert session_domain_id(5, {'ROS_DOMAIN_ID': '7'}) == (5, '--domain-id 5 overrides ROS_DOMAIN_ID=7 of the '
                                                              'environment')
    assert session_domain_id(None, {'ROS_DOMAIN_ID': '7'}) == (7, None)
    assert session_domain_id(7, {'ROS_DOMAIN_ID': '7'}) == (7, None)
    with pytest.raises(ValueError, match='out of range'):
        session_domain_id(500, {})


def test_a_held_domain_is_refused_naming_the_holder(ros_env, tmp_path):
    env = {k: v for k, v in ros_env.items() if k != LENT_DOMAIN_VARIABLE}    # the test holds it and does not lend it
    result = subprocess.run(session_command(tmp_path, 'second'), env=env, capture_output=True, text=True, timeout=60)
    one_line_refusal(result, f'held by another ninode session (pid {os.getpid()})')
    assert not (tmp_path / 'sessions' / 'second.mcap').exists()


def test_a_domain_with_a_running_plant_is_refused(ros_env, tmp_path):
    log = open(tmp_path / 'foreign_plant.log', 'w')
    plant = subprocess.Popen([str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file',
                              str(PLANT), '-p', 'start_paused:=true'],
                             env=ros_env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        while 'mass chain' not in (tmp_path / 'foreign_plant.log').read_text():
            assert plant.poll() is None and time.monotonic() < deadline, (tmp_path / 'foreign_plant.log').read_text()
            time.sleep(0.1)
        result = subprocess.run(session_command(tmp_path, 'busy'), env=ros_env, capture_output=True, text=True,
                                timeout=120)
    finally:
        stop_process(plant)
        log.close()
    one_line_refusal(result, 'already in use')       # seen before the nodes start, or when they connect
    assert 'node plant' in result.stderr or '2 nodes named plant' in result.stderr


def test_two_sessions_started_together_stay_apart(ros_env, tmp_path):
    env = {k: v for k, v in ros_env.items() if k != 'ROS_DOMAIN_ID'}     # each session chooses its own domain
    procs = [subprocess.Popen(session_command(tmp_path, name), env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for name in ('first', 'second')]
    outputs = [proc.communicate(timeout=300) for proc in procs]
    for proc, (out, err) in zip(procs, outputs):
        assert proc.returncode == 0, out + err
    domains = [out.split('ROS_DOMAIN_ID=')[1].split(',')[0] for out, _ in outputs]
    assert domains[0] != domains[1], domains
    for name in ('first', 'second'):
        session = read_session(tmp_path / 'sessions' / f'{name}.mcap')
        stamps = session.joint_states.stamp_ns
        assert len(set(stamps.tolist())) == 1001, name          # 2 s at 2 ms: exactly its own 1001 states


def test_the_bypass_file_is_refused_by_the_session_before_any_node_starts(ros_env, tmp_path):
    """The file that certified the stiff chain while the plant simulated a 20x softer one: the session now reads it
    as the plant node does (the soft chain) and refuses the controller on it."""
    bypass = tmp_path / 'bypass.yaml'
    bypass.write_text(PLANT.read_text()
                      + '/**:\n  ros__parameters:\n    chain:\n      k_linear: [0.75, 0.5, 1.0]\n')
    command = session_command(tmp_path, 'bypass', duration=10.0)
    command[command.index('--plant') + 1] = str(bypass)
    command[command.index('--controller') + 1] = str(TRAINED_NINODE)
    result = subprocess.run(command, env=ros_env, capture_output=True, text=True, timeout=120)
    one_line_refusal(result, 'certificate against the plant')
    assert 'eta = 0.128952' in result.stderr and 'margin = -3.02' in result.stderr
    assert not (tmp_path / 'sessions' / 'bypass.mcap').exists()
