"""A camera-like view of the objects: what the robot's software sees instead of the true object state.

The paper's policies see camera images (GIPD Sec. IV); a simulator's exact object poses show
contact states that no camera resolves. This model turns the tracked objects' poses and joint
positions of a :class:`~cmpjax.sim.types.SimObs` into a camera's estimate of them; the robot's own
state (proprioception) stays exact. One world:

    frame k (one every ``period`` control ticks; t_0 = 0, t_k = (k period - 1) dt, the state the
    last tick before the frame saw):
      p_k = p(t_k) + b_p + e_p,        e_p ~ N(0, pos_std^2 I)          [m]
      q_k = Exp(b_r + e_r) q(t_k),     e_r ~ N(0, rot_std^2 I)          [rad, world-frame rotation vector]
      j_k = j(t_k) + b_j + e_j,        e_j ~ N(0, joint_std^2)          [rad or m]
    reading at tick i: frame ``k(i) - delay`` (sample-and-hold at the camera rate, ``delay`` frames
    of latency; before the first ``delay`` frames: frame 0)

with the calibration offsets ``b_p ~ N(0, bias_pos_std^2 I)``, ``b_r ~ N(0, bias_rot_std^2 I)``,
``b_j ~ N(0, bias_joint_std^2)`` drawn once per episode. :func:`view` replaces ``body_pos``,
``body_quat`` and ``joint_pos`` of the observation by the reading; velocities, contact forces and
the robot state are left as they are (no method's ``Task.observe`` reads them).

:func:`rollout.rollout(..., camera=CameraParams)` keeps a :class:`CameraState` per world: every
policy and executor gets the camera view (so the training data logs what inference sees), while the
task's events, success and the physics use the true state. ``camera=None`` (default) is the exact
view.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax.geometry import quaternion as quat
from cmpjax.sim.types import SimObs


@struct.dataclass
class CameraParams:
    """Camera noise (a pytree; ``period`` and ``delay`` are static).

    Attributes:
      pos_std, rot_std, joint_std: () per-frame noise std [m], [rad], [joint units].
      bias_pos_std, bias_rot_std, bias_joint_std: () per-episode calibration offset std (same units).
      period: control ticks between camera frames (>= 1).
      delay: frames of latency (>= 0).
    """

    pos_std: jnp.ndarray
    rot_std: jnp.ndarray
    joint_std: jnp.ndarray
    bias_pos_std: jnp.ndarray
    bias_rot_std: jnp.ndarray
    bias_joint_std: jnp.ndarray
    period: int = struct.field(pytree_node=False, default=1)
    delay: int = struct.field(pytree_node=False, default=0)


@struct.dataclass
class CameraState:
    """One world's camera: ``pos (delay+1, nb, 3)``, ``quat (delay+1, nb, 4)``, ``joint (delay+1, nj)``
    the last ``delay + 1`` frames, oldest first (the reading is ``[0]``); the episode's offsets
    ``bias_pos (nb, 3)``, ``bias_rot (nb, 3)``, ``bias_joint (nj,)``; ``tick ()`` int32 control ticks seen."""

    pos: jnp.ndarray
    quat: jnp.ndarray
    joint: jnp.ndarray
    bias_pos: jnp.ndarray
    bias_rot: jnp.ndarray
    bias_joint: jnp.ndarray
    tick: jnp.ndarray


def camera_params(*, control_dt: float, rate_hz: float = 30.0, latency_s: float = 0.067, pos_std: float = 0.002,
                  rot_std: float = 0.02, joint_std: float = 0.02, bias_pos_std: float = 0.003,
                  bias_rot_std: float = 0.03, bias_joint_std: float = 0.02) -> CameraParams:
    """CameraParams from physical units: ``rate_hz`` frames per second, ``latency_s`` seconds between
    an image and its use (rounded to whole frames); the std arguments as in :class:`CameraParams`."""
    if control_dt <= 0 or rate_hz <= 0 or latency_s < 0:
        raise ValueError(f"camera needs control_dt > 0, rate_hz > 0 and latency_s >= 0; got {control_dt}, "
                         f"{rate_hz} and {latency_s}")
    stds = dict(pos_std=pos_std, rot_std=rot_std, joint_std=joint_std, bias_pos_std=bias_pos_std,
                bias_rot_std=bias_rot_std, bias_joint_std=bias_joint_std)
    bad = {k: v for k, v in stds.items() if not v >= 0}
    if bad:
        raise ValueError(f"camera noise standard deviations must be >= 0, got {bad}")
    period = max(1, int(round(1.0 / (rate_hz * control_dt))))
    delay = int(round(latency_s / (period * control_dt)))
    return CameraParams(**{k: jnp.asarray(v, jnp.float32) for k, v in stds.items()}, period=period, delay=delay)


def _measure(params: CameraParams, s: CameraState, obs: SimObs, key):
    """One frame ``(pos (nb, 3), quat (nb, 4), joint (nj,))`` of the true state ``obs``."""
    kp, kr, kj = jax.random.split(key, 3)
    p = obs.body_pos + s.bias_pos + params.pos_std * jax.random.normal(kp, obs.body_pos.shape, obs.body_pos.dtype)
    r = s.bias_rot + params.rot_std * jax.random.normal(kr, s.bias_rot.shape, s.bias_rot.dtype)
    q = quat.normalize(quat.multiply(quat.exp(r), obs.body_quat))
    j = obs.joint_pos + s.bias_joint + params.joint_std * jax.random.normal(kj, obs.joint_pos.shape,
                                                                               obs.joint_pos.dtype)
    return p, q, j


def init(params: CameraParams, obs: SimObs, key) -> CameraState:
    """A new episode: offsets drawn, every buffered frame set to frame 0 of ``obs`` (one world)."""
    kb, kf = jax.random.split(key)
    kp, kr, kj = jax.random.split(kb, 3)
    nb, nj = obs.body_pos.shape[0], obs.joint_pos.shape[0]
    dt = obs.body_pos.dtype
    s = CameraState(pos=None, quat=None, joint=None,
                    bias_pos=params.bias_pos_std * jax.random.normal(kp, (nb, 3), dt),
                    bias_rot=params.bias_rot_std * jax.random.normal(kr, (nb, 3), dt),
                    bias_joint=params.bias_joint_std * jax.random.normal(kj, (nj,), dt),
                    tick=jnp.zeros((), jnp.int32))
    p, q, j = _measure(params, s, obs, kf)
    L = params.delay + 1
    rep = lambda x: jnp.broadcast_to(x, (L,) + x.shape)
    return s.replace(pos=rep(p), quat=rep(q), joint=rep(j))


def step(params: CameraParams, s: CameraState, obs: SimObs, key) -> CameraState:
    """After control tick ``s.tick`` (true state ``obs`` at its start): a new frame enters the
    buffer when the next tick starts a camera period (frame 0 is :func:`init`'s)."""
    nxt = s.tick + 1
    p, q, j = _measure(params, s, obs, key)
    new = nxt % params.period == 0
    # the frame is taken at the start of tick nxt; obs is the state at the start of tick s.tick, the
    # last one this world has seen (one control tick, <= 1 ms, earlier)
    push = lambda buf, x: jnp.where(new, jnp.concatenate([buf[1:], x[None]], 0), buf)
    return s.replace(pos=push(s.pos, p), quat=push(s.quat, q), joint=push(s.joint, j), tick=nxt)


def view(s: CameraState, obs: SimObs) -> SimObs:
    """``obs`` with the object poses and joint positions replaced by the camera's reading."""
    return obs.replace(body_pos=s.pos[0], body_quat=s.quat[0], joint_pos=s.joint[0])
