"""Training: it lowers J, members of a population are independent, checkpoint/resume is exact, `ninode train` works."""
import io
import json
import re
import zipfile

import jax
import numpy as np
import pytest

from ninode_ros import cli
from ninode_ros.files import controller_file
from ninode_ros.model import closed_loop, controllers, objective
from ninode_ros.model.certificate import check_certificate
from ninode_ros.training import engine
from ninode_ros.training.job import evaluation_metadata
from plant_sim.dynamics import plant_arrays
from plant_sim.plant_file import load_plant

from support import ARRAYS, CHAIN, ETA, PARAMS, leaves_equal, rewrite_checkpoint

SHORT = dict(horizon=400, warmup_steps=2, learning_rate=0.05)


def test_training_lowers_the_cost_and_keeps_the_certificate():
    params = engine.initial_controller('linear_ni', {'n': 3}, 0, ETA)
    config = engine.TrainConfig(steps=25, **SHORT)
    q0 = np.array([[1.0, 2.0, 3.0]])
    j_before = float(engine.rollout_costs(params, ARRAYS, q0, np.zeros_like(q0), config)[0])
    trained, history = engine.train(params, ARRAYS, q0, config, progress=False)
    j_after = float(engine.rollout_costs(trained, ARRAYS, q0, np.zeros_like(q0), config)[0])
    assert j_after < 0.7 * j_before
    assert history['J'][0][0] == pytest.approx(j_before, rel=1e-12)
    assert history['best_loss'] == pytest.approx(j_after / history['normalisers'][0], rel=1e-12)
    assert len(history['step']) == 25 and history['learning_rate'][0] == 0.0
    check_certificate(trained, ETA)


def test_normalisers():
    q0s = np.array([[1.0, 2.0, 3.0], [0.5, 1.0, 1.5]])
    v0s = np.zeros_like(q0s)
    config = engine.TrainConfig(horizon=5000)
    np.testing.assert_allclose(engine.normalisers(ARRAYS, q0s, v0s, engine.TrainConfig(normaliser='r2')),
                               [1.0, 0.25], rtol=1e-15)
    open_loop = engine.normalisers(ARRAYS, q0s, v0s, config)
    assert open_loop[0] == pytest.approx(6.30e6, rel=5e-3)   # docs/model.md §8.1
    assert open_loop[1] == pytest.approx(1.47e6, rel=5e-3)


