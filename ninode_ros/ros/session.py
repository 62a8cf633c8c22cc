"""`ninode session`: plant, controller and recorder as three ROS 2 processes, one MCAP recording, one summary.

    ninode session --duration 10 --mode lockstep --plant params/plant_3mass.yaml \\
                   --controller params/<trained>.yaml --out sessions/

What it does, in order:
1. Checks the plant file (plant_sim.chain.load_chain) and resolves the three executables exactly as `ros2 run`
   does (ament index -> <prefix>/lib/ninode_ros/<exe>; ninode_ros.ros.env.node_executable).
2. Chooses the domain: --domain-id, else the environment's ROS_DOMAIN_ID (--domain-id wins, and says so), else the
   first free one from an id derived from the process id; holds it for the whole session (a lock file, see
   ros.env.hold_domain), and refuses to start (exit 2) when another session holds it or the domain already has
   session nodes or publishers. Starts recorder, controller and plant (paused, and with wait_for_controller: it takes
   no step before the controller reports ready on /ninode_controller/report) with
   ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, that domain and a fresh session id (every node accepts only messages of
   its own session), logs of each process in <out>/<name>.logs/.
3. Waits until they see each other: the graph, as seen from this process, must show every publisher and subscriber
   of the session topics (recorder subscribed to all eight, controller and plant to each other and to each other's
   report), then lets matching settle (0.5 s) and unpauses the plant through `/plant/set_pause`. The plant starts
   stepping when the controller is ready: compiled, the plant report matched, its command publisher and measurement
   subscription matched -- so a realtime run has no open-loop start. --no-wait-for-controller gives the old start:
   the plant steps from the unpause on, with zero force until the controller's first command.
4. The plant stops by itself after --duration sim seconds (its `duration` parameter); then the controller and the
   recorder get SIGINT (SIGTERM and SIGKILL if they do not end), and the recorder closes the file.
5. Reads the file with ninode_ros.sessions.reader and prints one paragraph: messages per topic, the cost J of the run
   (sessions.record.recorded_cost over the recorded states and applied forces of the measurements that
   sessions.record.check_stamps picks: `ninode analyze`'s J, except that a state following lost ones counts too),
   |q| at the start and the end, controller ticks while the plant ran (recorded commands from the plant's first
   state up to the first after its last state; the zero-force ticks before and the stale ticks after are named
   apart, not counted as control), late ticks and compute time (from the controller's summary line), rejected
   commands.

--separate-hosts runs each node on a host of its own (ros.virtual_hosts: network namespaces on a private bridge,
root only). The nodes get across_hosts_environment (static peers, the non-blocking Fast DDS profile); this process
is the operator, at the bridge's address. The hosts are removed when the session ends.

Exit status: 0 if every process ran and ended cleanly, 1 if one failed (its log tail is printed), 2 for bad
arguments, 130 after Ctrl-C (children are stopped; a partial recording is still summarised).
"""
from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
from std_srvs.srv import SetBool

from ninode_ros.files.controller_file import ControllerFileError, load_controller
from ninode_ros.interface import (
    CLOCK_TOPIC,
    COMMANDS_TOPIC,
    CONTROLLER_NODE,
    CONTROLLER_REPORT_TOPIC,
    CONTROLLER_STATE_TOPIC,
    CONTROLLER_STORAGE_TOPIC,
    CONTROLLER_TICK_TIME_TOPIC,
    JOINT_STATES_TOPIC,
    MAX_REAL_TIME_FACTOR,
    PLANT_NODE,
    PLANT_REPORT_TOPIC,
    RECORDER_NODE,
    SESSION_NODES,
    SET_PAUSE_SERVICE,
)
from ninode_ros.model.certificate import CERTIFIED_FAMILIES
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.ros.env import (
    MAX_DOMAIN_ID,
    NODE_EXECUTABLES,
    ExecutableNotFound,
    Participant,
    claim_free_domain,
    default_domain_id,
    hold_domain,
    node_executable,
    ros_environment,
    stop_process,
)
from ninode_ros.ros.virtual_hosts import VirtualHosts, VirtualHostsUnavailable
from ninode_ros.sessions.reader import read_session
from ninode_ros.sessions.record import check_stamps, recorded_cost
from ninode_ros.text import clip
from plant_sim.parameter_file import output_folder_problem

