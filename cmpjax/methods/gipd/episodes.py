"""Episodes: what the GIPD pipeline keeps of a batched rollout, as NumPy arrays on disk.

A :class:`Episodes` holds one rollout batch at the log rate (``log_dt``, e.g. 50 Hz) and knows its
policy-rate frames (every ``stride`` log entries). It is written atomically as ``.npz`` so a
resumed pipeline reloads finished stages instead of re-simulating them.
"""
from __future__ import annotations

import dataclasses
import io
import os

import numpy as np

from cmpjax.io.runs import atomic_write_bytes, load_npz

LOG_EVERY = 10  # control ticks per log entry of the GIPD pipeline (50 Hz at 500 Hz control)
EVENT_NAMES = ("contact_lost", "stall", "slip", "jam")
REASONS = ("success", "contact_lost", "stall", "slip", "jam", "timeout", "nan", "diverged", "sim_warning")


@dataclasses.dataclass
class Episodes:
    """One batch of ``E`` episodes, ``T`` log entries each (leading ``(E, T)``).

    Attributes:
      tcp_pos (E, T, 3) m, tcp_quat (E, T, 4) wxyz, tcp_vel (E, T, 6) [m/s, rad/s] measured TCP state;
      ref_pos (E, T, 3), ref_quat (E, T, 4), ref_K (E, T, 3, 3) the commanded impedance reference;
      wrench (E, T, 6) sensed base-frame wrench on the tool [N, Nm];
      obs (E, T, D) policy observation; events (E, T, 4) persistent event flags (``EVENT_NAMES``);
      progress (E, T) task progress in [0, 1]; success (E,); failed (E,) world failure (NaN/diverged);
      reason (E,) int world-failure code (``cmpjax.sim.types``); gate/rho/A/Z (E, T) executor
      diagnostics (zeros if the executor logs none); log_dt s between entries; stride log entries per
      policy step; qpos (E, T, nq) the scene's positions, only from a rollout run with ``log_qpos``
      (for clips; None otherwise); nominal_pos (E, T, 3) m and direction (E, T, 3) the executor's
      nominal position ``p0`` and interaction direction ``n`` (GIPD and DP: eq. 20, so
      ``ref_pos - nominal_pos`` is the correction ``rho n``; ACP: its reference pose and compliance
      axis; None where the executor logs neither, as the demonstrations' expert); wrench_ticks
      (E, T, LOG_EVERY, 6) the sensed wrench of the control ticks ending at each entry's tick (oldest
      first; the entry's own ``wrench`` is the last), logged by the demonstrator for ACP's
      control-rate spectrogram (None otherwise).
    """

    tcp_pos: np.ndarray
    tcp_quat: np.ndarray
    tcp_vel: np.ndarray
    ref_pos: np.ndarray
    ref_quat: np.ndarray
    ref_K: np.ndarray
    wrench: np.ndarray
    obs: np.ndarray
    events: np.ndarray
    progress: np.ndarray
    success: np.ndarray
    failed: np.ndarray
    reason: np.ndarray
    gate: np.ndarray
    rho: np.ndarray
    A: np.ndarray
    Z: np.ndarray
    log_dt: float
    stride: int
    qpos: np.ndarray | None = None
    nominal_pos: np.ndarray | None = None
    direction: np.ndarray | None = None
    wrench_ticks: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.success.shape[0])

    def frames(self, x: np.ndarray) -> np.ndarray:
        """Policy-rate frames ``(E, T // stride, ...)`` of a log-rate array (the first entry of each
        policy step, when the policy was called)."""
        return x[:, ::self.stride]

    def control_rate_wrench(self) -> tuple[np.ndarray, int]:
        """``(stream (E, 1 + (T - 1) k, 6), k)``: the sensed wrench at every control tick from tick 0
        to the last entry's, and ``k`` ticks per log entry (entry ``t`` is tick ``t k``)."""
        if self.wrench_ticks is None:
            raise ValueError("these episodes log no control-rate wrench (Episodes.wrench_ticks is None): "
                             "the demonstrations were recorded before it was logged; rerun the demos stage")
        E, T, k = self.wrench_ticks.shape[:3]
        return self.wrench_ticks.reshape(E, T * k, -1)[:, k - 1:], k

    def take(self, idx) -> "Episodes":
        """Episodes ``idx`` (indices or boolean mask)."""
        idx = np.asarray(idx)
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Episodes(**{k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in kw.items()})

    def push_along_direction(self) -> np.ndarray:
        """``(E, T)`` N: the sensed reaction against the executor's direction, ``-wrench . n``
        (eq. 21's projected force before its clip at 0). Needs ``direction`` (GIPD, DP, ACP trials)."""
        if self.direction is None:
            raise ValueError("these episodes log no executor direction (Episodes.direction is None)")
        return -np.einsum("etk,etk->et", self.wrench[..., :3], self.direction)

    def at_rho_max(self, rho_max: float) -> np.ndarray:
        """``(E,)``: the share of each episode the correction ``|rho|`` sits at ``rho_max`` m (within 1%)."""
        return (np.abs(self.rho) > 0.99 * float(rho_max)).mean(1)

    def failure_reasons(self) -> list[str]:
        """Per-episode outcome: ``success``, the world failure (``nan``, ...), else the first
        persistent event (``contact_lost``, ``stall``, ``slip``, ``jam``), else ``timeout``."""
        world = {1: "nan", 2: "diverged", 3: "sim_warning"}
        out = []
        for e in range(self.n):
            if self.success[e]:
                out.append("success")
            elif self.failed[e]:
                out.append(world.get(int(self.reason[e]), "nan"))
            else:
                ev = self.events[e]
                hits = np.nonzero(ev.any(-1))[0]
                out.append(EVENT_NAMES[int(np.argmax(ev[hits[0]]))] if len(hits) else "timeout")
        return out

    def save(self, path: str | os.PathLike) -> None:
        buf = io.BytesIO()
        np.savez_compressed(buf, **{f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)
                                    if getattr(self, f.name) is not None})
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Episodes":
        kw = load_npz(path)
        kw["log_dt"] = float(kw["log_dt"])
        kw["stride"] = int(kw["stride"])
        return cls(**kw)


