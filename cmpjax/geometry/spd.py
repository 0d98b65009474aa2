"""Symmetric positive-definite matrices S++ (Cartesian stiffness ``K`` [N/m]), shape ``(..., 3, 3)``.

Matrix functions via a 3x3 Jacobi ``eigh`` (:func:`eigh3`; ``f(S) = V f(L) V^T``), the
affine-invariant Riemannian metric (AIRM) exponential/logarithm at a base point (GIPD eq. 10), the
AIRM distance (GIPD eq. 17), Mandel encoding of a symmetric 3x3 (GIPD eq. 10,
``z_K = Mandel(U)``), a validity check, a projection onto S++ with an eigenvalue floor and an
eigenvalue clip to a range.

Gradients
---------
JAX's own ``eigh`` derivative divides by eigenvalue gaps and is NaN at repeated eigenvalues
(e.g. ``K = k I``, or ``A == B`` inside the AIRM distance). Every matrix function here carries a
``custom_jvp`` with the Daleckii-Krein formula ``df(S)[H] = V (F o (V^T H V)) V^T``, where
``F_ij = (f(l_i) - f(l_j)) / (l_i - l_j)`` (a divided difference written in a cancellation-free form
per function) and ``F_ii = f'(l_i)``; it is finite and exact at repeated eigenvalues.
(First-order derivatives only: a second derivative differentiates through ``eigh`` again.)

Input handling
--------------
* Non-symmetric input is symmetrised, ``S -> (S + S^T) / 2``, by every function (the result
  depends only on the symmetric part; gradients flow to the symmetric part).
* :func:`sqrtm`, :func:`inv_sqrtm`, :func:`logm`, :func:`exp_at`, :func:`log_at` and the distances
  need SPD arguments: a non-positive eigenvalue gives NaN (never a silent wrong value). Use
  :func:`is_spd` to build a validity mask and :func:`project_spd` to repair. :func:`expm` accepts any
  symmetric matrix.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from cmpjax._checks import trailing
from cmpjax.geometry.quaternion import _float

_SQRT2 = 2.0 ** 0.5
# Relative gap below which a divided difference switches to its series (log, exp).
_GAP = 1e-3


def _t(S: jnp.ndarray) -> jnp.ndarray:
    return jnp.swapaxes(S, -1, -2)


def _sym(name: str, S) -> jnp.ndarray:
    S = _float(trailing(name, S, (3, 3)))
    return 0.5 * (S + _t(S))


# Cyclic Jacobi sweeps of eigh3 (3 rotations each). Convergence is quadratic: on random and
# degenerate symmetric 3x3s (eigenvalue spread 1e14) the float64 error reaches rounding after 3-4
# sweeps; 5 leaves a margin.
_JACOBI_SWEEPS = 5


def eigh3(S: jnp.ndarray, sweeps: int = _JACOBI_SWEEPS):
    """Eigen-decomposition of symmetric ``(..., 3, 3)`` matrices by cyclic Jacobi rotations.

    Returns eigenvalues ``(..., 3)`` ascending and orthonormal eigenvectors ``(..., 3, 3)`` (columns),
    like ``jnp.linalg.eigh``. Elementwise arithmetic only, so any batch runs on any backend: the GPU
    solver that ``jnp.linalg.eigh`` calls (cuSolver batched Jacobi) refused batches of 3x3 matrices
    on the H100 machine ("invalid value"). Repeated eigenvalues are handled (a rotation with a zero
    off-diagonal is the identity). Differentiate matrix functions through :func:`_spectral`'s
    Daleckii-Krein rule, not through this iteration.
    """
    A = S
    V = jnp.broadcast_to(jnp.eye(3, dtype=S.dtype), S.shape)
    tiny = jnp.finfo(S.dtype).tiny
    for _ in range(sweeps):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq, app, aqq = A[..., p, q], A[..., p, p], A[..., q, q]
            skip = jnp.abs(apq) <= tiny
            theta = (aqq - app) / (2.0 * jnp.where(skip, 1.0, apq))
            t = jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1.0))
            t = jnp.where(skip, 0.0, jnp.where(theta == 0, 1.0, t))
            c = 1.0 / jnp.sqrt(t * t + 1.0)
            sn = t * c
            J = jnp.broadcast_to(jnp.eye(3, dtype=S.dtype), S.shape)
            J = J.at[..., p, p].set(c).at[..., q, q].set(c).at[..., p, q].set(sn).at[..., q, p].set(-sn)
            A = _t(J) @ A @ J
            V = V @ J
    w = jnp.diagonal(A, axis1=-2, axis2=-1)
    order = jnp.argsort(w, axis=-1)
    return jnp.take_along_axis(w, order, -1), jnp.take_along_axis(V, order[..., None, :], -1)


def _reconstruct(V: jnp.ndarray, fw: jnp.ndarray) -> jnp.ndarray:
    return (V * fw[..., None, :]) @ _t(V)


def _spectral(f: Callable, dd: Callable) -> Callable:
    """Symmetric matrix function ``S -> V f(L) V^T`` with a Daleckii-Krein ``custom_jvp``.

    ``dd(a, b)`` must return the divided difference ``(f(a) - f(b)) / (a - b)`` on broadcast
    eigenvalue pairs, finite and equal to ``f'(a)`` at ``a == b`` (including its own safe branch).
    """

    @jax.custom_jvp
    def fn(S):
        w, V = eigh3(S)
        return _reconstruct(V, f(w))

    @fn.defjvp
    def fn_jvp(primals, tangents):
        (S,), (dS,) = primals, tangents
        w, V = eigh3(S)
        F = dd(w[..., :, None], w[..., None, :])
        dT = _t(V) @ (0.5 * (dS + _t(dS))) @ V
        return _reconstruct(V, f(w)), V @ (F * dT) @ _t(V)

    return fn


def _dd_sqrt(a, b):
    return 1.0 / (jnp.sqrt(a) + jnp.sqrt(b))


def _dd_inv_sqrt(a, b):
    sa, sb = jnp.sqrt(a), jnp.sqrt(b)
    return -1.0 / (sa * sb * (sa + sb))


def _dd_log(a, b):
    # log(a/b)/(a-b) = log1p(x)/(x b), x = (a-b)/b; series in x near a == b.
    x = (a - b) / b
    small = jnp.abs(x) < _GAP
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 - x / 2.0 + x * x / 3.0 - x * x * x / 4.0, jnp.log1p(xs) / xs) / b


def _dd_exp(a, b):
    # (e^a - e^b)/(a-b) = e^{(a+b)/2} sinh(y)/y, y = (a-b)/2; series in y near a == b.
    y = 0.5 * (a - b)
    small = jnp.abs(y) < _GAP
    ys = jnp.where(small, 1.0, y)
    y2 = y * y
    return jnp.exp(0.5 * (a + b)) * jnp.where(small, 1.0 + y2 / 6.0 + y2 * y2 / 120.0, jnp.sinh(ys) / ys)


_sqrtm = _spectral(jnp.sqrt, _dd_sqrt)
_inv_sqrtm = _spectral(jax.lax.rsqrt, _dd_inv_sqrt)
_logm = _spectral(jnp.log, _dd_log)
_expm = _spectral(jnp.exp, _dd_exp)


def _dd_relu(a, b):
    d = a - b
    same = d == 0
    quot = (jnp.maximum(a, 0.0) - jnp.maximum(b, 0.0)) / jnp.where(same, 1.0, d)
    return jnp.where(same, (a > 0).astype(a.dtype), quot)


_relu_m = _spectral(lambda w: jnp.maximum(w, 0.0), _dd_relu)


def sqrtm(S) -> jnp.ndarray:
    """Principal square root ``S^(1/2)`` of an SPD matrix ``(..., 3, 3)`` (symmetrised; NaN if not PSD)."""
    return _sqrtm(_sym("S", S))


def inv_sqrtm(S) -> jnp.ndarray:
    """``S^(-1/2)`` of an SPD matrix ``(..., 3, 3)`` (symmetrised; NaN/inf if not SPD)."""
    return _inv_sqrtm(_sym("S", S))


def logm(S) -> jnp.ndarray:
    """Principal matrix logarithm of an SPD matrix ``(..., 3, 3)``, a symmetric matrix (NaN if not SPD)."""
    return _logm(_sym("S", S))


def expm(S) -> jnp.ndarray:
    """Matrix exponential of a symmetric matrix ``(..., 3, 3)`` (symmetrised), an SPD matrix."""
    return _expm(_sym("S", S))


def _congruence(A: jnp.ndarray, X: jnp.ndarray) -> jnp.ndarray:
    """``A X A`` for symmetric ``A``, re-symmetrised against round-off."""
    Y = A @ X @ A
    return 0.5 * (Y + _t(Y))


def exp_at(base, U) -> jnp.ndarray:
    """AIRM exponential ``Exp_B(U) = B^(1/2) expm(B^(-1/2) U B^(-1/2)) B^(1/2)`` (GIPD eq. 10).

    ``base`` B: SPD ``(..., 3, 3)``; ``U``: symmetric tangent vector ``(..., 3, 3)`` in the units of B.
    Both are symmetrised. Returns an SPD matrix ``(..., 3, 3)``; ``Exp_B(0) = B``.
    """
    B = _sym("base", base)
    U = _sym("U", U)
    Bh, Bih = _sqrtm(B), _inv_sqrtm(B)
    return _congruence(Bh, _expm(_congruence(Bih, U)))


def log_at(base, K) -> jnp.ndarray:
    """AIRM logarithm ``Log_B(K) = B^(1/2) logm(B^(-1/2) K B^(-1/2)) B^(1/2)`` (GIPD eq. 10).

    ``base`` B and ``K``: SPD ``(..., 3, 3)`` (symmetrised). Returns the symmetric tangent vector
    ``U`` ``(..., 3, 3)`` with ``exp_at(B, U) == K``; its Mandel vector is ``z_K`` of GIPD eq. 10.
    """
    B = _sym("base", base)
    K = _sym("K", K)
    Bh, Bih = _sqrtm(B), _inv_sqrtm(B)
    return _congruence(Bh, _logm(_congruence(Bih, K)))


def airm_distance_sq(A, B) -> jnp.ndarray:
    """Squared AIRM distance ``||logm(A^(-1/2) B A^(-1/2))||_F^2`` (GIPD eq. 17), shape ``(...)``.

    Dimensionless (log of eigenvalue ratios); symmetric in A, B and invariant under
    ``A, B -> W A W^T, W B W^T``. Gradient finite at ``A == B`` (repeated eigenvalue 1).
    """
    Ai = _inv_sqrtm(_sym("A", A))
    L = _logm(_congruence(Ai, _sym("B", B)))
    return jnp.sum(L * L, axis=(-2, -1))


def airm_distance(A, B) -> jnp.ndarray:
    """AIRM distance ``sqrt(airm_distance_sq(A, B))`` (GIPD eq. 17), shape ``(...)``; gradient 0 at A == B."""
    d2 = airm_distance_sq(A, B)
    pos = d2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0 * d2)  # NaN propagates


def to_mandel(S) -> jnp.ndarray:
    """Mandel vector ``(..., 6) = [S11, S22, S33, sqrt2 S23, sqrt2 S13, sqrt2 S12]`` of ``(..., 3, 3)``.

    ``S`` is symmetrised (off-diagonals use ``(S_ij + S_ji) / 2``); the map is an isometry,
    ``|to_mandel(S)|_2 == |S|_F`` for symmetric S. GIPD eq. 10 (``z_K = Mandel(U)``).
    """
    S = _sym("S", S)
    return jnp.stack(
        [S[..., 0, 0], S[..., 1, 1], S[..., 2, 2],
         _SQRT2 * S[..., 1, 2], _SQRT2 * S[..., 0, 2], _SQRT2 * S[..., 0, 1]],
        axis=-1,
    )


def from_mandel(v) -> jnp.ndarray:
    """Inverse of :func:`to_mandel`: ``(..., 6)`` -> symmetric ``(..., 3, 3)``."""
    v = _float(trailing("v", v, (6,)))
    a, b, c = v[..., 0], v[..., 1], v[..., 2]
    d, e, f = (v[..., i] / _SQRT2 for i in (3, 4, 5))
    return jnp.stack(
        [jnp.stack([a, f, e], -1), jnp.stack([f, b, d], -1), jnp.stack([e, d, c], -1)], axis=-2
    )


def is_spd(K, eig_min: float = 0.0, sym_tol: float = 1e-5) -> jnp.ndarray:
    """Validity mask ``(...)`` bool: finite, symmetric and smallest eigenvalue ``> eig_min``.

    Symmetry test: ``max|K - K^T| <= sym_tol * max(1, max|K|)`` (relative). Usable inside ``jit``
    to gate a command (never raises on data).
    """
    K = _float(trailing("K", K, (3, 3)))
    finite = jnp.all(jnp.isfinite(K), axis=(-2, -1))
    Kf = jnp.where(finite[..., None, None], K, jnp.eye(3, dtype=K.dtype))
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(Kf), axis=(-2, -1)))
    sym = jnp.max(jnp.abs(Kf - _t(Kf)), axis=(-2, -1)) <= sym_tol * scale
    lam_min = eigh3(0.5 * (Kf + _t(Kf)))[0][..., 0]
    return finite & sym & (lam_min > eig_min)


def project_spd(K, eig_floor: float) -> jnp.ndarray:
    """Nearest (Frobenius) symmetric matrix with all eigenvalues ``>= eig_floor``: ``V max(L, floor) V^T``.

    Computed as ``P(K - floor I) + floor I`` with ``P`` the projection onto PSD matrices.

    ``K`` ``(..., 3, 3)`` is symmetrised first; ``eig_floor`` (> 0 for SPD output, same units as K)
    may be a traced scalar or broadcast ``(...)``. Non-finite input stays non-finite (check with
    :func:`is_spd`). Differentiable (Daleckii-Krein; gradient 0 through clamped eigenvalues).
    """
    S = _sym("K", K)
    floor = jnp.asarray(eig_floor, S.dtype)[..., None, None] * jnp.eye(3, dtype=S.dtype)
    return _relu_m(S - floor) + floor


def clip_spd(K, eig_lo, eig_hi) -> jnp.ndarray:
    """``V clip(L, eig_lo, eig_hi) V^T``: every eigenvalue of ``K`` moved into ``[eig_lo, eig_hi]``,
    eigenvectors kept (a stiffness bounded to a range, its principal axes unchanged).

    ``K`` ``(..., 3, 3)`` is symmetrised; ``0 < eig_lo <= eig_hi`` (same units as K; traced scalars
    or broadcast ``(...)`` allowed). Computed as :func:`project_spd` to the floor, then the mirrored
    projection ``hi I - P(hi I - K)`` to the ceiling (same eigenvectors). Non-finite input stays
    non-finite. Differentiable (gradient 0 through clipped eigenvalues).
    """
    S = project_spd(K, eig_lo)
    ceil = jnp.asarray(eig_hi, S.dtype)[..., None, None] * jnp.eye(3, dtype=S.dtype)
    return ceil - _relu_m(ceil - S)
