"""ROS 2 node `ninode_controller`: a controller file's certified controller, stepped at a fixed rate or in lockstep.

    controller --ros-args --params-file params/<controller>.yaml -p plant_params_file:=params/plant_3mass.yaml

The controller file (written by ninode_ros.files.controller_file.save_controller) is a ROS 2 parameter file for this
node.
Which file: the parameter `controller_file` if set; otherwise the one `--params-file` argument of the command line
that holds a `controller` section for `ninode_controller` (the usual case: the file is passed once, rclpy parses it
for `ros2 param`, and the node reads the same file with controller_file.load_controller for the weights, hash and
certificate). The node declares `controller.type` (the family), `controller.content_hash`, `controller.format_version`,
`controller.config.*`, `controller.certificate.*` and `controller.plant.*` (read-only, so `ros2 param get/dump` show
what runs); a value given on the command line that disagrees with the file is refused.

Parameters (all read-only: they act at start; declared from CONTROLLER_PARAMETERS, so `ros2 param describe` shows
each one's description). A parameter override this node does not know, outside the controller file's
`controller.*` tables (read by controller_file.load_controller), e.g. `mdoe` or `plant_params_fil`, ends the process
with exit code 2 and one line naming it (qos_overrides.* are allowed).
  use_sim_time          (rclpy's; read-only here) realtime ticks on /clock instead of the steady clock
  controller_file       see above; reads the file that runs, also when it came by --params-file
  plant_params_file     the plant's parameter file: the certificate is checked against its eta, its content hash
                        against the one recorded in the controller file, its n and timestep against the controller;
                        the plant report must describe this chain (same content hash)
  plant_eta             the plant constant when there is no plant file (0 = unset); without either, the eta recorded
                        in the controller file (`controller.plant.eta`) is used, with a warning. A stiffness-scaled
                        NINODE (config.design_stiffness, docs/model.md §5) is certified against the plant's
                        stiffness matrix: from plant_params_file, else the recorded `controller.plant.stiffness`;
                        plant_eta is refused
  strict                refuse a plant whose content hash differs from the recorded one (default false: warn)
  require_certificate   refuse a controller without a certificate, i.e. lstm (default true)
  mode                  'realtime' (default): tick at rate_hz from the latest measurement held over the step, on
                        the steady clock, or with use_sim_time on sim time: one tick per period boundary crossed by
                        /clock (subscribed reliably; rclpy's own sim-time timers skip ticks);
                        'lockstep': exactly one step per new measurement (a repeated stamp is ignored)
  rate_hz               ticks per second (default 500, at most 1e6); the step h = 1 / rate_hz (in lockstep with a
                        plant file, h = the plant timestep)
  measurement_timeout   s after which the last measurement is stale (default 0.05; sim time when use_sim_time)
  z                     constant extra input for controllers with z_dim > 0 (default zeros)
  state_topic           measurement topic (default /joint_states)
  qos_depth             history depth of the reliable publishers/subscription (default 1000, at most 100 000)
  session_id            the session (default '': none). Non-empty: only JointStates with header.frame_id equal to it
                        are used (others counted as foreign_measurements), and commands and state are published with
                        layout.dim = [MultiArrayDimension(label=session_id, size=len, stride=len)] (empty layout
                        without a session). At most 256 characters.
  require_plant_report  (default true) apply no force until a plant report of this session matched, see below;
                        false: control starts at once (warned; for plants that publish no report), and a report
                        that arrives is still checked
  max_abs_position      m (default DEFAULT_MAX_ABS_POSITION = 1000: the paper's chain moves a few metres, so a
                        reading beyond 1 km is a sensor fault or forged); a measurement with a |position| beyond it
                        is invalid (zero force). inf: no bound beyond finiteness

The plant report (plant_sim.plant_report, topic /plant/description, subscribed reliable + transient local so a report
published before the controller started arrives too): a report whose session_id is non-empty and not this node's is
foreign (ignored, counted); an invalid one is ignored, logged and counted. A report of this session must describe
the plant the controller is certified for: with plant_params_file, the same chain (plant_report.mismatch); without,
the certificate must hold against the reported eta (and stiffness matrix for a stiffness-scaled NINODE). Until one
matched, no control is applied: lockstep does not answer a state (the plant publishes it again every
lockstep_resend_period, so the loop starts with the first state after the report, deterministically), realtime
publishes zero force. Realtime publishes nothing before its first measurement (the plant applies zero force until
its first valid command; a plant with wait_for_controller starts stepping half a period after it). A report that
does not match -- at any time -- is logged as an error naming both plants, zero
force is published, and the node exits with code 2 and `controller: error: plant report: ...`.

Topics (all reliable): subscribes `state_topic` (sensor_msgs/JointState; positions matched to mass_1..mass_n by
name, or taken in order when names are empty); publishes `/ninode_controller/commands` (Float64MultiArray, one force
per joint), `/ninode_controller/state` (Float64MultiArray: x2 after the step), `/ninode_controller/storage`
(Float64: H2(x2)) and `/ninode_controller/tick_time` (Float64: compute seconds of the tick) on every tick.
Service `~/reset` (std_srvs/Trigger): x2 back to the initial state.

The controller report (ninode_ros.interface.CONTROLLER_REPORT_TOPIC = /ninode_controller/report, std_msgs/String
JSON, reliable + transient local, depth 1; parsed by ros.env.parse_controller_report): how this controller runs --
{format: 1, session_id, mode, h, rate_hz, use_sim_time, z (list or null), type, content_hash, plant_hash,
controller_file}. Published once, when the controller is ready to control: the step compiled, the plant report
matched (or require_plant_report is false), and its command publisher and measurement subscription are matched
with a peer. A plant with wait_for_controller takes no step before it; the recorder writes its mode, h and z into
the session's custom_data (what replay --verify recomputes the commands with).

What the node decides before it touches ROS (parameter ranges, which files, plant constant, certificate, h, z) is
ninode_ros.files.controller_setup.controller_setup, a pure function of the parameter values.

Guarantees: nothing runs unless the file validates (shapes, finite weights, hash, certificate against the plant
eta; exit code 2 and a message naming the numbers otherwise) and, with require_plant_report, the running plant's
report matched; the step is controllers.step, compiled once (AOT) before the first tick; a stale (older than
measurement_timeout), non-finite, implausible (beyond max_abs_position), wrong-size or duplicate-name measurement
gives zero force (warned, 1/s) and does not advance x2, and control resumes with the next valid measurement; a
measurement stamped before the last one used is not used (old_stamps), nor, with use_sim_time, one stamped more
than one period after the sim clock (future_stamps); every published number is finite (a non-finite step result
publishes zero force and keeps x2; a non-finite H2 is not published, counted as nonfinite_storage).
At exit the node prints one line `controller: summary {json}` (ticks, late ticks, compute-time percentiles, counts of
the measurements and reports not used, ...). Exit codes: 0, or 2 for a refusal (one line `controller: error: ...`).
"""
from __future__ import annotations

