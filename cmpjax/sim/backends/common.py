"""Pieces shared by the ``mujoco`` and ``mjx`` backends: the static scene index and raw -> SimObs.

Both backends gather the same "raw" per-world arrays (names of MjData fields, full model sizes) and
``build_obs`` turns them into a ``SimObs`` in JAX, so the two fill observations identically.

Raw arrays (one world):
  time (), qpos (nq,), qvel (nv,), jac (6, nv) TCP site Jacobian [lin; ang], M (nv, nv),
  qfrc_bias, qfrc_gravcomp, qfrc_smooth, qfrc_constraint, qfrc_passive, qfrc_actuator (nv,),
  tcp_pos (3,), tcp_mat (9,),
  xpos (nbt, 3), xquat (nbt, 4), cvel (nbt, 6) [ang, lin] about com_root (nbt, 3),
  contact_force (npair,).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from cmpjax.geometry import quaternion
from cmpjax.sim.robots import RobotInfo
from cmpjax.control.robot_state import RobotState
from cmpjax.sim.types import SensorSpec, SimObs


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A compiled scene with everything a backend needs (static).

    Attributes:
      model: compiled ``mujoco.MjModel`` (nominal parameters).
      robot: RobotInfo.  sensors: SensorSpec.
      control_dt: control period [s];  substeps: physics steps per control tick.
    """

    model: mujoco.MjModel
    robot: RobotInfo
    sensors: SensorSpec
    control_dt: float
    substeps: int

    @property
    def index(self) -> "SceneIndex":
        return scene_index(self.model, self.robot, self.sensors)


def scene_from_task(task, condition: str = "nominal") -> Scene:
    """Compile ``task.build_spec(condition)`` and check its timestep against the task rates."""
    model = task.build_spec(condition).compile()
    expect = task.control_dt / task.physics_substeps
    if abs(model.opt.timestep - expect) > 1e-9:
        raise ValueError(f"task {task.name!r}: option.timestep {model.opt.timestep} != control_dt / "
                         f"physics_substeps = {expect}")
    return Scene(model=model, robot=task.robot_info, sensors=task.sensors, control_dt=float(task.control_dt),
                 substeps=int(task.physics_substeps))


@dataclasses.dataclass(frozen=True, eq=False)
class SceneIndex:
    """Static integer indices into model arrays (numpy)."""

    arm_qadr: np.ndarray      # (n,) qpos addresses of the robot joints
    arm_dadr: np.ndarray      # (n,) dof addresses
    arm_act: np.ndarray       # (n,) actuator ids (ctrl order = robot joint order)
    tcp_site: int
    body_ids: np.ndarray      # (nbt,) tracked bodies
    body_root: np.ndarray     # (nbt,) their root body ids (for cvel's reference point)
    joint_qadr: np.ndarray    # (njt,) tracked joints
    joint_dadr: np.ndarray
    pair_weight: np.ndarray   # (ngeom * ngeom, npair) 1 where geom pair (g1, g2) counts for a pair

    @property
    def npair(self) -> int:
        return self.pair_weight.shape[1]


def _id(model, obj, name, what):
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise ValueError(f"{what} {name!r} not found in the model")
    return i


def _geoms_of(model, name) -> list[int]:
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if g >= 0:
        return [g]
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if b < 0:
        raise ValueError(f"contact pair entry {name!r} is neither a geom nor a body")
    return [int(i) for i in np.nonzero(model.geom_bodyid == b)[0]]


def scene_index(model: mujoco.MjModel, robot: RobotInfo, sensors: SensorSpec) -> SceneIndex:
    """Resolve names in ``robot`` and ``sensors`` to indices; raises ValueError on unknown names."""
    J = mujoco.mjtObj
    jids = [_id(model, J.mjOBJ_JOINT, n, "robot joint") for n in robot.joints]
    aids = [_id(model, J.mjOBJ_ACTUATOR, n, "robot actuator") for n in robot.actuators]
    bids = [_id(model, J.mjOBJ_BODY, n, "tracked body") for n in sensors.tracked_bodies]
    tj = [_id(model, J.mjOBJ_JOINT, n, "tracked joint") for n in sensors.tracked_joints]
    for n, j in zip(sensors.tracked_joints, tj):
        if int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError(f"tracked joint {n!r} must be a hinge or slide joint")
    ng = model.ngeom
    W = np.zeros((ng * ng, len(sensors.contact_pairs)), np.float64)
    for k, (a, b) in enumerate(sensors.contact_pairs):
        for ga in _geoms_of(model, a):
            for gb in _geoms_of(model, b):
                W[ga * ng + gb, k] = 1.0
                W[gb * ng + ga, k] = 1.0
    i32 = lambda x: np.asarray(x, np.int32).reshape(-1)
    return SceneIndex(arm_qadr=i32(model.jnt_qposadr[jids]), arm_dadr=i32(model.jnt_dofadr[jids]),
                      arm_act=i32(aids), tcp_site=_id(model, J.mjOBJ_SITE, robot.tcp_site, "tcp site"),
                      body_ids=i32(bids), body_root=i32(model.body_rootid[bids] if bids else []),
                      joint_qadr=i32(model.jnt_qposadr[tj] if tj else []),
                      joint_dadr=i32(model.jnt_dofadr[tj] if tj else []), pair_weight=W)


def build_obs(raw: dict, idx: SceneIndex) -> SimObs:
    """Raw arrays of ONE world (see module docstring) -> SimObs (vmap for a batch)."""
    a = idx.arm_dadr
    qd = raw["qvel"][a]
    jac = raw["jac"][:, a]
    robot = RobotState(
        q=raw["qpos"][idx.arm_qadr], qd=qd,
        tcp_pos=raw["tcp_pos"], tcp_quat=quaternion.from_matrix(raw["tcp_mat"].reshape(3, 3)),
        tcp_vel=jac @ qd, jac=jac, mass=raw["M"][a][:, a],
        bias=(raw["qfrc_bias"] - raw["qfrc_gravcomp"])[a],
        tau_ext=external_torque(raw)[a])
    cvel = raw["cvel"]
    ang, lin = cvel[:, :3], cvel[:, 3:]
    lin_origin = lin + jnp.cross(ang, raw["xpos"] - raw["com_root"])
    return SimObs(robot=robot, body_pos=raw["xpos"], body_quat=raw["xquat"],
                  body_vel=jnp.concatenate([lin_origin, ang], axis=-1),
                  joint_pos=raw["qpos"][idx.joint_qadr], joint_vel=raw["qvel"][idx.joint_dadr],
                  contact_force=raw["contact_force"], time=raw["time"])


def external_torque(raw: dict) -> jnp.ndarray:
    """(nv,) generalized external force: constraint + ``qfrc_applied`` + projected ``xfrc_applied``,
    i.e. ``qfrc_smooth + qfrc_constraint - qfrc_passive - qfrc_actuator + qfrc_bias`` (MuJoCo's
    ``qfrc_smooth = passive - bias + applied + actuator + J^T xfrc``)."""
    return (raw["qfrc_smooth"] + raw["qfrc_constraint"] - raw["qfrc_passive"] - raw["qfrc_actuator"]
            + raw["qfrc_bias"])
