"""The stability certificate of a controller against a plant with constant eta (docs/model.md §4, §6.2, §6.3).

Every certified family reports (gamma, mu_hi) from its configuration and weights; against a plant with
V(q) >= eta|q|^2/2 and |grad V|^2/2 >= eta V (plant_sim.dynamics.plant_eta), the closed loop is globally asymptotically
stable when

    margin = 1 - mu_hi / (sqrt(eta) gamma) > 0.

* ninode: gamma = inverse-Lipschitz bound of G, mu_hi = Lipschitz bound of C_bar2 (certified bounds times the
  learned scale) — Theorem 2.
* linear_ni, ppf: gamma = 1 and mu_hi = sqrt(lambda_max(Gs(0))), Gs(0) the controller's DC gain, so the test is the
  DC-gain condition lambda_max(Gs(0)) < eta (linear_ni: condition (b) of docs/model.md §6.2; ppf: Gamma < eta I).
* lstm: no guarantee, `certificate` returns None.

The stiffness-scaled NINODE (docs/model.md §5, config design_stiffness = K_c) is checked against
eta_S = lambda_min(K_c^{-1/2} K K_c^{-1/2}) in place of eta, and so needs the plant's stiffness matrix K
(plant_sim.dynamics.plant_stiffness): margin = 1 - mu_hi / (sqrt(eta_S) gamma). `Certificate.eta` is the constant the
margin was computed with (eta_S for that variant, `constant` = 'eta_S').

These functions read concrete weight values (numpy); they are not meant to be traced.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from ninode_ros.model import linear_ni, ninode, ppf

CERTIFIED_FAMILIES = {'ninode': ninode, 'linear_ni': linear_ni, 'ppf': ppf}
UNCERTIFIED_KINDS = ('lstm',)


class CertificateError(ValueError):
    """The certificate does not hold; the message names eta, gamma, mu_hi and the margin (or the bad weight)."""


@dataclasses.dataclass(frozen=True)
class Certificate:
    """eta: the plant constant checked against; (gamma, mu_hi): the controller's certified bounds;
    margin = 1 - mu_hi / (sqrt(eta) gamma); holds: margin > 0 and every weight usable (unusable_weight); kind: the
    controller family; constant: 'eta', or 'eta_S' when eta is the stiffness-scaled NINODE's eta_S."""

    eta: float
    gamma: float
    mu_hi: float
    margin: float
    holds: bool
    kind: str
    constant: str = 'eta'


def _check_eta(eta) -> float:
    if isinstance(eta, bool) or not isinstance(eta, (int, float, np.floating, np.integer)):
        raise ValueError(f'certificate: eta must be a number, got {eta!r}')
    eta = float(eta)
    if not (math.isfinite(eta) and eta > 0):
        raise ValueError(f'certificate: plant eta = {eta} must be positive and finite')
    return eta


MAX_WEIGHT_MAGNITUDE = 1e4      # |w| of a weight entry: trained controllers stay below 6 (every committed file)
MAX_EXPONENT_WEIGHT = 30.0      # |w| of a weight that enters through exp (e^30 = 1e13)
# Per controller kind, the weights that enter through exp: each family module names its own.
EXPONENT_WEIGHTS = {'ninode': ninode.EXPONENT_WEIGHTS, 'ppf': ppf.EXPONENT_WEIGHTS}


def unusable_weight(params) -> str | None:
    """Why the weights of `params` (stacked ones too) cannot be trusted to compute the controller the certificate
    is about, naming the first bad weight by its path: an entry that is NaN or inf, or one whose magnitude floating
    point cannot compute the network with -- beyond MAX_WEIGHT_MAGNITUDE, or beyond MAX_EXPONENT_WEIGHT for the
    kind's EXPONENT_WEIGHTS. None when every weight is usable. The certificate is exact
    arithmetic; in doubles, a bias of 1e300 absorbs every other term of its layer (the output is exactly 0, the loop
    is open) and log_scale = 700 overflows the output to inf, while the bounds computed from the same weights still
    satisfy the inequality. So such weights have no certificate."""
    exponents = EXPONENT_WEIGHTS.get(params.kind, ())
    for path, leaf in jax.tree_util.tree_flatten_with_path(params.weights)[0]:
        values = np.asarray(leaf, dtype=float)
        name = jax.tree_util.keystr(path)
        if not np.all(np.isfinite(values)):
            return f'{name} is not finite'
        limit = MAX_EXPONENT_WEIGHT if getattr(path[-1], 'key', None) in exponents else MAX_WEIGHT_MAGNITUDE
        largest = float(np.max(np.abs(values))) if values.size else 0.0
        if largest > limit:
            return (f'{name} has an entry of magnitude {largest:.6g}, beyond {limit:g}: in floating point the '
                    'network would not compute what the certificate is about')
    return None


