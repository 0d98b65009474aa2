"""Shoe-sole detachment (DQ-CMP Sec. V, Fig. 2): an FR3 holding the sole's tab peels the sole off a
fixed shoe, against an adhesive that releases segment by segment.

Scene (world = FR3 base frame, m): a fixed shoe (box, top at ``SHOE_TOP``) along +x from
``HEEL_X``; the sole is ``N_GLUED`` segments of ``SEG_L`` glued on the shoe's top, plus a tab
segment ``sole0`` overhanging the heel, welded to the FR3's tool (``fr3_tool``) as the gripper's
grasp. Every segment is its own body with six 1-DoF joints relative to the shoe (slides x, y, z
then hinges x, y, z; all tracked), and neighbours are pinned together at their shared edge by
``connect`` equalities, so the sole bends freely wherever it is not glued. The slide z has a lower
limit at 0 (the shoe's surface; the sole geoms do not collide, which keeps the scene cheap).

Adhesion (reconstruction; the paper's sole is held by Velcro, no model given): each glued segment
is held at its rest pose by a cohesive spring on its six joint coordinates with an irreversible
bilinear traction-separation law (a cohesive-zone model). The segment's opening

    delta = sqrt(max(0, z + L/2 |r_y| + W/2 |r_x|)^2 + (sqrt(x^2 + y^2) + L/2 |r_z|)^2)

(normal opening at its most open corner, and shear) drives a damage state ``D = max_t delta``;
the spring force is ``-(1 - damage(D)) k q`` with ``damage = 0`` up to ``delta_0`` and the
bilinear softening ``damage = delta_f (D - delta_0) / (D (delta_f - delta_0))`` up to ``delta_f``,
where the segment is released for good. The peak force is ``k delta_0`` per segment, and the
segment nearest the peel front carries it, so the sole comes off progressively. The force is a
pure JAX function of the tracked joints and the damage (:meth:`ShoeSole.joint_torque`) that both
backends apply through ``qfrc_applied``; joint armature keeps the stiff springs stable at the
control rate they are held over.

Start poses: per world the robot starts at a perturbed grasp pose (``sample_physics``), its joint
angles by IK, and the weld's relative pose (``eq_data``, a per-world model field) holds the tab
as it lies; so the peel geometry, and the wrench it takes, depends on the start pose, which is
what DQ-CMP's GP regresses (Sec. IV-D).

Success: every glued segment released (``D >= delta_f``) and the force on the shoe (the vector
sum of the adhesive's pull) never above ``SHOE_FORCE_LIMIT``. Conditions: ``nominal``;
``strong_adhesion`` (alias ``challenging``), the adhesive 1.5x stiffer and so 1.5x stronger.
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
from cmpjax.sim.reasons import REASON_NAMES
from cmpjax.sim.tasks.base import Task
from cmpjax.sim.tasks.scene import new_spec, resolve_condition, weld_data_at
from cmpjax.sim.types import Events, PhysicsParams, SensorSpec, SimObs

# Geometry [m] (reconstruction: a shoe of about the paper's size on a platform).
SHOE_TOP = 0.15                 # top of the shoe (where the sole lies)
HEEL_X = 0.40                   # heel end of the glued sole
N_GLUED = 6                     # glued segments
SEG_L, SEG_W, SEG_T = 0.04, 0.08, 0.008
TAB_L = 0.04                    # tab overhanging the heel
SEG_MASS = 0.03                 # kg per segment
ARMATURE_SLIDE, ARMATURE_HINGE = 0.1, 2e-4      # kg, kg m^2 (stability of the held adhesive force)
SOLE_DAMPING = (2.0, 0.01)      # N s/m, Nm s/rad joint damping of the sole (implicit)
# Adhesive per segment (reconstruction): stiffness, opening at the peak force, full release.
GLUE_K = 4000.0                 # N/m  (peak k delta_0 = 32 N per segment in pure opening)
GLUE_DELTA0, GLUE_DELTAF = 0.008, 0.02
STRONG_FACTOR = 1.5
SHOE_FORCE_LIMIT = 60.0         # N, most the shoe part may take
# The robot: gripper pointing down (tool z = world -z) at the tab.
TCP_QUAT = (0.0, 1.0, 0.0, 0.0)
GRIP_TIP, GRIP_HALF = 0.04, 0.012   # gripper pad length and half-width [m] (clears the heel)
FR3_IK_SEED = (0.0, 0.0, 0.0, -2.4, 0.0, 2.4, math.pi / 4)
# Start-pose perturbation: position [m] uniform +- per axis in x, y and in [0, 1.5 x] above the tab
# (the pad never starts inside the shoe), rotation [rad] uniform +- about a random axis.
START_POS_RANGE = 0.02
START_ROT_RANGE = math.radians(8.0)

CONDITIONS = ("nominal", "strong_adhesion")
ALIASES = {"challenging": "strong_adhesion"}
AXES = ("x", "y", "z", "rx", "ry", "rz")


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


def segment_x(i: int) -> float:
    """Rest x of segment ``i``'s centre (0 = the tab, 1..N_GLUED glued, heel to toe)."""
    return HEEL_X - TAB_L / 2 if i == 0 else HEEL_X + (i - 0.5) * SEG_L


