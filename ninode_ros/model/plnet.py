"""PLNet (docs/model.md §3.6 with x* = 0, c = 0): H(x) = 1/2 |B(x) - B(0)|^2 (a SUM, not a mean).

Guarantees for every parameter value, with (lower, upper) the BiLipNet's bounds: H(0) = 0 exactly,
lower^2/2 |x|^2 <= H(x) <= upper^2/2 |x|^2, and the PL inequality 1/2 |grad H|^2 >= lower^2 H(x).
"""
from __future__ import annotations

import jax.numpy as jnp

from ninode_ros.model import bilipnet
from ninode_ros.model.bilipnet import BiLipConfig


def init_plnet(key, config: BiLipConfig) -> dict:
    return bilipnet.init_bilipnet(key, config)


def apply_explicit(config: BiLipConfig, explicit: dict, x: jnp.ndarray) -> jnp.ndarray:
    """H(x) from the BiLipNet's precomputed explicit weights."""
    g = bilipnet.centered_explicit(config, explicit, x)
    return 0.5 * jnp.sum(g * g)


def apply(config: BiLipConfig, params: dict, x: jnp.ndarray) -> jnp.ndarray:
    """H(x) = 1/2 |B(x) - B(0)|^2 (a scalar)."""
    return apply_explicit(config, bilipnet.explicit_weights(config, params), x)


def plnet_bounds(config: BiLipConfig) -> tuple[float, float]:
    """(a, b) with a|x|^2 <= H(x) <= b|x|^2: (lower^2 / 2, upper^2 / 2)."""
    lower, upper = bilipnet.bilipnet_bounds(config)
    return 0.5 * lower ** 2, 0.5 * upper ** 2
