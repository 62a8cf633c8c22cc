"""`ninode robustness` (training.robustness): the family's closed loops are the one rollout, members are split by
their own certificates, and bad arguments are refused with one line."""
import json

import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.files.controller_file import load_controller
from ninode_ros.model import certificate, objective
from ninode_ros.model.closed_loop import rollout
from ninode_ros.text import refuse_constant
from ninode_ros.training.robustness import family_metrics, summary
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness
from plant_sim.family import load_family, sample_members

from support import REPO

CONTROLLER = REPO / 'params' / 'ninode_3mass_r1.yaml'


def family_file(tmp_path, scale: str, name='family.yaml'):
    path = tmp_path / name
    path.write_text(f'plant_family:\n  ros__parameters:\n    plant: {REPO / "params" / "plant_3mass.yaml"}\n'
                    f'    seed: 5\n    scale:\n{scale}')
    return path


def test_each_members_values_are_the_rollout_of_that_member(tmp_path):
    """The vmapped family loop gives, for each member, the J and |q(T)|/|q0| of closed_loop.rollout on that member
    alone (the rollout of training and replay), and W's rise from certified_loop.lyapunov along it."""
    family = load_family(family_file(tmp_path, '      masses: [0.5, 2.0]\n      k_linear: [1.0, 2.0]\n'))
    params, _ = load_controller(CONTROLLER)
    members = sample_members(family, 3)
    q0, v0 = np.array(family.nominal.initial_positions), np.zeros(3)
    metrics = family_metrics(params, members, q0, v0, 1000)
    for k, member in enumerate(members):
        traj = rollout(params, plant_arrays(member), q0, v0, 1000)
        assert metrics['J'][k] == pytest.approx(float(objective.cost(traj)), rel=1e-12)
        assert metrics['q_ratio'][k] == pytest.approx(float(objective.q_final_ratio(traj, q0)), rel=1e-12)
    assert metrics['certified'].all() and np.all(metrics['rate'] > 0)
    assert np.all(np.abs(metrics['w_rise']) < 0.05)


def test_members_outside_the_certificate_are_reported_apart(tmp_path, capsys):
    """Springs x [0.5, 1.5]: members softer than the design are outside the (rho = 0.9) certificate; the report's
    split is each member's own certificate, and the family's eta is below every member's."""
    path = family_file(tmp_path, '      k_linear: [0.5, 1.5]\n')
    out = tmp_path / 'report'
    assert main(['robustness', '--controller', str(CONTROLLER), '--controller',
                 str(REPO / 'params' / 'lstm_3mass_r1.yaml'), '--family', str(path), '--samples', '40',
                 '--duration', '2', '--out', str(out)]) == 0
    report = json.loads((out / 'report.json').read_text(), parse_constant=refuse_constant)   # strict JSON
    assert (out / 'report.md').exists() and (out / 'robustness.png').stat().st_size > 0
    params, _ = load_controller(CONTROLLER)
    members = sample_members(load_family(path), 40)
    expected = [certificate.certificate(params, plant_eta(m), plant_stiffness(m)).holds for m in members]
    ninode = report['controllers'][str(CONTROLLER)]
    assert ninode['members']['certified'] == expected and 0 < sum(expected) < 40
    assert ninode['members_certified'] == sum(expected)
    assert report['eta_family'] <= min(ninode['members']['eta'])
    assert ninode['J']['certified'] == summary(ninode['members']['J'], expected)
    lstm = report['controllers'][str(REPO / 'params' / 'lstm_3mass_r1.yaml')]
    assert lstm['members_certified'] == 0 and all(rise is None for rise in lstm['members']['w_rise'])   # no W


@pytest.mark.parametrize('extra, message', [
    (['--samples', '0'], '--samples 0'),
    (['--samples', '100000000'], '--samples 100000000'),
    (['--duration', 'nan'], '--duration nan'),
    (['--duration', '1e9'], '--duration 1000000000.0'),
    (['--duration', '1'], '--duration 1: the convergence rate is fitted over 1 s windows and needs at least two '
                          "(2 s, 1000 steps of the plant's 0.002 s)"),    # named as the option, not a function
])
def test_bad_arguments_are_refused_with_one_line(tmp_path, capsys, extra, message):
    path = family_file(tmp_path, '      masses: [0.5, 2.0]\n')
    assert main(['robustness', '--controller', str(CONTROLLER), '--family', str(path), '--out',
                 str(tmp_path / 'out')] + extra) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / 'out').exists()


def test_a_controller_given_twice_or_two_files_of_one_name_are_refused(tmp_path, capsys):
    """The report is keyed by controller and labelled by file name: a file given twice (however spelt) was run
    twice and kept once without a word; two files named alike would be two columns nobody can tell apart."""
    path = family_file(tmp_path, '      masses: [0.5, 2.0]\n')
    (tmp_path / 'other').mkdir()
    namesake = tmp_path / 'other' / CONTROLLER.name
    namesake.write_bytes(CONTROLLER.read_bytes())
    for second, message in ((CONTROLLER.parent / '..' / CONTROLLER.parent.name / CONTROLLER.name, 'given twice'),
                            (namesake, f'two files named {CONTROLLER.stem}')):
        assert main(['robustness', '--controller', str(CONTROLLER), '--controller', str(second), '--family',
                     str(path), '--out', str(tmp_path / 'out')]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / 'out').exists()


def test_a_controller_for_another_plant_size_is_refused(tmp_path, capsys):
    path = family_file(tmp_path, '      masses: [0.5, 2.0]\n')
    controller = tmp_path / 'c1.yaml'
    one_mass = tmp_path / 'one.yaml'
    one_mass.write_text('plant:\n  ros__parameters:\n    chain:\n      masses: [1.0]\n      k_linear: [2.0]\n'
                        '      k_cubic: [0.0]\n      timestep: 0.002\n      initial_positions: [1.0]\n')
    assert main(['init', '--plant', str(one_mass), '--out', str(controller)]) == 0
    capsys.readouterr()
    assert main(['robustness', '--controller', str(controller), '--family', str(path), '--out',
                 str(tmp_path / 'out')]) == 2
    assert 'n = 1 masses, the family has 3' in capsys.readouterr().err
