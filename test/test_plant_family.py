"""Plant families (plant_sim.family): the family's certificate constants are exact minima over its members, and
`ninode certify --family` holds only when the certificate holds for every member."""
import jax
import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.model import certified_loop, controllers, ninode
from plant_sim.batches import stacked_plants
from plant_sim.dynamics import ChainArrays, plant_eta, plant_stiffness
from plant_sim.family import FamilyError, load_family, sample_members, weakest_member

from support import DG, REPO, SMALL


def family_file(tmp_path, body: str, name: str = 'family.yaml'):
    path = tmp_path / name
    path.write_text('plant_family:\n  ros__parameters:\n' + ''.join(f'    {line}\n' for line in body.splitlines()))
    return path


def nominal_plant_line() -> str:
    return f'plant: {REPO / "params" / "plant_3mass.yaml"}'


def test_the_committed_family_is_the_issues_target_family():
    family = load_family(REPO / 'params' / 'family_3mass.yaml')
    assert family.scale['masses'] == (0.5, 2.0) and family.scale['k_linear'] == (1.0, 2.0)
    assert family.scale['k_cubic'] == (1.0, 1.0) and family.scale['damping'] == (1.0, 1.0)
    assert plant_eta(weakest_member(family)) == plant_eta(family.nominal)


def test_the_family_constants_are_never_above_a_members(tmp_path):
    """eta_family and eta_S,family (the softest member's) against 1000 sampled members, the corners included."""
    path = family_file(tmp_path, f'{nominal_plant_line()}\nseed: 7\nscale:\n  masses: [0.5, 2.0]\n'
                                 '  k_linear: [0.6, 3.0]\n  k_cubic: [0.0, 4.0]\n  damping: [0.0, 2.0]')
    family = load_family(path)
    softest = weakest_member(family)
    eta_family = plant_eta(softest)
    design = plant_stiffness(family.nominal) + np.diag([0.5, 0.0, 1.0])     # a design stiffness K_c
    eta_s_family = ninode.scaled_plant_constant(design, plant_stiffness(softest))
    members = sample_members(family, 1000)
    etas = np.array([plant_eta(m) for m in members])
    eta_s = np.array([ninode.scaled_plant_constant(design, plant_stiffness(m)) for m in members])
    assert etas.min() >= eta_family and eta_s.min() >= eta_s_family
    assert etas.min() < 1.5 * eta_family              # the samples do reach near the softest corner
    assert eta_family == pytest.approx(0.6 * plant_eta(family.nominal), rel=1e-12)   # every k scaled by 0.6
    masses = np.array([m.masses for m in members])
    assert masses.min() < 0.6 * 0.01 and masses.max() > 1.8 * 0.03    # the masses vary over their whole range


def test_the_family_hash_is_of_what_it_describes(tmp_path):
    """Two files that describe one family (other comments, key order, file name) hash alike; another seed, range or
    nominal plant hashes differently."""
    body = f'{nominal_plant_line()}\nseed: 3\nscale:\n  masses: [0.5, 2.0]\n  k_linear: [1.0, 2.0]'
    same = f'# the same family\nseed: 3\nscale:\n  k_linear: [1.0, 2.0]\n  masses: [0.5, 2.0]\n{nominal_plant_line()}'
    first = load_family(family_file(tmp_path, body)).content_hash()
    assert load_family(family_file(tmp_path, same, 'other.yaml')).content_hash() == first
    stiffer = tmp_path / 'stiffer.yaml'
    stiffer.write_text((REPO / 'params' / 'plant_3mass.yaml').read_text().replace('[15.0, 10.0, 20.0]',
                                                                                 '[15.0, 10.0, 21.0]'))
    others = [body.replace('seed: 3', 'seed: 4'), body.replace('[1.0, 2.0]', '[1.0, 2.5]'),
              body.replace(str(REPO / 'params' / 'plant_3mass.yaml'), str(stiffer))]
    hashes = {load_family(family_file(tmp_path, other, f'o{i}.yaml')).content_hash() for i, other in enumerate(others)}
    assert len(hashes) == 3 and first not in hashes


def test_members_are_reproducible_from_the_seed(tmp_path):
    path = family_file(tmp_path, f'{nominal_plant_line()}\nseed: 3\nscale:\n  masses: [0.5, 2.0]')
    family = load_family(path)
    first, again = sample_members(family, 20), sample_members(family, 20)
    assert [m.masses for m in first] == [m.masses for m in again]
    assert [m.masses for m in sample_members(family, 20, seed=4)] != [m.masses for m in first]
    assert all(m.k_linear == family.nominal.k_linear for m in first)   # a field without a range stays nominal


