"""A LEAP-like 16-DoF dexterous hand built in code (``mujoco.MjSpec``, no downloaded assets) on
position-PD actuators (CRP eq. 26), on a lifting wrist.

Layout (world frame, metres): the palm faces down (-z) at the wrist. Three fingers (index, middle,
ring) hang from the palm's +y edge at x = -0.03, 0, 0.03 and the thumb from its -y edge at x = 0,
so a grasp squeezes an object along y between the fingers and the thumb, as a power grasp of the
LEAP Hand does (CRP Sec. A.1). Each finger has four joints, like the LEAP Hand's: an abduction hinge
(about y, spreading the finger along x) and three flexion hinges (MCP, PIP, DIP, about x, curling
the finger towards the object). Link lengths 50 / 35 / 30 mm, capsule radius 9 mm.

Each joint has a MuJoCo position actuator, i.e. the PD law ``tau = K_p (q_ref - q) - K_d qd``
(CRP eq. 26) with a torque limit (the LEAP Hand's Dynamixel motors saturate near 0.6 Nm), and the
joint carries the motor's viscous friction ``b``, Coulomb friction ``c`` and a cable spring
``k_cable`` (CRP eqs. 21-22), so the actuator force is the motor's torque at the joint
(``eta r k_tau (I - I0)``, eq. 19) and :func:`cmpjax.methods.crp.current_model.sensed_current` turns it
into the measured current.

The hand is mounted either on a vertical slide ``lift`` (``mount="wrist"``: the Franka arm reduced
to the lift a grasp needs, for speed) or under the flange of a Franka FR3 (``mount="fr3"``, as the
paper's LEAP Hand on a Franka: ``cmpjax.sim.robots.add_fr3``'s kinematics and inertias, its seven
joints on position-PD actuators with gravity compensation, the hand's palm level above the table at
the configuration :func:`hand_info` solves by inverse kinematics). Either way the arm's commands
are joint position references like the hand's (CRP eq. 6: hand and arm joint references); a lift
of ``h`` metres is ``HandInfo.arm_ref(h)``, the joints that raise the palm by ``h``.
"""
from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from cmpjax.sim import robots

FINGERS = ("index", "middle", "ring", "thumb")
FINGER_JOINTS = ("abd", "mcp", "pip", "dip")
HAND_JOINTS = tuple(f"{f}_{j}" for f in FINGERS for j in FINGER_JOINTS)
LINKS = (0.050, 0.035, 0.030)           # proximal, middle, distal lengths [m]
LINK_RADIUS = 0.009
FINGER_Y = 0.048                        # finger bases at |y| = FINGER_Y below the palm
FINGER_X = {"index": -0.03, "middle": 0.0, "ring": 0.03, "thumb": 0.0}
PALM_HALF = (0.05, 0.05, 0.01)
HAND_CONTYPE = 2                        # hand geoms collide with the scene, not with each other
HAND_CONAFFINITY = 1
FLEX_RANGE = (-0.1, 1.6)                # rad
ABD_RANGE = (-0.3, 0.3)
Q_FIST = np.array([0.0, 1.4, 1.4, 1.1] * 4)   # every finger curled (teleoperation's "close")
MOUNTS = ("wrist", "fr3")
FR3_BASE = (-0.45, 0.0, 0.0)            # the arm's base beside the table [m]
FR3_KP, FR3_KD = 2000.0, 80.0           # the arm's joint PD [Nm/rad, Nm s/rad]
PALM_BELOW_FLANGE = 0.03                # palm centre below the FR3 flange [m]


@dataclasses.dataclass(frozen=True)
class HandParams:
    """The hand's actuators and joints (defaults: a Dynamixel-driven LEAP-like hand).

    Attributes:
      kp_flex, kp_abd: PD stiffness of flexion / abduction joints [Nm/rad] (CRP eq. 26).
      thumb_gain: the thumb's stiffness and torque limit relative to a finger's (it balances three).
      kd: PD damping [Nm s/rad].  tau_max: actuator torque limit [Nm].
      b, c: joint viscous [Nm s/rad] and Coulomb [Nm] friction (CRP eq. 21).
      k_cable: cable/tendon spring towards 0 [Nm/rad] (CRP eq. 22).
      link_mass: mass of each link [kg].  friction: finger surface friction coefficient.
      lift_kp, lift_kd, lift_force: the wrist lift's PD [N/m, N s/m] and force limit [N].
    """
    kp_flex: float = 0.3
    kp_abd: float = 0.3
    thumb_gain: float = 2.5
    kd: float = 0.02
    tau_max: float = 0.6
    b: float = 0.005
    c: float = 0.003
    k_cable: float = 0.01
    link_mass: float = 0.02
    friction: float = 1.0
    lift_kp: float = 800.0
    lift_kd: float = 80.0
    lift_force: float = 60.0

    def joint_gains(self) -> tuple[np.ndarray, np.ndarray]:
        """Per hand joint ``(K_p (16,), tau_max (16,))`` in :data:`HAND_JOINTS` order."""
        kp, tmax = [], []
        for f in FINGERS:
            g = self.thumb_gain if f == "thumb" else 1.0
            for j in FINGER_JOINTS:
                kp.append(g * (self.kp_abd if j == "abd" else self.kp_flex))
                tmax.append(g * self.tau_max)
        return np.array(kp), np.array(tmax)


