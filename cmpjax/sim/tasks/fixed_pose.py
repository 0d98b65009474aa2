"""The energy-tank paper's fixed-pose scene (Energy tanks Sec. V-A): the FR3 holds one pose while
a simulated operator (:mod:`cmpjax.sim.operator`) pushes it to correct that pose.

The operator lives in the event state, ``(OperatorParams, OperatorState, force (3,), intent (6,))``
per world (build it with :meth:`FixedPose.operator_event_state` and pass it as
``rollout(..., event_state0=...)``): every control tick ``events_step`` advances the push from the
observed TCP, and ``joint_torque`` applies it on the arm's joints (all seven are tracked joints),
so the robot's external torque, and every wrench estimate made from it, contains the push.
There is no task contact and no success test of its own (``success`` is False): a method is
scored on its detections against the operator's ground-truth ``intent``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco

from cmpjax.sim import operator, robots
from cmpjax.sim.tasks.base import FreeSpaceTask
from cmpjax.sim.types import Events, SimObs


class FixedPose(FreeSpaceTask):
    """The FR3 (finger tool, no floor) at its home pose, pushed by an operator (module docstring).
    Observation: joint angles, velocities and the TCP pose, as :class:`FreeSpaceTask`."""

    def __init__(self, max_time_s: float = 4.0):
        super().__init__("fr3", floor=False, tracked_joints=robots.FR3_JOINTS, max_time_s=max_time_s)
        self.name = "fixed_pose"

    def build_spec(self, condition: str = "nominal") -> mujoco.MjSpec:
        if condition != "nominal":
            raise ValueError(f"condition must be 'nominal' for {self.name}, got {condition!r}")
        return super().build_spec(condition)

    def operator_event_state(self, ops: operator.OperatorParams, obs0: SimObs):
        """Batched initial event state for operators ``ops`` (leading ``(B,)``) and the batch's first
        observation ``obs0``."""
        B = obs0.robot.tcp_pos.shape[0]
        return (ops, jax.vmap(operator.init)(ops, obs0.robot.tcp_pos), jnp.zeros((B, 3), jnp.float32),
                jnp.zeros((B, 6), bool))

    def events_init(self):
        raise ValueError(f"{self.name} needs its operators as rollout(..., event_state0=task.operator_event_state(...))")

    def events_step(self, ev, obs: SimObs, wrench):
        params, st, _, _ = ev
        st, force, intent = operator.step(params, st, obs.time, obs.robot.tcp_pos)
        return (params, st, force, intent), Events.none()

    def joint_torque(self, physics, obs: SimObs, ev):
        params, _, force, _ = ev
        return operator.joint_torque(params, obs.robot.q, force)
