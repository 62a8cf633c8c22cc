"""The session's nodes on separate hosts: network namespaces on a bridge (ros.virtual_hosts), unicast discovery,
no shared memory. Skipped, with the reason, where namespaces cannot be made (not root, no iproute2).

* the hosts reach each other by unicast only (the bridge forwards no multicast), each process has a /dev/shm of its
  own, and hosts left behind by a killed process are removed by the next;
* lockstep across three hosts reproduces the offline rollout (<= 1e-6) and records the same messages as the same
  session on one host; realtime at 500 Hz converges as the offline rollout predicts;
* the link of the plant's host is cut for 1 s in a realtime session: the controller publishes zero force while its
  measurements are stale, resumes when they return, the plant keeps its schedule (non-blocking sends), the chain
  still converges, and the recorder writes every message it received.
"""
import json
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from ninode_ros.ros.virtual_hosts import (
    NAMESPACE_PREFIX,
    VirtualHosts,
    delete_stale_hosts,
    unavailable_reason,
)
from ninode_ros.sessions.reader import read_session
from plant_sim.chain import load_chain

from support import NINODE, PARAMS, PLANT, generated_controller, offline_rollout, rms_decay, run_session

CONTROLLER = PARAMS / 'ninode_scaled_3mass_r1.yaml'
REASON = unavailable_reason()
needs_namespaces = pytest.mark.skipif(REASON is not None, reason=f'no network namespaces here: {REASON}')


MULTICAST_RECEIVER = '''
import socket, struct
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(('', 47012))
s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, struct.pack('4s4s', socket.inet_aton('239.255.0.1'),
             socket.inet_aton('{own}')))
s.settimeout(3.0)
try:
    while True:
        print(s.recv(64).decode(), flush=True)
except socket.timeout:
    pass
'''
MULTICAST_SENDER = '''
import socket, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton('{source}'))
for _ in range(5):
    s.sendto(b'multicast', ('239.255.0.1', 47012))
    time.sleep(0.05)
s.sendto(b'unicast', ('{unicast}', 47012))
'''


def namespaces() -> list[str]:
    return subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout.split()


def links() -> str:
    return subprocess.run(['ip', '-o', 'link', 'show'], capture_output=True, text=True).stdout


@needs_namespaces
def test_virtual_hosts_are_made_reachable_and_removed():
    with VirtualHosts(['alpha', 'beta']) as hosts:
        names = [host.namespace for host in hosts.hosts.values()]
        assert set(names) <= set(namespaces())
        alpha, beta = hosts.hosts['alpha'], hosts.hosts['beta']
        # beta reaches alpha's address over the bridge: a TCP listener in alpha, a client in beta
        server = subprocess.Popen(hosts.command_prefix('alpha') + [
            'python3', '-c', 'import socket; s = socket.socket(); s.bind(("", 47011)); s.listen(); '
            'c, _ = s.accept(); c.sendall(b"hello"); c.close()'])
        try:
            client = subprocess.run(hosts.command_prefix('beta') + [
                'python3', '-c', f'import socket, time\nfor _ in range(50):\n  try:\n'
                f'    s = socket.create_connection(("{alpha.address}", 47011), timeout=1); break\n'
                '  except OSError: time.sleep(0.1)\nprint(s.recv(5).decode())'],
                capture_output=True, text=True, timeout=30)
            assert client.stdout.strip() == 'hello', client.stderr
        finally:
            server.kill()
            server.wait()
        # each process gets a /dev/shm of its own: nothing written there is seen by another host or the operator
        marker = f'ninode_shm_{uuid.uuid4().hex}'
        subprocess.run(hosts.command_prefix('alpha') + ['touch', f'/dev/shm/{marker}'], check=True)
        seen = subprocess.run(hosts.command_prefix('beta') + ['ls', '/dev/shm'], capture_output=True, text=True)
        assert marker not in seen.stdout and not (Path('/dev/shm') / marker).exists()
        # the bridge carries no multicast: a receiver in beta that joined the group gets the unicast datagram only
        receiver = subprocess.Popen(hosts.command_prefix('beta') + ['python3', '-c', MULTICAST_RECEIVER.format(
            own=beta.address)],
                                    stdout=subprocess.PIPE, text=True)
        time.sleep(1.0)
        subprocess.run(hosts.command_prefix('alpha') + ['python3', '-c', MULTICAST_SENDER.format(
            source=alpha.address, unicast=beta.address)], check=True, timeout=30)
        assert receiver.communicate(timeout=30)[0].split() == ['unicast']
        env = hosts.environment({'ROS_DOMAIN_ID': '7'})
        assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'
        assert env['ROS_STATIC_PEERS'].split(';') == [alpha.address, beta.address, hosts.operator_address]
        assert Path(env['FASTRTPS_DEFAULT_PROFILES_FILE']).is_file()
    assert not set(names) & set(namespaces()) and hosts.bridge not in links()


