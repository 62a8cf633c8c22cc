"""`ninode experiment paper --quick` and `ninode experiment plant --plant FILE`: every row, the claims it must
support, and its files."""
import json

import numpy as np
import pytest

from ninode_ros import cli
from ninode_ros.files import controller_file
from ninode_ros.model import closed_loop, objective
from ninode_ros.model.certificate import check_certificate
from ninode_ros.training import experiment
from plant_sim.dynamics import plant_arrays, plant_eta
from plant_sim.plant_file import load_plant

from support import CHAIN, PARAMS

pytestmark = pytest.mark.slow      # the quick experiment trains every controller: ~60 s
NAMES = ('ninode', 'linear_ni', 'ppf', 'lstm', 'lqr_full_state', 'lqg_output_feedback', 'open_loop_optimum', 'zero')
ARM_FILE = PARAMS / 'plant_arm_3link.yaml'
ARM_R = (1.0,)


@pytest.fixture(scope='module')
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp('experiment')
    assert cli.main(['experiment', 'paper', '--out', str(out), '--quick', '--quiet']) == 0
    return out, json.loads((out / 'results.json').read_text())


def by(rows, name, r):
    (row,) = [row for row in rows if row['controller'] == name and row['r'] == r]
    return row


def test_quick_run_has_every_row(quick_run):
    _, rows = quick_run
    for r in experiment.QUICK_PLAN.r_values:
        for name in NAMES:
            row = by(rows, name, r)
            assert set(row) >= {'r', 'controller', 'J', 'q_final_ratio', 'train_seconds', 'params_file'}
            assert np.isfinite(row['J']) and row['J'] > 0
            assert (row['params_file'] is not None) == (name in experiment.TRAINED_KINDS)


def test_ninode_beats_linear_ni_at_r_1(quick_run):
    _, rows = quick_run
    assert by(rows, 'ninode', 1.0)['J'] < by(rows, 'linear_ni', 1.0)['J']


def test_every_trained_ninode_is_certified_and_its_file_reproduces_its_J(quick_run):
    out, rows = quick_run
    eta = plant_eta(CHAIN)
    for r in experiment.QUICK_PLAN.r_values:
        row = by(rows, 'ninode', r)
        assert row['certified'] is True and row['certificate_margin'] > 0
        params, metadata = controller_file.load_controller(out / row['params_file'], plant=CHAIN)
        assert check_certificate(params, eta).holds and metadata['certificate'].holds
        q0 = r * np.array([1.0, 2.0, 3.0])
        traj = closed_loop.rollout_jit(params, plant_arrays(CHAIN), q0, np.zeros(3), n_steps=5000)
        assert float(objective.cost(traj)) == pytest.approx(row['J'], rel=1e-12)
    for name in ('linear_ni', 'ppf'):
        assert all(by(rows, name, r)['certified'] for r in experiment.QUICK_PLAN.r_values)
    assert all(by(rows, 'lstm', r)['certified'] is None for r in experiment.QUICK_PLAN.r_values)


def test_open_loop_optimum_is_below_every_controller(quick_run):
    _, rows = quick_run
    for r in experiment.QUICK_PLAN.r_values:
        bound = by(rows, 'open_loop_optimum', r)['J']
        for name in NAMES:
            assert bound <= by(rows, name, r)['J'], name
        # and every controller does better than none at all
        for name in ('ninode', 'linear_ni', 'ppf', 'lqr_full_state', 'lqg_output_feedback'):
            assert by(rows, name, r)['J'] < by(rows, 'zero', r)['J'], name


def test_outputs_are_written(quick_run):
    out, rows = quick_run
    text = (out / 'results.md').read_text()
    assert text.startswith('# NINODE paper experiment (3-mass chain, h = 2 ms, 5000 steps, Q = I, R = 0.1 I, '
                           'x = (q, qdot))\n')
    assert ('| r | ninode | linear_ni | ppf | lstm | lqr_full_state | lqg_output_feedback | open_loop_optimum | zero |'
            in text)
    assert f'{by(rows, "ninode", 1.0)["J"]:.5g}' in text
    for figure in ('trajectories.png', 'cost_vs_r.png'):
        data = (out / figure).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 20_000


