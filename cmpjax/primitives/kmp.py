"""Kernelized movement primitives (Huang et al. 2019; Energy-tanks eqs. 10-11, 17).

A reference distribution ``{s_n, mu_n, Sigma_n}`` (e.g. from GMM/GMR over time, given as input here)
defines the predictive mean and covariance at new inputs ``s*`` (Energy-tanks eqs. 10-11)::

    E[xi(s*)]   = k* (K + lambda1 Sigma)^{-1} mu
    cov[xi(s*)] = alpha (k** - k* (K + lambda2 Sigma)^{-1} k*^T)

with ``k(s_i, s_j) = kern(s_i, s_j) I_O`` and the squared-exponential kernel
``kern = exp(-|s - s'|^2 / (2 l^2))`` (the paper names an "RBF kernel with length scale l"; its
exact parametrisation is not printed: reconstruction, ``l`` configurable).

The reference lives in a fixed-capacity buffer with a validity mask so that via-point insertion
(replace the point at nearly the same input, else append) is a pure, jit-able update. Masked
slots are decoupled identity blocks in ``K + lambda Sigma`` and contribute nothing.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing


@struct.dataclass
class KMPParams:
    """KMP hyperparameters (pytree: vmappable in sweeps).

    Attributes:
      lengthscale: kernel length scale ``l`` (units of the input ``s``, e.g. s).
      lambda1: mean regulariser (eq. 10). lambda2: covariance regulariser (eq. 11).
      alpha: covariance scale (eq. 11).
      replace_tol: a via-point closer than this (input distance) to a valid reference input
        replaces that point; otherwise it is appended.
    """
    lengthscale: float = 0.1
    lambda1: float = 1e-3
    lambda2: float = 1e-2
    alpha: float = 1.0
    replace_tol: float = 1e-3


@struct.dataclass
class Reference:
    """Reference distribution, capacity ``C``: inputs ``s (C, I)``, means ``mu (C, O)``,
    covariances ``sigma (C, O, O)``, validity ``valid (C,)`` (bool)."""
    s: jnp.ndarray
    mu: jnp.ndarray
    sigma: jnp.ndarray
    valid: jnp.ndarray


def reference(s, mu, sigma, capacity: int | None = None) -> Reference:
    """Build a :class:`Reference` from ``N`` points, padded with invalid slots to ``capacity``.

    Args:
      s: ``(N,)`` or ``(N, I)`` inputs (e.g. time, s). mu: ``(N, O)``. sigma: ``(N, O, O)`` SPD
        (checked when concrete: a ValueError names the points that are not).
      capacity: total slots (``>= N``; ``None``: ``N``), room for appended via-points.
    """
    s = jnp.asarray(s)
    s = s[:, None] if s.ndim == 1 else s
    n = s.shape[0]
    mu = jnp.asarray(mu)
    if mu.ndim != 2 or mu.shape[0] != n:
        raise ValueError(f"mu must have shape ({n}, O), got {tuple(mu.shape)}")
    o = mu.shape[1]
    sigma = trailing("sigma", sigma, (o, o))
    if sigma.shape[0] != n:
        raise ValueError(f"sigma must have shape ({n}, {o}, {o}), got {tuple(sigma.shape)}")
    if not isinstance(sigma, jax.core.Tracer):
        import numpy as np
        S = np.asarray(sigma, float)
        bad = ~np.all(np.isclose(S, np.swapaxes(S, -1, -2), rtol=1e-5, atol=1e-12), axis=(-1, -2))
        bad |= np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2))).min(-1) <= 0
        if bad.any():
            raise ValueError(f"sigma must be symmetric positive definite; reference point(s) "
                             f"{np.flatnonzero(bad)[:5].tolist()} are not")
    cap = n if capacity is None else int(capacity)
    if cap < n:
        raise ValueError(f"capacity must be >= {n}, got {capacity!r}")
    pad = cap - n
    dt = jnp.result_type(s, mu, sigma, jnp.float32)
    return Reference(
        s=jnp.concatenate([s, jnp.zeros((pad, s.shape[1]), s.dtype)]).astype(dt),
        mu=jnp.concatenate([mu, jnp.zeros((pad, o), mu.dtype)]).astype(dt),
        sigma=jnp.concatenate([sigma, jnp.broadcast_to(jnp.eye(o), (pad, o, o))]).astype(dt),
        valid=jnp.arange(cap) < n)


def kernel(params: KMPParams, a, b):
    """``exp(-|a - b|^2 / (2 l^2))`` for inputs ``a (..., I)``, ``b (..., I)``."""
    d2 = jnp.sum((a - b) ** 2, axis=-1)
    return jnp.exp(-0.5 * d2 / params.lengthscale ** 2)


def _system(params: KMPParams, ref: Reference, lam):
    """``K + lam Sigma`` over the valid slots, ``(C*O, C*O)``; invalid slots are identity blocks."""
    c, o = ref.mu.shape
    m = ref.valid.astype(ref.mu.dtype)
    Kn = kernel(params, ref.s[:, None, :], ref.s[None, :, :]) * m[:, None] * m[None, :]
    eye = jnp.eye(o, dtype=ref.mu.dtype)
    blocks = lam * ref.sigma * m[:, None, None] + eye * (1.0 - m)[:, None, None]
    A = jnp.einsum("nk,op->nokp", Kn, eye) + jnp.einsum("nk,nop->nokp", jnp.eye(c, dtype=Kn.dtype), blocks)
    return A.reshape(c * o, c * o)


def predict(params: KMPParams, ref: Reference, s_star):
    """Predictive mean and covariance at ``s_star`` (Energy-tanks eqs. 10-11).

    Args:
      s_star: ``(M,)`` or ``(M, I)`` query inputs.

    Returns:
      ``mean (M, O)`` and ``cov (M, O, O)``.
    """
    s_star = jnp.asarray(s_star, ref.s.dtype)
    s_star = s_star[:, None] if s_star.ndim == 1 else s_star
    c, o = ref.mu.shape
    m = ref.valid.astype(ref.mu.dtype)
    ks = kernel(params, s_star[:, None, :], ref.s[None, :, :]) * m          # (M, C)
    mu = (ref.mu * m[:, None]).reshape(-1)
    coef = jax.scipy.linalg.solve(_system(params, ref, params.lambda1), mu, assume_a="sym").reshape(c, o)
    mean = ks @ coef
    A2 = _system(params, ref, params.lambda2)
    Ainv = jnp.linalg.inv(A2).reshape(c, o, c, o)
    kss = kernel(params, s_star, s_star)
    quad = jnp.einsum("mn,nokp,mk->mop", ks, Ainv, ks)
    cov = params.alpha * (kss[:, None, None] * jnp.eye(o, dtype=mean.dtype) - quad)
    return mean, cov


def insert(params: KMPParams, ref: Reference, s_bar, mu_bar, sigma_bar) -> Reference:
    """Insert a via-point ``{s_bar, mu_bar, sigma_bar}`` (Energy-tanks Sec. III-D).

    Replaces the valid reference point nearest to ``s_bar`` if it is within
    ``params.replace_tol``, else writes the first free slot. If the buffer is full the nearest
    point is replaced (no error inside jit; size ``capacity`` for the expected corrections).

    Args:
      s_bar: ``()`` or ``(I,)``. mu_bar: ``(O,)``. sigma_bar: ``(O, O)`` (small for a hard via-point).
    """
    o = ref.mu.shape[1]
    s_bar = jnp.reshape(jnp.asarray(s_bar, ref.s.dtype), (ref.s.shape[1],))
    mu_bar = trailing("mu_bar", mu_bar, (o,)).astype(ref.mu.dtype)
    sigma_bar = trailing("sigma_bar", sigma_bar, (o, o)).astype(ref.mu.dtype)
    d = jnp.where(ref.valid, jnp.linalg.norm(ref.s - s_bar, axis=-1), jnp.inf)
    near = jnp.argmin(d)
    free = jnp.argmin(ref.valid)                     # first False
    has_free = ~jnp.all(ref.valid)
    idx = jnp.where((d[near] <= params.replace_tol) | ~has_free, near, free)
    return Reference(s=ref.s.at[idx].set(s_bar), mu=ref.mu.at[idx].set(mu_bar),
                     sigma=ref.sigma.at[idx].set(sigma_bar), valid=ref.valid.at[idx].set(True))


def dof_via_point(ref: Reference, s_t, x_m, m, gamma=1e-5):
    """DoF-specific via-point (Energy-tanks eq. 17): constrain only DoF ``m``.

    ``mu_bar`` copies the reference mean nearest to ``s_t`` except ``mu_bar[m] = x_m``;
    ``sigma_bar = (I - D) Sigma_t (I - D) + gamma D`` with ``D = diag(e_m)`` and ``Sigma_t`` the
    nearest reference covariance (eqs. 18-19).

    Args:
      s_t: ``()`` or ``(I,)`` input of the correction. x_m: corrected value of DoF ``m``.
      m: DoF index (int, may be traced). gamma: variance of the corrected DoF.

    Returns:
      ``(s_bar, mu_bar (O,), sigma_bar (O, O))`` for :func:`insert`.
    """
    o = ref.mu.shape[1]
    s_t = jnp.reshape(jnp.asarray(s_t, ref.s.dtype), (ref.s.shape[1],))
    d = jnp.where(ref.valid, jnp.linalg.norm(ref.s - s_t, axis=-1), jnp.inf)
    n = jnp.argmin(d)
    e = jax.nn.one_hot(m, o, dtype=ref.mu.dtype)
    mu_bar = ref.mu[n] * (1.0 - e) + x_m * e
    P = jnp.eye(o, dtype=ref.mu.dtype) - jnp.diag(e)
    sigma_bar = P @ ref.sigma[n] @ P + gamma * jnp.diag(e)
    return s_t, mu_bar, sigma_bar


def predict_diag_local(params: KMPParams, s, mu, var, s_star, window: int = 30):
    """KMP mean (Energy-tanks eq. 10) and its derivative at ONE input, for a reference with
    diagonal covariances, from the ``window`` reference points nearest to it.

    Each output ``o`` is its own KMP, ``E[xi_o(s*)] = k*_o (K_o + lambda1 diag(var_o))^-1 mu_o``, on
    its own inputs ``s[:, o]`` (a DoF-specific via-point, eq. 17, replaces one output's slot).
    With ``window = C`` this is :func:`predict` output by output; a smaller window drops the far
    points, whose weight in the (nearly noise-free) interpolation decays slowly: at a length scale
    of 1.4 reference spacings a window of 30 is within about 1e-3 of the data's scale of the full
    KMP and its derivative within about 2% (``tests/test_primitives_kmp.py``). This makes the KMP
    cheap enough to evaluate every control tick in a batched rollout.

    Args:
      s: ``(C, O)`` inputs per output, sorted along ``C`` (output 0's pick the window).
      mu, var: ``(C, O)`` reference means and variances (> 0).
      s_star: ``()`` query input. window: points used (static, ``<= C``).

    Returns:
      ``mean (O,)`` and ``dmean (O,)`` (derivative with respect to ``s``).
    """
    C = s.shape[0]
    if window > C:
        raise ValueError(f"window must be <= the reference size {C}, got {window}")
    i0 = jnp.clip(jnp.argmin(jnp.abs(s[:, 0] - s_star)) - window // 2, 0, C - window)
    sw, mw, vw = (jax.lax.dynamic_slice_in_dim(a, i0, window, axis=0).T for a in (s, mu, var))    # (O, W)
    l2 = params.lengthscale ** 2
    K = jnp.exp(-0.5 * (sw[:, :, None] - sw[:, None, :]) ** 2 / l2) + params.lambda1 * jax.vmap(jnp.diag)(vw)
    alpha = jnp.linalg.solve(K, mw[..., None])[..., 0]                                     # (O, W)
    d = s_star - sw
    k = jnp.exp(-0.5 * d ** 2 / l2)
    return jnp.sum(k * alpha, -1), jnp.sum(-d / l2 * k * alpha, -1)
