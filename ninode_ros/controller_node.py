"""ROS 2 node `ninode_controller`: a controller file's certified controller, stepped at a fixed rate or in lockstep.

    controller --ros-args --params-file params/<controller>.yaml -p plant_params_file:=params/plant_3mass.yaml

The controller file (written by ninode_ros.param_file.save_controller) is a ROS 2 parameter file for this node.
Which file: the parameter `controller_file` if set; otherwise the one `--params-file` argument of the command line
that holds a `controller` section for `ninode_controller` (the usual case: the file is passed once, rclpy parses it
for `ros2 param`, and the node reads the same file with param_file.load_controller for the weights, hash and
certificate). The node declares `controller.type` (the family), `controller.content_hash`, `controller.format_version`,
`controller.config.*`, `controller.certificate.*` and `controller.plant.*` (read-only, so `ros2 param get/dump` show
what runs); a value given on the command line that disagrees with the file is refused.

Parameters
  controller_file       see above
  plant_params_file     the plant's parameter file: the certificate is checked against its eta, its content hash
                        against the one recorded in the controller file, its n and timestep against the controller
  plant_eta             the plant constant when there is no plant file (0 = unset); without either, the eta recorded
                        in the controller file (`controller.plant.eta`) is used, with a warning. A stiffness-scaled
                        NINODE (config.design_stiffness, math §1.8) is certified against the plant's stiffness matrix:
                        from plant_params_file, else the recorded `controller.plant.stiffness`; plant_eta is refused
  strict                refuse a plant whose content hash differs from the recorded one (default false: warn)
  require_certificate   refuse a controller without a certificate, i.e. lstm (default true)
  mode                  'realtime' (default): tick at rate_hz from the latest measurement held over the step, on
                        the steady clock, or with use_sim_time on sim time: one tick per period boundary crossed by
                        /clock (subscribed reliably; rclpy's own sim-time timers skip ticks);
                        'lockstep': exactly one step per new measurement (a repeated stamp is ignored)
  rate_hz               ticks per second (default 500); the step h = 1 / rate_hz (in lockstep with a plant file,
                        h = the plant timestep)
  measurement_timeout   s after which the last measurement is stale (default 0.05; sim time when use_sim_time)
  z                     constant extra input for controllers with z_dim > 0 (default zeros)
  state_topic           measurement topic (default /joint_states)
  qos_depth             history depth of the reliable publishers/subscription (default 1000)

Topics (all reliable): subscribes `state_topic` (sensor_msgs/JointState; positions matched to mass_1..mass_n by
name, or taken in order when names are empty); publishes `/ninode_controller/commands` (Float64MultiArray, one force
per joint), `/ninode_controller/state` (Float64MultiArray: x2 after the step), `/ninode_controller/storage`
(Float64: H2(x2)) and `/ninode_controller/tick_time` (Float64: compute seconds of the tick) on every tick.
Service `~/reset` (std_srvs/Trigger): x2 back to the initial state.

Guarantees: nothing runs unless the file validates (shapes, finite weights, hash, certificate against the plant
eta; exit code 2 and a message naming the numbers otherwise); the step is controllers.step, compiled once (AOT)
before the first tick; a stale (older than measurement_timeout), non-finite or wrong-size measurement gives zero
force (warned, 1/s) and does not advance x2, and control resumes with the next valid measurement; a published force
is always finite (a non-finite step result publishes zero and keeps x2).
At exit the node prints one line `controller: summary {json}` (ticks, late ticks, compute-time percentiles, ...).
"""
from __future__ import annotations

import collections
import json
import math
import sys
import time

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from ninode_ros.ros_env import spin_until_done, stopped_by_signal

NODE_NAME = 'ninode_controller'
MODES = ('realtime', 'lockstep')
WARN_PERIOD = 1.0
COMPUTE_TIMES_KEPT = 200_000   # compute-time percentiles are over the last this many ticks
RCLError = _rclpy.RCLError


