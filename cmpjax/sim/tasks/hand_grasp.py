"""CRP's hand scenes: the LEAP-like hand (``cmpjax.sim.hand``) above a table with one object.

Two tasks (CRP Sec. A.1, Table 1), each a :class:`HandScene`:

* ``grasp``: teleoperated grasping of the ten objects of different stiffness
  (``hand_objects.GRASP_OBJECTS``); condition ``nominal`` has the object on the table between the
  fingers and the thumb, ``free_space`` moves it out of reach (the paper's free-space hand motions).
* ``bottle``: dynamic bottle holding; the hand grasps the empty bottle and lifts it, then 250 g of
  water are poured in (condition ``rising_load``; ``nominal`` pours nothing). The water is the
  core's mass, changed between control ticks (:meth:`cmpjax.sim.hand_sim.HandBatch.set_object_mass`).

Timing: control and observations at 30 Hz (the paper's rate), physics at 480 Hz (16 substeps).
Every object builds a model of the same size, so one batch mixes objects (``mujoco.rollout`` takes
one model per world).
"""
from __future__ import annotations

import functools

import mujoco
import numpy as np

from cmpjax.sim import hand
from cmpjax.sim.tasks.hand_objects import BOTTLE, GRASP_OBJECTS, PAD_MASS, PAD_THICK, ObjectSpec, get_object

CONTROL_HZ = 30.0
SUBSTEPS = 16
WRIST_Z = 0.14             # palm height above the table top [m]: the open fingertips clear it by 6 mm
FREE_SPACE_Y = 0.4         # free-space worlds put the object this far to the side [m]
PAD_STABILITY = 1.5       # pad inertia >= this * k dt^2: its spring stays stable at 480 Hz (omega dt < 0.82)
CORE_CONTYPE = 4          # the core collides with the table (conaffinity 1) but not the hand (contype 2)
PAD_HALF_X = 0.04          # pads span the three fingers (x = -0.03 .. 0.03)

SENSORS = ("q", "qd", "tau", "obj_pos", "palm_pos", "pad")
"""Sensor blocks in declaration order: joint positions, velocities, actuator torques (arm and hand
joints, command order), object and palm positions, the two pads' inward deflections."""


def _add_object(spec: mujoco.MjSpec, obj: ObjectSpec, dt: float) -> None:
    """The object: a core on a free joint and two spring-loaded pads over its whole grasped sides,
    the only parts the hand touches (so every grip force is a pad force, and counts for crushing)."""
    hw, hh = obj.half_width, obj.half_height
    armature = max(0.0, PAD_STABILITY * obj.stiffness * dt * dt - PAD_MASS)   # only stiff pads need it
    body = spec.worldbody.add_body(name="object", pos=[0.0, 0.0, hh])
    body.add_freejoint(name="object_free")
    shape = {"sphere": (mujoco.mjtGeom.mjGEOM_SPHERE, [hw, 0, 0]),
             "cylinder": (mujoco.mjtGeom.mjGEOM_CYLINDER, [hw, hh, 0]),
             "box": (mujoco.mjtGeom.mjGEOM_BOX, [max(hw, 0.02), hw, hh])}
    if obj.shape not in shape:
        raise ValueError(f"object {obj.name!r}: unknown shape {obj.shape!r}; known: {', '.join(shape)}")
    gtype, size = shape[obj.shape]
    core = body.add_geom(name="object_core", type=gtype, size=size, mass=obj.mass - 2 * PAD_MASS,
                         rgba=[0.8, 0.5, 0.2, 1])
    core.friction = [obj.friction, 0.005, 0.0001]
    core.contype, core.conaffinity = CORE_CONTYPE, 1       # rests on the table; the hand only meets the pads
    pad_h = hh
    for name, side in (("pad_pos", 1.0), ("pad_neg", -1.0)):
        pad = body.add_body(name=name, pos=[0.0, side * (hw + PAD_THICK), 0.0])
        j = pad.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, -side, 0.0])
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.range = [0.0, obj.travel]
        j.stiffness = [obj.stiffness, 0, 0]
        j.armature = armature
        j.damping = [2.0 * np.sqrt(obj.stiffness * (PAD_MASS + armature)), 0, 0]
        g = pad.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[PAD_HALF_X, PAD_THICK, pad_h],
                         mass=PAD_MASS, rgba=[0.9, 0.7, 0.3, 1])
        g.friction = [obj.friction, 0.005, 0.0001]


