"""The ``mujoco`` backend: a batch of C-engine worlds stepped on CPU threads.

Memory: an ``MjData`` of a small scene holds a ~14 MB arena, so worlds are NOT one MjData each.
The batch lives in numpy arrays (state + raw observation buffers, leading axis B) and each of
``n_threads`` threads owns one ``(MjModel, MjData)`` pair into which it swaps a world's state
(``time, qpos, qvel, act, qacc_warmstart``, plus its per-world model fields), steps it
``substeps`` times, runs ``mj_forward`` at the new state and copies the raw observation out.
This is bit-for-bit the same as keeping one MjData per world (the warm start is carried).

Health: a world whose step made MuJoCo reset it (bad qpos/qvel/qacc: non-finite or > 1e10),
whose velocity exceeds ``max_qvel`` or whose command is non-finite is marked failed with a reason
and frozen (state and observation keep their last good values); the others go on.

Per-world model fields (``PhysicsParams.model``) are written as-is into the thread's model before
the world's step; derived constants (``body_invweight0``, ``body_subtreemass``...) are not
recomputed -- exactly as the ``mjx`` backend does, so both agree.
"""
from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cmpjax.sim.backends.common import Scene, build_obs, normal_force_rows
from cmpjax.sim.types import (REASON_DIVERGED, REASON_NAN, PhysicsParams, SimObs, WorldStatus)


_FRC = ("qfrc_bias", "qfrc_gravcomp", "qfrc_smooth", "qfrc_constraint", "qfrc_passive", "qfrc_actuator")


@dataclasses.dataclass(eq=False)
class CPUWorlds:
    """Mutable batch of B C-engine worlds (numpy). ``step_control`` updates it in place."""

    state: dict          # time (B,), qpos (B, nq), qvel (B, nv), act (B, na), qacc_warmstart (B, nv)
    raw: dict            # raw observation buffers (see backends.common): views into ``flat``
    flat: np.ndarray     # (B, F) every raw buffer side by side, sent to the device in one transfer
    layout: tuple        # ((name, column offset, shape), ...) of the raw buffers in ``flat``
    failed: np.ndarray   # (B,) bool
    reason: np.ndarray   # (B,) int32
    varying: dict        # per-world model fields that differ between worlds, (B, ...)

    @property
    def n_worlds(self) -> int:
        return self.failed.shape[0]


