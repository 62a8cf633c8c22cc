"""Families of MJCF plants (plant_sim.family with a `model.mjcf` nominal plant): members are the nominal model with
body masses (and inertias), joint stiffnesses and damping scaled; the family's certificate constants, proved at the
weakest corner, are never above a member's; training, certification and the robustness report run on such a family.
"""
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.files.controller_file import load_controller
from ninode_ros.model import certificate, objective
from ninode_ros.model.closed_loop import rollout
from ninode_ros.training.robustness import family_metrics
from plant_sim.batches import member_axes, stacked_plants
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness
from plant_sim.family import FamilyError, load_family, sample_members, weakest_member
from plant_sim.mjcf_bounds import eta_bound
from plant_sim.mjcf_plant import model_differences
from plant_sim.tree import potential_energy, tree_rollout

from support import REPO

ARM_PLANT = REPO / 'params' / 'plant_arm_3link.yaml'
ARM_FAMILY = REPO / 'params' / 'family_arm_3link.yaml'


def family_file(tmp_path, scale: str, plant=ARM_PLANT, name='family.yaml'):
    path = tmp_path / name
    path.write_text(f'plant_family:\n  ros__parameters:\n    plant: {plant}\n    seed: 3\n    scale:\n'
                    + ''.join(f'      {line}\n' for line in scale.splitlines()))
    return path


def test_a_member_is_the_nominal_model_with_its_fields_scaled():
    family = load_family(ARM_FAMILY)
    nominal = family.nominal.model
    mass_before = nominal.body_mass.copy()
    member = family.member({'masses': np.array([2.0, 0.5, 1.5]), 'joint_stiffness': np.array([0.8, 1.0, 1.2]),
                            'tendon_stiffness': np.ones(0), 'joint_damping': np.ones(3)})
    model = member.model
    assert set(model_differences(nominal, model)) == {'body_mass', 'body_inertia', 'jnt_stiffness',   # and derived:
                                                      'body_subtreemass', 'body_invweight0', 'dof_invweight0',
                                                      'dof_M0', 'actuator_acc0'}
    unit = family.member({name: np.ones(family.field_size(name)) for name in family.fields})
    assert model_differences(nominal, unit.model) == [] and unit.eta == family.nominal.eta
    assert np.array_equal(nominal.body_mass, mass_before)                          # the nominal is untouched
    assert np.array_equal(model.body_mass, mass_before * [1.0, 2.0, 0.5, 1.5])
    assert np.array_equal(model.body_inertia, nominal.body_inertia * np.array([[1.0], [2.0], [0.5], [1.5]]))
    assert np.array_equal(model.jnt_stiffness, nominal.jnt_stiffness * [0.8, 1.0, 1.2])
    assert model.body_subtreemass[0] == pytest.approx(0.5 * (2.0 + 0.5 + 1.5))     # mj_setConst recomputed
    assert member.eta == eta_bound(model) and member.n == 3 and member.timestep == 0.002


def test_the_weakest_corner_is_below_every_sampled_member_and_every_sampled_hessian():
    """eta_family (the weakest corner's proved bound) <= each of 1000 members' proved eta, K_family <= each member's K
    (positive semidefinite order), and <= lambda_min of the potential's Hessian, by autodiff, at 2000 configurations
    (near, moderate and far) of 20 members."""
    family = load_family(ARM_FAMILY)
    weakest = weakest_member(family)
    eta_family, k_family = plant_eta(weakest), plant_stiffness(weakest)
    members = sample_members(family, 1000)
    etas = np.array([plant_eta(m) for m in members])
    assert etas.min() >= eta_family and etas.min() < 1.3 * eta_family    # the samples come near the corner
    gaps = [np.linalg.eigvalsh(plant_stiffness(m) - k_family)[0] for m in members]
    assert min(gaps) >= -1e-12
    rng = np.random.default_rng(0)
    hessian = jax.jit(jax.vmap(jax.hessian(potential_energy, argnums=1), in_axes=(None, 0)))
    for member in [weakest] + members[:19]:
        q = np.concatenate([rng.normal(size=(30, 3)), rng.uniform(-np.pi, np.pi, (35, 3)),
                            rng.uniform(-100, 100, (35, 3))])
        lowest = np.linalg.eigvalsh(np.asarray(hessian(plant_arrays(member).tree, jnp.asarray(q))))[:, 0]
        assert lowest.min() >= eta_family - 1e-9