class ControllerStartError(ValueError):
    """The controller cannot start: the message names the parameter, file or numbers at fault."""


def params_files_from_args(argv) -> list[str]:
    """The `--params-file` paths among the ROS arguments of a command line (in order)."""
    files, in_ros_args = [], False
    argv = list(argv)
    for i, arg in enumerate(argv):
        if arg == '--ros-args':
            in_ros_args = True
        elif arg == '--':
            in_ros_args = False
        elif in_ros_args and arg == '--params-file' and i + 1 < len(argv):
            files.append(argv[i + 1])
    return files


def controller_file_from_args(argv) -> str:
    """The single --params-file that holds a `controller` section for ninode_controller (ControllerStartError if
    there is none or more than one)."""
    from plant_sim.chain import ChainDescriptionError, load_yaml, ros_parameters
    candidates = []
    for path in params_files_from_args(argv):
        try:
            if 'controller' in ros_parameters(load_yaml(path), NODE_NAME, path):
                candidates.append(path)
        except ChainDescriptionError:
            continue
    if len(candidates) != 1:
        raise ControllerStartError(
            'no controller file: pass it as --ros-args --params-file <controller.yaml> (a file written by '
            'param_file.save_controller) or set the parameter controller_file' if not candidates else
            f'several --params-file arguments hold a controller ({candidates}); set controller_file to choose')
    return candidates[0]


def declared_config_parameters(params, metadata, section_extra: dict) -> dict:
    """The read-only parameters that describe the running controller: name -> value (as the file stores them)."""
    from ninode_ros import controllers
    out = {'controller.format_version': section_extra['format_version'], 'controller.type': params.kind,
           'controller.content_hash': metadata['content_hash']}
    for name, value in controllers.config_dict(params.config).items():
        out[f'controller.config.{name}'] = value
    for group in ('certificate', 'plant'):
        for name, value in (section_extra.get(group) or {}).items():
            out[f'controller.{group}.{name}'] = value
    return {k: v for k, v in out.items() if not (isinstance(v, list) and not v)}


def same_value(a, b) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b) and \
            all(same_value(x, y) for x, y in zip(a, b))
    return a == b