def segment_length(i: int) -> float:
    return TAB_L if i == 0 else SEG_L


def tab_grasp_pose() -> tuple[np.ndarray, np.ndarray]:
    """Nominal TCP pose at the grasp: on top of the tab's centre, pointing down ``(pos (3,), quat (4,))``."""
    return np.array([segment_x(0), 0.0, SHOE_TOP + SEG_T]), np.array(TCP_QUAT)


def release_damage(D, delta0, deltaf):
    """Bilinear cohesive damage in [0, 1] of the maximal opening ``D`` [m] (module docstring)."""
    Dc = jnp.maximum(D, delta0)
    dmg = deltaf * (Dc - delta0) / (Dc * (deltaf - delta0))
    return jnp.clip(jnp.where(D <= delta0, 0.0, dmg), 0.0, 1.0)


def opening(q):
    """Opening ``delta`` [m] of glued segments from their joint coordinates ``q (..., 6)`` (module docstring)."""
    x, y, z, rx, ry, rz = (q[..., i] for i in range(6))
    normal = jnp.maximum(0.0, z + 0.5 * SEG_L * jnp.abs(ry) + 0.5 * SEG_W * jnp.abs(rx))
    shear = jnp.sqrt(x * x + y * y + 1e-12) + 0.5 * SEG_L * jnp.abs(rz)
    return jnp.sqrt(normal * normal + shear * shear)


