"""Robots built in code into a ``mujoco.MjSpec``: a floating Cartesian tool and the Franka FR3.

Builders add the robot to a given spec (so a task scene adds its own objects around it) and return
a static ``RobotInfo``. Names are fixed per robot kind, so ``robot_info(kind)`` gives the same
``RobotInfo`` without building. Both robots are mounted with their base at the world origin by
default, so "world" and "base" frames coincide (the papers' base-frame wrench is the world-frame
wrench); a bimanual scene adds a second FR3 under a name prefix at its own base pose, and every
observation and command stays in the world frame.

Collision: robot geoms use ``contype=2, conaffinity=1``: they collide with ordinary scene geoms
(``contype=conaffinity=1``, MuJoCo's default) but never with each other.

``bias`` convention: the tool has MuJoCo gravity compensation (``gravcomp=1``); the backends report
``RobotState.bias = qfrc_bias - qfrc_gravcomp`` so the impedance law compensates exactly what is
not already compensated, for both robots.
"""
from __future__ import annotations

import dataclasses
import glob
import math
import os

import mujoco
import numpy as np

ROBOT_CONTYPE = 2
ROBOT_CONAFFINITY = 1


@dataclasses.dataclass(frozen=True)
class RobotInfo:
    """Static description of a robot in a scene.

    Attributes:
      kind: ``"tool"`` or ``"fr3"``.
      joints: controlled joint names (order = ``RobotState.q`` order; all 1-dof).
      actuators: torque actuator names, same order (gear 1: ``ctrl`` is torque/force).
      tcp_site: site name of the tool centre point.
      ee_body: body that carries the tool; mount a grasped part as its child.
      tip_geom: name of the tool tip collision geom (for contact pairs), or "" if none.
      q_home: (n,) default joint configuration.
      q_min, q_max: (n,) joint position limits [m or rad] (``-inf/inf`` where unlimited).
      qd_max: (n,) velocity limits [m/s or rad/s].
      tau_max: (n,) actuator force/torque limits [N or Nm].
    """

    kind: str
    joints: tuple[str, ...]
    actuators: tuple[str, ...]
    tcp_site: str
    ee_body: str
    tip_geom: str
    q_home: tuple[float, ...]
    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    qd_max: tuple[float, ...]
    tau_max: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.joints)


def _quat_axis_angle(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def _robot_geom(body, **kw):
    g = body.add_geom(**kw)
    g.contype = ROBOT_CONTYPE
    g.conaffinity = ROBOT_CONAFFINITY
    return g


def _visual_geom(body, **kw):
    g = body.add_geom(**kw)
    g.contype = 0
    g.conaffinity = 0
    g.group = 1
    return g


def _add_tip(body, tip: str, tip_length: float, tip_radius: float, prefix: str) -> tuple[str, float]:
    """Tool tip pointing along +z of ``body``; returns (tip geom name, TCP z offset)."""
    if tip == "finger":
        name = prefix + "finger"
        _robot_geom(body, name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                    fromto=[0, 0, tip_radius, 0, 0, tip_length - tip_radius], size=[tip_radius, 0, 0],
                    rgba=[0.8, 0.3, 0.2, 1])
        return name, tip_length
    if tip == "flat":
        name = prefix + "pad"
        _robot_geom(body, name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0, 0, tip_length / 2],
                    size=[tip_radius, tip_radius, tip_length / 2], rgba=[0.8, 0.3, 0.2, 1])
        return name, tip_length
    if tip == "none":
        return "", 0.0
    raise ValueError(f"tip must be 'finger', 'flat' or 'none', got {tip!r}")


# ------------------------------------------------------------------------------------------------
# Floating Cartesian tool
# ------------------------------------------------------------------------------------------------
TOOL_JOINTS = ("tool_x", "tool_y", "tool_z", "tool_rx", "tool_ry", "tool_rz")
TOOL_FORCE_MAX = (200.0, 200.0, 200.0, 20.0, 20.0, 20.0)
# Tool hinge range [rad] about the q = 0 orientation. The three hinges are Euler angles, singular
# (gimbal lock) where the middle one reaches pi/2; a policy whose orientation drifts that far used to
# blow the simulation up (|qvel| > 1e3 within one step). The limits keep the chart regular.
TOOL_HINGE_LIMIT = 1.2