@pytest.mark.parametrize('variant', [['--paper-variant'], []])
def test_certify_family_refuses_a_controller_the_weakest_member_breaks(tmp_path, plant_params, capsys, variant):
    """A controller with margin 0.1 on the nominal plant (rho = 0.9): certified for every member of a family whose
    springs soften to 0.9x (0.9 > 0.81), refused for one that reaches 0.7x -- although it holds on the nominal plant."""
    controller = tmp_path / 'c.yaml'
    assert main(['init', '--plant', str(plant_params), '--out', str(controller), '--seed', '1', '--m', '6']
                + variant) == 0
    capsys.readouterr()
    assert main(['certify', str(controller), '--plant', str(plant_params)]) == 0
    capsys.readouterr()
    mild = family_file(tmp_path, f'{nominal_plant_line()}\nscale:\n  k_linear: [0.9, 1.5]\n  masses: [0.5, 2.0]',
                       'mild.yaml')
    assert main(['certify', str(controller), '--family', str(mild)]) == 0
    assert 'holds' in capsys.readouterr().out
    soft = family_file(tmp_path, f'{nominal_plant_line()}\nscale:\n  k_linear: [0.7, 1.5]', 'soft.yaml')
    assert main(['certify', str(controller), '--family', str(soft)]) == 1
    captured = capsys.readouterr()
    assert 'certificate fails' in captured.out and 'certificate FAILS' in captured.err


@pytest.mark.parametrize('body, message', [
    ('scale:\n  masses: [0.5, 2.0]', 'plant: missing'),
    ('{plant}\nscale:\n  masses: [2.0, 0.5]', 'needs 0 <= low <= high'),
    ('{plant}\nscale:\n  masses: [0.0, 2.0]', 'low must be positive'),
    ('{plant}\nscale:\n  k_linear: [-1.0, 2.0]', 'needs 0 <= low <= high'),
    ('{plant}\nscale:\n  masses: [.nan, 2.0]', 'needs 0 <= low <= high'),
    ('{plant}\nscale:\n  masses: [0.5, .inf]', 'needs 0 <= low <= high'),
    ('{plant}\nscale:\n  masses: [0.5, 1.0e300]', 'needs 0 <= low <= high'),
    ('{plant}\nscale:\n  masses: [1, 2]', 'two doubles'),
    ('{plant}\nscale:\n  masses: [0.5, 1.0, 2.0]', 'two doubles'),
    ('{plant}\nscale:\n  masses: 2.0', 'two doubles'),
    ('{plant}\nscale:\n  mass: [0.5, 2.0]', "unknown field(s) ['mass']"),
    ('{plant}\nscales:\n  masses: [0.5, 2.0]', "unknown key(s) ['scales']"),
    ('{plant}\nseed: -1', 'seed = -1'),
    ('{plant}\nseed: 0.5', 'seed = 0.5'),
    ('{plant}\nscale:\n  k_linear: [1.0e-12, 1.0]', 'is not a valid plant'),
    ('{plant}\nscale:\n  masses: [1.0, 1.0e5]\n  k_linear: [1.0, 10.0]', None),    # within every range: valid
    ('{plant}\nscale:\n  masses: [1.0, 1.0e5]\n  k_linear: [1.0, 1.0e5]',     # springs x 1e5 on the nominal masses:
     'the member with k_linear x 100000 is not a valid plant: chain.timestep: the timestep 0.002 s '
     'cannot simulate this plant'),                                            # w = 19 116 rad/s, h w = 38
    ('plant: missing.yaml', 'plant:'),
    ('plant: family.yaml', 'names the family file itself'),
    ('plant: {mjcf}\nscale:\n  k_cubic: [1.0, 2.0]', "unknown field(s) ['k_cubic'] for an MJCF plant"),
])
def test_malformed_family_files_are_refused_with_one_line(tmp_path, body, message, capsys):
    path = family_file(tmp_path, body.format(plant=nominal_plant_line(),
                                             mjcf=REPO / 'params' / 'plant_arm_3link.yaml'))
    if message is None:
        load_family(path)
        return
    with pytest.raises(FamilyError) as refused:
        load_family(path)
    assert message in str(refused.value) and '\n' not in str(refused.value)
    controller = REPO / 'params' / 'ninode_3mass_r1.yaml'
    assert main(['certify', str(controller), '--family', str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_controller_certified_for_the_family_keeps_w_non_increasing_on_100_members(tmp_path):
    """The theorem for every member at once: a discrete-gradient NINODE certified against eta_family, on 100 random
    members of a family with masses, springs and cubic springs spread (the exactly dissipative loop of
    docs/model.md §7.5, vmapped over the members): W never rises beyond solver tolerance and falls for each."""
    path = family_file(tmp_path, f'{nominal_plant_line()}\nseed: 11\nscale:\n  masses: [0.5, 2.0]\n'
                                 '  k_linear: [0.8, 2.0]\n  k_cubic: [0.0, 3.0]')
    family = load_family(path)
    eta_family = plant_eta(weakest_member(family))
    params = controllers.init_controller('ninode', {'n': 3, **SMALL, **DG}, 2, eta_family)
    assert controllers.certificate(params, eta_family).holds
    chains = stacked_plants(sample_members(family, 100))
    q0, v0 = jax.numpy.array([1.0, 2.0, 3.0]), jax.numpy.zeros(3)
    run = jax.jit(jax.vmap(lambda chain: certified_loop.dissipative_rollout(params, chain, q0, v0, 1500, 0.002),
                           in_axes=(ChainArrays(0, 0, 0, 0, None),)))
    w = np.asarray(run(chains)[3])
    assert w.shape == (100, 1501)
    assert np.all(np.diff(w, axis=1).max(axis=1) <= 1e-9 * w[:, 0])
    assert np.all(w[:, -1] < w[:, 0])      # an untrained controller dissipates slowly, but it does
