"""Bearing-ring insertion (Energy tanks Sec. V-B, Fig. 4): the FR3 takes a ring from a storage pad
and slides it onto the tilted peg of a measuring station; a simulated operator may correct it.

Scene (world = FR3 base frame, m; reconstruction of Fig. 4 at the FR3's reach): a storage pad
(top at ``PAD_TOP``) holding the ring lying flat at ``RING_REST``; a measuring station whose peg
(radius ``PEG_R``, ``PEG_LEN`` long) leans ``PEG_TILT`` about world x, so the ring must be carried
tilted to go on (the "non-trivial orientation" of Fig. 4-C); and, in the ``changed`` condition,
the obstacle of Sec. V-B: a box across the demonstrations' path from the start to the pad, while
the station is moved ``station_shift`` along +x (uniform in ``STATION_SHIFT`` per world). In the
``nominal`` condition (the world the demonstrations were given in) the obstacle stands out of
reach, so both conditions share one model size.

The ring (``RING_MASS``, centre-line radius ``RING_R``, tube ``RING_TUBE``, 8 capsules) is a body
on six tracked 1-DoF joints (slides x, y, z then hinges x, y, z, world-aligned at rest); it
collides with the pad, the peg, the station, the obstacle and the floor, not with the robot. The
gripper (the tool's finger) grasps its rim: while grasped, a stiff spring-damper (``GRASP_K``,
``GRASP_KR``) pulls the ring to its held pose, the ring's centre ``RIM_OFFSET`` along the tool's
x from the TCP and its axis against the tool's z, and its reaction acts on the arm's joints
(``J^T`` of the TCP Jacobian), so the robot feels the ring's weight and every contact it makes as
an external force, as a real gripper transmits them. The gripper follows the skill's gripper
state: it closes at ``extra["grip"][0]`` and opens at ``extra["grip"][1]`` [s] (the times the
learned gripper DoF crosses 0.5; a correction never changes them). At the first tick it is
closed the ring is grasped if the held pose is within ``GRASP_TOL`` m and ``GRASP_TOL_ROT`` rad
of the ring's pose; otherwise the grasp is missed for the episode.

The operator (:class:`~cmpjax.sim.operator.GuideParams`) lives in the event state and acts on the
arm's joints like :class:`~cmpjax.sim.tasks.fixed_pose.FixedPose`'s. Success (:meth:`success`):
the ring ends on the peg (its centre within ``ON_PEG_R`` of the peg's axis, at most ``PEG_LEN``
up it, its axis within ``ON_PEG_ANGLE`` of the peg's), released, and neither the ring nor the
robot ever touched the obstacle (peak contact force below ``TOUCH_N``).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from cmpjax.geometry import quaternion
from cmpjax.sim import operator, robots
from cmpjax.sim.tasks.base import Task
from cmpjax.sim.tasks.scene import new_spec, resolve_condition
from cmpjax.sim.types import Events, PhysicsParams, SensorSpec, SimObs

# Geometry [m, rad] (reconstruction at the FR3's reach).
Q_DOWN = (0.0, 1.0, 0.0, 0.0)                 # TCP orientation: tool z = world -z
START_POS = (0.30, -0.40, 0.17)            # below the obstacle's top: lifting the arm over it is a correction
PAD_XY, PAD_HALF, PAD_TOP = (0.55, -0.05), 0.05, 0.04
RING_R, RING_TUBE, RING_MASS, RING_SEGMENTS = 0.03, 0.005, 0.25, 8
RING_REST = (PAD_XY[0], PAD_XY[1], PAD_TOP + RING_TUBE)
RIM_OFFSET = RING_R                           # ring centre = TCP + R_tcp (RIM_OFFSET, 0, 0)
STATION_XY, STATION_HALF, STATION_TOP = (0.40, 0.25), 0.05, 0.06
PEG_R, PEG_LEN, PEG_TILT = 0.018, 0.07, math.radians(20.0)
PEG_AXIS = (0.0, -math.sin(PEG_TILT), math.cos(PEG_TILT))
RING_ON_PEG = 0.03                            # where the ring rests when inserted, along the axis from its base
STATION_SHIFT = (0.03, 0.05)                  # the moved station's offset along +x (changed condition)
OBSTACLE_XY, OBSTACLE_HALF, OBSTACLE_TOP = (0.43, -0.22), 0.035, 0.19
OBSTACLE_AWAY = (-0.8, 0.8)                   # where it stands in the nominal condition
# The grasp (reconstruction: a stiff parallel gripper holding the rim).
GRASP_K, GRASP_KR = 3000.0, 3.0               # N/m, Nm/rad
GRASP_TOL, GRASP_TOL_ROT = 0.008, 0.25        # m, rad
ARMATURE_SLIDE, ARMATURE_HINGE = 0.05, 1e-3   # kg, kg m^2: the held spring's stability at the control rate
RING_DAMPING = (0.5, 0.005)                   # N s/m, Nm s/rad
# Success.
ON_PEG_R, ON_PEG_ANGLE, TOUCH_N = 0.008, math.radians(25.0), 1.0

CONDITIONS = ("nominal", "changed")
ALIASES = {"challenging": "changed"}
RING_AXES = ("x", "y", "z", "rx", "ry", "rz")
OBSTACLE_PAIRS = (("ring", "obstacle"), ("fr3_tool", "obstacle"), ("fr3_link7", "obstacle"),
                  ("fr3_link6", "obstacle"), ("fr3_link5", "obstacle"), ("fr3_link4", "obstacle"))


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


def tilt_quat() -> np.ndarray:
    """TCP orientation that holds the ring's axis along the peg's (``Q_DOWN`` turned ``PEG_TILT`` about x)."""
    return np.asarray(quaternion.multiply(quaternion.exp(jnp.array([PEG_TILT, 0.0, 0.0])), jnp.asarray(Q_DOWN)))


def peg_base(shift: float = 0.0) -> np.ndarray:
    """(3,) the peg's foot on the station, the station moved ``shift`` m along +x."""
    return np.array([STATION_XY[0] + shift, STATION_XY[1], STATION_TOP])


