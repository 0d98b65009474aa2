"""Cholesky factorisation and SPD solves for small matrices of static size, unrolled.

The control tick solves a handful of 3x3 to 7x7 SPD systems per world (task inertia, null-space
projector, wrench estimate). ``jnp.linalg.solve``/``inv``/``cholesky`` lower each to a LAPACK custom
call on CPU, and jaxlib's batched LAPACK kernels split a large batch over XLA's intra-op thread
pool and block a pool thread until the pieces finish: once as many such kernels run side by side
as the pool has threads (2 on a 2-core machine, at a batch of ~1000 worlds), every pool thread
waits and the program hangs. Here every step is elementwise arithmetic (``n^3 / 6`` multiply-adds,
unrolled over the static ``n``), so any batch runs on any backend and vmaps into plain fused loops.

Every function takes arrays with any leading batch dimensions. Like LAPACK, a matrix that is not
positive definite gives NaN (a non-positive pivot), never an exception.
"""
from __future__ import annotations

import jax.numpy as jnp


def cholesky(A: jnp.ndarray) -> jnp.ndarray:
    """Lower-triangular ``L`` with ``A = L L^T``; ``A`` (..., n, n) SPD (only its lower triangle is
    read)."""
    n = A.shape[-1]
    rows = jnp.arange(n)
    cols = []
    for j in range(n):
        v = A[..., :, j]
        for k in range(j):
            v = v - cols[k] * cols[k][..., j:j + 1]
        cols.append(jnp.where(rows >= j, v / jnp.sqrt(v[..., j:j + 1]), 0.0))
    return jnp.stack(cols, axis=-1)


def solve_lower(L: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``X`` with ``L X = B`` (forward substitution); ``L`` (..., n, n) lower, ``B`` (..., n, m)."""
    n = L.shape[-1]
    rows = []
    for i in range(n):
        r = B[..., i, :]
        for k in range(i):
            r = r - L[..., i, k, None] * rows[k]
        rows.append(r / L[..., i, i, None])
    return jnp.stack(rows, axis=-2)


def solve_lower_t(L: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``X`` with ``L^T X = B`` (back substitution); ``L`` (..., n, n) lower, ``B`` (..., n, m)."""
    n = L.shape[-1]
    rows = [None] * n
    for i in reversed(range(n)):
        r = B[..., i, :]
        for k in range(i + 1, n):
            r = r - L[..., k, i, None] * rows[k]
        rows[i] = r / L[..., i, i, None]
    return jnp.stack(rows, axis=-2)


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
