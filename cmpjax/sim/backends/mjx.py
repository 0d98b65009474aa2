"""The ``mjx`` backend: ``jit(vmap(mjx.step))`` over a batch of worlds (GPU, differentiable).

Same API and the same observation timing as the ``mujoco`` backend (``substeps`` x ``mjx.step``,
then ``mjx.forward`` at the new state; raw arrays -> ``common.build_obs``). The nominal
``mjx.Model`` is closed over (the argument form is ~50x slower batched on CPU); per-world model
fields (``PhysicsParams.model``) that differ between worlds ride in the worlds pytree and are
``replace``d into the model inside the vmap. A world with non-finite state or command, or
``|qvel| > max_qvel``, is frozen (``where`` back to its previous data) and flagged.

With ``mesh`` (``cmpjax.sim.sharding.world_mesh()``), ``reset`` and ``step_control`` place the
world batch on the mesh (``NamedSharding`` on the world axis): the same jitted rollout then runs on
1..N devices, each stepping its share of the worlds.
"""
from __future__ import annotations

import contextlib
import copy
import functools
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import scan as mjx_scan

from cmpjax.sim.backends.common import Scene, build_obs
from cmpjax.sim.backends.mujoco_obs import normal_force_rows
from cmpjax.sim.sharding import constrain_worlds
from cmpjax.sim.types import REASON_DIVERGED, REASON_NAN, REASON_OK, PhysicsParams, SimObs, WorldStatus


# Why deep trees are slow on MJX: MJX builds each kinematic-tree level's pose from its parent's,
# one ``vmap`` per level (``mujoco.mjx._src.scan``). XLA's fusion inlines the levels into each other
# and re-evaluates the shared parent values once per use, so compile and run time grow exponentially
# with tree depth. Two remedies (measurements: docs/notes/mjx_deep_trees.md):
#  - level barriers (``level_barriers``): an ``optimization_barrier`` on each level's output, so
#    XLA fuses within a level but not across levels; the backend's default for trees of
#    DEEP_TREE_DEPTH or more;
#  - DEEP_TREE_OPTIONS, XLA's fusion passes off everywhere ("fusion" on CPU, "priority-fusion" on
#    GPU); pass as ``compiler_options``. With the barriers it is slower at XLA's defaults but
#    fastest at XLA optimisation level 0, which the test suite compiles at.
DEEP_TREE_OPTIONS = {"xla_disable_hlo_passes": "fusion,priority-fusion,multi_output_fusion"}
# From this depth on, ``level_barriers="auto"`` turns the barriers on; shallow trees (the tool
# BoxFlip scene) keep XLA's defaults. On GPU the barriers are on by the same mechanism.
DEEP_TREE_DEPTH = 7

_barrier_state = threading.local()
_nvmap_without_barrier = None


def _nvmap_with_level_barrier(f, *args):
    """``scan._nvmap`` (one tree level's vmap) with its output behind an optimization barrier while
    ``tree_level_barriers()`` is active in this thread."""
    y = _nvmap_without_barrier(f, *args)
    if y is not None and getattr(_barrier_state, "depth", 0):
        y = jax.lax.optimization_barrier(y)
    return y


@contextlib.contextmanager
def tree_level_barriers(enabled: bool = True):
    """While tracing inside this context, every MJX tree-level (and flat-scan group) result passes
    through ``jax.lax.optimization_barrier``: values are unchanged, gradients too, but XLA cannot
    fuse one level into the next (see DEEP_TREE_DEPTH). Thread-local; nests.

    Raises RuntimeError if this MJX has no ``scan._nvmap`` (the per-level vmap it wraps)."""
    global _nvmap_without_barrier
    if not enabled:
        yield
        return
    if _nvmap_without_barrier is None:
        if not callable(getattr(mjx_scan, "_nvmap", None)):
            raise RuntimeError(f"tree_level_barriers: mujoco.mjx {mujoco.__version__} has no scan._nvmap to wrap; "
                               "pass level_barriers=False (or compiler_options=DEEP_TREE_OPTIONS)")
        _nvmap_without_barrier = mjx_scan._nvmap
        mjx_scan._nvmap = _nvmap_with_level_barrier
    _barrier_state.depth = getattr(_barrier_state, "depth", 0) + 1
    try:
        yield
    finally:
        _barrier_state.depth -= 1


