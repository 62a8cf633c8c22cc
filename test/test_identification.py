"""Identification of the chain from recorded (q, v, u): exact on MuJoCo Euler data, clear errors on unusable data."""
import dataclasses

import numpy as np
import pytest

from ninode_ros.training.identification import (
    IdentificationError,
    format_identification,
    identify_chain,
    regression_matrix,
)
from plant_sim.chain import load_chain, paper_chain
from plant_sim.dynamics import plant_arrays, plant_eta, plant_step
from plant_sim.mujoco_plant import MujocoPlant

from support import PARAMS, record_session


def perturbed_chain(seed, spread=0.3, damping=(0.0, 0.0, 0.0)):
    """The paper chain with every mass and spring constant scaled by a factor in [1 - spread, 1 + spread]."""
    base = paper_chain(1.0)
    rng = np.random.default_rng(seed)

    def scale(values):
        return tuple(float(x) * (1.0 + rng.uniform(-spread, spread)) for x in values)

    return dataclasses.replace(base, masses=scale(base.masses), k_linear=scale(base.k_linear),
                               k_cubic=scale(base.k_cubic), damping=tuple(damping))


def excited_trajectory(chain, n_steps=1500, seed=0):
    """MuJoCo C run of the chain under a feedback-plus-noise force: states (N+1, n) and the forces (N, n)."""
    plant = MujocoPlant(chain)
    rng = np.random.default_rng(seed)
    q, v, u = [plant.q], [plant.v], []
    for _ in range(n_steps):
        force = -2.0 * plant.q + rng.normal(0.0, 1.0, chain.n)
        plant.step(force)
        q.append(plant.q)
        v.append(plant.v)
        u.append(force)
    return np.array(q), np.array(v), np.array(u)


@pytest.mark.parametrize('seed', [1, 2])
def test_recovers_a_perturbed_chain_from_mujoco_data_to_round_off(seed):
    true = perturbed_chain(seed, damping=(0.01, 0.0, 0.03))
    q, v, u = excited_trajectory(true, seed=seed)
    result = identify_chain(q, v, u, true.timestep, reference=true)
    assert result.max_relative_error() < 1e-8, format_identification(result, true)
    assert result.residual_rms < 1e-9
    assert result.n_transitions == len(u)
    assert result.chain.initial_positions == tuple(q[0])
    # against the nominal plant the differences are the perturbation (up to 30 %)
    against_nominal = identify_chain(q, v, u, true.timestep, reference=paper_chain(1.0))
    assert 0.05 < against_nominal.max_relative_error(['masses', 'k_linear', 'k_cubic']) <= 0.3 + 1e-9


def test_regression_matrix_is_the_euler_step():
    """A @ theta reproduces the applied forces for the true theta (the model is the plant step itself)."""
    true = perturbed_chain(3, damping=(0.02, 0.01, 0.0))
    ca = plant_arrays(true)
    rng = np.random.default_rng(3)
    q, v = np.array(true.initial_positions), np.zeros(3)
    qs, vs, us = [q], [v], []
    for _ in range(50):
        u = rng.normal(0.0, 2.0, 3)
        q, v = plant_step(ca, q, v, u)
        qs.append(q), vs.append(v), us.append(u)
    a = regression_matrix(np.array(qs), np.array(vs), true.timestep, with_damping=True)
    theta = np.concatenate([true.masses, true.k_linear, true.k_cubic, true.damping])
    np.testing.assert_allclose(a @ theta, np.array(us).reshape(-1), atol=1e-9)


def test_fixed_damping_and_masked_transitions():
    true = perturbed_chain(4)
    q, v, u = excited_trajectory(true, n_steps=600, seed=4)
    # corrupt one transition (as a dropped sample would) and mask it out
    q_bad = q.copy()
    q_bad[300] += 0.1
    with pytest.raises(IdentificationError, match='not consecutive plant steps'):
        identify_chain(q_bad, v, u, true.timestep)
    mask = np.ones(len(u), bool)
    mask[299:301] = False
    result = identify_chain(q_bad, v, u, true.timestep, with_damping=False, reference=true,
                            valid_transitions=mask)
    assert result.max_relative_error() < 1e-8
    assert result.chain.damping == (0.0, 0.0, 0.0)
    assert 'fixed, not fitted' in format_identification(result, true)


def test_unusable_data_is_refused_with_the_reason():
    chain = paper_chain(1.0)
    q, v, u = excited_trajectory(chain, n_steps=200)
    with pytest.raises(IdentificationError, match='forces: expected shape'):
        identify_chain(q, v, u[:-1], chain.timestep)
    with pytest.raises(IdentificationError, match='wrong timestep'):
        identify_chain(q, v, u, 2 * chain.timestep)
    with pytest.raises(IdentificationError, match='all zero'):
        identify_chain(q, v, np.zeros_like(u), chain.timestep)
    # a chain held at rest (no motion, no stretch) under a force: nothing identifies masses or stiffness
    at_rest = np.zeros((51, 3))
    with pytest.raises(IdentificationError, match='never excite'):
        identify_chain(at_rest, at_rest, np.tile([1.0, 0.0, 0.0], (50, 1)), chain.timestep)


# ------------------------------------------------------------------------------------------------ recorded sessions
PERTURBATION = {'masses': (1.25, 0.8, 1.1), 'k_linear': (0.75, 1.3, 0.9), 'k_cubic': (1.2, 0.7, 1.28)}