class ShoeSole(Task):
    """The shoe-sole detachment scene (module docstring). Observation: TCP pose (7,) and the glued
    segments' rest-frame positions; event state ``(damage D (N_GLUED,), peak shoe force ())``."""

    name = "shoe"
    robot = "fr3"
    shoe_force_limit = SHOE_FORCE_LIMIT
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 6.0
    conditions = CONDITIONS + tuple(ALIASES)
    object_bodies = tuple(f"sole{i}" for i in range(N_GLUED + 1))
    sensors = SensorSpec(tracked_bodies=tuple(f"sole{i}" for i in range(N_GLUED + 1)),
                         tracked_joints=tuple(f"sole{i}_{a}" for i in range(N_GLUED + 1) for a in AXES))

    @property
    def robot_info(self):
        """FR3 with a flat gripper pad; null-space posture = the nominal grasp configuration."""
        return dataclasses.replace(robots.fr3_info(tool="flat"), q_home=tuple(float(v) for v in self.grasp_q()))

    def glue_k(self, condition: str) -> float:
        return GLUE_K * (STRONG_FACTOR if _condition(condition) == "strong_adhesion" else 1.0)

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        _condition(condition)
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        w.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.05], rgba=[0.55, 0.55, 0.6, 1])
        w.add_light(pos=[0.4, -0.6, 1.5], dir=[0.0, 0.4, -1.0], diffuse=[0.7, 0.7, 0.7])
        shoe_len = N_GLUED * SEG_L + 0.02
        w.add_geom(name="shoe", type=mujoco.mjtGeom.mjGEOM_BOX, size=[shoe_len / 2, 0.06, SHOE_TOP / 2],
                   pos=[HEEL_X + shoe_len / 2, 0.0, SHOE_TOP / 2], rgba=[0.3, 0.2, 0.15, 1])
        robots.add_fr3(spec, tool="flat", tip_length=GRIP_TIP, tip_radius=GRIP_HALF)
        z = SHOE_TOP + SEG_T / 2
        for i in range(N_GLUED + 1):
            b = w.add_body(name=f"sole{i}", pos=[segment_x(i), 0.0, z])
            for a in AXES:
                slide = a in ("x", "y", "z")
                axis = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[a[-1]]
                j = b.add_joint(name=f"sole{i}_{a}", axis=axis,
                                type=mujoco.mjtJoint.mjJNT_SLIDE if slide else mujoco.mjtJoint.mjJNT_HINGE)
                j.armature = ARMATURE_SLIDE if slide else ARMATURE_HINGE
                j.damping = [SOLE_DAMPING[0] if slide else SOLE_DAMPING[1], 0.0, 0.0]
                if a == "z":
                    j.range = [0.0, 1.0]
                    j.limited = True
            L = segment_length(i)
            g = b.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[L / 2, SEG_W / 2, SEG_T / 2], mass=SEG_MASS,
                           rgba=[0.85, 0.7, 0.45, 1] if i else [0.7, 0.2, 0.2, 1])
            g.contype = g.conaffinity = 0
        for i in range(N_GLUED):     # sole{i}'s toe edge pinned to sole{i+1}'s heel edge
            e = spec.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, objtype=mujoco.mjtObj.mjOBJ_BODY,
                                  name1=f"sole{i}", name2=f"sole{i + 1}")
            e.data[:] = 0.0
            e.data[0] = segment_length(i) / 2
            e.solref = [0.004, 1.0]
        grasp = spec.add_equality(name="grasp", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                                  name1="fr3_tool", name2="sole0")
        grasp.solref = [0.004, 1.0]
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        """Compiled model (cached). Its own grasp weld pose is MuJoCo's default (from ``qpos0``);
        every world gets its own through ``physics_at`` (``eq_data``)."""
        return self.build_spec(condition).compile()

    @functools.lru_cache(maxsize=None)
    def grasp_q(self) -> np.ndarray:
        """(7,) FR3 joint angles at the nominal grasp pose."""
        p, q = tab_grasp_pose()
        return robots.solve_ik(self.model("nominal"), robots.fr3_info(tool="flat"), p, q, q0=FR3_IK_SEED)

    def nominal_start(self) -> tuple[np.ndarray, np.ndarray]:
        """The demonstration's start: the nominal grasp pose ``(pos (3,), quat (4,))``."""
        return tab_grasp_pose()

    def start_poses(self, key, n_worlds: int) -> tuple[np.ndarray, np.ndarray]:
        """Perturbed start TCP poses ``(pos (n, 3), quat (n, 4))``: offsets of ``START_POS_RANGE``
        (x, y: uniform +-; z: uniform in [0, 1.5 x], above the tab) and a rotation of up to
        ``START_ROT_RANGE`` about a random axis."""
        k1, k2, k3 = jax.random.split(key, 3)
        p0, q0 = tab_grasp_pose()
        u = np.asarray(jax.random.uniform(k1, (n_worlds, 3), minval=-1.0, maxval=1.0))
        dp = np.stack([u[:, 0], u[:, 1], 0.75 * (u[:, 2] + 1.0)], -1) * START_POS_RANGE
        axis = np.array(jax.random.normal(k2, (n_worlds, 3)))
        axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
        ang = np.asarray(jax.random.uniform(k3, (n_worlds,), minval=-1.0, maxval=1.0)) * START_ROT_RANGE
        dq = np.asarray(quaternion.exp(jnp.asarray(axis * ang[:, None])))
        quat = np.array(quaternion.multiply(jnp.asarray(dq), jnp.asarray(q0)))
        return p0 + dp, quat

    def physics_at(self, pos, quat, condition: str = "nominal") -> PhysicsParams:
        """Worlds starting at TCP poses ``pos (n, 3)``, ``quat (n, 4)`` (IK per world, sole at rest, weld
        holding the tab), with the condition's adhesive in ``extra["glue_k"]``."""
        m = self.model(_condition(condition))
        pos, quat = np.atleast_2d(pos), np.atleast_2d(quat)
        n = pos.shape[0]
        info = robots.fr3_info(tool="flat")
        adr = np.array([m.jnt_qposadr[m.joint(j).id] for j in info.joints])
        qpos = np.tile(np.asarray(m.qpos0), (n, 1))
        eq = np.zeros((n,) + m.eq_data.shape)
        q_seed = self.grasp_q()
        for i in range(n):
            qpos[i, adr] = robots.solve_ik(m, info, pos[i], quat[i], q0=q_seed)
            eq[i] = weld_data_at(m, qpos[i], ("grasp",))
        f = jnp.float32
        return PhysicsParams(qpos0=jnp.asarray(qpos, f), qvel0=jnp.zeros((n, m.nv), f),
                             model={"eq_data": jnp.asarray(eq, f)},
                             extra={"glue_k": jnp.full((n,), self.glue_k(condition), f)})

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Worlds at random perturbed start poses (:meth:`start_poses`)."""
        return self.physics_at(*self.start_poses(key, n_worlds), condition=condition)

    # ---- pure JAX, one world --------------------------------------------------------------------
    def glued_q(self, obs: SimObs) -> jnp.ndarray:
        """(N_GLUED, 6) joint coordinates of the glued segments."""
        return obs.joint_pos.reshape(N_GLUED + 1, 6)[1:]

    def glue_force(self, k, q, qd, D) -> jnp.ndarray:
        """(N_GLUED, 6) adhesive generalized forces on the glued segments' joints for stiffness ``k``
        [N/m], coordinates ``q``, rates ``qd`` and damage state ``D`` (module docstring)."""
        scale = 1.0 - release_damage(D, GLUE_DELTA0, GLUE_DELTAF)
        kj = k * jnp.array([1.0, 1.0, 1.0, SEG_W ** 2 / 12, SEG_L ** 2 / 12, (SEG_L ** 2 + SEG_W ** 2) / 12])
        cj = 2.0 * jnp.sqrt(kj * jnp.array([SEG_MASS + ARMATURE_SLIDE] * 3 + [ARMATURE_HINGE] * 3))
        return -scale[:, None] * (kj * q + cj * qd)

    def joint_torque(self, physics: PhysicsParams, obs: SimObs, event_state) -> jnp.ndarray:
        """(6 (N_GLUED + 1),) adhesive forces on the tracked sole joints (the tab is not glued)."""
        D, _ = event_state
        qd = obs.joint_vel.reshape(N_GLUED + 1, 6)[1:]
        f = self.glue_force(physics.extra["glue_k"], self.glued_q(obs), qd, D)
        return jnp.concatenate([jnp.zeros(6, f.dtype), f.reshape(-1)])

    def observe(self, obs: SimObs) -> jnp.ndarray:
        r = obs.robot
        return jnp.concatenate([r.tcp_pos, r.tcp_quat, obs.body_pos[1:].reshape(-1)])

    def events_init(self):
        return (jnp.zeros((N_GLUED,), jnp.float32), jnp.asarray(0.0, jnp.float32))

    def shoe_force(self, k, obs: SimObs, D) -> jnp.ndarray:
        """() magnitude [N] of the adhesive's total pull on the shoe (the glued segments' spring forces)."""
        f = self.glue_force(k, self.glued_q(obs), jnp.zeros((N_GLUED, 6)), D)
        return jnp.linalg.norm(jnp.sum(f[:, :3], axis=0))

    def events_step(self, state, obs: SimObs, wrench):
        D, peak = state
        D = jnp.maximum(D, opening(self.glued_q(obs)))
        released = D >= GLUE_DELTAF
        progress = jnp.mean(released.astype(jnp.float32))
        f = Events.none()
        ev = f.replace(contact=jnp.any(~released), success=jnp.all(released), progress=progress)
        # The shoe force needs the world's adhesive stiffness, which events_step does not see: the
        # force per unit k is tracked and scaled by `peak_shoe_force` (k enters linearly).
        peak = jnp.maximum(peak, self.shoe_force(1.0, obs, D))
        return (D, peak), ev

    def released(self, event_state) -> jnp.ndarray:
        """(N_GLUED,) bool: which glued segments are off for good."""
        return event_state[0] >= GLUE_DELTAF

    def peak_shoe_force(self, event_state, k) -> jnp.ndarray:
        """() peak force on the shoe over the episode [N] for adhesive stiffness ``k``."""
        return event_state[1] * k

    def success(self, obs: SimObs, event_state) -> jnp.ndarray:
        """Every glued segment released. (The shoe-force limit needs the world's adhesive:
        :meth:`trial_outcomes` checks it.)"""
        return jnp.all(self.released(event_state))

    def trial_outcomes(self, result, physics) -> tuple[np.ndarray, list[str], np.ndarray]:
        """Per world of a rollout result: success, outcome name (``success``, ``shoe_overload``,
        ``not_detached`` or the world's failure reason) and the peak force on the shoe [N]."""
        peak = np.asarray(self.peak_shoe_force(result.event_state, physics.extra["glue_k"]))
        released = np.asarray(self.released(result.event_state)).all(-1)
        failed, reason = np.asarray(result.failed), np.asarray(result.reason)
        names = [REASON_NAMES[int(r)] if f else "shoe_overload" if p > self.shoe_force_limit else
                 "success" if ok else "not_detached" for f, r, p, ok in zip(failed, reason, peak, released)]
        return np.array([n == "success" for n in names]), names, peak