def test_training_curves_hold_every_iterate_and_give_the_kept_rows(quick_run):
    """training.json: one curve per trained member with J at iterates 0..steps; the smallest J over a kind's
    initialisations at r is that row's J, at the member's best_step; results.md has the convergence table."""
    out, rows = quick_run
    training = json.loads((out / 'training.json').read_text())
    assert sorted(training) == sorted(experiment.TRAINED_KINDS)
    for kind, curves in training.items():
        steps = experiment.QUICK_PLAN.train_values(kind)['steps']
        assert {curve['r'] for curve in curves} == set(experiment.QUICK_PLAN.r_values)
        for curve in curves:
            assert len(curve['J']) == steps + 1 and all(j is not None and j > 0 for j in curve['J'])
            assert int(np.argmin(curve['J'])) == curve['best_step'], (kind, curve['r'])
        for r in experiment.QUICK_PLAN.r_values:
            kept = by(rows, kind, r)['J']
            assert experiment.best_j_within(curves, r, steps) == pytest.approx(kept, rel=1e-9), (kind, r)
            assert experiment.best_j_within(curves, r, 0) >= kept
            needed = experiment.steps_within(curves, r, 0.02)
            assert experiment.best_j_within(curves, r, needed) <= 1.02 * kept
            assert needed == 0 or experiment.best_j_within(curves, r, needed - 1) > 1.02 * kept
    text = (out / 'results.md').read_text()
    assert '## J against the number of gradient steps' in text
    assert '| r | S = 8 | S = 16 | S = 24 | S = 32 | steps within 2% |' in text


def test_best_j_within_takes_the_best_initialisation_and_skips_undefined_iterates():
    curves = [{'r': 1.0, 'J': [10.0, None, 6.0, 5.0]}, {'r': 1.0, 'J': [9.0, 8.0, 7.0, 4.0]},
              {'r': 2.0, 'J': [1.0, 1.0, 1.0, 1.0]}]
    assert [experiment.best_j_within(curves, 1.0, s) for s in range(4)] == [9.0, 8.0, 6.0, 4.0]
    assert experiment.steps_within(curves, 1.0, 0.3) == 3 and experiment.steps_within(curves, 1.0, 0.5) == 2
    assert experiment.best_j_within([{'r': 1.0, 'J': [None, None]}], 1.0, 1) == np.inf
    assert experiment.steps_within([{'r': 1.0, 'J': [None, None]}], 1.0, 0.02) is None


def test_best_j_curve_is_the_minimum_over_every_initialisation_and_every_iterate_so_far():
    """The running minimum against its definition, on random curves of different lengths with undefined iterates;
    steps_within is the first S whose kept J is within the tolerance."""
    rng = np.random.default_rng(3)
    curves = [{'r': 1.0, 'J': [None if rng.random() < 0.2 else float(x) for x in rng.uniform(1, 10, length)]}
              for length in (5, 9, 9, 2)]
    for s in range(12):
        values = [j for curve in curves for j in curve['J'][:s + 1] if j is not None]
        assert experiment.best_j_within(curves, 1.0, s) == min(values, default=np.inf)
    final = experiment.best_j_within(curves, 1.0, 8)
    needed = experiment.steps_within(curves, 1.0, 0.1)
    assert experiment.best_j_within(curves, 1.0, needed) <= 1.1 * final
    assert needed == 0 or experiment.best_j_within(curves, 1.0, needed - 1) > 1.1 * final
    assert experiment.best_j_within(curves, 2.0, 3) == np.inf and experiment.steps_within(curves, 2.0, 0.1) is None


def test_lqg_stabilises_the_chain_and_is_uncertified_in_the_table(quick_run):
    out, rows = quick_run
    row = by(rows, 'lqg_output_feedback', 1.0)
    assert row['certified'] is None and row['q_final_ratio'] < 1e-3
    assert row['observer_spectral_radius'] < row['spectral_radius'] < 1.0
    assert row['final_estimate_error'] < 1e-6
    assert '| lqg_output_feedback | q | no (uncertified) |' in (out / 'results.md').read_text()


@pytest.fixture(scope='module')
def arm_run(tmp_path_factory):
    """The experiment on the 3-link MJCF arm under gravity, as short as it gets (one r, 2 gradient steps, 0.2 s)."""
    out = tmp_path_factory.mktemp('experiment_arm')
    assert cli.main(['experiment', 'plant', '--plant', str(ARM_FILE), '--out', str(out), '--quick', '--quiet',
                     '--r', *map(str, ARM_R), '--steps', '2', '--horizon', '100', '--open-loop-iterations', '20']) == 0
    return out, json.loads((out / 'results.json').read_text())


