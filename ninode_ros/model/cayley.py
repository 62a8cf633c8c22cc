"""The generalised Cayley map (docs/model.md §3.2) and the orthogonal layer built on it (docs/model.md §3.2).

`cayley(w)` maps ANY real matrix to one with orthonormal columns (tall or square w) or orthonormal rows (wide w);
the orthogonal layer x -> R x + c with R = cayley(a w / |w|_F) in SO(m) is an isometry for every parameter value.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from plant_sim.linear_algebra import inverse_without_pivoting

# Frobenius norms below this are treated as this (the map a*w/|w|_F has a singular gradient at w = 0).
_NORM_FLOOR = 1e-12


def cayley(w: jnp.ndarray) -> jnp.ndarray:
    """Cay(w) for w of shape (p, q): Cay(w)^T Cay(w) = I_q when p >= q, Cay(w) Cay(w)^T = I_p when p < q.

    With w = [U; V] (U: q x q), Z = U - U^T + V^T V and Cay(w) = [(I+Z)^-1 (I-Z); -2 V (I+Z)^-1].
    I + Z is always invertible (its symmetric part is >= I). A square w gives a rotation (det +1). The inverse is
    Gauss-Jordan in plain JAX (plant_sim.linear_algebra): no LAPACK call inside a compiled training step.
    """
    if w.ndim != 2:
        raise ValueError(f'cayley: expected a matrix, got shape {w.shape}')
    p, q = w.shape
    if p < q:
        return cayley(w.T).T
    u, v = w[:q], w[q:]
    z = u - u.T + v.T @ v
    eye = jnp.eye(q, dtype=w.dtype)
    inverse = inverse_without_pivoting(eye + z)
    return jnp.concatenate([inverse @ (eye - z), -2.0 * v @ inverse], axis=0)


def frobenius_norm(w: jnp.ndarray) -> jnp.ndarray:
    return jnp.sqrt(jnp.maximum(jnp.sum(w * w), _NORM_FLOOR ** 2))


def normalized_cayley(w: jnp.ndarray, scale: jnp.ndarray) -> jnp.ndarray:
    """Cay(scale * w / |w|_F): the learnable-scale normalisation the layers use (orthonormal for every value)."""
    return cayley(scale * w / frobenius_norm(w))


def glorot_normal(key, shape) -> jnp.ndarray:
    """Glorot-normal initialisation of a (fan_out, fan_in) matrix."""
    fan_out, fan_in = shape
    return jnp.sqrt(2.0 / (fan_in + fan_out)) * jax.random.normal(key, shape)


def init_orthogonal(key, dim: int) -> dict:
    """Orthogonal layer parameters: free square `weight`, its Cayley `scale` (init |weight|_F), `bias` (init 0)."""
    if dim < 1:
        raise ValueError(f'orthogonal layer: dim = {dim} must be >= 1')
    weight = glorot_normal(key, (dim, dim))
    return {'weight': weight, 'scale': frobenius_norm(weight), 'bias': jnp.zeros(dim)}


def orthogonal_matrix(params: dict) -> jnp.ndarray:
    """R = Cay(scale * weight / |weight|_F), a rotation: R^T R = I, det R = 1."""
    return normalized_cayley(params['weight'], params['scale'])


def orthogonal_apply(params: dict, x: jnp.ndarray) -> jnp.ndarray:
    """x -> R x + bias, an isometry: |f(a) - f(b)| = |a - b|."""
    return orthogonal_matrix(params) @ x + params['bias']


def orthogonal_bounds(dim: int) -> tuple[float, float]:
    """Lower and upper Lipschitz bounds of the orthogonal layer: (1, 1)."""
    return 1.0, 1.0
