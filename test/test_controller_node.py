"""The `ninode_controller` node as a process: refuses bad controller files with a clear message, answers each
lockstep measurement exactly once with controllers.step, zero force for bad or stale measurements, and exposes its
configuration as ROS parameters.

Controllers come from conftest's controller_files (random initialisation, certified for the paper's plant, made with
the package's own init_controller/save_controller); each node process runs the installed executable on its own
ROS_DOMAIN_ID.
"""
import dataclasses
import math
import re
import subprocess

import jax
import numpy as np
import pytest
from rcl_interfaces.srv import GetParameters
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from ninode_ros.files import controller_file
from ninode_ros.model import controllers
from ninode_ros.ros.env import Participant, stop_process
from plant_sim.chain import save_chain
from plant_sim.dynamics import plant_eta, plant_stiffness

from support import QOS, controller_cmd, publish_report, start_controller, summary_of


def edited(path, tmp_path, name, old, new, count=1):
    text = path.read_text()
    assert old in text, old
    target = tmp_path / name
    target.write_text(text.replace(old, new, count))
    return target


def test_bad_controller_files_are_refused_with_a_clear_message(ros_env, controller_files, tmp_path):
    """Every case starts a controller process (in parallel); each must exit 2 naming the problem."""
    chain = controller_files['chain']
    ninode, plant = controller_files['ninode'], controller_files['plant']
    weak_plant = tmp_path / 'weak_plant.yaml'          # eta 10x smaller: the certificate cannot hold
    save_chain(dataclasses.replace(chain, k_linear=tuple(k / 10 for k in chain.k_linear)), weak_plant)
    heavier_plant = tmp_path / 'heavier_plant.yaml'    # same eta (same springs), other masses: another plant hash
    save_chain(dataclasses.replace(chain, masses=tuple(2 * m for m in chain.masses)), heavier_plant)
    first_value = re.search(r'values: \[(-?[0-9.e-]+)', ninode.read_text()).group(1)
    cases = {
        'missing type': (edited(ninode, tmp_path, 'no_type.yaml', '      type: ninode\n', ''), [], plant,
                         'controller.type is missing'),
        'wrong shape': (edited(ninode, tmp_path, 'shape.yaml', 'shape: [6]', 'shape: [7]'), [], plant,
                        'shape = [7] but the config needs [6]'),
        'NaN weight': (edited(ninode, tmp_path, 'nan.yaml', f'values: [{first_value}', 'values: [.nan'), [],
                       plant, 'is not finite'),
        'edited weight': (edited(ninode, tmp_path, 'hash.yaml', f'values: [{first_value}',
                                 f'values: [{float(first_value) + 1e-3!r}'), [], plant,
                          'content_hash'),
        'certificate vs plant_eta': (ninode, ['plant_eta:=0.5'], None,
                                     'certificate against eta = 0.5 (parameter plant_eta) fails: certificate violated'),
        'certificate vs weak plant': (ninode, [], weak_plant, 'certificate violated'),
        'strict plant hash': (ninode, ['strict:=true'], heavier_plant,
                              'is not the plant the controller was made for'),
        'uncertified lstm': (controller_files['lstm'], [], plant, 'has no stability certificate'),
        'no controller file': (None, [], plant, 'no controller file'),
        'bad mode': (ninode, ['mode:=fast'], plant, "mode = 'fast'"),
        'stiffness-scaled vs plant_eta': (controller_files['ninode_scaled'], ['plant_eta:=2.5'], None,
                                          "stiffness matrix, not plant_eta: set plant_params_file"),
        'stiffness-scaled vs weak plant': (controller_files['ninode_scaled'], [], weak_plant,
                                           'certificate violated: mu_hi >= sqrt(eta_S) gamma'),
        'stiffness-scaled vs recorded weak stiffness': (
            edited(controller_files['ninode_scaled'], tmp_path, 'weak_stiffness.yaml', '\n        stiffness: [25.0, '
                   '-10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]', '\n        stiffness: [2.5, -1.0, 0.0, -1.0, '
                   '3.0, -2.0, 0.0, -2.0, 2.0]'), [], None,
            'certificate against the plant stiffness matrix (controller.plant.stiffness recorded in'),
    }
    procs = {name: subprocess.Popen(controller_cmd(ros_env, f, *o, plant=p), env=ros_env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True)
             for name, (f, o, p, _) in cases.items()}
    failures = []
    for name, proc in procs.items():
        try:
            out, _ = proc.communicate(timeout=240)
        finally:
            stop_process(proc)
        message = cases[name][3]
        if proc.returncode != 2 or message not in out or 'controller: error:' not in out:
            failures.append(f'{name}: exit {proc.returncode}, expected {message!r} in:\n{out[-1500:]}')
    assert not failures, '\n\n'.join(failures)