TOPICS = {  # topic -> (publisher node, subscriber nodes)
    JOINT_STATES_TOPIC: (PLANT_NODE, {CONTROLLER_NODE, RECORDER_NODE}),
    CLOCK_TOPIC: (PLANT_NODE, {RECORDER_NODE}),
    COMMANDS_TOPIC: (CONTROLLER_NODE, {PLANT_NODE, RECORDER_NODE}),
    CONTROLLER_STATE_TOPIC: (CONTROLLER_NODE, {RECORDER_NODE}),
    CONTROLLER_STORAGE_TOPIC: (CONTROLLER_NODE, {RECORDER_NODE}),
    CONTROLLER_TICK_TIME_TOPIC: (CONTROLLER_NODE, {RECORDER_NODE}),
    PLANT_REPORT_TOPIC: (PLANT_NODE, {CONTROLLER_NODE, RECORDER_NODE}),
    CONTROLLER_REPORT_TOPIC: (CONTROLLER_NODE, {PLANT_NODE, RECORDER_NODE}),
}
SETTLE_S = 0.5
SESSION_HOSTS = NODE_EXECUTABLES    # --separate-hosts: one virtual host per node
LOG_TAIL = 2000


SESSION_NODE_NAMES = set(SESSION_NODES)
# An endpoint can be discovered before the node that owns it: rclpy names that node UNNAMED_NODE meanwhile.
UNNAMED_NODE = '_NODE_NAME_UNKNOWN_'
NAME_WAIT_S = 5.0
DISCOVERY_WAIT_S = 1.0     # s of discovery before deciding that a domain is free (loopback: peers show in ~0.1 s)


class SessionError(RuntimeError):
    """The session could not run; the message says which process or step failed."""


class DomainBusy(SessionError):
    """The domain already has session nodes or endpoints: nothing was started."""


def controller_problem(controller_file, chain, allow_uncertified: bool) -> str | None:
    """Why the controller file cannot run on this plant (None if it can), checked before any node starts -- the same
    check the controller node makes (controller_file.load_controller against the chain the plant node will read)."""
    configure_jax()
    try:
        params, _ = load_controller(controller_file, plant=chain)
    except ControllerFileError as e:
        return f'--controller: {e}'
    if params.kind not in CERTIFIED_FAMILIES and not allow_uncertified:
        return (f'--controller: a {params.kind} controller has no stability certificate (--allow-uncertified runs '
                'it anyway)')
    return None


MAX_DURATION_S = 1e6        # sim seconds of one session (5e8 steps at 2 ms)


def argument_problem(args) -> str | None:
    """Why the arguments cannot run a session (None if they can): numbers finite, positive, bounded; paths and the
    name without a line break (they reach the nodes as parameter overrides, which cannot carry one)."""
    for flag, text in (('--plant', args.plant), ('--controller', args.controller), ('--out', args.out),
                       ('--name', args.name)):
        try:
            if text is not None:
                parameter_override(flag, str(text))     # the one rule for what an override can carry
        except ValueError:
            return f'{flag} {clip(repr(str(text)), 80)}: must not contain a line break'
    if args.name is not None and (os.sep in args.name or args.name in ('', '.', '..')):
        return f'--name {clip(repr(args.name), 80)}: a file name, not a path (the session is written to --out)'
    if (problem := output_folder_problem(args.out)) is not None:
        return f'--out {problem}'
    checks = [('--duration', args.duration, 0.0, MAX_DURATION_S),
              ('--startup-timeout', args.startup_timeout, 0.0, 3600.0),
              ('--real-time-factor', args.real_time_factor, -math.inf, MAX_REAL_TIME_FACTOR)]   # <= 0: no schedule
    if args.rate_hz is not None:
        checks.append(('--rate-hz', args.rate_hz, 0.0, 1e5))
    for flag, value, low, high in checks:
        if not math.isfinite(value):
            return f'{flag} {value}: must be a finite number'
        if not low < value <= high:
            return f'{flag} {value}: must be in ({low:g}, {high:g}]'
    return None


