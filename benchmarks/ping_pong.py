"""The lockstep ceiling of this machine: a bare rclpy two-process ping-pong (prints figures; asserts nothing).

    .venv/bin/python benchmarks/ping_pong.py [--n 3] [--steps 5000] [--repeat 2]

What a lockstep session could reach if the plant and the controller did nothing but exchange their messages: a
`source` process publishes sensor_msgs/JointState (n names and positions, a frame id, a stamp) on /joint_states and
an `echo` process answers each one with a std_msgs/Float64MultiArray of n values (a labelled layout dimension) on
/ninode_controller/commands; the source publishes the next state when the answer arrives. Both are reliable,
keep-last 1000 (the nodes' QoS) and spin an EventsExecutor through ninode_ros.ros.env.spin_until_done (the nodes'
executor and loop), each in a process of its own. Printed: round trips per second over --steps after 200 warm-up
round trips, and each side's CPU time per round trip (its process, every thread). bench_nodes.py runs it before
and after its lockstep runs and prints each lockstep figure as a ratio to their mean.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ninode_ros.ros.env import claim_free_domain, default_domain_id, ros_environment  # noqa: E402

WARM_UP = 200
STATE_TOPIC, COMMAND_TOPIC = '/joint_states', '/ninode_controller/commands'


def role(name: str, n: int, steps: int) -> int:
    """Run one side of the ping-pong in this process (the source prints 'round trips per second: X')."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.task import Future
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from ninode_ros.ros.env import spin_until_done

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    rclpy.init()
    node = Node(f'ping_pong_{name}')
    done = Future()
    if name == 'echo':
        publisher = node.create_publisher(Float64MultiArray, COMMAND_TOPIC, qos)
        command = Float64MultiArray()
        command.layout.dim = [MultiArrayDimension(label='bench', size=n, stride=n)]
        answered, cpu_started = [0], [0.0]

        def answer(state):
            command.data = [-p for p in state.position]
            publisher.publish(command)
            answered[0] += 1
            if answered[0] == WARM_UP:
                cpu_started[0] = time.process_time()

        def finish(_):
            cpu = time.process_time() - cpu_started[0]
            print(f'echo CPU per round trip: {1e6 * cpu / (answered[0] - WARM_UP):.0f} us', flush=True)
            done.set_result(True)
        node.create_subscription(JointState, STATE_TOPIC, answer, qos)
        node.create_subscription(Float64MultiArray, '/ping_pong/stop', finish, qos)
    else:
        publisher = node.create_publisher(JointState, STATE_TOPIC, qos)
        stop = node.create_publisher(Float64MultiArray, '/ping_pong/stop', qos)
        state = JointState()
        state.name = [f'q{i}' for i in range(n)]
        state.header.frame_id = 'bench'
        count, started, cpu_started = [0], [0.0], [0.0]

        def publish_state():
            state.header.stamp = node.get_clock().now().to_msg()
            state.position = [0.001 * count[0]] * n
            publisher.publish(state)

        def next_state(_command):
            count[0] += 1
            if count[0] == WARM_UP:
                started[0], cpu_started[0] = time.perf_counter(), time.process_time()
            if count[0] == WARM_UP + steps:
                print(f'round trips per second: {steps / (time.perf_counter() - started[0]):.0f}', flush=True)
                print(f'source CPU per round trip: {1e6 * (time.process_time() - cpu_started[0]) / steps:.0f} us',
                      flush=True)
                stop.publish(Float64MultiArray())
                done.set_result(True)
                return
            publish_state()
        node.create_subscription(Float64MultiArray, COMMAND_TOPIC, next_state, qos)
        deadline = time.monotonic() + 60
        while (publisher.get_subscription_count() < 1 or stop.get_subscription_count() < 1
               or node.count_publishers(COMMAND_TOPIC) < 1):
            if time.monotonic() > deadline:
                print('the echo process did not connect within 60 s', flush=True)
                return 1
            time.sleep(0.05)
        time.sleep(0.5)          # the echo's command publisher matched to our subscription too
        publish_state()
    executor = EventsExecutor()
    executor.add_node(node)
    spin_until_done(executor, done)
    time.sleep(0.2)              # the stop message goes out before the process ends
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def ping_pong(env: dict, n: int, steps: int) -> tuple[float, dict]:
    """One ping-pong between two fresh processes with environment `env` (its ROS_DOMAIN_ID held by the caller):
    (round trips per second, {'source': us, 'echo': us} of CPU per round trip, the Python process of each side)."""
    command = [sys.executable, str(Path(__file__).resolve()), '--n', str(n), '--steps', str(steps), '--role']
    echo = subprocess.Popen(command + ['echo'], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out = subprocess.run(command + ['source'], env=env, capture_output=True, text=True, timeout=steps / 50 + 120)
    finally:
        try:
            echo_out = echo.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            echo.kill()
            echo_out = echo.communicate()[0]
    text = out.stdout + echo_out
    figures = {line.split(': ')[0]: float(line.split(': ')[1].split()[0]) for line in text.splitlines()
               if ': ' in line}
    names = ('round trips per second', 'source CPU per round trip', 'echo CPU per round trip')
    if out.returncode != 0 or not all(name in figures for name in names):
        raise RuntimeError(f'ping-pong failed (exit {out.returncode}): {(text + out.stderr).strip()[-500:]}')
    return figures[names[0]], {'source': figures[names[1]], 'echo': figures[names[2]]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--n', type=int, default=3, help='positions per message (default 3)')
    parser.add_argument('--steps', type=int, default=5000, help='timed round trips (default 5000)')
    parser.add_argument('--repeat', type=int, default=2)
    parser.add_argument('--role', choices=('source', 'echo'), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role:
        return role(args.role, args.n, args.steps)
    os.environ.pop('ROS_DOMAIN_ID', None)
    domain_id, domain_lock = claim_free_domain(default_domain_id())
    with domain_lock, tempfile.TemporaryDirectory(prefix='ping_pong_') as tmp:
        env = ros_environment(domain_id=domain_id, log_dir=Path(tmp))
        print(f'{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f}; n = {args.n}')
        for _ in range(args.repeat):
            rate, cpu = ping_pong(env, args.n, args.steps)
            print(f'ping-pong JointState -> Float64MultiArray: {rate:.0f} round trips/s; CPU per round trip: source '
                  f'{cpu["source"]:.0f} us, echo {cpu["echo"]:.0f} us')
    return 0


if __name__ == '__main__':
    sys.exit(main())