def test_population_members_train_independently():
    """Two controllers trained side by side (vmap, per-member clipping and Adam) = each trained alone."""
    config = engine.TrainConfig(steps=6, clip_norm=1e-3, **SHORT)   # clipping active: it must be per member
    first = engine.initial_controller('linear_ni', {'n': 3}, 0, ETA)
    second = engine.initial_controller('linear_ni', {'n': 3}, 1, ETA)
    states = [np.array([[1.0, 2.0, 3.0]]), np.array([[0.25, 0.5, 0.75]])]
    together, histories = engine.train_population([first, second], ARRAYS, states, config, progress=False)
    for params, state, trained, history in zip([first, second], states, together, histories):
        alone, alone_history = engine.train(params, ARRAYS, state, config, progress=False)
        for a, b in zip(jax.tree.leaves(trained), jax.tree.leaves(alone)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(history['loss'], alone_history['loss'], rtol=1e-9)
    assert not leaves_equal(together[0], together[1])


@pytest.mark.parametrize('kind', ['linear_ni', 'lstm'])
def test_checkpoint_resume_reproduces_the_uninterrupted_run(tmp_path, kind):
    params = engine.initial_controller(kind, engine.controller_config(kind, 3, {'hidden': 8} if kind == 'lstm'
                                                                           else {}), 3, ETA)
    config = engine.TrainConfig(steps=8, checkpoint_every=2, **SHORT)
    q0 = np.array([[1.0, 2.0, 3.0]])
    straight, straight_history = engine.train(params, ARRAYS, q0, config, progress=False)
    interrupted, _ = engine.train(params, ARRAYS, q0, config, checkpoint_dir=tmp_path, progress=False, stop_at=5)
    assert not leaves_equal(interrupted, straight)      # it really stopped early
    resumed, resumed_history = engine.train(params, ARRAYS, q0, config, checkpoint_dir=tmp_path, resume=True,
                                              progress=False)
    assert leaves_equal(resumed, straight)
    assert resumed_history['loss'] == straight_history['loss']
    assert resumed_history['step'] == list(range(8))
    # a checkpoint of another controller is refused, not silently mixed in
    other = engine.initial_controller('ppf', {'n': 3}, 0, ETA)
    with pytest.raises(ValueError, match='checkpoint'):
        engine.train(other, ARRAYS, q0, config, checkpoint_dir=tmp_path, resume=True, progress=False)


def test_ninode_train_command_writes_a_certified_parameter_file(tmp_path, plant_params):
    out = tmp_path / 'ppf.yaml'
    config = tmp_path / 'config.yaml'
    config.write_text('controller: {omega_init: 20.0}\ntraining: {warmup_steps: 1, learning_rate: 0.2}\n')
    argv = ['train', '--plant', str(plant_params), '--kind', 'ppf', '--r', '0.5', '--steps', '4', '--horizon', '300',
            '--seed', '1', '--config', str(config), '--checkpoint-dir', str(tmp_path / 'ckpt'), '--quiet']
    assert cli.main(argv + ['--out', str(out)]) == 0
    params, metadata = controller_file.load_controller(out, plant=CHAIN)
    assert params.kind == 'ppf' and metadata['certificate'].holds
    assert metadata['plant_hash'] == CHAIN.content_hash()
    extra = metadata['extra']
    assert extra['r'] == [0.5] and extra['steps'] == 4 and extra['seed'] == 1 and extra['learning_rate'] == 0.2
    assert params.config.omega_init == 20.0
    q0 = 0.5 * np.array([1.0, 2.0, 3.0])
    traj = closed_loop.rollout_jit(params, ARRAYS, q0, np.zeros(3), n_steps=300)
    assert float(objective.cost(traj)) == pytest.approx(extra['J'][0], rel=1e-12)
    # --resume from the finished checkpoint writes the same controller
    again = tmp_path / 'again.yaml'
    assert cli.main(argv + ['--out', str(again), '--resume']) == 0
    assert controller_file.content_hash(controller_file.load_controller(again)[0]) == metadata['content_hash']
    assert controllers.certificate(params, ETA).holds


def test_an_evaluation_that_diverged_is_one_line_not_a_non_finite_number():
    assert evaluation_metadata(2.0, 1e-3) == {'J': 2.0, 'q_final_ratio': 1e-3}
    assert evaluation_metadata([2.0, 3.0], [1e-3, 2e-3]) == {'J': [2.0, 3.0], 'q_final_ratio': [1e-3, 2e-3]}
    assert evaluation_metadata([2.0, np.inf], [1e-3, np.nan]) == {
        'evaluation': 'diverged: J = [2.0, inf], |q(T)|/|q0| = [0.001, nan]'}
    assert evaluation_metadata(np.nan, 1.0) == {'evaluation': 'diverged: J = nan, |q(T)|/|q0| = 1.0'}


@pytest.mark.slow
def test_ninode_train_in_which_no_iterate_is_finite_writes_nothing_and_says_why(tmp_path, capsys):
    """From 8x the arm's initial swing (q0 = 8 * its initial_positions, as `ninode experiment` scales them) MuJoCo's
    Euler step diverges at h = 2 ms under a barely trained controller, so no iterate has a finite cost. `ninode
    train` once lost such a run in a traceback, then wrote the starting weights with exit 0 ("best step -1"), which
    read as a trained controller; now it says so in one line, exits 1 and writes nothing."""
    out = tmp_path / 'arm.yaml'
    argv = ['train', '--plant', str(PARAMS / 'plant_arm_3link.yaml'), '--kind', 'linear_ni', '--r', '8',
            '--steps', '1', '--horizon', '500', '--quiet', '--out', str(out)]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'no iterate had a finite cost' in err, err
    assert 'q0 = [9.6, -6.4, 4.8]' in err and not out.exists()


def test_fine_tuning_may_change_the_ninodes_substeps_and_nothing_else_of_the_config(tmp_path, capsys):
    """--init with `controller: {substeps: 4}` keeps the weights' architecture and trains the controller that steps
    in four RK4 substeps (it is certified and its file says so); any other controller field, a substeps that is not
    an integer in range, or a kind without substeps is one line, exit 2, nothing written."""
    start = PARAMS / 'ninode_scaled_3mass_r1.yaml'
    base = ['train', '--plant', str(PARAMS / 'plant_3mass.yaml'), '--steps', '1', '--horizon', '50', '--quiet']
    (tmp_path / 'four.yaml').write_text('controller:\n  substeps: 4\n')
    out = tmp_path / 'four_steps.yaml'
    assert cli.main(base + ['--kind', 'ninode', '--init', str(start), '--config', str(tmp_path / 'four.yaml'),
                            '--out', str(out)]) == 0
    capsys.readouterr()
    tuned, metadata = controller_file.load_controller(out)
    initial, _ = controller_file.load_controller(start)
    assert tuned.config.substeps == 4 and metadata['certificate'].holds and metadata['extra']['steps_undone'] == 0
    assert tuned.config == controllers.with_config_values(initial, {'substeps': 4}).config
    assert jax.tree.map(np.shape, tuned.weights) == jax.tree.map(np.shape, initial.weights)
    cases = [('m: 8', 'ninode', start, '--init keeps'), ('substeps: 2.0', 'ninode', start, 'expected an integer'),
             ('substeps: 99', 'ninode', start, 'substeps = 99 must be in 1..64'),
             ('substeps: 2', 'linear_ni', PARAMS / 'linear_ni_3mass_r1.yaml', "unknown field(s) ['substeps']")]
    for i, (line, kind, init, message) in enumerate(cases):
        config = tmp_path / f'bad{i}.yaml'
        config.write_text(f'controller:\n  {line}\n')
        assert cli.main(base + ['--kind', kind, '--init', str(init), '--config', str(config),
                                '--out', str(tmp_path / 'bad.yaml')]) == 2, line
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (line, err)
    assert not (tmp_path / 'bad.yaml').exists()


def test_train_r_scales_the_plant_files_initial_state_as_the_experiment_does(tmp_path, capsys):
    """--r R starts at R times the plant file's initial_positions and initial_velocities (the experiment's r), not
    at R (1, 2, ..., n), the paper chain's direction: on the 10-link beam (initial_positions 0.15 rad each) that
    was 1 to 10 rad, and every iterate's loop diverged."""
    plant = tmp_path / 'arm_moving.yaml'
    text = (PARAMS / 'plant_arm_3link.yaml').read_text()
    assert 'initial_velocities: [0.0, 0.0, 0.0]' in text
    plant.write_text(text.replace('initial_velocities: [0.0, 0.0, 0.0]', 'initial_velocities: [0.5, 0.0, -0.5]'))
    (tmp_path / 'arm_3link.xml').write_bytes((PARAMS / 'arm_3link.xml').read_bytes())
    assert list(load_plant(plant).initial_velocities) == [0.5, 0.0, -0.5]
    out = tmp_path / 'c.yaml'
    argv = ['train', '--plant', str(plant), '--kind', 'linear_ni', '--r', '0.5', '--steps', '0', '--horizon', '20',
            '--quiet', '--out', str(out)]
    assert cli.main(argv) == 0
    assert 'q0 = [0.6, -0.4, 0.3]: J = ' in capsys.readouterr().out
    params, metadata = controller_file.load_controller(out)
    traj = closed_loop.rollout_jit(params, plant_arrays(load_plant(plant)), np.array([0.6, -0.4, 0.3]),
                                   np.array([0.25, 0.0, -0.25]), n_steps=20)
    assert float(objective.cost(traj)) == pytest.approx(metadata['extra']['J'][0], rel=1e-12)


def test_a_step_that_blows_up_is_undone_and_retried_at_half_the_length():
    # a learning rate far too large: some steps throw the linear NI controller into a region where the RK4-sampled
    # loop diverges (loss NaN); each must be undone (the next loss is the one before) with the step scale halved
    params = engine.initial_controller('linear_ni', {'n': 3}, 0, ETA)
    config = engine.TrainConfig(steps=12, learning_rate=3.0, warmup_steps=0, horizon=400)
    trained, history = engine.train(params, ARRAYS, np.array([[1.0, 2.0, 3.0]]), config, progress=False)
    bad = [k for k, finite in enumerate(history['finite']) if not finite]
    assert bad and history['rollbacks'] == len(bad)
    for k in (k for k in bad if k + 1 < config.steps):
        assert history['loss'][k + 1] == history['loss'][k - 1]
        assert history['step_scale'][k + 1] == 0.5 * history['step_scale'][k]
    assert np.isfinite(history['best_loss']) and history['best_loss'] < history['loss'][0]
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(trained))


