"""Cartesian impedance with a screw-displacement pose error and learned wrench feed-forward (DQ-CMP eqs. 18-19).

    tau = J^T ( K_w xi_w - D_w (J qd - v_d) + f_ff ) + bias,                       (DQ-CMP eq. 18)
    xi  = vec6(2 ln(x^* x_d)) = [d l + theta m ; theta l]                        (DQ-CMP eq. 19)

``x`` is the current TCP pose and ``x_d`` the desired one as unit dual quaternions ``(..., 8)``;
``xi`` (from :func:`cmpjax.geometry.dual_quaternion.screw_error`) is the screw displacement from
``x`` to ``x_d`` expressed in the current TCP frame, ordered ``[dual ("moment"/translation) part;
rotation part]``, matching a geometric Jacobian ``J = [J_lin; J_ang]`` of the TCP. It is rotated
into the Jacobian's (world) frame, ``xi_w = blockdiag(R, R) xi`` with ``R`` the current TCP
orientation.

Sign (reconstruction): the paper prints ``-K_w xi``; with ``xi`` pointing from the current pose to
the desired one (as eq. 19 defines it) the restoring spring is ``+K_w xi``, which is what is
implemented (tests check that the closed loop converges to ``x_d``). ``f_ff`` is the learned wrench
``f_f^pred(s)`` (eq. 17, :func:`cmpjax.learn.gp.predict_wrench`); ``bias`` optionally compensates
gravity/Coriolis (the FR3 does so internally, so the paper's law has none).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing
from cmpjax.geometry import dual_quaternion, quaternion


@struct.dataclass
class ScrewImpedanceParams:
    """Gains of eq. 18.

    Attributes:
      K_w: stiffness ``(6,)`` diagonal or ``(6, 6)`` (N/m on the dual part, Nm/rad on rotation);
        DQ-CMP uses ``k_w I`` with ``k_w in {50 .. 400}``.
      D_w: damping ``(6,)`` or ``(6, 6)`` (N s/m, Nm s/rad).
      tau_max: joint torque limit ``(n,)`` or scalar (``inf`` disables).
      hold_damping: joint damping (Nm s/rad) of the safe-hold torque used on invalid input.
    """

    K_w: jnp.ndarray
    D_w: jnp.ndarray
    tau_max: jnp.ndarray
    hold_damping: jnp.ndarray


def make_params(k_w=200.0, d_w=None, tau_max=jnp.inf, hold_damping=1.0) -> ScrewImpedanceParams:
    """``K_w = k_w I`` (scalar or ``(6,)``/``(6, 6)``); ``D_w`` defaults to ``2 sqrt(K_w)`` (unit-inertia
    critical damping, reconstruction: the paper does not give ``D_w``)."""
    K = _gain("k_w", k_w)
    D = 2.0 * jnp.sqrt(jnp.maximum(K, 0.0)) if d_w is None else _gain("d_w", d_w)
    if d_w is None and K.ndim == 2:
        raise ValueError("give d_w explicitly for a full (6, 6) K_w")
    return ScrewImpedanceParams(K_w=K, D_w=D, tau_max=jnp.asarray(tau_max, K.dtype),
                                hold_damping=jnp.asarray(hold_damping, K.dtype))


def _gain(name, g):
    g = jnp.asarray(g, jnp.result_type(g, jnp.float32))
    if g.ndim == 0:
        return jnp.full((6,), g)
    if g.shape not in ((6,), (6, 6)):
        raise ValueError(f"{name} must be a scalar, (6,) or (6, 6), got {g.shape}")
    return g


def _apply(G, v):
    return G * v if G.ndim == 1 else jnp.einsum("ij,...j->...i", G, v)


@jax.jit
def pose_error_world(x, x_d) -> jnp.ndarray:
    """Screw error ``xi`` of DQ-CMP eq. 19 rotated into the world frame: ``(..., 8), (..., 8) -> (..., 6)``
    ordered ``[translation-like dual part; rotation]``."""
    x = trailing("x", x, (8,))
    x_d = trailing("x_d", x_d, (8,))
    xi = dual_quaternion.screw_error(x, x_d)
    q = x[..., :4]
    return jnp.concatenate([quaternion.rotate(q, xi[..., :3]), quaternion.rotate(q, xi[..., 3:])], axis=-1)


def screw_pose_error(state, ref) -> jnp.ndarray:
    """DQ-CMP eq. 19's pose error for the Cartesian impedance of :mod:`cmpjax.control.impedance`:
    ``(RobotState, ImpedanceRef) -> (6,)`` ``[translation-like dual part; rotation]`` in the world
    frame, from the measured TCP pose to the reference (pass as its ``pose_error_fn``)."""
    x = dual_quaternion.from_pose(state.tcp_pos, state.tcp_quat)
    x_d = dual_quaternion.from_pose(ref.pos, ref.quat)
    return pose_error_world(x, x_d)


def wrench(params: ScrewImpedanceParams, x, x_d, twist, f_ff=None, twist_d=None) -> jnp.ndarray:
    """Task-space wrench ``K_w xi_w - D_w (twist - twist_d) + f_ff`` of DQ-CMP eq. 18, ``(..., 6)`` [N; Nm].

    Args:
      x, x_d: current and desired TCP poses ``(..., 8)``.
      twist: measured TCP twist ``J qd`` ``(..., 6)`` [m/s; rad/s], world frame.
      f_ff: learned wrench feed-forward ``(..., 6)`` (eq. 17); zero if ``None``.
      twist_d: desired twist (zero if ``None``, as in eq. 18).
    """
    twist = trailing("twist", twist, (6,))
    e = pose_error_world(x, x_d)
    v_err = twist if twist_d is None else twist - trailing("twist_d", twist_d, (6,))
    F = _apply(params.K_w, e) - _apply(params.D_w, v_err)
    return F if f_ff is None else F + trailing("f_ff", f_ff, (6,))


@jax.jit
def torque(params: ScrewImpedanceParams, x, x_d, jac, qd, f_ff=None, twist_d=None, bias=None) -> jnp.ndarray:
    """Joint torques of DQ-CMP eq. 18, ``tau = J^T F + bias``, clipped to ``tau_max``.

    Args:
      jac: geometric TCP Jacobian ``(..., 6, n)`` ``[J_lin; J_ang]`` (world frame).
      qd: joint velocities ``(..., n)``.
      bias: optional gravity/Coriolis compensation ``(..., n)``.

    Returns:
      ``tau (..., n)``. Any non-finite input gives the safe hold ``bias - hold_damping qd`` (terms
      that are themselves non-finite dropped), never NaN.
    """
    jac = trailing("jac", jac, (6, jnp.shape(jac)[-1]))
    n = jac.shape[-1]
    qd = trailing("qd", qd, (n,))
    b = jnp.zeros_like(qd) if bias is None else trailing("bias", bias, (n,))
    parts = [(x, 1), (x_d, 1), (jac, 2), (qd, 1), (b, 1)] + [(a, 1) for a in (f_ff, twist_d) if a is not None]
    ok = jnp.ones(qd.shape[:-1], bool)
    for a, core in parts:
        ok = ok & jnp.all(jnp.isfinite(jnp.asarray(a)), axis=tuple(range(-core, 0)))
    clean = lambda a: None if a is None else jnp.where(jnp.isfinite(a), a, 0.0)
    eye = jnp.eye(8, dtype=jac.dtype)[0]
    xs = jnp.where(ok[..., None], x, eye)
    xds = jnp.where(ok[..., None], x_d, eye)
    jac_c, qd_c, b_c = clean(jac), clean(qd), clean(b)
    twist = jnp.einsum("...ij,...j->...i", jac_c, qd_c)
    F = wrench(params, xs, xds, twist, clean(f_ff), clean(twist_d))
    tau = jnp.einsum("...ji,...j->...i", jac_c, F) + b_c
    hold = b_c - params.hold_damping * qd_c
    tau = jnp.where(ok[..., None], tau, hold)
    return jnp.clip(tau, -params.tau_max, params.tau_max)
