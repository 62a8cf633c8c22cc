"""Imperfections of the plant (plant_sim.imperfections): sensor noise, quantisation, delay, saturation, a hidden mode.

Pinned: the equations do what they say (quantised readings are multiples of the resolution within half a step,
saturated forces within the bound); the noise is a function of the seed alone, drawn row by row as the node draws
it; every malformed parameter is refused with a line naming it; the imperfect loop without imperfections IS the
nominal rollout; with a hidden mode (covered by the theorem: it is passive and carries no static force) a certified
controller still brings the chain to rest. The plant node runs the same equations: a lockstep session on a plant
with every imperfection at once records exactly the readings and forces of the offline imperfect loop, its plant
report says what ran, verification rebuilds the run from the seed and refuses a recording edited by one reading.
"""
import dataclasses
import json
import subprocess
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.files.controller_file import load_controller, save_controller
from ninode_ros.model import closed_loop, controllers, objective
from ninode_ros.sessions.reader import read_session
from ninode_ros.sessions.record import plant_step_problem, session_record
from plant_sim import imperfections as imp
from plant_sim.dynamics import plant_arrays, plant_eta
from plant_sim.plant_file import load_imperfections, load_plant
from plant_sim.plant_report import PlantReport, PlantReportError

from support import NINODE, PARAMS, PLANT, generated_controller, node_executable

IMPERFECT_PLANT = PARAMS / 'plant_3mass_imperfect.yaml'
JOINTS = ('mass_1', 'mass_2', 'mass_3')
H = 0.002


def test_quantised_readings_are_multiples_of_the_resolution_within_half_a_step():
    x = np.random.default_rng(0).normal(0, 1, 10000)
    y = imp.quantised(x, 1e-3)
    assert np.all(np.abs(y - x) <= 0.5e-3 + 1e-15)
    np.testing.assert_allclose(y / 1e-3, np.round(y / 1e-3), atol=1e-9)
    np.testing.assert_array_equal(imp.quantised(x, 0.0), x)


def test_saturated_forces_stay_within_the_bound_and_keep_their_sign():
    f = np.array([-50.0, 3.0, 40.0])
    np.testing.assert_array_equal(imp.saturated(f, np.array([30.0, 30.0, np.inf])), [-30.0, 3.0, 40.0])


def test_the_noise_is_a_function_of_the_seed_alone_drawn_row_by_row():
    a = imp.Imperfections(seed=5, noise_std=(0.1, 0.2, 0.0))
    rows = imp.noise_rows(a, 3)
    by_row = np.array([rows() for _ in range(50)])
    np.testing.assert_array_equal(by_row, imp.noise_sequence(a, 3, 50))
    np.testing.assert_array_equal(by_row, imp.noise_sequence(dataclasses.replace(a), 3, 50))
    assert not np.array_equal(by_row, imp.noise_sequence(dataclasses.replace(a, seed=6), 3, 50))
    assert np.all(by_row[:, 2] == 0) and 0.15 < np.std(by_row[:, 1]) < 0.25
    np.testing.assert_array_equal(imp.noise_sequence(imp.NONE, 3, 4), np.zeros((4, 3)))


