"""Fixed-step integrators for the controllers (docs/model.md §7.2–7.4) and the energy-consistent chain step of
docs/model.md §7.5.

* `rk4_step`: classic RK4 for x' = f(x) (the controllers hold q inside f over the step). Explicit, 4 evaluations.
* `discrete_gradient_step`: Gonzalez midpoint discrete gradient for x' = (J - R)(x) grad Phi(x), J and R taken at the
  midpoint: Phi(x') - Phi(x) = -h g^T R g <= 0 with g the discrete gradient, exact up to the fixed-point residual.
  Fixed iteration count, so it jits and differentiates like a loop.
* `implicit_midpoint_hamiltonian_step`: x' = x + h (J - R)(Q (x + x')/2 - c), solved exactly; for this quadratic
  storage it IS the discrete gradient step.
* `chain_discrete_gradient_step`: the chain plant stepped so that H1' - H1 = u^T (q' - q) - h c|v_mid|^2 exactly
  (docs/model.md §7.5).
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from plant_sim.dynamics import ChainArrays, spring_stretch
from plant_sim.linear_algebra import inverse_without_pivoting

# Below this squared step length the discrete gradient is the midpoint gradient (the correction term is 0/0).
_TINY_STEP_SQUARED = 1e-300


_RK4_NODES = (0.0, 0.5, 0.5, 1.0)
_RK4_WEIGHTS = (1.0, 2.0, 2.0, 1.0)


def rk4_step(field: Callable, x: jnp.ndarray, h) -> jnp.ndarray:
    """One classic RK4 step of x' = field(x) over h: x + h/6 (k1 + 2 k2 + 2 k3 + k4).

    The four stages run as a 4-iteration loop, so `field` is compiled once, not four times (compile time of a
    NINODE step and of its gradient drops about 4x; the run time is the same)."""
    nodes, weights = jnp.asarray(_RK4_NODES), jnp.asarray(_RK4_WEIGHTS)

    def stage(i, carry):
        k_previous, total = carry
        k = field(x + nodes[i] * h * k_previous)
        return k, total + weights[i] * k

    zero = jnp.zeros_like(x)
    _, total = jax.lax.fori_loop(0, 4, stage, (zero, zero))
    return x + (h / 6.0) * total


def discrete_gradient(potential: Callable, x: jnp.ndarray, x_next: jnp.ndarray) -> jnp.ndarray:
    """Gonzalez's discrete gradient: grad Phi(mid) + [(Phi(x') - Phi(x) - grad Phi(mid).d) / |d|^2] d, d = x' - x.

    Guarantee: discrete_gradient(x, x') . (x' - x) = Phi(x') - Phi(x) (to rounding), and it equals grad Phi(mid)
    when x' = x.
    """
    step = x_next - x
    grad_mid = jax.grad(potential)(0.5 * (x + x_next))
    squared = jnp.sum(step * step)
    degenerate = squared < _TINY_STEP_SQUARED
    safe_squared = jnp.where(degenerate, 1.0, squared)
    mismatch = potential(x_next) - potential(x) - grad_mid @ step
    return grad_mid + jnp.where(degenerate, 0.0, mismatch / safe_squared) * step


def discrete_gradient_step(potential: Callable, structure: Callable, x: jnp.ndarray, h, iterations: int) -> jnp.ndarray:
    """x' = x + h M(mid) discrete_gradient(x, x'), mid = (x + x')/2, M = structure(mid) = J - R (J skew, R >= 0),
    by `iterations` fixed-point sweeps from an explicit Euler guess. Second order (symmetric in x, x').

    Guarantee: Phi(x') - Phi(x) = -h g^T R(mid) g <= 0 for g = discrete_gradient(x, x'), exact up to the fixed-point
    residual (the sweep contracts when h |M| Lip(grad Phi) / 2 < 1).
    """
    guess = x + h * structure(x) @ jax.grad(potential)(x)

    def sweep(_, x_next):
        return x + h * structure(0.5 * (x + x_next)) @ discrete_gradient(potential, x, x_next)

    return jax.lax.fori_loop(0, iterations, sweep, guess)


def implicit_midpoint_hamiltonian_step(structure: jnp.ndarray, hessian: jnp.ndarray, c: jnp.ndarray,
                                       x: jnp.ndarray, h) -> jnp.ndarray:
    """x' solving x' = x + h M (Q (x + x')/2 - c) for M = structure = J - R (J skew, R >= 0) and Q = hessian > 0.

    (I - h M Q / 2) = S Q with S = Q^-1 - h M / 2, whose symmetric part Q^-1 + h R / 2 is positive definite, so
    x' = Q^-1 S^-1 ((I + h M Q / 2) x - h M c) by two inverses of the class plant_sim.linear_algebra inverts without
    pivoting (no LAPACK call in a compiled rollout). Exact for every h > 0."""
    q_inverse = inverse_without_pivoting(hessian)
    rhs = x + h * structure @ (0.5 * hessian @ x - c)
    return q_inverse @ inverse_without_pivoting(q_inverse - 0.5 * h * structure) @ rhs


def spring_tension_discrete_gradient(k_linear, k_cubic, delta, delta_next):
    """f_bar with V(Delta') - V(Delta) = f_bar . (Delta' - Delta) exactly, for V = sum k_l D^2/2 + k_n D^4/4."""
    total = delta + delta_next
    return 0.5 * k_linear * total + 0.25 * k_cubic * total * (delta * delta + delta_next * delta_next)


def chain_discrete_gradient_step(chain: ChainArrays, q, v, force, h, iterations: int = 8):
    """The chain with force held, stepped energy-consistently (docs/model.md §7.5), in (q, v) coordinates (p = M v):

        q' = q + h (v + v')/2,   M v' = M v + h ( -D^T f_bar(Delta, Delta') - c (v + v')/2 + force )

    Guarantee (to the fixed-point residual): H1(q', v') - H1(q, v) = force.(q' - q) - h c.|(v + v')/2|^2.
    """
    def generalised_force(v_next):
        q_next = q + 0.5 * h * (v + v_next)
        tension = spring_tension_discrete_gradient(chain.k_linear, chain.k_cubic, spring_stretch(q),
                                                   spring_stretch(q_next))
        # -D^T tension: mass i is pulled back by spring i and forward by spring i+1 (as plant_sim.dynamics).
        next_tension = jnp.concatenate([tension[1:], jnp.zeros_like(tension[:1])])
        return -tension + next_tension - chain.damping * 0.5 * (v + v_next) + force

    def sweep(_, v_next):
        return v + h * generalised_force(v_next) / chain.masses

    v_next = jax.lax.fori_loop(0, iterations, sweep, v + h * generalised_force(v) / chain.masses)
    return q + 0.5 * h * (v + v_next), v_next