def grasp_tcp() -> np.ndarray:
    """(3,) TCP position at the grasp (on the ring's rim, pointing down)."""
    return np.asarray(RING_REST) - np.array([RIM_OFFSET, 0.0, 0.0])


@struct.dataclass
class RingEvents:
    """Event state of one world: the operator ``guide`` (GuideParams, (P,)) and its current push
    ``push (P, 3)`` [N] and ground-truth ``intent (6,)``; the gripper's ``grip (2,)`` close/open
    times [s]; ``tried``/``grasped`` (bool); the peak contact force with the obstacle
    ``obstacle_n ()`` [N]; the peg's foot ``peg (3,)`` [m] (this world's station)."""

    guide: operator.GuideParams
    push: jnp.ndarray
    intent: jnp.ndarray
    grip: jnp.ndarray
    tried: jnp.ndarray
    grasped: jnp.ndarray
    obstacle_n: jnp.ndarray
    peg: jnp.ndarray


class BearingRing(Task):
    """The bearing-ring scene (module docstring). Observation: TCP pose (7,) and ring position (3,)."""

    name = "bearing_ring"
    robot = "fr3"
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 10.0
    conditions = CONDITIONS + tuple(ALIASES)
    object_bodies = ("ring",)
    sensors = SensorSpec(tracked_bodies=("ring",),
                         tracked_joints=robots.FR3_JOINTS + tuple(f"ring_{a}" for a in RING_AXES),
                         contact_pairs=OBSTACLE_PAIRS + (("ring", "peg"),))

    @property
    def robot_info(self):
        """FR3 with a finger as the gripper; null-space posture = the start configuration."""
        return dataclasses.replace(robots.fr3_info(tool="finger"), q_home=tuple(float(v) for v in self.start_q()))

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        changed = _condition(condition) == "changed"
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        obj = dict(contype=5, conaffinity=5)      # collide with the robot (2/1) and the ring (4/4)
        w.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.05], rgba=[0.55, 0.55, 0.6, 1], **obj)
        w.add_light(pos=[0.4, -0.4, 1.5], dir=[0.0, 0.3, -1.0], diffuse=[0.7, 0.7, 0.7])
        w.add_geom(name="pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[PAD_HALF, PAD_HALF, PAD_TOP / 2],
                   pos=[PAD_XY[0], PAD_XY[1], PAD_TOP / 2], rgba=[0.35, 0.35, 0.4, 1], **obj)
        st = w.add_body(name="station", pos=list(peg_base()))
        st.add_geom(name="station_block", type=mujoco.mjtGeom.mjGEOM_BOX, size=[STATION_HALF, STATION_HALF, STATION_TOP / 2],
                    pos=[0, 0, -STATION_TOP / 2], rgba=[0.25, 0.45, 0.3, 1], **obj)
        st.add_geom(name="peg", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0] + list(PEG_LEN * np.asarray(PEG_AXIS)),
                    size=[PEG_R, 0, 0], rgba=[0.7, 0.7, 0.75, 1], **obj)
        ox, oy = OBSTACLE_XY if changed else OBSTACLE_AWAY
        w.add_geom(name="obstacle", type=mujoco.mjtGeom.mjGEOM_BOX, size=[OBSTACLE_HALF, OBSTACLE_HALF, OBSTACLE_TOP / 2],
                   pos=[ox, oy, OBSTACLE_TOP / 2], rgba=[0.2, 0.35, 0.8, 1], **obj)
        robots.add_fr3(spec, tool="finger")
        ring = w.add_body(name="ring", pos=list(RING_REST))
        for a in RING_AXES:
            slide = a in ("x", "y", "z")
            j = ring.add_joint(name=f"ring_{a}", axis={"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[a[-1]],
                               type=mujoco.mjtJoint.mjJNT_SLIDE if slide else mujoco.mjtJoint.mjJNT_HINGE)
            j.armature = ARMATURE_SLIDE if slide else ARMATURE_HINGE
            j.damping = [RING_DAMPING[0] if slide else RING_DAMPING[1], 0.0, 0.0]
        for k in range(RING_SEGMENTS):
            a0, a1 = 2 * math.pi * k / RING_SEGMENTS, 2 * math.pi * (k + 1) / RING_SEGMENTS
            p0 = [RING_R * math.cos(a0), RING_R * math.sin(a0), 0.0]
            p1 = [RING_R * math.cos(a1), RING_R * math.sin(a1), 0.0]
            ring.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=p0 + p1, size=[RING_TUBE, 0, 0],
                          mass=RING_MASS / RING_SEGMENTS, rgba=[0.85, 0.65, 0.2, 1], contype=4, conaffinity=4)
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        return self.build_spec(condition).compile()

    @functools.lru_cache(maxsize=None)
    def start_q(self) -> np.ndarray:
        """(7,) FR3 joint angles at the start pose ``START_POS``, pointing down."""
        m = self.build_spec("nominal").compile()
        seed = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, math.pi / 4)
        return robots.solve_ik(m, robots.fr3_info(tool="finger"), START_POS, Q_DOWN, q0=seed)

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Worlds at the start pose, the ring on its pad; in ``changed`` each world's station is
        moved by its own shift (``extra["station_shift"] (n,)``, uniform in ``STATION_SHIFT``).
        The gripper schedule ``extra["grip"] (n, 2)`` defaults to never closing; set it with
        :meth:`with_grip`."""
        m = self.model(_condition(condition))
        qpos = np.tile(np.asarray(m.qpos0), (n_worlds, 1))
        adr = [m.jnt_qposadr[m.joint(j).id] for j in robots.FR3_JOINTS]
        qpos[:, adr] = self.start_q()
        shift = (np.asarray(jax.random.uniform(key, (n_worlds,), minval=STATION_SHIFT[0], maxval=STATION_SHIFT[1]))
                 if _condition(condition) == "changed" else np.zeros(n_worlds))
        body_pos = np.tile(np.asarray(m.body_pos), (n_worlds, 1, 1))
        body_pos[:, m.body("station").id, 0] += shift
        f = jnp.float32
        return PhysicsParams(qpos0=jnp.asarray(qpos, f), qvel0=jnp.zeros((n_worlds, m.nv), f),
                             model={"body_pos": jnp.asarray(body_pos, f)},
                             extra={"station_shift": jnp.asarray(shift, f), "grip": jnp.full((n_worlds, 2), jnp.inf, f)})

    @staticmethod
    def with_grip(physics: PhysicsParams, t_close, t_open) -> PhysicsParams:
        """``physics`` with the gripper closing at ``t_close`` and opening at ``t_open`` [s] (scalars or ``(n,)``)."""
        n = physics.qpos0.shape[0]
        grip = jnp.stack([jnp.broadcast_to(jnp.asarray(t_close, jnp.float32), (n,)),
                          jnp.broadcast_to(jnp.asarray(t_open, jnp.float32), (n,))], -1)
        return physics.replace(extra={**physics.extra, "grip": grip})

    def event_state(self, physics: PhysicsParams, guides: operator.GuideParams | None = None) -> RingEvents:
        """Batched initial event state for ``physics`` (B worlds) and the operators ``guides``
        (leading ``(B, P)``; ``None``: nobody touches the robot)."""
        B = physics.qpos0.shape[0]
        guides = operator.no_guides(B) if guides is None else guides
        P = guides.force.shape[1]
        shift = np.asarray(physics.extra["station_shift"])
        peg = np.stack([peg_base(float(s)) for s in shift]).astype(np.float32)
        f = jnp.zeros((B,), bool)
        return RingEvents(guide=guides, push=jnp.zeros((B, P, 3), jnp.float32), intent=jnp.zeros((B, 6), bool),
                          grip=jnp.asarray(physics.extra["grip"], jnp.float32), tried=f, grasped=f,
                          obstacle_n=jnp.zeros((B,), jnp.float32), peg=jnp.asarray(peg))

    def events_init(self):
        raise ValueError(f"{self.name} needs rollout(..., event_state0=task.event_state(physics, guides))")

    # ---- pure JAX, one world --------------------------------------------------------------------
    def held_pose(self, obs: SimObs):
        """Where the gripper holds the ring: ``(centre (3,), quat (4,))`` from the TCP pose."""
        r = obs.robot
        centre = r.tcp_pos + quaternion.rotate(r.tcp_quat, jnp.array([RIM_OFFSET, 0.0, 0.0]))
        return centre, quaternion.multiply(r.tcp_quat, jnp.asarray(Q_DOWN, r.tcp_quat.dtype))

    def grasp_error(self, obs: SimObs):
        """Position [m] and rotation [rad] error between the held pose and the ring's (the ring's
        axis is symmetric: its rotation about its own axis does not count)."""
        c, q = self.held_pose(obs)
        z_held = quaternion.rotate(q, jnp.array([0.0, 0.0, 1.0]))
        z_ring = quaternion.rotate(obs.body_quat[0], jnp.array([0.0, 0.0, 1.0]))
        return jnp.linalg.norm(c - obs.body_pos[0]), jnp.arccos(jnp.clip(jnp.dot(z_held, z_ring), -1.0, 1.0))

    def events_step(self, ev: RingEvents, obs: SimObs, wrench):
        t = obs.time
        push, intent = operator.guide_step(ev.guide, t, obs.robot.tcp_pos)
        closed = (t >= ev.grip[0]) & (t < ev.grip[1])
        e_pos, e_rot = self.grasp_error(obs)
        grasped = closed & (ev.grasped | (~ev.tried & (e_pos < GRASP_TOL) & (e_rot < GRASP_TOL_ROT)))
        n_obs = len(OBSTACLE_PAIRS)
        peak = jnp.maximum(ev.obstacle_n, jnp.max(obs.contact_force[:n_obs]))
        ev = ev.replace(push=push, intent=intent, tried=ev.tried | closed, grasped=grasped, obstacle_n=peak)
        return ev, Events.none().replace(contact=grasped)

    def grasp_wrench(self, obs: SimObs):
        """Spring-damper wrench ``(force (3,), torque (3,))`` on the ring toward its held pose (world,
        about the ring's origin)."""
        r = obs.robot
        c, q = self.held_pose(obs)
        v_held = r.tcp_vel[:3] + jnp.cross(r.tcp_vel[3:], c - r.tcp_pos)
        m_lin, m_rot = RING_MASS + ARMATURE_SLIDE, 2.5e-4 + ARMATURE_HINGE
        F = GRASP_K * (c - obs.body_pos[0]) + 2.0 * math.sqrt(GRASP_K * m_lin) * (v_held - obs.body_vel[0, :3])
        tau = (GRASP_KR * quaternion.log_at(obs.body_quat[0], q)
               + 2.0 * math.sqrt(GRASP_KR * m_rot) * (r.tcp_vel[3:] - obs.body_vel[0, 3:]))
        return F, tau

    def joint_torque(self, physics: PhysicsParams, obs: SimObs, ev: RingEvents) -> jnp.ndarray:
        """(13,) on the tracked joints: the operator's push and the grasp's reaction on the arm, the
        grasp on the ring's six joints."""
        F, tau = self.grasp_wrench(obs)
        on = ev.grasped.astype(F.dtype)
        F, tau = on * F, on * tau
        rx, ry = obs.joint_pos[10], obs.joint_pos[11]        # the ring's hinge angles x, y (after 7 arm joints, 3 slides)
        ax = jnp.array([1.0, 0.0, 0.0])
        ay = quaternion.rotate(quaternion.exp(rx * ax), jnp.array([0.0, 1.0, 0.0]))
        az = quaternion.rotate(quaternion.multiply(quaternion.exp(rx * ax), quaternion.exp(ry * jnp.array([0.0, 1.0, 0.0]))),
                               jnp.array([0.0, 0.0, 1.0]))
        ring = jnp.concatenate([F, jnp.stack([ax @ tau, ay @ tau, az @ tau])])
        c, _ = self.held_pose(obs)
        w_tcp = jnp.concatenate([-F, -tau + jnp.cross(c - obs.robot.tcp_pos, -F)])      # reaction at the TCP
        arm = obs.robot.jac.T @ w_tcp + operator.guide_joint_torque(ev.guide, obs.robot.q, ev.push)
        return jnp.concatenate([arm, ring])

    def observe(self, obs: SimObs) -> jnp.ndarray:
        return jnp.concatenate([obs.robot.tcp_pos, obs.robot.tcp_quat, obs.body_pos[0]])

    def on_peg(self, obs: SimObs, ev: RingEvents) -> jnp.ndarray:
        """The ring sits on this world's peg (module docstring), regardless of the grasp."""
        a = jnp.asarray(PEG_AXIS, jnp.float32)
        d = obs.body_pos[0] - ev.peg
        along = d @ a
        radial = jnp.linalg.norm(d - along * a)
        z_ring = quaternion.rotate(obs.body_quat[0], jnp.array([0.0, 0.0, 1.0]))
        aligned = jnp.abs(z_ring @ a) >= math.cos(ON_PEG_ANGLE)
        return (radial < ON_PEG_R) & (along > 0.0) & (along < PEG_LEN) & aligned

    def success(self, obs: SimObs, ev: RingEvents) -> jnp.ndarray:
        return self.on_peg(obs, ev) & ~ev.grasped & (ev.obstacle_n < TOUCH_N)

    def trial_outcomes(self, result) -> tuple[np.ndarray, list[str]]:
        """Per world of a rollout result: success and the outcome (``success``, ``touched_obstacle``,
        ``missed_grasp`` (the ring still on its pad), ``not_on_peg`` (anywhere else, or still held)
        or the world's failure reason)."""
        from cmpjax.sim.reasons import REASON_NAMES
        ev = result.event_state
        touched = np.asarray(ev.obstacle_n) >= TOUCH_N
        tried, failed, reason = np.asarray(ev.tried), np.asarray(result.failed), np.asarray(result.reason)
        ok = np.asarray(result.success)
        ring_moved = np.linalg.norm(np.asarray(result.final_obs.body_pos)[:, 0] - np.asarray(RING_REST), axis=-1) > 0.02
        names = [REASON_NAMES[int(r)] if f else "touched_obstacle" if t else "success" if o else
                 "missed_grasp" if (tr and not mv) else "not_on_peg"
                 for f, r, t, o, tr, mv in zip(failed, reason, touched, ok, tried, ring_moved)]
        return np.array([n == "success" for n in names]), names
