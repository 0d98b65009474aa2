"""BoxFlip (GIPD Sec. IV, Fig. 3 top): pivot a lying box up onto its end face with a finger.

Scene (world = robot base frame, m): a table plane at z = 0; a fixed raised ledge ("step", the
wall the box is pushed against: riser face at ``x = STEP_X``, height ``STEP_H``); a box lying
on the table with its front face against the riser. The finger tool (pointing +x) presses on the
box's far end face just below its top edge and pushes it toward the ledge: the box pivots about the
ledge corner (its wall-side bottom edge region), the far end rises, and past the balance angle
``atan2(L/2, H/2 - STEP_H)`` (~69 deg) it falls onto its end face on the ledge, standing rotated
90 deg. Support must be kept up to the balance angle or the box falls back (GIPD: "establishing and
maintaining surface contact while reorienting the box").

Why a raised ledge and not a full-height wall: a box lying flush against a full wall cannot pivot
about its wall-side bottom edge (its end face would rotate into the wall), and pushing it into a
wall cannot lift it (friction only resists). A ledge of height ``STEP_H`` is the wall that stops the
pivot edge from sliding while leaving room to rotate (reconstruction of the paper's fixture).

Robots: the floating finger tool (``BoxFlip()``, task ``"boxflip"``) or the FR3 with a 0.15 m finger
(``BoxFlip("fr3")``, task ``"boxflip_fr3"``): the same fixture moved by ``FR3_ORIGIN`` onto a platform
that ends short of the arm's wrist (the wrist must pass below the finger's height to push
horizontally), the arm starting at the same TCP pose relative to the fixture (inverse kinematics,
nullspace posture there).

Conditions: ``"nominal"``; ``"heavy"`` (alias ``"challenging"``): box mass x5 (inertia x5), same
geometry and look (GIPD: "a visually unchanged box nearly five times its training mass").

Progress = flip angle / 90 deg; success = flip angle > 80 deg with the box at rest
(|omega| < 0.5 rad/s).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cmpjax.geometry import quaternion
from cmpjax.sim import robots
from cmpjax.sim.tasks import events as ev
from cmpjax.sim.tasks.base import Task
from cmpjax.sim.tasks.scene import new_spec, resolve_condition, with_derived_constants
from cmpjax.sim.types import PhysicsParams, SensorSpec, SimObs

# Geometry [m], mass [kg] (reconstruction; the paper gives none).
BOX_L, BOX_W, BOX_H = 0.08, 0.06, 0.05   # length along the push (x), width (y), height (z)
BOX_MASS = 0.3
STEP_X, STEP_H = 0.55, 0.01               # ledge riser x, ledge height
PUSH_DEPTH = 0.006                        # push point below the box top edge (on the far face)
HEAVY_FACTOR = 5.0
FRICTION = {"table": 0.6, "step": 0.8, "box": 0.6, "finger": 0.8}
# Tool: finger along world +x (tool z -> world x), TCP start behind the far face.
TOOL_QUAT = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
TOOL_START = (STEP_X - BOX_L - 0.03, 0.0, BOX_H - PUSH_DEPTH)
SUCCESS_ANGLE = math.radians(80.0)
REST_OMEGA = 0.5
BALANCE_ANGLE = math.atan2(BOX_L / 2, BOX_H / 2 - STEP_H)

FR3_ORIGIN = (0.2, 0.0, 0.3)              # FR3 variant: fixture offset (platform top at z = 0.3) [m]
# IK seed: the arm in its x-z plane; a finger pointing +x needs joint 6 near its upper limit (4.52).
FR3_IK_SEED = (0.0, 0.3, 0.0, -2.5, 0.0, 4.3, math.pi / 4)
FR3_TIP_LENGTH = 0.15                     # FR3 variant: finger length [m]
FR3_PLATFORM = (0.58, 1.0)                # FR3 variant: platform x extent [m] (the wrist stays behind it)

FR3_MAX_TIME_S = 4.5   # s, episode length of the FR3 variant
CONDITIONS = ("nominal", "heavy")
ALIASES = {"challenging": "heavy"}


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


class BoxFlip(Task):
    """BoxFlip task (see module docstring). Tracked: body ``box``; contact pairs
    (finger, box), (box, step). Observation (14,): tcp pos, quat; box pos, quat (poses only: see
    :meth:`cmpjax.sim.tasks.base.Task.observe`)."""

    name = "boxflip"
    robot = "tool"
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 3.0
    object_bodies = ("box",)   # manipulated bodies (sweeps scale their mass)
    conditions = CONDITIONS + tuple(ALIASES)
    sensors = SensorSpec(tracked_bodies=("box",), tracked_joints=(),
                         contact_pairs=(("tool_finger", "box_geom"), ("box_geom", "step")))
    origin = (0.0, 0.0, 0.0)   # fixture offset [m] (table top at z = origin[2])
    event_params = ev.EventParams(f_contact=0.2, f_push=1.0, rate_min=0.02, v_slip=0.03, dt=0.002)
    # Per-world randomisation ranges (nominal distribution).
    gap_max = 0.002        # box front face to riser [m], uniform [0, gap_max]
    y_range = 0.01         # box lateral offset [m], uniform +-
    yaw_range = math.radians(3.0)
    mass_jitter = 0.1      # relative, uniform +-
    tool_jitter = 0.005    # tool start offset [m], uniform +- per axis

    def __init__(self, robot: str = "tool"):
        """``robot``: ``"tool"`` (the 3-DoF tool robot) or ``"fr3"`` (the 7-DoF arm, episode ``FR3_MAX_TIME_S``)."""
        if robot not in ("tool", "fr3"):
            raise ValueError(f"robot must be 'tool' or 'fr3', got {robot!r}")
        self.robot = robot
        if robot == "fr3":
            # The arm follows the expert's command more slowly than the tool: its heavy-box flips
            # end after the tool's 3 s episode (docs/results/gipd_tasks.md), so its episode is longer.
            self.name, self.origin, self.max_time_s = "boxflip_fr3", FR3_ORIGIN, FR3_MAX_TIME_S
            self.sensors = dataclasses.replace(self.sensors, contact_pairs=(("fr3_finger", "box_geom"),
                                                                             ("box_geom", "step")))

    @property
    def robot_info(self):
        """Tool: the default tool. FR3: nullspace posture ``q_home`` = the IK start configuration."""
        if self.robot == "tool":
            return robots.tool_info()
        return dataclasses.replace(robots.fr3_info(), q_home=tuple(float(v) for v in self._fr3_start()[0]))

    def tcp_start(self) -> np.ndarray:
        """(3,) nominal TCP start position [m] (behind the far face, below its top edge)."""
        return np.array(TOOL_START) + np.array(self.origin)

    @functools.lru_cache(maxsize=None)
    def _fr3_start(self):
        """FR3: IK start configuration (7,) and the joint offsets per unit TCP offset (7, 3)."""
        m = self.model("nominal")
        info = robots.fr3_info()
        q = robots.solve_ik(m, info, self.tcp_start(), TOOL_QUAT, q0=FR3_IK_SEED)
        d = mujoco.MjData(m)
        d.qpos[[m.jnt_qposadr[m.joint(j).id] for j in info.joints]] = q
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, m.site(info.tcp_site).id)
        dof = [m.jnt_dofadr[m.joint(j).id] for j in info.joints]
        J = np.concatenate([jp, jr])[:, dof]
        return q, np.linalg.pinv(J)[:, :3]

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        c = _condition(condition)
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        ox, _, z0 = self.origin
        if self.robot == "tool":
            w.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.05],
                       friction=[FRICTION["table"], 0.005, 1e-4])
        else:
            x0, x1 = FR3_PLATFORM
            w.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.05])
            w.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[(x1 - x0) / 2, 0.25, z0 / 2],
                       pos=[(x0 + x1) / 2, 0.0, z0 / 2], friction=[FRICTION["table"], 0.005, 1e-4],
                       rgba=[0.6, 0.5, 0.4, 1])
        w.add_geom(name="step", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.08, 0.12, STEP_H / 2],
                   pos=[ox + STEP_X + 0.08, 0.0, z0 + STEP_H / 2], friction=[FRICTION["step"], 0.005, 1e-4],
                   rgba=[0.5, 0.5, 0.55, 1])
        box = w.add_body(name="box", pos=[ox + STEP_X - BOX_L / 2, 0.0, z0 + BOX_H / 2])
        box.add_freejoint(name="box_free")
        mass = BOX_MASS * (HEAVY_FACTOR if c == "heavy" else 1.0)
        box.add_geom(name="box_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX_L / 2, BOX_W / 2, BOX_H / 2],
                     mass=mass, friction=[FRICTION["box"], 0.005, 1e-4], rgba=[0.8, 0.6, 0.3, 1])
        if self.robot == "tool":
            robots.add_tool(spec, tip="finger", pos=TOOL_START, quat=TOOL_QUAT)
        else:
            robots.add_fr3(spec, tool="finger", tip_length=FR3_TIP_LENGTH)
        spec.geom(self.sensors.contact_pairs[0][0]).friction = [FRICTION["finger"], 0.005, 1e-4]
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        """Compiled model of ``build_spec(condition)`` (cached)."""
        return self.build_spec(_condition(condition)).compile()

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Per-world box placement (gap to the riser, lateral offset, yaw), mass (+-10 %, x5 when
        heavy) and tool start offset. Shapes: qpos0 (n, nq), qvel0 (n, nv), model body_mass (n, nbody),
        body_inertia (n, nbody, 3) and their derived constants (``scene.with_derived_constants``)."""
        m = self.model(_condition(condition))
        k = jax.random.split(key, 5)
        n = n_worlds
        gap = jax.random.uniform(k[0], (n,), minval=0.0, maxval=self.gap_max)
        y = jax.random.uniform(k[1], (n,), minval=-self.y_range, maxval=self.y_range)
        yaw = jax.random.uniform(k[2], (n,), minval=-self.yaw_range, maxval=self.yaw_range)
        mscale = jax.random.uniform(k[3], (n,), minval=1 - self.mass_jitter, maxval=1 + self.mass_jitter)
        tool = jax.random.uniform(k[4], (n, 3), minval=-self.tool_jitter, maxval=self.tool_jitter)
        qpos = jnp.tile(jnp.asarray(m.qpos0, jnp.float32), (n, 1))
        a = m.jnt_qposadr[m.joint("box_free").id]
        ox, _, z0 = self.origin
        box_pos = jnp.stack([ox + STEP_X - BOX_L / 2 - gap, y, jnp.full((n,), z0 + BOX_H / 2)], -1)
        box_quat = quaternion.exp(jnp.stack([jnp.zeros(n), jnp.zeros(n), yaw], -1))
        qpos = qpos.at[:, a:a + 3].set(box_pos).at[:, a + 3:a + 7].set(box_quat)
        offset = tool + jnp.stack([jnp.zeros(n), y, jnp.zeros(n)], -1)
        if self.robot == "tool":
            t = m.jnt_qposadr[m.joint("tool_x").id]
            qpos = qpos.at[:, t:t + 3].set(offset)
        else:   # first-order IK around the start configuration (offsets of a few mm)
            q0, Jinv = self._fr3_start()
            adr = np.array([m.jnt_qposadr[m.joint(j).id] for j in robots.FR3_JOINTS])
            qpos = qpos.at[:, adr].set(jnp.asarray(q0, jnp.float32) + offset @ jnp.asarray(Jinv.T, jnp.float32))
        bid = m.body("box").id
        body_mass = jnp.tile(jnp.asarray(m.body_mass, jnp.float32), (n, 1))
        body_inertia = jnp.tile(jnp.asarray(m.body_inertia, jnp.float32), (n, 1, 1))
        body_mass = body_mass.at[:, bid].multiply(mscale)
        body_inertia = body_inertia.at[:, bid].multiply(mscale[:, None])
        return with_derived_constants(m, PhysicsParams(qpos0=qpos, qvel0=jnp.zeros((n, m.nv), jnp.float32),
                                                       model={"body_mass": body_mass, "body_inertia": body_inertia}))

    # ---- pure JAX, one world --------------------------------------------------------------------
    @staticmethod
    def flip_angle(obs: SimObs) -> jnp.ndarray:
        """() box rotation about the pivot axis [rad]: 0 lying, pi/2 standing (box z axis in x-z)."""
        zb = quaternion.rotate(obs.body_quat[0], jnp.array([0.0, 0.0, 1.0]))
        return jnp.arctan2(zb[0], zb[2])

    def observe(self, obs: SimObs) -> jnp.ndarray:
        r = obs.robot
        return jnp.concatenate([r.tcp_pos, r.tcp_quat, obs.body_pos[0], obs.body_quat[0]])

    def events_init(self):
        return ev.init()

    def _success_now(self, obs: SimObs):
        return (self.flip_angle(obs) > SUCCESS_ANGLE) & (jnp.linalg.norm(obs.body_vel[0, 3:]) < REST_OMEGA)

    def events_step(self, state, obs: SimObs, wrench):
        """Contact = finger-box force; push = sensed force along the box long axis (toward the
        ledge; ``wrench`` is the force on the robot, so the push is its negative); progress =
        angle / 90 deg; contact is needed below the balance angle only; slip = finger speed relative to the box surface point, tangential to the
        far face."""
        r = obs.robot
        xb = quaternion.rotate(obs.body_quat[0], jnp.array([1.0, 0.0, 0.0]))
        v_box = obs.body_vel[0, :3] + jnp.cross(obs.body_vel[0, 3:], r.tcp_pos - obs.body_pos[0])
        v_rel = r.tcp_vel[:3] - v_box
        v_tan = v_rel - jnp.dot(v_rel, xb) * xb
        return ev.detect(self.event_params, state, contact_force=obs.contact_force[0],
                         push_force=-jnp.dot(wrench[:3], xb), progress=self.flip_angle(obs) / (math.pi / 2),
                         slip_speed=jnp.linalg.norm(v_tan), lateral_ratio=jnp.asarray(0.0),
                         success_now=self._success_now(obs),
                         need_contact=self.flip_angle(obs) < BALANCE_ANGLE)

    def success(self, obs: SimObs, event_state) -> jnp.ndarray:
        return self._success_now(obs)
