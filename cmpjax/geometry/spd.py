"""Symmetric positive-definite matrices S++ (Cartesian stiffness ``K`` [N/m]), shape ``(..., 3, 3)``.

Matrix functions via a 3x3 Jacobi ``eigh`` (:func:`eigh3`; ``f(S) = V f(L) V^T``), a closed-form
matrix exponential (:func:`expm`, no eigenvectors), the affine-invariant Riemannian metric (AIRM)
exponential/logarithm at a base point (GIPD eq. 10), the AIRM distance (GIPD eq. 17), Mandel encoding
of a symmetric 3x3 (GIPD eq. 10, ``z_K = Mandel(U)``), a validity check, a projection onto S++ with
an eigenvalue floor and an eigenvalue clip to a range.

Exponential
-----------
``expm(S) = X X^T`` with ``X = exp(S/2)`` from its three eigenvalues alone: the eigenvalues of
``S/2`` in closed form (Smith's trigonometric solution of the characteristic cubic), then the
Newton interpolation ``exp(A) = e^l1 I + f[l1,l2] (A - l1 I) + f[l1,l2,l3] (A - l1 I)(A - l2 I)``
(evaluated re-centred at ``tr(A)/3``) with the divided differences of ``exp`` written without
cancellation (``expm1``; a series below a spread of 1e-3, where the last term is multiplied by at
most the squared spread). Interpolating at eigenvalues that are off by ``d`` moves the result by
``O(d)`` for separated eigenvalues and by ``O(d^2)`` for a (near-)repeated pair, so the closed
form's weakness there (``sqrt(eps)`` eigenvalue error at a double root) costs nothing visible; the
Gram form ``X X^T`` makes the result PSD up to rounding, as ``V e^L V^T`` is. Against a float64
LAPACK ``eigh`` reference it is as accurate as the Jacobi route or better (float64 ~1e-15, float32
~5e-7 relative, ``tests/test_geometry_spd_expm.py``) at 1/12-1/19 of its cost on CPU
(``benchmarks/bench_primitives.py``). :func:`exp_at` whitens with the Cholesky factor ``B = L L^T``
(``Exp_B(U) = L expm(L^-1 U L^-T) L^T``; equal to the ``B^(1/2)`` form because the AIRM exponential
is invariant under ``B^(1/2) -> B^(1/2) R``) and returns ``(L X)(L X)^T``.

Forward values are elementwise arithmetic on the entries (broadcast products, no LAPACK), so any
batch runs on any backend and XLA's CPU backend fuses and vectorises it; tangent maps use ``@``.

Gradients
---------
JAX's own ``eigh`` derivative divides by eigenvalue gaps and is NaN at repeated eigenvalues
(e.g. ``K = k I``, or ``A == B`` inside the AIRM distance). Every matrix function here carries a
``custom_jvp`` with the Daleckii-Krein formula ``df(S)[H] = V (F o (V^T H V)) V^T``, where
``F_ij = (f(l_i) - f(l_j)) / (l_i - l_j)`` (a divided difference written in a cancellation-free form
per function) and ``F_ii = f'(l_i)``; it is finite and exact at repeated eigenvalues. The
exponential's rule takes its eigenvectors from :func:`eigh3`; :func:`exp_at`'s dependence on the
base goes through the Cholesky factor by ordinary autodiff (no eigenvalue gaps).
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

import math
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


# 3x3 products as broadcast multiply-adds, for primal values (forward only): XLA's CPU backend fuses
# and vectorises them with their neighbours, where a batched dot_general is a separate pass. What is
# differentiated uses ``@`` instead (the transpose of these is slow; see :func:`_dk`).
def _mm(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``A @ B`` for ``(..., 3, 3)`` (broadcast batch axes)."""
    return sum(A[..., :, k, None] * B[..., None, k, :] for k in range(3))


