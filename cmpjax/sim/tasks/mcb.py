"""MCB switch toggling (GIPD Sec. IV, Fig. 3 middle): push a small bistable lever through its
resistive snap-through with a finger that must stay on its rounded tip.

Scene (world = robot base frame, m): a fixed switch housing (box) on a plate, tilted by ``TILT``
about world y (away from the robot); a lever (capsule of radius ``LEVER_T / 2``, ``LEVER_W`` = 4 mm
wide along y, ``LEVER_LEN`` from the hinge to the rounded tip) on a hinge about world y at the
housing top. Lever angle ``phi`` (relative to the housing: 0 = the housing's upright, > 0 = tip
toward +x) has hard stops at ``+-PHI_STOP``; "off" is ``-PHI0``, "on" is ``+PHI0``. Its world angle
from vertical is ``phi + TILT``, positive over the whole stroke: the lever leans away from the
robot. The finger tool (pointing +x) pushes the lever's -x face ``TIP_MARGIN`` = 1.5 mm short of
its tip (``CONTACT_R`` from the hinge).

Why the tilt, the short margin and the force (GIPD issue 29, item 5; the paper's switch is a real
MCB): the face normal has an upward component over the whole stroke, so the lever's resistance
drives a pushing finger toward the tip's free end. A horizontal push that is compliant vertically
rides up over the rounded tip with the slippery tip (friction 0.1) and toggles with the nominal
one; a push 2 mm above the push point (the margin is 1.5 mm) rides over it with either
(``tests/test_tasks_mcb.py``). Pushing along the face normal, as the expert does, toggles with
both. The peak resistance, ``TAU_PEAK / CONTACT_R`` = 7 N at the push point, needs a deliberate
push: a stiff tracker must lead its reference by F / K.

Bistable torque (reconstruction; the paper only says "resistive switch transition"): the lever
carries a double-well potential ``V = a (phi^2 - PHI0^2)^2`` whose torque

    tau(phi) = -dV/dphi = -4 a phi (phi^2 - PHI0^2),   a = TAU_PEAK 3 sqrt(3) / (8 PHI0^3)

resists up to ``TAU_PEAK`` at ``phi = -PHI0/sqrt(3)``, vanishes at the barrier ``phi = 0`` and
snaps the lever to ``+PHI0`` beyond it. It is a pure JAX function of the lever angle
(:meth:`MCB.joint_torque`) that both backends apply through ``qfrc_applied`` on the lever dof
once per control tick (held over the physics substeps), so it is computed identically on
``mujoco`` and ``mjx``; joint damping and armature (the mechanism's reflected inertia) are
ordinary MuJoCo joint properties.

Conditions: ``"nominal"`` (tool tip friction 0.8); ``"low_friction"`` (alias ``"challenging"``):
slippery tool tip, friction 0.1. The lever is low-friction plastic (0.1) so the contact friction
(MuJoCo takes the max of the two geoms) is the tip's.

Progress = (phi + PHI0) / (PHI_ON + PHI0); success = ``phi > PHI_ON`` (past the barrier, on side).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mujoco

from cmpjax.sim import robots
from cmpjax.sim.tasks import events as ev
from cmpjax.sim.tasks.base import Task
from cmpjax.sim.tasks.scene import new_spec, resolve_condition
from cmpjax.sim.types import PhysicsParams, SensorSpec, SimObs

# Geometry [m], angles [rad], torques [Nm] (reconstruction).
SWITCH_POS = (0.5, 0.0, 0.06)           # hinge position (top of the housing) at the nominal placement
LEVER_LEN, LEVER_T, LEVER_W = 0.018, 0.004, 0.004   # hinge to tip, thickness (x), width (y)
TILT = math.radians(30.0)               # housing tilt about world y (away from the robot)
PHI0 = math.radians(25.0)               # stable off/on angles -+PHI0 (relative to the housing)
PHI_STOP = math.radians(32.0)           # hard stops
PHI_ON = math.radians(12.0)             # toggled threshold (well past the barrier at 0)
TIP_MARGIN = 0.0015                     # push point short of the lever tip
CONTACT_R = LEVER_LEN - TIP_MARGIN      # push point distance from the hinge along the lever
F_PEAK = 7.0                            # peak resistance at the push point [N]
TAU_PEAK = F_PEAK * CONTACT_R           # peak resistive torque
BISTABLE_A = TAU_PEAK * 3 * math.sqrt(3) / (8 * PHI0 ** 3)
# The mechanism's reflected inertia and damping scale with its spring (x TAU_PEAK / 0.035 Nm, the
# torque they were set for): the snap keeps its time course, and the torque, held over a control
# tick, stays stable (at 2e-5 kg m^2 this stiffer well diverges within 0.5 s).
LEVER_DAMPING, LEVER_ARMATURE = 2e-4 * TAU_PEAK / 0.035, 2e-5 * TAU_PEAK / 0.035
FRICTION = {"nominal": 0.8, "low_friction": 0.1, "lever": 0.1}
TOOL_QUAT = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)   # finger along world +x
TOOL_START = (SWITCH_POS[0] - 0.03, 0.0, SWITCH_POS[2] + CONTACT_R * math.cos(TILT - PHI0))

CONDITIONS = ("nominal", "low_friction")
ALIASES = {"challenging": "low_friction"}


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


def bistable_torque(phi) -> jnp.ndarray:
    """(...,) lever torque [Nm] of the double-well profile at angle ``phi`` (...,) [rad]
    (see module docstring; reconstruction)."""
    phi = jnp.asarray(phi)
    return -4.0 * BISTABLE_A * phi * (phi * phi - PHI0 ** 2)


def lever_axes(phi):
    """(a, n): lever axis (3,) and the outward normal (3,) of its -x face at lever angle ``phi``
    (relative to the housing; the world angle from vertical is ``phi + TILT``)."""
    s, c = jnp.sin(phi + TILT), jnp.cos(phi + TILT)
    z = jnp.zeros_like(phi)
    return jnp.stack([s, z, c], -1), jnp.stack([-c, z, s], -1)


class MCB(Task):
    """MCB toggle task (see module docstring). Tracked: body ``switch`` (its origin is the lever
    hinge), joint ``lever_hinge``; contact pair (finger, lever). Observation (11,): tcp pos, quat
    (7), hinge position (3), lever angle (1)."""

    name = "mcb"
    robot = "tool"
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 2.5
    object_bodies = ("lever",)   # manipulated bodies (sweeps scale their mass)
    conditions = CONDITIONS + tuple(ALIASES)
    sensors = SensorSpec(tracked_bodies=("switch",), tracked_joints=("lever_hinge",),
                         contact_pairs=(("tool_finger", "lever_geom"),))
    event_params = ev.EventParams(f_contact=0.1, f_push=0.5, rate_min=0.05, v_slip=0.02, n_lost=25,
                                  n_stall=150, dt=0.002)
    pos_range = (0.004, 0.004, 0.003)   # switch placement jitter [m], uniform +- (x, y, z)
    phi_jitter = math.radians(2.0)      # initial lever angle jitter around -PHI0
    tool_jitter = 0.003

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        c = _condition(condition)
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        w.add_geom(name="plate", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.06, 0.06, 0.005],
                   pos=[SWITCH_POS[0] + 0.04, 0, SWITCH_POS[2] - 0.02], rgba=[0.3, 0.3, 0.3, 1])
        sw = w.add_body(name="switch", pos=list(SWITCH_POS), quat=[math.cos(TILT / 2), 0, math.sin(TILT / 2), 0])
        sw.add_geom(name="housing", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.009, 0.009, 0.0075],
                    pos=[0, 0, -0.0075 - 0.0005], rgba=[0.9, 0.9, 0.9, 1])
        lever = sw.add_body(name="lever")
        j = lever.add_joint(name="lever_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0])
        robots.limit_hinge(spec, j, -PHI_STOP, PHI_STOP)
        j.damping = [LEVER_DAMPING, 0, 0]
        j.armature = LEVER_ARMATURE
        r = LEVER_T / 2   # capsule: the tip's hemisphere ends at LEVER_LEN
        lever.add_geom(name="lever_geom", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[r, 0, 0],
                       fromto=[0, 0, 0, 0, 0, LEVER_LEN - r], mass=0.002,
                       friction=[FRICTION["lever"], 0.005, 1e-4], rgba=[0.2, 0.2, 0.2, 1])
        # The lever must not collide with its own housing (it sits in a slot).
        spec.add_exclude(bodyname1="switch", bodyname2="lever")
        robots.add_tool(spec, tip="finger", pos=TOOL_START, quat=TOOL_QUAT, tip_radius=0.003)
        spec.geom("tool_finger").friction = [FRICTION[c], 0.005, 1e-4]
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        """Compiled model of ``build_spec(condition)`` (cached)."""
        return self.build_spec(_condition(condition)).compile()

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Per-world switch placement (``body_pos`` of ``switch``, +-``pos_range``), initial lever
        angle (-PHI0 +- ``phi_jitter``) and tool start offset; tool y follows the switch."""
        m = self.model(_condition(condition))
        n = n_worlds
        k = jax.random.split(key, 3)
        off = jax.random.uniform(k[0], (n, 3), minval=-1.0, maxval=1.0) * jnp.asarray(self.pos_range)
        phi = -PHI0 + jax.random.uniform(k[1], (n,), minval=-self.phi_jitter, maxval=self.phi_jitter)
        tool = jax.random.uniform(k[2], (n, 3), minval=-self.tool_jitter, maxval=self.tool_jitter)
        qpos = jnp.tile(jnp.asarray(m.qpos0, jnp.float32), (n, 1))
        qpos = qpos.at[:, m.jnt_qposadr[m.joint("lever_hinge").id]].set(phi)
        t = m.jnt_qposadr[m.joint("tool_x").id]
        qpos = qpos.at[:, t:t + 3].set(tool + off * jnp.array([1.0, 1.0, 1.0]))
        body_pos = jnp.tile(jnp.asarray(m.body_pos, jnp.float32), (n, 1, 1))
        bid = m.body("switch").id
        body_pos = body_pos.at[:, bid].add(off)
        return PhysicsParams(qpos0=qpos, qvel0=jnp.zeros((n, m.nv), jnp.float32), model={"body_pos": body_pos})

    # ---- pure JAX, one world --------------------------------------------------------------------
    def joint_torque(self, physics, obs: SimObs, event_state) -> jnp.ndarray:
        """(1,) bistable lever torque [Nm] on ``lever_hinge`` (applied via ``qfrc_applied``)."""
        return bistable_torque(obs.joint_pos[:1])

    @staticmethod
    def lever_angle(obs: SimObs) -> jnp.ndarray:
        return obs.joint_pos[0]

    def observe(self, obs: SimObs) -> jnp.ndarray:
        r = obs.robot
        return jnp.concatenate([r.tcp_pos, r.tcp_quat, obs.body_pos[0], obs.joint_pos[:1]])

    def events_init(self):
        return ev.init()

    def events_step(self, state, obs: SimObs, wrench):
        """Contact = finger-lever force; push = sensed force against the lever face normal; slip =
        finger speed along the lever axis relative to the lever surface point; contact needed
        until toggled."""
        phi, phid = obs.joint_pos[0], obs.joint_vel[0]
        a, n = lever_axes(phi)
        hinge = obs.body_pos[0]
        r = obs.robot.tcp_pos - hinge
        v_pt = phid * jnp.cross(jnp.array([0.0, 1.0, 0.0]), r)
        v_rel = obs.robot.tcp_vel[:3] - v_pt
        progress = (phi + PHI0) / (PHI_ON + PHI0)
        return ev.detect(self.event_params, state, contact_force=obs.contact_force[0],
                         push_force=jnp.dot(wrench[:3], n), progress=progress,
                         slip_speed=jnp.abs(jnp.dot(v_rel, a)), lateral_ratio=jnp.asarray(0.0),
                         success_now=phi > PHI_ON)

    def success(self, obs: SimObs, event_state) -> jnp.ndarray:
        return obs.joint_pos[0] > PHI_ON
