"""The MJCF Hessian bounds (plant_sim.mjcf_bounds) against MuJoCo's own forces, sampled far and near.

For each model the Hessian of V(q) (spring energy + gravity potential) is taken by central differences of the exact
gradient -grad V(q) = qfrc_passive - qfrc_bias at qvel = 0 (MuJoCo C: mj_fwdPosition + mj_fwdVelocity), and of its
gravity part grad V_g = qfrc_bias alone. Asserted at every sample: lambda_min(H(q)) >= eta_bound - tol and
|H_g(q)| <= B entrywise + tol. Samples: a third near q = 0 (normal, sd 1), a third moderate (uniform +-pi hinges, +-1 m
slides), a third far (uniform +-100 rad hinges, +-1e3 m slides).
Counts: 10^4 configurations for the 3-link arm, the 10-link beam and the random trees, 2000 for the 3-mass chain and
100 for the 100-mass chain (both linear without gravity: their Hessian is constant, the samples only confirm it).
"""
import mujoco
import numpy as np
import pytest

from plant_sim.dynamics import stiffness_matrix
from plant_sim.mjcf_bounds import (
    MjcfBoundError,
    certified_stiffness,
    check_certifiable,
    eta_bound,
    gravity_hessian_bound,
    gravity_hessian_bound_matrix,
    spring_stiffness,
)
from plant_sim.mjcf_chain import CHAIN_3MASS, repeated_chain
from plant_sim.mjcf_class import load_model

from support import REPO

PARAMS = REPO / 'params'
STEP = 1e-5
HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)


def sample_configurations(model, count, rng) -> np.ndarray:
    """q samples (count x n): near, moderate and far thirds as in the module docstring."""
    hinge = np.asarray(model.jnt_type) == HINGE
    n = model.njnt
    third = count // 3
    near = rng.normal(size=(third, n))
    moderate = rng.uniform(-1, 1, size=(third, n)) * np.where(hinge, np.pi, 1.0)
    far = rng.uniform(-1, 1, size=(count - 2 * third, n)) * np.where(hinge, 100.0, 1e3)
    return np.concatenate([near, moderate, far])


def hessians(model, configurations):
    """(H, H_g) per configuration: central differences of grad V = qfrc_bias - qfrc_passive and grad V_g = qfrc_bias
    at qpos = springref + q, qvel = 0, ctrl = 0, one MjData reused."""
    data = mujoco.MjData(model)
    n = model.njnt
    total = np.empty((len(configurations), n, n))
    gravity = np.empty_like(total)
    plus_total, plus_gravity = np.empty((n, n)), np.empty((n, n))
    for k, q in enumerate(configurations):
        qpos = model.qpos_spring + q
        for i in range(n):
            for sign, out_total, out_gravity in ((1, plus_total, plus_gravity), (-1, total[k], gravity[k])):
                data.qpos[:] = qpos
                data.qpos[i] += sign * STEP
                mujoco.mj_fwdPosition(model, data)
                mujoco.mj_fwdVelocity(model, data)
                out_total[i] = data.qfrc_bias - data.qfrc_passive
                out_gravity[i] = data.qfrc_bias
            total[k, i] = (plus_total[i] - total[k, i]) / (2 * STEP)
            gravity[k, i] = (plus_gravity[i] - gravity[k, i]) / (2 * STEP)
    symmetric = 0.5 * (total + total.transpose(0, 2, 1)), 0.5 * (gravity + gravity.transpose(0, 2, 1))
    return symmetric


def assert_bounds_hold(model, count, seed=0) -> float:
    """Checks both guarantees on `count` sampled configurations; returns the sampled minimum eigenvalue."""
    rng = np.random.default_rng(seed)
    configurations = sample_configurations(model, count, rng)
    total, gravity = hessians(model, configurations)
    k_s = spring_stiffness(model)
    bound = gravity_hessian_bound_matrix(model)
    eta = eta_bound(model)
    # difference error: round-off eps*|grad V|/STEP (|grad V| <= |K_s| |q| + gravity) plus O(STEP^2) truncation
    tol = 1e-5 * (1 + np.abs(k_s).max() + bound.max())
    assert np.all(np.abs(gravity) <= bound + tol), np.max(np.abs(gravity) - bound)
    lowest = np.linalg.eigvalsh(total)[:, 0]
    assert lowest.min() >= eta - tol, (lowest.min(), eta)
    # the spring part is exactly K_s: the full Hessian minus the gravity Hessian
    assert np.allclose(total - gravity, k_s, rtol=0, atol=tol)
    return float(lowest.min())


@pytest.mark.parametrize('name, count', [('arm_3link', 10_000), ('chain_3mass_linear', 2000),
                                         pytest.param('beam_10link', 10_000, marks=pytest.mark.slow),
                                         pytest.param('chain_100mass_linear', 100, marks=pytest.mark.slow)])
def test_example_bound_is_below_every_sampled_eigenvalue(name, count):
    model = load_model(PARAMS / f'{name}.xml')
    assert check_certifiable(model) > 0
    sampled = assert_bounds_hold(model, count)
    print(f'{name}: n={model.njnt} lambda_min(K_s)={np.linalg.eigvalsh(spring_stiffness(model))[0]:.6g} '
          f'b={gravity_hessian_bound(model):.6g} eta={eta_bound(model):.6g} sampled min eigenvalue={sampled:.6g}')


def test_examples_have_the_documented_numbers():
    arm = load_model(PARAMS / 'arm_3link.xml')
    assert np.isclose(np.linalg.eigvalsh(spring_stiffness(arm))[0], 50)
    assert 8 < gravity_hessian_bound(arm) < 9 and eta_bound(arm) > 40
    beam = load_model(PARAMS / 'beam_10link.xml')
    assert gravity_hessian_bound(beam) == 0 and np.isclose(eta_bound(beam), 5)
    assert np.allclose(certified_stiffness(arm), spring_stiffness(arm) - gravity_hessian_bound(arm) * np.eye(3))


