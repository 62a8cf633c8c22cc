"""The stiffness-scaled NINODE (docs/model.md §5): C2 = K_c^{1/2} C_bar2, certified by mu_hi < sqrt(eta_S) gamma with
eta_S = lambda_min(K_c^{-1/2} K K_c^{-1/2}). Pins the constant, the output map, the certificate (it needs the plant's
stiffness matrix), positive definite W and a Hurwitz closed loop for random weights, the parameter file (design and
plant stiffness recorded, stored eta_S re-checked), and that paper-version files are unchanged."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.files import controller_file
from ninode_ros.model import certified_loop, controllers, ninode
from ninode_ros.model.certificate import CertificateError, certificate, check_certificate, checked_constant
from ninode_ros.training import engine
from plant_sim.chain import load_chain, save_chain
from plant_sim.dynamics import plant_arrays, plant_eta, plant_stiffness, potential_energy

from support import ARRAYS, CHAIN, ETA, PARAMS, PLANT, SMALL, TRAINED_NINODE, randomized

K = plant_stiffness(CHAIN)
SCALED = {**SMALL, 'design_stiffness': 'plant'}


def sqrtm(matrix):
    values, vectors = np.linalg.eigh(matrix)
    return (vectors * np.sqrt(values)) @ vectors.T


def scaled_ninode(seed=0, scale=0.0, **config):
    base = controllers.init_controller('ninode', {'n': 3, **SCALED, **config}, seed, ETA, K)
    weights = randomized(base.weights, seed, scale) if scale else base.weights
    return controllers.ControllerParams('ninode', base.config, weights)


def test_plant_stiffness_bounds_the_chain_energy():
    """V(q) >= q^T K q / 2 and q^T grad V(q) >= q^T K q at random q (hardening springs), eta = lambda_min(K)."""
    q = np.random.default_rng(0).standard_normal((500, 3)) * 2.0
    v = np.asarray(jax.vmap(lambda x: potential_energy(ARRAYS.k_linear, ARRAYS.k_cubic, x))(jnp.asarray(q)))
    grad = np.asarray(jax.vmap(jax.grad(lambda x: potential_energy(ARRAYS.k_linear, ARRAYS.k_cubic, x)))(q))
    quadratic = np.einsum('bi,ij,bj->b', q, K, q)
    assert np.all(v >= 0.5 * quadratic * (1 - 1e-12)) and np.all(np.sum(q * grad, axis=1) >= quadratic * (1 - 1e-12))
    assert np.linalg.eigvalsh(K)[0] == pytest.approx(ETA, rel=1e-14)


def test_scaled_plant_constant():
    assert ninode.scaled_plant_constant(K.ravel(), K) == pytest.approx(1.0, rel=1e-12)
    assert ninode.scaled_plant_constant(np.eye(3).ravel(), K) == pytest.approx(ETA, rel=1e-12)
    assert ninode.scaled_plant_constant((2.0 * K).ravel(), K) == pytest.approx(0.5, rel=1e-12)
    design = np.diag([30.0, 20.0, 10.0])
    eta_s = ninode.scaled_plant_constant(design.ravel(), K)
    # the largest c with K - c K_c >= 0
    assert np.linalg.eigvalsh(K - eta_s * design)[0] == pytest.approx(0.0, abs=1e-9)
    assert np.linalg.eigvalsh(K - 1.01 * eta_s * design)[0] < 0


def test_output_is_the_stiffness_root_times_the_paper_output():
    scaled = scaled_ninode(3, 0.4)
    assert scaled.config.eta_design == pytest.approx(1.0, rel=1e-12)
    assert np.allclose(np.asarray(scaled.config.design_stiffness).reshape(3, 3), K, rtol=0, atol=0)
    paper_config = controllers.make_config('ninode', {'n': 3, **SMALL}, eta=scaled.config.eta_design)
    paper = controllers.ControllerParams('ninode', paper_config, scaled.weights)
    x2 = jnp.asarray(np.random.default_rng(1).standard_normal((20, 6)))
    y_scaled = np.asarray(jax.vmap(lambda x: controllers.output(scaled, x))(x2))
    y_paper = np.asarray(jax.vmap(lambda x: controllers.output(paper, x))(x2))
    np.testing.assert_allclose(y_scaled, y_paper @ sqrtm(K).T, rtol=1e-12, atol=1e-13)
    assert np.all(np.asarray(controllers.output(scaled, jnp.zeros(6))) == 0.0)


def test_certificate_needs_the_plant_stiffness_and_holds_for_any_weights():
    for seed in range(3):
        params = scaled_ninode(seed, 2.0)
        cert = certificate(params, ETA, K)
        assert cert.holds and cert.constant == 'eta_S' and cert.eta == pytest.approx(1.0, rel=1e-12)
        assert cert.margin == pytest.approx(1 - params.config.rho, abs=1e-12)
        assert cert.mu_hi == pytest.approx(params.config.rho * cert.gamma, rel=1e-12)
    with pytest.raises(CertificateError, match="stiffness matrix, not a scalar eta"):
        certificate(params, ETA)
    # against a plant with half the stiffness eta_S = 0.5 < rho^2 = 0.81: refused, naming eta_S
    with pytest.raises(CertificateError, match=r'mu_hi >= sqrt\(eta_S\) gamma; ninode: eta_S = 0.5,'):
        check_certificate(params, ETA / 2, K / 2)
    # the bound is sharp at eta_S = rho^2
    assert certificate(params, ETA, 0.81 * 1.0001 * K).holds and not certificate(params, ETA, 0.81 * 0.9999 * K).holds
    # the paper's version ignores the stiffness matrix
    paper = controllers.init_controller('ninode', {'n': 3, **SMALL}, 0, ETA)
    assert checked_constant(paper, ETA, K / 100) == ETA


@jax.jit
def hessian_and_w(params, q, x2):
    def w(q, x2):
        return (potential_energy(ARRAYS.k_linear, ARRAYS.k_cubic, q) + controllers.storage(params, x2)
                - q @ controllers.output(params, x2))
    hessian = jax.hessian(lambda s: w(s[:3], s[3:]))(jnp.zeros(9))
    return hessian, jax.vmap(w)(q, x2)


def test_w_is_positive_definite_with_the_scaled_bound():
    """W(q, x2) - kinetic >= 1/2 eta_S |q~|^2 + 1/2 gamma^2 |x2|^2 - mu_hi |q~| |x2| > 0 with q~ = K^{1/2} q."""
    root = sqrtm(K)
    for seed in range(3):
        params = scaled_ninode(20 + seed, 0.5)
        cert = certificate(params, ETA, K)
        rng = np.random.default_rng(seed)
        q, x2 = 3.0 * rng.standard_normal((300, 3)), 3.0 * rng.standard_normal((300, 6))
        hessian, w = (np.asarray(a) for a in hessian_and_w(controllers.prepare(params), jnp.asarray(q),
                                                            jnp.asarray(x2)))
        assert np.linalg.eigvalsh(hessian)[0] > 0
        nq, nx = np.linalg.norm(q @ root, axis=1), np.linalg.norm(x2, axis=1)
        bound = 0.5 * cert.eta * nq ** 2 + 0.5 * cert.gamma ** 2 * nx ** 2 - cert.mu_hi * nq * nx
        assert np.all(bound > 0) and np.all(w >= bound * (1 - 1e-9))


def test_closed_loop_jacobian_at_origin_is_hurwitz_for_random_weights():
    base = scaled_ninode(0, 0.0, widths=(16, 16), jr_hidden=(32, 32))
    jacobian = jax.jit(lambda w: certified_loop.origin_jacobian(controllers.ControllerParams('ninode', base.config, w),
                                                                ARRAYS))
    largest = [np.linalg.eigvals(np.asarray(jacobian(randomized(base.weights, seed, 0.5)))).real.max()
               for seed in range(20)]
    assert max(largest) < 0, largest


@pytest.mark.slow
def test_training_keeps_the_certificate():
    params = scaled_ninode(1)
    config = engine.TrainConfig.from_dict({'steps': 3, 'warmup_steps': 1, 'learning_rate': 0.1, 'horizon': 300})
    trained, history = engine.train(params, ARRAYS, np.array([engine.paper_direction(3)]), config, progress=False)
    assert history['best_step'] >= 0
    engine.check_certificates([trained], ARRAYS)
    assert certificate(trained, ETA, K).margin == pytest.approx(1 - params.config.rho, abs=1e-12)


def test_parameter_file_records_both_stiffness_matrices(tmp_path):
    params = scaled_ninode(2, 0.3)
    path = tmp_path / 'scaled.yaml'
    controller_file.save_controller(path, params, plant=CHAIN)
    section = controller_file.controller_document(params, CHAIN)['ninode_controller']['ros__parameters']['controller']
    assert section['config']['design_stiffness'] == [float(v) for v in K.ravel()]
    assert section['plant']['stiffness'] == [float(v) for v in K.ravel()]
    assert section['certificate']['eta'] == pytest.approx(1.0, rel=1e-12)
    loaded, metadata = controller_file.load_controller(path, plant=CHAIN)
    assert loaded.config == params.config and metadata['certificate'] == certificate(params, ETA, K)
    np.testing.assert_array_equal(metadata['plant_stiffness'], K)
    _, without_plant = controller_file.load_controller(path)
    assert without_plant['certificate'] == metadata['certificate']
    # a softer plant: refused on load
    soft = dataclasses.replace(CHAIN, k_linear=(5.0, 3.0, 6.0))
    with pytest.raises(controller_file.ControllerFileError, match='eta_S'):
        controller_file.load_controller(path, plant=soft)
    # a design stiffness that is not symmetric positive definite is refused, naming the field
    text = path.read_text()
    bad = tmp_path / 'bad.yaml'
    bad.write_text(text.replace('design_stiffness: [25.0, -10.0', 'design_stiffness: [25.0, -11.0', 1))
    with pytest.raises(controller_file.ControllerFileError, match='ninode config: design_stiffness: not symmetric'):
        controller_file.load_controller(bad)
    bad.write_text(text.replace("\n        stiffness: [25.0", "\n        stiffness: [-25.0", 1))
    assert bad.read_text() != text
    with pytest.raises(controller_file.ControllerFileError, match='controller.plant.stiffness: not positive definite'):
        controller_file.load_controller(bad)
    # a recorded plant of another size than the controller is refused before its stiffness is used
    bad.write_text(text.replace("\n        'n': 3\n        stiffness:", "\n        'n': 2\n        stiffness:", 1))
    assert bad.read_text() != text
    with pytest.raises(controller_file.ControllerFileError,
                       match=r'controller.plant.n = 2 but controller.config.n = 3'):
        controller_file.load_controller(bad)


def test_paper_version_files_do_not_carry_the_field(tmp_path):
    """The paper's version writes no design_stiffness (ROS files cannot hold empty arrays): files written before the
    variant existed keep their hash, and the committed trained file still loads."""
    paper = controllers.init_controller('ninode', {'n': 3, **SMALL}, 0, ETA)
    assert 'design_stiffness' not in controllers.config_dict(paper.config)
    loaded, metadata = controller_file.load_controller(TRAINED_NINODE, plant=CHAIN)
    assert not loaded.config.stiffness_scaled and metadata['certificate'].constant == 'eta'


def test_init_and_certify_commands(tmp_path, capsys):
    plant = tmp_path / 'plant.yaml'
    save_chain(CHAIN, plant)
    out = tmp_path / 'scaled.yaml'
    assert main(['init', '--plant', str(plant), '--out', str(out), '--stiffness-scaled']) == 0
    assert 'eta_S = 1.000000' in capsys.readouterr().out
    assert main(['certify', str(out), '--plant', str(plant)]) == 0
    printed = capsys.readouterr().out
    assert 'eta_S  = 1.000000' in printed and 'margin = 0.100000' in printed and 'sqrt(eta_S)' in printed
    assert main(['init', '--plant', str(plant), '--out', str(out), '--kind', 'ppf', '--stiffness-scaled']) == 2
    assert math.isclose(controller_file.load_controller(out)[1]['certificate'].eta, 1.0, rel_tol=1e-12)


@pytest.mark.slow
def test_train_command_with_stiffness_scaled(tmp_path, capsys):
    plant = tmp_path / 'plant.yaml'
    save_chain(CHAIN, plant)
    out = tmp_path / 'trained.yaml'
    argv = ['train', '--plant', str(plant), '--kind', 'ninode', '--r', '0.5', '--steps', '2', '--horizon', '200',
            '--quiet', '--stiffness-scaled', '--out', str(out)]
    config = tmp_path / 'config.yaml'
    config.write_text('controller: {widths: [8], jr_hidden: [8]}\n')
    assert main(argv + ['--config', str(config)]) == 0
    assert 'eta_S = 1' in capsys.readouterr().out
    params, metadata = controller_file.load_controller(out, plant=CHAIN)
    assert params.config.stiffness_scaled and metadata['certificate'].holds
    assert main(['train', '--plant', str(plant), '--kind', 'ppf', '--stiffness-scaled', '--out', str(out)]) == 2


def test_committed_scaled_controller_is_certified_and_reproduces_its_cost():
    """params/ninode_scaled_3mass_r1.yaml (the r = 1 NINODE of results/paper_stiffness_scaled): certified against the
    plant file, and its 10 s closed loop gives the J recorded at engine."""
    chain = load_chain(PLANT)
    params, metadata = controller_file.load_controller(PARAMS / 'ninode_scaled_3mass_r1.yaml', plant=chain)
    assert params.config.stiffness_scaled and metadata['certificate'].holds
    assert metadata['certificate'].constant == 'eta_S' and metadata['certificate'].margin == pytest.approx(0.1)
    j, ratio, _ = engine.evaluate(params, plant_arrays(chain), engine.paper_direction(3), None,
                                    engine.TrainConfig())
    assert j == pytest.approx(metadata['extra']['J'], rel=1e-9) and ratio < 1e-3


def test_offline_retarget_keeps_the_design_stiffness_and_certifies_on_the_identified_plant():
    """`ninode train --from-mcap` re-targets the design constant: for the stiffness-scaled NINODE, eta_design becomes
    eta_S of the identified stiffness against the (unchanged) design stiffness, so the margin is 1 - rho there."""
    from ninode_ros.training.offline import retarget
    params = scaled_ninode(4, 0.3)
    identified = dataclasses.replace(CHAIN, k_linear=(12.0, 11.0, 19.0))
    eta_id, k_id = plant_eta(identified), plant_stiffness(identified)
    moved = retarget(params, eta_id, k_id)
    assert moved.config.design_stiffness == params.config.design_stiffness
    assert moved.config.eta_design == pytest.approx(ninode.scaled_plant_constant(K.ravel(), k_id), rel=1e-12)
    cert = certificate(moved, eta_id, k_id)
    assert cert.holds and cert.margin == pytest.approx(1 - params.config.rho, abs=1e-12)
    with pytest.raises(CertificateError, match='stiffness matrix'):
        retarget(params, eta_id)


def test_init_makes_the_stiffness_scaled_ninode_by_default_and_the_papers_on_request(tmp_path, capsys):
    plant = tmp_path / 'plant.yaml'
    save_chain(CHAIN, plant)
    default, paper = tmp_path / 'default.yaml', tmp_path / 'paper.yaml'
    assert main(['init', '--plant', str(plant), '--out', str(default)]) == 0
    assert main(['init', '--plant', str(plant), '--out', str(paper), '--paper-variant']) == 0
    assert controller_file.load_controller(default, plant=CHAIN)[0].config.stiffness_scaled
    assert not controller_file.load_controller(paper, plant=CHAIN)[0].config.stiffness_scaled
    capsys.readouterr()
    assert main(['init', '--plant', str(plant), '--out', str(paper), '--kind', 'ppf', '--paper-variant']) == 2
    assert '--paper-variant is for --kind ninode, not ppf' in capsys.readouterr().err
