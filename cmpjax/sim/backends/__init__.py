"""cmpjax.sim.backends: one API over two engines.

``make_backend("mujoco" | "mjx" | "auto", task, condition)`` returns a backend with
``reset(physics) -> worlds``, ``step_control(worlds, ctrl (B, n), joint_torque=None) -> worlds``,
``observe(worlds) -> SimObs (B, ...)``, ``status(worlds) -> WorldStatus``, attributes ``name``,
``is_jax`` (mjx: every method is pure and jit-able; mujoco: ``worlds`` is a mutable numpy batch),
``scene``, ``index``, ``model`` (nominal ``MjModel``; the ``mujoco`` backend's is
``Scene.sensed_model``, with the contact-pair sensors). ``auto`` picks ``mjx`` when JAX has a GPU.

JAX is imported on first use, not here: the ``mujoco`` backend's worker processes import
``backends.mujoco_worlds`` and ``backends.mujoco_obs`` (numpy + MuJoCo only) and start without
importing JAX.
"""
from __future__ import annotations


def default_kind() -> str:
    """``"mjx"`` if JAX sees a GPU, else ``"mujoco"``."""
    import jax
    return "mjx" if any(d.platform == "gpu" for d in jax.devices()) else "mujoco"


def resolve_kind(kind: str) -> str:
    """``kind`` with ``"auto"`` resolved by :func:`default_kind`; an unknown kind is a ValueError."""
    if kind not in ("mujoco", "mjx", "auto"):
        raise ValueError(f"backend kind must be 'mujoco', 'mjx' or 'auto', got {kind!r}")
    return default_kind() if kind == "auto" else kind


def make_backend(kind: str, task, condition: str = "nominal", **kwargs):
    """Backend for a Task (compiled with ``task.build_spec(condition)``) or a ready ``Scene``.

    Args:
      kind: ``"mujoco"``, ``"mjx"`` or ``"auto"``.
      kwargs: backend options (mujoco: ``n_threads``, ``max_qvel``, ``parallel`` = "thread" | "process" | "rollout"; mjx: ``max_qvel``, ``device``,
        ``compiler_options``, ``level_barriers``, ``mesh`` to shard the world batch over devices, see
        ``cmpjax.sim.sharding``).
    """
    from cmpjax.sim.backends.common import Scene, scene_from_task
    scene = task if isinstance(task, Scene) else scene_from_task(task, condition)
    kind = resolve_kind(kind)
    if kind == "mujoco":
        from cmpjax.sim.backends.mujoco import MujocoBackend
        return MujocoBackend(scene, **kwargs)
    if kind == "mjx":
        from cmpjax.sim.backends.mjx import MjxBackend
        return MjxBackend(scene, **kwargs)