class ControllerNode(Node):
    """See the module docstring."""

    def __init__(self, argv=None):
        super().__init__(NODE_NAME)
        from ninode_ros.jax_config import configure_jax
        configure_jax()
        from ninode_ros import controllers
        from ninode_ros.certificate import describe, stiffness_scaled
        from ninode_ros.param_file import ControllerFileError, load_controller
        from plant_sim.chain import ChainDescriptionError, load_chain, load_yaml, ros_parameters
        from plant_sim.dynamics import plant_eta

        log = self.get_logger()
        controller_file = self._declare('controller_file', '')
        plant_file = self._declare('plant_params_file', '')
        eta_param = float(self._declare('plant_eta', 0.0))
        strict = self._declare('strict', False)
        require_certificate = self._declare('require_certificate', True)
        self.mode = self._declare('mode', 'realtime')
        rate_hz = float(self._declare('rate_hz', 500.0))
        self.measurement_timeout = float(self._declare('measurement_timeout', 0.05))
        z_param = self.declare_parameter('z', None, ParameterDescriptor(dynamic_typing=True, read_only=True)).value
        state_topic = self._declare('state_topic', '/joint_states')
        qos_depth = self._declare('qos_depth', 1000)
        if self.mode not in MODES:
            raise ControllerStartError(f'mode = {self.mode!r}: must be one of {list(MODES)}')
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ControllerStartError(f'rate_hz = {rate_hz}: must be positive')
        if not (math.isfinite(self.measurement_timeout) and self.measurement_timeout > 0):
            raise ControllerStartError(f'measurement_timeout = {self.measurement_timeout}: must be positive')
        if qos_depth < 1:
            raise ControllerStartError(f'qos_depth = {qos_depth}: must be >= 1')
        if not (math.isfinite(eta_param) and eta_param >= 0):
            raise ControllerStartError(f'plant_eta = {eta_param}: must be positive (or 0 = unset)')

        # -- the controller file, validated against the plant ------------------------------------------------------
        if not controller_file:
            controller_file = controller_file_from_args(sys.argv if argv is None else argv)
        self.controller_file = controller_file
        chain = None
        if plant_file:
            try:
                chain = load_chain(plant_file)
            except ChainDescriptionError as e:
                raise ControllerStartError(f'plant_params_file: {e}') from None
        try:
            params, metadata = load_controller(controller_file, plant=chain)
        except ControllerFileError as e:
            raise ControllerStartError(str(e)) from None
        section = ros_parameters(load_yaml(controller_file), NODE_NAME, controller_file)['controller']
        cert = metadata['certificate']
        stiffness = None          # the plant's stiffness matrix when there is no plant file (stiffness-scaled NINODE)
        if chain is not None:
            eta, eta_source = plant_eta(chain), f'plant_params_file {plant_file}'
            recorded = metadata['plant_hash']
            if recorded is not None and recorded != chain.content_hash():
                message = (f'plant {plant_file} (hash {chain.content_hash()[:12]}) is not the plant the controller '
                           f'was made for (hash {recorded[:12]})')
                if strict:
                    raise ControllerStartError(message + ' and strict is set')
                log.warn(message)
            elif recorded is None and strict:
                raise ControllerStartError(f'strict: {controller_file} records no plant hash to compare with')
        elif stiffness_scaled(params):
            if eta_param > 0:
                raise ControllerStartError(f'{controller_file}: a stiffness-scaled NINODE is certified against the '
                                           "plant's stiffness matrix, not plant_eta: set plant_params_file")
            if metadata['plant_stiffness'] is None:
                raise ControllerStartError(f'{controller_file}: a stiffness-scaled NINODE needs the plant\'s '
                                           'stiffness matrix: set plant_params_file (the file records none)')
            eta, stiffness = metadata['plant_eta'], metadata['plant_stiffness']
            eta_source = f'controller.plant.stiffness recorded in {controller_file}'
            log.warn('no plant_params_file: checking the certificate against the recorded plant stiffness matrix')
        elif eta_param > 0:
            eta, eta_source = eta_param, 'parameter plant_eta'
        elif metadata['plant_eta'] is not None:
            eta, eta_source = metadata['plant_eta'], f'controller.plant.eta recorded in {controller_file}'
            log.warn(f'no plant_params_file or plant_eta: checking the certificate against the recorded plant eta '
                     f'{eta}')
        else:
            raise ControllerStartError('no plant eta to check the certificate against: set plant_params_file or '
                                       'plant_eta')
        if strict and chain is None:
            raise ControllerStartError('strict needs plant_params_file (to compare the plant hash)')
        if params.kind in ('ninode', 'linear_ni', 'ppf'):
            if chain is not None:      # load_controller checked it against the plant already
                log.info(f'certificate holds: {describe(cert)} ({eta_source})')
            else:
                cert = self._check_certificate(params, eta, eta_source, stiffness)
        elif require_certificate:

            raise ControllerStartError(f'{controller_file}: a {params.kind} controller has no stability certificate; '
                                       'set require_certificate:=false to run it anyway')
        else:
            log.warn(f'{params.kind} controller: NO stability certificate (require_certificate is false)')
        self.certificate = cert
        self._declare_configuration(declared_config_parameters(params, metadata, section))

        n = params.config.n
        self.n = n
        self.joint_names = chain.joint_names if chain is not None else [f'mass_{i + 1}' for i in range(n)]
        if self.mode == 'lockstep' and chain is not None:
            if abs(1.0 / rate_hz - chain.timestep) > 1e-9 * chain.timestep:
                log.warn(f'lockstep: rate_hz = {rate_hz} ignored, h = the plant timestep {chain.timestep} s')
            self.h = chain.timestep
        else:
            self.h = 1.0 / rate_hz
        z_dim = getattr(params.config, 'z_dim', 0)
        if z_param is None:
            z = None if z_dim == 0 else np.zeros(z_dim)
        else:
            z = np.asarray(z_param, float)
            if z.shape != (z_dim,) or not np.all(np.isfinite(z)):
                raise ControllerStartError(f'z = {list(z_param)}: the controller needs {z_dim} finite extra inputs')
        self.z_dim = z_dim

        # -- compile the tick once (AOT) ----------------------------------------------------------------------------
        t0 = time.perf_counter()
        self.compiled_tick, self.x2_initial = controllers.compile_tick(params, self.h, z)
        x2_check, force_check, _ = self.compiled_tick(self.x2_initial, np.zeros(n))
        if not (np.all(np.isfinite(np.asarray(force_check))) and np.all(np.isfinite(np.asarray(x2_check)))):
            raise ControllerStartError(f'{controller_file}: the step from the rest state is not finite')
        self.x2 = self.x2_initial.copy()
        log.info(f'{params.kind} controller {metadata["content_hash"][:12]} from {controller_file}: n = {n}, '
                 f'state {self.x2.size}, h = {self.h} s, mode {self.mode}, step compiled in '
                 f'{time.perf_counter() - t0:.2f} s')

        # -- ROS interfaces ------------------------------------------------------------------------------------------
        qos = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self.command_pub = self.create_publisher(Float64MultiArray, '~/commands', qos)
        self.state_pub = self.create_publisher(Float64MultiArray, '~/state', qos)
        self.storage_pub = self.create_publisher(Float64, '~/storage', qos)
        self.tick_time_pub = self.create_publisher(Float64, '~/tick_time', qos)
        self.create_subscription(JointState, state_topic, self.on_measurement, qos)
        self.create_service(Trigger, '~/reset', self.on_reset)
        self.use_sim_time = self.get_parameter('use_sim_time').value
        self.zero_force = [0.0] * n
        self.latest_q = None          # last valid positions (np array)
        self.latest_stamp_ns = None   # its header stamp
        self.latest_received = None   # steady time (s) when it arrived
        self.last_answered_stamp = None
        self.last_problem = None
        self.stats = {'ticks': 0, 'zero_force_ticks': 0, 'invalid_measurements': 0, 'stale_ticks': 0,
                      'nonfinite_outputs': 0, 'repeated_stamps': 0, 'releases': 0, 'on_time_releases': 0,
                      'missed_releases': 0}
        self.compute_times = collections.deque(maxlen=COMPUTE_TIMES_KEPT)
        self.grid_start_ns = None     # wall-clock mode: scheduled time of release 0
        self.last_slot = -1
        self.zero_kind = None         # why the last ticks published zero force (None: they did not)
        self.zero_run = 0
        self.period_ns = round(1e9 / rate_hz)
        self.next_release_ns = None
        self.sim_now_ns = None
        if self.mode == 'realtime' and self.use_sim_time:
            # rclpy's sim-time timers skip ticks (its /clock subscription is best effort, depth 1; measured 5-60 %
            # lost): tick on a reliable /clock subscription instead, once per period boundary the clock crosses
            self.create_subscription(ClockMsg, '/clock', self.on_clock, qos)
        elif self.mode == 'realtime':
            self.timer = self.create_timer(1.0 / rate_hz, self.on_timer,
                                           clock=Clock(clock_type=ClockType.STEADY_TIME))

    # -- parameters ------------------------------------------------------------------------------------------------
    def _check_certificate(self, params, eta, eta_source, stiffness=None):
        from ninode_ros.certificate import CertificateError, check_certificate, describe
        try:
            cert = check_certificate(params, eta, stiffness)
        except CertificateError as e:
            against = f'eta = {eta}' if stiffness is None else 'the plant stiffness matrix'
            raise ControllerStartError(f'{self.controller_file}: certificate against {against} ({eta_source}) '
                                       f'fails: {e}') from None
        self.get_logger().info(f'certificate holds: {describe(cert)} ({eta_source})')
        return cert

    def _declare(self, name, default):
        return self.declare_parameter(name, default, ParameterDescriptor(read_only=True)).value

    def _declare_configuration(self, values: dict) -> None:
        for name, value in values.items():
            declared = self.declare_parameter(name, value, ParameterDescriptor(read_only=True)).value
            if not same_value(declared, value):
                raise ControllerStartError(f'parameter {name} = {declared!r} disagrees with {self.controller_file} '
                                           f'({value!r}); pass that file as --params-file')

    # -- measurements and ticks -----------------------------------------------------------------------------------
    def measurement_problem(self, msg: JointState):
        """(positions, None) for a usable measurement, or (None, why not)."""
        if msg.name and list(msg.name) != self.joint_names:
            if len(msg.name) != len(msg.position) or not set(self.joint_names) <= set(msg.name):
                return None, f'joints {list(msg.name)} do not cover the controller joints {self.joint_names}'
            index = {name: i for i, name in enumerate(msg.name)}
            q = np.array([msg.position[index[name]] for name in self.joint_names], float)
        else:
            if len(msg.position) != self.n:
                return None, f'{len(msg.position)} positions for {self.n} joints'
            q = np.array(msg.position, float)
        if not np.all(np.isfinite(q)):
            return None, f'non-finite position(s) {q.tolist()}'
        return q, None

    def on_measurement(self, msg: JointState) -> None:
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if self.mode == 'lockstep':
            if stamp_ns == self.last_answered_stamp:
                self.stats['repeated_stamps'] += 1
                return
            self.last_answered_stamp = stamp_ns
            q, problem = self.measurement_problem(msg)
            if problem is not None:
                self.stats['invalid_measurements'] += 1
                self.publish_zero(f'invalid measurement: {problem}')
            else:
                self.compute_and_publish(q)
            return
        q, problem = self.measurement_problem(msg)
        if problem is not None:
            self.stats['invalid_measurements'] += 1
            self.last_problem = problem
            self.latest_q = None
            return
        self.latest_q = q
        self.latest_stamp_ns = stamp_ns
        self.latest_received = time.monotonic()
        self.last_problem = None

    def on_clock(self, msg: ClockMsg) -> None:
        """use_sim_time: tick when sim time reaches the next release (period boundaries skipped are counted)."""
        now = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        self.sim_now_ns = now
        if self.next_release_ns is None:
            self.next_release_ns = now
        if now < self.next_release_ns - self.period_ns:     # the clock went back: start over
            self.next_release_ns = now
        if now < self.next_release_ns:
            return
        due = (now - self.next_release_ns) // self.period_ns + 1
        self.stats['missed_releases'] += due - 1
        self.next_release_ns += due * self.period_ns
        self.tick()

    def on_timer(self) -> None:
        """Wall-clock tick. Releases are the grid t0 + j * period (t0: the first tick's scheduled time, which is the
        rcl timer's own drift-free grid); release j is on time if a tick starts and publishes within [r_j, r_j+1)."""
        start = time.monotonic_ns()
        if self.grid_start_ns is None:
            self.grid_start_ns = start + self.timer.time_until_next_call() - self.period_ns
        slot = (start - self.grid_start_ns) // self.period_ns
        self.tick()
        if slot > self.last_slot and time.monotonic_ns() < self.grid_start_ns + (slot + 1) * self.period_ns:
            self.stats['on_time_releases'] += 1
        self.last_slot = max(self.last_slot, slot)
        self.stats['releases'] = self.last_slot + 1

    def tick(self) -> None:
        """One realtime tick from the latest measurement held (zero force if there is none, or it is stale)."""
        if self.latest_q is None:
            self.publish_zero(f'invalid measurement: {self.last_problem}' if self.last_problem
                              else 'no measurement yet')
        elif self.measurement_age() > self.measurement_timeout:
            self.stats['stale_ticks'] += 1
            self.publish_zero(f'stale measurement ({self.measurement_age():.3f} s old > measurement_timeout '
                              f'{self.measurement_timeout} s)')
        else:
            self.compute_and_publish(self.latest_q)

    def measurement_age(self) -> float:
        """Seconds since the measurement: sim time minus its stamp (use_sim_time), else wall time since arrival."""
        if self.use_sim_time:
            return (self.sim_now_ns - self.latest_stamp_ns) * 1e-9
        return time.monotonic() - self.latest_received

    def compute_and_publish(self, q) -> None:
        t0 = time.perf_counter()
        x2_next, force, h2 = self.compiled_tick(self.x2, q)
        force = np.asarray(force)
        x2_next = np.asarray(x2_next)
        compute = time.perf_counter() - t0
        if not (np.all(np.isfinite(force)) and np.all(np.isfinite(x2_next))):
            self.stats['nonfinite_outputs'] += 1
            self.publish_zero(f'the step gave a non-finite result (force {force.tolist()}); x2 kept')
            return
        self.x2 = x2_next
        self.command_pub.publish(Float64MultiArray(data=force.tolist()))
        if self.zero_kind is not None:
            self.get_logger().info(f'control resumed after {self.zero_run} zero-force ticks')
            self.zero_kind, self.zero_run = None, 0
        self.stats['ticks'] += 1
        self.compute_times.append(compute)
        self.state_pub.publish(Float64MultiArray(data=x2_next.tolist()))
        self.storage_pub.publish(Float64(data=float(h2)))
        self.tick_time_pub.publish(Float64(data=compute))

    def publish_zero(self, reason: str) -> None:
        """Publish zero force; warn at once when the reason changes, then at most once per WARN_PERIOD."""
        self.command_pub.publish(Float64MultiArray(data=self.zero_force))
        self.stats['ticks'] += 1
        self.stats['zero_force_ticks'] += 1
        self.zero_run += 1
        kind = reason.split(':')[0].split('(')[0].strip()
        if kind != self.zero_kind:
            self.zero_kind = kind
            self.get_logger().warn(f'zero force: {reason}')
        else:
            self.get_logger().warn(f'zero force: {reason} ({self.zero_run} ticks so far)',
                                   throttle_duration_sec=WARN_PERIOD)

    def on_reset(self, request, response):
        self.x2 = self.x2_initial.copy()
        response.success, response.message = True, 'controller state reset to x2 = 0'
        return response

    def summary(self) -> dict:
        """Counters and figures of the run. late_ticks: wall-clock releases not served on time; missed_releases:
        sim-time period boundaries without a tick; compute_*: the compiled step, over the last COMPUTE_TIMES_KEPT."""
        times = np.array(self.compute_times) if self.compute_times else np.zeros(1)
        out = dict(self.stats)
        wall_clock = self.mode == 'realtime' and not self.use_sim_time
        out.update({
            'mode': self.mode, 'h': self.h, 'use_sim_time': bool(self.use_sim_time),
            'late_ticks': out['releases'] - out['on_time_releases'],
            'compute_p50_s': float(np.percentile(times, 50)), 'compute_p99_s': float(np.percentile(times, 99)),
            'compute_max_s': float(times.max()),
            'on_time_fraction': (out['on_time_releases'] / out['releases'] if wall_clock and out['releases']
                                 else None),
        })
        return out


def main(args=None) -> int:
    try:
        rclpy.init(args=args)
    except RCLError as e:
        print(f'controller: error: {e}', file=sys.stderr)
        return 2
    node = None
    try:
        node = ControllerNode(args)
        executor = EventsExecutor()
        executor.add_node(node)
        spin_until_done(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ControllerStartError, InvalidParameterTypeException, InvalidParameterValueException) as e:
        print(f'controller: error: {e}', file=sys.stderr)
        return 2
    except Exception:
        if not stopped_by_signal():
            raise
    finally:
        if node is not None and hasattr(node, 'stats'):
            print(f'controller: summary {json.dumps(node.summary())}', file=sys.stderr, flush=True)
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