def add_tool(spec: mujoco.MjSpec, *, tip: str = "finger", pos=(0.0, 0.0, 0.3), quat=(0.0, 1.0, 0.0, 0.0),
             mass: float = 1.0, inertia: float = 0.005, tip_length: float = 0.05, tip_radius: float = 0.005,
             force_max=TOOL_FORCE_MAX, gravcomp: bool = True) -> RobotInfo:
    """Add a floating 6-DoF, gravity-compensated Cartesian tool to ``spec``.

    Joints (in order): slides along world x, y, z, then hinges about x, y, z (intrinsic, through the
    TCP), so ``q = 0`` puts the TCP at ``pos`` with orientation ``quat`` (wxyz; default points the
    tip straight down, tool +z = world -z); the hinges are limited to ``+-TOOL_HINGE_LIMIT`` rad (away
    from the Euler singularity). Every joint has a motor (gear 1, limits ``force_max``).
    The tip lies along the tool's +z axis and the TCP site is at the tip end.

    Args:
      spec: scene to add to (modified in place).
      tip: ``"finger"`` (capsule), ``"flat"`` (square pad) or ``"none"``.
      pos: (3,) TCP position at ``q = 0`` [m].  quat: (4,) TCP orientation at ``q = 0``.
      mass: carriage mass [kg]; inertia: its principal inertia [kg m^2].
      tip_length, tip_radius: tip size [m].
      force_max: (6,) actuator limits [N, N, N, Nm, Nm, Nm].
      gravcomp: MuJoCo gravity compensation of the tool bodies (mounted parts decide their own).
    """
    carriage = spec.worldbody.add_body(name="tool", pos=list(pos))
    carriage.mass = float(mass)
    carriage.ipos = [0.0, 0.0, 0.0]
    carriage.inertia = [float(inertia)] * 3
    carriage.explicitinertial = True
    carriage.gravcomp = 1.0 if gravcomp else 0.0
    for name, axis, typ in zip(TOOL_JOINTS, np.eye(3).tolist() * 2,
                               [mujoco.mjtJoint.mjJNT_SLIDE] * 3 + [mujoco.mjtJoint.mjJNT_HINGE] * 3):
        j = carriage.add_joint(name=name, type=typ, axis=axis)
        if typ == mujoco.mjtJoint.mjJNT_HINGE:
            limit_hinge(spec, j, -TOOL_HINGE_LIMIT, TOOL_HINGE_LIMIT)
    # The ee body is rotated and shifted so that its tip end (the TCP) sits at the carriage origin.
    ee = carriage.add_body(name="tool_ee", quat=list(quat))
    ee.gravcomp = 1.0 if gravcomp else 0.0
    tip_geom, tcp_z = _add_tip(ee, tip, tip_length, tip_radius, "tool_")
    ee.pos = (-_rotate(np.asarray(quat, float), np.array([0.0, 0.0, tcp_z]))).tolist()
    _visual_geom(ee, type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0, 0, -0.01], size=[0.02, 0.02, 0.01],
                 rgba=[0.3, 0.3, 0.35, 1])
    ee.add_site(name="tcp", pos=[0, 0, tcp_z], size=[0.004, 0, 0])
    for name, f in zip(TOOL_JOINTS, force_max):
        a = spec.add_actuator(name=name + "_motor", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_motor()
        a.ctrllimited = True
        a.ctrlrange = [-f, f]
    return tool_info(force_max=force_max, tip=tip)


def limit_hinge(spec: mujoco.MjSpec, joint, lo: float, hi: float) -> None:
    """Limit a hinge ``joint`` of ``spec`` to ``[lo, hi]`` rad (MjSpec ranges follow ``compiler.degree``)."""
    ang = 180.0 / math.pi if spec.compiler.degree else 1.0
    joint.range = [lo * ang, hi * ang]
    joint.limited = True


def _rotate(q, v):
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return R @ v


def tool_info(force_max=TOOL_FORCE_MAX, tip: str = "finger") -> RobotInfo:
    """RobotInfo of ``add_tool`` (no build needed)."""
    inf = float("inf")
    return RobotInfo(kind="tool", joints=TOOL_JOINTS, actuators=tuple(j + "_motor" for j in TOOL_JOINTS),
                     tcp_site="tcp", ee_body="tool_ee",
                     tip_geom={"finger": "tool_finger", "flat": "tool_pad", "none": ""}[tip],
                     q_home=(0.0,) * 6, q_min=(-inf,) * 3 + (-TOOL_HINGE_LIMIT,) * 3,
                     q_max=(inf,) * 3 + (TOOL_HINGE_LIMIT,) * 3,
                     qd_max=(2.0, 2.0, 2.0, 6.0, 6.0, 6.0), tau_max=tuple(float(f) for f in force_max))


# ------------------------------------------------------------------------------------------------
# Franka FR3
# ------------------------------------------------------------------------------------------------
# Modified (Craig) DH rows (a_{i-1}, d_i, alpha_{i-1}) from Franka's FR3 documentation; the 8th row
# is the flange (theta = 0). Transform per row: RotX(alpha) TransX(a) RotZ(theta) TransZ(d).
FR3_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FR3_FLANGE_D = 0.107
FR3_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))
# Franka FR3 datasheet limits.
FR3_Q_MIN = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)
FR3_Q_MAX = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)
FR3_QD_MAX = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)
FR3_TAU_MAX = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FR3_Q_HOME = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
# Link inertials in the DH link frames: (mass kg, com (3,), [Ixx, Iyy, Izz, Ixy, Ixz, Iyz] kg m^2).
# Reconstruction: Franka publishes no FR3 inertials; these are the identified Panda values of
# Gaz et al. (RA-L 2019), which shares the FR3 kinematics. Pass ``inertials=`` to override.
FR3_INERTIALS = (
    (4.970684, (3.875e-03, 2.081e-03, -4.762e-02), (7.0337e-01, 7.0661e-01, 9.1170e-03, -1.3900e-04, 6.7720e-03, 1.9169e-02)),
    (0.646926, (-3.141e-03, -2.872e-02, 3.495e-03), (7.9620e-03, 2.8110e-02, 2.5995e-02, -3.9250e-03, 1.0254e-02, 7.0400e-04)),
    (3.228604, (2.7518e-02, 3.9252e-02, -6.6502e-02), (3.7242e-02, 3.6155e-02, 1.0830e-02, -4.7610e-03, -1.1396e-02, -1.2805e-02)),
    (3.587895, (-5.317e-02, 1.04419e-01, 2.7454e-02), (2.5853e-02, 1.9552e-02, 2.8323e-02, 7.7960e-03, -1.3320e-03, 8.6410e-03)),
    (1.225946, (-1.1953e-02, 4.1065e-02, -3.8437e-02), (3.5549e-02, 2.9474e-02, 8.6270e-03, -2.1170e-03, -4.0370e-03, 2.2900e-04)),
    (1.666555, (6.0149e-02, -1.4117e-02, -1.0517e-02), (1.9640e-03, 4.3540e-03, 5.4330e-03, 1.0900e-04, -1.1580e-03, 3.4100e-04)),
    (7.35522e-01, (1.0517e-02, -4.252e-03, 6.1597e-02), (1.2516e-02, 1.0027e-02, 4.8150e-03, -4.2800e-04, -1.1960e-03, -7.4100e-04)),
)
# Capsule collision geoms per link frame: list of (fromto (6,), radius). Reconstruction (shape only).
FR3_CAPSULES = (
    (((0, 0, -0.27), (0, 0, -0.06)), 0.06),                       # link1 column
    (((0, 0, -0.06), (0, 0, 0.06)), 0.06), (((0, -0.04, 0), (0, -0.2, 0)), 0.055),  # link2
    (((0, 0, -0.12), (0, 0, 0.0)), 0.055), (((0, 0, 0), (0.0825, 0, 0)), 0.055),   # link3
    (((0, 0, -0.05), (0, 0, 0.05)), 0.055), (((-0.0825, 0.05, 0), (-0.0825, 0.12, 0)), 0.05),  # link4
    (((0, 0, -0.27), (0, 0, -0.03)), 0.05),                       # link5 forearm
    (((0, 0, -0.04), (0, 0, 0.02)), 0.05), (((0, 0, 0), (0.088, 0, 0)), 0.045),    # link6
    (((0, 0, -0.03), (0, 0, 0.08)), 0.045),                       # link7
)
FR3_CAPSULE_LINK = (1, 2, 2, 3, 3, 4, 4, 5, 6, 6, 7)
FR3_ARMATURE = (0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05)  # reconstruction: reflected rotor inertia