def claim_domain(domain_id: int, chosen: bool):
    """(domain id, lock) for this session: the given one (DomainInUse if another session holds it), or, when no one
    chose it (derived from the pid), the first free one after it."""
    if chosen:
        return domain_id, hold_domain(domain_id)
    return claim_free_domain(domain_id)


def session_domain_id(requested: int | None, environ=None) -> tuple[int, str | None]:
    """(the domain id a session uses, a note saying which source won when two disagree). --domain-id wins over the
    environment's ROS_DOMAIN_ID; ValueError (one line) for an id out of range or a ROS_DOMAIN_ID that is no number."""
    environ = os.environ if environ is None else environ
    text = environ.get('ROS_DOMAIN_ID', '').strip()
    from_env = None
    if text:
        if not text.isdigit() or not 0 <= int(text) <= MAX_DOMAIN_ID:
            raise ValueError(f'ROS_DOMAIN_ID={clip(text, 40)!r} in the environment: must be an integer in '
                             f'0..{MAX_DOMAIN_ID}')
        from_env = int(text)
    if requested is not None:
        if not 0 <= requested <= MAX_DOMAIN_ID:
            raise ValueError(f'--domain-id {requested}: out of range 0..{MAX_DOMAIN_ID} (Fast DDS with the default '
                             'port mapping)')
        note = (f'--domain-id {requested} overrides ROS_DOMAIN_ID={from_env} of the environment'
                if from_env is not None and from_env != requested else None)
        return requested, note
    return (from_env, None) if from_env is not None else (default_domain_id(), None)


def run_on_domain(args, chain, name: str, mcap_path: Path, log_dir: Path, domain_id: int) -> int:
    """The session proper, on a domain this process holds (see hold_domain)."""
    if not getattr(args, 'separate_hosts', False):
        return run_session(args, chain, name, mcap_path, log_dir, domain_id)
    try:
        with VirtualHosts(SESSION_HOSTS) as hosts:
            return run_session(args, chain, name, mcap_path, log_dir, domain_id, hosts)
    except VirtualHostsUnavailable as e:
        print(f'ninode session: --separate-hosts: {e}', file=sys.stderr)
        return 2