def test_a_member_steps_as_mujoco_c_steps_its_model():
    """The member's JAX tree (what training and the robustness report simulate) against mj_step on the member's own
    compiled model: 2000 steps under a held random torque, positions within 1e-9."""
    family = load_family(ARM_FAMILY)
    member = sample_members(family, 1, seed=9)[0]
    rng = np.random.default_rng(1)
    forces = np.repeat(rng.uniform(-5, 5, (20, 3)), 100, axis=0)
    q0 = np.array(member.initial_positions) * 0.5
    data = mujoco.MjData(member.model)
    data.qpos[:] = member.model.qpos_spring + q0
    expected = np.empty((len(forces), 3))
    for k, force in enumerate(forces):
        data.ctrl[:] = force
        mujoco.mj_step(member.model, data)
        expected[k] = data.qpos - member.model.qpos_spring
    q, _ = tree_rollout(plant_arrays(member).tree, jnp.asarray(q0), jnp.zeros(3), jnp.asarray(forces))
    assert np.max(np.abs(np.asarray(q) - expected)) <= 1e-9


@pytest.mark.slow
def test_the_vmapped_members_are_each_members_own_rollout():
    family = load_family(ARM_FAMILY)
    params, _ = load_controller(REPO / 'params' / 'ninode_3mass_r1.yaml')   # any 3-joint controller drives it
    members = sample_members(family, 3)
    batch = stacked_plants(members)
    assert member_axes(batch) is not None and member_axes(plant_arrays(members[0])) is None
    nominal = plant_arrays(family.nominal)
    given_as_arrays = stacked_plants([nominal] + members[1:])            # training's nominal-first batch
    np.testing.assert_array_equal(given_as_arrays.tree.jnt_stiffness[1:], batch.tree.jnt_stiffness[1:])
    np.testing.assert_array_equal(given_as_arrays.tree.jnt_stiffness[0], nominal.tree.jnt_stiffness)
    with pytest.raises(ValueError, match='mix chain and MJCF'):
        stacked_plants([load_family(REPO / 'params' / 'family_3mass.yaml').nominal] + members)
    q0, v0 = np.array(family.nominal.initial_positions) * 0.2, np.zeros(3)
    metrics = family_metrics(params, members, q0, v0, 1000)
    for k, member in enumerate(members):
        traj = rollout(params, plant_arrays(member), q0, v0, 1000)
        assert metrics['J'][k] == pytest.approx(float(objective.cost(traj)), rel=1e-12)
        assert metrics['q_ratio'][k] == pytest.approx(float(jnp.linalg.norm(traj.q[-1]) / np.linalg.norm(q0)),
                                                      rel=1e-12)