def add_fr3(spec: mujoco.MjSpec, *, tool: str = "finger", tip_length: float = 0.1, tip_radius: float = 0.008,
            tool_mass: float = 0.2, inertials=FR3_INERTIALS, armature=FR3_ARMATURE, damping: float = 0.0,
            menagerie_dir: str | None = None, prefix: str = "", base_pos=(0.0, 0.0, 0.0),
            base_quat=(1.0, 0.0, 0.0, 0.0)) -> RobotInfo:
    """Add a Franka FR3 (torque-controlled) to ``spec``, its base at the world origin by default.

    Kinematics: Franka's modified DH parameters (``FR3_DH``, flange d = 0.107 m), body ``fr3_link{i}``
    in DH frame i, hinge ``fr3_joint{i}`` about its z axis. Joint position limits (MuJoCo limit
    constraints), and torque actuators ``fr3_motor{i}`` limited to the datasheet ``FR3_TAU_MAX``.
    The tool is a body ``fr3_tool`` on the flange (``tool``: ``"finger"``, ``"flat"``, ``"none"``;
    ``tool_mass`` kg) with the TCP site ``tcp`` at its tip, z axis out of the flange.

    Args:
      menagerie_dir: optional path to a local MuJoCo Menagerie ``franka_fr3`` folder; its
        ``assets/link{i}*.obj`` meshes are added as visual-only geoms (no collision).
      prefix: prepended to every name (bodies, joints, actuators, the site), so that a second arm
        (``prefix="r_"``: ``r_fr3_joint1``, ``r_tcp``, ...) does not collide with the first.
      base_pos, base_quat: pose of the base ``fr3_link0`` in the world [m, wxyz]. Off the origin,
        the world frame (of every observation and command) is no longer this arm's base frame.
    """
    parent = spec.worldbody
    base = parent.add_body(name=prefix + "fr3_link0", pos=list(base_pos), quat=list(base_quat))
    _robot_geom(base, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[-0.04, 0, 0.075, -0.04, 0, 0.12],
                size=[0.07, 0, 0], rgba=[0.9, 0.9, 0.9, 1])
    caps_by_link = {i: [c for c, l in zip(FR3_CAPSULES, FR3_CAPSULE_LINK) if l == i] for i in range(1, 8)}
    links = [base]
    parent = base
    for i, ((a, d, alpha), (m, com, inert)) in enumerate(zip(FR3_DH, inertials), start=1):
        pos = np.array([a, 0.0, 0.0]) + _rotate(_quat_axis_angle([1, 0, 0], alpha), np.array([0.0, 0.0, d]))
        body = parent.add_body(name=f"{prefix}fr3_link{i}", pos=pos.tolist(), quat=_quat_axis_angle([1, 0, 0], alpha).tolist())
        body.mass = float(m)
        body.ipos = list(com)
        body.fullinertia = list(inert)
        body.explicitinertial = True
        j = body.add_joint(name=prefix + FR3_JOINTS[i - 1], type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        limit_hinge(spec, j, FR3_Q_MIN[i - 1], FR3_Q_MAX[i - 1])
        j.solref_limit = [0.005, 1.0]   # stiff limit constraint (penetration < 0.02 rad at 87 Nm)
        j.armature = float(armature[i - 1])
        j.damping = [float(damping), 0.0, 0.0]
        for (p0, p1), r in caps_by_link[i]:
            _robot_geom(body, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=list(p0) + list(p1), size=[r, 0, 0],
                        rgba=[0.95, 0.95, 0.95, 1])
        links.append(body)
        parent = body
    tool_body = parent.add_body(name=prefix + "fr3_tool", pos=[0, 0, FR3_FLANGE_D])
    tool_body.mass = float(tool_mass)
    tool_body.inertia = [1e-4, 1e-4, 1e-4]
    tool_body.ipos = [0, 0, 0.02]
    tool_body.explicitinertial = True
    _visual_geom(tool_body, type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=[0, 0, 0.005], size=[0.03, 0.005, 0],
                 rgba=[0.3, 0.3, 0.35, 1])
    tip_geom, tcp_z = _add_tip(tool_body, tool, tip_length, tip_radius, prefix + "fr3_")
    tool_body.add_site(name=prefix + "tcp", pos=[0, 0, tcp_z], size=[0.005, 0, 0])
    for i, name in enumerate(FR3_JOINTS):
        act = spec.add_actuator(name=f"{prefix}fr3_motor{i + 1}", target=prefix + name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
        act.ctrllimited = True
        act.ctrlrange = [-FR3_TAU_MAX[i], FR3_TAU_MAX[i]]
    if menagerie_dir is not None:
        _add_menagerie_visuals(spec, links, menagerie_dir, prefix)
    return fr3_info(tool=tool, prefix=prefix)


def _add_menagerie_visuals(spec: mujoco.MjSpec, links, menagerie_dir: str, prefix: str = "") -> None:
    """Attach Menagerie FR3 meshes (DH link frames, like ours) as visual-only geoms."""
    assets = os.path.join(menagerie_dir, "assets")
    if not os.path.isdir(assets):
        raise ValueError(f"menagerie_dir must contain an 'assets' folder, got {menagerie_dir!r}")
    for i, body in enumerate(links):
        for path in sorted(glob.glob(os.path.join(assets, f"link{i}*.obj"))):
            mesh_name = f"{prefix}fr3_vis_{os.path.splitext(os.path.basename(path))[0]}"
            spec.add_mesh(name=mesh_name, file=os.path.abspath(path))
            g = _visual_geom(body, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name)
            g.group = 2


def fr3_info(tool: str = "finger", prefix: str = "") -> RobotInfo:
    """RobotInfo of ``add_fr3`` with this ``tool`` and name ``prefix`` (no build needed)."""
    return RobotInfo(kind="fr3", joints=tuple(prefix + j for j in FR3_JOINTS),
                     actuators=tuple(f"{prefix}fr3_motor{i}" for i in range(1, 8)),
                     tcp_site=prefix + "tcp", ee_body=prefix + "fr3_tool",
                     tip_geom={"finger": prefix + "fr3_finger", "flat": prefix + "fr3_pad", "none": ""}[tool],
                     q_home=FR3_Q_HOME, q_min=FR3_Q_MIN, q_max=FR3_Q_MAX, qd_max=FR3_QD_MAX, tau_max=FR3_TAU_MAX)


def robot_info(kind: str) -> RobotInfo:
    """RobotInfo for ``"tool"`` or ``"fr3"`` with default options."""
    if kind == "tool":
        return tool_info()
    if kind == "fr3":
        return fr3_info()
    raise ValueError(f"robot kind must be 'tool' or 'fr3', got {kind!r}")


def robot_spec(kind: str, *, timestep: float = 0.001, floor: bool = False, **kwargs) -> tuple[mujoco.MjSpec, RobotInfo]:
    """A bare scene with just the robot (tests, benchmarks): implicitfast integrator, elliptic cones.

    Args:
      kind: ``"tool"`` or ``"fr3"``; kwargs go to the builder.
      timestep: physics step [s].  floor: add a ground plane at z = 0.
    """
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    if floor:
        spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1])
    info = add_tool(spec, **kwargs) if kind == "tool" else add_fr3(spec, **kwargs) if kind == "fr3" else robot_info(kind)
    return spec, info


