"""Test helper process: a realtime session with each node on a virtual host of its own, the plant's link cut once.

    python test/link_cut_session.py --plant P --controller C --out DIR --duration 8 --cut-at 2 --cut-for 1

Runs in a process of its own, so that its operator participant is the first of the process, as in `ninode
session --separate-hosts` (always a fresh process). In the long-lived ROS test process, after the participants of
earlier tests, the hosts' nodes found each other but the operator saw none of them within 180 s (CI, 2026-12-18).
Fast DDS reads its profile file at a process's first participant and numbers the participants of a process, and
the static peers are probed at the first few participant ports only; which of the two it was is not established.
Prints one JSON line: the exit codes, the
controller's summary, the plant's and the recorder's summary lines, and the wall times (ns since the epoch) at which
the link went down and came back. The recording is DIR/cut.mcap.
"""
import argparse
import json
import os
import sys
import threading
import time
import uuid
from pathlib import Path

from ninode_ros.ros.env import node_executable
from ninode_ros.ros.session import SESSION_HOSTS, SessionProcesses, node_commands
from ninode_ros.ros.virtual_hosts import VirtualHosts


def main() -> int:
    parser = argparse.ArgumentParser()
    for name in ('--plant', '--controller', '--out'):
        parser.add_argument(name, type=Path, required=True)
    for name in ('--duration', '--cut-at', '--cut-for'):
        parser.add_argument(name, type=float, required=True)
    args = parser.parse_args()
    with VirtualHosts(SESSION_HOSTS) as hosts:
        env = hosts.environment(dict(os.environ))
        for name in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS', 'FASTRTPS_DEFAULT_PROFILES_FILE'):
            os.environ[name] = env[name]        # this process too, before its first participant
        exes = {node: node_executable(node, env=env) for node in SESSION_HOSTS}
        commands = node_commands(exes, args.plant, args.controller, args.out / 'cut.mcap', 'realtime', args.duration,
                                 rate_hz=500.0, session_id=uuid.uuid4().hex[:12],
                                 prefix={node: hosts.command_prefix(node) for node in SESSION_HOSTS})
        processes = SessionProcesses(commands, env, args.out / 'logs')
        cut = {}

        def cut_the_plant_off():
            time.sleep(args.cut_at)
            cut['down'] = time.time_ns()
            hosts.link_down('plant')
            time.sleep(args.cut_for)
            hosts.link_up('plant')
            cut['up'] = time.time_ns()

        try:
            processes.start()
            processes.wait_until_connected(180)
            cutter = threading.Thread(target=cut_the_plant_off)
            cutter.start()
            processes.run_plant(args.duration + 120)
            cutter.join()
        finally:
            codes = processes.stop()
    print(json.dumps({'codes': codes, 'controller': processes.controller_summary(),
                      'plant': processes.plant_summary(), 'recorder': processes.log_tail('recorder'), 'cut': cut}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