def tree_depth(model: mujoco.MjModel) -> int:
    """Depth of the body tree (world = 0; a body's depth is its parent's + 1)."""
    depth = [0] * model.nbody
    for b in range(1, model.nbody):
        depth[b] = depth[int(model.body_parentid[b])] + 1
    return max(depth)


def auto_level_barriers(model: mujoco.MjModel) -> bool:
    """``level_barriers="auto"``: on for trees at least ``DEEP_TREE_DEPTH`` deep (FR3: 9)."""
    return tree_depth(model) >= DEEP_TREE_DEPTH


def _jit(fn, compiler_options: dict | None, barriers: bool = False):
    """``jax.jit(fn, compiler_options=...)`` for top-level calls, traced under
    ``tree_level_barriers(barriers)``. Called on traced arguments (inside an outer ``jit``, where JAX
    refuses nested compiler options), the plain ``jax.jit(fn)``: the outer jit's options then apply
    (``sim.rollout`` passes the backend's); the barriers go with ``fn`` either way."""
    if barriers:
        inner = fn

        @functools.wraps(inner)
        def fn(*args):
            with tree_level_barriers():
                return inner(*args)

    top = jax.jit(fn, compiler_options=compiler_options)
    if not compiler_options:
        return top
    nested = jax.jit(fn)

    @functools.wraps(fn)
    def call(*args):
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args))
        return (nested if traced else top)(*args)

    return call


@struct.dataclass
class JaxWorlds:
    """Batch of MJX worlds (a pytree): ``data`` batched ``mjx.Data``; ``varying`` per-world model
    fields (B, ...); ``failed`` (B,) bool; ``reason`` (B,) int32."""

    data: mjx.Data
    varying: dict
    failed: jnp.ndarray
    reason: jnp.ndarray

    @property
    def n_worlds(self) -> int:
        return self.failed.shape[0]


