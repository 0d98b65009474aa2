"""Cartesian DMP: position DMP + unit-quaternion DMP on one phase (uMPC-ART eqs. 1-7).

Position follows :mod:`cmpjax.primitives.dmp` (eqs. 1-2). Orientation uses the quaternion error
formulation (Ude et al. 2014; Fabisch 2024) with the scaled angular velocity ``eta = tau omega``::

    tau etadot = alpha_w delta(q, q_d) - beta_w eta - alpha_w delta(q_0, q_d) s + alpha_w f_q(s)   (eq. 5)
    tau qdot   = 1/2 eta (x) q                                                                      (eq. 6)
    delta(q1, q2) = 2 log(q2 (x) conj(q1))  = quaternion.log_at(q1, q2)                              (eq. 7)

``omega`` is the world-frame angular velocity (rad/s). Eq. 6 is integrated with the exponential
map ``q <- Exp(h eta / tau) q`` (then renormalised), so ``q`` stays on S3 by construction.
``f_q(s) = s psitilde(s) @ w_q`` (phase-gated like the position forcing term).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import positive, trailing
from cmpjax.geometry import quaternion as quat
from cmpjax.primitives import basis as rbf_basis
from cmpjax.primitives import dmp
from cmpjax.primitives.phase import phase


@struct.dataclass
class CartesianDMPConfig:
    """Static hyperparameters: the position DMP's (shared by the orientation's basis, phase and
    substeps) plus orientation gains.

    Attributes:
      position: :class:`dmp.DMPConfig` (basis functions, gains, phase decay ``alpha_s``, substeps).
      beta_w: orientation damping ``beta_w`` (eq. 5), 25 by default.
      alpha_w: orientation stiffness ``alpha_w``; ``None`` gives critical damping ``beta_w^2 / 4``.
    """
    position: dmp.DMPConfig = struct.field(pytree_node=False, default=dmp.DMPConfig())
    beta_w: float = struct.field(pytree_node=False, default=25.0)
    alpha_w: float | None = struct.field(pytree_node=False, default=None)

    def __post_init__(self):
        positive("beta_w", self.beta_w)

    @property
    def alpha_w_(self) -> float:
        return self.beta_w ** 2 / 4.0 if self.alpha_w is None else float(self.alpha_w)


@struct.dataclass
class CartesianDMPParams:
    """Position DMP parameters plus orientation weights ``q_weights (..., 3, N)`` and goal ``q_goal (..., 4)``.

    ``position.tau`` is the shared temporal scaling.
    """
    position: dmp.DMPParams
    q_weights: jnp.ndarray
    q_goal: jnp.ndarray


@struct.dataclass
class CartesianDMPState:
    """``t`` (s), ``p (..., 3)`` m, ``pdot`` m/s, ``q (..., 4)`` wxyz, ``omega (..., 3)`` rad/s
    (world frame), ``q0 (..., 4)`` the start orientation (eq. 5's ``delta(q_0, q_d) s`` term)."""
    t: jnp.ndarray
    p: jnp.ndarray
    pdot: jnp.ndarray
    q: jnp.ndarray
    omega: jnp.ndarray
    q0: jnp.ndarray


def angular_velocity(q, dt):
    """World-frame angular velocity ``(..., T, 3)`` rad/s of samples ``q (..., T, 4)`` (central differences)."""
    fwd = quat.log_at(q[..., :-1, :], q[..., 1:, :]) / dt                  # (T-1) interval rates
    mid = 0.5 * (fwd[..., 1:, :] + fwd[..., :-1, :])
    return jnp.concatenate([fwd[..., :1, :], mid, fwd[..., -1:, :]], axis=-2)


def fit(config: CartesianDMPConfig, p, q, dt, ridge=1e-8) -> CartesianDMPParams:
    """Fit position and orientation forcing terms to one demonstration (uMPC-ART Sec. 3.1.3).

    Args:
      p: ``(T, 3)`` positions, m. q: ``(T, 4)`` unit quaternions (wxyz; sign flips are harmless).
      dt: sample period, s. ridge: relative ridge factor.
    """
    p = trailing("p", p, (3,))
    q = quat.normalize(trailing("q", q, (4,)))
    pos = dmp.fit(config.position, p, dt, ridge)
    T = q.shape[-2]
    tau = (T - 1) * dt
    t = jnp.arange(T, dtype=pos.weights.dtype) * dt
    s = phase(t, tau, config.position.alpha_s)
    eta = tau * angular_velocity(q, dt)
    etadot = dmp.finite_diff(eta, dt)
    qg, q0 = q[..., -1:, :], q[..., :1, :]
    aw, bw = config.alpha_w_, config.beta_w
    f_target = ((tau * etadot + bw * eta) / aw - quat.log_at(q, qg)
                + quat.log_at(q0, qg) * s[:, None])
    w = dmp.ridge_weights(rbf_basis.forcing_features(s, config.position.rbf), f_target, ridge)
    return CartesianDMPParams(position=pos, q_weights=w, q_goal=q[..., -1, :])


def init(config: CartesianDMPConfig, params: CartesianDMPParams, p0, q0, pdot0=None, omega0=None):
    """Start state at pose ``(p0 (..., 3), q0 (..., 4))``; velocities default to zero."""
    st = dmp.init(config.position, params.position, p0, pdot0)
    dt = st.y.dtype
    q0 = quat.normalize(trailing("q0", q0, (4,)).astype(dt))
    omega0 = jnp.zeros(q0.shape[:-1] + (3,), dt) if omega0 is None else trailing("omega0", omega0, (3,)).astype(dt)
    return CartesianDMPState(t=st.t, p=st.y, pdot=st.ydot, q=q0, omega=omega0, q0=q0)


def step(config: CartesianDMPConfig, params: CartesianDMPParams, state: CartesianDMPState, dt):
    """Advance by ``dt`` s (uMPC-ART eqs. 1-7). Returns ``(state, (p, q, pdot, omega))``."""
    pst, _ = dmp.step(config.position, params.position, dmp.DMPState(state.t, state.p, state.pdot), dt)
    h = dt / config.position.n_substeps
    tau = params.position.tau[..., None]
    aw, bw = config.alpha_w_, config.beta_w
    d0 = quat.log_at(state.q0, params.q_goal)

    def sub(carry, _):
        t, q, eta = carry
        s = phase(t, params.position.tau, config.position.alpha_s)
        f = dmp.forcing(config.position, params.q_weights, s)
        etadot = (aw * (quat.log_at(q, params.q_goal) - d0 * s[..., None] + f) - bw * eta) / tau
        eta = eta + h * etadot
        q = quat.normalize(quat.multiply(quat.exp(h * eta / tau), q))
        return (t + h, q, eta), None

    (t, q, eta), _ = jax.lax.scan(sub, (state.t, state.q, tau * state.omega), None, length=config.position.n_substeps)
    new = CartesianDMPState(t=pst.t, p=pst.y, pdot=pst.ydot, q=q, omega=eta / tau, q0=state.q0)
    return new, (new.p, new.q, new.pdot, new.omega)


def rollout(config: CartesianDMPConfig, params: CartesianDMPParams, p0, q0, n_steps: int, dt):
    """``lax.scan`` rollout from rest at ``(p0, q0)``; returns ``(p (n+1, ..., 3), q (n+1, ..., 4))``.

    Sample 0 is exactly the start pose (``q0`` normalised).
    """
    st = init(config, params, p0, q0)
    _, (ps, qs, _, _) = jax.lax.scan(lambda s, _: step(config, params, s, dt), st, None, length=n_steps)
    return jnp.concatenate([st.p[None], ps], 0), jnp.concatenate([st.q[None], qs], 0)
