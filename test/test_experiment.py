"""`ninode experiment paper --quick`: every row, the claims it must support, and its files."""
import json

import numpy as np
import pytest

from ninode_ros import cli
from ninode_ros.files import controller_file
from ninode_ros.model import objective
from ninode_ros.model.certificate import check_certificate
from ninode_ros.training import closed_loop, experiment
from plant_sim.dynamics import plant_arrays, plant_eta

from support import CHAIN

pytestmark = pytest.mark.slow      # the quick experiment trains every controller: ~60 s
NAMES = ('ninode', 'linear_ni', 'ppf', 'lstm', 'lqr_full_state', 'open_loop_optimum', 'zero')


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
        for name in ('ninode', 'linear_ni', 'ppf', 'lqr_full_state'):
            assert by(rows, name, r)['J'] < by(rows, 'zero', r)['J'], name


def test_outputs_are_written(quick_run):
    out, rows = quick_run
    text = (out / 'results.md').read_text()
    assert '| r | ninode | linear_ni | ppf | lstm | lqr_full_state | open_loop_optimum | zero |' in text
    assert f'{by(rows, "ninode", 1.0)["J"]:.5g}' in text
    for figure in ('trajectories.png', 'cost_vs_r.png'):
        data = (out / figure).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 20_000
