"""Classic positive position feedback (docs/model.md §6.3): one second-order filter per channel, in Hamiltonian form.

    xi'' + 2 Z Omega xi' + Omega^2 xi = Omega^2 q,   u1 = y2 = Gamma xi,   state x2 = (xi, xi')  (m = 2n)

As a linear Hamiltonian controller (linear_ni.LinearSystem): Q = diag(Gamma, Gamma Omega^-2), C = [Gamma 0],
J = [[0, Omega^2 Gamma^-1], [-Omega^2 Gamma^-1, 0]], R = diag(0, 2 Z Omega^3 Gamma^-1); DC gain Gs(0) = Gamma.

Parameterisation: omega_i = exp(log_omega_i), zeta_i = exp(log_zeta_i), g_i = rho eta_design sigmoid(gain_logit_i), so
Gamma < rho eta_design I for every weight value: the condition Gamma < eta I holds on every plant with
eta >= rho eta_design.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from ninode_ros.model.linear_ni import LinearSystem, linear_family
from ninode_ros.model.ninode import check_integrator

# The weights that enter the filter through exp (omega, zeta): certificate.unusable_weight bounds them tighter. The
# gain_logit enters through the logistic function, which saturates at the designed gain, so it is not among them.
EXPONENT_WEIGHTS = ('log_omega', 'log_zeta')


@dataclasses.dataclass(frozen=True)
class PPFConfig:
    """n channels; eta_design, rho in (0, 1): every gain g_i < rho eta_design; initial filter frequency omega_init
    (rad/s), damping ratio zeta_init, gain fraction gain_init = g_i / (rho eta_design) in (0, 1); integrator."""

    n: int
    eta_design: float
    rho: float = 0.9
    omega_init: float = 11.0
    zeta_init: float = 0.5
    gain_init: float = 0.5
    integrator: str = 'rk4'

    def __post_init__(self):
        if self.n < 1:
            raise ValueError(f'ppf config: n = {self.n} must be >= 1')
        if not (math.isfinite(self.eta_design) and self.eta_design > 0):
            raise ValueError(f'ppf config: eta_design = {self.eta_design} must be positive and finite')
        if not (0.0 < self.rho < 1.0):
            raise ValueError(f'ppf config: rho = {self.rho} must be in (0, 1)')
        for name in ('omega_init', 'zeta_init'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'ppf config: {name} = {value} must be positive and finite')
        if not (0.0 < self.gain_init < 1.0):
            raise ValueError(f'ppf config: gain_init = {self.gain_init} must be in (0, 1)')
        check_integrator(self.integrator, 'ppf')

    @property
    def state_dim(self) -> int:
        return 2 * self.n


def init(key, config: PPFConfig) -> dict:
    """Every channel starts at (omega_init, zeta_init, gain_init); `key` is unused (the filter bank is
    deterministic)."""
    del key
    n = config.n
    return {'log_omega': jnp.full(n, math.log(config.omega_init)),
            'log_zeta': jnp.full(n, math.log(config.zeta_init)),
            'gain_logit': jnp.full(n, math.log(config.gain_init / (1.0 - config.gain_init)))}


def filter_parameters(config: PPFConfig, weights: dict):
    """(omega, zeta, gain) per channel, with 0 < gain < rho eta_design."""
    return (jnp.exp(weights['log_omega']), jnp.exp(weights['log_zeta']),
            config.rho * config.eta_design * jax.nn.sigmoid(weights['gain_logit']))


def system(config: PPFConfig, weights: dict) -> LinearSystem:
    omega, zeta, gain = filter_parameters(config, weights)
    n = config.n
    zero = jnp.zeros((n, n))
    coupling = jnp.diag(omega ** 2 / gain)
    j = jnp.block([[zero, coupling], [-coupling, zero]])
    r = jnp.block([[zero, zero], [zero, jnp.diag(2.0 * zeta * omega ** 3 / gain)]])
    hessian = jnp.diag(jnp.concatenate([gain, gain / omega ** 2]))
    c = jnp.concatenate([jnp.diag(gain), zero], axis=1)
    return LinearSystem(j, r, hessian, c)


# storage 1/2 xi^T Gamma xi + 1/2 xi'^T Gamma Omega^-2 xi'; certified bounds (1, sqrt(max g_i)): Gs(0) = Gamma.
explicit_weights, storage, output, vector_field, step, certified_bounds = linear_family('ppf', system)
