"""Training for a plant family (engine.FamilyTraining, `ninode train --family`): the loss over a batch of members is
the mean (or CVaR) of each member's own loss, and the trained controller is certified for the whole family."""
import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.files.controller_file import load_controller
from ninode_ros.training import engine
from plant_sim.batches import stacked_plants
from plant_sim.dynamics import plant_arrays
from plant_sim.family import load_family, sample_members

from support import REPO

FAMILY = REPO / 'params' / 'family_3mass.yaml'


@pytest.mark.parametrize('cvar', [0.0, 0.5])
def test_the_batch_loss_is_the_risk_of_the_members_own_losses(cvar):
    family = load_family(FAMILY)
    members = sample_members(family, 4, seed=(family.seed, 0))
    params, _ = load_controller(REPO / 'params' / 'ninode_scaled_3mass_r1.yaml')
    config = engine.TrainConfig(horizon=200, member_cvar=cvar)
    q0s, v0s = np.array([[1.0, 2.0, 3.0], [0.5, 1.0, 1.5]]), np.zeros((2, 3))
    norms = np.array([2.0, 3.0])
    loss, costs = engine.loss_and_costs(params, stacked_plants(members), q0s, v0s, norms, config)
    own = [engine.loss_and_costs(params, plant_arrays(m), q0s, v0s, norms, config) for m in members]
    own_losses = np.array([float(member_loss) for member_loss, _ in own])
    expected = own_losses.mean() if cvar == 0.0 else np.sort(own_losses)[-2:].mean()
    assert float(loss) == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(np.asarray(costs), np.mean([np.asarray(c) for _, c in own], axis=0), rtol=1e-12)


def test_member_risk_is_the_mean_of_the_worst_fraction():
    losses = np.array([1.0, 5.0, 2.0, 4.0, 3.0])
    assert float(engine.member_risk(losses, 0.0)) == 3.0
    assert float(engine.member_risk(losses, 0.4)) == 4.5      # the worst 2 of 5
    assert float(engine.member_risk(losses, 0.01)) == 5.0     # at least one member
    with pytest.raises(ValueError, match='member_cvar'):
        engine.TrainConfig(member_cvar=1.0)


def test_train_family_writes_a_controller_certified_for_every_member(tmp_path, capsys):
    out = tmp_path / 'family.yaml'
    assert main(['train', '--family', str(FAMILY), '--kind', 'ninode', '--steps', '2', '--horizon', '200',
                 '--family-batch', '3', '--family-cvar', '0.5', '--out', str(out), '--quiet']) == 0
    capsys.readouterr()
    _, metadata = load_controller(out)
    assert metadata['extra']['family'] == str(FAMILY) and metadata['extra']['family_batch'] == 3
    assert main(['certify', str(out), '--family', str(FAMILY)]) == 0
    assert 'for every member of the family' in capsys.readouterr().out


@pytest.mark.parametrize('extra, message', [
    (['--plant', str(REPO / 'params' / 'plant_3mass.yaml')], 'one of --plant or --family'),
    (['--family-batch', '0'], '--family-batch 0'),
    (['--family-cvar', '1.0'], 'member_cvar'),
    (['--family-cvar', 'nan'], 'member_cvar'),
])
def test_bad_family_training_arguments_are_refused_with_one_line(tmp_path, capsys, extra, message):
    assert main(['train', '--family', str(FAMILY), '--kind', 'ninode', '--steps', '1', '--horizon', '10',
                 '--out', str(tmp_path / 'c.yaml'), '--quiet'] + extra) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / 'c.yaml').exists()


def test_a_malformed_family_file_is_refused_by_train(tmp_path, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('plant_family:\n  ros__parameters:\n    plant: nowhere.yaml\n')
    assert main(['train', '--family', str(bad), '--kind', 'ninode', '--out', str(tmp_path / 'c.yaml')]) == 2
    assert 'plant:' in capsys.readouterr().err
