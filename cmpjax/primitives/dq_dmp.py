"""Dual-quaternion DMP (DQ-CMP eqs. 7-10; Kramberger et al.): 6-DoF pose primitive on SE(3).

State: the pose ``x`` (unit dual quaternion ``(..., 8)``) and the scaled body twist
``w_hat = tau [v; omega]`` ``(..., 6)`` (vec6 order of DQ-CMP eq. 19: translational/moment part
first, m/s then rad/s). With the screw displacement to the goal ``theta = 2 ln(x^* x_g)`` =
``dual_quaternion.screw_error(x, x_g)`` and ``theta_0`` the same from the start pose::

    tau w_hat' = K theta - D w_hat - K theta_0 s + K f_d(s)                      (eq. 7)
    x <- x exp(h w_hat / (2 tau))                                               (eq. 8)
    f_d(s) = s psitilde(s) @ w_d                                                (eq. 10)

Eq. 8 is printed ``tau theta' = w_hat``; the twist moves the pose *towards* the goal, so the
displacement decreases (``tau theta' ~ -w_hat``); it is integrated on the group by the exponential
map, which keeps ``x`` a unit dual quaternion by construction (reconstruction of the sign and of
the integrator). ``K`` and ``D`` are the scalar stiffness and damping of the paper.

Learning (DQ-CMP Sec. IV-B): the demonstration is first filtered with the DQ-DMP *without* forcing
term tracking the samples (run forward and then backward so the filter adds no lag), then eq. 7
is inverted for ``f_d`` and the weights are found by ridge regression.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import positive, trailing
from cmpjax.geometry import dual_quaternion as dq
from cmpjax.primitives import basis as rbf_basis
from cmpjax.primitives import dmp
from cmpjax.primitives.phase import phase


@struct.dataclass
class DQDMPConfig:
    """Static DQ-DMP hyperparameters; the defaults are the paper's experiment (DQ-CMP Sec. V:
    ``N = 100`` basis functions, ``K = 25``, ``D = sqrt(4 K tau) = 10`` at ``tau = 1``).

    Attributes:
      n_basis, alpha_s, overlap: RBF layout and phase decay (eqs. 9-10).
      damping: ``D`` (eq. 7), 10 by default. stiffness: ``K``; ``None`` gives ``D^2 / 4`` (25 by default).
      n_substeps: integration substeps per ``step``.
      filter_omega: natural frequency (rad/s) of the critically damped forcing-free tracking filter
        used before learning (reconstruction; ``filter_omega * dt`` should stay below ~1).
    """
    n_basis: int = struct.field(pytree_node=False, default=100)
    alpha_s: float = struct.field(pytree_node=False, default=4.0)
    overlap: float = struct.field(pytree_node=False, default=0.5)
    damping: float = struct.field(pytree_node=False, default=10.0)
    stiffness: float | None = struct.field(pytree_node=False, default=None)
    n_substeps: int = struct.field(pytree_node=False, default=4)
    filter_omega: float = struct.field(pytree_node=False, default=60.0)

    def __post_init__(self):
        positive("damping", self.damping)
        positive("filter_omega", self.filter_omega)
        positive("n_substeps", self.n_substeps)
        self.rbf

    @property
    def rbf(self):
        return rbf_basis.RBF(self.n_basis, self.alpha_s, self.overlap)

    @property
    def K(self) -> float:
        return self.damping ** 2 / 4.0 if self.stiffness is None else float(self.stiffness)


@struct.dataclass
class DQDMPParams:
    """``weights (..., 6, N)``, goal pose ``goal (..., 8)``, temporal scaling ``tau (...)`` s."""
    weights: jnp.ndarray
    goal: jnp.ndarray
    tau: jnp.ndarray


@struct.dataclass
class DQDMPState:
    """``t`` s; pose ``x (..., 8)``; body ``twist (..., 6)`` = ``[v, omega]`` (m/s, rad/s); start pose ``x0``."""
    t: jnp.ndarray
    x: jnp.ndarray
    twist: jnp.ndarray
    x0: jnp.ndarray


def body_twist(x, dt):
    """Body twists ``(..., T, 6)`` of pose samples ``x (..., T, 8)`` (central differences on SE(3))."""
    fwd = dq.screw_error(x[..., :-1, :], x[..., 1:, :]) / dt
    mid = 0.5 * (fwd[..., 1:, :] + fwd[..., :-1, :])
    return jnp.concatenate([fwd[..., :1, :], mid, fwd[..., -1:, :]], axis=-2)


def _track(config: DQDMPConfig, x, dt):
    """Forcing-free DQ-DMP dynamics tracking the samples ``x (T, 8)`` as a moving goal."""
    wn = config.filter_omega
    h = dt / config.n_substeps

    def per_sample(carry, xg):
        def sub(c, _):
            xc, tw = c
            acc = wn * wn * dq.screw_error(xc, xg) - 2.0 * wn * tw
            tw = tw + h * acc
            return (dq.normalize(dq.multiply(xc, dq.exp(0.5 * h * tw))), tw), None
        carry, _ = jax.lax.scan(sub, carry, None, length=config.n_substeps)
        return carry, carry[0]

    init = (x[0], jnp.zeros(x.shape[:-2] + (6,), x.dtype))
    _, xs = jax.lax.scan(per_sample, init, x[1:])
    return jnp.concatenate([x[:1], xs], 0)


def filter_demo(config: DQDMPConfig, x, dt):
    """Zero-lag smoothing of a pose demonstration ``x (T, 8)`` by the DQ-DMP without forcing term.

    The critically damped tracker runs forward, then backward over its output (DQ-CMP Sec. IV-B,
    "filtered ... by using DQ-DMP without the forcing term"; forward-backward is a reconstruction).
    """
    x = dq.normalize(trailing("x", x, (8,)))
    return _track(config, _track(config, x, dt)[::-1], dt)[::-1]


def fit(config: DQDMPConfig, x, dt, ridge=1e-8, smooth=True) -> DQDMPParams:
    """Learn a DQ-DMP from a pose demonstration ``x (T, 8)`` sampled every ``dt`` s (inverting eq. 7).

    Args:
      smooth: filter the demonstration with :func:`filter_demo` first (as in the paper).
    """
    x = dq.normalize(trailing("x", x, (8,)))
    if x.ndim != 2:
        raise ValueError(f"x must have shape (T, 8), got {tuple(x.shape)}")
    positive("dt", dt)
    if smooth:
        x = filter_demo(config, x, dt)
    T = x.shape[0]
    tau = (T - 1) * dt
    t = jnp.arange(T, dtype=x.dtype) * dt
    s = phase(t, tau, config.alpha_s)
    xg = x[-1]
    what = tau * body_twist(x, dt)
    whatdot = dmp.finite_diff(what, dt)
    theta = dq.screw_error(x, xg)
    theta0 = theta[0]
    Kc, Dc = config.K, config.damping
    f_target = (tau * whatdot + Dc * what) / Kc - theta + theta0 * s[:, None]
    w = dmp.ridge_weights(rbf_basis.forcing_features(s, config.rbf), f_target, ridge)
    return DQDMPParams(weights=w, goal=xg, tau=jnp.asarray(tau, x.dtype))


def init(config: DQDMPConfig, params: DQDMPParams, x0, twist0=None) -> DQDMPState:
    """Start at pose ``x0 (..., 8)`` (normalised) with body twist ``twist0`` (zero by default)."""
    dt = params.goal.dtype
    x0 = dq.normalize(trailing("x0", x0, (8,)).astype(dt))
    tw = jnp.zeros(x0.shape[:-1] + (6,), dt) if twist0 is None else trailing("twist0", twist0, (6,)).astype(dt)
    return DQDMPState(t=jnp.zeros(x0.shape[:-1], dt), x=x0, twist=tw, x0=x0)


def step(config: DQDMPConfig, params: DQDMPParams, state: DQDMPState, dt):
    """Advance by ``dt`` s (DQ-CMP eqs. 7-10). Returns ``(state, (x, twist))``."""
    h = dt / config.n_substeps
    tau = params.tau[..., None]
    Kc, Dc = config.K, config.damping
    theta0 = dq.screw_error(state.x0, params.goal)

    def sub(c, _):
        t, x, what = c
        s = phase(t, params.tau, config.alpha_s)
        f = dmp.forcing(config, params.weights, s)
        acc = (Kc * (dq.screw_error(x, params.goal) - theta0 * s[..., None] + f) - Dc * what) / tau
        what = what + h * acc
        x = dq.normalize(dq.multiply(x, dq.exp(0.5 * h * what / tau)))
        return (t + h, x, what), None

    (t, x, what), _ = jax.lax.scan(sub, (state.t, state.x, tau * state.twist), None, length=config.n_substeps)
    new = DQDMPState(t=t, x=x, twist=what / tau, x0=state.x0)
    return new, (x, new.twist)


def rollout(config: DQDMPConfig, params: DQDMPParams, x0, n_steps: int, dt):
    """Scan rollout from rest at ``x0``; returns poses ``(n_steps + 1, ..., 8)`` (sample 0 = ``x0``)."""
    st = init(config, params, x0)
    _, (xs, _) = jax.lax.scan(lambda s, _: step(config, params, s, dt), st, None, length=n_steps)
    return jnp.concatenate([st.x[None], xs], 0)
