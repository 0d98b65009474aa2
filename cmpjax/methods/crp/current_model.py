"""Motor current <-> joint torque model for simulated dexterous hands, CRP Sec. C (eqs. 19-22).

Forward model (measured current to joint torque):

    tau_em    = k_tau (I - I0)                                          (eq. 19)
    tau_joint = eta r tau_em - tau_fric - tau_dyn - tau_bias + eps      (eq. 20)
    tau_fric  = b qd + c sgn(qd) + tau_strib                            (eq. 21)
    tau_bias  = g(q) + tau_cable(q) + tau_backlash(h)                   (eq. 22)

The Stribeck term is the usual exponential bump (reconstruction: the paper does not give its form)
``tau_strib = (c_s - c) exp(-(qd / v_s)^2) sgn(qd)``, so the total static friction is ``c_s``.
``sgn`` is ``tanh(qd / v_eps)`` when ``v_eps > 0`` (smooth, differentiable) and the exact sign for
``v_eps = 0``. ``tau_cable`` is a linear spring ``k_cable (q - q_cable)`` (reconstruction); gravity,
dynamics and backlash/history terms are inputs (e.g. from MuJoCo's ``qfrc_bias``).

For simulation, :func:`measured_current` inverts the model: given the torque the simulated joint
delivers, it returns the current a real motor would draw, plus noise. Arrays broadcast over leading
axes; parameters are per joint ``(n_j,)`` or scalars. Units: A, Nm, rad/s.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class CurrentModelParams:
    """Per-joint motor and transmission parameters (each scalar or ``(n_j,)``).

    Attributes:
      k_tau: torque constant (Nm/A).  I0: current offset (A).  eta: transmission efficiency in (0, 1].
      r: transmission ratio.  b: viscous friction (Nm s/rad).  c: Coulomb friction (Nm).
      c_s: static (Stribeck peak) friction (Nm); ``c_s = c`` disables the Stribeck bump.
      v_s: Stribeck velocity (rad/s).  v_eps: sign smoothing velocity (rad/s; 0 = exact sign).
      k_cable, q_cable: cable / tendon spring (Nm/rad, rad).  noise_std: torque noise ``eps`` std (Nm).
    """

    k_tau: jnp.ndarray = 0.1
    I0: jnp.ndarray = 0.0
    eta: jnp.ndarray = 0.9
    r: jnp.ndarray = 1.0
    b: jnp.ndarray = 0.0
    c: jnp.ndarray = 0.0
    c_s: jnp.ndarray = 0.0
    v_s: jnp.ndarray = 0.05
    v_eps: jnp.ndarray = 0.0
    k_cable: jnp.ndarray = 0.0
    q_cable: jnp.ndarray = 0.0
    noise_std: jnp.ndarray = 0.0


def _sgn(p: CurrentModelParams, qd):
    v_eps = jnp.asarray(p.v_eps, jnp.result_type(qd, float))
    safe = jnp.where(v_eps > 0, v_eps, 1.0)
    return jnp.where(v_eps > 0, jnp.tanh(qd / safe), jnp.sign(qd))


def friction(p: CurrentModelParams, qd) -> jnp.ndarray:
    """Viscous + Coulomb + Stribeck friction torque, CRP eq. 21 (Stribeck form: reconstruction)."""
    s = _sgn(p, qd)
    strib = (p.c_s - p.c) * jnp.exp(-((qd / p.v_s) ** 2)) * s
    return p.b * qd + p.c * s + strib


def bias_torque(p: CurrentModelParams, q, tau_gravity=0.0, tau_backlash=0.0) -> jnp.ndarray:
    """``tau_bias = g(q) + k_cable (q - q_cable) + tau_backlash``, CRP eq. 22 (cable spring: reconstruction)."""
    return tau_gravity + p.k_cable * (q - p.q_cable) + tau_backlash


def joint_torque(p: CurrentModelParams, I, q, qd, tau_dyn=0.0, tau_gravity=0.0, tau_backlash=0.0,
                 eps=0.0) -> jnp.ndarray:
    """Joint torque from measured current, CRP eqs. 19-22: ``eta r k_tau (I - I0) - tau_fric - tau_dyn - tau_bias + eps``."""
    tau_em = p.k_tau * (I - p.I0)                                                  # eq. 19
    return (p.eta * p.r * tau_em - friction(p, qd) - tau_dyn
            - bias_torque(p, q, tau_gravity, tau_backlash) + eps)                  # eq. 20


def measured_current(p: CurrentModelParams, tau_joint, q, qd, key=None, tau_dyn=0.0, tau_gravity=0.0,
                     tau_backlash=0.0) -> jnp.ndarray:
    """Simulated motor current for a joint delivering ``tau_joint``: the inverse of :func:`joint_torque`.

    ``I = I0 + (tau_joint + tau_fric + tau_dyn + tau_bias - eps) / (eta r k_tau)`` with
    ``eps ~ N(0, noise_std^2)`` when ``key`` is given (no noise otherwise).
    """
    tau_joint = jnp.asarray(tau_joint)
    eps = 0.0
    if key is not None:
        shape = jnp.broadcast_shapes(tau_joint.shape, jnp.shape(q), jnp.shape(qd), jnp.shape(p.noise_std))
        eps = p.noise_std * jax.random.normal(key, shape, jnp.result_type(tau_joint, float))
    need = tau_joint + friction(p, qd) + tau_dyn + bias_torque(p, q, tau_gravity, tau_backlash) - eps
    return p.I0 + need / (p.eta * p.r * p.k_tau)


@struct.dataclass
class SensorParams:
    """What the motor driver adds to the current it reports (CRP eq. 24's ``eps^I``).

    Attributes:
      quant_step: current resolution [A] (a Dynamixel XC330 reports in 2.69 mA steps).
      spike_prob: chance per joint and frame of an isolated communication / PWM spike.
      spike_amp: a spike's magnitude [A] (its sign is random).
    """

    quant_step: jnp.ndarray = 0.00269
    spike_prob: jnp.ndarray = 0.002
    spike_amp: jnp.ndarray = 0.2


def sensed_current(p: CurrentModelParams, s: SensorParams, tau_motor, q, qd, key) -> jnp.ndarray:
    """The current a hand's motor driver reports while its actuator delivers ``tau_motor``.

    ``tau_motor`` is the simulated actuator torque at the joint, i.e. ``eta r k_tau (I - I0)`` of eq.
    19, before the joint's friction and cable spring (which the simulation applies to the joint:
    eqs. 20-22 hold there by construction). So the current is :func:`measured_current` of the net
    joint torque ``tau_motor - tau_fric - tau_cable`` (the friction and cable terms cancel), with
    the torque noise ``eps`` of eq. 20, then the driver's quantisation and spikes (eq. 24).

    Args:
      tau_motor, q, qd: ``(..., n_j)`` [Nm, rad, rad/s].  key: a PRNG key (noise and spikes).

    Returns:
      ``(..., n_j)`` reported current [A].
    """
    tau_motor = jnp.asarray(tau_motor)
    k_eps, k_spike, k_sign = jax.random.split(key, 3)
    tau_joint = tau_motor - friction(p, qd) - bias_torque(p, q)
    I = measured_current(p, tau_joint, q, qd, key=k_eps)
    spike = jax.random.bernoulli(k_spike, s.spike_prob, I.shape)
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, I.shape), 1.0, -1.0)
    I = I + jnp.where(spike, sign * s.spike_amp, 0.0)
    step = jnp.asarray(s.quant_step, I.dtype)
    return jnp.where(step > 0, jnp.round(I / jnp.where(step > 0, step, 1.0)) * step, I)
