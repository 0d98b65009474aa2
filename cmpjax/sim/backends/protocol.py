"""The interface every simulation backend implements (``mujoco``: C engine; ``mjx``: JAX).

``cmpjax.sim.rollout`` reads a backend only through this protocol. ``Worlds`` is the backend's
batch of simulation states: a mutable numpy batch (``mujoco``) or a pytree (``mjx``, where every
method is pure and jit-able, ``is_jax = True``).
"""
from __future__ import annotations

from typing import Any, Optional, Protocol, runtime_checkable

import mujoco

from cmpjax.sim.types import PhysicsParams, SimObs, WorldStatus

Worlds = Any


@runtime_checkable
class Backend(Protocol):
    name: str                 # "mujoco" or "mjx"
    is_jax: bool              # methods are pure JAX (traced into the rollout's scan)
    model: mujoco.MjModel     # the nominal compiled model of the scene
    compiler_options: Optional[dict]   # XLA options for the jitted rollout (None: XLA's defaults)

    def reset(self, physics: PhysicsParams) -> Worlds:
        """Worlds at the per-world initial state and model overrides of ``physics`` (leading (B,))."""

    def step_control(self, worlds: Worlds, ctrl, joint_torque=None) -> Worlds:
        """One control tick (``physics_substeps`` engine steps) with arm torques ``ctrl`` (B, n)."""

    def observe(self, worlds: Worlds) -> SimObs:
        """The batch's observation (leading (B,))."""

    def status(self, worlds: Worlds) -> WorldStatus:
        """Per-world health (diverged / NaN worlds are isolated, not fatal)."""

    def qpos(self, worlds: Worlds):
        """(B, nq) generalized positions of the whole scene (what a renderer needs)."""

    def close(self) -> None:
        """Release worker threads or processes (no-op where there are none)."""
