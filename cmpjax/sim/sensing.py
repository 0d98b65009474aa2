"""FR3-style TCP wrench sensing from external joint torques.

The FR3 estimates the external wrench at the TCP ("O_F_ext_hat_K") from its external joint torques;
here ``RobotState.tau_ext`` (constraint + applied joint forces) plays ``tau_ext_hat``:

    F_raw = (J J^T + lambda^2 I)^-1 J tau_ext         (least-squares solution of J^T F = tau_ext)
    F_meas = F_raw + bias + noise_std * N(0, I)
    F_k = F_{k-1} + alpha (F_meas - F_{k-1}),  alpha = 1 - exp(-2 pi f_c dt)   (first-order low-pass)

Convention: the wrench ``[force N, torque Nm about the TCP]`` that the environment exerts ON the
robot at the TCP, in the base (= world) frame, like libfranka's ``O_F_ext_hat_K``. Pressing down on
a table gives ``F_z > 0``. ``cutoff_hz <= 0`` disables the filter. Non-finite input holds the last
filtered value (control-path rule: never NaN).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax.geometry import cholesky
from cmpjax.control.robot_state import RobotState


@struct.dataclass
class SensingParams:
    """Wrench-sensor model (a pytree).

    Attributes:
      bias: (6,) constant offset [N, Nm].  noise_std: (6,) white-noise std [N, Nm].
      cutoff_hz: () low-pass cutoff [Hz] (<= 0: no filter).  dt: () sample period [s].
      jac_damping: () lambda of the damped least squares.
    """

    bias: jnp.ndarray
    noise_std: jnp.ndarray
    cutoff_hz: jnp.ndarray
    dt: jnp.ndarray
    jac_damping: jnp.ndarray


@struct.dataclass
class SensingState:
    """Filter state: ``wrench`` (6,) last filtered value, ``started`` () bool (first sample passes)."""

    wrench: jnp.ndarray
    started: jnp.ndarray


def sensing_params(*, dt: float = 0.002, bias=(0.0,) * 6, noise_std=(0.0,) * 6, cutoff_hz: float = 0.0,
                   jac_damping: float = 1e-3) -> SensingParams:
    """SensingParams with defaults: ideal sensor (no bias, noise or filter)."""
    f = jnp.float32
    return SensingParams(bias=jnp.broadcast_to(jnp.asarray(bias, f), (6,)),
                         noise_std=jnp.broadcast_to(jnp.asarray(noise_std, f), (6,)),
                         cutoff_hz=jnp.asarray(cutoff_hz, f), dt=jnp.asarray(dt, f),
                         jac_damping=jnp.asarray(jac_damping, f))


def init(params: SensingParams) -> SensingState:
    """Initial filter state (zeros, not started)."""
    return SensingState(wrench=jnp.zeros_like(params.bias), started=jnp.asarray(False))


def wrench_from_torque(jac, tau_ext, jac_damping=1e-3) -> jnp.ndarray:
    """(6,) TCP wrench with ``J^T F = tau_ext`` in the damped least-squares sense.

    Args: jac (6, n) world TCP Jacobian; tau_ext (n,) external joint torques; jac_damping lambda.
    """
    JJt = jac @ jac.T + jac_damping ** 2 * jnp.eye(6, dtype=jac.dtype)
    return cholesky.spd_solve(JJt, jac @ tau_ext)


def estimate_wrench(params: SensingParams, state: RobotState, key: jax.Array, filt_state: SensingState):
    """One sensor sample for ONE world: returns ``(filt_state, wrench (6,))`` (base frame).

    See the module docstring for the model. ``key`` draws the noise.
    """
    raw = wrench_from_torque(state.jac, state.tau_ext, params.jac_damping)
    meas = raw + params.bias + params.noise_std * jax.random.normal(key, (6,), raw.dtype)
    ok = jnp.all(jnp.isfinite(meas))
    meas = jnp.where(ok, meas, filt_state.wrench)
    alpha = jnp.where(params.cutoff_hz > 0, 1.0 - jnp.exp(-2.0 * jnp.pi * jnp.abs(params.cutoff_hz) * params.dt), 1.0)
    alpha = jnp.where(filt_state.started, alpha, 1.0)
    w = filt_state.wrench + alpha * (meas - filt_state.wrench)
    return SensingState(wrench=w, started=filt_state.started | ok), w
