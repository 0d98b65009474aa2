"""The ``mujoco`` backend's batch buffers and its per-world step loop (numpy + C MuJoCo only).

A batch of B worlds lives in ONE byte buffer (private memory for the thread pool, a memory-mapped
file for the worker processes), cut into typed ``(B, ...)`` views by ``buffer_views``:

  flat (B, F) float64   every raw observation buffer side by side (see ``backends.common``), sent
                        to JAX as one array; ``raw_views`` cuts it into time, qpos, qvel, jac, M,
                        frc, tcp_pos, tcp_mat, xpos, xquat, cvel, com_root, contact_force
  span (B, S) float64   each world's copy of the MjData memory the observation reads (``mujoco_obs``)
  act (B, na), qacc_warmstart (B, nv)   the rest of each world's state
  ctrl (B, nu), qfrc (B, nv)            this tick's commands
  failed (B,) bool, reason (B,) int32   health
  varying/<field> (B, ...)              per-world model fields that differ between worlds

``step_worlds`` swaps world i's state into one ``(MjModel, MjData)`` pair, steps it, runs
``mj_forward`` at the new state and copies its span row out (``mujoco_obs.copy_world``), then fills
the raw observation of its whole slice from the span rows (``mujoco_obs.fill_raw``): the state is
bit-for-bit what one MjData per world gives (the warm start is carried). ``observe_worlds`` is the
same ``mj_forward`` + copy-out alone, for ``parallel="rollout"`` after ``mujoco.rollout`` stepped
the worlds. ``worker_main`` is the loop of one worker process (started by
``mujoco._WorkerProcesses``).
"""
from __future__ import annotations

import copy
import dataclasses
import multiprocessing.connection
import pickle
import signal
import traceback

import mujoco
import numpy as np

from cmpjax.sim.backends.mujoco_obs import FRC, ObsPlan, copy_world, fill_raw
from cmpjax.sim.reasons import REASON_DIVERGED, REASON_NAN


@dataclasses.dataclass(frozen=True, eq=False)
class LoopIndex:
    """Static scene facts the step loop needs (picklable, sent once to each worker process)."""

    plan: ObsPlan             # where the observation lies in a world's span row (``mujoco_obs``)
    pair_weight: np.ndarray   # (ngeom * ngeom, npair)
    elliptic: bool            # elliptic friction cones (one normal-force efc row per contact)
    max_qvel: float           # divergence bound on |qvel| [m/s, rad/s]


def raw_shapes(model: mujoco.MjModel, nbt: int, npair: int, n_arms: int = 1) -> dict:
    """Per-world shapes of the raw observation buffers, in their order in ``flat``."""
    nv, A = model.nv, n_arms
    return dict(time=(), qpos=(model.nq,), qvel=(nv,), jac=(A, 6, nv), M=(nv, nv), frc=(len(FRC), nv),
                tcp_pos=(A, 3), tcp_mat=(A, 9), xpos=(nbt, 3), xquat=(nbt, 4), cvel=(nbt, 6),
                com_root=(nbt, 3), contact_force=(npair,))


def raw_layout(shapes: dict) -> tuple:
    """Static ``((name, column offset, shape), ...)`` of the raw buffers in ``flat`` and its width F."""
    layout, off = [], 0
    for name, sh in shapes.items():
        layout.append((name, off, tuple(sh)))
        off += int(np.prod(sh, dtype=int))
    return tuple(layout), off


def buffer_spec(model: mujoco.MjModel, width: int, span: int, varying: dict) -> tuple:
    """``((name, dtype, per-world shape), ...)`` of one batch buffer (module docstring)."""
    spec = [("flat", "float64", (width,)), ("span", "float64", (span,)), ("act", "float64", (model.na,)),
            ("qacc_warmstart", "float64", (model.nv,)), ("ctrl", "float64", (model.nu,)),
            ("qfrc", "float64", (model.nv,)), ("failed", "bool", ()), ("reason", "int32", ())]
    spec += [("varying/" + k, "float64", tuple(np.shape(v)[1:])) for k, v in varying.items()]
    return tuple(spec)


def buffer_bytes(B: int, spec: tuple) -> int:
    return sum(_aligned(B * int(np.prod(sh, dtype=int)) * np.dtype(dt).itemsize) for _, dt, sh in spec)