def test_the_chain_as_mjcf_has_the_chain_familys_constant(tmp_path):
    """The 3-mass chain written as MJCF (spring 1 a joint stiffness, springs 2 and 3 fixed tendons) with every spring
    x [0.5, 2]: its family's proved eta is the chain family's exact one (k_linear x [0.5, 2]) less the bound's
    rounding margin (plant_sim.mjcf_bounds.ROUNDING_RTOL: here 2.4e-11)."""
    mjcf = load_family(family_file(tmp_path, 'joint_stiffness: [0.5, 2.0]\ntendon_stiffness: [0.5, 2.0]\n'
                                             'masses: [0.5, 2.0]',
                                   plant=REPO / 'params' / 'plant_chain_3mass_linear.yaml'))
    chain = load_family(family_file(tmp_path, 'k_linear: [0.5, 2.0]\nmasses: [0.5, 2.0]',
                                    plant=REPO / 'params' / 'plant_3mass.yaml', name='chain.yaml'))
    exact = plant_eta(weakest_member(chain))
    assert exact - 1e-10 <= plant_eta(weakest_member(mjcf)) < exact
    assert np.allclose(plant_stiffness(weakest_member(mjcf)), plant_stiffness(weakest_member(chain)), rtol=0,
                       atol=1e-12)
    members = sample_members(mjcf, 50)
    assert {tuple(m.model.tendon_stiffness) for m in members} != {(10.0, 20.0)}      # the tendon springs vary
    assert min(plant_eta(m) for m in members) >= plant_eta(weakest_member(mjcf))


def test_the_committed_mjcf_chain_family_keeps_the_nominal_certificate(capsys):
    """params/family_chain_3mass_linear.yaml (the MJCF chain, masses x [0.5, 2], every spring x [1, 2]) has no
    gravity, so its weakest corner is the nominal chain: the same K to 1e-12 and eta_S against it 1 less the bound's
    rounding margin. The committed nominal-trained NINODE of that plant is therefore certified for every member, and
    `ninode certify --family` says so; each sampled member's K is at least the nominal's."""
    family = load_family(REPO / 'params' / 'family_chain_3mass_linear.yaml')
    nominal_k = plant_stiffness(family.nominal)
    assert np.allclose(plant_stiffness(weakest_member(family)), nominal_k, rtol=0, atol=1e-12)
    assert min(np.linalg.eigvalsh(plant_stiffness(m) - nominal_k)[0] for m in sample_members(family, 200)) >= -1e-9
    controller = REPO / 'results' / 'plant_chain_3mass_linear' / 'params' / 'ninode_r1.yaml'
    assert main(['certify', str(controller), '--family', str(REPO / 'params' / 'family_chain_3mass_linear.yaml')]) == 0
    assert 'for every member of the family' in capsys.readouterr().out


