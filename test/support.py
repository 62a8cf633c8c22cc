"""What several test modules share: paths and constants, the ROS environment of the processes a test starts, node
processes and the test-side participants that talk to them, recorded sessions, and a few small checks. Plain
functions, constants and small classes only; the fixtures are in conftest.py. No test module imports another.

Importing this module configures JAX (float64, synchronous dispatch) before anything here or in a test builds a
controller; conftest.py imports it, so that holds for every test module.
"""
import contextlib
import itertools
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String

from ninode_ros.files.controller_file import load_controller, save_controller
from ninode_ros.interface import PLANT_REPORT_TOPIC
from ninode_ros.model import certified_loop, closed_loop, controllers
from ninode_ros.model.jax_config import configure_jax
from ninode_ros.ros.env import LENT_DOMAIN_VARIABLE, MAX_DOMAIN_ID, Participant, claim_free_domain, node_executable
from ninode_ros.ros.recorder_node import SessionWriter
from ninode_ros.sessions import schema as ms
from ninode_ros.sessions.reader import (
    ClockSeries,
    Float64Arrays,
    Float64Series,
    JointStates,
    MessageList,
    read_raw_messages,
    read_session,
)
from plant_sim.chain import load_chain, paper_chain
from plant_sim.dynamics import plant_arrays, plant_eta
from plant_sim.mujoco_plant import MujocoPlant
from plant_sim.plant_report import PlantReport

configure_jax()      # before any controller is built: float64

# ------------------------------------------------------------------------------------------------ paths, constants
REPO = Path(__file__).resolve().parents[1]
PARAMS = REPO / 'params'
PLANT = PARAMS / 'plant_3mass.yaml'                     # the paper's 3-mass chain
TRAINED_NINODE = PARAMS / 'ninode_3mass_r1.yaml'        # the committed, trained controllers (r = 1)
TRAINED_PPF = PARAMS / 'ppf_3mass_r1.yaml'
VENV = Path(sys.prefix)
NINODE = VENV / 'bin' / 'ninode'

CHAIN = paper_chain(1.0)
ETA = plant_eta(CHAIN)
ARRAYS = plant_arrays(CHAIN)
# A small NINODE configuration (one MonLip sub-layer, one hidden J/R layer) for the checks that compile many
# functions: the guarantees do not depend on the sizes; the default configuration is checked by the closed-loop tests.
SMALL = {'widths': (8,), 'jr_hidden': (8,)}
DG = {'integrator': 'discrete_gradient'}
ROLLOUT = jax.jit(certified_loop.dissipative_rollout, static_argnums=(4,))

PROCESS_TIMEOUT = 120   # s to wait for a node process; generous for a loaded machine, nothing is asserted about time
CLI_TIMEOUT = 300       # s for a whole `ninode` command run (a session, a replay); likewise generous
SESSION_TIMEOUT = 600   # s for a `ninode session` of up to 10 s (across virtual hosts, on a loaded machine)

COMMANDS = '/ninode_controller/commands'
QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
REPORT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


# -------------------------------------------------------------------------------------------- a held ROS domain
# Every ROS process a test starts runs on a domain id this process holds while they run (ninode_ros.ros.env.hold_domain:
# a lock file per id on this machine), so a second copy of the suite, a `ninode session` or anything else that takes
# its id the same way never shares it; the children get it lent (LENT_DOMAIN_VARIABLE), so a `ninode session` they
# run takes the held domain instead of refusing it.
_next_domain = itertools.count(os.getpid() % MAX_DOMAIN_ID)


