"""Geometric interaction primitive (GIP) decoder on R3 x SO(3) x S++ x S2 (GIPD eqs. 8-11, 14).

Fifteen ProDMP channels (:mod:`cmpjax.primitives.prodmp`) on one phase, in the tangent
coordinates of GIPD Sec. III-B/C::

    X = [ p (3) | r = 2 Log(q q0^-1) (3) | z_K = Mandel(Log_K0 K) (6) | u_n = Log_n0 n (3) ]   (15)

decoded by ``X(t) = xi1(t) X_b + xi2(t) Xdot_b + H(t) theta`` (GIPD eq. 8) and mapped back to the
manifolds with ``q = Exp(r/2) q0`` (eq. 9), ``K = Exp_K0(U)`` (eq. 10, affine-invariant) and
``n = Exp_n0(u_n)`` with ``Theta_n = (I - n0 n0^T) Theta~_n`` (eq. 11). The charts are centred at
the boundary state (``q0, K0, n0``), so ``X_b = [p_b, 0, 0, 0]`` and
``Xdot_b = [pdot_b, omega_b, Mandel(Kdot_b), (I - n0 n0^T) ndot_b]`` (the differential of each
log map at its base is the identity; ``omega`` is the world-frame angular velocity, rad/s).

``vectorize`` is ``V(G)`` of GIPD Sec. III-C (the diffusion state); ``decode_coords`` returns
``V(decode(...))`` directly, without the manifold round trip (identical while ``|r| < pi``).
Everything is linear up to the final exp maps, differentiable (safe gradients at the chart
centre) and vmappable; the basis depends only on ``(times, boundary.t)``, so keep those unbatched
(one basis per call) when decoding large batches.

Hemisphere: ``n`` stays in the open hemisphere of ``n0`` while ``|u_n| < pi/2``; larger tangents
are legal (Riemannian exp) but cross the equator.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing
from cmpjax._precision import full_precision
from cmpjax.geometry import quaternion as quat
from cmpjax.geometry import sphere, spd
from cmpjax.primitives import prodmp

DIM = 15
_SL_P, _SL_R, _SL_K, _SL_N = slice(0, 3), slice(3, 6), slice(6, 12), slice(12, 15)


@struct.dataclass
class GIPConfig:
    """Static decoder configuration (hashable): the ProDMP every channel uses (GIPD eq. 8).

    Attributes:
      prodmp: :class:`prodmp.ProDMPConfig` (``n_basis`` weight basis functions per channel, so
        ``N + 1`` parameters per channel; gain ``alpha``; phase decay; the horizon ``tau`` s the
        phase is scaled with; quadrature).
    """
    prodmp: prodmp.ProDMPConfig = struct.field(pytree_node=False, default=prodmp.ProDMPConfig())

    @property
    def n_params(self) -> int:
        return int(self.prodmp.n_basis) + 1


@struct.dataclass
class GIPParams:
    """ProDMP parameters ``[w_1..w_N, g]`` per channel (GIPD eq. 13).

    Attributes: ``theta_p (..., 3, N+1)`` m; ``theta_q (..., 3, N+1)`` rad (rotation-vector chart);
    ``theta_K (..., 6, N+1)`` Mandel tangent at K0 (N/m); ``theta_n (..., 3, N+1)`` S2 tangent at n0
    (rad; projected onto the tangent plane by the decoder, eq. 11).
    """
    theta_p: jnp.ndarray
    theta_q: jnp.ndarray
    theta_K: jnp.ndarray
    theta_n: jnp.ndarray

    def stack(self) -> jnp.ndarray:
        """``(..., 15, N+1)`` in the channel order of ``X``."""
        return jnp.concatenate([self.theta_p, self.theta_q, self.theta_K, self.theta_n], axis=-2)

    @classmethod
    def unstack(cls, theta) -> "GIPParams":
        """Inverse of :meth:`stack` for ``theta (..., 15, N+1)`` (e.g. a network output)."""
        theta = jnp.asarray(theta)
        if theta.ndim < 2 or theta.shape[-2] != DIM:
            raise ValueError(f"theta must have shape (..., 15, N+1), got {tuple(theta.shape)}")
        return cls(theta[..., _SL_P, :], theta[..., _SL_R, :], theta[..., _SL_K, :], theta[..., _SL_N, :])


@struct.dataclass
class GIPBoundary:
    """Boundary state at time ``t`` (s): ``p (..., 3)`` m, ``pdot`` m/s, ``q (..., 4)`` wxyz,
    ``omega (..., 3)`` world-frame rad/s, ``K (..., 3, 3)`` SPD N/m, ``Kdot (..., 3, 3)`` symmetric
    N/(m s), ``n (..., 3)`` unit, ``ndot (..., 3)`` 1/s. ``q, K, n`` are also the chart centres."""
    t: jnp.ndarray
    p: jnp.ndarray
    pdot: jnp.ndarray
    q: jnp.ndarray
    omega: jnp.ndarray
    K: jnp.ndarray
    Kdot: jnp.ndarray
    n: jnp.ndarray
    ndot: jnp.ndarray


@struct.dataclass
class GIPTrajectory:
    """Decoded GIP: ``p (..., T, 3)``, ``q (..., T, 4)`` unit, ``K (..., T, 3, 3)`` SPD, ``n (..., T, 3)`` unit."""
    p: jnp.ndarray
    q: jnp.ndarray
    K: jnp.ndarray
    n: jnp.ndarray


def boundary(p, q, K, n, pdot=None, omega=None, Kdot=None, ndot=None, t=0.0) -> GIPBoundary:
    """Build a :class:`GIPBoundary`, validating shapes; velocities default to zero.

    ``q`` and ``n`` are normalised; ``K`` is symmetrised (must be SPD).
    """
    p = trailing("p", p, (3,))
    dt = jnp.result_type(p, jnp.float32)
    p = p.astype(dt)
    q = quat.normalize(trailing("q", q, (4,)).astype(dt))
    K = trailing("K", K, (3, 3)).astype(dt)
    K = 0.5 * (K + jnp.swapaxes(K, -1, -2))
    n = trailing("n", n, (3,)).astype(dt)
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    z3 = jnp.zeros_like(p)
    pdot = z3 if pdot is None else trailing("pdot", pdot, (3,)).astype(dt)
    omega = z3 if omega is None else trailing("omega", omega, (3,)).astype(dt)
    Kdot = jnp.zeros_like(K) if Kdot is None else trailing("Kdot", Kdot, (3, 3)).astype(dt)
    ndot = jnp.zeros_like(n) if ndot is None else trailing("ndot", ndot, (3,)).astype(dt)
    return GIPBoundary(t=jnp.asarray(t, dt), p=p, pdot=pdot, q=q, omega=omega, K=K, Kdot=Kdot, n=n, ndot=ndot)


def boundary_coords(b: GIPBoundary):
    """``(X_b, Xdot_b)``, each ``(..., 15)``: boundary value and velocity in the tangent coordinates."""
    z = jnp.zeros(b.p.shape[:-1] + (DIM - 3,), b.p.dtype)
    X_b = jnp.concatenate([b.p, z], axis=-1)
    Xd_b = jnp.concatenate([b.pdot, b.omega, spd.to_mandel(b.Kdot), sphere.project_tangent(b.n, b.ndot)], axis=-1)
    return X_b, Xd_b


def _project_theta_n(theta, n0):
    """GIPD eq. 11: ``(I - n0 n0^T) Theta~_n`` on the rows 12:15 of ``theta (..., 15, N+1)``."""
    tn = theta[..., _SL_N, :]
    tn = tn - n0[..., :, None] * jnp.sum(n0[..., :, None] * tn, axis=-2, keepdims=True)
    return jnp.concatenate([theta[..., :12, :], tn], axis=-2)


def basis(times, t_b=0.0, config: GIPConfig = GIPConfig()) -> prodmp.ProDMPBasis:
    """Shared ProDMP basis for decoding at ``times (T,)`` with boundary time ``t_b`` (s)."""
    return prodmp.basis(config.prodmp, times, t_b)


@full_precision
def decode_coords_with_basis(params: GIPParams, b: GIPBoundary, B: prodmp.ProDMPBasis, with_velocity=False):
    """Tangent-coordinate trajectory ``X (..., T, 15)`` = ``V(decode(...))`` (GIPD eqs. 8, 11, 14).

    With ``with_velocity`` also returns ``Xdot (..., T, 15)`` (per second).
    """
    theta = _project_theta_n(params.stack(), b.n)
    X_b, Xd_b = boundary_coords(b)
    X, Xd = prodmp.decode_with_basis(B, theta, X_b, Xd_b)
    return (X, Xd) if with_velocity else X


def decode_coords(params: GIPParams, b: GIPBoundary, times, config: GIPConfig = GIPConfig(), with_velocity=False):
    """:func:`decode_coords_with_basis` computing the basis for ``times (T,)`` and ``b.t``."""
    return decode_coords_with_basis(params, b, basis(times, b.t, config), with_velocity)


@full_precision
def unvectorize(X, b: GIPBoundary) -> GIPTrajectory:
    """``V^-1``: tangent coordinates ``X (..., T, 15)`` -> :class:`GIPTrajectory` (GIPD eqs. 9-11)."""
    X = trailing("X", X, (DIM,))
    p = X[..., _SL_P]
    q = quat.exp_at(b.q[..., None, :], X[..., _SL_R])
    K = spd.exp_at(b.K[..., None, :, :], spd.from_mandel(X[..., _SL_K]))
    n = sphere.exp_at(b.n[..., None, :], X[..., _SL_N])
    return GIPTrajectory(p=p, q=q, K=K, n=n)


@full_precision
def vectorize(traj: GIPTrajectory, b: GIPBoundary):
    """``V(G)`` of GIPD Sec. III-C: ``X (..., T, 15)`` = ``[p, 2 Log(q q0^-1), Mandel(Log_K0 K), Log_n0 n]``."""
    r = quat.log_at(b.q[..., None, :], traj.q)
    zK = spd.to_mandel(spd.log_at(b.K[..., None, :, :], traj.K))
    un = sphere.log_at(b.n[..., None, :], traj.n)
    return jnp.concatenate([trailing("p", traj.p, (3,)), r, zK, un], axis=-1)


def decode_with_basis(params: GIPParams, b: GIPBoundary, B: prodmp.ProDMPBasis) -> GIPTrajectory:
    """Geometric decoder ``D_geom`` (GIPD eq. 14) with a precomputed basis."""
    return unvectorize(decode_coords_with_basis(params, b, B), b)


def decode(params: GIPParams, b: GIPBoundary, times, config: GIPConfig = GIPConfig()) -> GIPTrajectory:
    """Geometric decoder ``D_geom(Theta; s_t)`` (GIPD eq. 14) at ``times (T,)`` s.

    Args:
      params: :class:`GIPParams` with ``N + 1 == config.n_params`` columns.
      b: :class:`GIPBoundary` at time ``b.t`` (exactly met: ``p, q, K, n`` and velocities).
      times: decoding times ``(T,)`` (policy or control rate), s.

    Returns:
      :class:`GIPTrajectory` with ``T`` samples.
    """
    return decode_with_basis(params, b, basis(times, b.t, config))


@full_precision
def fit(traj: GIPTrajectory, b: GIPBoundary, times, config: GIPConfig = GIPConfig(), ridge=0.0) -> GIPParams:
    """Least-squares GIP parameters of a demonstrated horizon in the tangent coordinates.

    ``theta = argmin ||H theta - (V(traj) - xi1 X_b - xi2 Xdot_b)||^2`` per channel
    (:func:`prodmp.lstsq_theta`); the boundary (incl. velocities) is taken as given.
    """
    X = vectorize(traj, b)
    B = basis(times, b.t, config)
    if B.H.ndim != 2 or B.H.shape[0] != X.shape[-2]:
        raise ValueError(f"times must have shape ({X.shape[-2]},), got {tuple(jnp.shape(times))}")
    X_b, Xd_b = boundary_coords(b)
    target = X - B.xi1[:, None] * X_b[..., None, :] - B.xi2[:, None] * Xd_b[..., None, :]
    return GIPParams.unstack(prodmp.lstsq_theta(B.H, target, ridge))
