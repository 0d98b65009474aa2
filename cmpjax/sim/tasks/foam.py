"""Bimanual foam-in-box (DQ-CMP Sec. V, Figs. 7-8): two FR3s, each holding one end of a stiff foam
strip, bend it into a U and lower it into a box between them.

Scene (world frame, m): the left arm (names ``l_*``, arm 0) has its base at ``LEFT_BASE``, the
right arm (``r_*``, arm 1) at ``RIGHT_BASE``, both facing +x. The foam is ``N_SEG`` segments of
``SEG_L`` x ``SEG_W`` x ``SEG_T`` (along y, x, z when straight), a chain of bodies: ``foam0`` on a
free joint, each next one on three hinges at the shared edge (bending about x, torsion about y,
in-plane bending about z) with joint springs (``BEND_K``, 2x and 3x that), so the strip bends
elastically (no flex: MJX has none). Its end segments are welded to the grippers (``grasp_l``,
``grasp_r``; per-world ``eq_data`` holds each end where it lies at the start, like the shoe's tab).
The box (inner ``BOX_INNER`` half-sizes, floor top at ``BOX_FLOOR``) stands between the arms.
Collision: foam geoms touch the box (and the floor), never the robots or each other.

Start: the straight strip held horizontally at ``FOAM_CENTER``, the grippers pointing at each
other along the strip (tool z = +y left, -y right); per world the whole grasp is displaced and
yawed a little (``start_poses``), so each arm's wrench depends on where it starts.

Success: every segment centre inside the box's inner footprint and the lowest segment within
``DEPTH_TOL`` of the box floor (inserted), with the contact force between the box and the foam or
grippers never above ``BOX_FORCE_LIMIT`` (checked by the DQ-CMP pipeline, ``trial_outcomes``).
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

LEFT_BASE, RIGHT_BASE = (0.0, -0.40, 0.0), (0.0, 0.40, 0.0)
PREFIXES = ("l_", "r_")
N_SEG = 12
SEG_L, SEG_W, SEG_T = 0.04, 0.05, 0.02      # along the strip, across (x), thickness
SEG_MASS = 0.01                             # kg
BEND_K = 2.0                                # Nm/rad per joint (EI = BEND_K SEG_L = 0.08 N m^2)
STIFF_FACTOR = 1.5                          # the ``stiff_foam`` condition
FOAM_ARMATURE, FOAM_DAMPING = 1e-3, 0.02    # kg m^2, Nm s/rad per hinge (stability at 1 ms)
FOAM_CENTER = (0.50, 0.0, 0.42)
BOX_CENTER_XY = (0.50, 0.0)
BOX_INNER = (0.045, 0.125)                  # inner half-sizes x, y: 11 mm wider than the bent U each side
BOX_WALL, BOX_HEIGHT = 0.01, 0.12
BOX_FLOOR = 0.10                            # top of the box floor (on a pedestal)
DEPTH_TOL = 0.035                           # lowest segment centre at most this above the box floor
BOX_FORCE_LIMIT = 40.0                      # N, most the box may take
GRIP_TIP, GRIP_HALF = 0.03, 0.012
# Start-pose perturbation of the whole grasp: x, y uniform +-, z in [0, 1.5 x] above; yaw +-.
START_POS_RANGE = 0.015
START_YAW_RANGE = math.radians(4.0)
FR3_IK_SEED = ((0.6, 0.3, 0.0, -2.0, 0.0, 2.3, 0.0), (-0.6, 0.3, 0.0, -2.0, 0.0, 2.3, 0.0))

CONDITIONS = ("nominal", "stiff_foam")
ALIASES = {"challenging": "stiff_foam"}


def _rx(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


# Nominal grasp: the TCPs at the strip's end faces, pointing along it (wxyz).
START_QUAT = (_rx(-math.pi / 2), _rx(math.pi / 2))


# The bend (both ends turned 90 deg about x, tangents down, at +-U_HALF from the centre, tops at
# Z_BENT) and the insertion (lowered by DROP) of the scripted demonstration.
U_HALF, Z_BENT, DROP = 0.10, 0.46, 0.16
END_QUAT = (_rx(-math.pi), _rx(math.pi))


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


def segment_y(i: int) -> float:
    """Rest y of segment ``i``'s centre relative to the strip's centre (straight strip)."""
    return (i - (N_SEG - 1) / 2) * SEG_L


def grasp_pose() -> tuple[np.ndarray, np.ndarray]:
    """Nominal start TCP poses of both arms: ``pos (2, 3)``, ``quat (2, 4)`` (at the strip's ends)."""
    c = np.asarray(FOAM_CENTER)
    half = N_SEG * SEG_L / 2
    pos = np.stack([c + [0.0, -half, 0.0], c + [0.0, half, 0.0]])
    return pos, np.stack(START_QUAT)


def bend_pose() -> tuple[np.ndarray, np.ndarray]:
    """TCP poses ``(pos (2, 3), quat (2, 4))`` with the strip bent into a U above the box (grippers down)."""
    bx, by = BOX_CENTER_XY
    return np.array([[bx, by - U_HALF, Z_BENT], [bx, by + U_HALF, Z_BENT]]), np.stack(END_QUAT)


def insert_pose() -> tuple[np.ndarray, np.ndarray]:
    """The bent U lowered by ``DROP`` into the box."""
    pos, quat = bend_pose()
    return pos - [0.0, 0.0, DROP], quat


class FoamInBox(Task):
    """The bimanual foam-in-box scene (module docstring). Event state: the peak contact force on
    the box [N]. Observation: both TCP poses and the segment positions."""

    name = "foam"
    robot = "fr3"
    box_force_limit = BOX_FORCE_LIMIT
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 4.0
    conditions = CONDITIONS + tuple(ALIASES)
    object_bodies = tuple(f"foam{i}" for i in range(N_SEG))
    box_geoms = ("box_floor", "box_wall_x0", "box_wall_x1", "box_wall_y0", "box_wall_y1")
    sensors = SensorSpec(tracked_bodies=tuple(f"foam{i}" for i in range(N_SEG)),
                         contact_pairs=tuple((f"foam{i}", "box") for i in range(N_SEG))
                         + tuple((p + "fr3_pad", "box") for p in PREFIXES))

    @property
    def robot_info(self):
        """The left arm (arm 0); :attr:`robot_infos` lists both."""
        return self.robot_infos[0]

    @property
    def robot_infos(self):
        """Both FR3s with a flat gripper pad; null-space postures = their nominal grasp configurations."""
        q = self.grasp_q()
        return tuple(dataclasses.replace(robots.fr3_info(tool="flat", prefix=p), q_home=tuple(float(v) for v in q[a]))
                     for a, p in enumerate(PREFIXES))

    def bend_k(self, condition: str) -> float:
        return BEND_K * (STIFF_FACTOR if _condition(condition) == "stiff_foam" else 1.0)

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        k = self.bend_k(condition)
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        w.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.05], rgba=[0.55, 0.55, 0.6, 1])
        w.add_light(pos=[1.2, 0.0, 1.6], dir=[-0.5, 0.0, -1.0], diffuse=[0.7, 0.7, 0.7])
        for base, p in zip((LEFT_BASE, RIGHT_BASE), PREFIXES):
            robots.add_fr3(spec, tool="flat", tip_length=GRIP_TIP, tip_radius=GRIP_HALF, prefix=p, base_pos=base)
        bx, by = BOX_CENTER_XY
        hx, hy = BOX_INNER
        t, h = BOX_WALL, BOX_HEIGHT
        w.add_geom(name="pedestal", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx + t, hy + t, (BOX_FLOOR - t) / 2],
                   pos=[bx, by, (BOX_FLOOR - t) / 2], rgba=[0.4, 0.4, 0.45, 1])
        box = w.add_body(name="box", pos=[bx, by, BOX_FLOOR])
        col = [0.25, 0.45, 0.7, 1]
        box.add_geom(name="box_floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx + t, hy + t, t / 2], pos=[0, 0, -t / 2], rgba=col)
        for s in (0, 1):
            sign = 2 * s - 1
            box.add_geom(name=f"box_wall_x{s}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[t / 2, hy + t, h / 2],
                         pos=[sign * (hx + t / 2), 0, h / 2], rgba=col)
            box.add_geom(name=f"box_wall_y{s}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, t / 2, h / 2],
                         pos=[0, sign * (hy + t / 2), h / 2], rgba=col)
        c = np.asarray(FOAM_CENTER)
        parent = w.add_body(name="foam0", pos=(c + [0, segment_y(0), 0]).tolist())
        parent.add_freejoint(name="foam_root")
        for i in range(N_SEG):
            body = parent if i == 0 else parent.add_body(name=f"foam{i}", pos=[0, SEG_L, 0])
            if i:
                for axis, kk in (("x", k), ("y", 2 * k), ("z", 3 * k)):
                    j = body.add_joint(name=f"foam{i}_r{axis}", type=mujoco.mjtJoint.mjJNT_HINGE, pos=[0, -SEG_L / 2, 0],
                                       axis={"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis])
                    j.stiffness = [float(kk), 0.0, 0.0]
                    j.armature = FOAM_ARMATURE
                    j.damping = [FOAM_DAMPING, 0.0, 0.0]
            g = body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[SEG_W / 2, SEG_L / 2, SEG_T / 2], mass=SEG_MASS,
                              rgba=[0.95, 0.8, 0.3, 1] if i % 2 else [0.9, 0.7, 0.2, 1])
            g.contype, g.conaffinity = 4, 1     # touches the box and floor, not the robots or itself
            parent = body
        for p, seg in zip(PREFIXES, (0, N_SEG - 1)):
            e = spec.add_equality(name=f"grasp_{p[0]}", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                                  name1=p + "fr3_tool", name2=f"foam{seg}")
            e.solref = [0.004, 1.0]
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        """Compiled model (cached); per-world grasps come from ``physics_at``."""
        return self.build_spec(condition).compile()

    @functools.lru_cache(maxsize=None)
    def grasp_q(self) -> np.ndarray:
        """(2, 7) joint angles of both arms at the nominal grasp."""
        pos, quat = grasp_pose()
        m = self.model("nominal")
        return np.stack([robots.solve_ik(m, robots.fr3_info(tool="flat", prefix=p), pos[a], quat[a], q0=FR3_IK_SEED[a])
                         for a, p in enumerate(PREFIXES)])

    def nominal_start(self) -> tuple[np.ndarray, np.ndarray]:
        """The demonstration's start: ``(pos (2, 3), quat (2, 4))``, the nominal grasp."""
        return grasp_pose()

    def start_poses(self, key, n_worlds: int) -> tuple[np.ndarray, np.ndarray]:
        """Start TCP poses ``(pos (n, 2, 3), quat (n, 2, 4))``: the nominal grasp displaced as a
        whole by up to ``START_POS_RANGE`` (x, y: uniform +-; z: in [0, 1.5 x] above) and yawed
        by up to ``START_YAW_RANGE`` about the strip's centre."""
        k1, k2 = jax.random.split(key)
        p0, q0 = grasp_pose()
        u = np.asarray(jax.random.uniform(k1, (n_worlds, 3), minval=-1.0, maxval=1.0))
        dp = np.stack([u[:, 0], u[:, 1], 0.75 * (u[:, 2] + 1.0)], -1) * START_POS_RANGE
        yaw = np.asarray(jax.random.uniform(k2, (n_worlds,), minval=-1.0, maxval=1.0)) * START_YAW_RANGE
        rz = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)       # (n, 4)
        c = np.asarray(FOAM_CENTER)
        pos = c + np.asarray(quaternion.rotate(jnp.asarray(rz)[:, None], jnp.asarray(p0 - c)[None])) + dp[:, None]
        quat = np.array(quaternion.multiply(jnp.asarray(rz)[:, None], jnp.asarray(q0)[None]))
        return np.array(pos), quat

    def physics_at(self, pos, quat, condition: str = "nominal") -> PhysicsParams:
        """Worlds starting at TCP poses ``pos (n, 2, 3)``, ``quat (n, 2, 4)``: IK per arm, the strip
        straight at the left grasp's displacement of the nominal, both welds holding it as it lies."""
        m = self.model(_condition(condition))
        pos, quat = np.asarray(pos).reshape(-1, 2, 3), np.asarray(quat).reshape(-1, 2, 4)
        n = pos.shape[0]
        qpos = np.tile(np.asarray(m.qpos0), (n, 1))
        eq = np.zeros((n,) + m.eq_data.shape)
        p0, q0 = grasp_pose()
        root = m.jnt_qposadr[m.joint("foam_root").id]
        c0 = np.asarray(FOAM_CENTER) + [0, segment_y(0), 0]
        for i in range(n):
            for a, p in enumerate(PREFIXES):
                info = robots.fr3_info(tool="flat", prefix=p)
                adr = [m.jnt_qposadr[m.joint(j).id] for j in info.joints]
                qpos[i, adr] = robots.solve_ik(m, info, pos[i, a], quat[i, a], q0=self.grasp_q()[a])
            # the left grasp's rigid displacement from the nominal, applied to the strip's root
            dq = np.asarray(quaternion.multiply(jnp.asarray(quat[i, 0]), quaternion.conjugate(jnp.asarray(q0[0]))))
            qpos[i, root:root + 3] = pos[i, 0] + np.asarray(quaternion.rotate(jnp.asarray(dq), jnp.asarray(c0 - p0[0])))
            qpos[i, root + 3:root + 7] = dq
            eq[i] = weld_data_at(m, qpos[i], ("grasp_l", "grasp_r"))
        f = jnp.float32
        return PhysicsParams(qpos0=jnp.asarray(qpos, f), qvel0=jnp.zeros((n, m.nv), f),
                             model={"eq_data": jnp.asarray(eq, f)})

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Worlds at random perturbed start poses (:meth:`start_poses`)."""
        return self.physics_at(*self.start_poses(key, n_worlds), condition=condition)

    # ---- pure JAX, one world --------------------------------------------------------------------
    def observe(self, obs: SimObs) -> jnp.ndarray:
        r = obs.robot
        return jnp.concatenate([r.tcp_pos.reshape(-1), r.tcp_quat.reshape(-1), obs.body_pos.reshape(-1)])

    def events_init(self):
        return jnp.asarray(0.0, jnp.float32)

    def inserted(self, body_pos) -> jnp.ndarray:
        """(bool) every segment centre (``body_pos (N_SEG, 3)``) inside the box's inner footprint
        and the lowest within ``DEPTH_TOL`` of its floor."""
        rel = body_pos[:, :2] - jnp.asarray(BOX_CENTER_XY)
        inside = jnp.all(jnp.abs(rel) < jnp.asarray(BOX_INNER))
        return inside & (jnp.min(body_pos[:, 2]) < BOX_FLOOR + DEPTH_TOL)

    def events_step(self, peak, obs: SimObs, wrench):
        force = jnp.sum(obs.contact_force)
        ins = self.inserted(obs.body_pos)
        depth = jnp.clip((FOAM_CENTER[2] - jnp.min(obs.body_pos[:, 2])) / (FOAM_CENTER[2] - BOX_FLOOR), 0.0, 1.0)
        ev = Events.none().replace(contact=force > 0.0, success=ins, progress=depth.astype(jnp.float32))
        return jnp.maximum(peak, force), ev

    def success(self, obs: SimObs, event_state) -> jnp.ndarray:
        """Inserted at the end (:meth:`inserted`); the box-force limit is checked by ``trial_outcomes``."""
        return self.inserted(obs.body_pos)

    def trial_outcomes(self, result, physics) -> tuple[np.ndarray, list[str], np.ndarray]:
        """Per world: success, outcome name (``success``, ``box_overload``, ``not_inserted`` or the
        world's failure reason) and the peak contact force on the box [N]."""
        peak = np.asarray(result.event_state)
        ins = np.asarray(jax.vmap(self.inserted)(result.final_obs.body_pos))
        failed, reason = np.asarray(result.failed), np.asarray(result.reason)
        names = [REASON_NAMES[int(r)] if f else "box_overload" if p > self.box_force_limit else
                 "success" if ok else "not_inserted" for f, r, p, ok in zip(failed, reason, peak, ins)]
        return np.array([n == "success" for n in names]), names, peak
