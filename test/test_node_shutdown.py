"""Clean stops: plant, controller and recorder running a realtime closed loop end with exit 0 and no FATAL log,
traceback or KeyboardInterrupt, after one SIGINT each (`ros2 run` + Ctrl-C) and after a launch-like double SIGINT to
the whole process group in quick succession. Repeated, because the failure this pins was a race (a timer callback
publishing on a context that the signal handler had already shut down: 3 stops in 4).
"""
import os
import signal
import subprocess
import time

import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ninode_ros.ros.env import Participant, node_executable

from support import QOS

FORBIDDEN = ('FATAL', 'Traceback', 'KeyboardInterrupt')
STOP_TIMEOUT = 60


def start_loop(ros_env, tmp_path, plant_params, controller_file, round_index):
    """Recorder, controller, plant (realtime, waiting for the controller) in one process group; their log files."""
    commands = {
        'recorder': [str(node_executable('recorder', env=ros_env)), '--ros-args',
                     '-p', f'output:={tmp_path / f"round{round_index}.mcap"}'],
        'controller': [str(node_executable('controller', env=ros_env)), '--ros-args', '--params-file',
                       str(controller_file), '-p', f'plant_params_file:={plant_params}'],
        'plant': [str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file', str(plant_params),
                  '-p', 'wait_for_controller:=true'],
    }
    procs, logs, group = {}, {}, None
    for name, cmd in commands.items():
        logs[name] = tmp_path / f'{name}{round_index}.log'
        with open(logs[name], 'w') as log:
            procs[name] = subprocess.Popen(cmd, env=ros_env, stdout=log, stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL, process_group=0 if group is None else group)
        group = procs[name].pid if group is None else group
    return procs, logs, group


@pytest.mark.parametrize('how', ['sigint_each', 'double_sigint_group'])
def test_nodes_stop_cleanly_on_sigint(ros_env, tmp_path, plant_params, controller_file, how):
    rounds = 3
    for k in range(rounds):
        with Participant('probe', ros_env) as probe:
            states, commands = [], []
            probe.node.create_subscription(JointState, '/joint_states', states.append, QOS)
            probe.node.create_subscription(Float64MultiArray, '/ninode_controller/commands', commands.append, QOS)
            procs, logs, group = start_loop(ros_env, tmp_path, plant_params, controller_file, k)
            try:
                probe.wait_for(lambda states=states, commands=commands, procs=procs:
                               len(states) > 100 and len(commands) > 100
                               or any(p.poll() is not None for p in procs.values()),
                               timeout=240, what='the closed loop running')
                assert all(p.poll() is None for p in procs.values()), {n: p.returncode for n, p in procs.items()}
                if how == 'sigint_each':
                    for proc in procs.values():
                        proc.send_signal(signal.SIGINT)
                else:
                    os.killpg(group, signal.SIGINT)
                    time.sleep(0.05)
                    os.killpg(group, signal.SIGINT)
                codes = {name: proc.wait(STOP_TIMEOUT) for name, proc in procs.items()}
            finally:
                for proc in procs.values():
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
        for name, log in logs.items():
            text = log.read_text(errors='replace')
            assert codes[name] == 0, f'round {k}, {name} exited {codes[name]}:\n{text[-3000:]}'
            for word in FORBIDDEN:
                assert word not in text, f'round {k}, {name} printed {word}:\n{text[-3000:]}'
        assert 'plant: ' in logs['plant'].read_text() and 'controller: summary' in logs['controller'].read_text()
        assert 'recorder: closed' in logs['recorder'].read_text()