def _add_sensors(spec: mujoco.MjSpec, info: hand.HandInfo) -> None:
    for kind, names in ((mujoco.mjtSensor.mjSENS_JOINTPOS, info.joints), (mujoco.mjtSensor.mjSENS_JOINTVEL, info.joints)):
        for n in names:
            spec.add_sensor(type=kind, objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=n)
    for a in info.actuators:
        spec.add_sensor(type=mujoco.mjtSensor.mjSENS_ACTUATORFRC, objtype=mujoco.mjtObj.mjOBJ_ACTUATOR, objname=a)
    for b in ("object", info.palm):
        spec.add_sensor(type=mujoco.mjtSensor.mjSENS_FRAMEPOS, objtype=mujoco.mjtObj.mjOBJ_BODY, objname=b)
    for p in ("pad_pos", "pad_neg"):
        spec.add_sensor(type=mujoco.mjtSensor.mjSENS_JOINTPOS, objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=p)


@functools.lru_cache(maxsize=None)
def build_model(object_name: str, mount: str = "wrist", params: hand.HandParams = hand.HandParams()) -> mujoco.MjModel:
    """The compiled scene with object ``object_name`` and the hand on ``mount`` (cached)."""
    obj = get_object(object_name)
    spec = hand.new_spec(1.0 / (CONTROL_HZ * SUBSTEPS))
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.2, 0.2, 0.02], pos=[0, 0, -0.02],
                            rgba=[0.6, 0.6, 0.6, 1])
    spec.worldbody.add_light(pos=[0, 0, 1.0], dir=[0, 0, -1])
    if mount not in hand.MOUNTS:
        raise ValueError(f"unknown hand mount {mount!r}; known: {', '.join(hand.MOUNTS)}")
    add = hand.add_wrist_hand if mount == "wrist" else hand.add_fr3_hand
    info = add(spec, params, wrist_z=WRIST_Z)
    _add_object(spec, obj, spec.option.timestep)
    _add_sensors(spec, info)
    return spec.compile()


def sensor_slices(model: mujoco.MjModel, n_joints: int) -> dict[str, slice]:
    """Where each of :data:`SENSORS` lies in ``sensordata``."""
    sizes = {"q": n_joints, "qd": n_joints, "tau": n_joints, "obj_pos": 3, "palm_pos": 3, "pad": 2}
    out, i = {}, 0
    for name in SENSORS:
        out[name] = slice(i, i + sizes[name])
        i += sizes[name]
    if i != model.nsensordata:
        raise ValueError(f"the scene declares {model.nsensordata} sensor values, expected {i}")
    return out


class HandScene:
    """One CRP task: its objects, conditions, timing and trial outcomes (module docstring).

    Attributes:
      name: ``"hand_grasp"`` or ``"bottle_hold"``.  kind: ``"grasp"`` or ``"bottle"``.
      mount: ``"wrist"`` or ``"fr3"`` (``cmpjax.sim.hand``).  info: its ``HandInfo``.
      conditions: the condition names :meth:`objects` and :meth:`initial_qpos` accept.
      control_dt, physics_substeps, max_time_s: timing [s].
    """

    paper = "crp"
    control_dt = 1.0 / CONTROL_HZ
    physics_substeps = SUBSTEPS

    def __init__(self, kind: str, mount: str = "wrist"):
        if kind not in ("grasp", "bottle"):
            raise ValueError(f"unknown hand task {kind!r}; known: 'grasp', 'bottle'")
        self.kind, self.mount = kind, mount
        self.name = "hand_grasp" if kind == "grasp" else "bottle_hold"
        self.conditions = ("nominal", "free_space") if kind == "grasp" else ("nominal", "rising_load")
        self.max_time_s = 6.0 if kind == "grasp" else 12.0
        self.info = hand.hand_info(mount, WRIST_Z)

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in GRASP_OBJECTS) if self.kind == "grasp" else (BOTTLE.name,)

    def check_condition(self, condition: str) -> None:
        if condition not in self.conditions:
            raise ValueError(f"{self.name} has no condition {condition!r}; conditions: {', '.join(self.conditions)}")

    def initial_qpos(self, model: mujoco.MjModel, condition: str) -> np.ndarray:
        """The open hand with the arm at the grasp, and the object at rest on the table (moved aside
        in ``free_space``)."""
        self.check_condition(condition)
        q = model.qpos0.copy()
        for j, v in zip(self.info.joints[:self.info.n_arm], self.info.arm_home):
            q[model.jnt_qposadr[model.joint(j).id]] = v
        adr = model.jnt_qposadr[model.joint("object_free").id]
        if condition == "free_space":
            q[adr + 1] = FREE_SPACE_Y
        return q

    @property
    def n_ticks(self) -> int:
        return int(round(self.max_time_s / self.control_dt))
