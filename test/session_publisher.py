"""Test helper process: publishes the session topics with the QoS the real nodes use, for `--duration` seconds.

/joint_states (sensor data QoS, best effort) and /clock (best effort) at `--rate` Hz, /ninode_controller/commands
and the controller diagnostics (reliable) at the same rate. Message k carries values derived from k, so a test can
check every recorded value. The reliable publishers keep 1000 messages (the real controller keeps 10) so that a test
may demand that every message published after the recorder subscribed is recorded, even on a loaded machine.
Publishing starts once every topic has a subscriber ('subscribed' is printed); 'first second <n>' is printed when
the first second of publishing is over (n messages per topic so far), 'published <topic> <count>' per topic at the end.
"""
import argparse
import sys
import time

import rclpy
from builtin_interfaces.msg import Time
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

JOINTS = ['mass_1', 'mass_2', 'mass_3']


def joint_state(k: int) -> JointState:
    msg = JointState()
    msg.header.stamp = Time(sec=k // 1000, nanosec=(k % 1000) * 1_000_000)
    msg.name = JOINTS
    msg.position = [k + 0.25, -k - 0.5, k * 1e-3]
    msg.velocity = [k * 2.0, 0.125, -k * 1e-6]
    return msg


def command(k: int) -> Float64MultiArray:
    return Float64MultiArray(data=[k * 0.1, -k * 0.2, k * 0.3])


class SessionPublisher(Node):

    def __init__(self, rate: float, duration: float):
        super().__init__('session_publisher')
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = {
            '/joint_states': self.create_publisher(JointState, '/joint_states', qos_profile_sensor_data),
            '/clock': self.create_publisher(Clock, '/clock', QoSProfile(depth=1,
                                                                        reliability=ReliabilityPolicy.BEST_EFFORT)),
            '/ninode_controller/commands': self.create_publisher(Float64MultiArray, '/ninode_controller/commands',
                                                                 reliable),
            '/ninode_controller/state': self.create_publisher(Float64MultiArray, '/ninode_controller/state',
                                                              reliable),
            '/ninode_controller/storage': self.create_publisher(Float64, '/ninode_controller/storage', reliable),
        }
        self.counts = dict.fromkeys(self.pubs, 0)
        self.k = 0
        self.rate, self.duration = rate, duration
        self.end = None

    def start(self):
        self.started = time.monotonic()
        self.end = self.started + self.duration
        self.first_second_reported = False
        self.create_timer(1.0 / self.rate, self.tick)

    def tick(self):
        now = time.monotonic()
        if not self.first_second_reported and now - self.started >= 1.0:
            print(f'first second {self.k}', flush=True)
            self.first_second_reported = True
        if now > self.end:
            raise SystemExit
        k = self.k
        self.pubs['/joint_states'].publish(joint_state(k))
        self.pubs['/clock'].publish(Clock(clock=Time(sec=k // 1000, nanosec=(k % 1000) * 1_000_000)))
        self.pubs['/ninode_controller/commands'].publish(command(k))
        self.pubs['/ninode_controller/state'].publish(Float64MultiArray(data=[float(k)] * 4))
        self.pubs['/ninode_controller/storage'].publish(Float64(data=k * 0.5))
        for topic in self.counts:
            self.counts[topic] += 1
        self.k += 1


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument('--rate', type=float, default=200.0)
    parser.add_argument('--duration', type=float, default=2.0)
    parser.add_argument('--wait-for-subscribers', type=float, default=20.0,
                        help='wait up to this long for every topic to have a subscriber')
    args = parser.parse_args()
    rclpy.init()
    node = None
    try:
        node = SessionPublisher(args.rate, args.duration)
        deadline = time.monotonic() + args.wait_for_subscribers
        while (any(p.get_subscription_count() == 0 for p in node.pubs.values())
               and time.monotonic() < deadline):
            rclpy.spin_once(node, timeout_sec=0.05)
        print('subscribed', flush=True)
        node.start()
        rclpy.spin(node)
    except (SystemExit, KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            for topic, count in node.counts.items():
                print(f'published {topic} {count}', flush=True)
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