import collections
import dataclasses
import json
import math
import sys
import time

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, MultiArrayLayout, String
from std_srvs.srv import Trigger

from ninode_ros.files.controller_file import ControllerFileError, controller_section
from ninode_ros.files.controller_setup import (
    DEFAULT_MAX_ABS_POSITION,
    NO_CONTROLLER_FILE,
    ControllerSettings,
    ControllerSetupError,
    controller_setup,
)
from ninode_ros.interface import (
    CLOCK_TOPIC,
    CONTROLLER_NODE,
    CONTROLLER_REPORT_TOPIC,
    JOINT_STATES_TOPIC,
    PLANT_REPORT_TOPIC,
)
from ninode_ros.model import controllers
from ninode_ros.model.certificate import CertificateError, check_certificate
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.ros.env import (
    ParameterSpec,
    declare_parameter_table,
    describe_unknown,
    run_node,
    topic_name_problem,
    unknown_parameter_overrides,
)
from ninode_ros.sessions.controller_report import CONTROLLER_REPORT_FORMAT
from plant_sim.parameter_file import params_files_from_args
from plant_sim.plant_report import PlantReport, PlantReportError, mismatch

NODE_NAME = CONTROLLER_NODE
WARN_PERIOD = 1.0
COMPUTE_TIMES_KEPT = 200_000   # compute-time percentiles are over the last this many ticks
REPORT_QUEUE_DEPTH = 10             # reports kept for the callback: one per plant on the domain
# Parameter overrides allowed without a declaration: the controller file's own tables (read by
# controller_file.load_controller) and rclpy's QoS overrides.
ALLOWED_EXTRA_PARAMETER_PREFIXES = ('controller.', 'qos_overrides.')
EXIT_REFUSED = 2
READY_CHECK_PERIOD = 0.02           # s between checks whether the controller is ready to report so