@pytest.mark.parametrize('values, message', [
    ({'noise_std': -0.1}, 'imperfections.noise_std = -0.1: must be in'),
    ({'noise_std': float('nan')}, 'imperfections.noise_std = nan'),
    ({'noise_std': 1e300}, 'imperfections.noise_std = 1e+300: must be in'),
    ({'noise_std': [0.1, 0.1]}, 'imperfections.noise_std: 2 values for 3 joints'),
    ({'noise_std': 'loud'}, "imperfections.noise_std = 'loud': must be a number"),
    ({'noise_std': True}, 'imperfections.noise_std = True: must be a number'),
    ({'resolution': -1e-3}, 'imperfections.resolution = -0.001'),
    ({'delay_steps': -1}, 'imperfections.delay_steps = -1: must be in [0, 1000]'),
    ({'delay_steps': 10 ** 9}, 'imperfections.delay_steps = 1000000000'),
    ({'delay_steps': 1.5}, 'imperfections.delay_steps = 1.5: must be an integer'),
    ({'seed': -3}, 'imperfections.seed = -3'),
    ({'seed': 2 ** 64}, 'imperfections.seed = 18446744073709551616'),
    ({'force_saturation': [1.0, float('inf'), 1.0]}, 'imperfections.force_saturation[1] = inf'),
    ({'hidden_mode.joint': 'mass_9', 'hidden_mode.mass': 0.01, 'hidden_mode.stiffness': 1.0},
     "hidden_mode.joint = 'mass_9': the plant has no such joint"),
    ({'hidden_mode.joint': 'mass_1', 'hidden_mode.stiffness': 1.0}, 'imperfections.hidden_mode.mass is required'),
    ({'hidden_mode.mass': 0.01}, 'hidden_mode.mass is set but hidden_mode.joint is not'),
    ({'hidden_mode.joint': 'mass_1', 'hidden_mode.mass': 0.0, 'hidden_mode.stiffness': 1.0},
     'imperfections.hidden_mode.mass = 0.0: must be in'),
    ({'hidden_mode.joint': 'mass_1', 'hidden_mode.mass': 1e-4, 'hidden_mode.stiffness': 1e6},
     'h sqrt(k/m) = 200 with timestep 0.002 s; must be < 0.5'),
    ({'hidden_mode.joint': 'mass_1', 'hidden_mode.mass': 1e-3, 'hidden_mode.stiffness': 1.0,
      'hidden_mode.damping': 1.0}, 'h c/m = 2'),
    ({'noise': 0.1}, 'unknown parameter imperfections.noise'),
])
def test_a_malformed_imperfection_is_refused_naming_it(values, message):
    with pytest.raises(imp.ImperfectionError, match=None) as e:
        imp.imperfections_from_parameters(values, JOINTS, H)
    assert message in str(e.value) and '\n' not in str(e.value)


def test_the_plant_report_carries_the_imperfections_and_refuses_malformed_ones():
    plant = load_plant(IMPERFECT_PLANT)
    imperfections = load_imperfections(IMPERFECT_PLANT, plant)
    assert imperfections.active and imperfections.hidden_mode.joint == 2 and imperfections.delay_steps == 1
    report = PlantReport(plant, 'abc', 100.0, imperfections)
    assert PlantReport.from_json(report.to_json()).imperfections == imperfections
    assert PlantReport.from_json(PlantReport(plant).to_json()).imperfections == imp.NONE
    doc = report.to_dict()
    doc['imperfections']['delay_steps'] = -2
    with pytest.raises(PlantReportError, match='plant report: imperfections.delay_steps = -2'):
        PlantReport.from_dict(doc)
    assert load_imperfections(PLANT, load_plant(PLANT)) == imp.NONE


def test_certify_says_which_imperfections_of_the_plant_file_the_guarantee_covers(capsys):
    assert main(['certify', str(PARAMS / 'ninode_scaled_3mass_r1.yaml'), '--plant', str(IMPERFECT_PLANT)]) == 0
    out = capsys.readouterr().out
    assert 'certificate holds' in out
    assert ('The guarantee covers its hidden mode, not its sensor noise, quantisation, delay, saturation '
            '(docs/model.md §4.10)') in out
    assert main(['certify', str(PARAMS / 'ninode_scaled_3mass_r1.yaml'), '--plant', str(PLANT)]) == 0
    assert 'imperfections' not in capsys.readouterr().out


@pytest.fixture(scope='module')
def certified(tmp_path_factory):
    path = generated_controller(tmp_path_factory.mktemp('controller'), 'linear_ni')
    plant = load_plant(PLANT)
    params, _ = load_controller(path, plant)
    return path, plant, params


def run_imperfect(params, plant, imperfections, n_steps):
    return closed_loop.imperfect_rollout_jit(params, plant_arrays(plant), imperfections,
                                             jnp.asarray(plant.initial_positions),
                                             jnp.asarray(plant.initial_velocities), n_steps)


