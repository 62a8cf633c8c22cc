"""Dense inverses and solves in plain JAX operations, with no LAPACK call (docs/performance.md, "A hang at n = 30").

jaxlib 0.10.2's LAPACK kernels (`lapack_dtrsm_ffi` and its kin), when XLA batches them inside a vmapped scan
(`ParallelBatchMap`), sometimes wait forever on XLA's CPU thread pool: the training gradient at n >= 30 never
returned in some runs. Every matrix the project inverts inside a compiled loop is of one kind, so this module does it
with Gauss-Jordan elimination in `lax.fori_loop` instead: matmuls, divisions and dynamic slices only. The one
spectral norm a training step takes (the linear NI controller's output scaling) is bounded from above by repeated
squaring instead of an SVD.

The kind: every leading principal submatrix is invertible without row exchanges. That holds for a symmetric positive
definite matrix (a mass matrix M(q), M + h diag(damping)) and for a matrix whose symmetric part is positive
definite (I + Z in the Cayley map, with Z's symmetric part V^T V >= 0): each leading block inherits the property, so
its pivot is positive (SPD) or its determinant nonzero (positive real part). For these classes elimination without
pivoting is backward stable, like Cholesky. A matrix outside the class may need row exchanges, which this module
never does (a zero pivot gives inf/nan), so it is called on the two classes above only.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def _eliminate(augmented: jnp.ndarray, size: int) -> jnp.ndarray:
    """Gauss-Jordan on [A | B] (A: size x size) without row exchanges: returns [I | A^-1 B]."""
    def pivot_on(k, m):
        row = m[k] / m[k, k]
        column = m[:, k].at[k].set(0.0)
        return (m - jnp.outer(column, row)).at[k].set(row)

    return jax.lax.fori_loop(0, size, pivot_on, augmented)


@jax.custom_jvp
def inverse_without_pivoting(a: jnp.ndarray) -> jnp.ndarray:
    """A^-1 for a square A whose symmetric part is positive definite, or A symmetric positive definite, matching
    jnp.linalg.inv to rounding (errors ~1e-14 relative for well-conditioned A; test/test_lapack_free.py). No LAPACK
    call in its value or its derivatives: d(A^-1) = -A^-1 dA A^-1 (custom JVP, linear in dA, so reverse mode and
    vmap need no LAPACK either)."""
    size = a.shape[-1]
    if a.ndim != 2 or a.shape[0] != size:
        raise ValueError(f'inverse_without_pivoting: expected a square matrix, got shape {a.shape}')
    augmented = jnp.concatenate([a, jnp.eye(size, dtype=a.dtype)], axis=1)
    return _eliminate(augmented, size)[:, size:]


@inverse_without_pivoting.defjvp
def _inverse_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    inverse = inverse_without_pivoting(a)
    return inverse, -inverse @ da @ inverse


def solve_positive_definite(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """x with A x = b for a symmetric positive definite A (as jax.scipy.linalg.cho_solve(cho_factor(A), b), to
    rounding), through inverse_without_pivoting: no LAPACK call, differentiable in A and b."""
    return inverse_without_pivoting(a) @ b


SQUARINGS = 32


def spectral_norm_bound(w: jnp.ndarray) -> jnp.ndarray:
    """An upper bound on |w|_2 (the largest singular value) above it by a factor multiplicity^(2^-34) at most, the
    multiplicity of the largest singular value (< 1 + 6e-10 for any rank below 10^4), with no SVD: for G = w^T w,
    lambda_max(G)^(2^k) = lambda_max(G^(2^k)) <= |G^(2^k)|_F, computed by SQUARINGS normalised squarings (each
    Frobenius norm folded into the bound as it goes, so nothing overflows). A relative 1e-12 is added against
    rounding, so the bound holds in floating point too. Differentiable; the zero matrix gives 0."""
    gram = w.T @ w if w.shape[0] >= w.shape[-1] else w @ w.T
    floor = jnp.finfo(w.dtype).tiny

    def square(k, carry):
        matrix, log_bound = carry
        norm = jnp.maximum(jnp.sqrt(jnp.sum(matrix * matrix)), floor)
        return (matrix / norm) @ (matrix / norm), log_bound + jnp.log(norm) / 2.0 ** k

    _, log_bound = jax.lax.fori_loop(0, SQUARINGS + 1, square, (gram, jnp.zeros((), w.dtype)))
    return jnp.sqrt(jnp.exp(log_bound)) * (1.0 + 1e-12)