def buffer_views(buf, B: int, spec: tuple) -> dict:
    """Typed ``(B, *shape)`` views into the byte buffer ``buf`` (numpy array or mmap)."""
    views, off = {}, 0
    for name, dt, sh in spec:
        n = B * int(np.prod(sh, dtype=int))
        views[name] = np.ndarray((B,) + tuple(sh), dtype=dt, buffer=buf, offset=off)
        off += _aligned(n * np.dtype(dt).itemsize)
    return views


def raw_views(flat: np.ndarray, layout: tuple) -> dict:
    """``(B, *shape)`` slices of ``flat`` per raw buffer name (numpy views, or JAX slices under jit)."""
    B = flat.shape[0]
    return {k: flat[:, o:o + int(np.prod(sh, dtype=int))].reshape((B,) + sh) for k, o, sh in layout}


def _aligned(n: int) -> int:
    return -(-n // 64) * 64


def set_model_fields(model: mujoco.MjModel, nominal: mujoco.MjModel, restore, uniform: dict):
    """Put ``restore`` fields back to ``nominal``'s values, then write the ``uniform`` overrides."""
    for name in restore:
        getattr(model, name)[...] = getattr(nominal, name)
    for name, val in uniform.items():
        getattr(model, name)[...] = val


_ST = mujoco.mjtState
# One world's state and commands as ``mj_setState`` reads them (components in ascending bit order):
# one C call per world instead of seven array copies.
_INPUT_FIELDS = tuple(sorted((("time", _ST.mjSTATE_TIME), ("qpos", _ST.mjSTATE_QPOS), ("qvel", _ST.mjSTATE_QVEL),
                              ("act", _ST.mjSTATE_ACT), ("qacc_warmstart", _ST.mjSTATE_WARMSTART),
                              ("ctrl", _ST.mjSTATE_CTRL), ("qfrc", _ST.mjSTATE_QFRC_APPLIED)), key=lambda f: int(f[1])))
STATE = _ST.mjSTATE_TIME | _ST.mjSTATE_QPOS | _ST.mjSTATE_QVEL | _ST.mjSTATE_ACT | _ST.mjSTATE_WARMSTART
INPUT = STATE | _ST.mjSTATE_CTRL | _ST.mjSTATE_QFRC_APPLIED


def input_rows(views: dict, raw: dict, worlds, with_commands: bool) -> np.ndarray:
    """``(len(worlds), n)`` rows of ``INPUT`` for ``mj_setState``: each world's stored time, qpos,
    qvel, activations and warm start, and its ``ctrl``/``qfrc`` (zeros unless ``with_commands``)."""
    src = dict(time=raw["time"][worlds, None], qpos=raw["qpos"][worlds], qvel=raw["qvel"][worlds],
               act=views["act"][worlds], qacc_warmstart=views["qacc_warmstart"][worlds])
    for name in ("ctrl", "qfrc"):
        src[name] = views[name][worlds] if with_commands else np.zeros_like(views[name][worlds])
    return np.concatenate([src[name] for name, _ in _INPUT_FIELDS], axis=1)


def _state_columns(m: mujoco.MjModel) -> dict:
    """Column slices of time, qpos, qvel, act, qacc_warmstart in a row of ``STATE``."""
    sizes = dict(time=1, qpos=m.nq, qvel=m.nv, act=m.na, qacc_warmstart=m.nv)
    cols, c = {}, 0
    for name, _ in _INPUT_FIELDS:
        if name in sizes:
            cols[name] = slice(c, c + sizes[name])
            c += sizes[name]
    return cols


def step_worlds(m: mujoco.MjModel, d: mujoco.MjData, views: dict, raw: dict, lo: int, hi: int,
                nsteps: int, li: LoopIndex):
    """Advance live worlds ``lo .. hi-1`` by ``nsteps`` physics steps (0: just compute the
    observation at the stored state) under their ``ctrl``/``qfrc``, in place.

    A world whose step made MuJoCo reset it (time did not advance, or non-finite qpos), whose
    ``|qvel|`` exceeds ``li.max_qvel`` is marked failed with a reason and keeps its last good
    state and observation."""
    failed, reason = views["failed"], views["reason"]
    varying = [(k[len("varying/"):], v) for k, v in views.items() if k.startswith("varying/")]
    span, sources = views["span"], li.plan.sources(d)
    dt = m.opt.timestep
    cols = _state_columns(m)
    qpos_c, qvel_c = cols["qpos"], cols["qvel"]
    rows = input_rows(views, raw, slice(lo, hi), nsteps > 0)
    out = np.empty((hi - lo, cols["qacc_warmstart"].stop))
    good = np.zeros(hi - lo, bool)
    for k, i in enumerate(range(lo, hi)):
        if failed[i]:
            continue
        for name, val in varying:
            getattr(m, name)[...] = val[i]
        mujoco.mj_setState(m, d, rows[k], INPUT)
        for _ in range(nsteps):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        y = out[k]
        mujoco.mj_getState(m, d, y, STATE)
        if abs(y[0] - (rows[k, 0] + nsteps * dt)) > 0.5 * dt or not np.isfinite(y[qpos_c]).all():
            failed[i], reason[i] = True, REASON_NAN
            continue
        vmax = np.abs(y[qvel_c]).max() if m.nv else 0.0
        if not vmax < li.max_qvel:
            failed[i], reason[i] = True, REASON_NAN if not np.isfinite(vmax) else REASON_DIVERGED
            continue
        good[k] = True
        copy_world(m, d, span[i], sources, li.plan, li.pair_weight, li.elliptic)
    done = lo + np.flatnonzero(good)
    y = out[good]
    raw["time"][done] = y[:, 0]
    for name in ("qpos", "qvel"):
        raw[name][done] = y[:, cols[name]]
    for name in ("act", "qacc_warmstart"):
        views[name][done] = y[:, cols[name]]
    fill_raw(span, raw, li.plan, slice(lo, hi))


def observe_worlds(models, d: mujoco.MjData, views: dict, raw: dict, worlds, rows: np.ndarray, li: LoopIndex):
    """Raw observation of ``worlds`` (indices) at their stored state: ``mj_forward`` + copy-out
    (``parallel="rollout"``'s pass after ``mujoco.rollout`` stepped them). ``rows``: their
    ``input_rows``. ``models[i]`` is world i's model (or one model for all, when ``models`` is an
    MjModel). The stored warm start becomes the solved ``qacc`` at the new state, the next step's
    exact answer there."""
    s_warm, span = views["qacc_warmstart"], views["span"]
    one = models if isinstance(models, mujoco.MjModel) else None
    sources = li.plan.sources(d)
    worlds = np.asarray(worlds, np.int64)
    for k, i in enumerate(worlds.tolist()):
        m = one if one is not None else models[i]
        mujoco.mj_setState(m, d, rows[k], INPUT)
        mujoco.mj_forward(m, d)
        s_warm[i] = d.qacc
        copy_world(m, d, span[i], sources, li.plan, li.pair_weight, li.elliptic)
    fill_raw(span, raw, li.plan, worlds)


def worker_main(fd: int):
    """One worker process: owns an ``(MjModel, MjData)`` pair and steps its slice of the batch.

    ``fd`` is its end of a socket pair, read as a ``multiprocessing`` connection. Messages (tuples),
    each answered with ``("ok",)`` or ``("error", traceback)``:
      ``("init", model_bytes, loop_index)``: first message, the pickled ``MjModel`` and ``LoopIndex``;
      ``("attach", path, B, spec, layout, lo, hi, restore, uniform)``: map the batch buffer file,
          own worlds ``lo .. hi-1``, reset model fields ``restore`` and apply ``uniform``;
      ``("step", nsteps, lo, hi)``: ``step_worlds`` on its slice's part in ``lo .. hi-1``;
      ``("close",)``: exit (no answer).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle; it closes us
    conn = multiprocessing.connection.Connection(fd)
    m = nominal = d = li = None
    views = raw = None
    lo = hi = 0
    while True:
        try:
            msg = conn.recv()
        except EOFError:           # the parent went away
            return
        if msg[0] == "close":
            return
        try:
            if msg[0] == "init":
                m, li = pickle.loads(msg[1]), msg[2]
                nominal, d = copy.deepcopy(m), mujoco.MjData(m)
            elif msg[0] == "attach":
                _, path, B, spec, layout, lo, hi, restore, uniform = msg
                views = raw = None
                buf = np.memmap(path, dtype=np.uint8, mode="r+", shape=(buffer_bytes(B, spec),))
                views = buffer_views(buf, B, spec)
                raw = raw_views(views["flat"], layout)
                set_model_fields(m, nominal, restore, uniform)
            elif msg[0] == "step":
                a, b = max(lo, msg[2]), min(hi, msg[3])
                if b > a:
                    step_worlds(m, d, views, raw, a, b, msg[1], li)
            else:
                raise ValueError(f"unknown message {msg[0]!r}")
            conn.send(("ok",))
        except Exception:  # noqa: BLE001 -- reported to the parent, which raises it
            conn.send(("error", traceback.format_exc()))
