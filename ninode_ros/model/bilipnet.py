"""BiLipNet (docs/model.md §3.4): orthogonal and MonLipNet layers in alternation, B = U_D o F_D o ... o U_1 o F_1 o U_0.

Every F_k has bounds (lower^(1/D), upper^(1/D)) and the orthogonal layers are isometries, so B is bi-Lipschitz with
the certified bounds `bilipnet_bounds(config)` (the products of the per-layer bounds) for every parameter value.
`centered_explicit` gives B(x) - B(0): the same bounds, and exactly 0 at x = 0 (docs/model.md §3.5).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from ninode_ros.model import monlipnet
from ninode_ros.model.cayley import init_orthogonal, orthogonal_matrix

MAX_DEPTH = 32


@dataclasses.dataclass(frozen=True)
class BiLipConfig:
    """dim m, MonLipNet sub-layer widths (shared by every MonLip layer), depth D (number of MonLip layers),
    certified bounds 0 < lower < upper of the whole network, activation."""

    dim: int
    widths: tuple[int, ...]
    depth: int
    lower: float
    upper: float
    activation: str = 'tanh'

    def __post_init__(self):
        object.__setattr__(self, 'widths', tuple(int(w) for w in self.widths))
        if not 1 <= self.depth <= MAX_DEPTH:
            raise ValueError(f'bilipnet: depth = {self.depth} must be in 1..{MAX_DEPTH} (each layer is unrolled)')
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and 0.0 < self.lower < self.upper):
            raise ValueError(f'bilipnet: bounds lower = {self.lower}, upper = {self.upper} must satisfy '
                             '0 < lower < upper')
        self.layer_config()   # validates dim, widths, activation

    def layer_config(self) -> monlipnet.MonLipConfig:
        """The configuration of each MonLip layer: bounds lower^(1/D), upper^(1/D)."""
        return monlipnet.MonLipConfig(self.dim, self.widths, self.lower ** (1.0 / self.depth),
                                      self.upper ** (1.0 / self.depth), self.activation)


def init_bilipnet(key, config: BiLipConfig) -> dict:
    """Parameters `orthogonal_0..D` and `monlip_0..D-1`."""
    keys = jax.random.split(key, 2 * config.depth + 1)
    layer = config.layer_config()
    params = {f'orthogonal_{k}': init_orthogonal(keys[2 * k], config.dim) for k in range(config.depth + 1)}
    for k in range(config.depth):
        params[f'monlip_{k}'] = monlipnet.init_monlipnet(keys[2 * k + 1], layer)
    return params


def explicit_weights(config: BiLipConfig, params: dict) -> dict:
    """Rotations R_k with biases, and each MonLip layer's explicit weights (computed once per parameter value)."""
    layer = config.layer_config()
    return {'rotation': [orthogonal_matrix(params[f'orthogonal_{k}']) for k in range(config.depth + 1)],
            'shift': [params[f'orthogonal_{k}']['bias'] for k in range(config.depth + 1)],
            'monlip': [monlipnet.explicit_weights(layer, params[f'monlip_{k}']) for k in range(config.depth)]}


def apply_explicit(config: BiLipConfig, explicit: dict, x: jnp.ndarray) -> jnp.ndarray:
    """B(x) for one vector x (shape (m,)) from precomputed explicit weights."""
    layer = config.layer_config()
    y = explicit['rotation'][0] @ x + explicit['shift'][0]
    for k in range(config.depth):
        y = monlipnet.apply_explicit(layer, explicit['monlip'][k], y)
        y = explicit['rotation'][k + 1] @ y + explicit['shift'][k + 1]
    return y


def centered_explicit(config: BiLipConfig, explicit: dict, x: jnp.ndarray) -> jnp.ndarray:
    """B(x) - B(0): same Lipschitz bounds and Jacobian as B, exactly 0.0 at x = 0."""
    return apply_explicit(config, explicit, x) - apply_explicit(config, explicit, jnp.zeros_like(x))


def apply(config: BiLipConfig, params: dict, x: jnp.ndarray) -> jnp.ndarray:
    """B(x): lower|a-b| <= |B(a)-B(b)| <= upper|a-b| for every parameter value (bounds of `bilipnet_bounds`)."""
    return apply_explicit(config, explicit_weights(config, params), x)


def bilipnet_bounds(config: BiLipConfig) -> tuple[float, float]:
    """Certified (lower, upper): the products of the per-layer MonLip bounds (orthogonal layers contribute 1)."""
    layer = config.layer_config()
    return math.prod([layer.mu] * config.depth), math.prod([layer.nu] * config.depth)