def run_session(args, chain, name: str, mcap_path: Path, log_dir: Path, domain_id: int,
                hosts: VirtualHosts | None = None) -> int:
    """The session's processes on this host, or each on a host of its own (`hosts`: virtual hosts named after the
    nodes)."""
    env = ros_environment(domain_id=domain_id, log_dir=log_dir)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    session_id = uuid.uuid4().hex[:12]
    try:
        if hosts is not None:
            env = hosts.environment(env)     # needs the installed Fast DDS profile for separate hosts
        exes = {node: node_executable(node, env=env) for node in ('plant', 'controller', 'recorder')}
    except ExecutableNotFound as e:
        print(f'ninode session: {e}', file=sys.stderr)
        return 2
    commands = node_commands(exes, args.plant, args.controller, mcap_path, args.mode, args.duration,
                             rate_hz=args.rate_hz or 1.0 / chain.timestep, real_time_factor=args.real_time_factor,
                             use_sim_time=args.use_sim_time, strict=args.strict,
                             allow_uncertified=args.allow_uncertified, session_id=session_id,
                             wait_for_controller=getattr(args, 'wait_for_controller', True),
                             prefix=None if hosts is None else {node: hosts.command_prefix(node) for node in
                                                                SESSION_HOSTS})
    where = '' if hosts is None else ', hosts ' + ', '.join(f'{h.name} {h.address}' for h in hosts.hosts.values())
    print(f'ninode session {name}: {args.mode}, {args.duration} s, ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]}, '
          f'session id {session_id}{where}, logs in {log_dir}', flush=True)
    session = SessionProcesses(commands, env, log_dir)
    status = 0
    wall = None
    try:
        session.start()
        session.wait_until_connected(args.startup_timeout)
        steps = round(args.duration / chain.timestep)
        if args.mode == 'realtime' and args.real_time_factor > 0:
            run_timeout = args.duration / args.real_time_factor + 60.0
        else:
            run_timeout = steps / 50.0 + 60.0        # lockstep / as fast as possible: >= 50 steps/s
        wall = session.run_plant(run_timeout)
    except DomainBusy as e:
        session.stop()
        print(f'ninode session: {e}', file=sys.stderr)
        return 2
    except SessionError as e:
        print(f'ninode session: {e}', file=sys.stderr)
        status = 1
    except KeyboardInterrupt:
        print('ninode session: interrupted, stopping the nodes', file=sys.stderr)
        status = 130
    finally:
        codes = session.stop()
    for node, code in codes.items():
        if code not in (0, None) and status == 0:
            print(f'ninode session: {node} exited with {code}:\n{session.log_tail(node)}', file=sys.stderr)
            status = 1
    if mcap_path.exists():
        try:
            print(summarize(mcap_path, chain, args.mode, wall, session.controller_summary(), session.plant_summary(),
                            session.recorder_summary()))
        except Exception as e:   # noqa: BLE001 -- the recording is kept whatever the reader says
            print(f'ninode session: could not summarise {mcap_path}: {e}', file=sys.stderr)
            status = status or 1
    else:
        print(f'ninode session: no recording was written ({mcap_path})', file=sys.stderr)
        status = status or 1
    return status


def parameter_override(name: str, value) -> list[str]:
    """['-p', 'name:=text'] whose text rcl reads back as exactly `value` and of its type. rcl reads the text after
    ':=' as YAML, so a str goes single-quoted ('' for a quote): unquoted, a session id of digits only became an
    INTEGER (the node then refused it) and a path with ' #' lost everything after it (a comment). bool is
    true/false, int and float are written in full (a float always with a point or an exponent). A str with a line
    break (YAML would fold it into a space) or a non-finite float is a ValueError: neither can be passed as is."""
    if isinstance(value, bool):
        text = 'true' if value else 'false'
    elif isinstance(value, int):
        text = str(value)
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f'parameter {name}: {value} cannot be passed to a node')
        text = repr(value)
    elif isinstance(value, str):
        if '\n' in value or '\r' in value:
            raise ValueError(f'parameter {name}: a line break cannot be passed to a node ({value!r})')
        text = "'" + value.replace("'", "''") + "'"
    else:
        raise TypeError(f'parameter {name}: {type(value).__name__} is not a parameter value')
    return ['-p', f'{name}:={text}']


