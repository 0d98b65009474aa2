"""Closed-loop episodes of the CRP hand tasks: a batch of worlds, one controller, a log per tick.

``run(scene, worlds, controller, ...)`` builds one :class:`cmpjax.sim.hand_sim.HandBatch` over the
worlds' models, and every 30 Hz tick: reads the sensors, turns the actuator torques of the 16 hand
joints into reported motor currents (``current_model.sensed_current``, CRP eqs. 19-24), asks the
controller for the next position references and steps the physics. The water poured into the
bottle (``Worlds.pour``) sets the object's mass before each tick.

A controller has ``init(B) -> state`` and ``step(state, t, obs, current) -> (state, ctrl (B, n))``;
the teleoperator (``crp.teleop``) and the policies (``crp.methods``) are such controllers. A
command that is not finite is replaced by the last finite one (the hand holds where it was told
to be) and the world is marked ``bad_command``; the rest of the batch goes on.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from cmpjax.methods.crp import current_model as cm
from cmpjax.sim import hand_sim
from cmpjax.sim.tasks import hand_grasp as hg
from cmpjax.sim.tasks.hand_objects import get_object


@dataclasses.dataclass
class Worlds:
    """What differs between the worlds of one batch (numpy, ``(B,)`` each).

    Attributes:
      objects: object name per world.  condition: the scene condition (one per batch).
      pour_start, pour_time: when the water starts and how long it takes [s] (``inf``: none).
      water: water poured in the end [kg].
    """
    objects: tuple[str, ...]
    condition: str
    pour_start: np.ndarray
    pour_time: np.ndarray
    water: np.ndarray

    @property
    def B(self) -> int:
        return len(self.objects)

    def mass(self, t: float) -> np.ndarray:
        """The object's mass at ``t`` [kg]: its own plus the water poured so far."""
        base = np.array([get_object(o).mass for o in self.objects])
        frac = np.clip((t - self.pour_start) / self.pour_time, 0.0, 1.0)
        return base + self.water * frac

    def crush_force(self, t: float) -> np.ndarray:
        """The force that crushes each world's object at ``t`` [N] (the bottle's rises as it fills)."""
        lo = self.object_attr("crush_force")
        full = np.array([get_object(o).crush_full or get_object(o).crush_force for o in self.objects])
        frac = np.clip((t - self.pour_start) / self.pour_time, 0.0, 1.0)
        return lo + (full - lo) * frac * (self.water > 0)

    def object_attr(self, name: str) -> np.ndarray:
        return np.array([getattr(get_object(o), name) for o in self.objects], float)


def sample_worlds(scene: hg.HandScene, condition: str, objects, rng: np.random.Generator,
                  pour_start=(4.0, 6.0), pour_time=(3.0, 5.0), water: float = 0.25) -> Worlds:
    """Worlds for ``objects`` (names, one per world); the bottle's pour drawn uniformly when the
    condition is ``rising_load``."""
    scene.check_condition(condition)
    B = len(objects)
    if condition == "rising_load":
        return Worlds(tuple(objects), condition, rng.uniform(*pour_start, B), rng.uniform(*pour_time, B), np.full(B, water))
    return Worlds(tuple(objects), condition, np.full(B, np.inf), np.ones(B), np.zeros(B))


@dataclasses.dataclass
class Log:
    """Per tick ``(B, T, ...)`` numpy arrays of one batch of episodes (``t (T,)``)."""
    t: np.ndarray
    q: np.ndarray           # (B, T, n) joint positions (arm, then hand)
    tau: np.ndarray         # (B, T, n) actuator torques
    current: np.ndarray     # (B, T, 16) reported hand motor currents
    ctrl: np.ndarray        # (B, T, n) position references sent after observing tick t
    pad_force: np.ndarray   # (B, T, 2)
    obj_z: np.ndarray       # (B, T) object height [m]
    palm_z: np.ndarray      # (B, T)
    mass: np.ndarray        # (B, T) object mass [kg]
    crush: np.ndarray       # (B, T) the force that would crush the object now [N]
    diverged: np.ndarray    # (B,)
    bad_command: np.ndarray  # (B,)

    def arrays(self, prefix: str = "") -> dict:
        return {prefix + f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@jax.jit
def _sense(current_params, sensor_params, key, i, tau, q, qd):
    """Tick ``i``'s reported currents; one compile for every run (the parameters are arguments)."""
    return cm.sensed_current(current_params, sensor_params, tau, q, qd, jax.random.fold_in(key, i))


def run(scene: hg.HandScene, worlds: Worlds, controller, key: jax.Array, *, current_params: cm.CurrentModelParams,
        sensor_params: cm.SensorParams, nthread: int | None = None, progress=None) -> Log:
    """Run one batch of episodes for ``scene.n_ticks`` ticks (module docstring)."""
    models = [hg.build_model(o, scene.mount) for o in worlds.objects]
    qpos0 = np.stack([scene.initial_qpos(m, worlds.condition) for m in models])
    batch = hand_sim.HandBatch(models, qpos0, scene.info.n, scene.physics_substeps, nthread=nthread)
    B, T, dt = worlds.B, scene.n_ticks, scene.control_dt
    rec = {k: [] for k in ("q", "tau", "current", "ctrl", "pad_force", "obj_z", "palm_z", "mass", "crush")}
    state = controller.init(B)
    last = np.tile(np.asarray(scene.info.q_home, float), (B, 1))
    bad = np.zeros(B, bool)
    try:
        obs = batch.observe()
        for i in range(T):
            t = i * dt
            mass = worlds.mass(t)
            batch.set_object_mass(mass)
            h = scene.info.hand
            cur = np.asarray(_sense(current_params, sensor_params, key, i, obs.tau[:, h], obs.q[:, h], obs.qd[:, h]))
            state, ctrl = controller.step(state, t, obs, cur)
            ctrl = np.asarray(ctrl, float)
            ok = np.isfinite(ctrl).all(axis=1)
            bad |= ~ok
            ctrl = np.where(ok[:, None], ctrl, last)
            last = ctrl
            for k, v in (("q", obs.q), ("tau", obs.tau), ("current", cur), ("ctrl", ctrl), ("pad_force", obs.pad_force),
                         ("obj_z", obs.obj_pos[:, 2]), ("palm_z", obs.palm_pos[:, 2]), ("mass", mass),
                         ("crush", worlds.crush_force(t))):
                rec[k].append(np.asarray(v, np.float32))
            obs = batch.step(ctrl)
            if progress is not None:
                progress(i + 1, T)
    finally:
        batch.close()
    return Log(t=np.arange(T) * dt, **{k: np.stack(v, axis=1) for k, v in rec.items()},
               diverged=batch.diverged.copy(), bad_command=bad)