def solve_ik(model: mujoco.MjModel, info: RobotInfo, pos, quat, q0=None, *, iters: int = 300,
             damping: float = 1e-3, tol: float = 1e-6) -> np.ndarray:
    """Joint configuration ``(n,)`` putting the TCP site at ``pos`` (3,) m with orientation ``quat``
    (4,) wxyz: damped least squares on MuJoCo's site Jacobian, within the joint limits (host side,
    for scene set-up). Starts from ``q0`` (default ``info.q_home``); other joints stay at ``qpos0``.

    Raises:
      ValueError: if the pose is not reached to 0.1 mm / 1 mrad (out of reach or at a limit).
    """
    d = mujoco.MjData(model)
    adr = np.array([model.jnt_qposadr[model.joint(j).id] for j in info.joints])
    dof = np.array([model.jnt_dofadr[model.joint(j).id] for j in info.joints])
    site = model.site(info.tcp_site).id
    q = np.array(info.q_home if q0 is None else q0, float)
    lo, hi = np.array(info.q_min), np.array(info.q_max)
    target_q = np.asarray(quat, float) / np.linalg.norm(quat)
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    err = np.full(6, np.inf)
    for _ in range(iters):
        d.qpos[adr] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        cur = np.zeros(4)
        mujoco.mju_mat2Quat(cur, d.site_xmat[site])
        dq_rot = np.zeros(4)
        conj = cur * np.array([1, -1, -1, -1])
        mujoco.mju_mulQuat(dq_rot, target_q, conj)
        rot = np.zeros(3)
        mujoco.mju_quat2Vel(rot, dq_rot if dq_rot[0] >= 0 else -dq_rot, 1.0)
        err = np.concatenate([np.asarray(pos, float) - d.site_xpos[site], rot])
        if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < tol:
            break
        mujoco.mj_jacSite(model, d, jp, jr, site)
        J = np.concatenate([jp, jr])[:, dof]
        step = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
        q = np.clip(q + step, lo, hi)
    if np.linalg.norm(err[:3]) > 1e-4 or np.linalg.norm(err[3:]) > 1e-3:
        raise ValueError(f"solve_ik: pose not reached (position error {np.linalg.norm(err[:3]):.2e} m, "
                         f"rotation error {np.linalg.norm(err[3:]):.2e} rad): out of reach or at a joint limit")
    return q
