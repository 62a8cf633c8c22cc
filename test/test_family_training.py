"""Training for a plant family (engine.FamilyTraining, `ninode train --family`): the loss over a batch of members is
the mean (or CVaR) of each member's own loss, and the trained controller is certified for the whole family."""
import dataclasses
import json

import jax
import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.files.controller_file import load_controller, save_controller
from ninode_ros.model import controllers
from ninode_ros.training import engine
from plant_sim.batches import stacked_plants
from plant_sim.dynamics import plant_arrays, plant_eta
from plant_sim.family import load_family, sample_members, weakest_member

from support import REPO, leaves_equal, rewrite_checkpoint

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


def test_a_nominal_weight_puts_the_nominal_plant_first_and_weighs_it_apart():
    """nominal_weight = w: every batch is the nominal plant, then the drawn members; loss = w * the nominal's loss
    + (1 - w) * the risk over the drawn members (each computed alone), J = the drawn members' mean."""
    family = load_family(FAMILY)
    members = sample_members(family, 3, seed=(family.seed, 5))
    params, _ = load_controller(REPO / 'params' / 'ninode_scaled_3mass_r1.yaml')
    config = engine.TrainConfig(horizon=200, nominal_weight=0.8, member_cvar=0.5)
    nominal = plant_arrays(family.nominal)
    training = engine.FamilyTraining(members_at_step=lambda step: sample_members(family, 3, seed=(family.seed, step)),
                                     weakest=nominal)
    batch = engine.family_batch(training, nominal, 5, config)
    assert batch.masses.shape == (4, 3)
    np.testing.assert_array_equal(batch.masses[0], nominal.masses)
    np.testing.assert_array_equal(batch.k_linear[1:], stacked_plants(members).k_linear)
    without = dataclasses.replace(config, nominal_weight=0.0)
    assert engine.family_batch(training, nominal, 5, without).masses.shape[0] == 3
    q0s, v0s, norms = np.array([[1.0, 2.0, 3.0]]), np.zeros((1, 3)), np.array([2.0])
    loss, costs = engine.loss_and_costs(params, batch, q0s, v0s, norms, config)
    alone = dataclasses.replace(config, nominal_weight=0.0, member_cvar=0.0)
    nominal_loss = float(engine.loss_and_costs(params, nominal, q0s, v0s, norms, alone)[0])
    drawn = [engine.loss_and_costs(params, plant_arrays(m), q0s, v0s, norms, alone) for m in members]
    drawn_losses = np.array([float(member_loss) for member_loss, _ in drawn])
    assert float(loss) == pytest.approx(0.8 * nominal_loss + 0.2 * np.sort(drawn_losses)[-2:].mean(), rel=1e-12)
    np.testing.assert_allclose(np.asarray(costs), np.mean([np.asarray(c) for _, c in drawn], axis=0), rtol=1e-12)
    with pytest.raises(ValueError, match='nominal_weight'):
        engine.TrainConfig(nominal_weight=1.5)
    with pytest.raises(ValueError, match='timestep'):
        stacked_plants([nominal._replace(timestep=0.001)] + members)


def test_train_family_from_a_nominal_controller_keeps_its_architecture_and_records_where_it_started(tmp_path, capsys):
    out = tmp_path / 'tuned.yaml'
    start = REPO / 'params' / 'ninode_scaled_3mass_r1.yaml'
    assert main(['train', '--family', str(FAMILY), '--kind', 'ninode', '--init', str(start), '--steps', '2',
                 '--horizon', '200', '--lr', '0.001', '--family-batch', '2', '--family-nominal-weight', '0.8',
                 '--out', str(out), '--quiet']) == 0
    capsys.readouterr()
    params, metadata = load_controller(out)
    initial, _ = load_controller(start)
    assert params.config == initial.config and metadata['certificate'].holds
    extra = metadata['extra']
    assert extra['initialised_from'].startswith(str(start)) and extra['family_nominal_weight'] == 0.8
    assert main(['certify', str(out), '--family', str(FAMILY)]) == 0


def test_an_initial_controller_that_cannot_start_the_training_is_refused_before_it_runs(tmp_path, capsys):
    """--init with another kind, or a controller not certified against the plant (designed for stiffer springs):
    one line, exit 2, nothing trained or written."""
    stiff = controllers.init_controller('linear_ni', {'n': 3}, 0, 100.0 * 2.579)
    save_controller(tmp_path / 'stiff.yaml', stiff)
    assert not controllers.certificate(stiff, 2.579).holds
    base = ['train', '--plant', str(REPO / 'params' / 'plant_3mass.yaml'), '--steps', '1', '--horizon', '10',
            '--out', str(tmp_path / 'c.yaml'), '--quiet']
    cases = [(['--kind', 'ppf', '--init', str(tmp_path / 'stiff.yaml')], 'is a linear_ni'),
             (['--kind', 'linear_ni', '--init', str(tmp_path / 'stiff.yaml')], 'not certified against the plant'),
             (['--kind', 'linear_ni', '--init', str(tmp_path / 'missing.yaml')], 'missing.yaml'),
             (['--kind', 'ninode', '--init', str(REPO / 'params' / 'ninode_scaled_3mass_r1.yaml'), '--paper-variant'],
              '--init keeps'),
             (['--kind', 'ninode', '--family-nominal-weight', '0.5'], 'are for --family')]
    for extra, message in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (extra, err)
    assert not (tmp_path / 'c.yaml').exists()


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


