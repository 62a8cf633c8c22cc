"""The certificate (docs/model.md §4, §3.9, §6.2, §6.3): computed from the configuration and weights, checked against
the
plant's eta, refused with the numbers named."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from ninode_ros.model import controllers, linear_ni
from ninode_ros.model.certificate import Certificate, CertificateError, certificate, check_certificate
from plant_sim.dynamics import stiffness_matrix

from support import CHAIN, ETA, SMALL, randomized, with_weight


def test_eta_of_the_paper_plant():
    assert ETA == pytest.approx(2.579040, abs=1e-6)
    assert ETA == pytest.approx(np.linalg.eigvalsh(stiffness_matrix(CHAIN.k_linear))[0], rel=1e-14)


@pytest.mark.parametrize('rho', [0.5, 0.9, 0.99])
def test_ninode_margin_is_one_minus_rho_for_any_weights(rho):
    base = controllers.init_controller('ninode', {'n': 3, 'rho': rho, **SMALL}, 0, ETA)
    for seed in range(3):
        params = controllers.ControllerParams('ninode', base.config, randomized(base.weights, seed, 2.0))
        cert = certificate(params, ETA)
        assert isinstance(cert, Certificate) and cert.kind == 'ninode' and cert.holds
        assert cert.margin == pytest.approx(1 - rho, abs=1e-12)
        scale = math.exp(float(params.weights['log_scale']))
        assert cert.gamma == pytest.approx(scale * base.config.gamma0, rel=1e-12)
        assert cert.mu_hi == pytest.approx(scale * rho * math.sqrt(ETA) * base.config.gamma0, rel=1e-12)
        assert cert.margin == pytest.approx(1 - cert.mu_hi / (math.sqrt(cert.eta) * cert.gamma), abs=1e-15)


def test_ninode_designed_for_a_stiffer_plant_fails_on_a_softer_one():
    params = controllers.init_controller('ninode', {'n': 3, **SMALL}, 0, 2.0 * ETA)
    assert certificate(params, 2.0 * ETA).holds
    soft = certificate(params, ETA)
    assert not soft.holds and soft.margin == pytest.approx(1 - 0.9 * math.sqrt(2.0), abs=1e-12)
    with pytest.raises(CertificateError) as error:
        check_certificate(params, ETA)
    for text in ('eta = 2.57904', f'gamma = {soft.gamma:.6g}', f'mu_hi = {soft.mu_hi:.6g}', 'margin = -0.27'):
        assert text in str(error.value)
    # the bound is sharp at eta = rho^2 eta_design
    assert certificate(params, 0.81 * 2.0 * ETA * 1.0001).holds
    assert not certificate(params, 0.81 * 2.0 * ETA * 0.9999).holds


def test_linear_ni_margin_is_the_dc_gain_test():
    base = controllers.init_controller('linear_ni', {'n': 3}, 0, ETA)
    for seed in range(4):
        params = controllers.ControllerParams('linear_ni', base.config, randomized(base.weights, seed, 3.0))
        cert = certificate(params, ETA)
        gain = linear_ni.dc_gain(linear_ni.system(params.config, params.weights))
        assert cert.gamma == 1.0
        assert cert.margin == pytest.approx(1 - math.sqrt(np.linalg.eigvalsh(gain)[-1] / ETA), abs=1e-12)
        assert cert.holds and cert.margin >= 0.1 - 1e-12


def test_ppf_margin_is_the_gain_test():
    params = controllers.init_controller('ppf', {'n': 3, 'gain_init': 0.5}, 0, ETA)
    cert = certificate(params, ETA)
    assert cert.mu_hi == pytest.approx(math.sqrt(0.45 * ETA), rel=1e-12)
    assert cert.margin == pytest.approx(1 - math.sqrt(0.45), abs=1e-12) and cert.holds


def test_lstm_has_no_certificate():
    params = controllers.init_controller('lstm', {'n': 3}, 0, None)
    assert certificate(params, ETA) is None
    with pytest.raises(CertificateError, match='no stability certificate'):
        check_certificate(params, ETA)


def test_non_finite_weights_void_the_certificate():
    params = controllers.init_controller('ninode', {'n': 3, **SMALL}, 0, ETA)
    weights = dict(params.weights, jr=dict(params.weights['jr'], layer_0=dict(
        params.weights['jr']['layer_0'], bias=params.weights['jr']['layer_0']['bias'].at[2].set(jnp.nan))))
    broken = controllers.ControllerParams('ninode', params.config, weights)
    assert not certificate(broken, ETA).holds
    with pytest.raises(CertificateError, match=r"\['jr'\]\['layer_0'\]\['bias'\] is not finite"):
        check_certificate(broken, ETA)


@pytest.mark.parametrize('path, value', [(('c', 'monlip_0', 'bias'), 1e300), (('log_scale',), 700.0),
                                         (('g', 'orthogonal_0', 'weight'), -2e4), (('log_scale',), -31.0)])
def test_finite_but_absurd_weights_void_the_certificate(path, value):
    """The bounds computed from such weights still satisfy the inequality, but in doubles the network does not compute
    the controller they are about (a 1e300 bias makes the output exactly 0: the loop is open)."""
    params = controllers.init_controller('ninode', {'n': 3, **SMALL}, 0, ETA)
    broken = with_weight(params, path, value)
    assert certificate(params, ETA).holds and not certificate(broken, ETA).holds
    name = ''.join(f"\\['{key}'\\]" for key in path)
    with pytest.raises(CertificateError, match=name + ' has an entry of magnitude'):
        check_certificate(broken, ETA)


def test_a_1e300_bias_is_an_open_loop():
    """Why the magnitude rule exists: with c's last bias at 1e300 the compiled tick's force is exactly zero for
    every state, although gamma and mu_hi computed from the weights are those of the unchanged controller."""
    params = controllers.init_controller('ninode', {'n': 3, **SMALL}, 0, ETA)
    broken = with_weight(params, ('c', 'monlip_0', 'bias'), 1e300)
    x2 = controllers.initial_state(broken) + 0.3
    _, force = controllers.step(controllers.prepare(broken), x2, jnp.array([0.5, -1.0, 2.0]), None, 0.002)
    assert np.all(np.asarray(force) == 0.0)
    _, force = controllers.step(controllers.prepare(params), x2, jnp.array([0.5, -1.0, 2.0]), None, 0.002)
    assert np.all(np.asarray(force) != 0.0)


def test_bad_eta_is_refused():
    params = controllers.init_controller('ppf', {'n': 3}, 0, ETA)
    for eta in (0.0, -1.0, float('nan'), float('inf'), 'big', True):
        with pytest.raises(ValueError, match='eta'):
            certificate(params, eta)


def test_controllers_certificate_is_the_same_function():
    params = controllers.init_controller('linear_ni', {'n': 3}, 4, ETA)
    assert controllers.certificate(params, ETA) == certificate(params, ETA)
