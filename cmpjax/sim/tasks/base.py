"""The Task protocol (what a task scene provides to backends, rollout, experts) + FreeSpaceTask.

A task is a plain, static Python object (hashable by identity; it is closed over by jitted code,
never passed as a pytree). Its JAX methods are written for ONE world and are pure and
``lax.scan``-able; the rollout vmaps them over the batch.

Timing: ``physics_dt = control_dt / physics_substeps`` must equal the MjSpec's
``option.timestep`` (the backends check this); ``policy_dt`` is a multiple of ``control_dt``.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import mujoco

from cmpjax.sim import robots
from cmpjax.sim.types import Events, PhysicsParams, SensorSpec, SimObs

EventState = Any


class Task:
    """Base class / protocol of a task scene. Subclasses set the attributes and override methods.

    Attributes:
      name: task name, e.g. ``"boxflip"``.
      robot: ``"tool"`` or ``"fr3"``.
      control_dt: control period [s] (impedance + executor rate), e.g. 0.002.
      policy_dt: policy (replanning) period [s], a multiple of ``control_dt``, e.g. 0.1.
      physics_substeps: physics steps per control tick.
      max_time_s: episode length [s].
      sensors: SensorSpec of tracked bodies, joints and contact pairs.
      conditions: condition names ``build_spec``/``sample_physics`` accept.
      object_bodies: names of the manipulated bodies (``experiments/sweep.py`` scales their mass).
    """

    name: str = "task"
    robot: str = "tool"
    control_dt: float = 0.002
    policy_dt: float = 0.1
    physics_substeps: int = 2
    max_time_s: float = 5.0
    sensors: SensorSpec = SensorSpec()
    conditions: tuple[str, ...] = ("nominal",)
    object_bodies: tuple[str, ...] = ()

    # ---- static scene -------------------------------------------------------------------------
    @property
    def robot_info(self) -> robots.RobotInfo:
        """Names/limits of the robot in this scene (default: ``robots.robot_info(self.robot)``)."""
        return robots.robot_info(self.robot)

    @property
    def robot_infos(self) -> tuple[robots.RobotInfo, ...]:
        """Every arm of the scene, in the order of the arm axis of ``SimObs.robot`` and of the
        commands (default: the one ``robot_info``). A bimanual task lists two; with ``A > 1`` arms
        the rollout runs the sensing filter and the controller per arm, and the executor returns an
        ``ImpedanceRef`` with a leading ``(A,)``."""
        return (self.robot_info,)

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        """Scene incl. the robot (``robots.add_tool``/``robots.add_fr3``) and the task objects.

        Must set ``spec.option.timestep = control_dt / physics_substeps``. Conditions must not change
        model sizes (same nq/nv/ngeom...) so all conditions share one compiled backend.
        """
        raise NotImplementedError

    # ---- per-world randomisation --------------------------------------------------------------
    def sample_physics(self, key: jax.Array, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """Per-world physics, leading axis ``(n_worlds,)``: initial qpos/qvel, model overrides."""
        raise NotImplementedError

    # ---- pure JAX, one world --------------------------------------------------------------------
    def observe(self, obs: SimObs) -> jnp.ndarray:
        """Policy observation (obs_dim,): proprioception + object state, NEVER the wrench.

        The GIPD tasks give poses only (TCP and object pose, joint angles), as a camera and joint
        encoders would; the history ``h_o`` carries motion. Velocities are left out on purpose:
        with the TCP and box twists added, ACP and DP did worse on BoxFlip (compounding: a small
        rise read back as the pivot phase; docs/results/gipd_boxflip.md).
        """
        raise NotImplementedError

    def joint_torque(self, physics: PhysicsParams, obs: SimObs, event_state: EventState) -> jnp.ndarray | None:
        """Optional extra torque on the tracked joints (njoint_tracked,) [Nm or N], applied each
        control tick through ``qfrc_applied`` (e.g. a bistable lever's torque profile, an adhesive
        whose damage lives in ``event_state``, the state after this tick's ``events_step``). ``None``
        (default) applies nothing. Held constant over the tick's physics substeps."""
        return None

    def events_init(self) -> EventState:
        """Initial event-detector state (a pytree of arrays)."""
        return ()

    def events_step(self, state: EventState, obs: SimObs, wrench: jnp.ndarray) -> tuple[EventState, Events]:
        """Advance event detection one control tick; ``wrench`` (6,) is the sensed base-frame wrench."""
        return state, Events.none()

    def success(self, obs: SimObs, event_state: EventState) -> jnp.ndarray:
        """Physical success test (bool) on the final observation."""
        raise NotImplementedError


class FreeSpaceTask(Task):
    """Minimal reference Task: the robot alone (optionally above a floor plane at z = 0).

    For controller tuning, tests and benchmarks. ``physics.extra["joint_torque"]`` (if present,
    (njoint_tracked,) per world) is applied as a constant torque on the tracked joints, e.g. the
    tool's slide joints to push its TCP with a known force. ``success`` is always False.

    Args:
      robot: ``"tool"`` or ``"fr3"``;  robot_kwargs: passed to the robot builder.
      floor: add the plane geom ``"floor"``; the tip-floor pair is the tracked contact pair.
      tracked_joints: SensorSpec.tracked_joints.
    """

    def __init__(self, robot: str = "tool", *, floor: bool = True, control_dt: float = 0.002,
                 physics_substeps: int = 2, policy_dt: float = 0.1, max_time_s: float = 1.0,
                 tracked_joints: tuple[str, ...] = (), robot_kwargs: dict | None = None):
        self.name = f"free_{robot}"
        self.robot = robot
        self.floor = floor
        self.control_dt, self.physics_substeps = control_dt, physics_substeps
        self.policy_dt, self.max_time_s = policy_dt, max_time_s
        self.robot_kwargs = dict(robot_kwargs or {})
        tip = self.robot_info.tip_geom
        self.sensors = SensorSpec(tracked_joints=tuple(tracked_joints),
                                  contact_pairs=((tip, "floor"),) if floor and tip else ())

    @property
    def robot_info(self) -> robots.RobotInfo:
        tip = self.robot_kwargs.get("tip" if self.robot == "tool" else "tool", "finger")
        return robots.tool_info(tip=tip) if self.robot == "tool" else robots.fr3_info(tool=tip)

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        spec, _ = robots.robot_spec(self.robot, timestep=self.control_dt / self.physics_substeps,
                                    floor=self.floor, **self.robot_kwargs)
        return spec

    def sample_physics(self, key: jax.Array, n_worlds: int, condition: str = "nominal") -> PhysicsParams:
        """All worlds at the robot's home pose, at rest."""
        model = self.build_spec(condition).compile()
        qpos0 = jnp.broadcast_to(jnp.asarray(model.qpos0, jnp.float32), (n_worlds, model.nq))
        adr = model.jnt_qposadr[[model.joint(j).id for j in self.robot_info.joints]]
        qpos0 = qpos0.at[:, adr].set(jnp.asarray(self.robot_info.q_home, jnp.float32))
        return PhysicsParams(qpos0=qpos0, qvel0=jnp.zeros((n_worlds, model.nv), jnp.float32))

    def observe(self, obs: SimObs) -> jnp.ndarray:
        return jnp.concatenate([obs.robot.q, obs.robot.qd, obs.robot.tcp_pos, obs.robot.tcp_quat])

    def joint_torque(self, physics: PhysicsParams, obs: SimObs, event_state):
        return physics.extra.get("joint_torque")

    def success(self, obs: SimObs, event_state) -> jnp.ndarray:
        return jnp.asarray(False)