@pytest.mark.parametrize('scale, message', [
    ('k_linear: [0.5, 2.0]', "unknown field(s) ['k_linear'] for an MJCF plant"),
    ('joint_stiffness: [0.0, 1.0]', 'the weakest member (joint_stiffness x 0) has no certified eta'),
    ('masses: [0.5, 10.0]', 'springs too soft for the gravity load'),
    ('masses: [0.0, 2.0]', 'low must be positive'),
])
def test_out_of_range_mjcf_families_are_refused_with_one_line(tmp_path, scale, message, capsys):
    path = family_file(tmp_path, scale)
    with pytest.raises(FamilyError) as refused:
        load_family(path)
    assert message in str(refused.value) and '\n' not in str(refused.value)
    assert main(['certify', str(REPO / 'params' / 'ninode_3mass_r1.yaml'), '--family', str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


BALANCED_BY_TWO = '''<mujoco model="tee">
  <option timestep="0.002" integrator="Euler" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody>
    <body name="bar">
      <joint name="pivot" type="hinge" axis="0 1 0" stiffness="40"/>
      <geom type="sphere" size="0.01" mass="0" contype="0" conaffinity="0"/>
      <body name="left" pos="-0.2 0 0"><inertial pos="0 0 0" mass="0.5" diaginertia="0.001 0.001 0.001"/></body>
      <body name="right" pos="0.2 0 0"><inertial pos="0 0 0" mass="0.5" diaginertia="0.001 0.001 0.001"/></body>
    </body>
  </worldbody>
  <actuator><motor joint="pivot" gear="1"/></actuator>
</mujoco>
'''


def test_a_masses_range_that_would_move_the_equilibrium_is_refused(tmp_path):
    """Two bodies balance each other on one hinge: q = 0 is an equilibrium of the nominal model, but not once their
    masses differ, so a masses range is refused; a stiffness range alone is fine."""
    (tmp_path / 'tee.xml').write_text(BALANCED_BY_TWO)
    plant = tmp_path / 'plant_tee.yaml'
    plant.write_text('plant:\n  ros__parameters:\n    model:\n      mjcf: tee.xml\n      initial_positions: [0.3]\n')
    with pytest.raises(FamilyError, match='balanced only by other bodies'):
        load_family(family_file(tmp_path, 'masses: [0.9, 1.1]', plant=plant))
    assert load_family(family_file(tmp_path, 'joint_stiffness: [0.9, 1.1]', plant=plant, name='k.yaml')).is_mjcf


@pytest.mark.slow
def test_train_certify_and_report_an_arm_family(tmp_path, capsys):
    """`ninode train --family` on the arm family (a few steps) gives a controller certified for the weakest corner;
    `ninode certify --family` agrees; a controller initialised on the nominal arm is refused for the family (its
    springs soften to 0.8x and its links get 2x heavier); `ninode robustness --family` puts every member inside the
    family-trained controller's certificate, with finite J."""
    trained = tmp_path / 'family.yaml'
    assert main(['train', '--family', str(ARM_FAMILY), '--kind', 'ninode', '--steps', '2', '--horizon', '50',
                 '--out', str(trained)]) == 0
    assert main(['certify', str(trained), '--family', str(ARM_FAMILY)]) == 0
    out = capsys.readouterr().out
    assert 'weakest member, joint_stiffness x 0.8, masses x 2' in out and 'for every member of the family' in out
    nominal = tmp_path / 'nominal.yaml'
    assert main(['init', '--plant', str(ARM_PLANT), '--out', str(nominal), '--m', '6']) == 0
    assert main(['certify', str(nominal), '--plant', str(ARM_PLANT)]) == 0
    assert main(['certify', str(nominal), '--family', str(ARM_FAMILY)]) == 1
    capsys.readouterr()
    report_dir = tmp_path / 'report'
    assert main(['robustness', '--controller', str(trained), '--family', str(ARM_FAMILY), '--samples', '12',
                 '--duration', '2', '--out', str(report_dir)]) == 0
    report = json.loads((report_dir / 'report.json').read_text())
    entry = report['controllers'][str(trained)]
    assert entry['members_certified'] == 12 and np.all(np.isfinite(entry['members']['J']))
    assert report['eta_family'] == pytest.approx(plant_eta(weakest_member(load_family(ARM_FAMILY))), rel=1e-15)
    params, _ = load_controller(trained)
    family = load_family(ARM_FAMILY)
    assert certificate.certificate(params, report['eta_family'], plant_stiffness(weakest_member(family))).holds


def test_a_member_holds_its_factors_not_a_model_copy():
    """The member's model is rebuilt from the shared nominal model on each access, the same every time."""
    family = load_family(ARM_FAMILY)
    member = sample_members(family, 1)[0]
    assert member.nominal_model is family.nominal.model
    assert model_differences(member.model, member.model) == []
    assert member.eta == eta_bound(member.model)
    assert np.array_equal(member.stiffness, plant_stiffness(member))


def test_a_sample_larger_than_memory_allows_is_refused_before_anything_runs(tmp_path, capsys):
    """1e6 members of the 100-mass chain (as MJCF) would hold ~29 GiB: `experiment family` refuses it in one line
    before training, and writes nothing; `sample_members` refuses it too."""
    path = family_file(tmp_path, 'masses: [0.5, 2.0]', plant=REPO / 'params' / 'plant_chain_100mass_linear.yaml')
    family = load_family(path)
    with pytest.raises(FamilyError, match='at most 139446 fit'):
        sample_members(family, 1_000_000)
    out = tmp_path / 'experiment'
    assert main(['experiment', 'family', '--family', str(path), '--samples', '1000000', '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert 'would hold about 28.7 GiB of members' in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