class MjxBackend:
    """MJX batch backend. All methods are pure and jit-able (``reset`` included).

    Args:
      scene: backends.common.Scene.  max_qvel: divergence bound on ``|qvel|``.
      device: JAX device for the model (default: the default device).
      compiler_options: XLA options for ``jax.jit`` of reset/step/observe and of a scanned
        ``sim.rollout`` on this backend, e.g. ``{"xla_backend_optimization_level": 0}`` cuts CPU
        compile time ~30% (tests), ``DEEP_TREE_OPTIONS`` switches fusion off; ``None``: XLA's defaults.
      level_barriers: trace MJX under ``tree_level_barriers()`` (no fusion across tree levels);
        ``"auto"`` (default): ``auto_level_barriers`` (on for deep trees such as the FR3's).
      mesh: optional ``jax.sharding.Mesh`` with the axis ``"worlds"``: the world batch (which must
        divide over its devices) is sharded over it; the model is replicated.
    """

    name = "mjx"
    is_jax = True

    def __init__(self, scene: Scene, max_qvel: float = 1e3, device=None,
                 compiler_options: dict | None = None, level_barriers: bool | str = "auto", mesh=None):
        self.scene = scene
        self.model = scene.model
        self.index = scene.index
        self.substeps = scene.substeps
        self.max_qvel = float(max_qvel)
        self.device = device or jax.devices()[0]
        self.mesh = mesh
        if compiler_options is not None and not isinstance(compiler_options, dict):
            raise ValueError(f"compiler_options must be a dict of XLA options or None, got {compiler_options!r}")
        if level_barriers == "auto":
            level_barriers = auto_level_barriers(self.model)
        elif not isinstance(level_barriers, bool):
            raise ValueError(f"level_barriers must be True, False or 'auto', got {level_barriers!r}")
        self.compiler_options = compiler_options
        self.level_barriers = level_barriers
        self.mx = mjx.put_model(self.model, device=self.device)
        self._elliptic = bool(self.model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC)
        if self._elliptic and mjx.make_data(self.mx)._impl.ncon == 0:
            # No contact can ever form, so the cone type changes nothing; MJX 3.17's elliptic
            # solver fails to trace without contacts on JAX >= 0.10 (it indexes with an empty list).
            pyramidal = copy.deepcopy(self.model)
            pyramidal.opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
            self.mx = mjx.put_model(pyramidal, device=self.device)
        self.reset = _jit(self._reset, compiler_options, level_barriers)
        self.step_control = _jit(self._step_control, compiler_options, level_barriers)
        self.observe = _jit(self._observe, compiler_options, level_barriers)

    def _m(self, varying):
        return self.mx.replace(**varying) if varying else self.mx

    # ------------------------------------------------------------------------------------------
    def _reset(self, physics: PhysicsParams) -> JaxWorlds:
        m = self.model
        B = physics.qpos0.shape[0]
        if physics.qpos0.shape[1:] != (m.nq,) or physics.qvel0.shape != (B, m.nv):
            raise ValueError(f"physics.qpos0/qvel0 must be (B, {m.nq}) / (B, {m.nv}), got "
                             f"{physics.qpos0.shape} / {physics.qvel0.shape}")
        varying = {}
        mx = self.mx
        for name, val in physics.model.items():
            if not hasattr(m, name):
                raise ValueError(f"physics.model field {name!r} is not an MjModel field")
            shape = np.shape(getattr(m, name))
            if tuple(val.shape) != (B,) + shape:
                raise ValueError(f"physics.model[{name!r}] must have shape {(B,) + shape}, got {val.shape}")
            varying[name] = jnp.asarray(val, getattr(mx, name).dtype)

        def one(q, v, var):
            mm = self._m(var)
            d = mjx.make_data(mm).replace(qpos=q, qvel=v)
            return mjx.forward(mm, d)

        f = jnp.result_type(float)
        q0, v0 = jnp.asarray(physics.qpos0, f), jnp.asarray(physics.qvel0, f)
        data = jax.vmap(one)(q0, v0, varying)
        bad = ~(jnp.all(jnp.isfinite(q0), 1) & jnp.all(jnp.isfinite(v0), 1))
        worlds = JaxWorlds(data=data, varying=varying, failed=bad,
                           reason=jnp.where(bad, REASON_NAN, REASON_OK).astype(jnp.int32))
        return constrain_worlds(worlds, self.mesh, B)

    def _step_control(self, worlds: JaxWorlds, ctrl, joint_torque=None) -> JaxWorlds:
        m, idx = self.model, self.index
        B = worlds.n_worlds
        d0 = worlds.data
        f = d0.qpos.dtype
        full = jnp.zeros((B, m.nu), f).at[:, idx.arm_act].set(jnp.asarray(ctrl, f))
        qfrc = jnp.zeros((B, m.nv), f)
        if joint_torque is not None:
            qfrc = qfrc.at[:, idx.joint_dadr].set(jnp.asarray(joint_torque, f))

        def one(d, var, u, fr):
            mm = self._m(var)
            d = d.replace(ctrl=u, qfrc_applied=fr)
            d = jax.lax.fori_loop(0, self.substeps, lambda _, dd: mjx.step(mm, dd), d)
            return mjx.forward(mm, d)

        d1 = jax.vmap(one)(d0, worlds.varying, full, qfrc)
        bad_in = ~(jnp.all(jnp.isfinite(full), 1) & jnp.all(jnp.isfinite(qfrc), 1))
        finite = jnp.all(jnp.isfinite(d1.qpos), 1) & jnp.all(jnp.isfinite(d1.qvel), 1)
        vmax = jnp.max(jnp.abs(jnp.where(jnp.isfinite(d1.qvel), d1.qvel, 0.0)), axis=1) if m.nv else jnp.zeros(B)
        new_fail = ~worlds.failed & (bad_in | ~finite | (vmax >= self.max_qvel))
        code = jnp.where(bad_in | ~finite, REASON_NAN, REASON_DIVERGED).astype(jnp.int32)
        failed = worlds.failed | new_fail
        keep_old = lambda a, b: jnp.where(failed.reshape((B,) + (1,) * (a.ndim - 1)), a, b)
        data = jax.tree_util.tree_map(keep_old, d0, d1)
        out = worlds.replace(data=data, failed=failed, reason=jnp.where(new_fail, code, worlds.reason))
        return constrain_worlds(out, self.mesh, B)

    def _raw(self, d: mjx.Data, var: dict) -> dict:
        """Raw arrays of ONE world (see backends.common)."""
        idx, m = self.index, self.model
        mm = self._m(var)
        sites = idx.tcp_sites

        def jac(site):
            jacp, jacr = mjx.jac(mm, d, d.site_xpos[site], int(m.site_bodyid[site]))
            return jnp.concatenate([jacp.T, jacr.T], 0)

        raw = dict(time=d.time, qpos=d.qpos, qvel=d.qvel, jac=jnp.stack([jac(int(s)) for s in sites]),
                   M=mjx.full_m(mm, d), qfrc_bias=d.qfrc_bias, qfrc_gravcomp=d.qfrc_gravcomp,
                   qfrc_smooth=d.qfrc_smooth, qfrc_constraint=d.qfrc_constraint, qfrc_passive=d.qfrc_passive,
                   qfrc_actuator=d.qfrc_actuator, tcp_pos=d.site_xpos[sites],
                   tcp_mat=d.site_xmat[sites].reshape(len(sites), 9), xpos=d.xpos[idx.body_ids], xquat=d.xquat[idx.body_ids],
                   cvel=d.cvel[idx.body_ids], com_root=d.subtree_com[idx.body_root])
        raw["contact_force"] = self._pair_forces(d)
        return raw

    def _pair_forces(self, d: mjx.Data) -> jnp.ndarray:
        idx, m = self.index, self.model
        f = d.qpos.dtype
        c = d._impl.contact
        if idx.npair == 0 or c.dist.shape[0] == 0:
            return jnp.zeros((idx.npair,), f)
        efc_force = d._impl.efc_force
        dim = np.asarray(c.dim)
        rows = normal_force_rows(self._elliptic, dim)
        adr = jnp.asarray(c.efc_address)
        k = np.arange(int(rows.max()))
        take = jnp.clip(adr[:, None] + k[None, :], 0, max(efc_force.shape[0] - 1, 0))
        fn = jnp.sum(jnp.where(k[None, :] < rows[:, None], efc_force[take], 0.0), axis=1)
        active = (adr >= 0) & (c.dist < c.includemargin)
        fn = jnp.where(active, fn, 0.0)
        g1, g2 = jnp.asarray(c.geom1), jnp.asarray(c.geom2)
        W = jnp.asarray(idx.pair_weight, f)[g1 * m.ngeom + g2]
        return fn @ W

    def _observe(self, worlds: JaxWorlds) -> SimObs:
        build = functools.partial(build_obs, idx=self.index)
        return jax.vmap(lambda d, var: build(self._raw(d, var)))(worlds.data, worlds.varying)

    def status(self, worlds: JaxWorlds) -> WorldStatus:
        return WorldStatus(failed=worlds.failed, reason=worlds.reason)

    def qpos(self, worlds: JaxWorlds) -> jnp.ndarray:
        """(B, nq) generalized positions of the whole scene (to render the worlds)."""
        return worlds.data.qpos

    def close(self):
        pass