@needs_namespaces
def test_hosts_left_by_a_killed_process_are_deleted_by_the_next():
    dead = subprocess.Popen(['true'])
    dead.wait()                                  # a pid that no longer runs
    orphan = VirtualHosts(['gamma'], pid=dead.pid)
    orphan.create()                              # and never closed: its maker was killed
    assert f'{NAMESPACE_PREFIX}{dead.pid}-gamma' in namespaces()
    deleted = delete_stale_hosts()
    assert f'{NAMESPACE_PREFIX}{dead.pid}-gamma' in deleted and f'{NAMESPACE_PREFIX}{dead.pid}-gamma' \
        not in namespaces()
    assert orphan.bridge not in links()


def test_bad_host_names_are_refused():
    for names in ([], ['a'] * 2, ['Plant'], ['x' * 17], ['a;b'], [f'h{i}' for i in range(9)]):
        with pytest.raises(ValueError):
            VirtualHosts(names)


def test_separate_hosts_without_network_namespaces_is_refused_in_one_line(tmp_path):
    """Where hosts cannot be made (here: no `ip` on PATH), --separate-hosts exits 2 with one line naming why,
    before any node starts."""
    bin_dir = tmp_path / 'bin'
    bin_dir.mkdir()
    (bin_dir / 'python3').symlink_to(sys.executable)
    env = dict(os.environ, PATH=str(bin_dir))
    result = subprocess.run([str(NINODE), 'session', '--separate-hosts', '--plant', str(PLANT), '--controller',
                             str(CONTROLLER), '--out', str(tmp_path / 'out'), '--name', 'none'],
                            env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('ninode session: --separate-hosts: '), result.stderr
    assert 'network namespaces need root' in lines[0] or "`ip` is not installed" in lines[0]
    assert not (tmp_path / 'out' / 'none.mcap').exists()


@needs_namespaces
def test_separate_hosts_without_the_installed_profile_is_refused_in_one_line(tmp_path, monkeypatch, capsys):
    """An install without the Fast DDS profile for separate hosts (here: the profile's name points at no file):
    --separate-hosts exits 2 with one line naming the missing file, no node starts, and the virtual hosts it made
    are removed."""
    from ninode_ros import cli
    from ninode_ros.ros import env as ros_env_module
    monkeypatch.setattr(ros_env_module, 'ACROSS_HOSTS_PROFILE', 'config/no_such_profile.xml')
    before = set(namespaces())
    code = cli.main(['session', '--separate-hosts', '--plant', str(PLANT), '--controller', str(CONTROLLER),
                     '--out', str(tmp_path / 'out'), '--name', 'none'])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and 'no_such_profile.xml' in lines[0] and 'not installed' in lines[0], err
    assert not (tmp_path / 'out' / 'none.mcap').exists()
    assert not set(namespaces()) - before


@needs_namespaces
def test_lockstep_across_three_hosts_equals_one_host_and_the_offline_rollout(ros_env, tmp_path):
    n_steps = 5000
    path, stdout = run_session(ros_env, tmp_path, 'across', PLANT, CONTROLLER, '--separate-hosts')
    across = read_session(path)
    assert re.search(r'hosts plant 10\.231\.\d+\.1, controller 10\.231\.\d+\.2, recorder 10\.231\.\d+\.3', stdout)
    local = read_session(run_session(ros_env, tmp_path, 'local', PLANT, CONTROLLER)[0])
    traj = offline_rollout(PLANT, CONTROLLER, n_steps)
    q = across.joint_states.positions
    assert q.shape == (n_steps + 1, 3)
    assert np.abs(q[1:] - np.asarray(traj.q)).max() <= 1e-6
    assert np.abs(across.commands.forces[:n_steps] - np.asarray(traj.force)).max() <= 1e-6
    assert {t: len(s) for t, s in across.topics.items()} == {t: len(s) for t, s in local.topics.items()}
    for topic in ('/joint_states', '/ninode_controller/commands', '/ninode_controller/state'):
        a, b = across[topic], local[topic]
        values = ('positions', 'velocities', 'efforts') if topic == '/joint_states' else ('data',)
        for field in values:
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f'{topic} {field}')