def _mmt(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``A @ B^T`` for ``(..., 3, 3)``."""
    return sum(A[..., :, k, None] * B[..., None, :, k] for k in range(3))


def _mtm(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """``A^T @ B`` for ``(..., 3, 3)``."""
    return sum(A[..., k, :, None] * B[..., k, None, :] for k in range(3))


def _gram(G: jnp.ndarray) -> jnp.ndarray:
    """``G G^T``, symmetric by construction."""
    return _mmt(G, G)


# The six distinct entries of a symmetric 3x3, in this order.
_IDX = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def _entries(S: jnp.ndarray):
    """``(s00, s11, s22, s01, s02, s12)`` of a symmetric ``(..., 3, 3)``."""
    return tuple(S[..., i, j] for i, j in _IDX)


def _from_entries(s00, s11, s22, s01, s02, s12) -> jnp.ndarray:
    return jnp.stack([jnp.stack([s00, s01, s02], -1), jnp.stack([s01, s11, s12], -1),
                      jnp.stack([s02, s12, s22], -1)], axis=-2)


# Cyclic Jacobi sweeps of eigh3 (3 rotations each). Convergence is quadratic: on random and
# degenerate symmetric 3x3s (eigenvalue spread 1e14) the float64 error reaches rounding after 3-4
# sweeps; 5 leaves a margin.
_JACOBI_SWEEPS = 5


def _jacobi_sweep(state, tiny):
    """One cyclic sweep (pairs 01, 02, 12) on the entries ``(a00, a11, a22, a01, a02, a12)`` and the
    accumulated rotation ``V`` (row-major, 9 entries). A rotation whose pivot is at most ``tiny`` is
    skipped (it would move the eigenvalues by less than rounding; skipping also keeps the converged
    off-diagonals out of the denormal range, where float32 arithmetic is ~100x slower on x86)."""
    a = [[None] * 3 for _ in range(3)]
    a[0][0], a[1][1], a[2][2], a[0][1], a[0][2], a[1][2] = state[:6]
    a[1][0], a[2][0], a[2][1] = a[0][1], a[0][2], a[1][2]
    V = [list(state[6 + 3 * i: 9 + 3 * i]) for i in range(3)]
    for p, q, r in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
        apq, app, aqq = a[p][q], a[p][p], a[q][q]
        skip = jnp.abs(apq) <= tiny
        theta = (aqq - app) / (2.0 * jnp.where(skip, 1.0, apq))
        t = 1.0 / (theta + jnp.where(theta < 0, -1.0, 1.0) * jnp.sqrt(theta * theta + 1.0))
        t = jnp.where(skip, 0.0, t)                    # tan of the rotation angle, |t| <= 1
        c = jax.lax.rsqrt(t * t + 1.0)
        s = t * c
        a[p][p], a[q][q] = app - t * apq, aqq + t * apq
        a[p][q] = a[q][p] = jnp.zeros_like(apq)
        arp, arq = a[r][p], a[r][q]
        a[r][p] = a[p][r] = c * arp - s * arq
        a[r][q] = a[q][r] = s * arp + c * arq
        for k in range(3):
            vkp, vkq = V[k][p], V[k][q]
            V[k][p], V[k][q] = c * vkp - s * vkq, s * vkp + c * vkq
    return (a[0][0], a[1][1], a[2][2], a[0][1], a[0][2], a[1][2]) + tuple(V[0] + V[1] + V[2])


def eigh3(S: jnp.ndarray, sweeps: int = _JACOBI_SWEEPS):
    """Eigen-decomposition of symmetric ``(..., 3, 3)`` matrices by cyclic Jacobi rotations.

    Returns eigenvalues ``(..., 3)`` ascending and orthonormal eigenvectors ``(..., 3, 3)`` (columns),
    like ``jnp.linalg.eigh``. Elementwise arithmetic only, so any batch runs on any backend: the GPU
    solver that ``jnp.linalg.eigh`` calls (cuSolver batched Jacobi) refused batches of 3x3 matrices
    on the H100 machine ("invalid value"). Repeated eigenvalues are handled (a rotation with a zero
    off-diagonal is the identity). Differentiate matrix functions through :func:`_spectral`'s
    Daleckii-Krein rule, not through this iteration.

    The sweeps run in a ``fori_loop``: unrolled, XLA's CPU fusion recomputes the rotation chains
    inside every consumer and the cost grows ~3x per sweep.
    """
    ent = _entries(0.5 * (S + _t(S)))
    scale = jnp.maximum(jnp.maximum(jnp.maximum(jnp.abs(ent[0]), jnp.abs(ent[1])), jnp.abs(ent[2])),
                        jnp.maximum(jnp.maximum(jnp.abs(ent[3]), jnp.abs(ent[4])), jnp.abs(ent[5])))
    tiny = jnp.maximum(scale * jnp.finfo(S.dtype).eps ** 2, jnp.finfo(S.dtype).tiny)
    one, zero = jnp.ones_like(ent[0]), jnp.zeros_like(ent[0])
    state = ent + (one, zero, zero, zero, one, zero, zero, zero, one)
    state = jax.lax.fori_loop(0, sweeps, lambda _, st: _jacobi_sweep(st, tiny), state)
    w = list(state[:3])
    V = [[state[6 + 3 * i + k] for i in range(3)] for k in range(3)]   # V[k]: column k (eigenvector)
    for i, j in ((0, 1), (1, 2), (0, 1)):          # sorting network, ascending
        swap = w[j] < w[i]
        w[i], w[j] = jnp.where(swap, w[j], w[i]), jnp.where(swap, w[i], w[j])
        V[i], V[j] = ([jnp.where(swap, b, a) for a, b in zip(V[i], V[j])],
                      [jnp.where(swap, a, b) for a, b in zip(V[i], V[j])])
    return _keep(jnp.stack(w, -1)), _keep(jnp.stack([jnp.stack(col, -1) for col in V], -1))


def _reconstruct(V: jnp.ndarray, fw: jnp.ndarray) -> jnp.ndarray:
    """``V diag(fw) V^T``."""
    return _mmt(V * fw[..., None, :], V)


def _dk(V: jnp.ndarray, F: jnp.ndarray, dS: jnp.ndarray) -> jnp.ndarray:
    """Daleckii-Krein tangent ``V (F o (V^T sym(dS) V)) V^T``.

    Tangent maps use ``@``: reverse mode transposes them, and the transpose of the broadcast
    products (:func:`_mm`) is ~10x slower on CPU than that of a batched ``dot_general``.
    """
    dT = _t(V) @ (0.5 * (dS + _t(dS))) @ V
    return V @ (F * dT) @ _t(V)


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
        return _reconstruct(V, f(w)), _dk(V, dd(w[..., :, None], w[..., None, :]), dS)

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


# ---------------------------------------------------------------- closed-form exponential
def eigvalsh3(S: jnp.ndarray):
    """Eigenvalues of symmetric ``(..., 3, 3)`` in closed form (Smith 1961), ascending, ``(..., 3)``.

    ``l = q + 2 p cos(phi + 2 pi k / 3)`` with ``q = tr(S)/3``, ``p = |S - q I|_F / sqrt(6)``,
    ``cos(3 phi) = det((S - q I)/p) / 2``. Absolute error ``~eps |S|`` for separated eigenvalues; a
    (nearly) double eigenvalue comes out split by up to ``~sqrt(eps) p`` (the cubic's double root),
    which :func:`expm`'s interpolation absorbs to second order. Use :func:`eigh3` where eigenvalues
    themselves matter. Not differentiable at repeated eigenvalues.
    """
    S = 0.5 * (S + _t(S))
    q, l1, l2, l3 = _eig_closed(_entries(S))
    return jnp.stack([l1, l2, l3], -1)


# asin(z) = z h(z^2), h(u) = sum_k C(2k, k) / (4^k (2k + 1)) u^k; for z <= 1/2 (u <= 1/4) the terms
# fall ~4x each: 10 terms reach float32 rounding, 23 float64 (measured: 1 ulp in float64).
_ASIN_SERIES = tuple(math.comb(2 * k, k) / 4 ** k / (2 * k + 1) for k in range(23))


def _acos(r):
    """``arccos(r)`` for ``r`` in [-1, 1] by the asin series on [0, 1/2] (fdlibm's reduction:
    ``acos(x) = pi/2 - asin(x)`` for ``x <= 1/2``, ``2 asin(sqrt((1 - x)/2))`` above). XLA's CPU
    ``atan2``/``acos`` are scalar library calls, ~40x the cost of ``exp``; this is vectorised."""
    n = 10 if jnp.finfo(r.dtype).bits <= 32 else len(_ASIN_SERIES)
    x = jnp.abs(r)
    small = x <= 0.5
    z = jnp.where(small, x, jnp.sqrt((1.0 - x) * 0.5))
    u = z * z
    h = jnp.full_like(u, _ASIN_SERIES[n - 1])
    for c in reversed(_ASIN_SERIES[:n - 1]):
        h = h * u + c
    a = z * h
    a = jnp.where(small, 0.5 * math.pi - a, 2.0 * a)
    return jnp.where(r < 0, math.pi - a, a)


def _keep(x):
    """``x`` itself (finite, inf and NaN alike), computed once: XLA's CPU fusion copies cheap
    elementwise producers (cos, sin, multiply-add chains) into every consumer, so a value that feeds
    many expensive ops is recomputed in each; a division by a data-dependent 1 is not duplicated."""
    return x / jnp.where(x == x, 1.0, x)


def _eig_closed(ent):
    a00, a11, a22, a01, a02, a12 = ent
    q = (a00 + a11 + a22) * (1.0 / 3.0)
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)
    p = jnp.sqrt(p2 * (1.0 / 6.0))
    pos = p > 0
    ip = 1.0 / jnp.where(pos, p, 1.0)
    c00, c11, c22, c01, c02, c12 = b00 * ip, b11 * ip, b22 * ip, a01 * ip, a02 * ip, a12 * ip
    det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    r = jnp.clip(0.5 * det, -1.0, 1.0)
    phi = _keep(_acos(r) * (1.0 / 3.0))              # in [0, pi/3]
    cp, sp = jnp.cos(phi), jnp.sin(phi)
    p = jnp.where(pos, p, 0.0)                       # S = q I (NaN entries still reach the output)
    l3 = q + 2.0 * p * cp
    l1 = q - p * (cp + math.sqrt(3.0) * sp)          # 2 p cos(phi + 2 pi / 3)
    l2 = jnp.clip(3.0 * q - l1 - l3, l1, l3)
    return q, l1, l2, l3


def _exp_coeffs(ent):
    """``exp(A) = c0 I + c1 (A - q I) + c2 (A - q I)^2`` for symmetric ``A`` given by its entries.

    From the Newton form on the closed-form eigenvalues ``l1 <= l2 <= l3``:
    ``exp(A) = e^l1 I + f12 (A - l1) + f123 (A - l1)(A - l2)`` with ``f12 = f[l1, l2]``,
    ``f123 = f[l1, l2, l3]`` (divided differences of exp), re-centred at ``q = tr(A)/3``. ``f12`` and
    ``f23`` use ``expm1`` (no cancellation, no overflow of ``e^l2 / (l2 - l1)``); ``f123`` is their
    difference quotient, or its series about ``l2`` when the spread ``l3 - l1 < 1e-3`` (its term is
    then multiplied by at most the squared spread). Each coefficient ends in a division, so XLA keeps
    it in one buffer instead of recomputing the eigenvalues inside every consumer.
    """
    ent = tuple(_keep(x) for x in ent)
    q, l1, l2, l3 = (_keep(x) for x in _eig_closed(ent))
    d12, d23, w = l2 - l1, l3 - l2, l3 - l1
    e2, e3 = jnp.exp(l2), jnp.exp(l3)
    em12, em23 = jnp.expm1(-d12), jnp.expm1(-d23)
    e1 = e2 + e2 * em12
    g12, g23 = d12 > 0, d23 > 0
    f12 = e2 * jnp.where(g12, -em12 / jnp.where(g12, d12, 1.0), 1.0)          # (e2 - e1) / d12
    f23 = e3 * jnp.where(g23, -em23 / jnp.where(g23, d23, 1.0), 1.0)          # (e3 - e2) / d23
    small = w < _GAP
    x1, x3 = -d12, d23
    h1 = x1 + x3
    series = e2 * (0.5 + h1 / 6.0 + (x1 * x1 + x1 * x3 + x3 * x3) / 24.0 + h1 * (x1 * x1 + x3 * x3) / 120.0)
    num = jnp.where(small, series, f23 - f12)
    den = jnp.where(small, 1.0, w)                   # f123 = num / den
    m1, m2 = l1 - q, l2 - q
    c2 = num / den
    c1 = (f12 * den - num * (m1 + m2)) / den
    c0 = ((e1 - f12 * m1) * den + num * (m1 * m2)) / den
    return q, c0, c1, c2


def _exp_half_closed(S: jnp.ndarray) -> jnp.ndarray:
    """``exp(S / 2)`` of a symmetric ``(..., 3, 3)`` in closed form (see :func:`_exp_coeffs`)."""
    H = 0.5 * S
    q, c0, c1, c2 = _exp_coeffs(_entries(H))
    I = jnp.eye(3, dtype=S.dtype)
    Bc = H - q[..., None, None] * I
    return c0[..., None, None] * I + c1[..., None, None] * Bc + c2[..., None, None] * _mm(Bc, Bc)


def _dd_exp_half(a, b):
    # divided difference of x -> exp(x / 2)
    return 0.5 * _dd_exp(0.5 * a, 0.5 * b)


@jax.custom_jvp
def _exp_half(S):
    return _exp_half_closed(S)


@_exp_half.defjvp
def _exp_half_jvp(primals, tangents):
    (S,), (dS,) = primals, tangents
    w, V = eigh3(S)
    return _exp_half_closed(S), _dk(V, _dd_exp_half(w[..., :, None], w[..., None, :]), dS)


@jax.custom_jvp
def _expm(S):
    return _gram(_exp_half_closed(S))


@_expm.defjvp
def _expm_jvp(primals, tangents):
    (S,), (dS,) = primals, tangents
    X, dX = jax.jvp(_exp_half, (S,), (dS,))
    dXXt = dX @ X
    return _gram(X), dXXt + _t(dXXt)                # d(X X^T), X symmetric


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
    """Matrix exponential of a symmetric matrix ``(..., 3, 3)`` (symmetrised), an SPD matrix.

    Closed form ``X X^T``, ``X = exp(S/2)`` from the eigenvalues alone (module docstring); gradients
    by the Daleckii-Krein rule.
    """
    return _expm(_sym("S", S))


def _congruence(A: jnp.ndarray, X: jnp.ndarray) -> jnp.ndarray:
    """``A X A`` for symmetric ``A``, re-symmetrised against round-off."""
    Y = A @ X @ A
    return 0.5 * (Y + _t(Y))


def _cholesky3(B: jnp.ndarray):
    """Lower Cholesky factor ``L`` (``B = L L^T``) of SPD ``(..., 3, 3)`` and ``L^-1``, in closed form.

    NaN where ``B`` is not SPD (a non-positive pivot). Differentiable by ordinary autodiff.
    """
    b00, b11, b22, b01, b02, b12 = _entries(B)
    l00 = jnp.sqrt(b00)
    l10, l20 = b01 / l00, b02 / l00
    l11 = jnp.sqrt(b11 - l10 * l10)
    l21 = (b12 - l20 * l10) / l11
    l22 = jnp.sqrt(b22 - l20 * l20 - l21 * l21)
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    j10 = -l10 * i00 * i11
    j21 = -l21 * i11 * i22
    j20 = -(l20 * i00 + l21 * j10) * i22
    z = jnp.zeros_like(l00)
    L = jnp.stack([jnp.stack([l00, z, z], -1), jnp.stack([l10, l11, z], -1), jnp.stack([l20, l21, l22], -1)], -2)
    Li = jnp.stack([jnp.stack([i00, z, z], -1), jnp.stack([j10, i11, z], -1), jnp.stack([j20, j21, i22], -1)], -2)
    return L, Li


def exp_at(base, U) -> jnp.ndarray:
    """AIRM exponential ``Exp_B(U) = B^(1/2) expm(B^(-1/2) U B^(-1/2)) B^(1/2)`` (GIPD eq. 10).

    ``base`` B: SPD ``(..., 3, 3)``; ``U``: symmetric tangent vector ``(..., 3, 3)`` in the units of B.
    Both are symmetrised. Returns an SPD matrix ``(..., 3, 3)``; ``Exp_B(0) = B``.

    Computed as ``L expm(L^-1 U L^-T) L^T = G G^T``, ``G = L exp(L^-1 U L^-T / 2)``, with the
    Cholesky factor ``B = L L^T`` (the same map: ``L = B^(1/2) R`` with ``R`` orthogonal). Only
    :func:`_cholesky3` depends on the base, so a base broadcast over a horizon
    (``base (..., 1, 3, 3)``, ``U (..., T, 3, 3)``) is factored once per horizon.
    """
    return _exp_at(_sym("base", base), _sym("U", U))


@jax.custom_jvp
def _exp_at(B, U):
    L, Li = _cholesky3(B)
    M = _mmt(_mm(Li, U), Li)
    return _gram(_mm(L, _exp_half_closed(0.5 * (M + _t(M)))))


def _exp_at_differentiable(B, U):
    """:func:`_exp_at` with ``@`` products (fast to transpose) and the Daleckii-Krein ``_exp_half``."""
    L, Li = _cholesky3(B)
    M = Li @ U @ _t(Li)
    G = L @ _exp_half(0.5 * (M + _t(M)))
    return G @ _t(G)


@_exp_at.defjvp
def _exp_at_jvp(primals, tangents):
    return jax.jvp(_exp_at_differentiable, primals, tangents)


def log_at(base, K) -> jnp.ndarray:
    """AIRM logarithm ``Log_B(K) = B^(1/2) logm(B^(-1/2) K B^(-1/2)) B^(1/2)`` (GIPD eq. 10).

    ``base`` B and ``K``: SPD ``(..., 3, 3)`` (symmetrised). Returns the symmetric tangent vector
    ``U`` ``(..., 3, 3)`` with ``exp_at(B, U) == K``; its Mandel vector is ``z_K`` of GIPD eq. 10.
    """
    B = _sym("base", base)
    K = _sym("K", K)
    Bh, Bih = _sqrtm(B), _inv_sqrtm(B)
    return _congruence(Bh, _logm(_congruence(Bih, K)))


def airm_distance_sq(A, B, eig_floor: float | None = None, eig_ceil: float | None = None) -> jnp.ndarray:
    """Squared AIRM distance ``||logm(A^(-1/2) B A^(-1/2))||_F^2`` (GIPD eq. 17), shape ``(...)``.

    Dimensionless (log of eigenvalue ratios); symmetric in A, B and invariant under
    ``A, B -> W A W^T, W B W^T``. Gradient finite at ``A == B`` (repeated eigenvalue 1).

    ``eig_floor`` and ``eig_ceil`` (same units as A; for a loss whose ``A`` is a prediction and ``B``
    a well-conditioned target): where A's smallest eigenvalue is below the floor or its largest
    above the ceiling, A is first moved into ``[eig_floor, eig_ceil]`` (:func:`project_spd`,
    :func:`clip_spd`) and the distance is taken from B's side, so a near-singular or a huge A gives
    a large finite value and a finite gradient instead of the NaN that ``A^(-1/2)`` gives in float32
    (the closed-form eigenvalues' error is ``~eps |A|``, so with eigenvalues 0.2 and 3e7 the small
    one is lost); elsewhere the value is exactly the plain one. The ceiling needs the floor.
    """
    A, B = _sym("A", A), _sym("B", B)
    if eig_floor is None:
        if eig_ceil is not None:
            raise ValueError("airm_distance_sq: eig_ceil needs eig_floor")
        return _airm_sq(A, B)
    lam = eigvalsh3(A)
    bad = ~(lam[..., 0] >= eig_floor)
    if eig_ceil is not None:
        bad = bad | ~(lam[..., -1] <= eig_ceil)
    bad = jax.lax.stop_gradient(bad)
    m = bad[..., None, None]
    plain = _airm_sq(jnp.where(m, B, A), B)                           # 0 where bad (safe inputs)
    A_bad = jnp.where(m, A, B)
    moved = project_spd(A_bad, eig_floor) if eig_ceil is None else clip_spd(A_bad, eig_floor, eig_ceil)
    robust = _airm_sq(B, moved)
    return jnp.where(bad, robust, plain)


def _airm_sq(A, B):
    L = _logm(_congruence(_inv_sqrtm(A), B))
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
    or broadcast ``(...)`` allowed). One eigendecomposition, so the result's eigenvalues lie in the
    range up to ``~eps eig_hi`` however large ``K`` is (a floor projection followed by a ceiling
    one carries the first step's error ``eps |K|`` into the second: in float32 a ``K`` with
    eigenvalues 0.2 and 3e7 clipped to [1e-3, 1e3] came out with an eigenvalue of -0.8).
    Non-finite input stays non-finite. Differentiable (Daleckii-Krein; gradient 0 through clipped
    eigenvalues).
    """
    S = _sym("K", K)
    return _clip_m(S, jnp.asarray(eig_lo, S.dtype), jnp.asarray(eig_hi, S.dtype))


@jax.custom_jvp
def _clip_m(S, lo, hi):
    """``V clip(L, lo, hi) V^T`` (``lo, hi`` broadcast ``(...)``), Daleckii-Krein tangents in ``S``
    and the clipped eigenvalues' tangents in ``lo, hi``."""
    w, V = eigh3(S)
    return _reconstruct(V, jnp.clip(w, lo[..., None], hi[..., None]))


@_clip_m.defjvp
def _clip_m_jvp(primals, tangents):
    (S, lo, hi), (dS, dlo, dhi) = primals, tangents
    w, V = eigh3(S)
    l1, h1 = lo[..., None], hi[..., None]
    cw = jnp.clip(w, l1, h1)
    a, b = w[..., :, None], w[..., None, :]
    l2, h2 = l1[..., None], h1[..., None]
    d = a - b
    same = d == 0
    quot = (jnp.clip(a, l2, h2) - jnp.clip(b, l2, h2)) / jnp.where(same, 1.0, d)
    F = jnp.where(same, ((a > l2) & (a < h2)).astype(S.dtype), quot)
    dw = (w <= l1) * jnp.asarray(dlo, S.dtype)[..., None] + (w >= h1) * jnp.asarray(dhi, S.dtype)[..., None]
    return _reconstruct(V, cw), _dk(V, F, dS) + _reconstruct(V, dw)