def from_rollout(result, log_dt: float, stride: int) -> Episodes:
    """:class:`Episodes` of a :class:`cmpjax.sim.rollout.RolloutResult` (host copies).

    Event flags after a world's first success are cleared (a finished task has no failure)."""
    lg = result.log
    a = lambda x: np.asarray(x)
    ev = lg.events
    events = np.stack([a(getattr(ev, k)) for k in EVENT_NAMES], -1).astype(bool)
    done = np.cumsum(a(ev.success).astype(int), axis=1) > 0
    events &= ~done[..., None]
    E, T = events.shape[:2]
    aux = lg.aux or {}
    zeros = np.zeros((E, T), np.float32)
    get = lambda k: a(aux[k]).astype(np.float32) if k in aux else zeros
    opt = lambda k: a(aux[k]).astype(np.float32) if k in aux else None
    return Episodes(tcp_pos=a(lg.tcp_pos), tcp_quat=a(lg.tcp_quat), tcp_vel=a(lg.tcp_vel),
                    ref_pos=a(lg.ref.pos), ref_quat=a(lg.ref.quat), ref_K=a(lg.ref.K_pos),
                    wrench=a(lg.wrench), obs=a(lg.policy_obs), events=events, progress=a(ev.progress),
                    success=a(result.success).astype(bool), failed=a(result.failed).astype(bool),
                    reason=a(result.reason).astype(np.int32), gate=get("gate"), rho=get("rho"),
                    A=get("A"), Z=get("Z"), log_dt=float(log_dt), stride=int(stride),
                    qpos=None if lg.qpos is None else a(lg.qpos), nominal_pos=opt("p0"), direction=opt("n"),
                    wrench_ticks=opt("wrench_ticks"))