@dataclasses.dataclass(frozen=True)
class HandInfo:
    """Names and sizes of a built hand: ``joints``/``actuators`` in command order (arm first,
    then the 16 hand joints), ``palm`` (body), ``n_arm`` (1 for the wrist lift, 7 on the FR3),
    ``arm_home`` (the arm at the grasp) and ``arm_lift`` (joint change per metre of palm lift)."""
    mount: str
    joints: tuple[str, ...]
    actuators: tuple[str, ...]
    palm: str
    n_arm: int
    arm_home: tuple[float, ...]
    arm_lift: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def hand(self) -> slice:
        """Where the 16 hand joints lie in a command or joint vector."""
        return slice(self.n_arm, self.n_arm + len(HAND_JOINTS))

    @property
    def q_home(self) -> np.ndarray:
        """The open hand with the arm at the grasp, ``(n,)``."""
        return np.concatenate([self.arm_home, np.zeros(len(HAND_JOINTS))])

    def arm_ref(self, lift) -> np.ndarray:
        """Arm joint references that raise the palm by ``lift (B,)`` metres: ``(B, n_arm)``."""
        return np.asarray(self.arm_home)[None] + np.asarray(lift, float)[:, None] * np.asarray(self.arm_lift)[None]


def _geom(body, **kw):
    g = body.add_geom(**kw)
    g.contype, g.conaffinity = HAND_CONTYPE, HAND_CONAFFINITY
    return g


def _hinge(body, name, axis, rng, p: HandParams):
    j = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis))
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.range = list(rng)                 # radians: new_spec sets compiler.degree = False
    j.damping, j.stiffness = [p.b, 0, 0], [p.k_cable, 0, 0]     # (linear, higher-order terms)
    j.frictionloss, j.armature = p.c, 1e-4
    return j


def _add_finger(palm, finger: str, p: HandParams) -> None:
    side = -1.0 if finger == "thumb" else 1.0        # +y fingers curl towards -y, the thumb towards +y
    base = palm.add_body(name=f"{finger}_base", pos=[FINGER_X[finger], side * FINGER_Y, -PALM_HALF[2]])
    _hinge(base, f"{finger}_abd", (0.0, 1.0, 0.0), ABD_RANGE, p)
    _geom(base, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[LINK_RADIUS, 0, 0], mass=p.link_mass / 2,
          rgba=[0.2, 0.2, 0.2, 1])
    parent = base
    for k, (jn, length) in enumerate(zip(FINGER_JOINTS[1:], LINKS)):
        body = parent.add_body(name=f"{finger}_{jn}_link", pos=[0, 0, 0] if k == 0 else [0, 0, -LINKS[k - 1]])
        _hinge(body, f"{finger}_{jn}", (-side, 0.0, 0.0), FLEX_RANGE, p)
        g = _geom(body, name=f"{finger}_{jn}_geom", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                  fromto=[0, 0, 0, 0, 0, -length], size=[LINK_RADIUS, 0, 0], mass=p.link_mass,
                  rgba=[0.15, 0.15, 0.15, 1] if k % 2 else [0.95, 0.95, 0.95, 1])
        g.friction = [p.friction, 0.005, 0.0001]
        parent = body


def add_hand(spec: mujoco.MjSpec, parent, p: HandParams = HandParams(), pos=(0.0, 0.0, 0.0),
             quat=(1.0, 0.0, 0.0, 0.0)):
    """Add the palm and four fingers under ``parent`` (a body of ``spec``), gravity-compensated (a
    real arm holds the hand's weight); position actuators on the 16 hand joints. Returns the palm."""
    palm = parent.add_body(name="palm", pos=list(pos), quat=list(quat))
    _geom(palm, name="palm_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PALM_HALF), mass=0.2,
          rgba=[0.3, 0.3, 0.35, 1])
    for f in FINGERS:
        _add_finger(palm, f, p)
    kp, tmax = p.joint_gains()
    for name, k, t in zip(HAND_JOINTS, kp, tmax):
        a = spec.add_actuator(name=f"{name}_act", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=float(k), kv=float(p.kd * k / p.kp_flex))
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-float(t), float(t)]
    for b in spec.bodies:
        if b.name == "palm" or b.name.startswith(FINGERS):
            b.gravcomp = 1.0
    return palm


