"""A plant whose own Euler step cannot hold its equilibrium (springs too stiff or masses too light for the timestep)
is refused at load with its numbers, for a chain, an MJCF model and every corner of a family; the chain's step
matrix is MuJoCo's own step, and damping never makes a chain below the undamped bound unstable."""
import dataclasses

import mujoco
import numpy as np
import pytest

from ninode_ros.cli import main
from plant_sim.chain import ChainDescriptionError, paper_chain, stiffness_matrix
from plant_sim.family import FamilyError, load_family
from plant_sim.mjcf_chain import linear_chain_mjcf
from plant_sim.mjcf_plant import MjcfDescription, MjcfDescriptionError
from plant_sim.step_stability import (
    chain_fastest_frequency,
    chain_step_matrix,
    chain_step_problem,
    mjcf_step_growth,
)

from support import REPO


def one_mass(k: float, damping: float = 0.0):
    return dataclasses.replace(paper_chain(), masses=(0.01,), k_linear=(k,), k_cubic=(0.0,), damping=(damping,),
                               initial_positions=(1.0,), initial_velocities=(0.0,))


def test_one_mass_is_refused_just_beyond_the_euler_bound_and_accepted_just_below():
    """Semi-implicit Euler holds an undamped mass-spring iff h w < 2: with h = 2 ms and m = 10 g, k < 10 000 N/m."""
    assert one_mass(9_990.0).k_linear == (9_990.0,)
    with pytest.raises(ChainDescriptionError, match=r'chain\.timestep: the timestep 0\.002 s cannot simulate this '
                                                    r'plant: .* fastest mode is 1004\.99 rad/s'):
        one_mass(10_100.0)
    assert one_mass(10_100.0, damping=0.5).k_linear == (10_100.0,)   # h^2 k < 4 m + 2 h c: damping holds it


def test_the_chain_step_matrix_is_mujocos_step():
    """The chain's linearised step (used to decide) equals MuJoCo's finite-differenced transition of the same chain
    written as MJCF, stable or not, and so does its spectral radius."""
    rng = np.random.default_rng(0)
    for scale in (1.0, 3e3):                       # a stable chain, and one 3000x too stiff for 2 ms
        masses, k = rng.uniform(0.01, 0.03, 4), scale * rng.uniform(5.0, 20.0, 4)
        model = mujoco.MjModel.from_xml_string(linear_chain_mjcf(masses, k))
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        fd = np.zeros((8, 8))
        mujoco.mjd_transitionFD(model, data, 1e-6, True, fd, None, None, None)
        mine = chain_step_matrix(masses, stiffness_matrix(k), np.zeros(4), 0.002)
        assert np.allclose(mine, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
        assert mjcf_step_growth(model) == pytest.approx(np.abs(np.linalg.eigvals(mine)).max(), rel=1e-6)
    assert chain_fastest_frequency(masses, stiffness_matrix(k)) ** 2 == pytest.approx(
        np.linalg.eigvals(np.diag(1 / masses) @ (np.diag(k + np.append(k[1:], 0)) - np.diag(k[1:], 1)
                                                 - np.diag(k[1:], -1))).real.max(), rel=1e-10)


def test_damping_never_destabilises_a_chain_below_the_undamped_bound():
    """chain_step_problem answers None below h w_max < 2 without the eigenvalue problem; on 300 random damped
    chains there, the true radius is indeed at most 1."""
    rng = np.random.default_rng(1)
    for _ in range(300):
        n = int(rng.integers(1, 6))
        masses, k = rng.uniform(0.005, 0.05, n), rng.uniform(1.0, 50.0, n)
        stiffness = stiffness_matrix(k)
        w = chain_fastest_frequency(masses, stiffness)
        h = rng.uniform(0.05, 0.999) * 2.0 / w
        damping = rng.uniform(0.0, 5.0, n) * (rng.uniform(size=n) < 0.7)
        assert chain_step_problem(masses, stiffness, damping, h) is None
        assert np.abs(np.linalg.eigvals(chain_step_matrix(masses, stiffness, damping, h))).max() <= 1.0 + 1e-12


@pytest.mark.parametrize('integrator', ['Euler', 'RK4'])
def test_an_mjcf_model_too_stiff_for_its_timestep_is_refused(integrator):
    """Whichever integrator the model names (MuJoCo's own finite-difference Jacobian refuses RK4, so the check
    differences mj_step itself)."""
    text = (REPO / 'params' / 'arm_3link.xml').read_text().replace('integrator="Euler"', f'integrator="{integrator}"')
    assert MjcfDescription(text).n == 3
    with pytest.raises(MjcfDescriptionError, match='the timestep 0.002 s cannot simulate this plant'):
        MjcfDescription(text.replace('stiffness="50"', 'stiffness="1e7"'))


@pytest.mark.parametrize('plant, scale, message', [
    ('plant_3mass.yaml', 'k_linear: [1.0, 1000000.0]', 'the member with k_linear x 1e+06 is not a valid plant'),
    ('plant_3mass.yaml', 'masses: [0.000001, 1.0]', 'the member with masses x 1e-06 is not a valid plant'),
    ('plant_arm_3link.yaml', 'joint_stiffness: [1.0, 1000000.0]',
     'the member with joint_stiffness x 1e+06 is not a valid plant'),
])
def test_a_family_with_a_corner_too_fast_for_the_timestep_is_refused_at_load(tmp_path, capsys, plant, scale,
                                                                             message):
    family = tmp_path / 'family.yaml'
    family.write_text(f'plant_family:\n  ros__parameters:\n    plant: {REPO / "params" / plant}\n    seed: 0\n'
                      f'    scale:\n      {scale}\n')
    with pytest.raises(FamilyError, match='cannot simulate this plant') as caught:
        load_family(family)
    assert message in str(caught.value)
    controller = REPO / 'params' / 'linear_ni_3mass_r1.yaml'
    assert main(['robustness', '--controller', str(controller), '--family', str(family), '--samples', '5',
                 '--duration', '2', '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    assert 'cannot simulate this plant' in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / 'out').exists()
