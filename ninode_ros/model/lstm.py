"""The LSTM baseline (no stability guarantee): positions (and z) in, forces out, state x2 = (h, c) flattened.

    gates = W_in (q, z) + W_rec h + b;  c' = sigmoid(f) c + sigmoid(i) tanh(g);  h' = sigmoid(o) tanh(c')
    force = W_out h' + b_out
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ninode_ros.model.cayley import glorot_normal
from ninode_ros.model.ninode import extra_input


@dataclasses.dataclass(frozen=True)
class LSTMConfig:
    """n: plant size (inputs q and output forces); hidden: LSTM size (state 2 * hidden); z_dim: extra inputs."""

    n: int
    hidden: int = 32
    z_dim: int = 0

    def __post_init__(self):
        if self.n < 1 or self.hidden < 1 or self.z_dim < 0:
            raise ValueError(f'lstm config: need n >= 1, hidden >= 1, z_dim >= 0; got n = {self.n}, '
                             f'hidden = {self.hidden}, z_dim = {self.z_dim}')

    @property
    def state_dim(self) -> int:
        return 2 * self.hidden


def init(key, config: LSTMConfig) -> dict:
    """Glorot-normal weights, zero biases except the forget gate's (1, the usual choice); gate order (i, f, g, o)."""
    hidden, inputs = config.hidden, config.n + config.z_dim
    k_in, k_rec, k_out = jax.random.split(key, 3)
    return {'input_weight': glorot_normal(k_in, (4 * hidden, inputs)),
            'recurrent_weight': glorot_normal(k_rec, (4 * hidden, hidden)),
            'bias': jnp.zeros(4 * hidden).at[hidden:2 * hidden].set(1.0),
            'readout': {'weight': glorot_normal(k_out, (config.n, hidden)), 'bias': jnp.zeros(config.n)}}


def explicit_weights(config, weights) -> dict:
    """The LSTM uses its weights as they are."""
    return weights


def storage(config, weights, x2):
    """The LSTM has no storage function: 0."""
    return jnp.zeros(())


def output(config, weights, x2):
    """Force read out from the hidden part h of x2."""
    return weights['readout']['weight'] @ x2[:config.hidden] + weights['readout']['bias']


def step(config, weights, x2, q, z, h):
    """One LSTM update with input (q, z); `h` (the timestep) is not used. Returns (x2_next, force)."""
    del h
    z = extra_input(z, config.z_dim, 'lstm')
    inputs = q if z is None else jnp.concatenate([q, z])
    hidden_state, cell = x2[:config.hidden], x2[config.hidden:]
    gates = weights['input_weight'] @ inputs + weights['recurrent_weight'] @ hidden_state + weights['bias']
    i, f, g, o = jnp.split(gates, 4)
    cell = jax.nn.sigmoid(f) * cell + jax.nn.sigmoid(i) * jnp.tanh(g)
    hidden_state = jax.nn.sigmoid(o) * jnp.tanh(cell)
    x2_next = jnp.concatenate([hidden_state, cell])
    return x2_next, output(config, weights, x2_next)