# Every parameter of the node (all read-only: they act at start). The module docstring describes each at length.
CONTROLLER_PARAMETERS = (
    ParameterSpec('controller_file', '', 'the controller file that runs (default: the --params-file holding a '
                  'controller section)'),
    ParameterSpec('plant_params_file', '', 'the plant parameter file the certificate is checked on'),
    ParameterSpec('plant_eta', 0.0, 'plant constant eta when there is no plant file (0 = unset)'),
    ParameterSpec('strict', False, 'refuse a plant whose hash differs from the recorded one'),
    ParameterSpec('require_certificate', True, 'refuse a controller without a certificate (lstm)'),
    ParameterSpec('mode', 'realtime', "'realtime' (tick at rate_hz) or 'lockstep' (one step per new measurement)"),
    ParameterSpec('rate_hz', 500.0, 'ticks per second; h = 1 / rate_hz (lockstep with a plant file: its timestep)'),
    ParameterSpec('measurement_timeout', 0.05, 's after which the last measurement is stale (zero force)'),
    ParameterSpec('z', None, 'constant extra input (default zeros)', dynamic_typing=True),
    ParameterSpec('state_topic', JOINT_STATES_TOPIC, 'measurement topic (sensor_msgs/JointState)'),
    ParameterSpec('qos_depth', 1000, 'history depth of the publishers and the subscription'),
    ParameterSpec('session_id', '', 'session: JointState frame_id used, command label sent; at most 256 characters'),
    ParameterSpec('require_plant_report', True, 'apply no force before the plant report matched the certified plant'),
    ParameterSpec('max_abs_position', DEFAULT_MAX_ABS_POSITION, 'm; a measured |position| beyond it is invalid'),
)
USE_SIM_TIME_DESCRIPTION = ('read-only: realtime ticks once per period of /clock (sim time) instead of the steady '
                            'clock; lockstep checks measurement stamps against it')


class ControllerStartError(ValueError):
    """The controller cannot start: the message names the parameter, file or numbers at fault."""


def controller_file_from_args(argv) -> str:
    """The single --params-file that holds a `controller` section for ninode_controller (ControllerStartError if
    there is none or more than one)."""
    candidates = []
    for path in params_files_from_args(argv):
        try:
            controller_section(path)
        except ControllerFileError:
            continue
        candidates.append(path)
    if len(candidates) != 1:
        raise ControllerStartError(
            NO_CONTROLLER_FILE if not candidates else
            f'several --params-file arguments hold a controller ({candidates}); set controller_file to choose')
    return candidates[0]


def same_value(a, b) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b) and \
            all(same_value(x, y) for x, y in zip(a, b))
    return a == b


