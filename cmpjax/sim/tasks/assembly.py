"""uMPC-ART's assembly scenes (Sec. 4, Tables 1-2): the FR3 mates a part, held in a compliant grasp,
with a fixture of sub-millimetre clearance whose pose is known only up to an error.

Parts (``assembly_parts.PARTS``): cylinder and orthogonal pegs into holes, gears onto a shaft (the
``peg`` family), 2- and 3-prong plugs into sockets (``plug``), the wheel bearing onto the spindle and
the wheel disc onto the hub (``car``). Scene (world = FR3 base frame, m): the fixture's mating face
(the hole's top, the socket's face, the shaft's top) is at ``HOLE_TOP`` above the floor, centred at
``HOLE_XY``; it is built as ``assembly_parts`` says, from boxes and convex meshes, which both backends
collide; MuJoCo's multi-point convex contacts (on by default) let a flat face rest flat.

The grasp is compliant, as a parallel gripper holding a part: the part hangs from the gripper
(``GRIP_Z`` below the flange) on two slides (x, y) and two hinges (about x and y) of the tool frame
with springs ``GRASP_K`` [N/m] and ``GRASP_KR`` [Nm/rad] (critically damped), and a part whose yaw
matters (square pegs, plugs) also on a hinge about the tool axis (``GRASP_KR_Z``), so a jammed part
tilts and shifts in the fingers and every contact reaches the arm's joints, and so the sensed
wrench. The TCP (site ``tcp``) is the part's tip (its lowest face on its axis: a peg's tip, the
centre of a plug's prong tips, a ring's bottom face) where the grasp holds it at rest, ``TIP_Z``
below the grasp point for every part.

Conditions: ``"nominal"`` -- the fixture lies at its known pose ``HOLE_XY`` (up to
``hole_jitter``); ``"uncertain"`` (alias ``"challenging"``) -- it lies ``goal_error`` m (uniform
range, random direction) from where the method is told it is; ``"far"`` -- the same with
``far_goal_error``, beyond what the chamfer and the compliant grasp absorb in a direct descent of
the 16 mm peg (``docs/results/umpc_art_assembly.md``). Off nominal, a part whose yaw matters also
finds its fixture turned up to ``yaw_error`` [rad] about the vertical. Either way a world starts with
the tip ``START_HEIGHT`` above the mating face, offset laterally by up to ``start_offset`` from the
known goal. ``known_goal(physics)`` is what a method is told; the true fixture pose is tracked
(``SimObs.body_pos[1]``) for the expert and the success test only.

Success (:meth:`success`): the tip is ``INSERT_DEPTH`` below the mating face, on its axis (within
the clearance plus 1 mm), and the contact force, low-passed over ``FORCE_TAU``, never exceeded
``FORCE_LIMIT``. :meth:`trial_outcomes` names the failure: ``force_limit``, ``jam`` (in contact with
the fixture, pushed and not inserted at the end), ``timeout`` (anything else) or the world's
failure reason.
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
from cmpjax.sim.tasks import ASSEMBLY_TASKS
from cmpjax.sim.tasks import assembly_parts as ap
from cmpjax.sim.tasks.assembly_parts import CLEARANCE, HOLE_BLOCK, HOLE_DEPTH, HOLE_WALL, PARTS
from cmpjax.sim.tasks.base import Task
from cmpjax.sim.tasks.scene import new_spec, resolve_condition
from cmpjax.sim.types import Events, PhysicsParams, SensorSpec, SimObs

HOLE_XY, HOLE_TOP = (0.5, 0.0), 0.05
GRIP_Z = 0.06                                  # grasp point below the flange, along the tool z
TIP_Z = 0.04                                   # the part's tip below the grasp point
GRASP_K, GRASP_KR, GRASP_KR_Z = 3000.0, 3.0, 1.0   # N/m, Nm/rad, Nm/rad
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


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


@struct.dataclass
class AssemblyEvents:
    """Event state of one world: the part-fixture contact force low-passed over ``FORCE_TAU``
    (``force_n ()`` [N], as a wrist sensor at about 100 Hz sees it: a 1 ms impact spike of the stiff
    contacts is not a force a limit should trip on) and its peak ``peak_n ()`` [N]."""

    force_n: jnp.ndarray
    peak_n: jnp.ndarray


class Assembly(Task):
    """One part's assembly scene (module docstring).

    Args:
      part: a key of ``assembly_parts.PARTS`` (``cyl8``, ``sq12``, ``gear40``, ``plug3``, ``bearing``, ...).
      clearance: diametral clearance [m] (negative: an interference fit).
    """

    robot = "fr3"
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 6.0
    conditions = CONDITIONS + tuple(ALIASES)
    object_bodies = ("part",)
    start_offset = 0.005            # tip start, uniform +- in x and y around the known goal [m]
    hole_jitter = 0.0002            # nominal: fixture placement jitter, uniform +- [m]
    goal_error = (0.001, 0.003)     # uncertain: distance of the true fixture from the known goal [m]
    far_goal_error = (0.003, 0.005)  # far: the same, farther
    yaw_error = math.radians(3.0)   # off nominal, parts whose yaw matters: fixture yaw, uniform +- [rad]

    def __init__(self, part: str = "cyl12", clearance: float = CLEARANCE):
        if part not in PARTS:
            raise ValueError(f"part must be one of {tuple(PARTS)}, got {part!r}")
        self.part, self.spec = part, PARTS[part]
        self.diameter, self.clearance = self.spec.size, float(clearance)
        if not -0.5 * self.diameter < self.clearance < self.diameter:
            raise ValueError(f"clearance must be in (-size/2, size) m (size {self.diameter} m), got {clearance!r}")
        self.family = self.spec.family
        self.name = next(name for p, name, _ in ASSEMBLY_TASKS if p == part)   # its registry name
        self.grasp_axes = ("x", "y", "rx", "ry") + (("rz",) if self.spec.yaw_matters else ())
        self.sensors = SensorSpec(tracked_bodies=("part", "fixture"),
                                  tracked_joints=tuple(f"grasp_{a}" for a in self.grasp_axes),
                                  contact_pairs=(("part", "fixture"),))

    @property
    def hole_radius(self) -> float:
        """The inscribed radius of the fixture's hole (a prong's or the ring's bore) [m]."""
        return (self.diameter + self.clearance) / 2

    @property
    def robot_info(self):
        """FR3 with the part as its tool (TCP at the part's tip); null-space posture = the start."""
        return dataclasses.replace(robots.fr3_info(tool="none"), q_home=tuple(float(v) for v in self.start_q()))

    def _add_fixture(self, spec: mujoco.MjSpec, obj: dict) -> None:
        sp = self.spec
        fix = spec.worldbody.add_body(name="fixture", pos=[HOLE_XY[0], HOLE_XY[1], HOLE_TOP])
        kw = dict(obj, rgba=[0.35, 0.4, 0.5, 1])
        base = HOLE_BLOCK if sp.fixture != "shaft" else max(HOLE_BLOCK, sp.outer / 2 + 0.01)
        fix.add_geom(name="fixture_base", type=mujoco.mjtGeom.mjGEOM_BOX, size=[base, base, (HOLE_TOP - HOLE_DEPTH) / 2],
                     pos=[0, 0, -HOLE_DEPTH - (HOLE_TOP - HOLE_DEPTH) / 2], **kw)
        if sp.fixture == "bore":
            ap.add_bore(fix, ap.fixture_frame, self.hole_radius, HOLE_WALL / 2, HOLE_DEPTH, **kw)
        elif sp.fixture == "plate":
            ap.add_plate(fix, sp.prongs, self.hole_radius, HOLE_DEPTH, HOLE_BLOCK, **kw)
        else:   # a shaft: a round prism, its chamfered end up
            spec.add_mesh(name="shaft", uservert=(ap.round_prism(sp.size, HOLE_DEPTH) * [1, 1, -1]).ravel().tolist())
            fix.add_geom(name="shaft", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="shaft", **kw)

    def _add_part(self, spec: mujoco.MjSpec, obj: dict) -> None:
        sp = self.spec
        body = spec.body("fr3_tool").add_body(name="part", pos=[0.0, 0.0, GRIP_Z])
        inertia = {"lin": sp.mass, "rot": sp.mass * (ap.PEG_LEN ** 2 / 3 + sp.gyration ** 2),
                   "yaw": sp.mass * sp.gyration ** 2}
        for a in self.grasp_axes:
            slide = not a.startswith("r")
            j = body.add_joint(name=f"grasp_{a}", axis={"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[a[-1]],
                               type=mujoco.mjtJoint.mjJNT_SLIDE if slide else mujoco.mjtJoint.mjJNT_HINGE)
            k, arm = (GRASP_K, GRASP_ARMATURE[0]) if slide else (GRASP_KR_Z if a == "rz" else GRASP_KR, GRASP_ARMATURE[1])
            m = inertia["lin" if slide else "yaw" if a == "rz" else "rot"] + arm
            j.stiffness, j.armature = [k, 0.0, 0.0], arm
            j.damping = [2.0 * math.sqrt(k * m), 0.0, 0.0]
        place = ap.tip_frame(TIP_Z)
        kw = dict(obj, rgba=[0.85, 0.65, 0.2, 1])
        if sp.held == "ring":
            R = self.hole_radius
            ap.add_bore(body, ap.mirrored(place), R, (sp.outer / 2 - R) / 2, sp.thickness,
                        mass=sp.mass / (3 * ap.HOLE_FACES), **kw)
            return
        verts = ap.round_prism(sp.size, sp.prong_len) if sp.section == "round" else ap.square_prism(sp.size, sp.prong_len)
        spec.add_mesh(name="prong", uservert=verts.ravel().tolist())
        m_prong = sp.mass / len(sp.prongs) * (0.3 if sp.housing else 1.0)
        for i, (x, y) in enumerate(sp.prongs):
            pos, quat = place((x, y, 0.0), (1.0, 0.0, 0.0, 0.0))
            body.add_geom(name=f"prong{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="prong", pos=pos, quat=quat,
                          mass=m_prong, **kw)
        if sp.housing:
            hx, hy, h = sp.housing
            pos, quat = place((0.0, 0.0, sp.prong_len + h / 2), (1.0, 0.0, 0.0, 0.0))
            body.add_geom(name="housing", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, h / 2], pos=pos, quat=quat,
                          mass=0.7 * sp.mass, **kw)

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        _condition(condition)
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        contact = dict(friction=[FRICTION, 0.005, 1e-4], solref=list(SOLREF), solimp=list(SOLIMP))
        obj = dict(contype=5, conaffinity=5, **contact)           # the robot (2/1) and the part (4/4)
        w.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.5, 1.5, 0.05], rgba=[0.55, 0.55, 0.6, 1], **obj)
        w.add_light(pos=[0.4, -0.4, 1.5], dir=[0.0, 0.3, -1.0], diffuse=[0.7, 0.7, 0.7])
        self._add_fixture(spec, obj)
        robots.add_fr3(spec, tool="none")
        spec.site("tcp").pos = [0.0, 0.0, GRIP_Z + TIP_Z]
        self._add_part(spec, dict(contype=4, conaffinity=4, **contact))
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        return self.build_spec(_condition(condition)).compile()

    @functools.lru_cache(maxsize=None)
    def start_q(self) -> np.ndarray:
        """(7,) FR3 joint angles with the tip ``START_HEIGHT`` above the fixture's centre, pointing down."""
        seed = (0.0, -0.2, 0.0, -2.3, 0.0, 2.1, math.pi / 4)
        return robots.solve_ik(self.model(), robots.fr3_info(tool="none"), self.start_tcp(), Q_DOWN, q0=seed)

    @staticmethod
    def start_tcp(offset=(0.0, 0.0)) -> np.ndarray:
        return np.array([HOLE_XY[0] + offset[0], HOLE_XY[1] + offset[1], HOLE_TOP + START_HEIGHT])

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Per world: the true fixture pose (``body_pos``, and ``body_quat`` for a part whose yaw
        matters) and the start configuration (the tip at the known goal + a lateral offset within
        ``start_offset``, ``START_HEIGHT`` above). ``extra["goal"] (n, 3)`` is the known mating-face
        centre (what a method is told)."""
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
        fix = m.body("fixture").id
        body_pos = np.tile(np.asarray(m.body_pos), (n_worlds, 1, 1))
        body_pos[:, fix, :2] += err
        goal = np.tile(np.array([HOLE_XY[0], HOLE_XY[1], HOLE_TOP]), (n_worlds, 1))
        f = jnp.float32
        fields = {"body_pos": jnp.asarray(body_pos, f)}
        if self.spec.yaw_matters:
            yaw = np.zeros(n_worlds) if c == "nominal" else np.asarray(jax.random.uniform(
                jax.random.fold_in(key, 1), (n_worlds,), minval=-self.yaw_error, maxval=self.yaw_error))
            body_quat = np.tile(np.asarray(m.body_quat), (n_worlds, 1, 1))
            body_quat[:, fix] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
            fields["body_quat"] = jnp.asarray(body_quat, f)
        return PhysicsParams(qpos0=jnp.asarray(qpos, f), qvel0=jnp.zeros((n_worlds, m.nv), f), model=fields,
                             extra={"goal": jnp.asarray(goal, f)})

    @staticmethod
    def known_goal(physics: PhysicsParams) -> jnp.ndarray:
        """(B, 3) the mating face's centre each world's method is told [m]."""
        return physics.extra["goal"]

    def events_init(self) -> AssemblyEvents:
        return AssemblyEvents(force_n=jnp.zeros((), jnp.float32), peak_n=jnp.zeros((), jnp.float32))

    # ---- pure JAX, one world --------------------------------------------------------------------
    @staticmethod
    def tip(obs: SimObs) -> jnp.ndarray:
        """(3,) the part's tip centre [m] from its tracked pose (the grasp's compliance included)."""
        return obs.body_pos[0] + quaternion.rotate(obs.body_quat[0], jnp.array([0.0, 0.0, TIP_Z]))

    @classmethod
    def depth(cls, obs: SimObs) -> jnp.ndarray:
        """() how far the tip is below the true mating face [m] (negative above it)."""
        return obs.body_pos[1, 2] - cls.tip(obs)[2]

    def inserted(self, obs: SimObs) -> jnp.ndarray:
        lateral = jnp.linalg.norm(self.tip(obs)[:2] - obs.body_pos[1, :2])
        return (self.depth(obs) >= INSERT_DEPTH) & (lateral < self.clearance / 2 + 1e-3)

    def events_step(self, ev: AssemblyEvents, obs: SimObs, wrench):
        f = obs.contact_force[0]
        lp = ev.force_n + (self.control_dt / FORCE_TAU) * (f - ev.force_n)
        return AssemblyEvents(force_n=lp, peak_n=jnp.maximum(ev.peak_n, lp)), Events.none().replace(contact=f > 0.0)

    def observe(self, obs: SimObs) -> jnp.ndarray:
        """TCP pose (7,): what the robot knows (the fixture's true pose is not observed)."""
        return jnp.concatenate([obs.robot.tcp_pos, obs.robot.tcp_quat])

    def success(self, obs: SimObs, ev: AssemblyEvents) -> jnp.ndarray:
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
