"""ROS 2 node `plant`: the MuJoCo C chain, stepped on a wall-clock schedule or in lockstep with a controller.

    plant --ros-args --params-file params/plant_3mass.yaml [-p mode:=lockstep] [-p duration:=10.0]

Parameters (the chain from the `chain.*` namespace of the params file; everything else optional)
  chain.masses, chain.k_linear, chain.k_cubic, chain.timestep, [chain.damping, chain.initial_positions,
  chain.initial_velocities]   the ChainDescription (plant_sim.chain.chain_from_dict validates it; a bad description
                              ends the process with exit code 2 and a message naming the field)
  mode                  'realtime' (default) or 'lockstep'
  real_time_factor      realtime mode: sim seconds per wall second (default 1.0); <= 0 steps as fast as possible
  command_topic         the force command topic (default /ninode_controller/commands)
  on_invalid_command    'hold' (default: keep applying the last valid command) or 'zero' (apply zero force)
  max_steps, duration   stop (exit 0) after this many steps / this many sim seconds; 0 = no limit (default)
  start_paused          start paused (default false); `~/set_pause false` starts stepping
  lockstep_resend_period  lockstep: wall seconds without an answer after which the state is published again (0.2)
  qos_depth             history depth of the reliable publishers and the command subscription (default 1000, so a
                        recorder that falls behind for a moment loses nothing)

Topics: publishes `/joint_states` (sensor_msgs/JointState: mass_1..mass_n, position, velocity, effort = the force
applied during the step that ended in this state, header.stamp = sim time) and `/clock` (rosgraph_msgs/Clock) after
every step and for the initial state; subscribes to `command_topic` (std_msgs/Float64MultiArray, one force per
joint in joint order). All reliable, keep-last `qos_depth` (a reliable publisher also serves best-effort
subscribers such as rclpy's /clock subscription).
Sim time = steps taken x timestep: it only moves forward, also across resets (a reset takes one timestep).

Commands: a command of the wrong length or with a NaN/inf entry is rejected -- counted, warned (throttled, 1/s) --
and never reaches MuJoCo; the plant applies the last valid command (`hold`) or zero (`zero`) instead. Before the
first valid command the applied force is zero.

Realtime mode: step k is due at start + k h / real_time_factor (steady clock). A timer steps every due step
(at most MAX_CATCH_UP at once; further backlog is dropped from the schedule and counted as slipped). Each step applies
the latest accepted command (zero-order hold).

Lockstep mode -- the handshake, deterministic and free of sleeps:
  1. The plant publishes state k (stamp t_k) and awaits its answer.
  2. The first command received while awaiting is the answer: the plant steps exactly once with it (a rejected
     answer steps with the `hold`/`zero` force instead, so the loop never deadlocks) and publishes state k+1.
     Commands that arrive while no answer is awaited are counted as unexpected and ignored.
  3. If no answer arrives within `lockstep_resend_period` s, state k is published again with the same stamp (it
     may have been sent before the controller's subscription matched). A lockstep controller must answer each
     stamp once; ninode_ros.controller_node ignores a repeated stamp.
  4. `~/set_pause true` takes effect at a step boundary: an answer that arrives while paused is kept and applied on
     resume. `~/reset` restores the initial state at a new stamp; an answer still in flight for the previous state
     is discarded when it arrives (forgotten at the next resend).
Services: `~/reset` (std_srvs/Trigger: back to the chain's initial state, zero command), `~/set_pause`
(std_srvs/SetBool: data=true pauses).
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from ninode_ros.ros_env import spin_until_done, stopped_by_signal
from plant_sim.chain import PLANT_NODE_NAME, ChainDescription, ChainDescriptionError, chain_from_dict
from plant_sim.mujoco_plant import MujocoPlant

MODES = ('realtime', 'lockstep')
INVALID_COMMAND_POLICIES = ('hold', 'zero')
CHAIN_FIELDS = ('masses', 'k_linear', 'k_cubic', 'damping', 'timestep', 'initial_positions', 'initial_velocities')
DEFAULT_COMMAND_TOPIC = '/ninode_controller/commands'
MAX_CATCH_UP = 25         # realtime: most steps taken in one timer callback to catch up with the schedule
WARN_PERIOD = 1.0         # s between repeated warnings of one kind
RCLError = _rclpy.RCLError


class PlantConfigError(ValueError):
    """A plant parameter that cannot work; the message names the parameter."""


def command_problem(data, n: int) -> str | None:
    """Why a command cannot be applied to an n-joint chain (None if it can): wrong length or a non-finite entry."""
    if len(data) != n:
        return f'{len(data)} values for {n} joints'
    bad = [i for i, x in enumerate(data) if not math.isfinite(x)]
    if bad:
        return f'non-finite force at joint(s) {bad}: {[data[i] for i in bad]}'
    return None


class PlantNode(Node):
    """The chain in MuJoCo C behind /joint_states, /clock and a force command topic.

    Guarantees: MuJoCo only ever receives finite forces of the right length; in lockstep exactly one step is taken per
    answered state (deterministic: the recorded states equal an offline rollout of the same commands); sim time only
    moves forward.
    """

    def __init__(self):
        super().__init__(PLANT_NODE_NAME)
        self.chain = self._declare_chain()
        self.mode = self._declare_choice('mode', 'realtime', MODES)
        self.on_invalid_command = self._declare_choice('on_invalid_command', 'hold', INVALID_COMMAND_POLICIES)
        self.real_time_factor = float(self._declare('real_time_factor', 1.0))
        self.command_topic = command_topic = self._declare('command_topic', DEFAULT_COMMAND_TOPIC)
        max_steps = self._declare('max_steps', 0)
        duration = float(self._declare('duration', 0.0))
        start_paused = self._declare('start_paused', False)
        self.resend_period = float(self._declare('lockstep_resend_period', 0.2))
        qos_depth = self._declare('qos_depth', 1000)
        if max_steps < 0:
            raise PlantConfigError(f'max_steps = {max_steps}: must be >= 0 (0 = no limit)')
        if not (math.isfinite(duration) and duration >= 0):
            raise PlantConfigError(f'duration = {duration}: must be >= 0 s (0 = no limit)')
        if not (math.isfinite(self.resend_period) and self.resend_period > 0):
            raise PlantConfigError(f'lockstep_resend_period = {self.resend_period}: must be > 0 s')
        if not math.isfinite(self.real_time_factor):
            raise PlantConfigError(f'real_time_factor = {self.real_time_factor}: must be finite')
        if qos_depth < 1:
            raise PlantConfigError(f'qos_depth = {qos_depth}: must be >= 1')
        limits = [x for x in (max_steps, round(duration / self.chain.timestep)) if x > 0]
        self.step_limit = min(limits) if limits else None

        self.plant = MujocoPlant(self.chain)
        self.n = self.chain.n
        self.command = np.zeros(self.n)      # the force applied at the next step
        self.applied = np.zeros(self.n)      # the force applied during the step that ended in the current state
        self.steps_taken = 0                 # all steps, across resets (what max_steps/duration count)
        self.sim_time_ticks = 0              # steps_taken + one per reset; sim time = sim_time_ticks * timestep
        self.rejected_commands = 0
        self.unexpected_commands = 0
        self.resends = 0
        self.slipped_steps = 0
        self.paused = True
        self.first_resume_wall = None
        self.finished = Future()
        # lockstep handshake state
        self.awaiting_answer = False
        self.answer_pending = False
        self.discard_next_command = False
        self.last_publish_wall = 0.0
        # realtime schedule
        self.wall_step = self.chain.timestep / self.real_time_factor if self.real_time_factor > 0 else 0.0
        self.schedule_start = 0.0
        self.scheduled_steps = 0

        qos = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self.joint_state_pub = self.create_publisher(JointState, '/joint_states', qos)
        self.clock_pub = self.create_publisher(ClockMsg, '/clock', qos)
        self.create_subscription(Float64MultiArray, command_topic, self.on_command, qos)
        self.create_service(Trigger, '~/reset', self.on_reset)
        self.create_service(SetBool, '~/set_pause', self.on_set_pause)
        self.joint_state = JointState()
        self.joint_state.name = self.chain.joint_names
        self.clock_msg = ClockMsg()

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.mode == 'realtime':
            self.step_timer = self.create_timer(self.wall_step, self.on_step_timer, clock=steady, autostart=False)
        else:
            self.create_timer(self.resend_period / 2, self.on_resend_timer, clock=steady)
        self.get_logger().info(
            f'{self.n}-mass chain {self.chain.content_hash()[:12]}, h = {self.chain.timestep} s, mode {self.mode}'
            + (f', real_time_factor {self.real_time_factor}' if self.mode == 'realtime' else '')
            + (f', stops after {self.step_limit} steps' if self.step_limit else '')
            + (f', command topic {command_topic}' if command_topic != DEFAULT_COMMAND_TOPIC else ''))
        if not start_paused:
            self.resume()

    # -- parameters ------------------------------------------------------------------------------------------------
    def _declare(self, name, default):
        return self.declare_parameter(name, default, ParameterDescriptor(read_only=True)).value

    def _declare_choice(self, name, default, choices):
        value = self._declare(name, default)
        if value not in choices:
            raise PlantConfigError(f'{name} = {value!r}: must be one of {list(choices)}')
        return value

    def _declare_chain(self) -> ChainDescription:
        fields = {}
        for name in CHAIN_FIELDS:
            # dynamic typing: `masses: [1, 2, 3]` (integers) is a valid chain, converted by chain_from_dict
            value = self.declare_parameter(f'chain.{name}', None, ParameterDescriptor(
                dynamic_typing=True, read_only=True, description=f'ChainDescription.{name}')).value
            if value is not None:
                fields[name] = value if isinstance(value, (bool, int, float, str)) else list(value)
        if not fields:
            raise ChainDescriptionError('no chain.* parameters: start the plant with '
                                        '--ros-args --params-file <plant params file>')
        return chain_from_dict(fields)

    # -- stepping --------------------------------------------------------------------------------------------------
    def publish_state(self) -> None:
        stamp = Duration(nanoseconds=round(self.sim_time_ticks * self.chain.timestep * 1e9)).to_msg()
        js = self.joint_state
        js.header.stamp.sec, js.header.stamp.nanosec = stamp.sec, stamp.nanosec
        js.position = self.plant.data.qpos.tolist()
        js.velocity = self.plant.data.qvel.tolist()
        js.effort = self.applied.tolist()
        self.joint_state_pub.publish(js)
        self.clock_msg.clock.sec, self.clock_msg.clock.nanosec = stamp.sec, stamp.nanosec
        self.clock_pub.publish(self.clock_msg)
        self.last_publish_wall = time.monotonic()

    def advance(self, force) -> None:
        """One step with `force` (already validated), then publish the new state; finish at the step limit."""
        self.plant.step(force)
        self.applied = np.array(force, float)
        self.steps_taken += 1
        self.sim_time_ticks += 1
        self.publish_state()
        if self.step_limit is not None and self.steps_taken >= self.step_limit:
            self.finish()
        elif self.mode == 'lockstep':
            self.awaiting_answer = True

    def finish(self) -> None:
        self.paused = True
        self.awaiting_answer = False
        if self.mode == 'realtime':
            self.step_timer.cancel()
        if not self.finished.done():
            wall = time.monotonic() - self.first_resume_wall if self.first_resume_wall else 0.0
            self.get_logger().info(f'done: {self.steps_taken} steps, sim time '
                                   f'{self.sim_time_ticks * self.chain.timestep:.6g} s, {wall:.3f} s wall since start'
                                   + (f' ({self.steps_taken / wall:.0f} steps/s)' if wall else ''))
            self.finished.set_result(self.steps_taken)

    def resume(self) -> None:
        if self.finished.done() or not self.paused:
            return
        self.paused = False
        self.first_resume_wall = self.first_resume_wall or time.monotonic()
        if self.mode == 'realtime':
            self.publish_state()
            self.schedule_start = time.monotonic()
            self.scheduled_steps = 0
            self.step_timer.reset()
        elif self.answer_pending:
            self.answer_pending = False
            self.advance(self.command)
        elif not self.awaiting_answer:
            self.publish_state()
            self.awaiting_answer = True

    def pause(self) -> None:
        self.paused = True
        if self.mode == 'realtime':
            self.step_timer.cancel()

    def on_step_timer(self) -> None:
        if self.paused:
            return
        if self.wall_step == 0.0:
            self.advance(self.command)
            return
        due = int((time.monotonic() - self.schedule_start) / self.wall_step) - self.scheduled_steps
        if due > MAX_CATCH_UP:
            self.slipped_steps += due - MAX_CATCH_UP
            self.scheduled_steps += due - MAX_CATCH_UP
            due = MAX_CATCH_UP
        for _ in range(due):
            self.scheduled_steps += 1
            self.advance(self.command)
            if self.paused:
                return

    def on_resend_timer(self) -> None:
        if self.paused or not self.awaiting_answer:
            return
        if time.monotonic() - self.last_publish_wall >= self.resend_period:
            self.resends += 1
            self.discard_next_command = False
            self.get_logger().info(f'no answer for {self.resend_period} s: state at step {self.steps_taken} '
                                   f'published again ({self.resends} resends)', throttle_duration_sec=WARN_PERIOD)
            self.publish_state()

    # -- commands and services -------------------------------------------------------------------------------------
    def accept_command(self, msg: Float64MultiArray) -> None:
        """Make msg the force applied from now on if it is valid; otherwise reject it (hold or zero)."""
        data = msg.data
        problem = command_problem(data, self.n)
        if problem is None:
            self.command = np.array(data, float)
            return
        self.rejected_commands += 1
        if self.on_invalid_command == 'zero':
            self.command = np.zeros(self.n)
        self.get_logger().warn(f'rejected command on {self.command_topic}: {problem} '
                               f'({self.rejected_commands} rejected so far; applying '
                               f'{"zero force" if self.on_invalid_command == "zero" else "the last valid command"})',
                               throttle_duration_sec=WARN_PERIOD)

    def on_command(self, msg: Float64MultiArray) -> None:
        if self.finished.done():
            return
        if self.mode == 'realtime':
            self.accept_command(msg)
            return
        if self.discard_next_command:
            self.discard_next_command = False
            return
        if not self.awaiting_answer:
            self.unexpected_commands += 1
            self.get_logger().warn(f'lockstep: command received while no state awaits an answer, ignored '
                                   f'({self.unexpected_commands} so far)', throttle_duration_sec=WARN_PERIOD)
            return
        self.awaiting_answer = False
        self.accept_command(msg)
        if self.paused:
            self.answer_pending = True
        else:
            self.advance(self.command)

    def on_reset(self, request, response):
        if self.finished.done():
            response.success, response.message = False, 'finished (step limit reached)'
            return response
        self.plant.reset()
        self.command = np.zeros(self.n)
        self.applied = np.zeros(self.n)
        self.sim_time_ticks += 1
        if self.mode == 'lockstep':
            self.discard_next_command = self.awaiting_answer
            self.awaiting_answer = False
            self.answer_pending = False
            if not self.paused:
                self.publish_state()
                self.awaiting_answer = True
        else:
            if not self.paused:
                self.publish_state()
                self.schedule_start = time.monotonic()
                self.scheduled_steps = 0
        response.success = True
        response.message = f'reset to the initial state at sim time {self.sim_time_ticks * self.chain.timestep:.6g} s'
        return response

    def on_set_pause(self, request, response):
        if self.finished.done():
            response.success, response.message = False, 'finished (step limit reached)'
            return response
        if request.data:
            self.pause()
        else:
            self.resume()
        response.success = True
        response.message = 'paused' if self.paused else 'running'
        return response

    def summary(self) -> str:
        return (f'plant: {self.steps_taken} steps, {self.rejected_commands} rejected commands, '
                f'{self.unexpected_commands} unexpected, {self.resends} resends, {self.slipped_steps} slipped')

    def flush(self, timeout: float = 0.5) -> None:
        """Wait (bounded) until every reliable subscriber acknowledged the last published messages."""
        for pub in (self.joint_state_pub, self.clock_pub):
            pub.wait_for_all_acked(Duration(seconds=timeout))


def main(args=None) -> int:
    try:
        rclpy.init(args=args)
    except RCLError as e:   # e.g. a params file rcl cannot parse (mixed int/float list)
        print(f'plant: error: {e}', file=sys.stderr)
        return 2
    node = None
    try:
        node = PlantNode()
        executor = EventsExecutor()
        executor.add_node(node)
        spin_until_done(executor, node.finished)
        if node.finished.done():
            node.flush()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ChainDescriptionError, PlantConfigError, InvalidParameterTypeException,
            InvalidParameterValueException) as e:
        print(f'plant: error: {e}', file=sys.stderr)
        return 2
    except Exception:
        if not stopped_by_signal():
            raise
    finally:
        if node is not None:
            print(node.summary(), file=sys.stderr, flush=True)
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
