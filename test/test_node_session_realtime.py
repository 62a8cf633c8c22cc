"""Realtime `ninode session`s with the trained NINODE (params/ninode_3mass_r1.yaml) on params/plant_3mass.yaml:

* the plant takes no step before the controller reports ready, so the run is closed loop from its first step (the
  cost J is printed beside the lockstep J; not asserted: on a loaded 2-core machine late ticks move it by 5-40 %);
* ticks after the plant's last state are not counted as control in the summary;
* the controller's own report (mode, h, z) is recorded, so a session at --rate-hz 250 (controller h = 4 ms, plant
  timestep 2 ms) passes `ninode replay --verify`.
"""
import json
import re
import subprocess

from ninode_ros.sessions import schema as ms
from ninode_ros.sessions.reader import read_session

from support import NINODE, TRAINED_NINODE, run_session


def cost_of(stdout: str) -> float:
    return float(re.search(r'cost J = ([0-9.e+-]+)', stdout).group(1))


def test_realtime_start_waits_for_the_controller(ros_env, tmp_path, plant_params):
    """The plant's first step comes after the controller's report and applies the controller's force; the summary
    counts as control only the ticks while the plant ran (4 s at 500 Hz: at most 2001), and names the others."""
    _, lockstep = run_session(ros_env, tmp_path, 'lockstep', plant_params, TRAINED_NINODE, mode='lockstep',
                              duration=4.0)
    path, realtime = run_session(ros_env, tmp_path, 'realtime', plant_params, TRAINED_NINODE, mode='realtime',
                                 duration=4.0)
    j_lockstep, j_realtime = cost_of(lockstep), cost_of(realtime)
    print(f'J lockstep {j_lockstep}, realtime {j_realtime} ({100 * (j_realtime / j_lockstep - 1):+.2f} %)')
    session = read_session(path)
    report = session['/ninode_controller/report']
    js = session.joint_states
    assert len(report) == 1 and report.publish_time[0] < js.publish_time[0]
    assert abs(js.efforts[1]).max() > 0, 'the first step applied zero force: the plant did not wait'
    ticks = int(re.search(r'controller: (\d+) ticks', realtime).group(1))
    zero = int(re.search(r'(\d+) zero-force', realtime).group(1))
    assert 0 < ticks <= 2001 and zero <= 2, realtime
    assert re.search(r'not control \(the plant was not running\): \d+ ticks before its first state, [1-9]\d* after '
                     'its last', realtime), realtime          # the session's stale ticks after the plant stopped
    custom = session.metadata.custom_data
    assert custom[ms.KEY_CONTROLLER_MODE] == 'realtime' and float(custom[ms.KEY_CONTROLLER_H]) == 0.002
    assert json.loads(custom[ms.KEY_CONTROLLER_REPORT])['content_hash'] == custom[ms.KEY_CONTROLLER_HASH]


def test_realtime_session_at_250_hz_verifies(ros_env, tmp_path, plant_params):
    path, stdout = run_session(ros_env, tmp_path, 'rt250', plant_params, TRAINED_NINODE, '--rate-hz', 250,
                               mode='realtime', duration=2.0)
    assert float(read_session(path).metadata.custom_data[ms.KEY_CONTROLLER_H]) == 0.004
    verify = subprocess.run([str(NINODE), 'replay', '--verify', str(path)], env=ros_env, capture_output=True,
                            text=True, timeout=600)
    assert verify.returncode == 0, verify.stdout + verify.stderr