def node_commands(exes: dict, plant_file, controller_file, mcap_path, mode: str, duration: float, rate_hz: float,
                  real_time_factor: float = 1.0, use_sim_time: bool = False, strict: bool = False,
                  allow_uncertified: bool = False, prefix: dict | None = None, session_id: str = '',
                  wait_for_controller: bool = True) -> dict:
    """The command lines of a session's nodes, in start order (recorder, controller, plant; no recorder when
    mcap_path is None). The plant starts paused and stops after `duration` sim seconds; with wait_for_controller it
    takes no step before the controller reports ready (see the module docstring). prefix: node -> argv to put
    in front (e.g. ['chrt', '-f', '50']). session_id: given to every node, which then accept only each other's
    messages (JointState frame_id, command layout label, plant report)."""
    def overrides(**values) -> list[str]:
        return [word for name, value in values.items() for word in parameter_override(name, value)]

    prefix = prefix or {}
    commands = {}
    if mcap_path is not None:
        commands['recorder'] = [str(exes['recorder']), '--ros-args',
                                *overrides(output=str(mcap_path), plant_params_file=str(plant_file),
                                           controller_params_file=str(controller_file))]
    commands['controller'] = [
        str(exes['controller']), '--ros-args', '--params-file', str(controller_file),
        *overrides(plant_params_file=str(plant_file), mode=mode, rate_hz=float(rate_hz), strict=bool(strict),
                   require_certificate=not allow_uncertified, use_sim_time=bool(use_sim_time and mode == 'realtime'))]
    commands['plant'] = [str(exes['plant']), '--ros-args', '--params-file', str(plant_file),
                         *overrides(mode=mode, duration=float(duration), start_paused=True,
                                    real_time_factor=float(real_time_factor),
                                    wait_for_controller=bool(wait_for_controller))]
    if session_id:
        commands = {node: argv + parameter_override('session_id', session_id) for node, argv in commands.items()}
    return {node: list(prefix.get(node, [])) + argv for node, argv in commands.items()}


def plant_controller_topics() -> dict:
    """The endpoints of a session without recorder."""
    return {JOINT_STATES_TOPIC: (PLANT_NODE, {CONTROLLER_NODE}), COMMANDS_TOPIC: (CONTROLLER_NODE,
                                                                                                {'plant'})}


