"""The ``mujoco`` backend: a batch of C-engine worlds stepped on CPU threads or worker processes.

Memory: an ``MjData`` of a small scene holds a ~14 MB arena, so worlds are NOT one MjData each.
The batch lives in one buffer of ``(B, ...)`` arrays (state, raw observation, commands, health;
see ``mujoco_worlds``) and each of ``n_threads`` workers owns one ``(MjModel, MjData)`` pair into
which it swaps a world's state (``time, qpos, qvel, act, qacc_warmstart``, plus its per-world
model fields), steps it ``substeps`` times, runs ``mj_forward`` at the new state and copies the raw
observation out. This is bit-for-bit the same as keeping one MjData per world.

Parallelism (``parallel=``):
  ``"thread"``: a thread pool in this process. Simple, but the per-world loop is Python and holds
      the GIL between MuJoCo calls, so it stops scaling at a few threads.
  ``"process"``: ``n_threads`` worker processes, each stepping a fixed slice of the batch
      in a memory-mapped buffer shared with this process (no copies; one pipe message per worker
      per tick). Scales with cores; the workers start without JAX. Only the worlds of the latest
      ``reset`` can be stepped.
  ``"rollout"``: ``mujoco.rollout`` on a persistent pool of ``n_threads`` C threads (GIL released)
      steps every live world's ``substeps`` of the tick in one call (one MjModel per world when
      per-world model fields differ), then ``n_threads`` Python threads, each on its share of the
      worlds, run ``mj_forward`` at each world's new state (GIL released) and copy its
      observation out (``mujoco_worlds.observe_worlds``). Not bit-for-bit
      the other modes: ``mujoco.rollout`` returns no end-of-tick warm start, so each world's
      solver is warm-started with the solved ``qacc`` of the observation pass instead (results
      agree to solver tolerance). A world that MuJoCo reset mid-tick (its time did not advance)
      is flagged as in the other modes. Needs a scene without actuator history or plugin state.

``start_step`` steps a slice of the batch in the background (the worker processes answer a pipe;
the other modes run on one helper thread) while the caller computes, e.g. the other half's
controls: ``sim.rollout``'s pipelined loop. Each world's step is the same as ``step_control``'s.

Health: a world whose step made MuJoCo reset it (bad qpos/qvel/qacc: non-finite or > 1e10),
whose velocity exceeds ``max_qvel`` or whose command is non-finite is marked failed with a reason
and frozen (state and observation keep their last good values); the others go on.

Observations: the backend steps ``Scene.sensed_model``, the scene with one contact sensor per
tracked contact pair (same physics), and each world's copy-out after ``mj_forward`` is a few
memory copies of its MjData into a span row; the raw observation of a whole slice is then gathered
from the rows in numpy (``mujoco_obs``).

Per-world model fields (``PhysicsParams.model``) are written as-is into the worker's model before
the world's step; derived constants (``body_invweight0``, ``body_subtreemass``...) are not
recomputed -- exactly as the ``mjx`` backend does, so both agree.
"""
from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import functools
import multiprocessing.connection
import os
import pickle
import shutil
import socket
import subprocess
import sys
import tempfile
import weakref

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np

import cmpjax
from cmpjax.sim.backends import mujoco_obs as mo, mujoco_worlds as mw
from cmpjax.sim.backends.common import Scene, build_obs
from cmpjax.sim.types import REASON_DIVERGED, REASON_NAN, PhysicsParams, SimObs, WorldStatus

PARALLEL = ("thread", "process", "rollout")
_ROLLOUT_CONTROL = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED
_FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS
_WORKER_ENTRY = ("import sys; from cmpjax.sim.backends.mujoco_worlds import worker_main; "
                 "worker_main(int(sys.argv[1]))")


