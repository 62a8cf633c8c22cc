"""A small multilayer perceptron: hidden layers with a smooth activation, a linear last layer (no guarantee itself;
the controllers map its outputs to skew / positive definite matrices)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ninode_ros.model.cayley import glorot_normal
from ninode_ros.model.monlipnet import activation_function


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    in_dim: int
    hidden: tuple[int, ...]
    out_dim: int
    activation: str = 'tanh'

    def __post_init__(self):
        object.__setattr__(self, 'hidden', tuple(int(w) for w in self.hidden))
        if self.in_dim < 1 or self.out_dim < 1:
            raise ValueError(f'mlp: in_dim = {self.in_dim} and out_dim = {self.out_dim} must be >= 1')
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f'mlp: hidden = {self.hidden} must be a non-empty list of positive integers')
        activation_function(self.activation)

    @property
    def sizes(self) -> tuple[int, ...]:
        return (self.in_dim, *self.hidden, self.out_dim)


def init_mlp(key, config: MLPConfig) -> dict:
    """`layer_k` = {weight (out x in), bias}: Glorot-normal weights, zero biases."""
    sizes = config.sizes
    keys = jax.random.split(key, len(sizes) - 1)
    return {f'layer_{k}': {'weight': glorot_normal(keys[k], (sizes[k + 1], sizes[k])), 'bias': jnp.zeros(sizes[k + 1])}
            for k in range(len(sizes) - 1)}


def apply(config: MLPConfig, params: dict, x: jnp.ndarray) -> jnp.ndarray:
    """The network's output for one input vector x (shape (in_dim,))."""
    act = activation_function(config.activation)
    last = len(config.sizes) - 2
    for k in range(last + 1):
        layer = params[f'layer_{k}']
        x = layer['weight'] @ x + layer['bias']
        if k < last:
            x = act(x)
    return x