def publish_state(pub, q, stamp_ns, names=('mass_1', 'mass_2', 'mass_3')):
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    msg.name = list(names)
    msg.position = [float(x) for x in q]
    pub.publish(msg)


def test_lockstep_answers_each_new_stamp_once_with_controllers_step(ros_env, controller_files):
    """Valid measurements get controllers.step's force (same numbers as computed here), a repeated stamp gets no
    answer, NaN and wrong-size measurements get exactly one zero-force answer and do not advance x2."""
    params = controller_files['ninode_params']
    h = controller_files['chain'].timestep
    rng = np.random.default_rng(1)
    script = []      # (stamp, q or bad positions, names)
    for k in range(40):
        script.append((k, rng.uniform(-1, 1, 3), ('mass_1', 'mass_2', 'mass_3')))
    script.insert(10, (9, script[9][1], script[9][2]))                                   # repeated stamp 9
    script[20] = (script[20][0], np.array([0.1, math.nan, 0.2]), script[20][2])           # NaN
    script[25] = (script[25][0], np.array([0.1, 0.2]), ('mass_1', 'mass_2'))             # too few joints
    script[30] = (script[30][0], script[30][1][::-1], ('mass_3', 'mass_2', 'mass_1'))    # other order: valid
    with Participant('probe', ros_env) as probe:
        commands, states, storages = [], [], []
        probe.node.create_subscription(Float64MultiArray, '/ninode_controller/commands', commands.append, QOS)
        probe.node.create_subscription(Float64MultiArray, '/ninode_controller/state', states.append, QOS)
        probe.node.create_subscription(Float64, '/ninode_controller/storage', storages.append, QOS)
        pub = probe.node.create_publisher(JointState, '/joint_states', QOS)
        report = publish_report(probe, controller_files['chain'])  # noqa: F841 (kept alive: transient local)
        proc = start_controller(ros_env, controller_files['ninode'], 'mode:=lockstep', plant=controller_files['plant'])
        try:
            probe.wait_for(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 240, 'controller')
            assert proc.poll() is None, proc.stdout.read()
            probe.spin_for(0.5)
            expected_answers, last_stamp = 0, None
            for stamp, q, names in script:
                is_new = stamp != last_stamp
                publish_state(pub, q, stamp * 2_000_000, names)
                last_stamp = stamp
                expected_answers += is_new
                if is_new:
                    probe.wait_for(lambda n=expected_answers: len(commands) == n, 30, f'answer to stamp {stamp}')
                else:
                    probe.spin_for(0.3)   # a repeated stamp: no answer may come
                    assert len(commands) == expected_answers
            computed = expected_answers - 2      # diagnostics only for computed ticks (not the 2 invalid ones)
            probe.wait_for(lambda: len(states) == len(storages) == computed, 30, 'the diagnostics')
        finally:
            stop_process(proc)
        out = proc.stdout.read()
    # the same sequence computed here with controllers.step (jitted: eager NINODE steps take seconds each)
    step = jax.jit(lambda x2, q: controllers.step(params, x2, q, None, h))
    x2 = controllers.initial_state(params)
    expected = []
    for i, (_, q, names) in enumerate(script):
        if i == 10:
            continue
        if not np.all(np.isfinite(q)) or len(q) != 3:
            expected.append(np.zeros(3))
            continue
        q = np.asarray(q)[::-1] if names[0] == 'mass_3' else q
        x2, force = step(x2, np.asarray(q, float))
        expected.append(np.asarray(force))
    got = np.array([c.data for c in commands])
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-9, atol=1e-15)
    assert np.all(np.isfinite(got)) and np.abs(got).max() > 0
    assert len(states) == len(storages) == len(expected) - 2
    assert all(len(s.data) == params.config.state_dim for s in states)
    summary = summary_of(out)
    assert summary['repeated_stamps'] == 1 and summary['invalid_measurements'] == 2
    assert summary['zero_force_ticks'] == 2 and summary['mode'] == 'lockstep'


