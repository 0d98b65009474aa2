"""Pieces shared by the ``mujoco`` and ``mjx`` backends: the static scene index and raw -> SimObs.

Both backends gather the same "raw" per-world arrays (names of MjData fields, full model sizes) and
``build_obs`` turns them into a ``SimObs`` in JAX, so the two fill observations identically.

Raw arrays (one world, ``A`` arms):
  time (), qpos (nq,), qvel (nv,), jac (A, 6, nv) TCP site Jacobians [lin; ang], M (nv, nv),
  qfrc_bias, qfrc_gravcomp, qfrc_smooth, qfrc_constraint, qfrc_passive, qfrc_actuator (nv,),
  tcp_pos (A, 3), tcp_mat (A, 9),
  xpos (nbt, 3), xquat (nbt, 4), cvel (nbt, 6) [ang, lin] about com_root (nbt, 3),
  contact_force (npair,).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cmpjax.geometry import quaternion
from cmpjax.sim.backends.mujoco_obs import add_pair_sensors, geoms_of
from cmpjax.sim.robots import RobotInfo
from cmpjax.control.robot_state import RobotState
from cmpjax.sim.types import SensorSpec, SimObs


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A compiled scene with everything a backend needs (static).

    Attributes:
      model: compiled ``mujoco.MjModel`` (nominal parameters).
      robots: RobotInfo per arm (``Task.robot_infos``).  sensors: SensorSpec.
      control_dt: control period [s];  substeps: physics steps per control tick.
      sensed_model: ``model`` plus one contact sensor per ``sensors.contact_pairs`` entry
        (``mujoco_obs.add_pair_sensors``; same physics), the model the ``mujoco`` backend steps.
    """

    model: mujoco.MjModel
    robots: tuple[RobotInfo, ...]
    sensors: SensorSpec
    control_dt: float
    substeps: int
    sensed_model: mujoco.MjModel | None = None

    @property
    def index(self) -> "SceneIndex":
        return scene_index(self.model, self.robots, self.sensors)


def scene_from_task(task, condition: str = "nominal") -> Scene:
    """Compile ``task.build_spec(condition)`` (and again with the contact-pair sensors) and check
    its timestep against the task rates."""
    spec = task.build_spec(condition)
    model = spec.compile()
    add_pair_sensors(spec, model, task.sensors.contact_pairs)
    sensed = spec.compile()
    expect = task.control_dt / task.physics_substeps
    if abs(model.opt.timestep - expect) > 1e-9:
        raise ValueError(f"task {task.name!r}: option.timestep {model.opt.timestep} != control_dt / "
                         f"physics_substeps = {expect}")
    return Scene(model=model, robots=tuple(task.robot_infos), sensors=task.sensors, control_dt=float(task.control_dt),
                 substeps=int(task.physics_substeps), sensed_model=sensed)


@dataclasses.dataclass(frozen=True, eq=False)
class SceneIndex:
    """Static integer indices into model arrays (numpy). With ``A`` arms of ``n`` joints each, the
    arm arrays list arm 0's joints, then arm 1's (``(A n,)``, the order of a flattened command)."""

    arm_qadr: np.ndarray      # (A n,) qpos addresses of the robot joints
    arm_dadr: np.ndarray      # (A n,) dof addresses
    arm_act: np.ndarray       # (A n,) actuator ids (ctrl order = robot joint order)
    tcp_sites: np.ndarray     # (A,) TCP site ids
    body_ids: np.ndarray      # (nbt,) tracked bodies
    body_root: np.ndarray     # (nbt,) their root body ids (for cvel's reference point)
    joint_qadr: np.ndarray    # (njt,) tracked joints
    joint_dadr: np.ndarray
    pair_weight: np.ndarray   # (ngeom * ngeom, npair) 1 where geom pair (g1, g2) counts for a pair

    @property
    def npair(self) -> int:
        return self.pair_weight.shape[1]

    @property
    def n_arms(self) -> int:
        return len(self.tcp_sites)


def _id(model, obj, name, what):
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise ValueError(f"{what} {name!r} not found in the model")
    return i


def scene_index(model: mujoco.MjModel, robots: tuple[RobotInfo, ...], sensors: SensorSpec) -> SceneIndex:
    """Resolve names in ``robots`` (one RobotInfo per arm) and ``sensors`` to indices; raises
    ValueError on unknown names, on arms of different joint counts and on a joint two arms share."""
    J = mujoco.mjtObj
    if isinstance(robots, RobotInfo):
        robots = (robots,)
    if not robots or len({r.n for r in robots}) != 1:
        raise ValueError(f"a scene needs arms of one joint count, got {[r.n for r in robots]}")
    names = [n for r in robots for n in r.joints]
    if len(set(names)) != len(names):
        raise ValueError(f"two arms share joint names: {sorted(n for n in set(names) if names.count(n) > 1)} "
                         f"(add the second robot with a name prefix)")
    jids = [_id(model, J.mjOBJ_JOINT, n, "robot joint") for n in names]
    aids = [_id(model, J.mjOBJ_ACTUATOR, n, "robot actuator") for r in robots for n in r.actuators]
    bids = [_id(model, J.mjOBJ_BODY, n, "tracked body") for n in sensors.tracked_bodies]
    tj = [_id(model, J.mjOBJ_JOINT, n, "tracked joint") for n in sensors.tracked_joints]
    for n, j in zip(sensors.tracked_joints, tj):
        if int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError(f"tracked joint {n!r} must be a hinge or slide joint")
    ng = model.ngeom
    W = np.zeros((ng * ng, len(sensors.contact_pairs)), np.float64)
    for k, (a, b) in enumerate(sensors.contact_pairs):
        for ga in geoms_of(model, a)[1]:
            for gb in geoms_of(model, b)[1]:
                W[ga * ng + gb, k] = 1.0
                W[gb * ng + ga, k] = 1.0
    i32 = lambda x: np.asarray(x, np.int32).reshape(-1)
    return SceneIndex(arm_qadr=i32(model.jnt_qposadr[jids]), arm_dadr=i32(model.jnt_dofadr[jids]),
                      arm_act=i32(aids), tcp_sites=i32([_id(model, J.mjOBJ_SITE, r.tcp_site, "tcp site") for r in robots]),
                      body_ids=i32(bids), body_root=i32(model.body_rootid[bids] if bids else []),
                      joint_qadr=i32(model.jnt_qposadr[tj] if tj else []),
                      joint_dadr=i32(model.jnt_dofadr[tj] if tj else []), pair_weight=W)


def build_obs(raw: dict, idx: SceneIndex) -> SimObs:
    """Raw arrays of ONE world (see module docstring) -> SimObs (vmap for a batch). Each arm's
    RobotState holds its own joints only (its diagonal block of ``M``); with one arm the arm axis
    is dropped."""
    A = idx.n_arms
    qadr, dadr = idx.arm_qadr.reshape(A, -1), idx.arm_dadr.reshape(A, -1)
    bias, tau_ext = raw["qfrc_bias"] - raw["qfrc_gravcomp"], external_torque(raw)

    def arm(i):
        a = dadr[i]
        qd, jac = raw["qvel"][a], raw["jac"][i][:, a]
        return RobotState(q=raw["qpos"][qadr[i]], qd=qd, tcp_pos=raw["tcp_pos"][i],
                          tcp_quat=quaternion.from_matrix(raw["tcp_mat"][i].reshape(3, 3)), tcp_vel=jac @ qd,
                          jac=jac, mass=raw["M"][a][:, a], bias=bias[a], tau_ext=tau_ext[a])

    robot = arm(0) if A == 1 else jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[arm(i) for i in range(A)])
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
