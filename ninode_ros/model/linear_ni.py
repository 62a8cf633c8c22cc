"""The paper's linear NI controller (docs/model.md §6.2), and the linear Hamiltonian machinery PPF shares
(docs/model.md §6.3).

A linear Hamiltonian controller: x2' = (J - R)(Q x2 - C^T q), y2 = C x2, storage 1/2 x2^T Q x2, DC gain
Gs(0) = C Q^-1 C^T (independent of J and R). For the paper's form H2 = x2^T P x2 (no 1/2): Q = 2P.

Parameterisation (for every weight value): P = L_P L_P^T + p_eps I, R = L_R L_R^T + r_eps I, J = A - A^T,
C = sqrt(2 eta_design) W_hat L_P^T with W_hat = rho W0 / max(1, |W0|_2) (|W0|_2 from above, by
plant_sim.linear_algebra.spectral_norm_bound: no SVD in a training step). Then Gs(0) = 1/2 C P^-1 C^T
<= eta_design rho^2 I, so condition (b), lambda_max(Gs(0)) < eta, holds on every plant with eta >= rho^2 eta_design.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ninode_ros.model.integrators import implicit_midpoint_hamiltonian_step, rk4_step
from ninode_ros.model.ninode import check_integrator, extra_input
from plant_sim.linear_algebra import spectral_norm_bound


class LinearSystem(NamedTuple):
    """x' = (j - r)(hessian x - c^T q), y = c x, storage 1/2 x^T hessian x (j skew, r >= 0, hessian > 0)."""

    j: jnp.ndarray
    r: jnp.ndarray
    hessian: jnp.ndarray
    c: jnp.ndarray


def linear_storage(system: LinearSystem, x):
    return 0.5 * x @ system.hessian @ x


def linear_output(system: LinearSystem, x):
    return system.c @ x


def linear_vector_field(system: LinearSystem, x, q):
    return (system.j - system.r) @ (system.hessian @ x - system.c.T @ q)


def linear_step(system: LinearSystem, integrator: str, x, q, h):
    """Advance x over h with q held: RK4, or implicit midpoint ('discrete_gradient': for this quadratic storage
    1/2 x'^T Q x' - q^T C x' - (same at x) = -h g^T R g exactly, g the midpoint gradient)."""
    if integrator == 'rk4':
        x_next = rk4_step(lambda x: linear_vector_field(system, x, q), x, h)
    else:
        x_next = implicit_midpoint_hamiltonian_step(system.j - system.r, system.hessian, system.c.T @ q, x, h)
    return x_next, linear_output(system, x_next)


def dc_gain(system: LinearSystem) -> np.ndarray:
    """Gs(0) = C Q^-1 C^T (numpy): the static map from q to y2."""
    c = np.asarray(system.c)
    return c @ np.linalg.solve(np.asarray(system.hessian), c.T)


def linear_certified_bounds(system: LinearSystem) -> tuple[float, float]:
    """(gamma, mu_hi) = (1, sqrt(lambda_max(Gs(0)))): the normalisation under which (mu_hi / gamma)^2 is the static
    gain, as for the NINODE, so mu_hi / (sqrt(eta) gamma) < 1 is exactly the DC-gain test lambda_max(Gs(0)) < eta."""
    gain = dc_gain(system)
    return 1.0, math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (gain + gain.T))[-1]), 0.0))


@dataclasses.dataclass(frozen=True)
class LinearNIConfig:
    """n: plant size; m >= n: state size; eta_design, rho in (0, 1): Gs(0) <= rho^2 eta_design I;
    p_eps, r_eps: floors of P and R; integrator 'rk4' or 'discrete_gradient' (implicit midpoint)."""

    n: int
    eta_design: float
    m: int = 6
    rho: float = 0.9
    p_eps: float = 1e-2
    r_eps: float = 1e-2
    integrator: str = 'rk4'

    def __post_init__(self):
        if self.n < 1 or self.m < self.n:
            raise ValueError(f'linear_ni config: need 1 <= n <= m, got n = {self.n}, m = {self.m}')
        if not (math.isfinite(self.eta_design) and self.eta_design > 0):
            raise ValueError(f'linear_ni config: eta_design = {self.eta_design} must be positive and finite')
        if not (0.0 < self.rho < 1.0):
            raise ValueError(f'linear_ni config: rho = {self.rho} must be in (0, 1)')
        for name in ('p_eps', 'r_eps'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'linear_ni config: {name} = {value} must be positive and finite')
        check_integrator(self.integrator, 'linear_ni')

    @property
    def state_dim(self) -> int:
        return self.m


def init(key, config: LinearNIConfig) -> dict:
    """`p_factor` = I + small noise (P about I), `r_factor`, `j_factor`, `w` (W0) random normal."""
    m, n = config.m, config.n
    k_p, k_r, k_j, k_w = jax.random.split(key, 4)
    return {'p_factor': jnp.eye(m) + 0.1 * jax.random.normal(k_p, (m, m)),
            'r_factor': jax.random.normal(k_r, (m, m)) / math.sqrt(m),
            'j_factor': jax.random.normal(k_j, (m, m)) / math.sqrt(m),
            'w': jax.random.normal(k_w, (n, m))}


def system(config: LinearNIConfig, weights: dict) -> LinearSystem:
    m = config.m
    l_p = weights['p_factor']
    p = l_p @ l_p.T + config.p_eps * jnp.eye(m)
    r = weights['r_factor'] @ weights['r_factor'].T + config.r_eps * jnp.eye(m)
    j = weights['j_factor'] - weights['j_factor'].T
    w0 = weights['w']
    w_hat = config.rho * w0 / jnp.maximum(1.0, spectral_norm_bound(w0))
    c = math.sqrt(2.0 * config.eta_design) * w_hat @ l_p.T
    return LinearSystem(j, r, 2.0 * p, c)


class FamilyFunctions(NamedTuple):
    """The functions controllers.FAMILIES calls on a family module, in this order."""

    explicit_weights: Callable
    storage: Callable
    output: Callable
    vector_field: Callable
    step: Callable
    certified_bounds: Callable


def linear_family(kind: str, system: Callable[[Any, dict], LinearSystem]) -> FamilyFunctions:
    """The family functions of a linear Hamiltonian controller whose weights give the LinearSystem
    `system(config, weights)` (linear_ni's here, ppf's filter bank): the explicit weights are that LinearSystem,
    storage 1/2 x2^T Q x2 (= x2^T P x2 for linear_ni), output C x2, the step by config.integrator, no extra input z
    (`kind` names the family in the error for one), and the DC-gain bounds of `linear_certified_bounds`."""

    def explicit_weights(config, weights) -> LinearSystem:
        return system(config, weights)

    def storage(config, explicit: LinearSystem, x2):
        return linear_storage(explicit, x2)

    def output(config, explicit: LinearSystem, x2):
        return linear_output(explicit, x2)

    def vector_field(config, explicit: LinearSystem, x2, q, z=None):
        extra_input(z, 0, kind)
        return linear_vector_field(explicit, x2, q)

    def step(config, explicit: LinearSystem, x2, q, z, h):
        extra_input(z, 0, kind)
        return linear_step(explicit, config.integrator, x2, q, h)

    def certified_bounds(config, weights) -> tuple[float, float]:
        return linear_certified_bounds(system(config, weights))

    return FamilyFunctions(explicit_weights, storage, output, vector_field, step, certified_bounds)


explicit_weights, storage, output, vector_field, step, certified_bounds = linear_family('linear_ni', system)