class SessionProcesses:
    """The three node processes of a session and this process's view of their graph."""

    def __init__(self, commands: dict, env: dict, log_dir: Path, topics: dict | None = None):
        """commands: node -> command line (started in this order); topics: the endpoints to wait for (TOPICS)."""
        self.commands = commands
        self.topics = TOPICS if topics is None else topics
        self.env = env
        self.log_dir = Path(log_dir)
        self.procs: dict[str, subprocess.Popen] = {}
        self.participant = None

    def start(self) -> None:
        """Start the node processes; SessionError (nothing started) when the domain already has session nodes or
        endpoints -- another session, or someone's plant, that this session's nodes would talk to."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.participant = Participant('ninode_session', self.env)
        busy = self.occupants(DISCOVERY_WAIT_S)
        if busy:
            raise DomainBusy(f'ROS_DOMAIN_ID={self.env["ROS_DOMAIN_ID"]} is already in use ({"; ".join(busy)}); '
                             'stop that session or choose another --domain-id')
        for node in self.commands:
            log = open(self.log_dir / f'{node}.log', 'w')
            self.procs[node] = subprocess.Popen(self.commands[node], env=self.env, stdout=log,
                                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            log.close()

    def occupants(self, wait: float) -> list[str]:
        """What already runs on the domain that a session would collide with (after `wait` s of discovery, and up to
        NAME_WAIT_S more while a publisher found is still unnamed, so that the refusal can name it)."""
        self.participant.spin_for(wait)
        deadline = time.monotonic() + NAME_WAIT_S
        while True:
            names = {name for name, _ in self.participant.node.get_node_names_and_namespaces()} - {'ninode_session'}
            found = [f'node {name}' for name in sorted(names & SESSION_NODE_NAMES)]
            unnamed = False
            for topic in sorted(set(self.topics) | {PLANT_REPORT_TOPIC}):
                pubs = self.participant.endpoint_nodes(topic)[0] - {'ninode_session'}
                unnamed = unnamed or UNNAMED_NODE in pubs
                if pubs:
                    found.append(f'publishers on {topic}: {sorted(pubs)}')
            if not unnamed or time.monotonic() > deadline:
                return found
            self.participant.spin_for(0.1)

    def check_alive(self, except_plant: bool = False) -> None:
        for node, proc in self.procs.items():
            if except_plant and node == 'plant':
                continue
            if proc.poll() is not None:
                raise SessionError(f'{node} exited with {proc.returncode}:\n{self.log_tail(node)}')

    def missing_endpoints(self) -> list[str]:
        missing = []
        for topic, (publisher, subscribers) in self.topics.items():
            pubs, subs = self.participant.endpoint_nodes(topic)
            if publisher not in pubs:
                missing.append(f'{publisher} -> {topic}')
            missing += [f'{topic} -> {s}' for s in sorted(subscribers - subs)]
        return missing

    def wait_until_connected(self, timeout: float) -> None:
        """Until every session endpoint is in the graph (SessionError naming the missing ones, or a dead node)."""
        end = time.monotonic() + timeout
        while True:
            self.check_alive()
            missing = self.missing_endpoints()
            if not missing:
                break
            if time.monotonic() > end:
                raise SessionError(f'the nodes did not connect within {timeout} s; missing: {missing}')
            self.participant.spin_for(0.1)
        self.participant.spin_for(SETTLE_S)
        doubles = self.duplicates()
        if doubles:       # discovery was slower than DISCOVERY_WAIT_S before start: another session shares the domain
            raise DomainBusy(f'ROS_DOMAIN_ID={self.env["ROS_DOMAIN_ID"]} is already in use by other nodes '
                             f'({"; ".join(doubles)}); stop them or choose another --domain-id (this session\'s '
                             'nodes were stopped before the plant ran)')

    def duplicates(self) -> list[str]:
        """Session node names or session topics with more participants than this session's own."""
        names = [name for name, _ in self.participant.node.get_node_names_and_namespaces()]
        found = [f'{names.count(name)} nodes named {name}' for name in sorted(SESSION_NODE_NAMES)
                 if names.count(name) > 1]
        for topic in self.topics:
            count = self.participant.node.count_publishers(topic)
            if count > 1:
                found.append(f'{count} publishers on {topic}')
        return found

    def run_plant(self, timeout: float) -> float:
        """Unpause the plant and wait for it to finish; returns the wall seconds it ran."""
        try:
            response = self.participant.call(SetBool, SET_PAUSE_SERVICE, SetBool.Request(data=False), timeout=30)
        except TimeoutError as e:
            raise SessionError(f'could not start the plant: {e}') from None
        if not response.success:
            raise SessionError(f'the plant refused to start: {response.message}')
        started = time.monotonic()
        plant = self.procs['plant']
        while plant.poll() is None:
            self.check_alive(except_plant=True)
            if time.monotonic() - started > timeout:
                raise SessionError(f'the plant did not finish within {timeout:.0f} s')
            self.participant.spin_for(0.1)
        wall = time.monotonic() - started
        if plant.returncode != 0:
            raise SessionError(f'plant exited with {plant.returncode}:\n{self.log_tail("plant")}')
        self.participant.spin_for(SETTLE_S)    # the last state's answer and diagnostics reach the recorder
        return wall

    def stop(self) -> dict:
        """Stop every process (controller and plant before the recorder); returns their exit codes."""
        codes = {}
        for node in sorted(self.procs, key=lambda node: node == 'recorder'):
            proc = self.procs.get(node)
            if proc is not None:
                codes[node] = stop_process(proc)
        if self.participant is not None:
            self.participant.close()
        return codes

    def log_tail(self, node: str) -> str:
        try:
            text = (self.log_dir / f'{node}.log').read_text(errors='replace')
        except OSError:
            return ''
        return text[-LOG_TAIL:]

    def controller_summary(self) -> dict | None:
        match = re.search(r'controller: summary (\{.*\})', self.log_tail('controller'))
        return json.loads(match.group(1)) if match else None

    def recorder_summary(self) -> str | None:
        match = re.search(r'foreign dropped .*', self.log_tail('recorder'))
        return f'recorder: {match.group(0)}' if match else None

    def plant_summary(self) -> str | None:
        match = re.search(r'plant: \d+ steps.*', self.log_tail('plant'))
        return match.group(0) if match else None


