"""The lockstep ceiling of this machine: a bare rclpy two-process ping-pong (prints figures; asserts nothing).

    .venv/bin/python benchmarks/ping_pong.py [--n 3] [--steps 5000] [--repeat 2] [--diagnostics] [--listener]

What a lockstep session could reach if the plant and the controller did nothing but exchange their messages: a
`source` process publishes sensor_msgs/JointState (n names and positions, a frame id, a stamp) on /joint_states and
an `echo` process answers each one with a std_msgs/Float64MultiArray of n values (a labelled layout dimension) on
/ninode_controller/commands; the source publishes the next state when the answer arrives. Both are reliable,
keep-last 1000 (the nodes' QoS) and spin an EventsExecutor through ninode_ros.ros.env.spin_until_done (the nodes'
executor and loop), each in a process of its own. Printed: round trips per second over --steps after 200 warm-up
round trips, and each side's CPU time per round trip (its process, every thread). bench_nodes.py runs it before
and after its lockstep runs and prints each lockstep figure as a ratio to their mean.

What the controller node publishes besides the command, measured apart: --diagnostics makes the echo also publish
the controller's three per-tick diagnostics after each answer (its state as a Float64MultiArray of 2n values, its
storage and its tick time as Float64, on the controller's topics, same QoS); --listener adds a third process that
subscribes to all five topics, as the recorder does (without it the diagnostics have no subscriber, as in a
lockstep session without recording).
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
DIAGNOSTIC_TOPICS = ('/ninode_controller/state', '/ninode_controller/storage', '/ninode_controller/tick_time')


def role(name: str, n: int, steps: int, diagnostics: bool = False, listener: bool = False) -> int:
    """Run one side of the ping-pong in this process (the source prints 'round trips per second: X')."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.task import Future
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

    from ninode_ros.ros.env import spin_until_done

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    rclpy.init()
    node = Node(f'ping_pong_{name}')
    done = Future()
    if name == 'listener':
        received = [0]

        def count(_message):
            received[0] += 1

        def finish_listening(_):
            print(f'listener received: {received[0]} messages', flush=True)
            done.set_result(True)
        for topic, message_type in ((STATE_TOPIC, JointState), (COMMAND_TOPIC, Float64MultiArray),
                                    *zip(DIAGNOSTIC_TOPICS, (Float64MultiArray, Float64, Float64))):
            node.create_subscription(message_type, topic, count, qos)
        node.create_subscription(Float64MultiArray, '/ping_pong/stop', finish_listening, qos)
    elif name == 'echo':
        publisher = node.create_publisher(Float64MultiArray, COMMAND_TOPIC, qos)
        command = Float64MultiArray()
        command.layout.dim = [MultiArrayDimension(label='bench', size=n, stride=n)]
        answered, cpu_started = [0], [0.0]
        if diagnostics:
            state_pub, storage_pub, tick_pub = (node.create_publisher(t, topic, qos) for t, topic in
                                                zip((Float64MultiArray, Float64, Float64), DIAGNOSTIC_TOPICS))
            controller_state, storage, tick_time = Float64MultiArray(), Float64(), Float64()
            controller_state.layout.dim = [MultiArrayDimension(label='bench', size=2 * n, stride=2 * n)]

        def answer(state):
            command.data = [-p for p in state.position]
            publisher.publish(command)
            if diagnostics:
                controller_state.data = list(state.position) * 2
                state_pub.publish(controller_state)
                storage.data = 0.5 * sum(p * p for p in state.position)
                storage_pub.publish(storage)
                tick_time.data = 1e-4
                tick_pub.publish(tick_time)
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
        readers = 2 if listener else 1
        while (publisher.get_subscription_count() < readers or stop.get_subscription_count() < readers
               or node.count_publishers(COMMAND_TOPIC) < 1):
            if time.monotonic() > deadline:
                print('the other processes did not connect within 60 s', flush=True)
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


def ping_pong(env: dict, n: int, steps: int, diagnostics: bool = False, listener: bool = False) -> tuple[float, dict]:
    """One ping-pong between two fresh processes with environment `env` (its ROS_DOMAIN_ID held by the caller):
    (round trips per second, {'source': us, 'echo': us} of CPU per round trip, the Python process of each side).
    diagnostics, listener: see the module docstring."""
    command = [sys.executable, str(Path(__file__).resolve()), '--n', str(n), '--steps', str(steps), '--role']
    helpers = [subprocess.Popen(command + ['echo'] + (['--diagnostics'] if diagnostics else []), env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)]
    if listener:
        helpers.append(subprocess.Popen(command + ['listener'], env=env, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True))
    try:
        source = command + ['source'] + (['--listener'] if listener else [])
        out = subprocess.run(source, env=env, capture_output=True, text=True, timeout=steps / 50 + 120)
    finally:
        helper_out = ''
        for helper in helpers:
            try:
                helper_out += helper.communicate(timeout=30)[0]
            except subprocess.TimeoutExpired:
                helper.kill()
                helper_out += helper.communicate()[0]
    text = out.stdout + helper_out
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
    parser.add_argument('--diagnostics', action='store_true',
                        help="the echo also publishes the controller's three per-tick diagnostics")
    parser.add_argument('--listener', action='store_true', help='a third process subscribes to every topic')
    parser.add_argument('--role', choices=('source', 'echo', 'listener'), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role:
        return role(args.role, args.n, args.steps, args.diagnostics, args.listener)
    os.environ.pop('ROS_DOMAIN_ID', None)
    domain_id, domain_lock = claim_free_domain(default_domain_id())
    with domain_lock, tempfile.TemporaryDirectory(prefix='ping_pong_') as tmp:
        env = ros_environment(domain_id=domain_id, log_dir=Path(tmp))
        print(f'{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f}; n = {args.n}; '
              f'diagnostics {"on" if args.diagnostics else "off"}; listener {"on" if args.listener else "off"}')
        for _ in range(args.repeat):
            rate, cpu = ping_pong(env, args.n, args.steps, args.diagnostics, args.listener)
            print(f'ping-pong JointState -> Float64MultiArray: {rate:.0f} round trips/s; CPU per round trip: source '
                  f'{cpu["source"]:.0f} us, echo {cpu["echo"]:.0f} us')
    return 0


if __name__ == '__main__':
    sys.exit(main())