@contextlib.contextmanager
def held_ros_env(folder: Path):
    """Environment for processes that start rclpy, on a ROS_DOMAIN_ID this process holds until the with block ends:
    loopback discovery, the domain lent to the children, the venv as ament prefix, logs below `folder`.
    conftest's ros_env fixture is this for one test; a fixture of wider scope (a recorded session) holds one while its
    processes run."""
    domain, lock = claim_free_domain(1 + next(_next_domain) % MAX_DOMAIN_ID)
    try:
        env = dict(os.environ)
        env.update({
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
            'ROS_DOMAIN_ID': str(domain),
            LENT_DOMAIN_VARIABLE: f'{domain}:{os.getpid()}',
            'ROS_LOG_DIR': str(Path(folder) / 'ros_log'),
            'ROS_HOME': str(Path(folder) / 'ros_home'),
            'AMENT_PREFIX_PATH': str(VENV),
            'PYTHONUNBUFFERED': '1',
        })
        yield env
    finally:
        lock.close()


# ----------------------------------------------------------------------------------------------------- controllers
def randomized(params, seed, scale=0.5):
    """params with every leaf perturbed by N(0, scale^2) (numpy noise: no PRNG compilation), so that biases and Cayley
    scales are away from their init values."""
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda leaf: jnp.asarray(leaf + scale * rng.standard_normal(np.shape(leaf))), params)


def random_points(seed, count, dim, scale=1.0):
    """count points in R^dim with N(0, scale^2) coordinates (numpy's generator seeded with `seed`), as a JAX array."""
    return jnp.asarray(scale * np.random.default_rng(seed).standard_normal((count, dim)))


def leaves_equal(a, b):
    """Every leaf of the pytree a equals the one of b, exactly."""
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
               zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def generated_controller(folder: Path, kind: str) -> Path:
    """<folder>/<kind>.yaml: a certified, randomly initialised controller of `kind` (seed 0, default configuration)
    for the paper's chain, saved with that plant."""
    chain = load_chain(PLANT)
    path = folder / f'{kind}.yaml'
    save_controller(path, controllers.init_controller(kind, {'n': 3}, 0, plant_eta(chain)), plant=chain)
    return path


