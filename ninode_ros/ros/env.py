"""ROS 2 process plumbing shared by the nodes, `ninode session`, the benchmarks and the tests.

* `ros_environment(...)`: the environment of a process that starts rclpy -- loopback-only discovery
  (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless the caller's environment sets a range), a ROS_DOMAIN_ID (the
  caller's if set, otherwise the one given), the venv as ament prefix, logs in a folder of the caller's choosing.
* `node_executable(name)`: `<prefix>/lib/ninode_ros/<name>` resolved exactly as `ros2 run ninode_ros <name>` does
  (ament index -> package prefix -> executable file in lib/<package>).
* `stop_process(proc)`: SIGINT, wait, then SIGTERM, wait, then SIGKILL -- the clean way to end a node process.
* `ParameterSpec`, `declare_parameter_table(node, table)`, `unknown_parameter_overrides(node, allowed)`: every node
  declares its parameters from one table (name, default, description, read-only), use_sim_time included.
* `run_node(name, make_node, start_errors)`: the main() of every node (init, construct, spin, clean stop, summary).
* `StopRequest`: SIGINT/SIGTERM handling of a node process (the first asks for a stop, later ones are ignored).
* `spin_until_done(executor, done)`: the spin loop of every ninode_ros node (see its docstring for why not spin()).

Nothing here imports JAX; plant_sim.plant_node uses it too.
"""
from __future__ import annotations

import dataclasses
import fcntl
import gc
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from ament_index_python.packages import PackageNotFoundError, get_package_prefix
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

PACKAGE = 'ninode_ros'
NODE_EXECUTABLES = ('plant', 'controller', 'recorder')
# Fast DDS on Linux with the default port mapping accepts domain ids 0..101 (higher ids collide with the ephemeral
# port range; ROS 2 documents 0..101 as the safe range).
MAX_DOMAIN_ID = 101


# A process that holds a domain lends it to the children it starts by setting this to '<domain id>:<its pid>'
# (the test fixture ros_env does; so a test's `ninode session` runs on the test's own domain).
LENT_DOMAIN_VARIABLE = 'NINODE_DOMAIN_LENT'


class DomainInUse(RuntimeError):
    """Another process on this machine holds the domain (see hold_domain); the message names its pid."""


def hold_domain(domain_id: int, folder=None):
    """Claim ROS_DOMAIN_ID `domain_id` for this process on this machine (an exclusive flock on
    <tmp>/ninode_ros_domains/domain_<id>.lock, released by closing the returned file or when the process ends, also
    on kill -9). DomainInUse when another process holds it, unless that process lent it to this one
    (LENT_DOMAIN_VARIABLE). Sessions and the test suite hold their domains for their whole run, so two sessions, or
    two copies of the suite, on one machine never share a domain."""
    folder = Path(tempfile.gettempdir()) / 'ninode_ros_domains' if folder is None else Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock = open(folder / f'domain_{int(domain_id)}.lock', 'a+')
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        holder = lock.read().strip()[:20] or 'unknown'
        lock.close()
        if os.environ.get(LENT_DOMAIN_VARIABLE) == f'{int(domain_id)}:{holder}':
            return open(os.devnull)     # the holder lent it to this process (its child): nothing more to hold
        raise DomainInUse(f'ROS_DOMAIN_ID={domain_id} is held by another ninode session (pid {holder}); wait for it '
                          'or choose another --domain-id') from None
    lock.seek(0)
    lock.truncate()
    lock.write(str(os.getpid()))
    lock.flush()
    return lock


def claim_free_domain(start: int):
    """(domain id, lock) for the first domain id from `start` on (1..MAX_DOMAIN_ID, wrapping) that no other process
    holds (hold_domain); DomainInUse when every one is held."""
    for offset in range(MAX_DOMAIN_ID):
        candidate = 1 + (start - 1 + offset) % MAX_DOMAIN_ID
        try:
            return candidate, hold_domain(candidate)
        except DomainInUse:
            continue
    raise DomainInUse(f'every ROS_DOMAIN_ID 1..{MAX_DOMAIN_ID} is held by another process')


class ExecutableNotFound(FileNotFoundError):
    """A node executable that `ros2 run` would not find; the message says where it looked."""


def default_domain_id(pid: int | None = None) -> int:
    """A domain id in 1..100 derived from the process id, so concurrent sessions rarely share a domain."""
    return 1 + (os.getpid() if pid is None else pid) % 100