class MujocoBackend:
    """C MuJoCo batch backend. See the module docstring.

    Args:
      scene: backends.common.Scene.
      n_threads: worker threads (default: CPU count).
      max_qvel: divergence bound on ``|qvel|`` [m/s, rad/s].
    """

    name = "mujoco"
    is_jax = False

    def __init__(self, scene: Scene, n_threads: int | None = None, max_qvel: float = 1e3):
        self.scene = scene
        self.model = scene.model
        self.index = scene.index
        self.substeps = scene.substeps
        self.max_qvel = float(max_qvel)
        self.n_threads = max(1, int(n_threads or os.cpu_count() or 1))
        self._md = [self._new_pair() for _ in range(self.n_threads)]
        self._pool = concurrent.futures.ThreadPoolExecutor(self.n_threads) if self.n_threads > 1 else None
        self._elliptic = self.model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
        self._touched: tuple = ()      # model fields overridden at the last reset (restored next)
        self._build_obs = jax.jit(functools.partial(_unpack_obs, idx=self.index), static_argnums=1)

    def _new_pair(self):
        m = copy.deepcopy(self.model)
        return m, mujoco.MjData(m)

    # -------------------------------------------------------------------------------------------
    def reset(self, physics: PhysicsParams) -> CPUWorlds:
        """Worlds at ``physics.qpos0/qvel0`` (B leading axis) with their model fields; time 0."""
        m = self.model
        qpos0 = np.asarray(physics.qpos0, np.float64)
        qvel0 = np.asarray(physics.qvel0, np.float64)
        if qpos0.ndim != 2 or qpos0.shape[1] != m.nq or qvel0.shape != (qpos0.shape[0], m.nv):
            raise ValueError(f"physics.qpos0/qvel0 must be (B, {m.nq}) / (B, {m.nv}), got "
                             f"{qpos0.shape} / {qvel0.shape}")
        B = qpos0.shape[0]
        varying = {}
        for mm, _ in self._md:        # restore nominal values, then apply uniform overrides
            for name in self._touched:
                getattr(mm, name)[...] = getattr(m, name)
        touched = []
        for name, val in physics.model.items():
            if not hasattr(m, name):
                raise ValueError(f"physics.model field {name!r} is not an MjModel field")
            val = np.asarray(val, np.float64)
            shape = np.shape(getattr(m, name))
            if val.shape != (B,) + shape:
                raise ValueError(f"physics.model[{name!r}] must have shape {(B,) + shape}, got {val.shape}")
            touched.append(name)
            if np.all(val == val[:1]):
                for mm, _ in self._md:
                    getattr(mm, name)[...] = val[0]
            else:
                varying[name] = val
        self._touched = tuple(touched)
        nv, nbt = m.nv, len(self.index.body_ids)
        flat, raw, layout = _packed(B, dict(time=(), qpos=(m.nq,), qvel=(nv,), jac=(6, nv), M=(nv, nv),
                                    frc=(len(_FRC), nv), tcp_pos=(3,), tcp_mat=(9,), xpos=(nbt, 3),
                                    xquat=(nbt, 4), cvel=(nbt, 6), com_root=(nbt, 3),
                                    contact_force=(self.index.npair,)))
        raw["qpos"][...], raw["qvel"][...] = qpos0, qvel0
        state = dict(time=raw["time"], qpos=raw["qpos"], qvel=raw["qvel"], act=np.zeros((B, m.na)),
                     qacc_warmstart=np.zeros((B, nv)))
        worlds = CPUWorlds(state=state, raw=raw, flat=flat, layout=layout, failed=np.zeros(B, bool),
                           reason=np.zeros(B, np.int32), varying=varying)
        bad = ~(np.all(np.isfinite(qpos0), 1) & np.all(np.isfinite(qvel0), 1))
        worlds.failed[bad] = True
        worlds.reason[bad] = REASON_NAN
        self._run(worlds, None, None, nsteps=0)
        return worlds

    def step_control(self, worlds: CPUWorlds, ctrl, joint_torque=None) -> CPUWorlds:
        """Advance every live world one control tick (``substeps`` physics steps), in place.

        Args:
          ctrl: (B, n_robot) robot actuator commands (torques/forces), held over the substeps.
          joint_torque: optional (B, njoint_tracked) torques on the tracked joints (``qfrc_applied``).
        """
        B = worlds.n_worlds
        m = self.model
        ctrl = np.asarray(ctrl, np.float64)
        full = np.zeros((B, m.nu))
        full[:, self.index.arm_act] = ctrl
        qfrc = np.zeros((B, m.nv))
        if joint_torque is not None:
            qfrc[:, self.index.joint_dadr] = np.asarray(joint_torque, np.float64)
        bad = ~(np.all(np.isfinite(full), 1) & np.all(np.isfinite(qfrc), 1)) & ~worlds.failed
        worlds.failed[bad] = True
        worlds.reason[bad] = REASON_NAN
        self._run(worlds, full, qfrc, nsteps=self.substeps)
        return worlds

    def observe(self, worlds: CPUWorlds) -> SimObs:
        """Batched SimObs (B, ...) as JAX arrays (float32 unless x64): the packed raw buffer goes to
        the device as ONE array (one transfer per tick instead of one per field) and is unpacked
        by static slices inside the jitted ``build_obs``."""
        return self._build_obs(jax.device_put(worlds.flat), worlds.layout)

    def status(self, worlds: CPUWorlds) -> WorldStatus:
        return WorldStatus(failed=jnp.asarray(worlds.failed), reason=jnp.asarray(worlds.reason))

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    # -------------------------------------------------------------------------------------------
    def _run(self, worlds: CPUWorlds, ctrl, qfrc, nsteps: int):
        B = worlds.n_worlds
        T = self.n_threads
        bounds = np.linspace(0, B, T + 1).astype(int)
        jobs = [(t, bounds[t], bounds[t + 1]) for t in range(T) if bounds[t + 1] > bounds[t]]
        if self._pool is None or len(jobs) == 1:
            for job in jobs:
                self._run_chunk(worlds, ctrl, qfrc, nsteps, *job)
        else:
            list(self._pool.map(lambda j: self._run_chunk(worlds, ctrl, qfrc, nsteps, *j), jobs))

    def _run_chunk(self, worlds: CPUWorlds, ctrl, qfrc, nsteps, t, lo, hi):
        m, d = self._md[t]
        idx = self.index
        st, raw = worlds.state, worlds.raw
        s_time, s_qpos, s_qvel, s_act, s_warm = st["time"], st["qpos"], st["qvel"], st["act"], st["qacc_warmstart"]
        jac, M, frc = raw["jac"], raw["M"], raw["frc"]
        tcp_pos, tcp_mat = raw["tcp_pos"], raw["tcp_mat"]
        site = idx.tcp_site
        bids, roots = idx.body_ids, idx.body_root
        track = len(bids) > 0
        npair = idx.npair
        varying = list(worlds.varying.items())
        failed, reason = worlds.failed, worlds.reason
        dt = m.opt.timestep
        has_act = m.na > 0
        max_qvel = self.max_qvel
        for i in range(lo, hi):
            if failed[i]:
                continue
            for name, val in varying:
                getattr(m, name)[...] = val[i]
            d.time = s_time[i]
            d.qpos[:] = s_qpos[i]
            d.qvel[:] = s_qvel[i]
            d.qacc_warmstart[:] = s_warm[i]
            if has_act:
                d.act[:] = s_act[i]
            if nsteps:
                d.ctrl[:] = ctrl[i]
                d.qfrc_applied[:] = qfrc[i]
                for _ in range(nsteps):
                    mujoco.mj_step(m, d)
            else:
                d.ctrl[:] = 0.0
                d.qfrc_applied[:] = 0.0
            mujoco.mj_forward(m, d)
            vmax = np.abs(d.qvel).max() if m.nv else 0.0
            if abs(d.time - (s_time[i] + nsteps * dt)) > 0.5 * dt or not np.isfinite(d.qpos).all():
                failed[i], reason[i] = True, REASON_NAN
                continue
            if not vmax < max_qvel:
                failed[i], reason[i] = True, REASON_NAN if not np.isfinite(vmax) else REASON_DIVERGED
                continue
            s_time[i] = d.time
            s_qpos[i] = d.qpos
            s_qvel[i] = d.qvel
            s_warm[i] = d.qacc_warmstart
            if has_act:
                s_act[i] = d.act
            mujoco.mj_jacSite(m, d, jac[i, :3], jac[i, 3:], site)
            mujoco.mj_fullM(m, d, M[i])
            frc[i] = (d.qfrc_bias, d.qfrc_gravcomp, d.qfrc_smooth, d.qfrc_constraint, d.qfrc_passive,
                      d.qfrc_actuator)
            tcp_pos[i] = d.site_xpos[site]
            tcp_mat[i] = d.site_xmat[site]
            if track:
                raw["xpos"][i] = d.xpos[bids]
                raw["xquat"][i] = d.xquat[bids]
                raw["cvel"][i] = d.cvel[bids]
                raw["com_root"][i] = d.subtree_com[roots]
            if npair:
                raw["contact_force"][i] = self._pair_forces(m, d)

    def _pair_forces(self, m, d) -> np.ndarray:
        idx = self.index
        n = d.ncon
        if n == 0:
            return 0.0
        c = d.contact
        adr = c.efc_address
        keep = (adr >= 0) & (c.exclude == 0)
        if not keep.any():
            return 0.0
        adr, dim, geom = adr[keep], c.dim[keep], c.geom[keep]
        rows = normal_force_rows(self._elliptic, dim)
        if np.all(rows == 1):
            fn = d.efc_force[adr]
        else:
            fn = np.array([d.efc_force[a:a + r].sum() for a, r in zip(adr, rows)])
        w = idx.pair_weight[geom[:, 0] * m.ngeom + geom[:, 1]]
        return fn @ w


def _packed(B: int, shapes: dict) -> tuple[np.ndarray, dict, tuple]:
    """One zeroed float64 ``(B, F)`` buffer, a ``(B, *shape)`` view into it per name, and the
    static layout ``((name, column offset, shape), ...)``."""
    sizes = [int(np.prod(sh, dtype=int)) for sh in shapes.values()]
    flat = np.zeros((B, sum(sizes)))
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    views = {k: flat[:, o:o + n].reshape((B,) + sh) for (k, sh), o, n in zip(shapes.items(), offsets, sizes)}
    return flat, views, tuple((k, int(o), tuple(sh)) for (k, sh), o in zip(shapes.items(), offsets))


def _unpack_obs(flat, layout, idx) -> SimObs:
    """``(B, F)`` packed raw buffer + static ``((name, offset, shape), ...)`` -> batched SimObs."""
    B = flat.shape[0]
    raw = {}
    for name, off, shape in layout:
        n = int(np.prod(shape, dtype=int))
        raw[name] = flat[:, off:off + n].reshape((B,) + tuple(shape))
    frc = raw.pop("frc")
    raw.update({name: frc[:, k] for k, name in enumerate(_FRC)})
    return jax.vmap(functools.partial(build_obs, idx=idx))(raw)
