"""Algorithm 1 of the energy-tank paper as a rollout executor, for a held pose (Energy tanks
Sec. IV, the fixed-pose experiment of Sec. V-A), and the force-threshold detector it is compared
with.

Every control tick, per Cartesian DoF ``m`` of the TCP ``[x, y, z, rx, ry, rz]``:

    P_in,m = xdot_m F_e,m                        (eq. 2; F_e the sensed wrench on the robot)
    E_m   <- tank step with P_d(sigma2_m)        (eqs. 3-4, 14-15: ``control.energy_tank.step``)
    K_m    = K_P,m (1 - h_m) + K_min,m h_m       (eq. 16)
    h_m >= h_th: a via-point on DoF m at its current value (eq. 17, D = diag(trigger))

``F_e`` is the rollout's sensed TCP wrench, ``(J J^T)^-1 J tau_ext``: the eq.-9 estimate from
the external joint torques, whose momentum-observer form is a first-order low-pass of the same
torques (``control.observer``; tests/test_operator.py checks that); give the rollout
``sensing_params(cutoff_hz=K_o / (2 pi))`` to include the observer's lag. For a held pose the
KMP's reference is one point with a constant variance ``sigma2 (6,)`` per DoF (the paper's
``Sigma``), held as the paper's ``xi``: position and axis-angle orientation (world frame, the
rotation from the starting orientation ``quat0``, so the chart is centred away from its cut). A
via-point on DoF ``m`` moves that one coordinate of the held ``xi`` to the TCP's (and keeps it
there once the person lets go); nothing else of the reference changes.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from cmpjax.control import energy_tank, impedance
from cmpjax.geometry import quaternion


@struct.dataclass
class HoldState:
    """One world: ``tank`` (energy_tank.State, (6,)), the held reference ``xi (6,)`` (position [m],
    axis-angle rotation from ``quat0 (4,)`` [rad], world frame) and the KMP variance per DoF
    ``sigma2 (6,)`` [m^2, rad^2]."""

    tank: energy_tank.State
    xi: jnp.ndarray
    quat0: jnp.ndarray
    sigma2: jnp.ndarray


def pose_xi(pos, quat, quat0) -> jnp.ndarray:
    """``(..., 6)`` position and axis-angle rotation from ``quat0`` (world frame) of TCP poses
    ``pos (..., 3)``, ``quat (..., 4)``."""
    return jnp.concatenate([jnp.asarray(pos, jnp.float32), quaternion.log_at(quat0, quat)], -1)


def init_hold(pos, quat, sigma2) -> HoldState:
    """Empty tanks holding ``pos (..., 3)``, ``quat (..., 4)`` with variances ``sigma2 (..., 6)``."""
    quat = jnp.asarray(quat, jnp.float32)
    xi = pose_xi(pos, quat, quat)
    return HoldState(tank=energy_tank.State(E=jnp.zeros_like(xi)), xi=xi, quat0=quat,
                     sigma2=jnp.broadcast_to(jnp.asarray(sigma2, jnp.float32), xi.shape))


def hold_step(params: energy_tank.Params, es: HoldState, plan, obs, wrench, t_plan, key):
    """Rollout executor (``ParamFn(hold_step, params)``; module docstring). Logs ``aux``: tank
    energies ``E``, ratios ``h``, stiffness ``K`` and the via-point mask ``trigger`` (6,) each."""
    r = obs.robot
    tank, out = energy_tank.step(params, es.tank, energy_tank.Inputs(xdot=r.tcp_vel, F_e=wrench, sigma2=es.sigma2))
    trig = out.trigger & out.valid
    xi = jnp.where(trig, pose_xi(r.tcp_pos, r.tcp_quat, es.quat0), es.xi)      # eq. 17 per DoF
    quat = quaternion.exp_at(es.quat0, xi[3:])
    ref = impedance.impedance_ref(xi[:3], quat, jnp.diag(out.K[:3]), jnp.diag(out.K[3:]))
    aux = {"E": out.E, "h": out.h, "K": out.K, "trigger": trig}
    return es.replace(tank=tank, xi=xi), ref, aux


@struct.dataclass
class ThresholdParams:
    """The force-threshold baseline: DoF ``m`` counts as corrected while ``|F_e,m| > F_th,m``
    (``(6,)`` [N, Nm]); it then holds stiffness ``K_min`` in that DoF (else ``K_P``, both ``(6,)``)
    and takes the same DoF-specific via-points as the tanks."""

    F_th: jnp.ndarray
    K_P: jnp.ndarray
    K_min: jnp.ndarray


def threshold_params(F_th, K_P=(1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0), K_min=None) -> ThresholdParams:
    """:class:`ThresholdParams` (``K_min`` defaults to ``0.1 K_P``, like the tanks').

    Raises:
      ValueError: a non-positive threshold, or ``K_min`` above ``K_P``.
    """
    f = jnp.float32
    F_th, K_P = jnp.broadcast_to(jnp.asarray(F_th, f), (6,)), jnp.broadcast_to(jnp.asarray(K_P, f), (6,))
    K_min = 0.1 * K_P if K_min is None else jnp.broadcast_to(jnp.asarray(K_min, f), (6,))
    if not bool(jnp.all(F_th > 0)) or not bool(jnp.all((K_min >= 0) & (K_min <= K_P))):
        raise ValueError(f"need F_th > 0 and 0 <= K_min <= K_P, got F_th={F_th}, K_P={K_P}, K_min={K_min}")
    return ThresholdParams(F_th=F_th, K_P=K_P, K_min=K_min)


def threshold_step(params: ThresholdParams, es: HoldState, plan, obs, wrench, t_plan, key):
    """Rollout executor of the threshold baseline (``ParamFn(threshold_step, params)``, the same
    :class:`HoldState`; its tank is unused). Logs ``aux``: ``K`` and ``trigger`` (6,). A non-finite
    wrench triggers nothing."""
    r = obs.robot
    trig = jnp.isfinite(wrench) & (jnp.abs(jnp.where(jnp.isfinite(wrench), wrench, 0.0)) > params.F_th)
    K = jnp.where(trig, params.K_min, params.K_P)
    xi = jnp.where(trig, pose_xi(r.tcp_pos, r.tcp_quat, es.quat0), es.xi)
    ref = impedance.impedance_ref(xi[:3], quaternion.exp_at(es.quat0, xi[3:]), jnp.diag(K[:3]), jnp.diag(K[3:]))
    return es.replace(xi=xi), ref, {"K": K, "trigger": trig}
