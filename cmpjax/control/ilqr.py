"""Iterative LQR (Gauss-Newton DDP) in JAX for model predictive control.

Stands in for Crocoddyl's FDDP used by uMPC-ART (Sec. 4; see ``shared/papers/README.md``).
Discrete-time problem over horizon H::

    min_U  sum_{t<H} l(x_t, u_t, d_t) + l_f(x_H, d_f)   s.t.  x_{t+1} = f(x_t, u_t, d_t),  u_min <= u_t <= u_max

where ``d_t`` is per-step data (references, contact parameters) with leading axis H, so one
compiled solver serves every reference. Dynamics and costs are any pure JAX callables; their
Jacobians and Hessians come from autodiff (the second-order dynamics terms are dropped, i.e.
iLQR).

Each iteration: linearise along the nominal trajectory, backward pass (``lax.scan`` in
reverse) with Levenberg-Marquardt regularisation ``Q_uu + mu I``, then forward passes for all
line-search step sizes at once (``vmap`` over ``alpha in {1, 1/2, 1/4, ...}``) and acceptance of
the cheapest one if it lowers the cost; otherwise ``mu`` grows. The accepted cost is therefore
non-increasing. Control limits are enforced by clamping the controls in every rollout
(clamped/projected iLQR, not a full Box-DDP QP). A failed backward pass (non-positive-definite
``Q_uu``, detected by Cholesky NaNs) rejects the iteration instead of propagating NaNs.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import positive
from cmpjax.geometry import cholesky


@struct.dataclass
class Problem:
    """Callables of the optimal control problem (static).

    Attributes:
      dynamics: ``f(x (n,), u (m,), d_t) -> x_next (n,)``.
      stage_cost: ``l(x, u, d_t) -> ()``.
      terminal_cost: ``l_f(x, d_f) -> ()``.
    """

    dynamics: Callable = struct.field(pytree_node=False)
    stage_cost: Callable = struct.field(pytree_node=False)
    terminal_cost: Callable = struct.field(pytree_node=False)


@struct.dataclass
class ILQRParams:
    """Solver settings; floats are leaves (vmappable), counts static.

    Attributes:
      max_iter: iterations (fixed, so the solve has a fixed cost per MPC tick).
      n_alphas: line-search step sizes ``alpha_decay**i, i < n_alphas``.
      alpha_decay: line-search shrink factor in (0, 1).
      mu_init, mu_min, mu_max, mu_factor: Levenberg-Marquardt regularisation schedule.
    """

    max_iter: int = struct.field(pytree_node=False, default=20)
    n_alphas: int = struct.field(pytree_node=False, default=8)
    alpha_decay: float = 0.5
    mu_init: float = 1e-4
    mu_min: float = 1e-8
    mu_max: float = 1e8
    mu_factor: float = 10.0

    def __post_init__(self):
        positive("max_iter", self.max_iter)
        positive("n_alphas", self.n_alphas)


@struct.dataclass
class Solution:
    """iLQR result.

    Attributes:
      X: ``(H+1, n)`` states; U: ``(H, m)`` controls.
      K: ``(H, m, n)`` feedback gains, k: ``(H, m)`` feedforward of the last backward pass.
      cost: final cost; costs: ``(max_iter,)`` accepted cost after each iteration (non-increasing).
      mu: final regularisation; n_accepted: accepted iterations.
    """

    X: jnp.ndarray
    U: jnp.ndarray
    K: jnp.ndarray
    k: jnp.ndarray
    cost: jnp.ndarray
    costs: jnp.ndarray
    mu: jnp.ndarray
    n_accepted: jnp.ndarray


def _clip(u, u_min, u_max):
    return jnp.clip(u, u_min, u_max)


def rollout(problem: Problem, x0, U, stage_data, terminal_data, u_min=-jnp.inf, u_max=jnp.inf):
    """Open-loop rollout of clamped controls; returns ``(X (H+1, n), U_clamped (H, m), cost)``."""

    def body(x, ud):
        u, d = ud
        u = _clip(u, u_min, u_max)
        return problem.dynamics(x, u, d), (x, u, problem.stage_cost(x, u, d))

    xH, (X, Uc, c) = jax.lax.scan(body, x0, (U, stage_data))
    X = jnp.concatenate([X, xH[None]], axis=0)
    return X, Uc, c.sum() + problem.terminal_cost(xH, terminal_data)


def _forward(problem, X, U, K, k, alpha, stage_data, terminal_data, u_min, u_max):
    def body(x, inp):
        xn, un, Kt, kt, d = inp
        u = _clip(un + alpha * kt + Kt @ (x - xn), u_min, u_max)
        return problem.dynamics(x, u, d), (x, u, problem.stage_cost(x, u, d))

    xH, (Xn, Un, c) = jax.lax.scan(body, X[0], (X[:-1], U, K, k, stage_data))
    Xn = jnp.concatenate([Xn, xH[None]], axis=0)
    return Xn, Un, c.sum() + problem.terminal_cost(xH, terminal_data)


def _linearise(problem, X, U, stage_data, terminal_data):
    fx, fu = jax.vmap(jax.jacfwd(problem.dynamics, argnums=(0, 1)))(X[:-1], U, stage_data)
    lx, lu = jax.vmap(jax.grad(problem.stage_cost, argnums=(0, 1)))(X[:-1], U, stage_data)
    (lxx, lxu), (_, luu) = jax.vmap(jax.hessian(problem.stage_cost, argnums=(0, 1)))(X[:-1], U, stage_data)
    vx = jax.grad(problem.terminal_cost)(X[-1], terminal_data)
    vxx = jax.hessian(problem.terminal_cost)(X[-1], terminal_data)
    return fx, fu, lx, lu, lxx, jnp.swapaxes(lxu, -1, -2), luu, vx, vxx


def _backward(lin, mu):
    fx, fu, lx, lu, lxx, lux, luu, vx, vxx = lin
    m = fu.shape[-1]

    def body(carry, inp):
        Vx, Vxx = carry
        fx_t, fu_t, lx_t, lu_t, lxx_t, lux_t, luu_t = inp
        Qx = lx_t + fx_t.T @ Vx
        Qu = lu_t + fu_t.T @ Vx
        Qxx = lxx_t + fx_t.T @ Vxx @ fx_t
        Quu = luu_t + fu_t.T @ Vxx @ fu_t
        Qux = lux_t + fu_t.T @ Vxx @ fx_t
        Quu = 0.5 * (Quu + Quu.T)
        L = cholesky.cholesky(Quu + mu * jnp.eye(m, dtype=Quu.dtype))
        sol = cholesky.solve_lower_t(L, cholesky.solve_lower(L, jnp.concatenate([Qu[:, None], Qux], axis=1)))
        k, K = -sol[:, 0], -sol[:, 1:]
        Vx = Qx + K.T @ Quu @ k + K.T @ Qu + Qux.T @ k
        Vxx = Qxx + K.T @ Quu @ K + K.T @ Qux + Qux.T @ K
        Vxx = 0.5 * (Vxx + Vxx.T)
        ok = jnp.all(jnp.isfinite(L))
        return (Vx, Vxx), (K, k, ok)

    _, (K, k, ok) = jax.lax.scan(body, (vx, vxx), (fx, fu, lx, lu, lxx, lux, luu), reverse=True)
    return K, k, jnp.all(ok)


def solve(problem: Problem, params: ILQRParams, x0, U0, stage_data: Any = None, terminal_data: Any = None,
          u_min=-jnp.inf, u_max=jnp.inf) -> Solution:
    """Solve the problem from initial state ``x0 (n,)`` and initial (warm-start) controls ``U0 (H, m)``.

    Args:
      stage_data: pytree with leading axis H (or None) passed to dynamics/stage cost per step.
      terminal_data: pytree (or None) passed to the terminal cost.
      u_min, u_max: control bounds broadcastable to ``(m,)``.
    Returns:
      :class:`Solution`. jit-, vmap-safe (vmap over ``x0``/data for batched MPC).
    """
    x0, U0 = jnp.asarray(x0), jnp.asarray(U0)
    if x0.ndim != 1 or U0.ndim != 2:
        raise ValueError(f"x0 must be (n,), U0 (H, m); got {x0.shape}, {U0.shape}")
    H = U0.shape[0]
    if stage_data is None:
        stage_data = jnp.zeros((H,), x0.dtype)
    bad = [l.shape for l in jax.tree.leaves(stage_data) if jnp.ndim(l) < 1 or jnp.shape(l)[0] != H]
    if bad:
        raise ValueError(f"stage_data leaves must have leading axis H={H}, got shapes {bad}")
    dt = x0.dtype
    alphas = jnp.asarray(params.alpha_decay, dt) ** jnp.arange(params.n_alphas, dtype=dt)
    X, U, J = rollout(problem, x0, U0, stage_data, terminal_data, u_min, u_max)
    K0 = jnp.zeros((H, U.shape[1], x0.shape[0]), dt)

    def iteration(carry, _):
        X, U, J, K_, k_, mu, n_acc = carry
        lin = _linearise(problem, X, U, stage_data, terminal_data)
        K, k, ok = _backward(lin, mu)
        K = jnp.where(ok, K, 0.0)
        k = jnp.where(ok, k, 0.0)
        Xs, Us, Js = jax.vmap(lambda a: _forward(problem, X, U, K, k, a, stage_data, terminal_data,
                                                 u_min, u_max))(alphas)
        Js = jnp.where(jnp.isfinite(Js), Js, jnp.inf)
        best = jnp.argmin(Js)
        accept = ok & (Js[best] < J)
        X = jnp.where(accept, Xs[best], X)
        U = jnp.where(accept, Us[best], U)
        J = jnp.where(accept, Js[best], J)
        mu = jnp.where(accept, jnp.maximum(mu / params.mu_factor, params.mu_min),
                       jnp.minimum(mu * params.mu_factor, params.mu_max))
        K_ = jnp.where(ok, K, K_)
        k_ = jnp.where(ok, k, k_)
        return (X, U, J, K_, k_, mu, n_acc + accept.astype(jnp.int32)), J

    init = (X, U, J, K0, jnp.zeros_like(U), jnp.asarray(params.mu_init, dt), jnp.zeros((), jnp.int32))
    (X, U, J, K, k, mu, n_acc), costs = jax.lax.scan(iteration, init, None, length=params.max_iter)
    return Solution(X=X, U=U, K=K, k=k, cost=J, costs=costs, mu=mu, n_accepted=n_acc)


def shift_controls(U) -> jnp.ndarray:
    """Warm start for the next receding-horizon solve: drop the applied control, repeat the last."""
    U = jnp.asarray(U)
    return jnp.concatenate([U[1:], U[-1:]], axis=0)