@needs_namespaces
def test_realtime_across_three_hosts_converges_as_predicted(ros_env, tmp_path):
    """10 s at 500 Hz with each node on its own host: the decay of |q| is the offline rollout's within 10 % (the
    certified linear NI controller of test_session, for the same reason); the on-time rate is printed (the machine's
    load sets it: docs/performance.md has the measured figures across hosts and on one)."""
    controller = generated_controller(tmp_path, 'linear_ni')
    path, stdout = run_session(ros_env, tmp_path, 'realtime', PLANT, controller, '--separate-hosts', mode='realtime')
    recorded = read_session(path)
    traj = offline_rollout(PLANT, controller, 5000)
    offline_q = np.vstack([load_chain(PLANT).initial_positions, np.asarray(traj.q)])
    js = recorded.joint_states
    steps = js.stamp_ns // 2_000_000
    assert np.all(np.diff(steps) > 0) and steps[0] == 0 and len(js) >= 2500, stdout
    predicted, measured = rms_decay(offline_q[steps], steps, 500), rms_decay(js.positions, steps, 500)
    late = re.search(r'controller: \d+ ticks, \d+ late \(([\d.]+) %\)', stdout)
    print(f'across hosts, realtime 500 Hz: RMS |q| last/first second {measured:.4f} (offline {predicted:.4f}); '
          f'late ticks {late.group(1) if late else "?"} %')
    assert predicted < 0.5 and abs(measured - predicted) <= 0.1 * predicted


@needs_namespaces
@pytest.mark.slow
def test_a_one_second_link_cut_gives_zero_force_then_recovery_and_loses_nothing_received(ros_env, tmp_path):
    duration, cut_at, cut_for = 10.0, 2.0, 1.0
    chain = load_chain(PLANT)
    result = subprocess.run([sys.executable, str(Path(__file__).with_name('link_cut_session.py')), '--plant',
                             str(PLANT), '--controller', str(CONTROLLER), '--out', str(tmp_path), '--duration',
                             str(duration), '--cut-at', str(cut_at), '--cut-for', str(cut_for)],
                            env=ros_env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    codes, controller, plant, recorder, cut = (outcome[k] for k in ('codes', 'controller', 'plant', 'recorder',
                                                                    'cut'))
    mcap = tmp_path / 'cut.mcap'
    assert codes == {'plant': 0, 'controller': 0, 'recorder': 0}, codes
    recorded = read_session(mcap)
    # the recorder wrote every message it received: its own count per topic is the file's
    written = re.search(r'recorder: closed \S+: messages (\{[^}]*\})', recorder)
    assert written, recorder
    assert eval(written.group(1)) == {t: len(s) for t, s in recorded.topics.items()}   # noqa: S307 -- our own line
    # while the plant's measurements were stale, the controller published zero force, and only then
    commands = recorded.commands
    stale_from, stale_to = cut['down'] + 100_000_000, cut['up']       # 0.05 s timeout + 0.05 s of margin
    during = (commands.publish_time > stale_from) & (commands.publish_time < stale_to)
    assert during.sum() >= 50                   # ticks happened (a loaded 2-core machine gave ~230 of 500 per second)
    assert np.all(commands.forces[during] == 0.0)
    assert controller['stale_ticks'] >= during.sum()
    after = commands.publish_time > cut['up'] + 500_000_000
    states = recorded.joint_states
    running = states.publish_time.max()
    assert np.count_nonzero(np.any(commands.forces[after & (commands.publish_time < running)] != 0.0, axis=1)) > 100
    # the plant kept its realtime schedule through the cut: its sends do not block on the dead link (the profile's
    # non-blocking UDP; with blocking sends it stood still for the whole cut, 400-900 slipped steps, measured)
    gaps = np.diff(states.publish_time)
    slipped = int(re.search(r'(\d+) slipped', plant).group(1))
    assert gaps.max() < 0.5e9 * cut_for, (slipped, gaps.max())    # blocking sends: 0.85-0.89 s; without: <= 0.13
    resumed = commands.publish_time[(commands.publish_time > cut['up']) & np.any(commands.forces != 0.0, axis=1)]
    assert len(resumed), 'the controller never resumed'
    recovery = (resumed[0] - cut['up']) / 1e9
    q0, q_end = np.linalg.norm(states.positions[0]), np.linalg.norm(states.positions[-1])
    print(f'link cut {cut_for} s: {during.sum()} zero-force ticks published during the cut, controller summary '
          f'stale_ticks {controller["stale_ticks"]}, old_stamps {controller["old_stamps"]}; recorded states '
          f'{len(states)} of {round(duration / chain.timestep) + 1}, largest gap {gaps.max() / 1e9:.3f} s, plant '
          f'{slipped} slipped steps; '
          f'control resumed {recovery:.3f} s after the link came back; |q| {q0:.3g} -> {q_end:.3g}')
    assert recovery < duration - cut_at - cut_for
    # the loop recovered and the chain came (close) to rest: 1e-4..6e-3 of |q0| on a quiet machine, 0.012 in a CI
    # run where the controller ticked at half its rate
    at_link_up = np.linalg.norm(states.positions[np.searchsorted(states.publish_time, cut['up'])])
    assert q_end <= 0.05 * q0 and q_end < at_link_up