@dataclasses.dataclass(eq=False)
class CPUWorlds:
    """Mutable batch of B C-engine worlds (numpy views into one buffer). ``step_control`` updates
    it in place."""

    views: dict          # mujoco_worlds.buffer_views: flat, span, act, qacc_warmstart, ctrl, qfrc, failed, reason, varying/*
    raw: dict            # raw observation buffers: views into ``views["flat"]``
    layout: tuple        # ((name, column offset, shape), ...) of the raw buffers in ``flat``
    generation: int      # which reset of its backend made it
    models: list | None = None   # parallel="rollout": one MjModel per world (None: the backend's own)

    @property
    def flat(self) -> np.ndarray:
        return self.views["flat"]

    @property
    def failed(self) -> np.ndarray:
        return self.views["failed"]

    @property
    def reason(self) -> np.ndarray:
        return self.views["reason"]

    @property
    def n_worlds(self) -> int:
        return self.failed.shape[0]


THREADS_ENV = "CMPJAX_MUJOCO_THREADS"    # default worker count where a caller gives none


class MujocoBackend:
    """C MuJoCo batch backend. See the module docstring.

    Args:
      scene: backends.common.Scene.
      n_threads: workers, threads or processes (default: ``$CMPJAX_MUJOCO_THREADS``, else the CPU count).
      max_qvel: divergence bound on ``|qvel|`` [m/s, rad/s].
      parallel: ``"thread"`` (default), ``"process"`` or ``"rollout"``.
    """

    name = "mujoco"
    is_jax = False
    compiler_options = None   # the rollout's jitted parts use XLA's defaults

    def __init__(self, scene: Scene, n_threads: int | None = None, max_qvel: float = 1e3,
                 parallel: str = "thread"):
        if parallel not in PARALLEL:
            raise ValueError(f"parallel must be one of {PARALLEL}, got {parallel!r}")
        if scene.sensed_model is None:
            raise ValueError("the mujoco backend needs Scene.sensed_model (the model with its contact-pair "
                             "sensors): build the Scene with backends.common.scene_from_task")
        self.scene = scene
        self.model = scene.sensed_model
        self.index = scene.index
        self.substeps = scene.substeps
        self.max_qvel = float(max_qvel)
        self.n_threads = max(1, int(n_threads or os.environ.get(THREADS_ENV) or os.cpu_count() or 1))
        self.parallel = parallel if (self.n_threads > 1 or parallel == "rollout") else "thread"
        idx = self.index
        plan = mo.obs_plan(self.model, idx.tcp_sites, idx.body_ids, idx.body_root, idx.npair)
        self._loop = mw.LoopIndex(plan=plan, pair_weight=idx.pair_weight,
                                  elliptic=self.model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC,
                                  max_qvel=self.max_qvel)
        self._layout, self._width = mw.raw_layout(mw.raw_shapes(self.model, len(idx.body_ids), idx.npair, idx.n_arms))
        self._touched: tuple = ()      # model fields overridden at the last reset (restored next)
        self._generation = 0
        self._pool = self._md = self._procs = self._roll = self._pending = None
        # start_step's one background thread (the worker processes need none: they answer a pipe)
        self._async = concurrent.futures.ThreadPoolExecutor(1) if self.parallel != "process" else None
        if self.parallel == "rollout":
            m = self.model
            if mujoco.mj_stateSize(m, _FULLPHYSICS) != 1 + m.nq + m.nv + m.na:
                raise ValueError("parallel='rollout' needs a scene without actuator history or plugin state")
            self._rmodel = copy.deepcopy(m)     # uniform overrides go here; per-world copies of it
            self._rdatas = [mujoco.MjData(m) for _ in range(self.n_threads)]   # also the observation pass's
            self._roll = mujoco.rollout.Rollout(nthread=self.n_threads if self.n_threads > 1 else 0)
            if self.n_threads > 1:
                self._pool = concurrent.futures.ThreadPoolExecutor(self.n_threads)
        elif self.parallel == "process":
            self._procs = _WorkerProcesses(self.model, self._loop, self.n_threads)
        else:
            models = [copy.deepcopy(self.model) for _ in range(self.n_threads)]
            self._md = [(mm, mujoco.MjData(mm)) for mm in models]
            if self.n_threads > 1:
                self._pool = concurrent.futures.ThreadPoolExecutor(self.n_threads)
        self._build_obs = jax.jit(functools.partial(_unpack_obs, idx=self.index), static_argnums=1)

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
        uniform, varying = {}, {}
        for name, val in physics.model.items():
            if not hasattr(m, name):
                raise ValueError(f"physics.model field {name!r} is not an MjModel field")
            val = np.asarray(val, np.float64)
            shape = np.shape(getattr(m, name))
            if val.shape != (B,) + shape:
                raise ValueError(f"physics.model[{name!r}] must have shape {(B,) + shape}, got {val.shape}")
            if np.all(val == val[:1]):
                uniform[name] = val[0]
            else:
                varying[name] = val
        restore, self._touched = self._touched, tuple(physics.model)
        layout = self._layout
        spec = mw.buffer_spec(m, self._width, self._loop.plan.width, varying)
        self._generation += 1
        models = None
        if self._procs is not None:
            views = self._procs.attach(B, spec, layout, restore, uniform)
        elif self._roll is not None:
            mw.set_model_fields(self._rmodel, m, restore, uniform)
            if varying:
                models = [copy.copy(self._rmodel) for _ in range(B)]
                for name, val in varying.items():
                    for i, mm in enumerate(models):
                        getattr(mm, name)[...] = val[i]
            views = mw.buffer_views(np.zeros(mw.buffer_bytes(B, spec), np.uint8), B, spec)
        else:
            for mm, _ in self._md:
                mw.set_model_fields(mm, m, restore, uniform)
            views = mw.buffer_views(np.zeros(mw.buffer_bytes(B, spec), np.uint8), B, spec)
        for name, val in varying.items():
            views["varying/" + name][...] = val
        worlds = CPUWorlds(views=views, raw=mw.raw_views(views["flat"], layout), layout=layout,
                           generation=self._generation, models=models)
        worlds.raw["qpos"][...], worlds.raw["qvel"][...] = qpos0, qvel0
        bad = ~(np.all(np.isfinite(qpos0), 1) & np.all(np.isfinite(qvel0), 1))
        worlds.failed[bad] = True
        worlds.reason[bad] = REASON_NAN
        self._run(worlds, nsteps=0)
        return worlds

    def step_control(self, worlds: CPUWorlds, ctrl, joint_torque=None) -> CPUWorlds:
        """Advance every live world one control tick (``substeps`` physics steps), in place.

        Args:
          ctrl: (B, A n) robot actuator commands (arm by arm) (torques/forces), held over the substeps.
          joint_torque: optional (B, njoint_tracked) torques on the tracked joints (``qfrc_applied``).
        """
        if self._pending is not None:
            raise RuntimeError("a step of this mujoco backend is still in flight: wait() for it first")
        self._write_commands(worlds, ctrl, joint_torque, 0, worlds.n_worlds)
        self._run(worlds, nsteps=self.substeps)
        return worlds

    def start_step(self, worlds: CPUWorlds, ctrl, joint_torque=None, rows: slice = slice(None)) -> "PendingStep":
        """Start :meth:`step_control` for the worlds ``rows`` (a slice of the batch; ``ctrl`` and
        ``joint_torque`` have one row per world in it) and return at once; ``.wait()`` on the answer
        blocks until those worlds are stepped (and raises what their step raised). The worker
        processes or threads step them while the caller computes something else, e.g. the other
        half of the batch's controls (``sim.rollout``'s pipelined loop). One step at a time: the
        next one starts after this one's ``wait``; other rows may be observed meanwhile."""
        if self._pending is not None:
            raise RuntimeError("a step of this mujoco backend is still in flight: wait() for it first")
        lo, hi, _ = rows.indices(worlds.n_worlds)
        self._write_commands(worlds, ctrl, joint_torque, lo, hi)
        if self._procs is not None:
            self._check_generation(worlds)
            self._procs.send_step(self.substeps, lo, hi)
            self._pending = PendingStep(self, self._procs.receive)
        else:
            future = self._async.submit(self._run, worlds, self.substeps, lo, hi)
            self._pending = PendingStep(self, future.result)
        return self._pending

    def observe(self, worlds: CPUWorlds, rows: slice = slice(None)) -> SimObs:
        """Batched SimObs (B, ...) of the worlds ``rows`` (default all) as JAX arrays (float32 unless
        x64): a copy of the packed raw buffer goes to the device as ONE array (one transfer per tick instead of one per field; a
        copy, because on CPU JAX may alias host memory that the next step overwrites), made in
        JAX's float type in the same pass (the rounding JAX's own conversion does, half the bytes
        without x64), and is unpacked by static slices inside the jitted ``build_obs``."""
        flat = np.array(worlds.flat[rows], dtype=jax.dtypes.canonicalize_dtype(np.float64))
        return self._build_obs(jax.device_put(flat), worlds.layout)

    def status(self, worlds: CPUWorlds, rows: slice = slice(None)) -> WorldStatus:
        """Health of the worlds ``rows`` (default all). Copies: JAX may read a host array after
        this returns, and the next step overwrites it."""
        return WorldStatus(failed=jnp.asarray(np.array(worlds.failed[rows])),
                           reason=jnp.asarray(np.array(worlds.reason[rows])))

    def qpos(self, worlds: CPUWorlds, rows: slice = slice(None)) -> jnp.ndarray:
        """(B, nq) generalized positions of the whole scene (to render the worlds) of the worlds
        ``rows`` (default all); a copy."""
        return jnp.asarray(np.array(worlds.raw["qpos"][rows]))

    def close(self):
        if self._pending is not None:
            self._pending.wait()
        if self._async is not None:
            self._async.shutdown()
            self._async = None
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self._procs is not None:
            self._procs.close()
            self._procs = None
        if self._roll is not None:
            self._roll.close()
            self._roll = None

    # -------------------------------------------------------------------------------------------
    def _write_commands(self, worlds: CPUWorlds, ctrl, joint_torque, lo: int, hi: int):
        """This tick's commands of worlds ``lo .. hi-1``; a world with a non-finite one fails (NaN)."""
        full, qfrc = worlds.views["ctrl"][lo:hi], worlds.views["qfrc"][lo:hi]
        full[:, self.index.arm_act] = np.asarray(ctrl, np.float64)
        if joint_torque is not None:
            qfrc[:, self.index.joint_dadr] = np.asarray(joint_torque, np.float64)
        else:
            qfrc[...] = 0.0
        failed, reason = worlds.failed[lo:hi], worlds.reason[lo:hi]
        bad = ~(np.all(np.isfinite(full), 1) & np.all(np.isfinite(qfrc), 1)) & ~failed
        failed[bad] = True
        reason[bad] = REASON_NAN

    def _check_generation(self, worlds: CPUWorlds):
        if worlds.generation != self._generation:
            raise ValueError("these worlds come from an earlier reset: a parallel='process' mujoco "
                             "backend steps only the worlds of its latest reset")

    def _run(self, worlds: CPUWorlds, nsteps: int, lo: int = 0, hi: int | None = None):
        """Step (``nsteps`` > 0) or just observe (0) the live worlds ``lo .. hi-1``, and wait."""
        hi = worlds.n_worlds if hi is None else hi
        if self._procs is not None:
            self._check_generation(worlds)
            self._procs.send_step(nsteps, lo, hi)
            self._procs.receive()
            return
        if self.parallel == "rollout":
            self._run_rollout(worlds, nsteps, lo, hi)
            return
        jobs = [(t, lo + a, lo + b) for t, (a, b) in enumerate(_bounds(hi - lo, self.n_threads)) if b > a]
        run = lambda job: mw.step_worlds(*self._md[job[0]], worlds.views, worlds.raw, job[1], job[2],
                                         nsteps, self._loop)
        if self._pool is None or len(jobs) == 1:
            for job in jobs:
                run(job)
        else:
            list(self._pool.map(run, jobs))

    def _run_rollout(self, worlds: CPUWorlds, nsteps: int, lo: int, hi: int):
        """``parallel="rollout"``: the live worlds' (of ``lo .. hi-1``) substeps in one
        ``mujoco.rollout`` call, health checks on the final states (vectorized), then the
        observation pass on the good ones."""
        if self._roll is None:
            raise RuntimeError("this mujoco backend is closed")
        views, raw = worlds.views, worlds.raw
        failed, reason = views["failed"], views["reason"]
        models = worlds.models if worlds.models is not None else self._rmodel
        live = lo + np.flatnonzero(~failed[lo:hi])
        if live.size == 0:
            return
        m = self.model
        nq, nv, dt = m.nq, m.nv, m.opt.timestep
        t0 = raw["time"][live]
        state0 = np.concatenate([t0[:, None], raw["qpos"][live], raw["qvel"][live], views["act"][live]], axis=1)
        if nsteps:
            control = np.concatenate([views["ctrl"][live], views["qfrc"][live]], axis=1)[:, None, :]
            mlist = [models] * live.size if isinstance(models, mujoco.MjModel) else [models[i] for i in live]
            state, _ = self._roll.rollout(mlist, self._rdatas, state0, control, control_spec=_ROLLOUT_CONTROL,
                                          nstep=nsteps, initial_warmstart=views["qacc_warmstart"][live])
            last = state[:, -1]
        else:
            last = state0            # reset: the same checks as ``step_worlds`` at the stored state
        qpos, qvel = last[:, 1:1 + nq], last[:, 1 + nq:1 + nq + nv]
        # MuJoCo resets a world whose qpos/qvel/qacc blow up (its time restarts at 0)
        reset = (np.abs(last[:, 0] - (t0 + nsteps * dt)) > 0.5 * dt) | ~np.all(np.isfinite(qpos), 1)
        vmax = np.abs(qvel).max(1) if nv else np.zeros(live.size)
        fast = ~reset & ~(vmax < self.max_qvel)
        failed[live[reset]], reason[live[reset]] = True, REASON_NAN
        failed[live[fast]] = True
        reason[live[fast]] = np.where(np.isfinite(vmax[fast]), REASON_DIVERGED, REASON_NAN)
        ok = ~(reset | fast)
        live, last = live[ok], last[ok]
        if nsteps:
            raw["time"][live] = last[:, 0]
            raw["qpos"][live] = last[:, 1:1 + nq]
            raw["qvel"][live] = last[:, 1 + nq:1 + nq + nv]
            views["act"][live] = last[:, 1 + nq + nv:]
        # The observation pass on the same threads: mj_forward releases the GIL, the copy-out is short.
        rows = mw.input_rows(views, raw, live, nsteps > 0)
        chunks = [c for c in np.array_split(np.arange(live.size), self.n_threads) if c.size]
        run = lambda c: mw.observe_worlds(models, self._rdatas[c], views, raw, live[chunks[c]], rows[chunks[c]],
                                          self._loop)
        if self._pool is None or len(chunks) < 2:
            for c in range(len(chunks)):
                run(c)
        else:
            list(self._pool.map(run, range(len(chunks))))


