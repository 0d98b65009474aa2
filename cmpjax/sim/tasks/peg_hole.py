"""Cylinder peg-in-hole (uMPC-ART Sec. 4, Table 1): the FR3 inserts a peg, held in a compliant
grasp, into a hole of sub-millimetre clearance whose pose is known only up to an error.

Scene (world = FR3 base frame, m; a reconstruction of the IndustRealKit cylinder pegs at the FR3's
reach): a hole block whose top face is at ``HOLE_TOP`` above the floor, centred at ``HOLE_XY``.
The hole (depth ``HOLE_DEPTH``) is a ring of ``HOLE_FACES`` box walls tangent to a circle of radius
``(diameter + clearance) / 2`` with a ``CHAMFER`` lead-in at its top edge (boxes turned 45 deg
about each face's edge, as the kit's holes are chamfered), and a floor box at its bottom. The peg
(diameter ``diameter``, ``PEG_LEN`` long, ``PEG_MASS``) is a convex prism of ``2 HOLE_FACES``
sides with its corners on the diameter's circle (so it fits the hole at any yaw, as a cylinder
does) and a ``PEG_CHAMFER`` at its tip. All collision geoms are boxes and convex meshes, which
both backends collide (MJX has no box-cylinder pair); MuJoCo's multi-point convex contacts
(on by default) let a flat face rest flat.

The grasp is compliant, as a parallel gripper holding a part: the peg hangs from the gripper
(``GRIP_Z`` below the flange) on two slides (x, y) and two hinges (about x and y) of the tool frame
with springs ``GRASP_K`` [N/m] and ``GRASP_KR`` [Nm/rad] (critically damped), so a jammed peg
tilts and shifts in the fingers and every contact reaches the arm's joints, and so the sensed
wrench. The TCP (site ``tcp``) is the peg's tip where the grasp holds it at rest.

Conditions: ``"nominal"`` -- the hole lies at its known pose ``HOLE_XY`` (up to
``hole_jitter``); ``"uncertain"`` (alias ``"challenging"``) -- the hole lies ``goal_error`` m
(uniform range, random direction) from where the method is told it is; ``"far"`` -- the same
with ``far_goal_error``, beyond what the chamfer and the compliant grasp absorb in a direct
descent of the 16 mm peg (``docs/results/umpc_art_assembly.md``). Either way a world starts
with the peg tip ``START_HEIGHT`` above the hole top, offset laterally by up to ``start_offset``
from the known hole centre. ``known_goal(physics)`` is what a method is told; the true hole pose is
tracked (``SimObs.body_pos[1]``) for the expert and the success test only.

Success (:meth:`success`): the peg tip is ``INSERT_DEPTH`` below the hole's top, inside the hole
(within the clearance plus 1 mm of its axis), and the contact force, low-passed over ``FORCE_TAU``,
never exceeded ``FORCE_LIMIT``.
:meth:`trial_outcomes` names the failure: ``force_limit``, ``jam`` (in contact with the hole, pushed
and not inserted at the end), ``timeout`` (anything else) or the world's failure reason.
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
from cmpjax.sim import robots
from cmpjax.sim.tasks.base import Task
from cmpjax.sim.tasks.scene import new_spec, resolve_condition
from cmpjax.sim.types import Events, PhysicsParams, SensorSpec, SimObs

# Geometry [m] (IndustRealKit: 8/12/16 mm cylinder pegs, 0.5-0.6 mm diametral clearance).
DIAMETERS = {"cyl8": 0.008, "cyl12": 0.012, "cyl16": 0.016}
CLEARANCE = 0.0005
HOLE_XY, HOLE_TOP, HOLE_DEPTH, HOLE_FACES = (0.5, 0.0), 0.05, 0.03, 8
HOLE_WALL, HOLE_BLOCK = 0.012, 0.04          # wall thickness, block half side
CHAMFER, PEG_CHAMFER = 0.001, 0.0005
PEG_LEN, PEG_MASS, PEG_ABOVE = 0.05, 0.05, 0.01   # length, mass; length above the grasp point
GRIP_Z = 0.06                                  # grasp point below the flange, along the tool z
GRASP_K, GRASP_KR = 3000.0, 3.0                # N/m, Nm/rad
GRASP_ARMATURE = (0.01, 1e-4)                  # kg, kg m^2 (stability of the stiff grasp at 1 ms)
Q_DOWN = (0.0, 1.0, 0.0, 0.0)                  # TCP orientation: tool z = world -z
START_HEIGHT = 0.03
FRICTION = 0.5
# Stiff contacts (MuJoCo's default solref 0.02 s lets a 0.15 mm interference press in): time constant
# two physics steps, impedance 0.95-0.99 over 0.5 mm of penetration.
SOLREF, SOLIMP = (0.002, 1.0), (0.95, 0.99, 0.0005, 0.5, 2.0)
# Success and failure.
INSERT_DEPTH, FORCE_LIMIT, JAM_FORCE = 0.02, 60.0, 3.0
FORCE_TAU = 0.01                               # s, the force limit's low-pass (a 100 Hz F/T sensor's view)

CONDITIONS = ("nominal", "uncertain", "far")
ALIASES = {"challenging": "uncertain"}
GRASP_AXES = ("x", "y", "rx", "ry")


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


def peg_vertices(diameter: float, faces: int = 2 * HOLE_FACES) -> np.ndarray:
    """(3 faces, 3) vertices of the peg prism in the peg frame (z up from the tip, m): the corners
    on the diameter's circle from the top down to ``PEG_CHAMFER`` above the tip, the tip face
    ``PEG_CHAMFER`` narrower."""
    r, c = diameter / 2, PEG_CHAMFER
    a = 2 * math.pi * np.arange(faces) / faces
    ring = lambda rad, z: np.stack([rad * np.cos(a), rad * np.sin(a), np.full(faces, z)], -1)
    return np.concatenate([ring(r, PEG_LEN), ring(r, c), ring(r - c, 0.0)])


def _ring_box(body, k: int, radius: float, half_t: float, z0: float, z1: float, **kw):
    """Box ``k`` of the ring: inner face tangent to the circle ``radius`` at angle ``k``, radial
    half thickness ``half_t``, from z0 to z1 (hole frame); wide enough to close the polygon."""
    th = 2 * math.pi * k / HOLE_FACES
    half_w = (radius + 2 * half_t) * math.tan(math.pi / HOLE_FACES)
    rc = radius + half_t
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[half_t, half_w, (z1 - z0) / 2],
                  pos=[rc * math.cos(th), rc * math.sin(th), (z0 + z1) / 2],
                  quat=[math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)], **kw)


@struct.dataclass
class PegEvents:
    """Event state of one world: the peg-hole contact force low-passed over ``FORCE_TAU``
    (``force_n ()`` [N], as a wrist sensor at about 100 Hz sees it: a 1 ms impact spike of the stiff
    contacts is not a force a limit should trip on) and its peak ``peak_n ()`` [N]."""

    force_n: jnp.ndarray
    peak_n: jnp.ndarray


class PegInHole(Task):
    """The cylinder peg-in-hole scene (module docstring).

    Args:
      peg: ``"cyl8"``, ``"cyl12"`` or ``"cyl16"`` (the diameter, ``DIAMETERS``).
      clearance: diametral clearance [m] (negative: an interference fit).
    """

    robot = "fr3"
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 6.0
    conditions = CONDITIONS + tuple(ALIASES)
    object_bodies = ("peg",)
    sensors = SensorSpec(tracked_bodies=("peg", "hole"), tracked_joints=tuple(f"grasp_{a}" for a in GRASP_AXES),
                         contact_pairs=(("peg", "hole"),))
    start_offset = 0.005            # peg tip start, uniform +- in x and y around the known goal [m]
    hole_jitter = 0.0002            # nominal: hole placement jitter, uniform +- [m]
    goal_error = (0.001, 0.003)     # uncertain: distance of the true hole from the known goal [m]
    far_goal_error = (0.003, 0.005)  # far: the same, farther

    def __init__(self, peg: str = "cyl12", clearance: float = CLEARANCE):
        if peg not in DIAMETERS:
            raise ValueError(f"peg must be one of {tuple(DIAMETERS)}, got {peg!r}")
        self.diameter, self.clearance = DIAMETERS[peg], float(clearance)
        if not -0.5 * self.diameter < self.clearance < self.diameter:
            raise ValueError(f"clearance must be in (-diameter/2, diameter) m, got {clearance!r}")
        self.peg = peg
        self.name = f"peg_{peg}"

    @property
    def hole_radius(self) -> float:
        return (self.diameter + self.clearance) / 2

    @property
    def robot_info(self):
        """FR3 with the peg as its tool (TCP at the peg's tip); null-space posture = the start."""
        return dataclasses.replace(robots.fr3_info(tool="none"), q_home=tuple(float(v) for v in self.start_q()))

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        _condition(condition)
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        obj = dict(contype=5, conaffinity=5, friction=[FRICTION, 0.005, 1e-4],   # the robot (2/1) and the peg (4/4)
                   solref=list(SOLREF), solimp=list(SOLIMP))
        w.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.05], rgba=[0.55, 0.55, 0.6, 1], **obj)
        w.add_light(pos=[0.4, -0.4, 1.5], dir=[0.0, 0.3, -1.0], diffuse=[0.7, 0.7, 0.7])
        hole = w.add_body(name="hole", pos=[HOLE_XY[0], HOLE_XY[1], HOLE_TOP])
        R, t, c = self.hole_radius, HOLE_WALL / 2, CHAMFER
        rgba = dict(rgba=[0.35, 0.4, 0.5, 1])
        hole.add_geom(name="hole_floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[HOLE_BLOCK, HOLE_BLOCK, (HOLE_TOP - HOLE_DEPTH) / 2],
                      pos=[0, 0, -HOLE_DEPTH - (HOLE_TOP - HOLE_DEPTH) / 2], **obj, **rgba)
        s = c / math.sqrt(2.0)
        for k in range(HOLE_FACES):
            _ring_box(hole, k, R, t, -HOLE_DEPTH, -c, **obj, **rgba)                 # the wall below the chamfer
            _ring_box(hole, k, R + c, t - c / 2, -c, 0.0, **obj, **rgba)             # the top, outside the chamfer
            th = 2 * math.pi * k / HOLE_FACES
            q_yaw = np.array([math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)])
            q_tilt = np.array([math.cos(math.pi / 8), 0.0, math.sin(math.pi / 8), 0.0])   # 45 deg about the edge
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, q_yaw, q_tilt)
            rc = R + c / 2 + s / math.sqrt(2.0)          # its face from (R, -c) to (R + c, 0) (module docstring)
            half_w = (R + c) * math.tan(math.pi / HOLE_FACES)
            hole.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[s, half_w, s], quat=q.tolist(),
                          pos=[rc * math.cos(th), rc * math.sin(th), -c / 2 - s / math.sqrt(2.0)], **obj, **rgba)
        robots.add_fr3(spec, tool="none")
        spec.site("tcp").pos = [0.0, 0.0, GRIP_Z + PEG_LEN - PEG_ABOVE]
        spec.add_mesh(name="peg_prism", uservert=peg_vertices(self.diameter).ravel().tolist())
        peg = spec.body("fr3_tool").add_body(name="peg", pos=[0.0, 0.0, GRIP_Z])
        for a in GRASP_AXES:
            slide = not a.startswith("r")
            j = peg.add_joint(name=f"grasp_{a}", axis={"x": [1, 0, 0], "y": [0, 1, 0]}[a[-1]],
                              type=mujoco.mjtJoint.mjJNT_SLIDE if slide else mujoco.mjtJoint.mjJNT_HINGE)
            k, arm = (GRASP_K, GRASP_ARMATURE[0]) if slide else (GRASP_KR, GRASP_ARMATURE[1])
            inertia = PEG_MASS + arm if slide else PEG_MASS * PEG_LEN ** 2 / 3 + arm
            j.stiffness, j.armature = [k, 0.0, 0.0], arm
            j.damping = [2.0 * math.sqrt(k * inertia), 0.0, 0.0]
        # The prism's tip is at +z (the tool z points down): turned half a turn about x.
        peg.add_geom(name="peg_geom", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="peg_prism",
                     pos=[0.0, 0.0, PEG_LEN - PEG_ABOVE], quat=[0.0, 1.0, 0.0, 0.0], mass=PEG_MASS,
                     contype=4, conaffinity=4, friction=[FRICTION, 0.005, 1e-4], solref=list(SOLREF),
                     solimp=list(SOLIMP), rgba=[0.85, 0.65, 0.2, 1])
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        return self.build_spec(_condition(condition)).compile()

    @functools.lru_cache(maxsize=None)
    def start_q(self) -> np.ndarray:
        """(7,) FR3 joint angles with the peg tip ``START_HEIGHT`` above the hole's centre, pointing down."""
        seed = (0.0, -0.2, 0.0, -2.3, 0.0, 2.1, math.pi / 4)
        return robots.solve_ik(self.model(), robots.fr3_info(tool="none"), self.start_tcp(), Q_DOWN, q0=seed)

    @staticmethod
    def start_tcp(offset=(0.0, 0.0)) -> np.ndarray:
        return np.array([HOLE_XY[0] + offset[0], HOLE_XY[1] + offset[1], HOLE_TOP + START_HEIGHT])

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Per world: the true hole (``body_pos`` of ``hole``) and the start configuration (the peg
        tip at the known goal + a lateral offset within ``start_offset``, ``START_HEIGHT`` above).
        ``extra["goal"] (n, 3)`` is the known hole top centre (what a method is told)."""
        c = _condition(condition)
        m = self.model(c)
        k1, k2, k3 = jax.random.split(key, 3)
        off = np.asarray(jax.random.uniform(k1, (n_worlds, 2), minval=-self.start_offset, maxval=self.start_offset))
        if c == "nominal":
            err = np.asarray(jax.random.uniform(k2, (n_worlds, 2), minval=-self.hole_jitter, maxval=self.hole_jitter))
        else:
            lo, hi = self.goal_error if c == "uncertain" else self.far_goal_error
            dist = np.asarray(jax.random.uniform(k2, (n_worlds,), minval=lo, maxval=hi))
            ang = np.asarray(jax.random.uniform(k3, (n_worlds,), minval=-math.pi, maxval=math.pi))
            err = dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
        info = robots.fr3_info(tool="none")
        adr = [m.jnt_qposadr[m.joint(j).id] for j in robots.FR3_JOINTS]
        qpos = np.tile(np.asarray(m.qpos0), (n_worlds, 1))
        q0 = self.start_q()
        for i in range(n_worlds):
            qpos[i, adr] = robots.solve_ik(m, info, self.start_tcp(off[i]), Q_DOWN, q0=q0)
        body_pos = np.tile(np.asarray(m.body_pos), (n_worlds, 1, 1))
        body_pos[:, m.body("hole").id, :2] += err
        goal = np.tile(np.array([HOLE_XY[0], HOLE_XY[1], HOLE_TOP]), (n_worlds, 1))
        f = jnp.float32
        return PhysicsParams(qpos0=jnp.asarray(qpos, f), qvel0=jnp.zeros((n_worlds, m.nv), f),
                             model={"body_pos": jnp.asarray(body_pos, f)},
                             extra={"goal": jnp.asarray(goal, f)})

    @staticmethod
    def known_goal(physics: PhysicsParams) -> jnp.ndarray:
        """(B, 3) the hole top centre each world's method is told [m]."""
        return physics.extra["goal"]

    def events_init(self) -> PegEvents:
        return PegEvents(force_n=jnp.zeros((), jnp.float32), peak_n=jnp.zeros((), jnp.float32))

    # ---- pure JAX, one world --------------------------------------------------------------------
    @staticmethod
    def peg_tip(obs: SimObs) -> jnp.ndarray:
        """(3,) the peg's tip centre [m] from its tracked pose (the grasp's compliance included)."""
        return obs.body_pos[0] + quaternion.rotate(obs.body_quat[0], jnp.array([0.0, 0.0, PEG_LEN - PEG_ABOVE]))

    @classmethod
    def depth(cls, obs: SimObs) -> jnp.ndarray:
        """() how far the peg tip is below the true hole's top [m] (negative above it)."""
        return obs.body_pos[1, 2] - cls.peg_tip(obs)[2]

    def inserted(self, obs: SimObs) -> jnp.ndarray:
        lateral = jnp.linalg.norm(self.peg_tip(obs)[:2] - obs.body_pos[1, :2])
        return (self.depth(obs) >= INSERT_DEPTH) & (lateral < self.clearance / 2 + 1e-3)

    def events_step(self, ev: PegEvents, obs: SimObs, wrench):
        f = obs.contact_force[0]
        lp = ev.force_n + (self.control_dt / FORCE_TAU) * (f - ev.force_n)
        return PegEvents(force_n=lp, peak_n=jnp.maximum(ev.peak_n, lp)), Events.none().replace(contact=f > 0.0)

    def observe(self, obs: SimObs) -> jnp.ndarray:
        """TCP pose (7,): what the robot knows (the hole's true pose is not observed)."""
        return jnp.concatenate([obs.robot.tcp_pos, obs.robot.tcp_quat])

    def success(self, obs: SimObs, ev: PegEvents) -> jnp.ndarray:
        return self.inserted(obs) & (ev.peak_n < FORCE_LIMIT)

    def trial_outcomes(self, result) -> tuple[np.ndarray, list[str]]:
        """Per world of a rollout result: success and the outcome (``success``, ``force_limit``,
        ``jam``, ``timeout``, or the world's failure reason)."""
        from cmpjax.sim.reasons import REASON_NAMES
        ok, failed, reason = np.asarray(result.success), np.asarray(result.failed), np.asarray(result.reason)
        peak = np.asarray(result.event_state.peak_n)
        pressed = np.asarray(result.final_obs.contact_force)[:, 0] > JAM_FORCE
        names = [REASON_NAMES[int(r)] if f else "success" if o else "force_limit" if p >= FORCE_LIMIT else
                 "jam" if j else "timeout" for f, r, o, p, j in zip(failed, reason, ok, peak, pressed)]
        return np.array([n == "success" for n in names]), names
