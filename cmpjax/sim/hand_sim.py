"""A batch of hand worlds stepped in C: ``mujoco.rollout`` runs every world's physics substeps of
one control tick on a persistent thread pool with the GIL released, one model per world (so worlds
may hold different objects and masses). Observations come from the sensors the scene declares.

``HandBatch.step(ctrl)`` holds the ``(B, n_act)`` position references for the tick's substeps and
returns the last substep's :class:`HandObs`. A world whose state turns non-finite or that MuJoCo
reset after an instability (a diverged simulation) is frozen at its last finite state and flagged in ``HandBatch.diverged``; the others go
on.
"""
from __future__ import annotations

import copy
import dataclasses
import os
from typing import Sequence

import mujoco
import mujoco.rollout
import numpy as np

from cmpjax.sim.tasks.hand_grasp import sensor_slices

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


@dataclasses.dataclass
class HandObs:
    """One tick's sensed state of ``B`` worlds (numpy).

    Attributes:
      q, qd: joint positions [rad, m] and velocities ``(B, n)`` (arm lift first, then the hand).
      tau: actuator torques (the PD output, CRP eq. 26) ``(B, n)`` [Nm, N].
      obj_pos, palm_pos: object and palm positions ``(B, 3)`` [m].
      pad_force: the two pads' spring forces ``(B, 2)`` [N] (privileged: only the teleoperator
        and the scores read it).
    """
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    obj_pos: np.ndarray
    palm_pos: np.ndarray
    pad_force: np.ndarray


class HandBatch:
    """``B`` worlds, one model each (``models``), from initial joint positions ``qpos0 (B, nq)``.

    Args:
      models: one ``MjModel`` per world, all of the same size.  qpos0: ``(B, nq)``.
      n_joints: actuated joints (the sensors' block size).  substeps: physics steps per tick.
      nthread: worker threads (default: every core).
    """

    def __init__(self, models: Sequence[mujoco.MjModel], qpos0: np.ndarray, n_joints: int, substeps: int,
                 nthread: int | None = None):
        self.models = [copy.copy(m) for m in models]      # private: masses change per world
        self.B = len(self.models)
        qpos0 = np.asarray(qpos0, np.float64)
        if qpos0.shape != (self.B, self.models[0].nq):
            raise ValueError(f"qpos0 must have shape ({self.B}, {self.models[0].nq}), got {qpos0.shape}")
        self.substeps = int(substeps)
        self.nthread = int(nthread or os.cpu_count() or 1)
        self.datas = [mujoco.MjData(self.models[0]) for _ in range(self.nthread)]
        self.pool = mujoco.rollout.Rollout(nthread=self.nthread) if self.nthread > 1 else None
        self.slices = sensor_slices(self.models[0], n_joints)
        self.n_joints = n_joints
        self._mass0 = np.array([m.body_mass[m.body("object").id] for m in self.models])
        self._inertia0 = np.stack([m.body_inertia[m.body("object").id].copy() for m in self.models])
        self._pad_k = np.stack([[m.jnt_stiffness[m.joint(p).id] for p in ("pad_pos", "pad_neg")] for m in self.models])
        d = mujoco.MjData(self.models[0])
        self.state = np.zeros((self.B, mujoco.mj_stateSize(self.models[0], _STATE)))
        self._sensordata = np.zeros((self.B, self.models[0].nsensordata))
        for i, m in enumerate(self.models):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos0[i]
            mujoco.mj_forward(m, d)
            mujoco.mj_getState(m, d, self.state[i], _STATE)
            self._sensordata[i] = d.sensordata
        self.diverged = np.zeros(self.B, bool)

    def observe(self) -> HandObs:
        s, sd = self.slices, self._sensordata
        return HandObs(q=sd[:, s["q"]].copy(), qd=sd[:, s["qd"]].copy(), tau=sd[:, s["tau"]].copy(),
                       obj_pos=sd[:, s["obj_pos"]].copy(), palm_pos=sd[:, s["palm_pos"]].copy(),
                       pad_force=self._pad_k * sd[:, s["pad"]])

    def set_object_mass(self, mass: np.ndarray) -> None:
        """Set each world's object mass ``(B,)`` [kg] (inertia scaled with it), from the next tick."""
        mass = np.broadcast_to(np.asarray(mass, float), (self.B,))
        if not np.all(mass > 0):
            raise ValueError(f"object masses must be > 0, got min {mass.min()}")
        for i, m in enumerate(self.models):
            b = m.body("object").id
            m.body_mass[b] = mass[i]
            m.body_inertia[b] = self._inertia0[i] * (mass[i] / self._mass0[i])

    def object_mass(self) -> np.ndarray:
        return np.array([m.body_mass[m.body("object").id] for m in self.models])

    def step(self, ctrl: np.ndarray) -> HandObs:
        """Hold ``ctrl (B, n_act)`` for one tick's substeps; the new observation."""
        ctrl = np.asarray(ctrl, np.float64)
        if ctrl.shape != (self.B, self.models[0].nu):
            raise ValueError(f"ctrl must have shape ({self.B}, {self.models[0].nu}), got {ctrl.shape}")
        ctrl = np.where(np.isfinite(ctrl), ctrl, 0.0)
        control = np.repeat(ctrl[:, None, :], self.substeps, axis=1)
        if self.pool is not None:
            state, sens = self.pool.rollout(self.models, self.datas, self.state, control, nstep=self.substeps)
        else:
            state, sens = mujoco.rollout.rollout(self.models, self.datas[0], self.state, control, nstep=self.substeps)
        last, sd = state[:, -1], sens[:, -1]
        t_next = self.state[:, 0] + self.substeps * self.models[0].opt.timestep
        # MuJoCo resets a world whose accelerations blow up (its time restarts at 0): diverged too
        ok = np.isfinite(last).all(1) & np.isfinite(sd).all(1) & (np.abs(last[:, 0] - t_next) < 1e-6) & ~self.diverged
        self.diverged |= ~ok
        self.state[ok] = last[ok]
        self._sensordata[ok] = sd[ok]
        return self.observe()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None