# -------------------------------------------------------------------------------------------------- node processes
def start_plant(ros_env, params_file, *overrides, remaps=()):
    """The plant node with these `-p` overrides and `-r` remaps (name:=new_name)."""
    cmd = [str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file', str(params_file)]
    for o in overrides:
        cmd += ['-p', o]
    for remap in remaps:
        cmd += ['-r', remap]
    return subprocess.Popen(cmd, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def plant_summary(out: str) -> dict:
    """The counts of the plant's summary line."""
    match = re.search(r'plant: (\d+) steps, (\d+) rejected commands, (\d+) unexpected, (\d+) foreign, (\d+) resends, '
                      r'(\d+) slipped; rejected (\{.*?\}), lost (\d+), mujoco_warnings (\{.*?\})'
                      r'(?:, controller reports ignored: \d+ foreign, \d+ invalid)?$', out, re.M)
    assert match, out[-3000:]
    steps, rejected, unexpected, foreign, resends, slipped, by_fault, lost, warnings = match.groups()
    return {'steps': int(steps), 'rejected': int(rejected), 'unexpected': int(unexpected), 'foreign': int(foreign),
            'resends': int(resends), 'slipped': int(slipped), 'by_fault': json.loads(by_fault), 'lost': int(lost),
            'mujoco_warnings': json.loads(warnings)}


def controller_cmd(ros_env, controller_file, *overrides, plant=None):
    cmd = [str(node_executable('controller', env=ros_env)), '--ros-args']
    if controller_file is not None:
        cmd += ['--params-file', str(controller_file)]
    if plant is not None:
        cmd += ['-p', f'plant_params_file:={plant}']
    for o in overrides:
        cmd += ['-p', o]
    return cmd


def start_controller(ros_env, controller_file, *overrides, plant=None):
    return subprocess.Popen(controller_cmd(ros_env, controller_file, *overrides, plant=plant), env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def summary_of(output: str) -> dict:
    """The controller's summary line (JSON)."""
    return json.loads(re.search(r'controller: summary (\{.*\})', output).group(1))


def start_recorder(ros_env, tmp_path, output, *params):
    """The recorder (python -m ninode_ros.ros.recorder_node), its output in tmp_path/recorder.log."""
    args = [sys.executable, '-m', 'ninode_ros.ros.recorder_node', '--ros-args', '-p', f'output:={output}']
    for p in params:
        args += ['-p', p]
    log = open(tmp_path / 'recorder.log', 'w')
    return subprocess.Popen(args, cwd=REPO, env=ros_env, stdout=log, stderr=subprocess.STDOUT)


# ------------------------------------------------------------------------------- the test's side of the topics
def stamp_ns(msg: JointState) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


class LockstepAnswerer:
    """A test controller: answers every new /joint_states stamp with answers[k] (k = index of the new state)."""

    def __init__(self, probe: Participant, answers):
        self.states: list[JointState] = []
        self.answers = answers
        self.pub = probe.node.create_publisher(Float64MultiArray, COMMANDS, QOS)
        probe.node.create_subscription(JointState, '/joint_states', self.on_state, QOS)
        self.enabled = True

    def on_state(self, msg):
        if self.states and stamp_ns(msg) == stamp_ns(self.states[-1]):
            return   # a resend: answered already
        self.states.append(msg)
        k = len(self.states) - 1
        if self.enabled and k < len(self.answers):
            self.pub.publish(Float64MultiArray(data=list(self.answers[k])))


def publish_report(probe, chain, session_id=''):
    """Publish a plant report for `chain` as the plant node does (transient local); keep the returned publisher."""
    pub = probe.node.create_publisher(String, PLANT_REPORT_TOPIC, REPORT_QOS)
    pub.publish(String(data=PlantReport(chain, session_id).to_json()))
    return pub


def offline(chain, forces):
    """(q, v) of MuJoCo stepped offline from the chain's initial state with `forces`: len(forces) + 1 rows each."""
    plant = MujocoPlant(chain)
    q, v = [plant.q], [plant.v]
    for f in forces:
        plant.step(f)
        q.append(plant.q)
        v.append(plant.v)
    return np.array(q), np.array(v)


# ------------------------------------------------------------------------------------------------ recorded sessions
def run_cli(*args, env=None, timeout=CLI_TIMEOUT):
    """`python -m ninode_ros.cli ARGS` in the repository, its output captured."""
    return subprocess.run([sys.executable, '-m', 'ninode_ros.cli', *map(str, args)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def run_session(env: dict, out: Path, name: str, plant: Path, controller: Path, *extra, mode: str = 'lockstep',
                duration: float = 10.0) -> tuple[Path, str]:
    """The installed `ninode session` (plant, controller and recorder processes) with `env` (a held domain) and any
    `extra` flags; asserts that it exits 0 and returns (the recording <out>/<name>.mcap, the command's stdout)."""
    result = subprocess.run([str(NINODE), 'session', '--duration', str(duration), '--mode', mode, '--plant',
                             str(plant), '--controller', str(controller), '--out', str(out), '--name', name,
                             *map(str, extra)], env=env, capture_output=True, text=True, timeout=SESSION_TIMEOUT)
    assert result.returncode == 0, result.stdout + result.stderr
    return Path(out) / f'{name}.mcap', result.stdout


def record_session(folder: Path, name: str, controller: Path, mode: str, duration: float, plant: Path = PLANT) -> Path:
    """run_session on a domain held for it, its ROS logs in <folder>/<name>.env: the recording <folder>/<name>.mcap."""
    with held_ros_env(folder / f'{name}.env') as env:
        return run_session(env, folder, name, plant, controller, mode=mode, duration=duration)[0]


def offline_rollout(plant_file: Path, controller_file: Path, n_steps: int):
    """closed_loop.rollout of the controller file on the chain of the plant file from its initial state: what a
    session of n_steps records, computed offline."""
    chain = load_chain(plant_file)
    params, _ = load_controller(controller_file, plant=chain)
    return closed_loop.rollout(params, plant_arrays(chain), jnp.asarray(chain.initial_positions),
                               jnp.asarray(chain.initial_velocities), n_steps, chain.timestep)


def with_weight(params, path: tuple, value: float):
    """params (a ControllerParams) with every entry of the weight at `path` (a tuple of keys) set to `value`."""
    def set_in(tree, keys):
        if not keys:
            return jnp.full_like(tree, value)
        return {**tree, keys[0]: set_in(tree[keys[0]], keys[1:])}
    return controllers.ControllerParams(params.kind, params.config, set_in(params.weights, path))


def rewrite_checkpoint(path: Path, change):
    """Apply change(arrays) to the training checkpoint (npz) at path, given as a dict of its arrays, and write it
    back."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    change(arrays)
    with open(path, 'wb') as f:
        np.savez(f, **arrays)


def rewrite(source: Path, target: Path, change) -> Path:
    """A copy of a recorded session written as the recorder writes it, its messages -- a list of [topic, log_time,
    publish_time, CDR bytes] in file order -- changed by `change(messages)` first."""
    raw = read_raw_messages(source)
    session = read_session(source)
    publish = {}
    for topic, series in session.topics.items():
        publish[topic] = list(series.publish_time)
    messages, seen = [], dict.fromkeys(publish, 0)
    for log, topic, data in raw.messages:
        messages.append([topic, log, int(publish[topic][seen[topic]]), data])
        seen[topic] += 1
    messages = change(messages)
    custom = {k: v for k, v in session.metadata.custom_data.items() if k != ms.KEY_END_NS}   # written on close
    writer = SessionWriter(target, custom)
    channels = {topic: writer.add_topic(topic, type_name, []) for topic, (type_name, _) in raw.topics.items()}
    for topic, log, publish_time, data in messages:
        writer.write(channels[topic], log, publish_time, data)
    writer.close()
    return target


def bits(a):
    """The float64 values of `a` as their bit patterns (uint64): equal means identical, NaNs and -0.0 included."""
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def assert_matches_mcap_ros2(session, path):
    """Every message mcap_ros2 decodes from `path` equals the fast path's row for it, bit for bit."""
    index = dict.fromkeys(session.topics, 0)
    with open(path, 'rb') as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            log_time_order=False))
    for _, channel, message, msg in decoded:
        topic = channel.topic
        i = index[topic]
        index[topic] += 1
        s = session[topic]
        assert s.log_time[i] == message.log_time and s.publish_time[i] == message.publish_time
        assert s.sequence[i] == message.sequence == i
        if isinstance(s, JointStates):
            assert s.stamp_ns[i] == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert s.t[i] == msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            assert s.frame_id == msg.header.frame_id and list(s.names) == list(msg.name)
            for ours, theirs in ((s.positions, msg.position), (s.velocities, msg.velocity),
                                 (s.efforts, msg.effort)):
                assert ours.shape[1] == len(theirs)
                assert np.array_equal(bits(ours[i]), bits(theirs))
        elif isinstance(s, Float64Arrays):
            assert np.array_equal(bits(s.data[i]), bits(msg.data))
            assert s.dims == tuple((d.label, d.size, d.stride) for d in msg.layout.dim)
            assert s.data_offset == msg.layout.data_offset
        elif isinstance(s, Float64Series):
            assert bits(s.data[i]) == bits(msg.data)
        elif isinstance(s, ClockSeries):
            assert s.stamp_ns[i] == msg.clock.sec * 10**9 + msg.clock.nanosec
        else:
            assert isinstance(s, MessageList)
            assert repr(s.messages[i]) == repr(msg)
    assert index == {topic: len(s) for topic, s in session.topics.items()}


def rms_decay(q, steps, window):
    """RMS |q| over the last `window` steps relative to the first `window` (a phase-independent measure of
    convergence); q[i] is the state at step steps[i] (increasing, gaps allowed)."""
    norms = np.linalg.norm(q, axis=1)
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))   # noqa: E731
    return rms(norms[steps > steps[-1] - window]) / rms(norms[steps < steps[0] + window])
