"""LEGO insertion (GIPD Sec. IV, Fig. 3 bottom): lower a grasped brick onto a post with
sub-millimetre clearance until it is seated.

Scene (world = robot base frame, m): a square post (``POST_A`` half side, ``POST_H`` tall) with a
``CHAMFER`` lead-in on its top edges (4 boxes rotated 45 deg about the edges: the chamfer faces
are their outer faces), standing on a baseplate (top at z = 0) on the table. The brick is rigidly held by the tool (its geoms
are children of the tool's end-effector body: a "grasp" with no slip): a cap and four walls around a
square cavity of half side ``POST_A + CLEARANCE / 2``, opening downward. All collision geoms are
boxes (box-box and box-plane pairs only, MJX-compatible).

A press fit (GIPD issue 29, item 5; a real brick's studs clutch): over the last
``CLUTCH_H`` of the post's height, four wedge pads on its side faces widen it from flush to
``CLUTCH_INTERFERENCE`` beyond the cavity at the bottom, so the last ~2.5 mm of insertion press the
walls onto the pads through MuJoCo's soft contacts and need 10-20 N
(``docs/results/gipd_tasks.md``); a brick that is only lowered stops short of the seat.

Physics of failure: a lateral offset larger than the chamfer lands the walls on the post top
(stall); an offset within the chamfer needs lateral compliance to slide in (a laterally stiff
tool wedges on the chamfer: jam with lateral loading); a yaw error beyond ~``CLEARANCE / POST_A``
rad makes the square cavity bind on the post corners (jam); too little downward force stalls on
the press fit.

Conditions: ``"nominal"``: the brick starts up to ``nominal_offset`` = 10 mm off the post per axis
and yawed up to 20 deg (the demonstrations are spread over these starts); ``"diagonal"`` (alias
``"challenging"``): the corners of that support, displaced 10-14 mm along a diagonal and yawed
15-20 deg (inside the demonstrations' support, at its least dense part).

Progress = insertion depth / ``SEAT_DEPTH``; success = depth >= ``SEAT_DEPTH`` (the brick's walls
within 0.5 mm of the baseplate, i.e. fully pressed down) with the cavity centred on the post
(< 1 mm; a brick pushed down beside the post is not seated).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mujoco

from cmpjax.geometry import quaternion
from cmpjax.sim import robots
from cmpjax.sim.tasks import events as ev
from cmpjax.sim.tasks.base import Task
from cmpjax.sim.tasks.scene import new_spec, resolve_condition
from cmpjax.sim.types import PhysicsParams, SensorSpec, SimObs

# Geometry [m] (reconstruction; a 2x2-stud LEGO footprint is 16 mm).
POST_POS = (0.5, 0.0, 0.0)
POST_A, POST_H, CHAMFER = 0.008, 0.010, 0.0012
CLEARANCE = 0.0004                     # total (0.2 mm per side)
WALL_T, CAVITY_DEPTH, CAP_T = 0.003, 0.012, 0.003
SEAT_DEPTH = 0.0095                     # walls within 0.5 mm of the baseplate
FRICTION = 0.4
CLUTCH_H, CLUTCH_Z0 = 0.003, 0.0005     # press-fit pads: height, bottom above the baseplate
CLUTCH_INTERFERENCE = 0.0001            # pads beyond the cavity wall at their bottom (flush with the post at the top)
BRICK_MASS = 0.01
TOOL_QUAT = (0.0, 1.0, 0.0, 0.0)       # tool z -> world -z (brick opening faces down)
START_HEIGHT = 0.02                     # brick opening above the post top at start
BRICK_GEOMS = ("brick_cap", "brick_wall_px", "brick_wall_nx", "brick_wall_py", "brick_wall_ny")

CONDITIONS = ("nominal", "diagonal")
ALIASES = {"challenging": "diagonal"}


def _condition(condition: str) -> str:
    return resolve_condition(condition, CONDITIONS, ALIASES)


class Lego(Task):
    """LEGO insertion (see module docstring). Tracked: body ``post``; contact pair (brick = tool
    end-effector body, post). Observation (14,): tcp pos, quat (7), post pos (3), post quat (4).
    The brick opening is ``CAVITY_DEPTH + CAP_T`` below the TCP along the tool z axis."""

    name = "lego"
    robot = "tool"
    control_dt = 0.002
    policy_dt = 0.1
    physics_substeps = 2
    max_time_s = 3.0
    object_bodies = ()   # manipulated bodies (sweeps scale their mass)
    conditions = CONDITIONS + tuple(ALIASES)
    sensors = SensorSpec(tracked_bodies=("post",), tracked_joints=(), contact_pairs=(("tool_ee", "post"),))
    event_params = ev.EventParams(f_contact=0.2, f_push=1.0, rate_min=0.01, v_slip=0.01, lateral_jam=0.3,
                                  n_stall=150, dt=0.002)
    post_range = 0.003                  # post placement jitter [m], uniform +- in x and y
    post_yaw_range = math.radians(1.0)
    nominal_offset = 0.010              # brick start lateral offset [m], uniform +- per axis (nominal)
    nominal_yaw = math.radians(20.0)
    diagonal_offset = (0.010, 0.014)    # diagonal start: distance range [m] along a diagonal (inside the nominal square)
    diagonal_yaw = (math.radians(15.0), math.radians(20.0))

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        _condition(condition)
        spec = new_spec(self.control_dt / self.physics_substeps)
        w = spec.worldbody
        w.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.05])
        post = w.add_body(name="post", pos=list(POST_POS))
        a, h, c = POST_A, POST_H, CHAMFER
        box = mujoco.mjtGeom.mjGEOM_BOX
        fr = [FRICTION, 0.005, 1e-4]
        rgba = [0.8, 0.1, 0.1, 1]
        post.add_geom(name="post_plate", type=box, size=[0.025, 0.025, 0.002], pos=[0, 0, -0.002], friction=fr,
                      rgba=[0.2, 0.6, 0.2, 1])
        post.add_geom(name="post_core", type=box, size=[a - c, a - c, h / 2], pos=[0, 0, h / 2], friction=fr, rgba=rgba)
        post.add_geom(name="post_base", type=box, size=[a, a, (h - c) / 2], pos=[0, 0, (h - c) / 2], friction=fr,
                      rgba=rgba)
        r = c / math.sqrt(2.0)
        for name, (ex, ey), axis in (("px", (1, 0), (0, 1, 0)), ("nx", (-1, 0), (0, 1, 0)),
                                     ("py", (0, 1), (1, 0, 0)), ("ny", (0, -1), (1, 0, 0))):
            along = [a - c, r, r] if axis == (1, 0, 0) else [r, a - c, r]
            q = quaternion.exp(jnp.asarray(axis, jnp.float32) * (math.pi / 4))
            post.add_geom(name=f"post_chamfer_{name}", type=box, size=along,
                          pos=[ex * (a - c), ey * (a - c), h - c], quat=[float(v) for v in q], friction=fr, rgba=rgba)
        # Press-fit pads: boxes tilted about their face's horizontal axis, so the outer face runs from the
        # post face (top) to CLUTCH_INTERFERENCE beyond the cavity wall (bottom).
        inner = a + CLEARANCE / 2
        t_pad = 0.0005
        beta = math.atan2(inner + CLUTCH_INTERFERENCE - a, CLUTCH_H)
        r_pad = (a + inner + CLUTCH_INTERFERENCE) / 2 - t_pad * math.cos(beta)
        for name, (ex, ey), axis in (("px", (1, 0), (0, -1, 0)), ("nx", (-1, 0), (0, 1, 0)),
                                     ("py", (0, 1), (1, 0, 0)), ("ny", (0, -1), (-1, 0, 0))):
            q = quaternion.exp(jnp.asarray(axis, jnp.float32) * beta)   # tilts the pad's top inward
            size = [t_pad, a - c, CLUTCH_H / 2] if ex else [a - c, t_pad, CLUTCH_H / 2]
            post.add_geom(name=f"post_clutch_{name}", type=box, size=size,
                          pos=[ex * r_pad, ey * r_pad, CLUTCH_Z0 + CLUTCH_H / 2], quat=[float(v) for v in q],
                          friction=fr, rgba=rgba)
        robots.add_tool(spec, tip="none", pos=(POST_POS[0], POST_POS[1], POST_H + START_HEIGHT + CAVITY_DEPTH + CAP_T),
                 quat=TOOL_QUAT)
        ee = spec.body("tool_ee")
        half_out = inner + WALL_T
        zc = CAP_T + CAVITY_DEPTH / 2       # wall centre along the tool z axis (downward)
        brgba = [0.1, 0.3, 0.9, 1]
        m = BRICK_MASS / 5
        ee.add_geom(name="brick_cap", type=box, size=[half_out, half_out, CAP_T / 2], pos=[0, 0, CAP_T / 2],
                    friction=fr, rgba=brgba, mass=m)
        for name, (ex, ey) in (("px", (1, 0)), ("nx", (-1, 0)), ("py", (0, 1)), ("ny", (0, -1))):
            size = [WALL_T / 2, half_out, CAVITY_DEPTH / 2] if ex else [inner, WALL_T / 2, CAVITY_DEPTH / 2]
            off = inner + WALL_T / 2
            ee.add_geom(name=f"brick_wall_{name}", type=box, size=size, pos=[ex * off, ey * off, zc], friction=fr,
                        rgba=brgba, mass=m)
        return spec

    @functools.lru_cache(maxsize=None)
    def model(self, condition: str = "nominal") -> mujoco.MjModel:
        """Compiled model of ``build_spec(condition)`` (cached)."""
        return self.build_spec(_condition(condition)).compile()

    def sample_physics(self, key, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Per-world post placement (``body_pos``/``body_quat`` of ``post``: +-``post_range``, yaw
        +-``post_yaw_range``) and the brick's start offset relative to the post: nominal +-
        ``nominal_offset``, yaw +-``nominal_yaw``; diagonal: ``diagonal_offset`` along a random
        diagonal, yaw ``diagonal_yaw`` with a random sign."""
        c = _condition(condition)
        m = self.model(c)
        n = n_worlds
        k = jax.random.split(key, 6)
        dp = jax.random.uniform(k[0], (n, 2), minval=-self.post_range, maxval=self.post_range)
        pyaw = jax.random.uniform(k[1], (n,), minval=-self.post_yaw_range, maxval=self.post_yaw_range)
        if c == "nominal":
            off = jax.random.uniform(k[2], (n, 2), minval=-self.nominal_offset, maxval=self.nominal_offset)
            yaw = jax.random.uniform(k[3], (n,), minval=-self.nominal_yaw, maxval=self.nominal_yaw)
        else:
            dist = jax.random.uniform(k[2], (n,), minval=self.diagonal_offset[0], maxval=self.diagonal_offset[1])
            sgn = jnp.sign(jax.random.uniform(k[4], (n, 2), minval=-1.0, maxval=1.0))
            off = sgn * dist[:, None] / math.sqrt(2.0)
            yaw = jnp.sign(jax.random.uniform(k[5], (n,), minval=-1.0, maxval=1.0)) * jax.random.uniform(
                k[3], (n,), minval=self.diagonal_yaw[0], maxval=self.diagonal_yaw[1])
        bid = m.body("post").id
        body_pos = jnp.tile(jnp.asarray(m.body_pos, jnp.float32), (n, 1, 1))
        body_pos = body_pos.at[:, bid, :2].add(dp)
        body_quat = jnp.tile(jnp.asarray(m.body_quat, jnp.float32), (n, 1, 1))
        body_quat = body_quat.at[:, bid].set(quaternion.exp(jnp.stack([jnp.zeros(n), jnp.zeros(n), pyaw], -1)))
        qpos = jnp.tile(jnp.asarray(m.qpos0, jnp.float32), (n, 1))
        t = m.jnt_qposadr[m.joint("tool_x").id]
        qpos = qpos.at[:, t:t + 2].set(dp + off)
        # tool_rz is about world z through the TCP (tool frame is flipped, so world yaw = +rz).
        qpos = qpos.at[:, m.jnt_qposadr[m.joint("tool_rz").id]].set(pyaw + yaw)
        return PhysicsParams(qpos0=qpos, qvel0=jnp.zeros((n, m.nv), jnp.float32),
                             model={"body_pos": body_pos, "body_quat": body_quat})

    # ---- pure JAX, one world --------------------------------------------------------------------
    @staticmethod
    def opening(obs: SimObs) -> jnp.ndarray:
        """(3,) centre of the brick's cavity opening [m] (tool z axis points down)."""
        r = obs.robot
        return r.tcp_pos + quaternion.rotate(r.tcp_quat, jnp.array([0.0, 0.0, CAP_T + CAVITY_DEPTH]))

    @classmethod
    def depth(cls, obs: SimObs) -> jnp.ndarray:
        """() insertion depth [m]: post top above the brick opening (negative before entry)."""
        return obs.body_pos[0, 2] + POST_H - cls.opening(obs)[2]

    def observe(self, obs: SimObs) -> jnp.ndarray:
        r = obs.robot
        return jnp.concatenate([r.tcp_pos, r.tcp_quat, obs.body_pos[0], obs.body_quat[0]])

    def events_init(self):
        return ev.init()

    def events_step(self, state, obs: SimObs, wrench):
        """Contact = brick-post force; push = sensed downward force (the post pushes the brick up:
        ``wrench_z > 0``); jam = stall with |lateral| / |axial| force > ``lateral_jam``; slip =
        lateral brick speed while touching (sliding over the post top)."""
        f = wrench[:3]
        axial = jnp.maximum(f[2], 1e-6)
        return ev.detect(self.event_params, state, contact_force=obs.contact_force[0], push_force=f[2],
                         progress=self.depth(obs) / SEAT_DEPTH, slip_speed=jnp.linalg.norm(obs.robot.tcp_vel[:2]),
                         lateral_ratio=jnp.linalg.norm(f[:2]) / axial, success_now=self.seated(obs))

    @classmethod
    def seated(cls, obs: SimObs) -> jnp.ndarray:
        """() bool: depth >= SEAT_DEPTH with the cavity centred on the post (< 1 mm), i.e. around it,
        not pressed down beside it."""
        lateral = jnp.linalg.norm(cls.opening(obs)[:2] - obs.body_pos[0, :2])
        return (cls.depth(obs) >= SEAT_DEPTH) & (lateral < 1e-3)

    def success(self, obs: SimObs, event_state) -> jnp.ndarray:
        return self.seated(obs)
