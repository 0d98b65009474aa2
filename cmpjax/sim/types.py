"""Data types shared by the simulation layer (robots, backends, sensing, tasks, rollout).

Every array type is a ``flax.struct.dataclass`` written for ONE world; batched values carry a
leading ``(B,)`` (and in logs ``(B, T)``) axis. Frames: "world" is the robot base frame (a single
robot is mounted at the world origin; in a scene of ``A > 1`` arms every arm's state is in the world
frame and ``SimObs.robot`` carries a leading ``(A,)`` arm axis). Quaternions are wxyz. Units: m, rad,
N, Nm, s.

Observation timing (both backends): ``SimObs`` is read after ``mj_forward`` at the current state
with the previous control applied, so kinematics, mass matrix and bias are exact for ``q, qd``,
while the constraint quantities (``tau_ext``, ``contact_force``) are those of the current state
solved with the previous tick's torques (like a torque sensor read before the new command).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
from flax import struct

# Failure reason codes of ``WorldStatus.reason``; they live in a JAX-free module for the worker processes.
from cmpjax.control.robot_state import RobotState
from cmpjax.sim.reasons import REASON_DIVERGED, REASON_NAMES, REASON_NAN, REASON_OK, REASON_SIM_WARNING  # noqa: F401


@struct.dataclass
class SimObs:
    """Full (privileged) observation of one world, filled identically by both backends.

    Attributes:
      robot: RobotState; with ``A > 1`` arms (``Task.robot_infos``) every field has a leading ``(A,)``.
      body_pos: (nbody_tracked, 3) world positions of ``SensorSpec.tracked_bodies`` [m].
      body_quat: (nbody_tracked, 4) wxyz.
      body_vel: (nbody_tracked, 6) [linear at the body origin, angular], world frame.
      joint_pos: (njoint_tracked,) positions of ``SensorSpec.tracked_joints`` (1-dof joints).
      joint_vel: (njoint_tracked,) their velocities.
      contact_force: (npair,) summed normal-force magnitude [N] over all active contacts between
        each ``SensorSpec.contact_pairs`` entry (geoms, or all geoms of a body).
      time: () simulation time [s].
    """

    robot: RobotState
    body_pos: jnp.ndarray
    body_quat: jnp.ndarray
    body_vel: jnp.ndarray
    joint_pos: jnp.ndarray
    joint_vel: jnp.ndarray
    contact_force: jnp.ndarray
    time: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """Static, declarative list of what a task observes besides the robot.

    Attributes:
      tracked_bodies: body names whose pose/twist go into ``SimObs.body_*``.
      tracked_joints: names of 1-dof (hinge/slide) joints for ``SimObs.joint_*``.
      contact_pairs: ``(a, b)`` name pairs; each name is a geom name, or a body name meaning all
        geoms of that body (geom names are tried first). Order is ``SimObs.contact_force`` order.
    """

    tracked_bodies: tuple[str, ...] = ()
    tracked_joints: tuple[str, ...] = ()
    contact_pairs: tuple[tuple[str, str], ...] = ()


@struct.dataclass
class PhysicsParams:
    """Per-world physics (one world; batch with a leading ``(B,)`` axis).

    Attributes:
      qpos0: (nq,) initial generalized positions of the whole model.
      qvel0: (nv,) initial generalized velocities.
      model: dict mapping ``MjModel`` field names to per-world values of that field's full shape,
        e.g. ``{"body_mass": (nbody,), "geom_friction": (ngeom, 3), "body_inertia": (nbody, 3)}``.
        Applied to each world's model at reset (mujoco backend) or vmapped into ``mjx.Model``
        (mjx backend). Use ``dict()`` for none.
      extra: dict of task-specific per-world values the backends ignore (e.g. a lever's torque
        profile parameters), read by ``Task.joint_torque``/``events_step`` code.
    """

    qpos0: jnp.ndarray
    qvel0: jnp.ndarray
    model: dict = struct.field(default_factory=dict)
    extra: dict = struct.field(default_factory=dict)


@struct.dataclass
class Events:
    """Task events at one control tick (one world). Flags are bools, ``progress`` in [0, 1]."""

    contact: jnp.ndarray
    contact_lost: jnp.ndarray
    stall: jnp.ndarray
    slip: jnp.ndarray
    jam: jnp.ndarray
    success: jnp.ndarray
    progress: jnp.ndarray

    @classmethod
    def none(cls) -> "Events":
        """All flags False, progress 0 (for tasks that do not report an event)."""
        f = jnp.asarray(False)
        return cls(f, f, f, f, f, f, jnp.asarray(0.0, jnp.float32))


@struct.dataclass
class WorldStatus:
    """Per-world health: ``failed`` (bool) and ``reason`` (int32 code, see ``REASON_NAMES``).

    A failed world is frozen (its state stops changing) and the batch goes on.
    """

    failed: jnp.ndarray
    reason: jnp.ndarray


Pytree = Any