class ControlWindow:
    """The recorded commands counted as control: from the plant's first state (publish time) up to the first command
    published after its last state (the answer to it). ticks / zero_force: inside; before / after: outside (zero
    force while the plant waited, stale ticks after it stopped)."""

    def __init__(self, ticks: int, zero_force: int, before: int, after: int):
        self.ticks, self.zero_force, self.before, self.after = ticks, zero_force, before, after


def control_window(session) -> ControlWindow:
    commands = session.topics.get(COMMANDS_TOPIC)
    if commands is None or not len(commands) or not len(session.joint_states):
        return ControlWindow(0, 0, 0, 0)
    first, last = session.joint_states.publish_time.min(), session.joint_states.publish_time.max()
    published = commands.publish_time
    before = published < first
    late = np.nonzero(published > last)[0]
    after = np.zeros(len(published), bool)
    after[late[1:]] = True                     # late[0] answers the last state
    inside = ~before & ~after
    zero = np.all(commands.forces == 0.0, axis=1)
    return ControlWindow(int(inside.sum()), int((zero & inside).sum()), int(before.sum()), int(after.sum()))


# The controller summary's counts of measurements, outputs and reports it did not use (controller_node.stats).
CONTROLLER_DROPS = ('invalid_measurements', 'foreign_measurements', 'old_stamps', 'future_stamps',
                    'measurements_before_report', 'nonfinite_outputs', 'nonfinite_storage', 'foreign_reports',
                    'invalid_reports')


def summarize(path, chain, mode: str, wall: float | None, controller: dict | None, plant: str | None,
              recorder: str | None = None) -> str:
    """One paragraph about a recorded session, with what each node dropped and why."""

    session = read_session(path)
    counts = ', '.join(f'{len(series)} {topic}' for topic, series in sorted(session.topics.items())) or 'nothing'
    if JOINT_STATES_TOPIC not in session.topics or not len(session.joint_states):
        return f'Session {path} ({mode}): no joint states recorded; recorded {counts}.'
    js = session.joint_states
    rows = check_stamps(js.stamp_ns, js.positions, js.velocities, js.efforts).rows     # the measurements, in order
    q = js.positions[rows]
    steps = len(rows) - 1
    parts = [f'Session {path} ({mode}): {steps} steps = {steps * chain.timestep:.6g} s of sim time']
    if wall:
        parts[0] += f' in {wall:.2f} s wall ({steps / wall:.0f} steps/s)'
    parts.append(f'recorded {counts}')
    if steps:
        j = recorded_cost(js.stamp_ns[rows], q, js.velocities[rows], js.efforts[rows], chain.timestep,
                          across_gaps=True)
        q_start, q_end = float(np.linalg.norm(q[0])), float(np.linalg.norm(q[-1]))
        parts.append(f'cost J = {j:.8g}; |q| {q_start:.4g} -> {q_end:.4g} (x{q_end / q_start:.3g})'
                     if q_start else f'cost J = {j:.8g}; final |q| = {q_end:.4g}')
    if controller:
        late = controller['late_ticks'] + controller['missed_releases']
        window = control_window(session)
        parts.append(f'controller: {window.ticks} ticks, {late} late'
                     + (f' ({100 * (1 - controller["on_time_fraction"]):.2f} %)'
                        if controller.get('on_time_fraction') is not None else '')
                     + f', {window.zero_force} zero-force, compute p50 '
                     f'{1e6 * controller["compute_p50_s"]:.0f} us / p99 {1e6 * controller["compute_p99_s"]:.0f} us')
        if window.before or window.after:
            parts.append(f'not control (the plant was not running): {window.before} ticks before its first state, '
                         f'{window.after} after its last')
        dropped = {name: controller[name] for name in CONTROLLER_DROPS if controller.get(name)}
        parts.append(f'controller dropped {json.dumps(dropped)}' if dropped else 'controller dropped nothing')
    if plant:
        parts.append(plant)
    if recorder:
        parts.append(recorder)
    return '; '.join(parts) + '.'
