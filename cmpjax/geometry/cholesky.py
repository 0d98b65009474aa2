"""Cholesky factorisation and SPD solves for small matrices, in plain JAX arithmetic (no LAPACK).

The control tick solves a handful of 3x3 to 7x7 SPD systems per world (task inertia, null-space
projector, wrench estimate). ``jnp.linalg.solve``/``inv``/``cholesky`` lower each to a LAPACK custom
call on CPU, and jaxlib's batched LAPACK kernels split a large batch over XLA's intra-op thread
pool and block a pool thread until the pieces finish: once as many such kernels run side by side
as the pool has threads (2 on a 2-core machine, at a batch of ~1000 worlds), every pool thread
waits and the program hangs. Here every step is plain arithmetic in an ``n``-step ``fori_loop``
(one column or row per step: small compiles, no custom call), so any batch runs on any backend.

Every function takes arrays with any leading batch dimensions. Like LAPACK, a matrix that is not
positive definite gives NaN (a non-positive pivot), never an exception.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def cholesky(A: jnp.ndarray) -> jnp.ndarray:
    """Lower-triangular ``L`` with ``A = L L^T``; ``A`` (..., n, n) SPD (only its lower triangle is
    read). Column ``j``: ``v = A[:, j] - L L[j]^T`` over the columns done so far, ``L[:, j] = v / sqrt(v_j)``
    on rows ``>= j``."""
    n = A.shape[-1]
    rows = jnp.arange(n)

    def column(j, L):
        v = A[..., :, j] - jnp.einsum("...ik,...k->...i", L, L[..., j, :])
        col = jnp.where(rows >= j, v / jnp.sqrt(v[..., j, None]), 0.0)
        return L.at[..., :, j].set(col)

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(A))


def solve_lower(L: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``X`` with ``L X = B`` (forward substitution); ``L`` (..., n, n) lower, ``B`` (..., n, m)."""
    def row(i, X):      # rows >= i of X are still zero
        r = B[..., i, :] - jnp.einsum("...k,...km->...m", L[..., i, :], X)
        return X.at[..., i, :].set(r / L[..., i, i, None])

    return jax.lax.fori_loop(0, L.shape[-1], row, _solution_zeros(L, B))


def solve_lower_t(L: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``X`` with ``L^T X = B`` (back substitution); ``L`` (..., n, n) lower, ``B`` (..., n, m)."""
    n = L.shape[-1]

    def row(t, X):      # i = n-1 .. 0; rows <= i of X are still zero
        i = n - 1 - t
        r = B[..., i, :] - jnp.einsum("...k,...km->...m", L[..., :, i], X)
        return X.at[..., i, :].set(r / L[..., i, i, None])

    return jax.lax.fori_loop(0, n, row, _solution_zeros(L, B))


def _solution_zeros(L, B):
    """Zeros shaped like the solution of ``L X = B`` (batch dimensions broadcast)."""
    return jnp.zeros(jnp.broadcast_shapes(L.shape[:-2], B.shape[:-2]) + B.shape[-2:], B.dtype)


def spd_solve(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``A^-1 B`` for SPD ``A`` (..., n, n); ``B`` (..., n) or (..., n, m), shaped like the result."""
    if B.ndim == A.ndim - 1:
        return spd_solve(A, B[..., None])[..., 0]
    L = cholesky(A)
    return solve_lower_t(L, solve_lower(L, B))


def spd_inv(A: jnp.ndarray) -> jnp.ndarray:
    """``A^-1`` (..., n, n) for SPD ``A``, symmetrised."""
    n = A.shape[-1]
    X = spd_solve(A, jnp.broadcast_to(jnp.eye(n, dtype=A.dtype), A.shape))
    return 0.5 * (X + jnp.swapaxes(X, -1, -2))
