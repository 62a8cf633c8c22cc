"""Discovery across three hosts (network namespaces, ros.virtual_hosts; root only): static peers against a Fast DDS
discovery server (prints figures; asserts nothing).

    .venv/bin/python benchmarks/bench_discovery.py [--repeats 2] [--timeout 120]

Each run starts the three nodes of a lockstep session, one per host, and measures the seconds from starting the
processes until `ninode session`'s connection check passes (every publisher and subscription of the session seen
from the operator, docs/sessions.md), then runs 1000 lockstep steps.
* peers: the package's set-up (across_hosts_environment: ROS_STATIC_PEERS, range SUBNET, the non-blocking profile).
* server: `fast-discovery-server` (it ships in the rmw wheels) on the operator's address, every node a client
  (ROS_DISCOVERY_SERVER), the operator a super client (it must see the whole graph).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ninode_ros.ros.env import claim_free_domain, default_domain_id, node_executable, ros_environment  # noqa: E402
from ninode_ros.ros.session import SESSION_HOSTS, SessionError, SessionProcesses, node_commands  # noqa: E402
from ninode_ros.ros.virtual_hosts import VirtualHosts, unavailable_reason  # noqa: E402

PORT = 11811


def discovery_server(address: str) -> subprocess.Popen:
    """The wheels' fast-discovery-server, which needs the venv's libraries on its path."""
    libs = [str(Path(sys.prefix) / 'lib')] + [str(p) for p in Path(sys.prefix).glob('lib/python3*/site-packages/'
                                                                                     'ros_fastrtps.libs')]
    return subprocess.Popen([str(Path(sys.prefix) / 'bin' / 'fast-discovery-server'), '-i', '0', '-l', address,
                             '-p', str(PORT)], env=dict(os.environ, LD_LIBRARY_PATH=os.pathsep.join(libs)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run(mode: str, folder: Path, domain_id: int, timeout: float) -> str:
    with VirtualHosts(SESSION_HOSTS) as hosts:
        env = ros_environment(domain_id=domain_id, log_dir=folder / mode)
        server = None
        if mode == 'peers':
            env = hosts.environment(env)
        else:
            env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
            env['ROS_DISCOVERY_SERVER'] = f'{hosts.operator_address}:{PORT}'
            os.environ['ROS_DISCOVERY_SERVER'] = env['ROS_DISCOVERY_SERVER']     # this process: a super client
            os.environ['ROS_SUPER_CLIENT'] = 'TRUE'
            server = discovery_server(hosts.operator_address)
            time.sleep(1.0)
        exes = {node: node_executable(node, env=env) for node in SESSION_HOSTS}
        commands = node_commands(exes, REPO / 'params' / 'plant_3mass.yaml',
                                 REPO / 'params' / 'ninode_scaled_3mass_r1.yaml',
                                 folder / f'{mode}_{time.time_ns()}.mcap', 'lockstep', 2.0, rate_hz=500.0,
                                 session_id=uuid.uuid4().hex[:12],
                                 prefix={node: hosts.command_prefix(node) for node in SESSION_HOSTS})
        session = SessionProcesses(commands, env, folder / mode / 'logs')
        try:
            started = time.monotonic()
            session.start()
            session.wait_until_connected(timeout)
            connected = time.monotonic() - started
            wall = session.run_plant(120)
            return f'connected {connected:.2f} s after the start, then 1000 lockstep steps at {1000 / wall:.0f}/s'
        except SessionError as e:
            return f'FAILED: {str(e).splitlines()[0][:300]}'
        finally:
            session.stop()
            if server is not None:
                server.terminate()
                server.wait()
            for name in ('ROS_DISCOVERY_SERVER', 'ROS_SUPER_CLIENT'):
                os.environ.pop(name, None)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--repeats', type=int, default=2)
    parser.add_argument('--timeout', type=float, default=120.0, help='s to wait for the nodes to connect')
    args = parser.parse_args()
    reason = unavailable_reason()
    if reason:
        print(f'not measured: {reason}')
        return 0
    os.environ.pop('ROS_DOMAIN_ID', None)
    domain_id, lock = claim_free_domain(default_domain_id())
    with lock, tempfile.TemporaryDirectory(prefix='bench_discovery_') as tmp:
        for repeat in range(args.repeats):
            for mode in ('peers', 'server'):
                print(f'{mode:6s} (run {repeat + 1}): {run(mode, Path(tmp), domain_id, args.timeout)}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
