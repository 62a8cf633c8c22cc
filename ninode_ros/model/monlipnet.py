"""MonLipNet layer (docs/model.md §3.3): a map F: R^m -> R^m that is mu-strongly monotone and nu-Lipschitz for EVERY
parameter value, with (mu, nu) fixed by the configuration.

Explicit form, with gamma = nu - mu and sub-layer widths (n_1, ..., n_L):

    z_1 = act(sqrt(2 gamma) S_1 x + b_1),   z_k = act(V_k z_{k-1} + sqrt(2 gamma) S_k x + b_k)
    F(x) = mu x + b_y + sqrt(gamma / 2) sum_k S_k^T z_k

S and V are built from Cayley maps so that 2I - V - V^T - 2 S S^T >= 0 (the LMI behind the certificate); the activation
must be slope-restricted in [0, 1] (tanh, softplus, sigmoid; ReLU is excluded because it makes the vector field
discontinuous, docs/model.md §3.10). Guarantees: <F(a) - F(b), a - b> >= mu |a - b|^2 and |F(a) - F(b)| <= nu |a - b|.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from ninode_ros.model.cayley import frobenius_norm, glorot_normal, normalized_cayley

# Smooth activations with slopes in [0, 1] (docs/model.md §3.10). tanh(0) = 0; the others do not vanish at 0, which is
# fine:
# every map that needs F(0) = 0 subtracts its value at 0 (docs/model.md §3.5).
ACTIVATIONS = {'tanh': jnp.tanh, 'softplus': jax.nn.softplus, 'sigmoid': jax.nn.sigmoid}


def activation_function(name: str):
    if name not in ACTIVATIONS:
        raise ValueError(f'activation {name!r} is not allowed; allowed (smooth, slope in [0, 1]): '
                         f'{sorted(ACTIVATIONS)}')
    return ACTIVATIONS[name]


@dataclasses.dataclass(frozen=True)
class MonLipConfig:
    """dim m, sub-layer widths (n_1..n_L) (sum >= m recommended), bounds 0 < mu < nu, activation name."""

    dim: int
    widths: tuple[int, ...]
    mu: float
    nu: float
    activation: str = 'tanh'

    def __post_init__(self):
        object.__setattr__(self, 'widths', tuple(int(w) for w in self.widths))
        if self.dim < 1:
            raise ValueError(f'monlipnet: dim = {self.dim} must be >= 1')
        if not self.widths or min(self.widths) < 1:
            raise ValueError(f'monlipnet: widths = {self.widths} must be a non-empty list of positive integers')
        if not (math.isfinite(self.mu) and math.isfinite(self.nu) and 0.0 < self.mu < self.nu):
            raise ValueError(f'monlipnet: bounds mu = {self.mu}, nu = {self.nu} must satisfy 0 < mu < nu (finite)')
        activation_function(self.activation)


def init_monlipnet(key, config: MonLipConfig) -> dict:
    """Free parameters: `q` (N x m), `sublayer_k` ((n_k + n_{k-1}) x n_k, scale, bias n_k), `bias` (b_y, m).

    Weights start Glorot-normal, Cayley scales at the weights' Frobenius norm, biases at zero (docs/model.md §3.3).
    """
    widths = config.widths
    keys = jax.random.split(key, len(widths) + 1)
    q_weight = glorot_normal(keys[0], (sum(widths), config.dim))
    params = {'q': {'weight': q_weight, 'scale': frobenius_norm(q_weight)}, 'bias': jnp.zeros(config.dim)}
    previous = 0
    for k, width in enumerate(widths):
        weight = glorot_normal(keys[k + 1], (width + previous, width))
        params[f'sublayer_{k}'] = {'weight': weight, 'scale': frobenius_norm(weight), 'bias': jnp.zeros(width)}
        previous = width
    return params


def explicit_weights(config: MonLipConfig, params: dict) -> dict:
    """The explicit weights: `s` (S = [S_1; ...; S_L], N x m), `v` (list of V_k, n_k x n_{k-1}, for k = 2..L),
    `b` (b = [b_1; ...; b_L], N) and `b_y` (m). Computed once per parameter value (Cayley maps), then reused by every
    forward pass of a step."""
    q_matrix = normalized_cayley(params['q']['weight'], params['q']['scale'])   # N x m, orthonormal columns if N >= m
    s_blocks, v_blocks = [], []
    start = 0
    previous_a, previous_q = None, None
    for k, width in enumerate(config.widths):
        sub = params[f'sublayer_{k}']
        columns = normalized_cayley(sub['weight'], sub['scale'])          # [A_k^T; B_k^T], orthonormal columns
        a_k = columns[:width].T                                           # n_k x n_k
        q_k = q_matrix[start:start + width]                               # n_k x m
        if k == 0:
            s_blocks.append(a_k @ q_k)
        else:
            b_k = columns[width:].T                                       # n_k x n_{k-1}
            s_blocks.append(a_k @ q_k - b_k @ previous_q)
            v_blocks.append(2.0 * b_k @ previous_a.T)
        previous_a, previous_q = a_k, q_k
        start += width
    biases = jnp.concatenate([params[f'sublayer_{k}']['bias'] for k in range(len(config.widths))])
    return {'s': jnp.concatenate(s_blocks, axis=0), 'v': v_blocks, 'b': biases, 'b_y': params['bias']}


def stacked_weights(config: MonLipConfig, explicit: dict) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(S, V): S (N x m) and V the strictly block-lower-triangular N x N matrix with blocks V_k, for the LMI
    2I - V - V^T - 2 S S^T >= 0."""
    total = sum(config.widths)
    v = jnp.zeros((total, total))
    start = config.widths[0]
    for k in range(1, len(config.widths)):
        width, previous = config.widths[k], config.widths[k - 1]
        v = v.at[start:start + width, start - previous:start].set(explicit['v'][k - 1])
        start += width
    return explicit['s'], v


def apply_explicit(config: MonLipConfig, explicit: dict, x: jnp.ndarray) -> jnp.ndarray:
    """F(x) for one vector x (shape (m,)) from precomputed explicit weights."""
    act = activation_function(config.activation)
    gap = config.nu - config.mu
    drive = math.sqrt(2.0 * gap) * (explicit['s'] @ x) + explicit['b']   # sqrt(2 gamma) S x + b, all sub-layers
    outputs = []
    start = 0
    for k, width in enumerate(config.widths):
        pre = drive[start:start + width]
        if k > 0:
            pre = pre + explicit['v'][k - 1] @ outputs[-1]
        outputs.append(act(pre))
        start += width
    return config.mu * x + explicit['b_y'] + math.sqrt(gap / 2.0) * (explicit['s'].T @ jnp.concatenate(outputs))


def apply(config: MonLipConfig, params: dict, x: jnp.ndarray) -> jnp.ndarray:
    """F(x) for one vector x: mu-strongly monotone and nu-Lipschitz in x for every value of params."""
    return apply_explicit(config, explicit_weights(config, params), x)


def monlipnet_bounds(config: MonLipConfig) -> tuple[float, float]:
    """Certified (lower, upper) Lipschitz bounds (mu, nu): mu|a-b| <= |F(a)-F(b)| <= nu|a-b|."""
    return config.mu, config.nu