def lockstep_session_against_the_imperfect_loop(ros_env, folder, name, controller_file, params, plant_file,
                                                n_steps):
    """Records `ninode session --mode lockstep` of n_steps on plant_file and asserts that its plant report names the
    file's imperfections and that the published readings and applied forces of every step are those of the offline
    imperfect loop (run_imperfect) to 1e-9. Returns (session, its joint states, the first row of each stamp)."""
    plant = load_plant(plant_file)
    imperfections = load_imperfections(plant_file, plant)
    result = subprocess.run([str(NINODE), 'session', '--duration', str(n_steps * H), '--mode', 'lockstep',
                             '--plant', str(plant_file), '--controller', str(controller_file), '--out', str(folder),
                             '--name', name], env=ros_env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    session = read_session(folder / f'{name}.mcap')
    assert session.plant_report.imperfections == imperfections
    traj = run_imperfect(params, plant, imperfections, n_steps)
    js = session.joint_states
    _, first = np.unique(js.stamp_ns, return_index=True)
    rows = np.sort(first)
    q_true = np.vstack([plant.initial_positions, np.asarray(traj.q)])
    assert len(rows) == n_steps + 1
    assert np.abs(js.positions[rows] - imp.published_readings(imperfections, q_true)).max() <= 1e-9
    assert np.abs(js.efforts[rows][1:] - np.asarray(traj.force)).max() <= 1e-9
    return session, js, rows


def test_the_imperfect_loop_without_imperfections_is_the_nominal_rollout(certified):
    _, plant, params = certified
    nominal = closed_loop.rollout_jit(params, plant_arrays(plant), jnp.asarray(plant.initial_positions),
                                      jnp.asarray(plant.initial_velocities), 1000)
    same = run_imperfect(params, plant, imp.NONE, 1000)
    for a, b in zip(nominal, same):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_certified_controller_brings_the_chain_to_rest_despite_a_hidden_mode(certified):
    """The hidden mode is inside the theorem (docs/model.md §4.10): the chain still converges, just differently."""
    _, plant, params = certified
    mode = imp.Imperfections(hidden_mode=imp.HiddenMode(joint=2, mass=0.005, stiffness=50.0, damping=0.0))
    traj = run_imperfect(params, plant, mode, 10000)
    norms = np.linalg.norm(np.asarray(traj.q), axis=1)
    peak = lambda a, b: norms[int(a / H):int(b / H)].max()    # noqa: E731
    assert peak(8, 10) < 0.5 * peak(3, 5) < 0.5 * peak(0, 2)
    nominal = run_imperfect(params, plant, imp.NONE, 10000)
    assert not np.allclose(np.asarray(traj.q), np.asarray(nominal.q))      # the mode does act on the chain


@pytest.mark.slow
def test_the_imperfection_sweep_reports_every_setting_as_the_imperfect_loop_runs_it(tmp_path, certified, capsys):
    path, plant, params = certified
    out = tmp_path / 'out'
    assert main(['robustness', '--controller', str(path), '--plant', str(IMPERFECT_PLANT), '--duration', '0.5',
                 '--out', str(out)]) == 0
    report = json.loads((out / 'report.json').read_text())
    rows = report['controllers'][str(path)]
    kinds = [r['imperfection'] for r in rows]
    assert kinds == ['none'] + ['noise_std'] * 4 + ['resolution'] * 3 + ['delay_steps'] * 5 + ['saturation'] * 4 \
        + ['hidden_mode', 'all']
    assert all(r['finite'] for r in rows) and (out / 'imperfections.png').stat().st_size > 0
    assert report['theorem_covers']['hidden_mode'].startswith('yes') and report['theorem_covers']['delay_steps'] \
        .startswith('no')
    n_steps = 250
    nominal = run_imperfect(params, plant, imp.NONE, n_steps)
    assert rows[0]['J'] == pytest.approx(float(objective.cost(nominal)), rel=1e-12)
    everything = load_imperfections(IMPERFECT_PLANT, plant)
    assert rows[-1]['J'] == pytest.approx(float(objective.cost(run_imperfect(params, plant, everything, n_steps))),
                                          rel=1e-12)
    assert rows[kinds.index('saturation')]['J'] == pytest.approx(rows[0]['J'], rel=1e-12)   # at 100 % of the peak
    assert rows[kinds.index('saturation') + 3]['J'] > rows[0]['J']                          # at 10 %
    assert '| hidden_mode | k = 50 |' in (out / 'report.md').read_text()


ARM_IMPERFECTIONS = """    imperfections:
      seed: 3
      noise_std: 0.001            # rad
      resolution: 0.0001          # rad
      delay_steps: 1
      force_saturation: 20.0      # N m
      hidden_mode:
        joint: wrist
        mass: 0.001               # kg m^2: a hidden inertia on a torsional spring
        stiffness: 20.0           # N m / rad
        damping: 0.001
"""


def imperfect_arm(folder) -> Path:
    """The 3-link arm (an MJCF plant, params/plant_arm_3link.yaml) with every imperfection at once."""
    path = folder / 'plant_arm_imperfect.yaml'
    text = (PARAMS / 'plant_arm_3link.yaml').read_text().replace('mjcf: arm_3link.xml',
                                                                 f'mjcf: {PARAMS / "arm_3link.xml"}')
    path.write_text(text + ARM_IMPERFECTIONS)
    return path


@pytest.fixture(scope='module')
def arm_controller(tmp_path_factory):
    """A certified, randomly initialised linear NI controller saved with the arm, and the imperfect arm's file."""
    folder = tmp_path_factory.mktemp('arm')
    plant = load_plant(PARAMS / 'plant_arm_3link.yaml')
    path = folder / 'linear_ni_arm.yaml'
    save_controller(path, controllers.init_controller('linear_ni', {'n': 3}, 0, plant_eta(plant)), plant=plant)
    return path, imperfect_arm(folder)


@pytest.mark.slow
def test_the_imperfection_sweep_runs_on_an_mjcf_plant(tmp_path, arm_controller):
    """`ninode robustness --plant` on the arm: the row without imperfections is the nominal rollout's J, the row with
    all of the file's at once is the imperfect loop's (the plant node's equations on the MJCF tree)."""
    path, plant_file = arm_controller
    out = tmp_path / 'out'
    assert main(['robustness', '--controller', str(path), '--plant', str(plant_file), '--duration', '0.5',
                 '--out', str(out)]) == 0
    rows = json.loads((out / 'report.json').read_text())['controllers'][str(path)]
    assert all(r['finite'] for r in rows) and rows[-1]['imperfection'] == 'all'
    plant = load_plant(plant_file)
    params, _ = load_controller(path, plant)
    n_steps = 250
    assert rows[0]['J'] == pytest.approx(float(objective.cost(run_imperfect(params, plant, imp.NONE, n_steps))),
                                         rel=1e-12)
    everything = load_imperfections(plant_file, plant)
    assert everything.hidden_mode.joint == 2 and everything.delay_steps == 1
    assert rows[-1]['J'] == pytest.approx(float(objective.cost(run_imperfect(params, plant, everything, n_steps))),
                                          rel=1e-12)
    assert '| hidden_mode | k = 20 |' in (out / 'report.md').read_text()


@pytest.mark.slow
def test_a_lockstep_session_on_an_imperfect_mjcf_plant_records_the_offline_imperfect_loop(ros_env, tmp_path,
                                                                                          arm_controller):
    """The plant node on the arm with every imperfection: its readings and applied torques are those of the offline
    imperfect loop (closed_loop.imperfect_rollout on the arm's JAX tree) to 1e-9, and `replay --verify` passes."""
    path, plant_file = arm_controller
    plant = load_plant(plant_file)
    params, _ = load_controller(path, plant)
    lockstep_session_against_the_imperfect_loop(ros_env, tmp_path, 'arm', path, params, plant_file, 500)
    verify = subprocess.run([str(NINODE), 'replay', str(tmp_path / 'arm.mcap'), '--verify'], env=ros_env,
                            capture_output=True, text=True, timeout=300)
    assert verify.returncode == 0 and 'OK' in verify.stdout, verify.stdout + verify.stderr


@pytest.mark.slow
def test_a_lockstep_session_on_an_imperfect_plant_records_the_offline_imperfect_loop(ros_env, tmp_path, certified):
    """The committed imperfect plant with the saturation at 1 N, where this controller's ~1.7 N peak meets it."""
    path, _, params = certified
    plant_file = tmp_path / 'plant.yaml'
    text = IMPERFECT_PLANT.read_text()
    assert 'force_saturation: 30.0' in text
    plant_file.write_text(text.replace('force_saturation: 30.0', 'force_saturation: 1.0'))
    plant = load_plant(plant_file)
    imperfections = load_imperfections(plant_file, plant)
    session, js, rows = lockstep_session_against_the_imperfect_loop(ros_env, tmp_path, 'imperfect', path, params,
                                                                    plant_file, 1500)
    assert np.abs(js.efforts[rows]).max() <= 1.0 < np.abs(session.commands.forces).max()    # it did saturate
    record = session_record(session)
    assert plant_step_problem(record, plant, imperfections) is None
    assert 'do not follow the dynamics' in plant_step_problem(record, plant, imp.NONE)   # the model cannot explain it
    edited = dataclasses.replace(record, q=record.q.copy())
    edited.q[700, 1] += 1e-6
    problem = plant_step_problem(edited, plant, imperfections)
    assert problem.startswith('1 of the first 1501 recorded measurements do not follow')
    assert 'measurement 700' in problem
    cut = dataclasses.replace(record, stamp_ns=np.concatenate([record.stamp_ns[:900], record.stamp_ns[901:]]),
                              q=np.delete(record.q, 900, 0), v=np.delete(record.v, 900, 0),
                              effort=np.delete(record.effort, 900, 0))
    assert plant_step_problem(cut, plant, imperfections).startswith('600 measurements from measurement 900 on cannot '
                                                                    'be checked')
    verify = subprocess.run([str(NINODE), 'replay', str(tmp_path / 'imperfect.mcap'), '--verify'], env=ros_env,
                            capture_output=True, text=True, timeout=300)
    assert verify.returncode == 0 and 'OK' in verify.stdout, verify.stdout + verify.stderr
    # readings are not states: identifying the plant from them (and certifying on the result) is refused
    refit = subprocess.run([str(NINODE), 'train', '--from-mcap', str(tmp_path / 'imperfect.mcap'), '--steps', '1',
                            '--out', str(tmp_path / 'refit.yaml')], env=ros_env, capture_output=True, text=True,
                           timeout=300)
    assert refit.returncode == 2 and 'recorded on a plant with imperfections' in refit.stderr, refit.stderr
    assert len(refit.stderr.strip().splitlines()) == 1 and not (tmp_path / 'refit.yaml').exists()


@pytest.mark.parametrize('override, message', [
    ('imperfections.noise_std:=-1.0', 'imperfections.noise_std = -1.0: must be in'),
    ('imperfections.delay_steps:=5000', 'imperfections.delay_steps = 5000: must be in [0, 1000]'),
    ("imperfections.hidden_mode.joint:='mass_7'", "imperfections.hidden_mode.joint = 'mass_7'"),
    ('imperfections.nosie_std:=0.1', 'imperfections.nosie_std'),
])
def test_the_plant_node_refuses_a_malformed_imperfection(ros_env, override, message):
    result = subprocess.run([str(node_executable('plant', env=ros_env)), '--ros-args', '--params-file', str(PLANT),
                             '-p', override], env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and 'plant: error:' in result.stderr and message in result.stderr, result.stderr
    assert 'Traceback' not in result.stderr