def add_wrist_hand(spec: mujoco.MjSpec, p: HandParams = HandParams(), wrist_z: float = 0.2) -> HandInfo:
    """The hand on a vertical lift at ``(0, 0, wrist_z)`` (``mount="wrist"``); gravity-compensated
    (a real arm holds the hand's weight), so the lift's PD only carries the grasped object."""
    wrist = spec.worldbody.add_body(name="wrist", pos=[0.0, 0.0, wrist_z], gravcomp=1.0)
    lift = wrist.add_joint(name="lift", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
    lift.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    lift.range = [-0.05, 0.15]
    lift.damping = [1.0, 0, 0]
    _geom(wrist, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.02, 0.03, 0], pos=[0, 0, 0.04], mass=0.5,
          rgba=[0.5, 0.5, 0.55, 1])
    a = spec.add_actuator(name="lift_act", target="lift", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    a.set_to_position(kp=p.lift_kp, kv=p.lift_kd)
    a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    a.forcerange = [-p.lift_force, p.lift_force]
    add_hand(spec, wrist, p)
    return hand_info("wrist")


def add_fr3_hand(spec: mujoco.MjSpec, p: HandParams = HandParams(), wrist_z: float = 0.2) -> HandInfo:
    """The hand under the flange of an FR3 based at :data:`FR3_BASE` (``mount="fr3"``): the arm's
    torque motors become position-PD actuators (``FR3_KP``, ``FR3_KD``, the datasheet torque limits)
    and its links are gravity-compensated, as Franka's own controller does."""
    robots.add_fr3(spec, tool="none", tool_mass=0.05, base_pos=FR3_BASE)
    fr3 = robots.fr3_info(tool="none")
    for name, j, tmax in zip(fr3.actuators, fr3.joints, fr3.tau_max):
        a = spec.actuator(name)
        a.set_to_position(kp=FR3_KP, kv=FR3_KD)
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-float(tmax), float(tmax)]
    for b in spec.bodies:
        if b.name.startswith("fr3_"):
            b.gravcomp = 1.0
    # the flange points down; the palm's frame is the world's when the flange is turned 180 deg about x
    add_hand(spec, spec.body(fr3.ee_body), p, pos=(0.0, 0.0, PALM_BELOW_FLANGE), quat=(0.0, 1.0, 0.0, 0.0))
    return hand_info("fr3", wrist_z)


@functools.lru_cache(maxsize=None)
def _fr3_grasp(wrist_z: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The FR3 configuration putting the palm level at ``(0, 0, wrist_z)``, and the joint change
    per metre of lift there (the Jacobian's pseudo-inverse applied to +z, orientation held)."""
    spec = new_spec(0.002)
    robots.add_fr3(spec, tool="none", tool_mass=0.05, base_pos=FR3_BASE)
    m = spec.compile()
    info = robots.fr3_info(tool="none")
    q = robots.solve_ik(m, info, (0.0, 0.0, wrist_z + PALM_BELOW_FLANGE), (0.0, 1.0, 0.0, 0.0))
    d = mujoco.MjData(m)
    d.qpos[:7] = q
    mujoco.mj_forward(m, d)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, m.site(info.tcp_site).id)
    dq = np.linalg.pinv(np.concatenate([jp, jr])[:, :7]) @ np.array([0, 0, 1.0, 0, 0, 0])
    return tuple(float(x) for x in q), tuple(float(x) for x in dq)


def hand_info(mount: str = "wrist", wrist_z: float = 0.2) -> HandInfo:
    """The :class:`HandInfo` of a hand on ``mount`` (the FR3's grasp configuration is solved once)."""
    if mount == "wrist":
        arm, home, lift = ("lift",), (0.0,), (1.0,)
    elif mount == "fr3":
        arm = robots.fr3_info(tool="none").joints
        home, lift = _fr3_grasp(float(wrist_z))
    else:
        raise ValueError(f"unknown hand mount {mount!r}; known: {', '.join(MOUNTS)}")
    joints = arm + HAND_JOINTS
    acts = (tuple(f"{j}_act" for j in arm) if mount == "wrist" else robots.fr3_info(tool="none").actuators)
    return HandInfo(mount=mount, joints=joints, actuators=acts + tuple(f"{j}_act" for j in HAND_JOINTS), palm="palm",
                    n_arm=len(arm), arm_home=home, arm_lift=lift)


def new_spec(timestep: float) -> mujoco.MjSpec:
    """An empty spec with the hand scenes' options: radians, implicitfast, elliptic cones, and a
    high impedance ratio (grasps that do not creep)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.option.noslip_iterations = 3   # no creep of a held object under a steady load
    return spec