@pytest.mark.parametrize('kind,controller,match', [
    ('ninode', '{hidden_width: 8}', r'unknown field\(s\) \[.hidden_width.\]'),
    ('ninode', '{m: 10000000000}', r'config\.m = 10000000000: at most 100000'),
    ('ninode', '{m: 50000}', r'weights, at most 2000000'),
    ('ninode', '{jr_hidden: [3000, 3000]}', r'weights, at most 2000000'),
    ('ninode', '{depth: 100000}', r'depth = 100000 must be in 1\.\.32'),
    ('ninode', '{dg_iterations: 5000, integrator: discrete_gradient}', r'dg_iterations = 5000 must be in 1\.\.200'),
    ('ninode', '{widths: [' + ', '.join(['4'] * 40) + ']}', r'widths: 40 layers, at most 32'),
    ('lstm', '{hidden: 100000}', r'weights, at most 2000000'),
    ('linear_ni', '{m: 1.5}', r'config\.m: expected an integer'),
])
def test_ninode_train_refuses_an_absurd_controller_config_in_one_line(tmp_path, plant_params, capsys, kind,
                                                                        controller, match):
    """A `controller:` section that would exhaust memory, unroll a graph for hours or is malformed: exit 2 and one
    line naming the field, before any training (nothing is written)."""
    config = tmp_path / 'config.yaml'
    config.write_text(f'controller: {controller}\n')
    out = tmp_path / 'c.yaml'
    argv = ['train', '--plant', str(plant_params), '--kind', kind, '--steps', '1', '--config', str(config),
            '--out', str(out), '--quiet']
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith('ninode train: ')
    assert re.search(match, err), err
    assert not out.exists()


