"""The recorder's CPU per session step, alone: fed by test/session_publisher.py (prints figures; asserts nothing).

    .venv/bin/python benchmarks/bench_recorder.py [--rate 500] [--seconds 10] [--repeat 2]

The publisher sends one message on each of five session topics per step (/joint_states, /clock, the commands and two
controller diagnostics) at --rate Hz; the recorder process records them. Printed: the recorder's CPU time (user +
system, every thread, from /proc) per step while the publisher runs, its share of one core, and the messages it
recorded against those published (a recorder that falls behind its queues loses messages). Target (issue 15):
<= 150 us per step of six messages at 500 Hz.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ninode_ros.ros.env import claim_free_domain, default_domain_id, ros_environment  # noqa: E402
from ninode_ros.sessions.reader import read_session  # noqa: E402


def cpu_seconds(pid: int) -> float:
    """user + system CPU seconds of a live process, all its threads (/proc/<pid>/stat)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def one_run(folder: Path, env: dict, rate: float, seconds: float) -> str:
    output = folder / f'recording_{time.time_ns()}.mcap'
    log = open(folder / 'recorder.log', 'w')
    recorder = subprocess.Popen([sys.executable, '-m', 'ninode_ros.ros.recorder_node', '--ros-args',
                                 '-p', f'output:={output}'], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        publisher = subprocess.Popen([sys.executable, str(REPO / 'test' / 'session_publisher.py'), '--duration',
                                      str(seconds), '--rate', str(rate)], env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        publisher.stdout.readline()                      # 'subscribed': every topic has the recorder on it
        cpu_before, wall_before = cpu_seconds(recorder.pid), time.monotonic()
        rest = publisher.stdout.read()
        publisher.wait()
        cpu, wall = cpu_seconds(recorder.pid) - cpu_before, time.monotonic() - wall_before
    finally:
        recorder.send_signal(signal.SIGINT)
        recorder.wait(60)
    published = sum(int(line.split()[2]) for line in rest.splitlines() if line.startswith('published '))
    recorded = sum(len(topic) for topic in read_session(output).topics.values())
    steps = published / 5
    return (f'recorder CPU per step: {1e6 * cpu / steps:6.0f} us ({100 * cpu / wall:4.1f} % of a core) at '
            f'{steps / wall:.0f} steps/s; recorded {recorded} of {published} messages   [target <= 150 us]')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--rate', type=float, default=500.0)
    parser.add_argument('--seconds', type=float, default=10.0)
    parser.add_argument('--repeat', type=int, default=2)
    args = parser.parse_args()
    os.environ.pop('ROS_DOMAIN_ID', None)
    domain_id, domain_lock = claim_free_domain(default_domain_id())
    with domain_lock, tempfile.TemporaryDirectory(prefix='bench_recorder_') as tmp:
        env = ros_environment(domain_id=domain_id, log_dir=Path(tmp) / 'logs')
        print(f'{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f}; publisher at {args.rate:.0f} Hz')
        for _ in range(args.repeat):
            print(one_run(Path(tmp), env, args.rate, args.seconds))
    return 0


if __name__ == '__main__':
    sys.exit(main())
