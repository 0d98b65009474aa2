"""Probabilistic DMP (ProDMP) in closed form (GIPD eq. 8; Li et al. 2023).

Transformation system in scaled time ``u = t / tau`` (``' = d/du``, critically damped,
``beta = alpha / 4``), one copy per DoF, all on one phase ``s(u) = exp(-alpha_phase u)``::

    y'' = alpha (beta (g - y) - y') + f(u),     f(u) = alpha beta s(u) sum_i psitilde_i(s) w_i

The forcing term is scaled by ``alpha beta`` so weights share the goal's units (m, rad, ...):
a reparametrisation of Li et al.'s ``f`` (reconstruction), convenient for networks that output
``theta = [w; g]``. The solution with boundary state ``y(t_b) = y_b``, ``dy/dt(t_b) = ydot_b`` is::

    y(t) = xi1(t) y_b + xi2(t) ydot_b + H(t) theta,      theta = [w_1 .. w_N, g]

with ``a = alpha / 2``, ``d = u - u_b``: ``xi1 = e^{-a d} (1 + a d)``, ``xi2 = tau d e^{-a d}``
(the homogeneous solutions ``y1 = e^{-a u}``, ``y2 = u y1`` of the papers' README recombined so that
``xi1(t_b) = 1``, ``xi2(t_b) = 0`` and their velocities ``0``, ``1`` hold *exactly* in floating point).
The goal column is ``1 - xi1``. The weight columns are the particular solution started at the
boundary, ``H_i(u) = int_{u_b}^{u} (u - v) e^{-a (u - v)} f_i(v) dv``, i.e. Li et al.'s
``Phi_i = p2_i y2 - p1_i y1`` with the integrals taken from ``u_b`` (the Green's-function form never
multiplies a growing ``e^{a v}`` by a decaying ``e^{-a u}``). It is integrated by composite
Gauss-Legendre quadrature on ``[u_b, u]`` (``n_panels`` x ``n_nodes``; the default is accurate to
~1e-13 relative in float64), so decoding works at arbitrary, also control-rate, timestamps and
at any boundary time, before or after it. All maps are linear in ``(y_b, ydot_b, theta)``.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from cmpjax._checks import positive, trailing
from cmpjax._precision import full_precision
from cmpjax.primitives import basis as rbf_basis
from cmpjax.primitives.phase import phase


@struct.dataclass
class ProDMPConfig:
    """Static ProDMP hyperparameters (hashable; every field is ``pytree_node=False``).

    Attributes:
      n_basis: number of weight basis functions ``N`` (the parameter vector per DoF has ``N + 1``
        entries: weights then goal).
      alpha: transformation-system gain (``beta = alpha / 4``), 25 by default.
      alpha_phase: phase decay ``alpha_s`` of the canonical system, 3 by default.
      tau: duration ``tau_m`` the phase is scaled with, s.
      overlap: basis overlap, see :class:`cmpjax.primitives.basis.RBF`.
      n_panels: quadrature panels on ``[t_b, t]`` (``None``: ``n_basis + 2``).
      n_nodes: Gauss-Legendre nodes per panel.
    """
    n_basis: int = struct.field(pytree_node=False, default=10)
    alpha: float = struct.field(pytree_node=False, default=25.0)
    alpha_phase: float = struct.field(pytree_node=False, default=3.0)
    tau: float = struct.field(pytree_node=False, default=1.0)
    overlap: float = struct.field(pytree_node=False, default=0.5)
    n_panels: int | None = struct.field(pytree_node=False, default=None)
    n_nodes: int = struct.field(pytree_node=False, default=8)

    def __post_init__(self):
        positive("alpha", self.alpha)
        positive("tau", self.tau)
        positive("n_nodes", self.n_nodes)
        rbf_basis.RBF(self.n_basis, self.alpha_phase, self.overlap)  # validates

    @property
    def rbf(self) -> rbf_basis.RBF:
        return rbf_basis.RBF(self.n_basis, self.alpha_phase, self.overlap)

    @property
    def n_params(self) -> int:
        """Parameters per DoF, ``n_basis + 1`` (weights and goal)."""
        return int(self.n_basis) + 1


@struct.dataclass
class ProDMPBasis:
    """Basis evaluated at ``T`` times for one boundary time (shapes for times of shape ``(T,)``).

    ``y = xi1 y_b + xi2 ydot_b + H theta`` and ``ydot = dxi1 y_b + dxi2 ydot_b + dH theta``.
    Attributes: ``xi1, xi2, dxi1, dxi2`` of shape ``(..., T)``; ``H, dH`` of shape
    ``(..., T, N + 1)``. Derivatives are with respect to physical time (1/s).
    """
    xi1: jnp.ndarray
    xi2: jnp.ndarray
    H: jnp.ndarray
    dxi1: jnp.ndarray
    dxi2: jnp.ndarray
    dH: jnp.ndarray


def _float(x):
    x = jnp.asarray(x)
    return x.astype(jnp.result_type(x.dtype, jnp.float32))


def forcing_basis(config: ProDMPConfig, times):
    """Per-weight forcing ``f_i(t) = alpha beta s(t) psitilde_i(s(t))``, shape ``(..., N)``.

    ``f(t) = forcing_basis(t) @ w`` is the forcing term of the ODE in scaled time (module doc).
    """
    s = phase(_float(times), config.tau, config.alpha_phase)
    ab = config.alpha * config.alpha / 4.0
    return ab * rbf_basis.forcing_features(s, config.rbf)


@full_precision
def basis(config: ProDMPConfig, times, t_b=0.0) -> ProDMPBasis:
    """Evaluate the ProDMP basis at ``times`` for boundary time ``t_b`` (GIPD eq. 8).

    Args:
      config: static hyperparameters.
      times: decoding times, shape ``(..., T)``, s (any order; before or after ``t_b``).
      t_b: boundary time, shape broadcastable to ``(...)``, s.

    Returns:
      :class:`ProDMPBasis`. At ``times == t_b`` it is exactly ``xi1 = 1, xi2 = 0, H = 0`` and
      ``dxi1 = 0, dxi2 = 1, dH = 0``.
    """
    times = _float(times)
    t_b = jnp.asarray(t_b, times.dtype)
    dt = times.dtype
    tau = config.tau
    a = config.alpha / 2.0
    u = times / tau
    ub = (t_b / tau)[..., None]
    d = u - ub
    e = jnp.exp(-a * d)
    xi1 = e * (1.0 + a * d)
    xi2 = tau * d * e
    dxi1 = -(a * a) * d * e / tau
    dxi2 = e * (1.0 - a * d)

    n_pan = int(config.n_panels) if config.n_panels is not None else int(config.n_basis) + 2
    x, w = np.polynomial.legendre.leggauss(int(config.n_nodes))
    frac = ((np.arange(n_pan)[:, None] + (1.0 + x[None, :]) / 2.0) / n_pan).reshape(-1)
    wq = np.tile(w / (2.0 * n_pan), n_pan)
    frac = jnp.asarray(frac, dt)
    wq = jnp.asarray(wq, dt)
    v = ub[..., None] + d[..., None] * frac                       # (..., T, Q) nodes in u
    lag = u[..., None] - v                                         # u - v
    kern = jnp.exp(-a * lag)
    wd = d[..., None] * wq                                          # signed quadrature weights
    f = forcing_basis(config, v * tau)                             # (..., T, Q, N)
    Hw = jnp.einsum("...q,...qn->...n", wd * lag * kern, f)
    dHw = jnp.einsum("...q,...qn->...n", wd * (1.0 - a * lag) * kern, f) / tau
    H = jnp.concatenate([Hw, (1.0 - xi1)[..., None]], axis=-1)
    dH = jnp.concatenate([dHw, (-dxi1)[..., None]], axis=-1)
    return ProDMPBasis(xi1=xi1, xi2=xi2, H=H, dxi1=dxi1, dxi2=dxi2, dH=dH)


@full_precision
def decode_with_basis(b: ProDMPBasis, theta, y_b, ydot_b):
    """Decode positions and velocities from a precomputed basis (GIPD eq. 8).

    Args:
      b: basis for ``T`` times (unbatched or batched like the other arguments).
      theta: ``(..., D, N + 1)`` parameters per DoF, ``[w_1 .. w_N, g]``.
      y_b: ``(..., D)`` boundary position.
      ydot_b: ``(..., D)`` boundary velocity, units/s.

    Returns:
      ``(y, ydot)`` of shape ``(..., T, D)``.
    """
    n = b.H.shape[-1]
    theta = jnp.asarray(theta)
    if theta.ndim < 2 or theta.shape[-1] != n:
        raise ValueError(f"theta must have shape (..., D, {n}), got {tuple(theta.shape)}")
    d = theta.shape[-2]
    y_b = trailing("y_b", y_b, (d,))
    ydot_b = trailing("ydot_b", ydot_b, (d,))
    y = (b.xi1[..., :, None] * y_b[..., None, :] + b.xi2[..., :, None] * ydot_b[..., None, :]
         + jnp.einsum("...tn,...dn->...td", b.H, theta))
    yd = (b.dxi1[..., :, None] * y_b[..., None, :] + b.dxi2[..., :, None] * ydot_b[..., None, :]
          + jnp.einsum("...tn,...dn->...td", b.dH, theta))
    return y, yd


def decode(config: ProDMPConfig, theta, y_b, ydot_b, times, t_b=0.0):
    """Decode a multi-DoF ProDMP at arbitrary ``times`` (GIPD eq. 8).

    Args:
      config: static hyperparameters.
      theta: ``(..., D, N + 1)``; y_b, ydot_b: ``(..., D)`` boundary state at ``t_b``.
      times: ``(T,)`` (or batched ``(..., T)``) decoding times, s. t_b: boundary time, s.

    Returns:
      ``(y, ydot)``, each ``(..., T, D)``.
    """
    return decode_with_basis(basis(config, times, t_b), theta, y_b, ydot_b)


@full_precision
def fit(config: ProDMPConfig, y, times, y_b, ydot_b, t_b=0.0, ridge=0.0):
    """Least-squares ProDMP parameters of a trajectory with a given boundary state.

    Solves ``min ||H theta - (y - xi1 y_b - xi2 ydot_b)||^2 + ridge s_max^2 ||theta||^2`` per DoF by
    an SVD of the shared basis (singular values below ``eps * max(T, N+1) * s_max`` are dropped,
    like ``lstsq``).

    Args:
      y: ``(..., T, D)`` samples at ``times`` ``(T,)``, s.
      y_b, ydot_b: ``(..., D)`` boundary state at ``t_b`` (e.g. the first sample and its velocity).
      ridge: relative Tikhonov factor ``>= 0``.

    Returns:
      theta ``(..., D, N + 1)``.
    """
    y = jnp.asarray(y)
    if y.ndim < 2:
        raise ValueError(f"y must have shape (..., T, D), got {tuple(y.shape)}")
    b = basis(config, times, t_b)
    if b.H.ndim != 2 or b.H.shape[0] != y.shape[-2]:
        raise ValueError(f"times must have shape ({y.shape[-2]},), got {tuple(jnp.shape(times))}")
    d = y.shape[-1]
    y_b = trailing("y_b", y_b, (d,))
    ydot_b = trailing("ydot_b", ydot_b, (d,))
    target = y - b.xi1[:, None] * y_b[..., None, :] - b.xi2[:, None] * ydot_b[..., None, :]
    return lstsq_theta(b.H, target, ridge)


@full_precision
def lstsq_theta(H, target, ridge=0.0):
    """``theta (..., D, N+1)`` minimising ``||H theta_d - target_d||`` for ``H (T, N+1)``, target ``(..., T, D)``."""
    U, S, Vt = jnp.linalg.svd(H, full_matrices=False)
    eps = jnp.finfo(H.dtype).eps * max(H.shape)
    keep = S > eps * S[0]
    lam = ridge * S[0] ** 2
    S_safe = jnp.where(keep, S, 1.0)
    filt = jnp.where(keep, S_safe / (S_safe ** 2 + lam), 0.0)
    coef = jnp.einsum("tk,...td->...dk", U, target) * filt
    return jnp.einsum("kn,...dk->...dn", Vt, coef)


def propagate_covariance(H, cov_theta):
    """Trajectory covariance from a parameter covariance (linear map of GIPD eq. 8).

    The boundary state is deterministic, so ``cov[y] = H cov[theta] H^T`` per DoF block.

    Args:
      H: ``(T, N + 1)`` basis (``ProDMPBasis.H`` for positions or ``.dH`` for velocities).
      cov_theta: ``(..., D, N + 1, D, N + 1)`` joint parameter covariance (DoF-major).

    Returns:
      ``(..., D, T, D, T)`` covariance of the decoded samples.
    """
    return jnp.einsum("tn,...dnem,sm->...dtes", H, cov_theta, H)