@pytest.mark.parametrize('flags,match', [
    (['--horizon', '1000000000'], r'horizon = 1000000000; needs an integer from 1 to 100000'),   # was killed (memory)
    (['--steps', '1000000000000'], r'steps = 1000000000000; needs an integer from 0 to 100000'),
    (['--lr', '1e300'], r'learning_rate = 1e\+300; needs 0 < learning_rate <= 10'),
    (['--lr', 'nan'], r'learning_rate = nan'),
    (['--r', '1e300'], r'--r \[1e\+300\]: every r must be from 1e-09 to 1e\+06'),
    (['--r', 'nan'], r'--r \[nan\]'),
    (['--seed', '99999999999999999999999'], r'--seed 99999999999999999999999: expected 0 to 2147483647'),  # traceback
])
def test_ninode_train_refuses_absurd_flags_in_one_line(tmp_path, plant_params, capsys, flags, match):
    out = tmp_path / 'c.yaml'
    assert cli.main(['train', '--plant', str(plant_params), '--kind', 'ppf', '--out', str(out), '--quiet'] + flags) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err
    assert not out.exists()


@pytest.mark.parametrize('flags,match', [
    (['--horizon', '1000000000'], r'--horizon 1000000000: expected 1 to 100000'),
    (['--open-loop-iterations', '10000000000'], r'--open-loop-iterations 10000000000: expected 1 to 100000'),
    (['--steps', '-1'], r'--steps -1: expected 0 to 100000'),
    (['--r', '1e300'], r'every r must be from 1e-09 to 1e\+06'),
])
def test_ninode_experiment_refuses_absurd_flags_in_one_line(tmp_path, plant_params, capsys, flags, match):
    argv = ['experiment', 'plant', '--plant', str(plant_params), '--quick', '--out', str(tmp_path / 'out')] + flags
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err


def _nan_params(arrays):
    arrays['leaf_0'] = np.full_like(arrays['leaf_0'], np.nan)


def _huge_params(arrays):
    arrays['leaf_0'] = np.full_like(arrays['leaf_0'], 1e300)


def _deep_histories(arrays):
    arrays['histories'] = np.asarray('[' * 200_000)


def _declare_a_terabyte_leaf(path):
    """Replace leaf_0.npy by a header declaring 10^12 doubles (and no data): read whole, numpy would allocate 7 TiB."""
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {'descr': '<f8', 'fortran_order': False, 'shape': (10 ** 12,)})
    members['leaf_0.npy'] = header.getvalue()
    with zipfile.ZipFile(path, 'w') as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def _short_histories(arrays):
    histories = json.loads(str(arrays['histories']))
    histories[0]['loss'] = histories[0]['loss'][:1]
    arrays['histories'] = np.asarray(json.dumps(histories))