def test_chain_stiffness_is_the_chain_stiffness_matrix_exactly():
    three = load_model(PARAMS / 'chain_3mass_linear.xml')
    assert np.array_equal(spring_stiffness(three), stiffness_matrix(CHAIN_3MASS['k_linear']))
    hundred = load_model(PARAMS / 'chain_100mass_linear.xml')
    assert np.array_equal(spring_stiffness(hundred), stiffness_matrix(repeated_chain(100)['k_linear']))
    assert gravity_hessian_bound(three) == 0 and gravity_hessian_bound(hundred) == 0


def random_tree_mjcf(rng) -> str:
    """A random tree in the class but for the equilibrium at q = 0 (the bounds do not need it): slides under the
    world (and under slides), hinges with random axes and anchors, welded bodies without joints, a massless body,
    random masses, lengths, stiffnesses, one fixed tendon spring, random gravity."""
    bodies = []          # (parent index or -1, xml parts of the body's own elements, only slides on its path)
    joint_count = 0
    for index in range(int(rng.integers(4, 8))):
        parent = int(rng.integers(-1, index))
        slides_allowed = parent < 0 or bodies[parent][2]     # no hinge on the path from the world to the parent
        kind = rng.choice(['hinge', 'hinge', 'weld'] + (['slide'] if slides_allowed else []))
        pos = ' '.join(f'{x:.4f}' for x in rng.uniform(-0.5, 0.5, 3))
        parts = [f'<body name="b{index}" pos="{pos}">']
        if kind in ('hinge', 'slide'):
            axis = ' '.join(f'{x:.4f}' for x in rng.normal(size=3))
            anchor = ' '.join(f'{x:.4f}' for x in rng.uniform(-0.2, 0.2, 3))
            parts.append(f'<joint name="j{joint_count}" type="{kind}" axis="{axis}" pos="{anchor}" '
                         f'stiffness="{rng.uniform(0.5, 50):.4f}" springref="{rng.normal():.4f}"/>')
            joint_count += 1
        if kind != 'weld' or rng.random() < 0.7:    # some welded bodies are massless (no inertial)
            com = ' '.join(f'{x:.4f}' for x in rng.uniform(-0.4, 0.4, 3))
            parts.append(f'<inertial pos="{com}" mass="{rng.uniform(0.1, 2):.4f}" diaginertia="0.01 0.01 0.01"/>')
        bodies.append((parent, parts, slides_allowed and kind != 'hinge'))
    if joint_count == 0:
        return random_tree_mjcf(rng)

    def body_xml(index):
        children = [body_xml(c) for c, body in enumerate(bodies) if body[0] == index]
        return ''.join(bodies[index][1]) + ''.join(children) + '</body>'

    roots = ''.join(body_xml(i) for i, body in enumerate(bodies) if body[0] == -1)
    gravity = ' '.join(f'{x:.4f}' for x in rng.normal(scale=6, size=3))
    tendon = ''
    if joint_count >= 2:
        a, b = rng.choice(joint_count, 2, replace=False)
        tendon = (f'<tendon><fixed stiffness="{rng.uniform(1, 20):.3f}"><joint joint="j{a}" coef="{rng.normal():.3f}"/>'
                  f'<joint joint="j{b}" coef="{rng.normal():.3f}"/></fixed></tendon>')
    motors = ''.join(f'<motor joint="j{j}"/>' for j in range(joint_count))
    return (f'<mujoco><option gravity="{gravity}" integrator="Euler"><flag contact="disable"/></option>'
            f'<worldbody>{roots}</worldbody>{tendon}<actuator>{motors}</actuator></mujoco>')


@pytest.mark.slow
@pytest.mark.parametrize('seed', range(4))
def test_random_tree_bound_is_below_every_sampled_eigenvalue(seed):
    model = mujoco.MjModel.from_xml_string(random_tree_mjcf(np.random.default_rng(seed)))
    assert_bounds_hold(model, 10_000, seed)


def test_slide_below_a_hinge_under_gravity_is_refused():
    xml = ('<mujoco><option gravity="0 0 -9.81"/><worldbody><body name="arm"><joint name="shoulder" axis="0 1 0" '
           'stiffness="100"/><inertial pos="0 0 -0.2" mass="1" diaginertia="0.01 0.01 0.01"/>'
           '<body name="carriage"><joint name="telescope" type="slide" axis="0 0 1" stiffness="100"/>'
           '<inertial pos="0 0 -0.4" mass="1" diaginertia="0.01 0.01 0.01"/></body></body></worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(MjcfBoundError, match="joint 1 .'telescope'. slides below a hinge"):
        gravity_hessian_bound_matrix(model)
    with pytest.raises(MjcfBoundError):
        eta_bound(model)
    # the same model without gravity has B = 0 (and its sampled Hessian is K_s)
    zero_g = mujoco.MjModel.from_xml_string(xml.replace('0 0 -9.81', '0 0 0'))
    assert not gravity_hessian_bound_matrix(zero_g).any()
    assert_bounds_hold(zero_g, 300)


def test_soft_springs_under_gravity_are_not_certifiable():
    text = (PARAMS / 'arm_3link.xml').read_text().replace('stiffness="50"', 'stiffness="3"')
    model = mujoco.MjModel.from_xml_string(text)
    with pytest.raises(MjcfBoundError, match=r'lambda_min of the spring stiffness 3 is not above the gravity bound '
                                             r'8\.38.*springs too soft.*eta bound -5\.38'):
        check_certifiable(model)