class ControllerNode(Node):
    """See the module docstring."""

    def __init__(self, argv=None):
        """ROS work only: declare the parameters, hand their values to files.controller_setup.controller_setup (which
        checks them and decides controller, plant constant, certificate, h and z; ControllerSetupError becomes
        ControllerStartError with the same message), log its lines, declare the controller's read-only parameters,
        compile the step and create the topics, service and timers."""
        super().__init__(NODE_NAME)
        configure_jax()

        log = self.get_logger()
        argv = sys.argv if argv is None else argv
        # controller_file reads the file that runs: the default is the --params-file holding the controller
        table = [dataclasses.replace(spec, default=self._controller_file_default(argv))
                 if spec.name == 'controller_file' else spec for spec in CONTROLLER_PARAMETERS]
        p = declare_parameter_table(self, table, USE_SIM_TIME_DESCRIPTION)
        state_topic, require_plant_report = p['state_topic'], p['require_plant_report']
        self._refuse_unknown_parameters()
        if problem := topic_name_problem(self, 'state_topic', state_topic):
            raise ControllerStartError(problem)
        controller_file, controller_file_problem = p['controller_file'], ''
        if not controller_file:
            try:
                controller_file = controller_file_from_args(argv)
            except ControllerStartError as e:     # refused by controller_setup, after the parameter checks
                controller_file_problem = str(e)
        settings = ControllerSettings(
            controller_file=controller_file, plant_params_file=p['plant_params_file'],
            plant_eta=float(p['plant_eta']), strict=p['strict'], require_certificate=p['require_certificate'],
            mode=p['mode'], rate_hz=float(p['rate_hz']), measurement_timeout=float(p['measurement_timeout']),
            z=p['z'], qos_depth=p['qos_depth'], session_id=p['session_id'],
            max_abs_position=float(p['max_abs_position']), controller_file_problem=controller_file_problem)
        try:
            setup = controller_setup(settings)
        except ControllerSetupError as e:
            self._log_lines(e.log)
            raise ControllerStartError(str(e)) from None
        self._log_lines(setup.log)
        self.setup = setup
        self.mode, self.rate_hz = settings.mode, settings.rate_hz
        self.measurement_timeout, self.max_abs_position = settings.measurement_timeout, settings.max_abs_position
        self.session_id = settings.session_id
        self.controller_file = setup.controller_file
        self.certificate = setup.certificate
        self._declare_configuration(setup.config_parameters)
        # what a plant report is checked against (check_plant_report)
        self.params = params = setup.params
        self.plant_chain = setup.chain
        self.plant_file = setup.plant_file
        self.certified_against = (setup.eta, setup.eta_source)
        self.certified_kind = setup.certified_kind
        self.recorded_plant_hash = setup.recorded_plant_hash
        self.stiffness_scaled = setup.stiffness_scaled
        self.n = n = setup.n
        self.joint_names = list(setup.joint_names)
        self.h, self.z_dim, self.z = setup.h, setup.z_dim, setup.z
        self.content_hash = setup.content_hash

        # -- compile the tick once (AOT); the finite-step check needs the compiled step, so it stays here ----------
        t0 = time.perf_counter()
        self.compiled_tick, self.x2_initial = controllers.compile_tick(params, self.h, self.z)
        x2_check, force_check, _ = self.compiled_tick(self.x2_initial, np.zeros(n))
        if not (np.all(np.isfinite(np.asarray(force_check))) and np.all(np.isfinite(np.asarray(x2_check)))):
            raise ControllerStartError(f'{self.controller_file}: the step from the rest state is not finite')
        self.x2 = self.x2_initial.copy()
        log.info(f'{params.kind} controller {self.content_hash[:12]} from {self.controller_file}: n = {n}, '
                 f'state {self.x2.size}, h = {self.h} s, mode {self.mode}, step compiled in '
                 f'{time.perf_counter() - t0:.2f} s')

        # -- ROS interfaces ------------------------------------------------------------------------------------------
        qos = QoSProfile(depth=settings.qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self.command_pub = self.create_publisher(Float64MultiArray, '~/commands', qos)
        self.state_pub = self.create_publisher(Float64MultiArray, '~/state', qos)
        self.storage_pub = self.create_publisher(Float64, '~/storage', qos)
        self.tick_time_pub = self.create_publisher(Float64, '~/tick_time', qos)
        self.measurement_sub = self.create_subscription(JointState, state_topic, self.on_measurement, qos)
        self.report_pub = self.create_publisher(String, CONTROLLER_REPORT_TOPIC, QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        report_qos = QoSProfile(depth=REPORT_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(String, PLANT_REPORT_TOPIC, self.on_plant_report, report_qos)
        self.create_service(Trigger, '~/reset', self.on_reset)
        self.use_sim_time = self.get_parameter('use_sim_time').value
        self.command_layout = self._session_layout(n)
        self.state_layout = self._session_layout(self.x2.size)
        self.zero_command = Float64MultiArray(layout=self.command_layout, data=[0.0] * n)
        self.latest_q = None          # last valid positions (np array)
        self.measurement_seen = False  # realtime: a measurement of this session arrived (ticks publish from then on)
        self.latest_stamp_ns = None   # its header stamp
        self.latest_received = None   # steady time (s) when it arrived
        self.last_used_stamp_ns = None   # stamp of the last measurement used (lockstep: answered)
        self.last_problem = None
        self.require_plant_report = require_plant_report
        self.plant_report = None      # the accepted PlantReport
        self.control_enabled = not require_plant_report   # False until a plant report matched (or after a mismatch)
        self.failure = None           # why the node stopped (a plant report that does not match), or None
        self.finished = Future()      # done when the node must stop
        self.next_warning = {}        # kind -> monotonic time before which it is not logged again
        self.stats = {'ticks': 0, 'zero_force_ticks': 0, 'invalid_measurements': 0, 'stale_ticks': 0,
                      'nonfinite_outputs': 0, 'nonfinite_storage': 0, 'repeated_stamps': 0, 'old_stamps': 0,
                      'future_stamps': 0, 'foreign_measurements': 0, 'measurements_before_report': 0,
                      'plant_reports': 0, 'foreign_reports': 0, 'invalid_reports': 0,
                      'releases': 0, 'on_time_releases': 0, 'missed_releases': 0}
        self.compute_times = collections.deque(maxlen=COMPUTE_TIMES_KEPT)
        self.grid_start_ns = None     # wall-clock mode: scheduled time of release 0
        self.last_slot = -1
        self.zero_kind = None         # why the last ticks published zero force (None: they did not)
        self.zero_run = 0
        self.period_ns = round(1e9 / self.rate_hz)
        self.h_ns = round(self.h * 1e9)   # one period of the loop: the future-stamp tolerance with use_sim_time
        self.next_release_ns = None
        self.sim_now_ns = None
        if self.use_sim_time:
            # rclpy's sim-time timers skip ticks (its /clock subscription is best effort, depth 1; measured 5-60 %
            # lost): realtime ticks on a reliable /clock subscription instead, once per period boundary the clock
            # crosses; in lockstep the subscription only gives the sim time the measurement stamps are checked on
            self.create_subscription(ClockMsg, CLOCK_TOPIC, self.on_clock, qos)
        self.timer = None             # the wall-clock tick timer (realtime without use_sim_time)
        if self.mode == 'realtime' and not self.use_sim_time:
            self.timer = self.create_timer(1.0 / self.rate_hz, self.on_timer,
                                           clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.ready_reported = False   # the controller report (ready) was published
        self.ready_timer = self.create_timer(READY_CHECK_PERIOD, self.report_when_ready,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        if not require_plant_report:
            log.warn(f'require_plant_report is false: control starts without a plant report on {PLANT_REPORT_TOPIC}, '
                     'so nothing checks that the running plant is the certified one (a report that arrives is '
                     'still checked)')
        else:
            log.info(f'waiting for the plant report on {PLANT_REPORT_TOPIC} before applying any force')

    # -- parameters ------------------------------------------------------------------------------------------------
    def _log_lines(self, lines) -> None:
        """Log controller_setup's (level, line) pairs, in order (one call site per severity: rclpy refuses a call
        site whose severity changes)."""
        log = self.get_logger()
        for level, line in lines:
            if level == 'warn':
                log.warn(line)
            else:
                log.info(line)

    def _controller_file_default(self, argv) -> str:
        """The default of controller_file: the single --params-file holding a controller section ('' when there is
        none or several -- the reason is kept and raised if controller_file is not set either)."""
        self.controller_file_problem = None
        if 'controller_file' in self._parameter_overrides:
            return ''
        try:
            return controller_file_from_args(argv)
        except ControllerStartError as e:
            self.controller_file_problem = e
            return ''

    def _refuse_unknown_parameters(self) -> None:
        """ControllerStartError naming the first parameter override (-p or params file) that this node does not
        declare; names under `controller.` belong to the controller file and are read by its loader."""
        unknown = unknown_parameter_overrides(self, ALLOWED_EXTRA_PARAMETER_PREFIXES)
        if unknown:
            raise ControllerStartError(describe_unknown(unknown, self._parameters, ' and controller.* from the file'))

    def _declare_configuration(self, values: dict) -> None:
        for name, value in values.items():
            what = name.removeprefix('controller.').replace('.', ' ')
            declared = self.declare_parameter(name, value, ParameterDescriptor(
                read_only=True, description=f'{what}, as the running controller file records it')).value
            if not same_value(declared, value):
                raise ControllerStartError(f'parameter {name} = {declared!r} disagrees with {self.controller_file} '
                                           f'({value!r}); pass that file as --params-file')

    def _session_layout(self, size: int) -> MultiArrayLayout:
        """The layout of a published array: one dimension labelled with the session id, or none without one."""
        if not self.session_id:
            return MultiArrayLayout()
        return MultiArrayLayout(dim=[MultiArrayDimension(label=self.session_id, size=size, stride=size)])

    def _warn_due(self, kind: str) -> bool:
        """Whether a message of this kind may be logged now (at most once per WARN_PERIOD); checked before the
        message is formatted."""
        now = time.monotonic()
        if now < self.next_warning.get(kind, 0.0):
            return False
        self.next_warning[kind] = now + WARN_PERIOD
        return True

    # -- the plant report -------------------------------------------------------------------------------------------
    def on_plant_report(self, msg: String) -> None:
        """Check a plant report: a foreign one (another non-empty session_id) is ignored, an invalid one ignored and
        logged; one of this session that is not the certified plant stops the node (exit 2). The first matching one
        starts the control."""
        if self.failure is not None:
            return
        try:
            report = PlantReport.from_json(msg.data)
        except PlantReportError as e:
            self.stats['invalid_reports'] += 1
            if self._warn_due('invalid report'):
                self.get_logger().error(f'ignored an invalid message on {PLANT_REPORT_TOPIC}: {e}')
            return
        if report.session_id and report.session_id != self.session_id:
            self.stats['foreign_reports'] += 1
            if self._warn_due('foreign report'):
                self.get_logger().info(f'ignored the plant report of session {report.session_id!r} '
                                       f'({self.stats["foreign_reports"]} foreign so far)')
            return
        self.stats['plant_reports'] += 1
        problem = self.plant_report_problem(report)
        if problem is not None:
            self.fail(f'plant report: {problem}')
            return
        if self.plant_report is None or self.plant_report.content_hash != report.content_hash:
            self.get_logger().info(f'plant report: the running plant {report.content_hash[:12]} (eta = '
                                   f'{report.eta:.6g}, force_limit {report.force_limit:.6g} N) is the certified one; '
                                   'control starts')
        self.plant_report = report
        self.control_enabled = True

    def plant_report_problem(self, report: PlantReport) -> str | None:
        """Why the reported plant is not one this controller is certified for (None when it is): with a plant file,
        the same chain (content hash, n); without one, the certificate re-checked against the reported eta (and
        stiffness matrix for a stiffness-scaled NINODE)."""
        eta, eta_source = self.certified_against
        if self.plant_chain is not None:
            why = mismatch(report, self.plant_chain)
            return None if why is None else f'{why} (the chain of plant_params_file {self.plant_file})'
        if report.chain.n != self.n:
            return f'the plant simulates {report.chain.n} masses, the controller drives {self.n}'
        if self.certified_kind:
            stiffness = report.stiffness if self.stiffness_scaled else None
            try:
                check_certificate(self.params, report.eta, stiffness)
            except CertificateError as e:
                return (f'the running plant {report.content_hash[:12]} (eta = {report.eta:.6g}) fails the certificate '
                        f'that was checked at start against eta = {eta:.6g} ({eta_source}): {e}')
        if self.recorded_plant_hash is not None and self.recorded_plant_hash != report.content_hash:
            self.get_logger().warn(f'the running plant {report.content_hash[:12]} is not the plant the controller was '
                                   f'made for ({self.recorded_plant_hash[:12]}); its certificate holds on it')
        if self.mode == 'lockstep' and abs(report.chain.timestep - self.h) > 1e-9 * self.h:
            self.get_logger().warn(f'lockstep: the plant steps h = {report.chain.timestep} s, the controller '
                                   f'h = {self.h} s (set rate_hz or plant_params_file)')
        return None

    def fail(self, message: str) -> None:
        """Stop applying control for good: log the message, publish zero force, end the node (main exits 2)."""
        self.failure = message
        self.control_enabled = False
        self.get_logger().error(message)
        self.command_pub.publish(self.zero_command)
        if not self.finished.done():
            self.finished.set_result(None)

    # -- the controller report -------------------------------------------------------------------------------------
    def report(self) -> dict:
        """How this controller runs (see the module docstring; ros.env.parse_controller_report reads it)."""
        return {'format': CONTROLLER_REPORT_FORMAT, 'session_id': self.session_id, 'mode': self.mode, 'h': self.h,
                'rate_hz': self.rate_hz, 'use_sim_time': bool(self.use_sim_time),
                'z': None if self.z is None else [float(v) for v in self.z], 'type': self.params.kind,
                'content_hash': self.content_hash,
                'plant_hash': self.plant_report.content_hash if self.plant_report is not None else None,
                'controller_file': str(self.controller_file)}

    def report_when_ready(self) -> None:
        """Publish the controller report once, when control is enabled (the plant report matched) and the command
        publisher and the measurement subscription are matched with a peer."""
        if self.ready_reported or not self.control_enabled or self.failure is not None:
            return
        if self.command_pub.get_subscription_count() == 0 or self.measurement_sub.get_publisher_count() == 0:
            return
        self.ready_reported = True
        self.ready_timer.cancel()
        self.report_pub.publish(String(data=json.dumps(self.report(), sort_keys=True, allow_nan=False)))
        self.get_logger().info(f'ready: controller report published on {CONTROLLER_REPORT_TOPIC}')

    # -- measurements and ticks -----------------------------------------------------------------------------------
    def measurement_problem(self, msg: JointState):
        """(positions, None) for a usable measurement, or (None, why not)."""
        if msg.name and list(msg.name) != self.joint_names:
            if len(msg.name) != len(msg.position) or not set(self.joint_names) <= set(msg.name):
                return None, f'joints {list(msg.name)} do not cover the controller joints {self.joint_names}'
            if len(set(msg.name)) != len(msg.name):
                return None, f'duplicate joint names in {list(msg.name)}'
            index = {name: i for i, name in enumerate(msg.name)}
            q = np.array([msg.position[index[name]] for name in self.joint_names], float)
        else:
            if len(msg.position) != self.n:
                return None, f'{len(msg.position)} positions for {self.n} joints'
            q = np.array(msg.position, float)
        # checked on Python floats: for a handful of values, a tenth of the time of numpy's isfinite/abs/all
        values = q.tolist()
        if not all(map(math.isfinite, values)):
            return None, f'non-finite position(s) {values}'
        if max(map(abs, values)) > self.max_abs_position:
            return None, f'position(s) {values} beyond max_abs_position {self.max_abs_position} m'
        return q, None

    def stamp_usable(self, stamp_ns: int) -> bool:
        """Whether a measurement stamp may be used: not older than the last one used, and with use_sim_time not more
        than one period ahead of the sim clock (counted when not)."""
        if self.last_used_stamp_ns is not None and stamp_ns < self.last_used_stamp_ns:
            self.stats['old_stamps'] += 1
            return False
        if self.use_sim_time and stamp_ns > (self.sim_now_ns or 0) + self.h_ns:
            self.stats['future_stamps'] += 1
            return False
        return True

    def on_measurement(self, msg: JointState) -> None:
        if self.session_id and msg.header.frame_id != self.session_id:
            self.stats['foreign_measurements'] += 1
            return
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if self.mode == 'lockstep':
            if not self.control_enabled:       # no answer: the plant sends the state again (lockstep_resend_period)
                self.stats['measurements_before_report'] += 1
                return
            if stamp_ns == self.last_used_stamp_ns:
                self.stats['repeated_stamps'] += 1
                return
            if not self.stamp_usable(stamp_ns):
                return
            self.last_used_stamp_ns = stamp_ns
            q, problem = self.measurement_problem(msg)
            if problem is not None:
                self.stats['invalid_measurements'] += 1
                self.publish_zero(f'invalid measurement: {problem}')
            else:
                self.compute_and_publish(q)
            return
        if not self.stamp_usable(stamp_ns):
            return
        self.measurement_seen = True
        q, problem = self.measurement_problem(msg)
        if problem is not None:
            self.stats['invalid_measurements'] += 1
            self.last_problem = problem
            self.latest_q = None
            return
        self.latest_q = q
        self.latest_stamp_ns = stamp_ns
        self.last_used_stamp_ns = stamp_ns
        self.latest_received = time.monotonic()
        self.last_problem = None

    def on_clock(self, msg: ClockMsg) -> None:
        """use_sim_time: note the sim time; realtime: tick when sim time reaches the next release (period boundaries
        skipped are counted)."""
        now = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        self.sim_now_ns = now
        if self.mode != 'realtime':
            return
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
        """One realtime tick from the latest measurement held (zero force if it is invalid or stale, or no plant
        report matched yet). Before the first measurement a tick publishes nothing: the plant applies zero force
        until its first valid command anyway, and so the first command a plant receives after publishing its
        initial state is computed from that state (a plant with wait_for_controller starts its clock on it)."""
        if self.failure is not None or not self.measurement_seen:
            return
        if not self.control_enabled:
            self.publish_zero(f'no plant report yet (waiting for {PLANT_REPORT_TOPIC})')
        elif self.latest_q is None:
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
        """One step from q; publishes the force, x2, H2(x2) and the compute time -- every number finite: a non-finite
        force or x2 publishes zero force and keeps x2; a non-finite H2 alone is not published (counted)."""
        t0 = time.perf_counter()
        x2_next, force, h2 = self.compiled_tick(self.x2, q)
        force = np.asarray(force)
        x2_next = np.asarray(x2_next)
        compute = time.perf_counter() - t0
        # Python floats from here: checking and sending them costs a fraction of numpy's per-call overhead, and
        # float(np.asarray(h2)) avoids the JAX scalar's own conversion path (about 30 us)
        force_values, x2_values, h2 = force.tolist(), x2_next.tolist(), float(np.asarray(h2))
        if not (all(map(math.isfinite, force_values)) and all(map(math.isfinite, x2_values))):
            self.stats['nonfinite_outputs'] += 1
            self.publish_zero(f'the step gave a non-finite result (force {force_values}); x2 kept')
            return
        self.x2 = x2_next
        self.command_pub.publish(Float64MultiArray(layout=self.command_layout, data=force_values))
        if self.zero_kind is not None:
            self.get_logger().info(f'control resumed after {self.zero_run} zero-force ticks')
            self.zero_kind, self.zero_run = None, 0
        self.stats['ticks'] += 1
        self.compute_times.append(compute)
        self.state_pub.publish(Float64MultiArray(layout=self.state_layout, data=x2_values))
        if math.isfinite(h2):
            self.storage_pub.publish(Float64(data=h2))
        else:
            self.stats['nonfinite_storage'] += 1
            if self._warn_due('storage'):
                self.get_logger().warn(f'storage H2(x2) = {h2} not published ({self.stats["nonfinite_storage"]} '
                                       'so far); force and x2 are finite')
        self.tick_time_pub.publish(Float64(data=compute))     # a perf_counter difference: always finite

    def publish_zero(self, reason: str) -> None:
        """Publish zero force; warn at once when the reason changes, then at most once per WARN_PERIOD."""
        self.command_pub.publish(self.zero_command)
        self.stats['ticks'] += 1
        self.stats['zero_force_ticks'] += 1
        self.zero_run += 1
        kind = reason.split(':')[0].split('(')[0].strip()
        if kind != self.zero_kind:
            self.zero_kind = kind
            self.next_warning['zero force'] = time.monotonic() + WARN_PERIOD
            self.get_logger().warn(f'zero force: {reason}')
        elif self._warn_due('zero force'):
            self.get_logger().warn(f'zero force: {reason} ({self.zero_run} ticks so far)')

    def on_reset(self, request, response):
        self.x2 = self.x2_initial.copy()
        response.success, response.message = True, 'controller state reset to x2 = 0'
        return response

    def flush(self, timeout: float = 0.5) -> None:
        """Wait (bounded) until every reliable subscriber acknowledged the last command."""
        self.command_pub.wait_for_all_acked(Duration(seconds=timeout))

    def end_run(self, interrupted: bool) -> int:
        """After spinning (context still valid): a failed controller publishes its zero force to the end and exits
        2 with one line `controller: error: ...`; otherwise 0."""
        if self.failure is not None:
            self.flush()
            print(f'controller: error: {self.failure}', file=sys.stderr)
            return EXIT_REFUSED
        return 0

    def summary_line(self) -> str:
        return f'controller: summary {json.dumps(self.summary())}'

    def summary(self) -> dict:
        """Counters and figures of the run. late_ticks: wall-clock releases not served on time; missed_releases:
        sim-time period boundaries without a tick; compute_*: the compiled step, over the last COMPUTE_TIMES_KEPT;
        measurements not used: foreign_measurements (other session), measurements_before_report (lockstep),
        repeated_stamps, old_stamps, future_stamps, invalid_measurements; plant_reports / foreign_reports /
        invalid_reports: reports received; nonfinite_storage: H2 values not published."""
        times = np.array(self.compute_times) if self.compute_times else np.zeros(1)
        out = dict(self.stats)
        wall_clock = self.mode == 'realtime' and not self.use_sim_time
        out.update({
            'mode': self.mode, 'h': self.h, 'use_sim_time': bool(self.use_sim_time), 'session_id': self.session_id,
            'plant_hash': self.plant_report.content_hash if self.plant_report is not None else None,
            'late_ticks': out['releases'] - out['on_time_releases'],
            'compute_p50_s': float(np.percentile(times, 50)), 'compute_p99_s': float(np.percentile(times, 99)),
            'compute_max_s': float(times.max()),
            'on_time_fraction': (out['on_time_releases'] / out['releases'] if wall_clock and out['releases']
                                 else None),
        })
        return out


def main(args=None) -> int:
    return run_node('controller', ControllerNode, args, start_errors=(ControllerStartError,))


if __name__ == '__main__':
    sys.exit(main())