def _change_histories(change):
    def rewrite_histories(arrays):
        histories = json.loads(str(arrays['histories']))
        change(histories[0])
        arrays['histories'] = np.asarray(json.dumps(histories))
    return rewrite_histories


def _set_last_leaf(value):
    """The step scale: MemberState's last field."""
    def set_leaf(arrays):
        last = f'leaf_{int(arrays["n_leaves"]) - 1}'
        arrays[last] = np.full_like(arrays[last], value)
    return set_leaf


@pytest.mark.parametrize('tamper, message', [
    (lambda path: path.write_bytes(b'PK\x03\x04 not a zip'), 'not a readable training checkpoint'),
    (lambda path: path.write_bytes(b''), 'not a readable training checkpoint'),
    (lambda path: rewrite_checkpoint(path, lambda a: a.update(step=np.asarray(10 ** 12))), 'step'),
    (lambda path: rewrite_checkpoint(path, lambda a: a.update(step=np.asarray(1.5))), 'step'),
    (lambda path: rewrite_checkpoint(path, lambda a: a.pop('histories')), 'not a readable training checkpoint'),
    (lambda path: rewrite_checkpoint(path, _nan_params), 'is not finite'),
    (lambda path: rewrite_checkpoint(path, _huge_params), 'magnitude 1e+300'),
    (lambda path: rewrite_checkpoint(path, _short_histories), 'histories'),
    (lambda path: rewrite_checkpoint(path, _deep_histories), 'RecursionError'),
    (_declare_a_terabyte_leaf, 'leaf_0 declares 8000000000000 bytes'),
    (lambda path: rewrite_checkpoint(path, lambda a: a.update(leaf_0=a['leaf_0'].astype(np.float32))), 'float64'),
    (lambda path: rewrite_checkpoint(path, _change_histories(lambda h: h['loss'].__setitem__(0, -1.0))),
     'member 0: best loss'),
    (lambda path: rewrite_checkpoint(path, _change_histories(lambda h: h['loss'].__setitem__(0, float('nan')))),
     'not finite at a step it marks finite'),
    (lambda path: rewrite_checkpoint(path, _change_histories(lambda h: h['finite'].__setitem__(0, 1))),
     "'finite' entries"),
    (lambda path: rewrite_checkpoint(path, _set_last_leaf(0.0)), 'step scale is outside (0, 1]'),
    (lambda path: rewrite_checkpoint(path, _set_last_leaf(np.nan)), 'step scale is outside (0, 1]'),
])
def test_a_checkpoint_that_cannot_be_resumed_is_refused_in_one_line(tmp_path, capsys, plant_params, tamper, message):
    """ninode train --resume on a damaged, hostile or foreign checkpoint: exit 2 and one line naming the file and the
    problem, before any step; nothing written."""
    base = ['train', '--plant', str(plant_params), '--kind', 'linear_ni', '--steps', '2', '--horizon', '10',
            '--checkpoint-dir', str(tmp_path / 'ckpt'), '--quiet']
    assert cli.main(base + ['--out', str(tmp_path / 'first.yaml')]) == 0
    capsys.readouterr()
    tamper(tmp_path / 'ckpt' / engine.CHECKPOINT_NAME)
    assert cli.main(base + ['--resume', '--out', str(tmp_path / 'c.yaml')]) == 2
    err = capsys.readouterr().err
    assert message in err and 'checkpoint.npz' in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / 'c.yaml').exists()


def test_a_checkpoint_of_another_controller_kind_is_refused_in_one_line(tmp_path, capsys, plant_params):
    first = ['train', '--plant', str(plant_params), '--steps', '1', '--horizon', '10',
             '--checkpoint-dir', str(tmp_path / 'ckpt'), '--quiet']
    assert cli.main(first + ['--kind', 'ppf', '--out', str(tmp_path / 'a.yaml')]) == 0
    capsys.readouterr()
    assert cli.main(first + ['--kind', 'linear_ni', '--resume', '--out', str(tmp_path / 'b.yaml')]) == 2
    err = capsys.readouterr().err
    assert 'this run needs' in err and len(err.strip().splitlines()) == 1