def ros_environment(base: dict | None = None, domain_id: int | None = None, log_dir=None,
                    ament_prefix=None) -> dict:
    """Environment for a child process that starts rclpy.

    base: environment to start from (default os.environ). A ROS_DOMAIN_ID or ROS_AUTOMATIC_DISCOVERY_RANGE already
    in `base` is kept (the user chose it); otherwise the range is LOCALHOST (nothing leaves the host) and the domain
    is `domain_id` (default: default_domain_id()). log_dir: ROS_LOG_DIR and ROS_HOME go below it (created).
    ament_prefix: prepended to AMENT_PREFIX_PATH (default: this interpreter's prefix, i.e. the venv) unless present.
    """
    env = dict(os.environ if base is None else base)
    if not env.get('ROS_AUTOMATIC_DISCOVERY_RANGE'):
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if not env.get('ROS_DOMAIN_ID'):
        chosen = default_domain_id() if domain_id is None else int(domain_id)
        if not 0 <= chosen <= MAX_DOMAIN_ID:
            raise ValueError(f'ROS_DOMAIN_ID {chosen} out of range 0..{MAX_DOMAIN_ID}')
        env['ROS_DOMAIN_ID'] = str(chosen)
    prefix = str(sys.prefix if ament_prefix is None else ament_prefix)
    paths = [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if prefix not in paths:
        paths.insert(0, prefix)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(paths)
    if log_dir is not None:
        log_dir = Path(log_dir)
        (log_dir / 'ros_log').mkdir(parents=True, exist_ok=True)
        (log_dir / 'ros_home').mkdir(parents=True, exist_ok=True)
        env['ROS_LOG_DIR'] = str(log_dir / 'ros_log')
        env['ROS_HOME'] = str(log_dir / 'ros_home')
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


ACROSS_HOSTS_PROFILE = 'config/fastdds_across_hosts.xml'     # below the package's share directory


def across_hosts_profile(env: dict | None = None) -> Path:
    """The installed Fast DDS profile for nodes on separate hosts (<prefix>/share/ninode_ros/config/...);
    ExecutableNotFound when the package is not installed on `env`'s AMENT_PREFIX_PATH (default: this process's)."""
    path = node_executable('plant', env=env).parents[2] / 'share' / PACKAGE / ACROSS_HOSTS_PROFILE
    if not path.is_file():
        raise ExecutableNotFound(f'{path}: the Fast DDS profile for separate hosts is not installed (run `make '
                                 'install`)')
    return path


def across_hosts_environment(base: dict, peers) -> dict:
    """`base` with the settings of a node on one of several hosts (README.md, "Across machines"): discovery range
    SUBNET, ROS_STATIC_PEERS = `peers` (addresses; unicast discovery, so no multicast is needed), and
    FASTRTPS_DEFAULT_PROFILES_FILE = across_hosts_profile() (non-blocking UDP sends: a host that loses its link
    does not stall its publishers). rmw_fastrtps applies a profile's transports with the range SUBNET and not with
    LOCALHOST (measured), hence SUBNET; the profile still opens no multicast discovery locator."""
    peers = [str(p) for p in peers]
    if not peers or any(not p or ';' in p or p != p.strip() for p in peers):
        raise ValueError(f'static peers {peers}: one address or host name each, no ";" or spaces')
    env = dict(base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    env['ROS_STATIC_PEERS'] = ';'.join(peers)
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(across_hosts_profile(env if env.get('AMENT_PREFIX_PATH') else None))
    return env


def node_executable(name: str, package: str = PACKAGE, env: dict | None = None) -> Path:
    """`<prefix>/lib/<package>/<name>` as `ros2 run <package> <name>` resolves it; ExecutableNotFound otherwise.

    env: the environment whose AMENT_PREFIX_PATH is searched (default os.environ).
    """
    saved = os.environ.get('AMENT_PREFIX_PATH')
    if env is not None:
        os.environ['AMENT_PREFIX_PATH'] = env.get('AMENT_PREFIX_PATH', '')
    try:
        prefix = Path(get_package_prefix(package))
    except (OSError, PackageNotFoundError) as e:
        raise ExecutableNotFound(f'package {package!r} not found on AMENT_PREFIX_PATH='
                                 f'{os.environ.get("AMENT_PREFIX_PATH", "")!r} ({e}); run `make install`') from None
    finally:
        if env is not None:
            if saved is None:
                os.environ.pop('AMENT_PREFIX_PATH', None)
            else:
                os.environ['AMENT_PREFIX_PATH'] = saved
    path = prefix / 'lib' / package / name
    if not path.is_file() or not os.access(path, os.X_OK):
        raise ExecutableNotFound(f'{path}: no executable {name!r} of package {package!r} (run `make install`)')
    return path


def stop_process(proc: subprocess.Popen, interrupt_timeout: float = 10.0, terminate_timeout: float = 5.0) -> int:
    """End a node process cleanly: SIGINT (what Ctrl-C sends), then SIGTERM, then SIGKILL. Returns its exit code."""
    for sig, timeout in ((signal.SIGINT, interrupt_timeout), (signal.SIGTERM, terminate_timeout)):
        if proc.poll() is not None:
            return proc.returncode
        proc.send_signal(sig)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
    proc.kill()
    return proc.wait()


def spin_until_done(executor, done=None, stop=None, poll_period: float = 0.1) -> None:
    """Spin `executor` until the future `done` completes, `stop` (a StopRequest) is requested or rclpy shuts down.

    rclpy 7.1.6's experimental EventsExecutor never fires timers and ignores SIGINT inside a bare spin() (measured);
    spinning with a timeout does both correctly, so every node spins through this loop. A stop request is seen
    within `poll_period` s; no callback runs after this returns.

    Before spinning, gc.freeze() moves everything allocated during start-up (rclpy, JAX, the compiled model) out of
    the cyclic collector's reach: a full collection inside the loop then scans only what the loop allocated, instead
    of pausing a tick for milliseconds.
    """

    gc.collect()
    gc.freeze()
    done = Future() if done is None else done
    while rclpy.ok() and not done.done() and not (stop is not None and stop.requested):
        executor.spin_until_future_complete(done, timeout_sec=poll_period)


# ----------------------------------------------------------------------------------------------- node parameters
@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """One row of a node's parameter table. default None needs dynamic_typing (the value's type is free)."""
    name: str
    default: object
    description: str
    read_only: bool = True       # acts at start only: `ros2 param set` is refused
    dynamic_typing: bool = False


def declare_parameter_table(node, table, use_sim_time_description: str) -> dict:
    """Declare every row of `table` on `node` (with its description and read-only flag); returns name -> value.

    use_sim_time, which rclpy declares itself, gets `use_sim_time_description` and is made read-only: every ninode_ros
    node reads it once at start, so a change at run time would be silently ignored."""
    values = {}
    for spec in table:
        descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only,
                                         dynamic_typing=spec.dynamic_typing)
        values[spec.name] = node.declare_parameter(spec.name, spec.default, descriptor).value
    node.set_descriptor('use_sim_time', ParameterDescriptor(
        type=ParameterType.PARAMETER_BOOL, read_only=True, description=use_sim_time_description))
    return values


def topic_name_problem(node, parameter: str, name: str) -> str | None:
    """None if `name` resolves to a valid topic name for `node` (relative, private and substituted names expanded),
    else one line naming the parameter, the name and rcl's reason -- before rclpy would raise it as a traceback from
    create_subscription or create_publisher."""
    try:
        node.resolve_topic_name(name)
    except RuntimeError as e:        # rclpy's RCLError: 'failed to resolve name: <reason>, at <source file>'
        reason = str(e).splitlines()[0].removeprefix('failed to resolve name: ').split(', at ')[0]
        return f'{parameter} = {name!r}: not a valid topic name: {reason}'
    return None


def parameter_table_names(table) -> list[str]:
    return [spec.name for spec in table]


def unknown_parameter_overrides(node, allowed_prefixes=()) -> list[str]:
    """The parameter overrides (-p or a params file section for this node) the node did not declare, sorted
    (use_sim_time and names under `allowed_prefixes` excepted)."""
    return sorted(name for name in node._parameter_overrides
                  if name not in node._parameters and not name.startswith(tuple(allowed_prefixes)))


def describe_unknown(unknown: list[str], known, extra: str = '') -> str:
    """One line naming the first unknown parameter (and how many more), and the known ones."""
    return (f'unknown parameter {unknown[0]!r}'
            + (f' (and {len(unknown) - 1} more: {unknown[1:]})' if len(unknown) > 1 else '')
            + f'; known: {sorted(known)}{extra}')


# ---------------------------------------------------------------------------------------------- running a node
EXIT_REFUSED = 2


class StopRequest:
    """SIGINT/SIGTERM handling of a node process, installed before rclpy.init (which then installs none).

    The first signal only records the request: the spin loop (spin_until_done) ends at its next poll, and no timer
    or subscription callback runs after it, so nothing publishes on a context that is shutting down. Every later
    signal is ignored (ros2 launch sends SIGINT to the process group, and maybe again): a stop, once begun, runs to
    its end and exits 0. release() leaves both signals ignored for the rest of the process (interpreter exit, JAX's
    atexit hooks): Python restores the default action for its own handlers at exit, not for SIG_IGN."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal: int | None = None
        for sig in self.SIGNALS:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        if self.signal is None:
            self.signal = signum

    @property
    def requested(self) -> bool:
        return self.signal is not None

    def release(self) -> None:
        for sig in self.SIGNALS:
            signal.signal(sig, signal.SIG_IGN)


def run_node(name: str, make_node, args=None, start_errors: tuple = (), executor_class=None) -> int:
    """The main() of a ninode_ros node process; returns its exit code.

    rclpy.init (rcl refusing the command line, e.g. a params file it cannot parse: one line `<name>: error: ...`,
    exit 2); node = make_node(args) (an exception of `start_errors`, or rclpy's invalid-parameter exceptions: one
    line `<name>: error: ...`, exit 2, nothing else printed); spin it on an EventsExecutor until `node.finished`
    (a Future) completes or SIGINT/SIGTERM arrives (StopRequest: a second signal is ignored; executor_class
    replaces the EventsExecutor, e.g. for raw subscriptions, which it does not support); then
    `code = node.end_run(interrupted)` with the context still valid (flush, the node's own error line); then
    `node.summary_line()` (if not None) is printed on stderr, the node destroyed and rclpy shut down. A signal
    never produces a traceback or a FATAL log: a stopped node exits with end_run's code (0 unless it failed).
    An exception that is not the fallout of a stop request propagates (a bug: its traceback is wanted)."""

    stop = StopRequest()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except rclpy_implementation.RCLError as e:
        print(f'{name}: error: {e}', file=sys.stderr)
        stop.release()
        return EXIT_REFUSED
    node = None
    code = 0
    try:
        try:
            node = make_node(args)
        except tuple(start_errors) + (InvalidParameterTypeException, InvalidParameterValueException) as e:
            print(f'{name}: error: {e}', file=sys.stderr)
            return EXIT_REFUSED
        if not stop.requested:
            executor = (EventsExecutor if executor_class is None else executor_class)()
            executor.add_node(node)
            spin_until_done(executor, node.finished, stop)
        code = node.end_run(stop.requested)
    except Exception:
        if not stop.requested:
            raise
    finally:
        stop.release()
        if node is not None:
            line = node.summary_line()
            if line:
                print(line, file=sys.stderr, flush=True)
            node.destroy_node()
        rclpy.try_shutdown()
    return code


class Participant:
    """An rclpy node in a context of its own, on the domain and discovery range of a child-process environment.

    For programs that talk to node processes they started (`ninode session`, tests, benchmarks):
        with Participant('probe', env) as p:
            p.wait_for(lambda: p.node.count_subscribers(JOINT_STATES_TOPIC) > 0, timeout=10)
    The context is shut down on exit. Spinning is explicit (`spin_for`, `wait_for`), single-threaded, in the caller.
    """

    def __init__(self, name: str, env: dict):
        # rcl reads the discovery range (and log settings) from the process environment during init; Fast DDS reads
        # its profile file at the first participant of the process only
        saved = {k: os.environ.get(k) for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS',
                                                'FASTRTPS_DEFAULT_PROFILES_FILE')}
        for k in saved:
            if env.get(k):
                os.environ[k] = env[k]
            else:
                os.environ.pop(k, None)
        try:
            self.context = Context()
            rclpy.init(context=self.context, domain_id=int(env['ROS_DOMAIN_ID']),
                       signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        self.node = Node(name, context=self.context, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self.context.ok():
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
            self.context.try_shutdown()

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def wait_for(self, condition, timeout: float, what: str = 'condition') -> None:
        """Spin until condition() is true; TimeoutError naming `what` after `timeout` seconds."""
        end = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > end:
                raise TimeoutError(f'timed out after {timeout} s waiting for {what}')
            self.executor.spin_once(timeout_sec=0.02)

    def call(self, srv_type, name: str, request, timeout: float = 10.0):
        """Call a service and return its response (TimeoutError if it is not available or does not answer)."""
        client = self.node.create_client(srv_type, name)
        try:
            self.wait_for(client.service_is_ready, timeout, f'service {name}')
            future = client.call_async(request)
            self.wait_for(future.done, timeout, f'the answer of {name}')
            return future.result()
        finally:
            self.node.destroy_client(client)

    def endpoint_nodes(self, topic: str) -> tuple[set[str], set[str]]:
        """(names of nodes publishing `topic`, names of nodes subscribed to it), as this participant sees the graph."""
        pubs = {i.node_name for i in self.node.get_publishers_info_by_topic(topic)}
        subs = {i.node_name for i in self.node.get_subscriptions_info_by_topic(topic)}
        return pubs, subs