def test_experiment_on_the_arm_has_every_row_and_certifies_every_certified_kind(arm_run):
    out, rows = arm_run
    arm = load_plant(ARM_FILE)
    for r in ARM_R:
        for name in NAMES:
            row = by(rows, name, r)
            assert np.isfinite(row['J']) and row['J'] > 0, name
            assert (row['params_file'] is not None) == (name in experiment.TRAINED_KINDS)
        assert by(rows, 'open_loop_optimum', r)['J'] <= by(rows, 'lqr_full_state', r)['J']
        assert by(rows, 'lqr_full_state', r)['J'] < by(rows, 'zero', r)['J']
        assert by(rows, 'lqg_output_feedback', r)['certified'] is None
        for name in experiment.CERTIFIED_KINDS:
            row = by(rows, name, r)
            assert row['certified'] is True and row['certificate_margin'] > 0, name
            params, metadata = controller_file.load_controller(out / row['params_file'], plant=arm)
            assert metadata['certificate'].holds
            # the file's controller, from r times the plant file's initial state, gives the row's J
            q0, v0 = r * np.array(arm.initial_positions), r * np.array(arm.initial_velocities)
            traj = closed_loop.rollout_jit(params, plant_arrays(arm), q0, v0, n_steps=100)
            assert float(objective.cost(traj)) == pytest.approx(row['J'], rel=1e-12)
            if name in ('ninode', 'linear_ni'):
                assert params.config.m >= arm.n
    text = (out / 'results.md').read_text()
    assert text.startswith(f'# NINODE experiment on {ARM_FILE} (n = 3, h = 2 ms, 100 steps')
    assert 'q0 = r (1.2, -0.8, 0.6)' in text and '| lqg_output_feedback | q | no (uncertified) |' in text
    assert (out / 'cost_vs_r.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert (out / 'trajectories.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_experiment_refuses_bad_plants_with_one_line_and_exit_2(tmp_path, capsys):
    assert cli.main(['experiment', 'plant', '--out', str(tmp_path / 'a')]) == 2
    assert '`plant` needs --plant FILE' in capsys.readouterr().err
    resting = tmp_path / 'resting_arm.yaml'
    resting.write_text(f'plant:\n  ros__parameters:\n    model:\n      mjcf: {PARAMS / "arm_3link.xml"}\n')
    assert cli.main(['experiment', 'plant', '--plant', str(resting), '--out', str(tmp_path / 'b'), '--quiet']) == 2
    err = capsys.readouterr().err
    assert 'initial_positions are all zero' in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / 'b').exists()


def test_a_loop_that_diverges_from_one_r_is_a_row_of_the_table_not_a_crash(tmp_path):
    """From 8x the arm's initial swing the plant's Euler step diverges at h = 2 ms, uncontrolled and under a (barely
    trained) certified linear NI alike: the run still ends, its row says J = inf, and the controller file is written
    with a line saying it diverged (a controller file holds only finite numbers)."""
    import dataclasses
    plan = dataclasses.replace(experiment.QUICK_PLAN, r_values=(8.0,), trajectory_r=8.0, kinds=('linear_ni',),
                               train_overrides=(('linear_ni', (('steps', 1), ('warmup_steps', 1))),),
                               open_loop_iterations=2, horizon=500)
    rows = experiment.run_experiment(plan, tmp_path, load_plant(ARM_FILE), progress=False, log=lambda *a: None,
                                     plant_name=str(ARM_FILE))
    assert not np.isfinite(by(rows, 'zero', 8.0)['J'])
    row = by(rows, 'linear_ni', 8.0)
    assert row['J'] == np.inf and row['certified'] is True
    _, metadata = controller_file.load_controller(tmp_path / row['params_file'], plant=load_plant(ARM_FILE))
    extra = metadata['extra']
    assert extra['evaluation'].startswith('diverged: J = inf') and 'J' not in extra
    assert '| 8 |' in (tmp_path / 'results.md').read_text()


def test_splitting_a_population_into_tasks_does_not_change_what_a_member_learns(tmp_path):
    """The engine may train a kind's population as several tasks (Plan.split, `--workers N`): members are
    independent, so over a few steps every row is the one-population run's (J within 1e-9). (Over the full 500 steps
    the float rounding of a different population size grows: a full run differed by up to 20 % in one row's J,
    docs/performance.md "Sweeps"; that is why the default is one task per kind.)"""
    import dataclasses
    plan = dataclasses.replace(experiment.QUICK_PLAN, kinds=('linear_ni',), inits=((0, None), (1, None)),
                               train_overrides=(('linear_ni', (('steps', 4), ('warmup_steps', 1))),),
                               open_loop_iterations=5, horizon=300)
    quiet = dict(progress=False, log=lambda *a: None)
    whole = experiment.run_experiment(plan, tmp_path / 'whole', **quiet)
    seen = []

    def in_tasks(tasks):
        seen.append(len(tasks))
        return experiment.run_in_process(tasks)

    split = experiment.run_experiment(dataclasses.replace(plan, split=3), tmp_path / 'split', map_tasks=in_tasks,
                                      **quiet)
    assert seen == [3]
    assert [(row['controller'], row['r']) for row in split] == [(row['controller'], row['r']) for row in whole]
    for a, b in zip(split, whole):
        assert a['J'] == pytest.approx(b['J'], rel=1e-9), a
        if 'all_inits_J' in b:                        # the trained rows: every initialisation's J
            assert a['all_inits_J'] == pytest.approx(b['all_inits_J'], rel=1e-9), a
