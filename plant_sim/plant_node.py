"""ROS 2 node `plant`: the MuJoCo C plant (the chain or an MJCF model), stepped on a wall-clock schedule or in
lockstep with a controller.

    plant --ros-args --params-file params/plant_3mass.yaml [-p mode:=lockstep] [-p duration:=10.0]

Parameters (all read-only: they act at start; the chain from the `chain.*` namespace of the params file, everything
else optional). A parameter override the node does not know (`chain.k_lineer`, `mdoe`; given with -p or in a params
file section for this node) ends the process with exit code 2 and one line naming it; allowed besides the table:
use_sim_time (read-only, ignored: the plant publishes /clock) and qos_overrides.*. `ros2 param describe` shows the
descriptions of PLANT_PARAMETERS, the table every parameter is declared from.
  chain.masses, chain.k_linear, chain.k_cubic, chain.timestep, [chain.damping, chain.initial_positions,
  chain.initial_velocities]   the ChainDescription (plant_sim.chain.chain_from_dict validates it; a bad description
                              ends the process with exit code 2 and a message naming the field)
  model.mjcf, [model.initial_positions, model.initial_velocities]
                              or an MJCF plant instead of a chain
                              (plant_sim.mjcf_plant: the model must be in the class; a relative path resolves against
                              the directory of the params file that sets it, or the working directory for -p);
                              positions published are q = qpos - springref, joint names the model's
  mode                  'realtime' (default) or 'lockstep'
  real_time_factor      realtime mode: sim seconds per wall second (default 1.0, at most 1e4); <= 0 steps as fast as
                        possible
  command_topic         the force command topic (default /ninode_controller/commands)
  on_invalid_command    'hold' (default: keep applying the last valid command) or 'zero' (apply zero force)
  max_steps, duration   stop (exit 0) after this many steps / this many sim seconds; 0 = no limit (default)
  start_paused          start paused (default false); `~/set_pause false` starts stepping
  wait_for_controller   (default false) take no step before the controller reported that it is ready (its report
                        on /ninode_controller/report, ninode_ros.interface.CONTROLLER_REPORT_TOPIC, of this session);
                        until then the plant is paused and a `~/set_pause false` is kept for that moment. Realtime:
                        the initial state is published then, and step 1 comes half a period after the first valid
                        command (the controller's answer to that state), so every step falls between two commands.
                        `ninode session` and launch/closed_loop.launch.py set it, so a realtime run never steps open
                        loop while the controller compiles, waits for the plant report or its first measurement
  lockstep_resend_period  lockstep: wall seconds without an answer after which the state is published again (0.2;
                        at most 3600)
  qos_depth             history depth of the reliable publishers and the command subscription (default 1000, so a
                        recorder that falls behind for a moment loses nothing; at most 100 000)
  session_id            the session this plant belongs to (default '': none). Non-empty: it is the header.frame_id
                        of every /joint_states message and the report's session_id, and only commands whose first
                        layout dimension is labelled with it are taken (others are foreign: counted, ignored, never
                        a lockstep answer), so several sessions can share one ROS domain. At most 256 characters.
  force_limit           N, the largest |force| accepted per joint (default 0 = derived: FORCE_LIMIT_MULTIPLE = 100
                        times the force of the stiffest spring stretched by FORCE_LIMIT_EXTENSION d = 1 m,
                        100 max_i(k_linear_i d + k_cubic_i d^3): 2300 N for params/plant_3mass.yaml, whose
                        committed controllers command at most ~35 N from q0 = 4 (1, 2, 3) m). A value above
                        MuJoCo's own bound MJ_MAXVAL = 1e10 N, inf included, means that bound (MuJoCo ignores
                        larger controls); negative or NaN is refused. The report carries the limit applied.
  imperfections.seed, imperfections.noise_std, imperfections.resolution, imperfections.delay_steps,
  imperfections.force_saturation, imperfections.hidden_mode.joint, imperfections.hidden_mode.mass,
  imperfections.hidden_mode.stiffness, imperfections.hidden_mode.damping
                        off by default (plant_sim.imperfections has the equations): the noise's seed, noise_std (m,
                        one number or one per joint), resolution (encoder step), delay_steps (whole samples),
                        force_saturation (N, one number or one per joint; commands within force_limit are clipped
                        to it), a hidden mode (a mass-spring-damper on that joint, unseen by the controller).
                        /joint_states then carries what the sensors read: position = the quantised noisy
                        position and velocity = the velocity, both delay_steps samples old;
                        effort = the force the actuator delivered (saturated). The plant report carries them, so
                        every recording says what ran. A malformed value ends the process with exit code 2.

Topics: publishes `/joint_states` (sensor_msgs/JointState: mass_1..mass_n, position, velocity, effort = the force
applied during the step that ended in this state, header.stamp = sim time, header.frame_id = session_id) and
`/clock` (rosgraph_msgs/Clock) after every step and for the initial state; subscribes to `command_topic`
(std_msgs/Float64MultiArray, one force per joint in joint order). All reliable, keep-last `qos_depth` (a reliable
publisher also serves best-effort subscribers such as rclpy's /clock subscription). Once at start, before stepping,
it publishes its plant report on `/plant/description` (plant_sim.plant_report.PLANT_REPORT_TOPIC: std_msgs/String,
`PlantReport(chain, session_id, force_limit).to_json()`: the chain that actually runs -- after every override -- its
content hash, eta and stiffness matrix), reliable + transient local, depth 1: a subscriber that starts later still
gets it. A controller compares it with the plant it was certified for before it applies any force.
Sim time = steps taken x timestep: it only moves forward, also across resets (a reset takes one timestep).

Commands: a command of the wrong length, with a NaN/inf entry or with |force| > force_limit is rejected -- counted by
reason, warned (at most once per second; nothing is formatted for a rejection that is not logged) -- and never
reaches MuJoCo; the plant applies the last valid command (`hold`) or zero (`zero`) instead. Before the first valid
command the applied force is zero. A rejection costs one length check and one comparison per entry, done before
anything else, so a flood of bad commands does not disturb the realtime schedule. The summary line at exit counts
the rejections by reason, foreign commands and the messages the middleware reports lost on the command subscription
(Fast DDS reports losses of best-effort publishers; a reliable keep-last history that overflows drops silently).

MuJoCo's warnings (plant_sim.mujoco_plant): every step's warnings are logged as errors and counted. A warning after
which MuJoCo reset the state or ignored the controls (BADQPOS, BADQVEL, BADQACC -- divergence -- and BADCTRL) is
fatal: the reset state is NOT published (it would pretend to continue the trajectory), the node logs the MuJoCo
message with the step and the force, prints `plant: error: simulation diverged in the step after step k ...`
and exits with code 3. (A force within force_limit can still do it when force_limit is raised far above the default:
MuJoCo resets when |qacc| > 1e10, e.g. 1e9 N on a 0.02 kg mass.)

Realtime mode: step k is due at start + k h / real_time_factor (steady clock). A timer steps every due step
(at most MAX_CATCH_UP at once; further backlog is dropped from the schedule and counted as slipped). Each step applies
the latest accepted command (zero-order hold).

Lockstep mode -- the handshake, deterministic and free of sleeps:
  1. The plant publishes state k (stamp t_k) and awaits its answer.
  2. The first command received while awaiting is the answer (with a session_id: the first command of this
     session): the plant steps exactly once with it (a rejected answer steps with the `hold`/`zero` force instead, so
     the loop never deadlocks) and publishes state k+1. Commands that arrive while no answer is awaited are counted
     as unexpected and ignored.
  3. If no answer arrives within `lockstep_resend_period` s, state k is published again with the same stamp (it
     may have been sent before the controller's subscription matched, or before the controller had the plant
     report). A lockstep controller must answer each stamp once; the controller node ignores a repeated stamp.
  4. `~/set_pause true` takes effect at a step boundary: an answer that arrives while paused is kept and applied on
     resume. `~/reset` restores the initial state at a new stamp; an answer still in flight for the previous state
     is discarded when it arrives (forgotten at the next resend).
Services: `~/reset` (std_srvs/Trigger: back to the chain's initial state, zero command), `~/set_pause`
(std_srvs/SetBool: data=true pauses).

Exit codes: 0 (step limit reached, or stopped by SIGINT/SIGTERM), 2 (a parameter refused, one line
`plant: error: ...`, nothing else), 3 (the simulation diverged). Except after a refusal the last line is the
summary `plant: N steps, R rejected commands, U unexpected, F foreign, S resends, P slipped; rejected {by reason},
lost L, mujoco_warnings {by kind}`.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger

from ninode_ros.interface import (
    CLOCK_TOPIC,
    COMMANDS_TOPIC,
    CONTROLLER_REPORT_TOPIC,
    JOINT_STATES_TOPIC,
    MAX_QOS_DEPTH,
    MAX_REAL_TIME_FACTOR,
    PLANT_REPORT_TOPIC,
)
from ninode_ros.ros.env import (
    ParameterSpec,
    declare_parameter_table,
    describe_unknown,
    run_node,
    topic_name_problem,
    unknown_parameter_overrides,
)
from ninode_ros.sessions.controller_report import ControllerReportError, parse_controller_report
from plant_sim import imperfections as imp
from plant_sim.chain import PLANT_NODE_NAME, ChainDescription, PlantDescriptionError
from plant_sim.mjcf_bounds import gravity_hessian_bound, spring_stiffness
from plant_sim.mujoco_plant import MJ_MAXVAL, MujocoPlant
from plant_sim.parameter_file import ParameterFileError, params_files_from_args, read_parameters
from plant_sim.plant_file import PlantDescription, plant_from_parameters
from plant_sim.plant_report import PlantReport

MODES = ('realtime', 'lockstep')
INVALID_COMMAND_POLICIES = ('hold', 'zero')
CHAIN_FIELDS = ('masses', 'k_linear', 'k_cubic', 'damping', 'timestep', 'initial_positions', 'initial_velocities')
MODEL_FIELDS = ('mjcf', 'initial_positions', 'initial_velocities')
DEFAULT_COMMAND_TOPIC = COMMANDS_TOPIC
MAX_CATCH_UP = 25         # realtime: most steps taken in one timer callback to catch up with the schedule
WARN_PERIOD = 1.0         # s between repeated warnings of one kind
FORCE_LIMIT_MULTIPLE = 100.0      # default force_limit: this many times ...
FORCE_LIMIT_EXTENSION = 1.0       # ... the force of the stiffest spring stretched by this many metres
MAX_SESSION_ID_LENGTH = 256       # as plant_sim.plant_report accepts
MAX_STEP_COUNT = 2 ** 63 - 1      # max_steps is an int64 parameter; duration / timestep is held to the same bound
MAX_RESEND_PERIOD = 3600.0        # s: lockstep_resend_period at most an hour (a timer of 1e308 s is no resend)
ALLOWED_EXTRA_PARAMETER_PREFIXES = ('qos_overrides.',)
EXIT_DIVERGED = 3
READY_CHECK_PERIOD = 0.02 # s between checks of the controller's readiness (wait_for_controller)
# Why a command is rejected (the keys of the summary's `rejected` counts).
WRONG_LENGTH, NON_FINITE, OVER_FORCE_LIMIT = 'wrong_length', 'non_finite', 'over_force_limit'

# Every parameter of the node (all read-only: they act at start). The module docstring describes each at length.
PLANT_PARAMETERS = tuple(
    ParameterSpec(f'chain.{name}', None, f'ChainDescription.{name} (from the plant params file)', dynamic_typing=True)
    for name in CHAIN_FIELDS) + tuple(
    ParameterSpec(f'model.{name}', None, f'MJCF plant: model.{name} (plant_sim.mjcf_plant; mjcf relative to the '
                  'params file)', dynamic_typing=True)
    for name in MODEL_FIELDS) + (
    ParameterSpec('mode', 'realtime', "'realtime' (wall-clock schedule) or 'lockstep' (one step per answer)"),
    ParameterSpec('real_time_factor', 1.0, 'realtime: sim seconds per wall second; <= 0 as fast as possible'),
    ParameterSpec('command_topic', DEFAULT_COMMAND_TOPIC, 'force command topic (std_msgs/Float64MultiArray)'),
    ParameterSpec('on_invalid_command', 'hold', "force applied instead of a rejected command: 'hold' or 'zero'"),
    ParameterSpec('max_steps', 0, 'stop (exit 0) after this many steps (0 = no limit)'),
    ParameterSpec('duration', 0.0, 'stop (exit 0) after this many sim seconds (0 = no limit)'),
    ParameterSpec('start_paused', False, 'start paused; ~/set_pause false starts stepping'),
    ParameterSpec('wait_for_controller', False, 'take no step before the controller report of this session says it '
                  'is ready (on /ninode_controller/report)'),
    ParameterSpec('lockstep_resend_period', 0.2, 'lockstep: wall seconds without an answer before a resend'),
    ParameterSpec('qos_depth', 1000, 'history depth of the publishers and the command subscription'),
    ParameterSpec('session_id', '', 'session of this plant (header.frame_id, command label); at most 256 characters'),
    ParameterSpec('force_limit', 0.0, 'largest accepted |force| per joint, N (0 = derived from the chain)'),
) + tuple(ParameterSpec(imp.PREFIX + name, None, imp.DESCRIPTIONS[name], dynamic_typing=True) for name in imp.FIELDS)
USE_SIM_TIME_DESCRIPTION = 'read-only and ignored: the plant keeps sim time itself and publishes /clock'


class PlantConfigError(ValueError):
    """A plant parameter that cannot work; the message names the parameter."""


def default_force_limit(chain: PlantDescription) -> float:
    """FORCE_LIMIT_MULTIPLE x the force of the stiffest spring stretched by FORCE_LIMIT_EXTENSION: far above what a
    controller of this plant needs, far below what makes MuJoCo diverge in one step. An MJCF plant: the largest row
    sum of |K_s| (its spring stiffness) plus its gravity Hessian bound, times FORCE_LIMIT_EXTENSION (m or rad)."""
    d = FORCE_LIMIT_EXTENSION
    if isinstance(chain, ChainDescription):
        stiffest = max(k * d + c * d ** 3 for k, c in zip(chain.k_linear, chain.k_cubic))
    else:
        rows = np.abs(spring_stiffness(chain.model)).sum(axis=1)
        stiffest = (float(rows.max()) + gravity_hessian_bound(chain.model)) * d
    return min(FORCE_LIMIT_MULTIPLE * stiffest, MJ_MAXVAL)


def mjcf_base_directory(args: list[str], node_fqn: str) -> Path:
    """Where a relative model.mjcf of this node resolves: the directory of the last --params-file that sets it for
    the node (rcl's precedence), or the working directory when a -p override sets it or no file does."""
    for i, token in enumerate(args):
        if token in ('-p', '--param') and i + 1 < len(args) and args[i + 1].startswith('model.mjcf:='):
            return Path.cwd()
    for path in reversed(params_files_from_args(args)):
        try:
            if 'model.mjcf' in read_parameters(path, node_fqn):
                return Path(path).resolve().parent
        except ParameterFileError:
            continue
    return Path.cwd()


def effective_force_limit(value: float, chain: PlantDescription) -> float:
    """The force_limit parameter as applied: 0 = default_force_limit, above MJ_MAXVAL (inf too) = MJ_MAXVAL."""
    if math.isnan(value) or value < 0:
        raise PlantConfigError(f'force_limit = {value}: must be > 0 N (0 = the default, '
                               f'{default_force_limit(chain):.6g} N for this chain; inf = the bound of MuJoCo, '
                               f'{MJ_MAXVAL:g} N)')
    if value == 0:
        return default_force_limit(chain)
    return min(value, MJ_MAXVAL)


def command_fault(data, n: int, force_limit: float) -> str | None:
    """Why a command cannot be applied to an n-joint chain (None if it can): WRONG_LENGTH, NON_FINITE or
    OVER_FORCE_LIMIT. Cheap: one length check, one comparison per entry (force_limit is finite, so `abs(x) <=
    force_limit` is false for NaN and inf too); nothing is allocated."""
    if len(data) != n:
        return WRONG_LENGTH
    for x in data:
        if not abs(x) <= force_limit:
            return OVER_FORCE_LIMIT if math.isfinite(x) else NON_FINITE
    return None


def describe_command_fault(fault: str, data, n: int, force_limit: float) -> str:
    """The words for a rejected command (only built when the rejection is logged)."""
    if fault == WRONG_LENGTH:
        return f'{len(data)} values for {n} joints'
    if fault == NON_FINITE:
        bad = [i for i, x in enumerate(data) if not math.isfinite(x)]
        return f'non-finite force at joint(s) {bad}: {[data[i] for i in bad]}'
    bad = [i for i, x in enumerate(data) if abs(x) > force_limit]
    return f'|force| > force_limit {force_limit:.6g} N at joint(s) {bad}: {[data[i] for i in bad]}'


class PlantNode(Node):
    """The chain in MuJoCo C behind /joint_states, /clock, a force command topic and its plant report.

    Guarantees: MuJoCo only ever receives finite forces of the right length within force_limit; in lockstep exactly
    one step is taken per answered state (deterministic: the recorded states equal an offline rollout of the same
    commands); sim time only moves forward; no state is published after MuJoCo silently reset it; the plant report
    is published before the first step and describes the chain that runs.
    """

    def __init__(self, args: list[str] | None = None):
        super().__init__(PLANT_NODE_NAME)
        p = declare_parameter_table(self, PLANT_PARAMETERS, USE_SIM_TIME_DESCRIPTION)
        unknown = unknown_parameter_overrides(self, ALLOWED_EXTRA_PARAMETER_PREFIXES)
        if unknown:
            raise PlantConfigError(describe_unknown(unknown, self._parameters))
        plant_parameters = {kind: {name: (value if isinstance(value, (bool, int, float, str)) else list(value))
                                   for name in fields if (value := p[f'{kind}.{name}']) is not None} or None
                            for kind, fields in (('chain', CHAIN_FIELDS), ('model', MODEL_FIELDS))}
        mode, on_invalid_command = p['mode'], p['on_invalid_command']
        self.real_time_factor = float(p['real_time_factor'])
        self.command_topic = command_topic = p['command_topic']
        max_steps, duration, start_paused = p['max_steps'], float(p['duration']), p['start_paused']
        self.wait_for_controller = p['wait_for_controller']
        self.resend_period = float(p['lockstep_resend_period'])
        qos_depth, self.session_id, force_limit = p['qos_depth'], p['session_id'], float(p['force_limit'])

        if not any(plant_parameters.values()):
            raise PlantDescriptionError('no chain.* or model.* parameters: start the plant with '
                                        '--ros-args --params-file <plant params file>')
        base = mjcf_base_directory(sys.argv if args is None else args, self.get_fully_qualified_name())
        self.chain = plant_from_parameters(plant_parameters, base, 'plant parameters')
        self.mode = self._choice('mode', mode, MODES)
        self.on_invalid_command = self._choice('on_invalid_command', on_invalid_command, INVALID_COMMAND_POLICIES)
        if max_steps < 0:
            raise PlantConfigError(f'max_steps = {max_steps}: must be >= 0 (0 = no limit)')
        if not (math.isfinite(duration) and duration >= 0):
            raise PlantConfigError(f'duration = {duration}: must be >= 0 s (0 = no limit)')
        if duration / self.chain.timestep > MAX_STEP_COUNT:     # round() of it would overflow
            raise PlantConfigError(f'duration = {duration}: must be at most {MAX_STEP_COUNT * self.chain.timestep:.6g} '
                                   f's ({MAX_STEP_COUNT} steps of {self.chain.timestep} s; 0 = no limit)')
        if not (math.isfinite(self.resend_period) and 0 < self.resend_period <= MAX_RESEND_PERIOD):
            raise PlantConfigError(f'lockstep_resend_period = {self.resend_period}: must be in (0, '
                                   f'{MAX_RESEND_PERIOD:g}] s')
        if not (math.isfinite(self.real_time_factor) and self.real_time_factor <= MAX_REAL_TIME_FACTOR):
            raise PlantConfigError(f'real_time_factor = {self.real_time_factor}: must be finite and at most '
                                   f'{MAX_REAL_TIME_FACTOR:g} (<= 0: as fast as possible)')
        if not 1 <= qos_depth <= MAX_QOS_DEPTH:
            raise PlantConfigError(f'qos_depth = {qos_depth}: must be in [1, {MAX_QOS_DEPTH}]')
        if problem := topic_name_problem(self, 'command_topic', command_topic):
            raise PlantConfigError(problem)
        if len(self.session_id) > MAX_SESSION_ID_LENGTH:
            raise PlantConfigError(f'session_id: {len(self.session_id)} characters, at most {MAX_SESSION_ID_LENGTH}')
        self.force_limit = effective_force_limit(force_limit, self.chain)
        self.imperfections = imp.imperfections_from_parameters(
            {name: (value if isinstance(value, (bool, int, float, str)) else list(value))
             for name in imp.FIELDS if (value := p[imp.PREFIX + name]) is not None},
            self.chain.joint_names, self.chain.timestep)
        limits = [x for x in (max_steps, round(duration / self.chain.timestep)) if x > 0]
        self.step_limit = min(limits) if limits else None

        # MuJoCo's default warning handler prints to stdout and appends to MUJOCO_LOG.TXT in the working directory;
        # the warnings are read from the step's counters instead (MujocoPlant.step) and logged here.
        mujoco.set_mju_user_warning(lambda text: None)
        self.plant = MujocoPlant(self.chain)
        self.n = self.chain.n
        self.zero_force = np.zeros(self.n)
        # imperfections (plant_sim.imperfections; none by default): what the sensors report lags the true state
        self.saturation = self.imperfections.saturation_array(self.n)
        self.next_noise = imp.noise_rows(self.imperfections, self.n)
        self.start_measuring()
        self.command = self.zero_force       # the force applied at the next step
        self.applied = self.zero_force       # the force applied during the step that ended in the current state
        self.steps_taken = 0                 # all steps, across resets (what max_steps/duration count)
        self.sim_time_ticks = 0              # steps_taken + one per reset; sim time = sim_time_ticks * timestep
        self.rejected_commands = 0
        self.rejected_by_fault = {WRONG_LENGTH: 0, NON_FINITE: 0, OVER_FORCE_LIMIT: 0}
        self.foreign_commands = 0
        self.lost_commands = 0               # what the middleware reports lost on the command subscription
        self.unexpected_commands = 0
        self.resends = 0
        self.slipped_steps = 0
        self.mujoco_warnings: dict[str, int] = {}
        self.failure = None                  # why the run failed (the simulation diverged), or None
        self.next_warning = {}               # kind -> monotonic time before which that warning is not logged again
        self.paused = True
        self.first_resume_wall = None
        # wait_for_controller: no step before the controller's report of this session (and its commands reach us)
        self.controller_ready = not self.wait_for_controller
        self.controller_report = None        # the accepted controller report (dict), or None
        self.resume_when_ready = False       # a resume asked for while waiting for the controller
        self.awaiting_first_command = False  # realtime, wait_for_controller: the schedule starts on the first command
        self.foreign_controller_reports = 0
        self.invalid_controller_reports = 0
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
        report_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.report = PlantReport(self.chain, self.session_id, self.force_limit, self.imperfections)
        self.report_pub = self.create_publisher(String, PLANT_REPORT_TOPIC, report_qos)
        self.report_pub.publish(String(data=self.report.to_json()))
        self.joint_state_pub = self.create_publisher(JointState, JOINT_STATES_TOPIC, qos)
        self.clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, qos)
        self.command_sub = self.create_subscription(
            Float64MultiArray, command_topic, self.on_command, qos,
            event_callbacks=SubscriptionEventCallbacks(message_lost=self.on_commands_lost))
        controller_report_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.create_subscription(String, CONTROLLER_REPORT_TOPIC, self.on_controller_report, controller_report_qos)
        self.create_service(Trigger, '~/reset', self.on_reset)
        self.create_service(SetBool, '~/set_pause', self.on_set_pause)   # SET_PAUSE_SERVICE for the default name
        self.joint_state = JointState()
        self.joint_state.name = self.chain.joint_names
        self.joint_state.header.frame_id = self.session_id
        self.clock_msg = ClockMsg()

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.mode == 'realtime':
            # with wait_for_controller the timer runs at twice the step rate: the first step is due half a period
            # after the controller's first command (start_schedule_after_first_command), i.e. between two calls of
            # a timer at the step rate; steps stay on the schedule start + k h either way
            timer_period = self.wall_step / 2 if self.wait_for_controller else self.wall_step
            self.step_timer = self.create_timer(timer_period, self.on_step_timer, clock=steady, autostart=False)
        else:
            self.create_timer(self.resend_period / 2, self.on_resend_timer, clock=steady)
        self.ready_timer = (self.create_timer(READY_CHECK_PERIOD, self.check_controller_ready, clock=steady)
                            if self.wait_for_controller else None)
        self.get_logger().info(
            f'{self.n}-mass chain {self.chain.content_hash()[:12]}, h = {self.chain.timestep} s, mode {self.mode}'
            + (f', real_time_factor {self.real_time_factor}' if self.mode == 'realtime' else '')
            + (f', stops after {self.step_limit} steps' if self.step_limit else '')
            + (f', command topic {command_topic}' if command_topic != DEFAULT_COMMAND_TOPIC else '')
            + (f', session {self.session_id!r}' if self.session_id else '')
            + f', force_limit {self.force_limit:.6g} N'
            + (f', imperfections: {self.imperfections.describe()}' if self.imperfections.active else '')
            + f'; plant report published on {PLANT_REPORT_TOPIC}'
            + (f'; no step before the controller reports ready on {CONTROLLER_REPORT_TOPIC}'
               if self.wait_for_controller else ''))
        if not start_paused:
            self.resume()

    # -- parameters ------------------------------------------------------------------------------------------------
    @staticmethod
    def _choice(name, value, choices):
        if value not in choices:
            raise PlantConfigError(f'{name} = {value!r}: must be one of {list(choices)}')
        return value

    def _warn_due(self, kind: str) -> bool:
        """Whether a message of this kind may be logged now (at most once per WARN_PERIOD); checked BEFORE the
        message is formatted, so an unlogged repeat costs one dict lookup."""
        now = time.monotonic()
        if now < self.next_warning.get(kind, 0.0):
            return False
        self.next_warning[kind] = now + WARN_PERIOD
        return True

    # -- measuring (plant_sim.imperfections) --------------------------------------------------------------------
    def start_measuring(self) -> None:
        """The sensors and the hidden mode at the plant's (initial) state: the delay line full of its reading, the
        hidden mass at rest on its joint."""
        reading = self.read_sensors()
        self.readings = [reading] * (self.imperfections.delay_steps + 1)
        mode = self.imperfections.hidden_mode
        if mode is not None:
            self.hidden_s, self.hidden_s_dot = float(self.plant.q[mode.joint]), float(self.plant.data.qvel[mode.joint])

    def read_sensors(self) -> tuple[list, list]:
        """The reading of the current state: (quantised noisy positions, velocities); the true state without
        imperfections. Draws one noise row."""
        q, v = self.plant.q, self.plant.data.qvel
        if not self.imperfections.active:
            return q.tolist(), v.tolist()
        positions = imp.quantised(q + self.next_noise(), self.imperfections.resolution)
        return positions.tolist(), v.tolist()

    def measure(self) -> None:
        """After a step: the new reading enters the delay line; the oldest leaves it."""
        self.readings.append(self.read_sensors())
        del self.readings[0]

    def step_plant(self, force):
        """One MuJoCo step with the actuator's force (saturated) and the hidden mode's pull; returns (applied force,
        MuJoCo's warnings)."""
        if not self.imperfections.active:
            return force, self.plant.step(force)
        applied = imp.saturated(force, self.saturation)
        mode = self.imperfections.hidden_mode
        if mode is None:
            return applied, self.plant.step(applied)
        j = mode.joint
        pull = imp.hidden_pull(mode.stiffness, mode.damping, self.hidden_s, self.hidden_s_dot,
                               float(self.plant.q[j]), float(self.plant.data.qvel[j]))
        extra = np.zeros(self.n)
        extra[j] = pull
        warnings = self.plant.step(applied, extra)
        self.hidden_s, self.hidden_s_dot = imp.hidden_mode_step(mode.mass, pull, self.hidden_s, self.hidden_s_dot,
                                                                self.chain.timestep)
        return applied, warnings

    # -- stepping --------------------------------------------------------------------------------------------------
    def publish_state(self) -> None:
        """Publish the current measurement (the true state when there are no imperfections) and the clock."""
        stamp = Duration(nanoseconds=round(self.sim_time_ticks * self.chain.timestep * 1e9)).to_msg()
        js = self.joint_state
        js.header.stamp.sec, js.header.stamp.nanosec = stamp.sec, stamp.nanosec
        js.position, js.velocity = self.readings[0]
        js.effort = self.applied.tolist()
        self.joint_state_pub.publish(js)
        self.clock_msg.clock.sec, self.clock_msg.clock.nanosec = stamp.sec, stamp.nanosec
        self.clock_pub.publish(self.clock_msg)
        self.last_publish_wall = time.monotonic()

    def advance(self, force) -> None:
        """One step with `force` (already validated), then publish the new state; finish at the step limit or when
        MuJoCo reset the state during the step (then nothing is published)."""
        applied, warnings = self.step_plant(force)
        if warnings and self.on_mujoco_warnings(warnings, force):
            return
        self.applied = applied
        self.steps_taken += 1
        self.sim_time_ticks += 1
        self.measure()
        self.publish_state()
        if self.step_limit is not None and self.steps_taken >= self.step_limit:
            self.finish()
        elif self.mode == 'lockstep':
            self.awaiting_answer = True

    def on_mujoco_warnings(self, warnings, force) -> bool:
        """Log and count MuJoCo's warnings of the step after state `steps_taken`; True (and the run finished as
        failed) if MuJoCo reset the state or ignored the controls."""
        for w in warnings:
            self.mujoco_warnings[w.kind] = self.mujoco_warnings.get(w.kind, 0) + w.count
        unstable = [w for w in warnings if w.unstable]
        if not unstable:
            if self._warn_due('mujoco'):
                self.get_logger().error(f'MuJoCo warned in the step after step {self.steps_taken}: '
                                        + '; '.join(f'{w.kind}: {w.text}' for w in warnings))
            return False
        self.failure = (f'simulation diverged in the step after step {self.steps_taken} (sim time '
                        f'{self.sim_time_ticks * self.chain.timestep:.6g} s, force {list(map(float, force))}): '
                        + '; '.join(f'{w.kind}: {w.text}' for w in unstable)
                        + ' MuJoCo reset its state, which is not published; stopping')
        self.get_logger().error(self.failure)
        self.finish()
        return True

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
        """Start (or continue) stepping -- once the controller is ready (wait_for_controller); until then the request
        is kept and carried out by check_controller_ready."""
        if self.finished.done() or not self.paused:
            return
        if not self.controller_ready:
            self.resume_when_ready = True
            return
        self.paused = False
        self.first_resume_wall = self.first_resume_wall or time.monotonic()
        if self.mode == 'realtime':
            self.publish_state()
            if self.wait_for_controller and self.steps_taken == 0 and self.sim_time_ticks == 0:
                self.awaiting_first_command = True      # the first step: see start_schedule_after_first_command
                return
            self.schedule_start = time.monotonic()
            self.scheduled_steps = 0
            self.step_timer.reset()
        elif self.answer_pending:
            self.answer_pending = False
            self.advance(self.command)
        elif not self.awaiting_answer:
            self.publish_state()
            self.awaiting_answer = True

    def start_schedule_after_first_command(self) -> None:
        """Realtime with wait_for_controller: the first valid command after the initial state (the controller's answer
        to it: it publishes nothing before a measurement) starts the schedule, step 1 half a period later. The
        controller ticks on a fixed grid and its commands arrive on it, so every step then falls halfway between
        two commands: the command from state k is in before step k+1 (the lockstep order) with half a period of
        margin either side, instead of racing it."""
        self.awaiting_first_command = False
        self.schedule_start = time.monotonic() - self.wall_step / 2     # step 1 due half a period from now
        self.scheduled_steps = 0
        self.step_timer.reset()

    def pause(self) -> None:
        self.paused = True
        self.resume_when_ready = False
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
            if self._warn_due('resend'):
                self.get_logger().info(f'no answer for {self.resend_period} s: state at step {self.steps_taken} '
                                       f'published again ({self.resends} resends)')
            self.publish_state()

    # -- the controller's readiness (wait_for_controller) ----------------------------------------------------------
    def on_controller_report(self, msg: String) -> None:
        """Note the controller's report of this session (another session's is counted and ignored, an invalid one
        counted and logged); with wait_for_controller it allows the first step (check_controller_ready)."""
        try:
            report = parse_controller_report(msg.data)
        except ControllerReportError as e:
            self.invalid_controller_reports += 1
            if self._warn_due('controller report'):
                self.get_logger().error(f'ignored an invalid message on {CONTROLLER_REPORT_TOPIC}: {e}')
            return
        if report['session_id'] != self.session_id:
            self.foreign_controller_reports += 1
            return
        if self.controller_report is None:
            self.get_logger().info(f'controller ready: {report["mode"]}, h = {report["h"]} s, controller '
                                   f'{str(report["content_hash"])[:12]}')
        self.controller_report = report
        self.check_controller_ready()

    def check_controller_ready(self) -> None:
        """wait_for_controller: the controller is ready once its report arrived and its commands reach this plant
        (the command subscription has a publisher); then a resume asked for meanwhile is carried out."""
        if self.controller_ready or self.controller_report is None or self.command_sub.get_publisher_count() == 0:
            return
        self.controller_ready = True
        self.ready_timer.cancel()
        if self.resume_when_ready:
            self.resume_when_ready = False
            self.resume()

    # -- commands and services -------------------------------------------------------------------------------------
    def accept_command(self, msg: Float64MultiArray) -> bool:
        """Make msg the force applied from now on if it is valid (True); otherwise reject it (hold or zero)."""
        data = msg.data
        fault = command_fault(data, self.n, self.force_limit)
        if fault is None:
            self.command = np.array(data, float)
            return True
        self.rejected_commands += 1
        self.rejected_by_fault[fault] += 1
        if self.on_invalid_command == 'zero':
            self.command = self.zero_force
        if self._warn_due('rejected'):
            instead = 'zero force' if self.on_invalid_command == 'zero' else 'the last valid command'
            self.get_logger().warn(f'rejected command on {self.command_topic}: '
                                   f'{describe_command_fault(fault, data, self.n, self.force_limit)} '
                                   f'({self.rejected_commands} rejected so far; applying {instead})')
        return False

    def on_command(self, msg: Float64MultiArray) -> None:
        if self.finished.done():
            return
        if self.session_id:
            dims = msg.layout.dim
            if not dims or dims[0].label != self.session_id:
                self.foreign_commands += 1
                return
        if self.mode == 'realtime':
            if self.accept_command(msg) and self.awaiting_first_command:
                self.start_schedule_after_first_command()
            return
        if self.discard_next_command:
            self.discard_next_command = False
            return
        if not self.awaiting_answer:
            self.unexpected_commands += 1
            if self._warn_due('unexpected'):
                self.get_logger().warn(f'lockstep: command received while no state awaits an answer, ignored '
                                       f'({self.unexpected_commands} so far)')
            return
        self.awaiting_answer = False
        self.accept_command(msg)
        if self.paused:
            self.answer_pending = True
        else:
            self.advance(self.command)

    def on_commands_lost(self, info) -> None:
        self.lost_commands = info.total_count

    def on_reset(self, request, response):
        if self.finished.done():
            response.success, response.message = False, 'finished (step limit reached)'
            return response
        self.plant.reset()
        self.start_measuring()
        self.command = self.zero_force
        self.applied = self.zero_force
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
        response.message = ('paused' if not self.resume_when_ready else 'waiting for the controller to report ready'
                            ) if self.paused else 'running'
        return response

    def summary(self) -> str:
        """One line: steps and every count of what was dropped where (rejected by reason, foreign, lost in the
        middleware, unexpected in lockstep), resends, slipped realtime steps, MuJoCo warnings by kind."""
        return (f'plant: {self.steps_taken} steps, {self.rejected_commands} rejected commands, '
                f'{self.unexpected_commands} unexpected, {self.foreign_commands} foreign, {self.resends} resends, '
                f'{self.slipped_steps} slipped; rejected {json.dumps(self.rejected_by_fault)}, '
                f'lost {self.lost_commands}, mujoco_warnings {json.dumps(self.mujoco_warnings)}'
                + (f', controller reports ignored: {self.foreign_controller_reports} foreign, '
                   f'{self.invalid_controller_reports} invalid'
                   if self.foreign_controller_reports or self.invalid_controller_reports else ''))

    def summary_line(self) -> str:
        return self.summary()

    def end_run(self, interrupted: bool) -> int:
        """After spinning (context still valid): flush the last states of a finished run; exit code 0, or 3 with
        one line `plant: error: ...` when the simulation diverged."""
        if self.finished.done():
            self.flush()
        if self.failure is not None:
            print(f'plant: error: {self.failure}', file=sys.stderr)
            return EXIT_DIVERGED
        return 0

    def flush(self, timeout: float = 0.5) -> None:
        """Wait (bounded) until every reliable subscriber acknowledged the last published messages."""
        for pub in (self.joint_state_pub, self.clock_pub):
            pub.wait_for_all_acked(Duration(seconds=timeout))


def main(args=None) -> int:
    return run_node('plant', PlantNode, args, start_errors=(PlantDescriptionError, PlantConfigError,
                                                                  imp.ImperfectionError))


if __name__ == '__main__':
    sys.exit(main())