def test_realtime_zero_force_on_stale_or_bad_measurements_and_recovery(ros_env, controller_files):
    """At 500 Hz: nothing is published before the first measurement; a stale or a NaN one gives zero force; valid
    measurements give the step's (non-zero) force again. Every published force is finite."""
    with Participant('probe', ros_env) as probe:
        commands = []
        probe.node.create_subscription(Float64MultiArray, '/ninode_controller/commands', commands.append, QOS)
        pub = probe.node.create_publisher(JointState, '/joint_states', QOS)
        report = publish_report(probe, controller_files['chain'])  # noqa: F841 (kept alive: transient local)
        proc = start_controller(ros_env, controller_files['linear_ni'], 'measurement_timeout:=0.2',
                                plant=controller_files['plant'])

        def feed_until(q, condition, what, timeout=30):
            start = len(commands)
            assert proc.poll() is None, 'the controller exited'
            for _ in range(int(timeout / 0.01)):
                if q is not None:
                    publish_state(pub, q, 0)
                probe.spin_for(0.01)
                if any(condition(c.data) for c in commands[start:]):
                    return
            raise AssertionError(f'no command {what} within {timeout} s')

        zero = lambda d: list(d) == [0.0, 0.0, 0.0]   # noqa: E731
        try:
            probe.wait_for(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 240,
                           'the controller subscribed')
            probe.spin_for(0.5)
            assert proc.poll() is None, proc.stdout.read()
            assert not commands                                   # no measurement yet: nothing published
            feed_until([0.5, 1.0, 1.5], lambda d: not zero(d), 'non-zero for a valid measurement')
            feed_until(None, zero, 'zero once the measurement is stale')
            feed_until([0.5, 1.0, 1.5], lambda d: not zero(d), 'non-zero again')
            feed_until([0.5, math.nan, 1.5], zero, 'zero for a NaN measurement')
            feed_until([0.5, 1.0, 1.5], lambda d: not zero(d), 'non-zero after the NaN')
        finally:
            stop_process(proc)
        out = proc.stdout.read()
    assert all(len(c.data) == 3 and all(math.isfinite(x) for x in c.data) for c in commands)
    summary = summary_of(out)
    assert summary['stale_ticks'] > 0 and summary['invalid_measurements'] > 0
    assert 'zero force: stale measurement' in out and 'zero force: invalid measurement: non-finite' in out


def test_configuration_is_visible_as_ros_parameters(ros_env, controller_files):
    """What `ros2 param get /ninode_controller controller.type` etc. show: the file's family, hash and config."""
    params = controller_files['ninode_params']
    with Participant('probe', ros_env) as probe:
        proc = start_controller(ros_env, controller_files['ninode'], plant=controller_files['plant'])
        names = ['controller.type', 'controller.content_hash', 'controller.config.n', 'controller.config.m',
                 'controller.config.widths', 'controller.certificate.margin', 'mode', 'rate_hz']
        try:
            response = probe.call(GetParameters, '/ninode_controller/get_parameters',
                                  GetParameters.Request(names=names), timeout=240)
        finally:
            stop_process(proc)
    values = dict(zip(names, response.values))
    assert values['controller.type'].string_value == 'ninode'
    assert values['controller.content_hash'].string_value == controller_file.content_hash(params)
    assert values['controller.config.n'].integer_value == 3
    assert values['controller.config.m'].integer_value == params.config.m
    assert list(values['controller.config.widths'].integer_array_value) == list(params.config.widths)
    cert = controllers.certificate(params, plant_eta(controller_files['chain']))
    assert values['controller.certificate.margin'].double_value == pytest.approx(cert.margin, rel=1e-12)
    assert values['mode'].string_value == 'realtime' and values['rate_hz'].double_value == 500.0


def test_stiffness_scaled_controller_runs_on_the_recorded_plant_stiffness(ros_env, controller_files):
    """Without a plant file, a stiffness-scaled NINODE is certified against controller.plant.stiffness and runs;
    both stiffness matrices are visible as parameters."""
    names = ['controller.config.design_stiffness', 'controller.plant.stiffness', 'controller.certificate.eta',
             'controller.certificate.margin']
    with Participant('probe', ros_env) as probe:
        proc = start_controller(ros_env, controller_files['ninode_scaled'])
        try:
            response = probe.call(GetParameters, '/ninode_controller/get_parameters',
                                  GetParameters.Request(names=names), timeout=240)
        finally:
            code = stop_process(proc)
    out = proc.stdout.read()
    assert code == 0, out[-2000:]
    values = dict(zip(names, response.values))
    stiffness = [float(v) for v in plant_stiffness(controller_files['chain']).ravel()]
    assert list(values['controller.config.design_stiffness'].double_array_value) == stiffness
    assert list(values['controller.plant.stiffness'].double_array_value) == stiffness
    assert values['controller.certificate.eta'].double_value == pytest.approx(1.0, rel=1e-12)
    assert values['controller.certificate.margin'].double_value == pytest.approx(0.1, rel=1e-9)
    assert 'certificate holds: ninode: eta_S = 1' in out, out[-2000:]
