"""Generalized-momentum external-torque observer and wrench estimate (Energy tanks eqs. 7-9).

Continuous form, Energy tanks eq. 8 (De Luca et al.):

    r(t) = K_o ( p(t) - int_0^t (tau - n(q, qd) + r) dt - p(0) ),   p = B(q) qd,
    n = g + C qd - Bdot qd,

so that ``rdot = K_o (tau_ext - r)``: each residual component is a first-order low-pass of the
external joint torque with rate ``K_o`` (1/s), and no joint acceleration or inverse inertia is needed.

Discrete form used here (one step per control tick ``dt``). With MuJoCo's quantities ``B = qM``
and ``bias = qfrc_bias = C qd + g``, and ``Bdot qd dt ~ (B_k - B_{k-1}) qd_k``:

    I_k = I_{k-1} + dt (tau_{k-1} - bias_{k-1} + r_{k-1}) + (B_k - B_{k-1}) qd_k
    r_k = K_o (B_k qd_k - I_k - p_0)

This is exact for MuJoCo's semi-implicit Euler step (``qd_k = qd_{k-1} + dt B_{k-1}^{-1}(...)_{k-1}``):
the residual then obeys ``r_k = r_{k-1} + K_o dt (tau_ext,k-1 - r_{k-1})``. ``tau`` is every
*modelled* generalized force (actuation, passive springs/damping you model); whatever remains,
contacts included, appears in ``r``. The wrench estimate is eq. 9, ``F_hat = (J^T)^# r``, through
the pseudo-inverse of a contact/TCP Jacobian. Arrays broadcast over leading batch axes.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing


@struct.dataclass
class Params:
    """Observer gains ``K_o`` (1/s), shape ``(..., n)`` (the diagonal of eq. 8's gain), and tick ``dt`` (s)."""

    K_o: jnp.ndarray
    dt: jnp.ndarray


def make_params(K_o, dt, n: int | None = None) -> Params:
    """Build :class:`Params`; a scalar ``K_o`` is broadcast to ``(n,)``.

    Raises:
      ValueError: non-positive ``dt`` or gain, or ``K_o dt >= 2`` (the discrete residual would diverge).
    """
    K_o = jnp.asarray(K_o, jnp.zeros(()).dtype)
    if K_o.ndim == 0:
        if n is None:
            raise ValueError("a scalar K_o needs the joint count n")
        K_o = jnp.full((n,), K_o)
    if not float(dt) > 0 or not bool(jnp.all(K_o > 0)) or not bool(jnp.all(K_o * dt < 2.0)):
        raise ValueError(f"need dt > 0, K_o > 0 and K_o * dt < 2; got K_o={K_o}, dt={dt}")
    return Params(K_o=K_o, dt=jnp.asarray(dt, K_o.dtype))


@struct.dataclass
class State:
    """Observer memory; ``n`` joints.

    Attributes:
      integral: ``I_k`` ``(..., n)``.  p0: initial momentum ``(..., n)``.  r: residual ``(..., n)`` (Nm).
      mass_prev: ``B_{k-1}`` ``(..., n, n)``.  bias_prev: ``(C qd + g)_{k-1}`` ``(..., n)``.
    """

    integral: jnp.ndarray
    p0: jnp.ndarray
    r: jnp.ndarray
    mass_prev: jnp.ndarray
    bias_prev: jnp.ndarray


@struct.dataclass
class Inputs:
    """One tick's measurements.

    Attributes:
      mass: joint-space inertia ``B(q_k)`` ``(..., n, n)`` (MuJoCo ``mj_fullM``).
      bias: ``C(q_k, qd_k) qd_k + g(q_k)`` ``(..., n)`` (MuJoCo ``qfrc_bias``).
      qd: joint velocity ``(..., n)`` (rad/s, m/s).
      tau_prev: modelled generalized force applied over the previous tick ``(..., n)`` (Nm).
    """

    mass: jnp.ndarray
    bias: jnp.ndarray
    qd: jnp.ndarray
    tau_prev: jnp.ndarray


def init(params: Params, mass, bias, qd) -> State:
    """Start the observer at the current state (``p(0) = B qd``, ``r = 0``)."""
    n = params.K_o.shape[-1:]
    mass = trailing("mass", mass, n + n)
    bias = trailing("bias", bias, n)
    qd = trailing("qd", qd, n)
    p0 = jnp.einsum("...ij,...j->...i", mass, qd)
    return State(integral=jnp.zeros_like(p0), p0=p0, r=jnp.zeros_like(p0), mass_prev=mass, bias_prev=bias)


def step(params: Params, state: State, inputs: Inputs) -> tuple[State, jnp.ndarray]:
    """Advance the residual by one tick (Energy tanks eq. 8, discrete form in the module docstring).

    Returns:
      ``(state, r (..., n))`` with ``r`` the estimated external joint torque (Nm). Non-finite
      measurements hold the previous state and residual (safe hold).
    """
    n = params.K_o.shape[-1:]
    mass = trailing("mass", inputs.mass, n + n)
    bias = trailing("bias", inputs.bias, n)
    qd = trailing("qd", inputs.qd, n)
    tau_prev = trailing("tau_prev", inputs.tau_prev, n)
    ok = (jnp.all(jnp.isfinite(mass), axis=(-2, -1)) & jnp.all(jnp.isfinite(bias), axis=-1)
          & jnp.all(jnp.isfinite(qd), axis=-1) & jnp.all(jnp.isfinite(tau_prev), axis=-1))
    mass = jnp.where(ok[..., None, None], mass, state.mass_prev)
    bias = jnp.where(ok[..., None], bias, state.bias_prev)
    qd = jnp.where(ok[..., None], qd, 0.0)
    tau_prev = jnp.where(ok[..., None], tau_prev, 0.0)

    bdot_qd_dt = jnp.einsum("...ij,...j->...i", mass - state.mass_prev, qd)
    integral = state.integral + params.dt * (tau_prev - state.bias_prev + state.r) + bdot_qd_dt
    p = jnp.einsum("...ij,...j->...i", mass, qd)
    r = params.K_o * (p - integral - state.p0)
    keep = lambda new, old: jnp.where(ok[..., None], new, old)
    new = State(integral=keep(integral, state.integral), p0=state.p0, r=keep(r, state.r),
                        mass_prev=mass, bias_prev=bias)
    return new, new.r


def wrench_estimate(jac, r, rcond: float = 1e-6) -> jnp.ndarray:
    """External wrench from the residual, ``F_hat = (J^T)^# r``, Energy tanks eq. 9.

    Args:
      jac: Jacobian of the contact point / TCP ``(..., M, n)`` (e.g. ``[J_lin; J_ang]`` for ``M = 6``).
      r: residual ``(..., n)``.
      rcond: relative singular-value cutoff of the pseudo-inverse (singular directions are dropped).

    Returns:
      ``F_hat (..., M)``, the minimum-norm wrench whose ``J^T F`` best matches ``r``.
    """
    jac = trailing("jac", jac, jnp.shape(jac)[-2:])
    r = trailing("r", r, jac.shape[-1:])
    JT_pinv = jnp.linalg.pinv(jnp.swapaxes(jac, -1, -2), rtol=rcond)
    return jnp.einsum("...ij,...j->...i", JT_pinv, r)
