"""Plant files name a chain or an MJCF model (plant_sim.plant_file): one reading for every reader, refusals named,
the MJCF description carried whole by plant reports, and the chain-as-MJCF equal to the chain."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from plant_sim.chain import PlantDescriptionError, load_chain
from plant_sim.dynamics import plant_eta, plant_stiffness, stiffness_matrix
from plant_sim.mjcf_plant import MjcfDescription, MjcfDescriptionError, mjcf_from_dict
from plant_sim.mujoco_plant import MujocoPlant
from plant_sim.parameter_file import params_files_from_args
from plant_sim.plant_file import load_plant, plant_from_dict
from plant_sim.plant_node import mjcf_base_directory
from plant_sim.plant_report import PlantReport

from support import PLANT

PARAMS = Path(__file__).resolve().parent.parent / 'params'
MJCF_PLANTS = [p for p in sorted(PARAMS.glob('plant_*.yaml')) if 'model:' in p.read_text()]


def write_plant(tmp_path, body: str, name='plant.yaml') -> Path:
    path = tmp_path / name
    path.write_text('plant:\n  ros__parameters:\n' + body)
    return path


@pytest.mark.parametrize('plant_file', MJCF_PLANTS, ids=lambda p: p.name)
def test_every_committed_mjcf_plant_loads_with_a_positive_eta(plant_file):
    plant = load_plant(plant_file)
    assert isinstance(plant, MjcfDescription)
    assert plant.n == len(plant.initial_positions) == len(plant.joint_names)
    assert plant_eta(plant) > 0
    assert np.linalg.eigvalsh(plant_stiffness(plant))[0] > 0


def test_the_chain_file_still_loads_as_a_chain():
    assert load_plant(PLANT) == load_chain(PLANT)


def test_a_relative_mjcf_path_resolves_against_the_plant_file_not_the_working_directory(tmp_path, monkeypatch):
    (tmp_path / 'sub').mkdir()
    (tmp_path / 'sub' / 'arm.xml').write_text((PARAMS / 'arm_3link.xml').read_text())
    path = write_plant(tmp_path / 'sub', '    model:\n      mjcf: arm.xml\n')
    monkeypatch.chdir(PARAMS)
    plant = load_plant(path)
    assert plant.mjcf_text == (PARAMS / 'arm_3link.xml').read_text()
    assert plant.initial_positions == (0.0, 0.0, 0.0)


@pytest.mark.parametrize('body, words', [
    ('    chain:\n      masses: [1.0]\n      k_linear: [1.0]\n      k_cubic: [0.0]\n      timestep: 0.002\n'
     '    model:\n      mjcf: arm.xml\n', 'both chain.* and model.*'),
    ('    mode: lockstep\n', 'neither chain.* nor model.*'),
    ('    model:\n      mjcf: missing.xml\n', 'cannot read'),
    ('    model:\n      mjcf: arm.xml\n      initial_positions: [1.0, 2.0]\n', '2 entries, the model has 3 joints'),
    ('    model:\n      mjcf: arm.xml\n      initial_positions: [1, 2, 3]\n', 'expected a double'),
    ('    model:\n      mjcf: arm.xml\n      initial_positions: [1.0, 2.0, 1.0e300]\n', 'must be finite'),
    ('    model:\n      mjcf: arm.xml\n      stiffness: [1.0]\n', 'unknown field'),
    ('    model:\n      mjcf: 3.0\n', 'expected the path of an MJCF file'),
])
def test_bad_plant_files_are_refused_naming_the_problem(tmp_path, body, words):
    (tmp_path / 'arm.xml').write_text((PARAMS / 'arm_3link.xml').read_text())
    with pytest.raises(PlantDescriptionError, match=words.replace('*', r'\*')):
        load_plant(write_plant(tmp_path, body))


@pytest.mark.parametrize('insert, words', [
    ('<include file="other.xml"/>', "'<include'"),
    ('<asset><mesh name="m" file="m.stl"/></asset>', "'file='"),
    ('<asset><mesh name="m" file\n = "m.stl"/></asset>', "'file='"),
    ('<asset><texture name="t" FILE="t.png"/></asset>', "'file='"),
    ('< include file="other.xml"/>', "'<include'"),
])
def test_a_model_that_depends_on_other_files_is_refused(tmp_path, insert, words):
    text = (PARAMS / 'arm_3link.xml').read_text().replace('<worldbody>', insert + '\n  <worldbody>', 1)
    (tmp_path / 'arm.xml').write_text(text)
    with pytest.raises(PlantDescriptionError, match=words):
        load_plant(write_plant(tmp_path, '    model:\n      mjcf: arm.xml\n'))


def test_the_content_hash_is_the_text_and_not_the_initial_state():
    plant = load_plant(PARAMS / 'plant_arm_3link.yaml')
    assert plant.with_initial_state([0.1, 0.2, 0.3]).content_hash() == plant.content_hash()
    changed = dataclasses.replace(plant, mjcf_text=plant.mjcf_text.replace('stiffness="50"', 'stiffness="51"', 1))
    assert changed.content_hash() != plant.content_hash()


def test_a_plant_report_carries_the_mjcf_plant_whole_and_is_checked():
    plant = load_plant(PARAMS / 'plant_arm_3link.yaml')
    report = PlantReport(plant, 'session-1', 100.0)
    again = PlantReport.from_json(report.to_json())
    assert again.chain == dataclasses.replace(plant, source='MJCF description')
    assert again.content_hash == plant.content_hash() and again.eta == plant_eta(plant)
    assert plant_from_dict(plant.to_dict()).content_hash() == plant.content_hash()
    with pytest.raises(MjcfDescriptionError, match='unknown field'):
        mjcf_from_dict({**plant.to_dict(), 'extra': 1})


def assert_same_mujoco_steps(mjcf, chain, forces):
    """MuJoCo C steps the MJCF plant and the chain alike under `forces` (steps x n): positions and velocities agree
    to 1e-12 of their largest value over the whole rollout."""
    q_mjcf, v_mjcf = MujocoPlant(mjcf).rollout(forces)
    q_chain, v_chain = MujocoPlant(chain).rollout(forces)
    assert np.abs(q_mjcf - q_chain).max() <= 1e-12 * np.abs(q_chain).max()
    assert np.abs(v_mjcf - v_chain).max() <= 1e-12 * np.abs(v_chain).max()


def test_the_chain_as_mjcf_steps_like_the_linear_chain_in_mujoco():
    """params/chain_3mass_linear.xml (tendon springs in MuJoCo) against the chain path (springs applied by
    plant_sim.dynamics.spring_force) with k_cubic = 0: 5000 steps under one random bounded force, <= 1e-12."""
    mjcf = load_plant(PARAMS / 'plant_chain_3mass_linear.yaml')
    chain = dataclasses.replace(load_chain(PLANT), k_cubic=(0.0, 0.0, 0.0), initial_positions=(1.0, 2.0, 3.0))
    assert np.array_equal(plant_stiffness(mjcf), stiffness_matrix(chain.k_linear))
    assert_same_mujoco_steps(mjcf, chain, np.random.default_rng(0).uniform(-20.0, 20.0, (5000, 3)))


def test_the_100_mass_chain_file_is_its_mjcf_twin():
    """params/plant_chain_100mass.yaml (chain.*, the pure-JAX chain path) and params/plant_chain_100mass_linear.yaml
    (MJCF) are one plant: the same K, timestep and initial state, and 5000 MuJoCo steps under one random bounded
    force agree to 1e-12 -- so the chain file's experiment is the MJCF example's."""
    chain = load_plant(PARAMS / 'plant_chain_100mass.yaml')
    mjcf = load_plant(PARAMS / 'plant_chain_100mass_linear.yaml')
    assert not isinstance(chain, MjcfDescription) and isinstance(mjcf, MjcfDescription)
    assert chain.k_cubic == (0.0,) * 100 and chain.damping == (0.0,) * 100
    assert np.array_equal(plant_stiffness(mjcf), plant_stiffness(chain))
    assert chain.timestep == mjcf.timestep
    assert chain.initial_positions == tuple(mjcf.initial_positions)
    assert chain.initial_velocities == tuple(mjcf.initial_velocities)
    assert_same_mujoco_steps(mjcf, chain, np.random.default_rng(1).uniform(-20.0, 20.0, (5000, 100)))


def test_the_plant_node_resolves_model_mjcf_against_the_file_that_sets_it(tmp_path, monkeypatch):
    (tmp_path / 'a').mkdir()
    (tmp_path / 'b').mkdir()
    first = write_plant(tmp_path / 'a', '    model:\n      mjcf: arm.xml\n')
    second = write_plant(tmp_path / 'b', '    mode: lockstep\n')
    monkeypatch.chdir(tmp_path)
    args = ['plant', '--ros-args', '--params-file', str(first), '--params-file', str(second)]
    assert params_files_from_args(args) == [str(first), str(second)]
    assert mjcf_base_directory(args, '/plant') == (tmp_path / 'a').resolve()
    assert mjcf_base_directory(args + ['-p', 'model.mjcf:=x.xml'], '/plant') == Path.cwd()
    assert mjcf_base_directory(['plant'], '/plant') == Path.cwd()