def _small_family_run(tmp_path, stop_at=None, resume=False):
    """linear NI trained 6 steps on the 3-mass family (2 members a step, 100-step rollouts), validated every 2."""
    family = load_family(FAMILY)
    weakest = plant_arrays(weakest_member(family))
    training = engine.FamilyTraining(members_at_step=lambda step: sample_members(family, 2, seed=(family.seed, step)),
                                     weakest=weakest)
    config = engine.TrainConfig(steps=6, horizon=100, learning_rate=0.05, warmup_steps=0, validation_every=2)
    params = [engine.initial_controller('linear_ni', engine.controller_config('linear_ni', 3), seed,
                                        float(plant_eta(weakest))) for seed in (0, 1)]
    states = [(np.array([[1.0, 2.0, 3.0]]), np.zeros((1, 3)))] * 2
    members, histories = engine.train_population(params, plant_arrays(family.nominal), states, config,
                                                 checkpoint_dir=tmp_path, resume=resume, progress=False,
                                                 stop_at=stop_at, family=training)
    return members, histories, training, config, states


def test_family_training_returns_the_iterate_best_on_the_fixed_validation_batch(tmp_path):
    """The step losses are those of random batches; the returned params are the ones with the lowest loss on the one
    validation batch (the members of step `steps`), evaluated every validation_every steps and after the last, and
    re-evaluating them there gives that loss (to rounding: the training evaluated them vmapped)."""
    members, histories, training, config, states = _small_family_run(tmp_path)
    nominal = plant_arrays(load_family(FAMILY).nominal)
    validation = engine.family_batch(training, nominal, config.steps, config)
    for params, history, (q0s, v0s) in zip(members, histories, states):
        steps, losses = zip(*history['validation'])
        assert list(steps) == [0, 2, 4, 6]
        assert history['best_loss'] == min(losses) and history['best_step'] == steps[int(np.argmin(losses))]
        norms = np.asarray(history['normalisers'])
        again, _ = engine.loss_and_costs(params, validation, q0s, v0s, norms, config)
        assert float(again) == pytest.approx(history['best_loss'], rel=1e-12)   # vmapped there, alone here
        # the step losses are a different (random) batch's: they never decide
        assert history['loss'][0] != losses[0]


def test_a_step_without_best_tracking_leaves_the_best_params_alone():
    family = load_family(FAMILY)
    config = engine.TrainConfig(horizon=50)
    params = engine.initial_controller('linear_ni', engine.controller_config('linear_ni', 3), 0,
                                       float(plant_eta(plant_arrays(weakest_member(family)))))
    state = jax.vmap(lambda p: engine.initial_member_state(p, config))(engine.stack([params]))
    plants = stacked_plants(sample_members(family, 2, seed=(family.seed, 0)))
    q0s, v0s, norms = np.array([[[1.0, 2.0, 3.0]]]), np.zeros((1, 1, 3)), np.ones((1, 1))
    untracked = engine.population_step(state, plants, q0s, v0s, norms, config, track_best=False)[0]
    tracked = engine.population_step(state, plants, q0s, v0s, norms, config)[0]
    assert np.isinf(np.asarray(untracked.best_loss)).all() and np.isfinite(np.asarray(tracked.best_loss)).all()


def test_an_interrupted_family_training_resumes_to_the_same_result(tmp_path):
    straight, straight_histories, *_ = _small_family_run(tmp_path / 'straight')
    _small_family_run(tmp_path / 'cut', stop_at=3)
    resumed, resumed_histories, *_ = _small_family_run(tmp_path / 'cut', resume=True)
    for a, b in zip(straight_histories, resumed_histories):
        assert a['validation'] == b['validation'] and a['loss'] == b['loss'] and a['best_step'] == b['best_step']
    interrupted, _, *_ = _small_family_run(tmp_path / 'cut_again', stop_at=3)
    assert not all(leaves_equal(a, b) for a, b in zip(interrupted, straight))      # it really stopped early
    assert all(leaves_equal(a, b) for a, b in zip(straight, resumed))



def _drop_validation(arrays):
    histories = json.loads(str(arrays['histories']))
    for history in histories:
        del history['validation']
    arrays['histories'] = np.asarray(json.dumps(histories))

def test_a_checkpoint_without_validation_history_is_refused_by_a_family_resume(tmp_path):
    """A family run's checkpoint from before family training kept a validation batch (no 'validation' in its
    histories) cannot be resumed into one: a ValueError naming the checkpoint, not a KeyError mid-run."""
    _small_family_run(tmp_path, stop_at=2)
    path = tmp_path / engine.CHECKPOINT_NAME
    rewrite_checkpoint(path, _drop_validation)
    with pytest.raises(ValueError, match='validation batch'):
        _small_family_run(tmp_path, resume=True)