@pytest.fixture(scope='module', params=['perturbed', 'family_member'])
def perturbed_session(request, tmp_path_factory):
    """A 2 s lockstep session (`ninode session`) of a linear NI controller on a plant that is not the paper's:
    'perturbed', masses and springs (cubic ones too) off by up to 30 %; 'family_member', a member drawn from the
    committed family file params/family_3mass.yaml (masses x [0.5, 2], springs x [1, 2]), saved as a plant file."""
    from ninode_ros import cli
    from plant_sim.chain import save_chain
    from plant_sim.family import load_family, sample_members

    folder = tmp_path_factory.mktemp('identification')
    base = paper_chain(1.0)
    if request.param == 'perturbed':
        plant = dataclasses.replace(base, **{name: tuple(x * f for x, f in zip(getattr(base, name), factors))
                                             for name, factors in PERTURBATION.items()})
    else:
        plant = sample_members(load_family(PARAMS / 'family_3mass.yaml'), 1, seed=(0, 2026))[0]
    plant_file = folder / 'plant_perturbed.yaml'
    save_chain(plant, plant_file)
    controller = folder / 'linear_ni.yaml'
    assert cli.main(['init', '--plant', str(plant_file), '--out', str(controller), '--kind', 'linear_ni']) == 0
    session = record_session(folder, 'perturbed', controller, 'lockstep', 2.0, plant=plant_file)
    return {'folder': folder, 'plant': plant, 'plant_file': plant_file, 'controller': controller, 'session': session}


def test_identifies_the_recorded_plant_within_2_percent(perturbed_session):
    from ninode_ros.sessions.reader import read_session
    from ninode_ros.sessions.record import session_record
    from ninode_ros.training.identification import identify_sessions

    record = session_record(read_session(perturbed_session['session']))
    assert record.chain == perturbed_session['plant']          # the session recorded the plant it ran
    result = identify_sessions([record])
    assert result.n_transitions == 1000
    assert result.max_relative_error() < 0.02, format_identification(result, record.chain)
    assert result.max_relative_error() < 1e-9                  # in fact exact: the model is MuJoCo's step
    base = paper_chain(1.0)
    off_nominal = max(abs(x / b - 1.0) for name in ('masses', 'k_linear', 'k_cubic')
                      for x, b in zip(getattr(perturbed_session['plant'], name), getattr(base, name)))
    assert off_nominal > 0.05                                  # the plant is not the nominal one
    nominal = identify_sessions([record], reference=base)
    assert nominal.max_relative_error(['masses', 'k_linear', 'k_cubic']) == pytest.approx(off_nominal, rel=1e-6)


def test_fine_tuning_on_the_identified_plant_lowers_the_cost(perturbed_session, capsys):
    from ninode_ros.files.controller_file import load_controller
    from ninode_ros.training import engine
    from ninode_ros.training.offline import run_from_mcap

    # the training settings as `ninode train --steps 5 --horizon 1000 ...` passes them: over the kind's defaults
    overrides = {'steps': 5, 'horizon': 1000, 'warmup_steps': 0, 'learning_rate': 2e-2}
    out = perturbed_session['folder'] / 'fine_tuned.yaml'
    plant_out = perturbed_session['folder'] / 'identified_plant.yaml'
    assert run_from_mcap([perturbed_session['session']], out, plant_out=plant_out, progress=False,
                         train_overrides=overrides) == 0
    printed = capsys.readouterr().out
    assert 'largest relative error against the recorded plant description' in printed

    identified = load_chain(plant_out)
    tuned, meta = load_controller(out, plant=identified)
    assert meta['certificate'].holds
    assert meta['certificate'].eta == pytest.approx(plant_eta(identified), rel=1e-12)
    assert meta['plant_eta'] == pytest.approx(plant_eta(perturbed_session['plant']), rel=1e-9)
    assert meta['extra']['identified_from'] == [str(perturbed_session['session'])]
    assert meta['extra']['cost_after'] < meta['extra']['cost_before']
    assert meta['extra']['train_steps'] == 5

    config = engine.TrainConfig(horizon=1000)

    # on the true plant (the one the session ran on), from the recorded initial state, over the session's length
    original, _ = load_controller(perturbed_session['controller'])
    true_plant = plant_arrays(perturbed_session['plant'])
    q0 = np.array(perturbed_session['plant'].initial_positions)
    j_before, _, _ = engine.evaluate(original, true_plant, q0, config=config)
    j_after, _, _ = engine.evaluate(tuned, true_plant, q0, config=config)
    assert j_after < j_before


def test_from_mcap_options_and_unusable_recordings(tmp_path, capsys):
    import argparse
    from pathlib import Path

    from ninode_ros.training.offline import add_from_mcap_arguments, run_from_mcap

    parser = argparse.ArgumentParser()
    add_from_mcap_arguments(parser)
    args = parser.parse_args(['--from-mcap', 'a.mcap', 'b.mcap', '--fixed-damping'])
    assert args.from_mcap == [Path('a.mcap'), Path('b.mcap')] and args.fixed_damping and args.identified_plant is None
    not_a_session = tmp_path / 'notes.mcap'
    not_a_session.write_text('not a recording')
    assert run_from_mcap([not_a_session], tmp_path / 'out.yaml', train_overrides={'steps': 1}) == 2
    assert 'not an MCAP file' in capsys.readouterr().err
    assert not (tmp_path / 'out.yaml').exists()