class PendingStep:
    """A step started by :meth:`MujocoBackend.start_step`; ``wait()`` blocks until it is done."""

    def __init__(self, backend: MujocoBackend, finish):
        self._backend, self._finish = backend, finish

    def wait(self):
        if self._finish is None:
            return
        finish, self._finish = self._finish, None
        try:
            finish()
        finally:
            self._backend._pending = None


def _bounds(B: int, n: int) -> list:
    """``n`` contiguous ``(lo, hi)`` slices of ``range(B)``, as even as possible."""
    b = np.linspace(0, B, n + 1).astype(int)
    return [(int(b[t]), int(b[t + 1])) for t in range(n)]


class _WorkerProcesses:
    """``n`` worker processes running ``mujoco_worlds.worker_main``; each batch buffer is a file
    (in /dev/shm when it has room) that the workers map and this process unlinks once they have.

    Each worker is a fresh interpreter that imports only ``mujoco_worlds`` (numpy + MuJoCo), with
    a socket pair as its pipe: unlike ``multiprocessing``'s spawn it does not re-import the user's
    ``__main__`` script (and JAX with it), so it starts in a fraction of a second.
    """

    def __init__(self, model: mujoco.MjModel, loop: mw.LoopIndex, n: int):
        blob = pickle.dumps(model)
        package_root = os.path.dirname(os.path.dirname(os.path.abspath(cmpjax.__file__)))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [package_root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        self._conns, self._procs = [], []
        try:
            for _ in range(n):
                ours, theirs = socket.socketpair()
                with theirs:          # the worker's end, closed here once it has been passed on
                    fd = theirs.fileno()
                    p = subprocess.Popen([sys.executable, "-c", _WORKER_ENTRY, str(fd)], pass_fds=(fd,),
                                         env=env, stdin=subprocess.DEVNULL)
                self._conns.append(multiprocessing.connection.Connection(ours.detach()))
                self._procs.append(p)
        finally:
            self._finalizer = weakref.finalize(self, _stop_workers, self._conns, self._procs)
        self._call([("init", blob, loop)] * n)

    def attach(self, B: int, spec: tuple, layout: tuple, restore: tuple, uniform: dict) -> dict:
        size = mw.buffer_bytes(B, spec)
        shm = "/dev/shm"
        folder = shm if os.path.isdir(shm) and shutil.disk_usage(shm).free > 4 * size else None
        fd, path = tempfile.mkstemp(prefix="cmpjax_worlds_", dir=folder)
        try:
            os.ftruncate(fd, size)
            buf = np.memmap(path, dtype=np.uint8, mode="r+", shape=(size,))
            views = mw.buffer_views(buf, B, spec)
            self._call([("attach", path, B, spec, layout, lo, hi, restore, uniform)
                        for lo, hi in _bounds(B, len(self._conns))])
        finally:
            os.close(fd)
            os.unlink(path)        # the mappings stay valid; nothing is left on disk
        return views

    def send_step(self, nsteps: int, lo: int, hi: int):
        """Every worker steps its share of worlds ``lo .. hi-1``; :meth:`receive` waits for them."""
        self._send([("step", nsteps, lo, hi)] * len(self._conns))

    def _call(self, msgs: list):
        self._send(msgs)
        self.receive()

    def _send(self, msgs: list):
        for k, (conn, msg) in enumerate(zip(self._conns, msgs)):
            try:
                conn.send(msg)
            except (BrokenPipeError, OSError) as e:
                raise RuntimeError(self._dead(k)) from e

    def receive(self):
        """Every worker's answer to the last message; raises the errors they report."""
        errors = []
        for k, conn in enumerate(self._conns):
            try:
                reply = conn.recv()
            except (EOFError, OSError) as e:
                raise RuntimeError(self._dead(k)) from e
            if reply[0] != "ok":
                errors.append(f"mujoco worker process {k}:\n{reply[1]}")
        if errors:
            raise RuntimeError("\n".join(errors))

    def _dead(self, k: int) -> str:
        p = self._procs[k]
        try:
            p.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
        return f"mujoco worker process {k} (pid {p.pid}) died, exit code {p.returncode}"

    def close(self):
        self._finalizer()


def _stop_workers(conns, procs):
    for conn in conns:
        try:
            conn.send(("close",))
        except (BrokenPipeError, OSError):
            pass
    for p in procs:
        try:
            p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    for conn in conns:
        conn.close()


def _unpack_obs(flat, layout, idx) -> SimObs:
    """``(B, F)`` packed raw buffer + static ``((name, offset, shape), ...)`` -> batched SimObs."""
    raw = mw.raw_views(flat, layout)
    frc = raw.pop("frc")
    raw.update({name: frc[:, k] for k, name in enumerate(mw.FRC)})
    return jax.vmap(functools.partial(build_obs, idx=idx))(raw)
