"""Scene-building helpers shared by the task scenes (MjSpec, static)."""
from __future__ import annotations

import copy

import jax.numpy as jnp
import mujoco
import numpy as np


def new_spec(timestep: float) -> mujoco.MjSpec:
    """Empty spec with the task physics options: ``timestep`` [s], implicitfast, elliptic cones."""
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    return spec


def weld_data_at(model: mujoco.MjModel, qpos, welds: tuple[str, ...]) -> np.ndarray:
    """(neq, neqdata) ``eq_data`` with each named body-to-body weld holding its second body where it
    lies relative to its first at the configuration ``qpos (nq,)`` (weld data: anchor 0, relpose =
    body 2 in body 1's frame, torque scale 1), for a per-world grasp that holds a part as it lies."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(model, d)
    data = np.array(model.eq_data)
    for name in welds:
        e = model.equality(name).id
        b1, b2 = model.eq_obj1id[e], model.eq_obj2id[e]
        q1_inv = d.xquat[b1] * np.array([1, -1, -1, -1])
        pos, quat = np.zeros(3), np.zeros(4)
        mujoco.mju_rotVecQuat(pos, d.xpos[b2] - d.xpos[b1], q1_inv)
        mujoco.mju_mulQuat(quat, q1_inv, d.xquat[b2])
        data[e, :] = 0.0
        data[e, 3:6], data[e, 6:10], data[e, 10] = pos, quat, 1.0
    return data


def resolve_condition(condition: str, conditions: tuple[str, ...], aliases: dict[str, str]) -> str:
    """Canonical condition name (``aliases`` maps e.g. ``"challenging"`` to the task's own name).

    Raises:
      ValueError: naming the legal conditions and the one received.
    """
    c = aliases.get(condition, condition)
    if c not in conditions:
        raise ValueError(f"condition must be one of {tuple(conditions) + tuple(aliases)}, got {condition!r}")
    return c


# Inertial model fields and the constants MuJoCo derives from them at compile time (mj_setConst).
INERTIAL_FIELDS = ("body_mass", "body_inertia")
DERIVED_FIELDS = ("body_subtreemass", "body_invweight0", "dof_invweight0", "dof_M0")


def with_derived_constants(model: mujoco.MjModel, physics):
    """``physics`` (PhysicsParams, B worlds) plus the per-world derived constants of its inertial
    overrides (``body_mass``/``body_inertia`` in ``physics.model``), recomputed by ``mj_setConst``.

    Backends write per-world model fields as given and never recompute derived constants, and
    stale ones change the physics: a box made 5x heavier through ``body_mass`` alone keeps the
    nominal ``body_subtreemass`` (used for the subtree centres of mass in ``mj_comPos``) and its
    contacts behave unlike a box compiled 5x heavier (the BoxFlip expert flipped 8/8 compiled
    heavy boxes and 0/8 runtime-scaled ones). Host-side (NumPy/MuJoCo), one ``mj_setConst`` per world.
    """
    fields = {k: np.asarray(v) for k, v in physics.model.items()}
    if not any(k in fields for k in INERTIAL_FIELDS):
        return physics
    B = int(physics.qpos0.shape[0])
    m = copy.copy(model)
    d = mujoco.MjData(m)
    out = {k: np.zeros((B,) + np.shape(getattr(model, k))) for k in DERIVED_FIELDS}
    for i in range(B):
        for k in INERTIAL_FIELDS:
            getattr(m, k)[...] = fields[k][i] if k in fields else getattr(model, k)
        mujoco.mj_setConst(m, d)
        for k in DERIVED_FIELDS:
            out[k][i] = getattr(m, k)
    derived = {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}
    return physics.replace(model={**physics.model, **derived})