def stiffness_scaled(params) -> bool:
    """Whether params is a stiffness-scaled NINODE (its certificate needs the plant's stiffness matrix)."""
    return params.kind == 'ninode' and params.config.stiffness_scaled


def checked_constant(params, eta, stiffness=None) -> float:
    """The constant the certificate of params compares against: eta, or eta_S from the plant's stiffness matrix for a
    stiffness-scaled NINODE (CertificateError when stiffness is not given for one)."""
    eta = _check_eta(eta)
    if not stiffness_scaled(params):
        return eta
    if stiffness is None:
        raise CertificateError('certificate: a stiffness-scaled NINODE (config design_stiffness) is certified against '
                               "the plant's stiffness matrix, not a scalar eta: give the plant (plant_params_file)")
    return ninode.scaled_plant_constant(params.config.design_stiffness, stiffness)


def certificate(params, eta, stiffness=None) -> Certificate | None:
    """The certificate of `params` (a ControllerParams) against a plant with constant `eta` and stiffness matrix
    `stiffness` (needed only by the stiffness-scaled NINODE); None for lstm."""
    return certificate_for_constant(params, checked_constant(params, eta, stiffness))


def certificate_for_constant(params, eta) -> Certificate | None:
    """The certificate with the constant already computed (eta, or eta_S for a stiffness-scaled NINODE): what a
    stored certificate is re-checked with."""
    eta = _check_eta(eta)
    if params.kind in UNCERTIFIED_KINDS:
        return None
    if params.kind not in CERTIFIED_FAMILIES:
        raise ValueError(f'certificate: unknown controller kind {params.kind!r}')
    finite = unusable_weight(params) is None
    gamma = mu_hi = math.nan
    if finite:
        try:    # finite but absurd weights (log_scale = 800) overflow the bounds: no certificate, not a crash
            gamma, mu_hi = (float(b) for b in
                            CERTIFIED_FAMILIES[params.kind].certified_bounds(params.config, params.weights))
        except (OverflowError, FloatingPointError, ZeroDivisionError, np.linalg.LinAlgError):
            pass
    bounds_ok = math.isfinite(gamma) and math.isfinite(mu_hi) and gamma > 0.0
    margin = 1.0 - mu_hi / (math.sqrt(eta) * gamma) if bounds_ok else math.nan
    holds = bool(finite and bounds_ok and math.isfinite(margin) and margin > 0.0)
    return Certificate(eta=eta, gamma=float(gamma), mu_hi=float(mu_hi), margin=float(margin), holds=holds,
                       kind=params.kind, constant='eta_S' if stiffness_scaled(params) else 'eta')


def describe(cert: Certificate) -> str:
    name = cert.constant
    return (f'{cert.kind}: {name} = {cert.eta:.6g}, gamma = {cert.gamma:.6g}, mu_hi = {cert.mu_hi:.6g}, '
            f'mu_hi / (sqrt({name}) gamma) = {1.0 - cert.margin:.6g}, margin = {cert.margin:.6g}')


def check_certificate(params, eta, stiffness=None) -> Certificate:
    """The certificate, or CertificateError naming the numbers (or the non-finite weight) when it does not hold.
    stiffness: the plant's stiffness matrix, needed by the stiffness-scaled NINODE."""
    cert = certificate(params, eta, stiffness)
    if cert is None:
        raise CertificateError(f'{params.kind}: this controller family has no stability certificate')
    bad = unusable_weight(params)
    if bad is not None:
        raise CertificateError(f'{params.kind}: weight {bad}; no certificate')
    if not (math.isfinite(cert.gamma) and math.isfinite(cert.mu_hi) and cert.gamma > 0):
        raise CertificateError(f'{params.kind}: the certified bounds are not finite positive numbers (gamma = '
                               f'{cert.gamma}, mu_hi = {cert.mu_hi}; a weight such as log_scale is absurdly large)')
    if not cert.holds:
        raise CertificateError(f'certificate violated: mu_hi >= sqrt({cert.constant}) gamma; {describe(cert)}')
    return cert
