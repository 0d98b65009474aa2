"""The DQ-CMP experiment (DQ-CMP Fig. 1), as resumable stages of one run folder.

    demo            scripted demonstration from the nominal grasp (kinesthetic stand-in), 30 Hz
    dmp             DQ-DMP fitted to the filtered demonstration (eqs. 7-10; Fig. 4)
    record          high-stiffness replays from ``record.train_poses`` start poses, each wrench
                    encoded as a wrench primitive on the DMP phase (eq. 11; Fig. 5)
    train_dq_cmp    GP on the start pose over the primitive weights (eqs. 12-16)
    eval_<cond>     every method x ``eval.k_w`` x ``eval.poses`` held-out start poses as ONE batch
                    (eqs. 17-19): success, screw-error RMSE (Fig. 6), peak force on the shoe
    generalization  stiff replays at held-out poses: their measured wrench against the GP's
                    prediction and against the demonstration pose's primitive (Figs. 9-10)
    clips_<cond>    per method one successful and one failed evaluation trial (each at the lowest
                    stiffness where it occurs) re-simulated and rendered to ``clips/*.gif``

The training and evaluation start poses are disjoint draws (named keys of ``seed``), and every
method and stiffness meets the same evaluation poses (a paired comparison).

Arms: every pose, wrench and weight array of the run carries an arm axis after its sample axes
(``A = 1`` for the shoe, 2 for the bimanual foam: start poses ``(B, A, 3)``, logs ``(B, T, A, 6)``,
weights ``(B, A, 6, N)``); each arm has its own DQ-DMP, wrench primitives and GP.
"""
from __future__ import annotations

import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.geometry import dual_quaternion as dq
from cmpjax.harness import results as hresults
from cmpjax.harness import stages as hstages
from cmpjax.io.runs import atomic_savez, load_npz
from cmpjax.methods import METHODS
from cmpjax.methods.dq_cmp import execution as ex
from cmpjax.methods.dq_cmp.config import DQCMPConfig
from cmpjax.primitives import dq_dmp, wrench_primitive
from cmpjax.sim import backends, experts, rollout
from cmpjax.sim.tasks import TASKS, get_task

SPEED_EPS = 1e-3      # m/s: the demonstration's motion ends when the TCP moves slower than this


class Context:
    """Static objects of one run: config, task, backends, the learned skill (loaded once)."""

    def __init__(self, cfg: DQCMPConfig, run_dir: str, log: Callable[[str], None] = print):
        if not isinstance(cfg, DQCMPConfig):
            raise TypeError(f"Context needs a DQCMPConfig (cmpjax.harness.config.parse), got {type(cfg).__name__}")
        self.cfg, self.run_dir, self.log = cfg, run_dir, log
        self.spec = TASKS.get(cfg.task)
        self.task = get_task(cfg.task)
        self.arms = len(self.task.robot_infos)
        self.data_dir = os.path.join(run_dir, "data")
        os.makedirs(self.data_dir, exist_ok=True)
        self.key = jax.random.PRNGKey(cfg.seed)
        self.backend_kind = backends.resolve_kind(cfg.backend)
        self.device = jax.devices()[0].device_kind
        self.dmp_config = dq_dmp.DQDMPConfig(n_basis=cfg.dmp.n_basis, damping=cfg.dmp.damping,
                                             filter_omega=cfg.dmp.filter_omega)
        self.duration_s = cfg.episode_s or self.task.max_time_s
        self._backends: dict = {}
        self._skill = None

    def path(self, name: str) -> str:
        return os.path.join(self.data_dir, name)

    def key_for(self, name: str) -> jax.Array:
        return jax.random.fold_in(self.key, sum(ord(c) * 131 ** i for i, c in enumerate(name)) % (2 ** 31))

    def backend(self, condition: str):
        if condition not in self._backends:
            kw = {"n_threads": self.cfg.n_threads, "parallel": self.cfg.parallel} if self.backend_kind == "mujoco" else {}
            self._backends[condition] = backends.make_backend(self.backend_kind, self.task, condition, **kw)
        return self._backends[condition]

    def with_arms(self, a, axis: int):
        """``a`` with the arm axis at ``axis`` (inserted for a one-arm task, whose arrays lack it)."""
        a = np.asarray(a)
        return np.expand_dims(a, axis) if self.arms == 1 else a

    def start_poses(self, name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` start poses ``(pos (n, A, 3), quat (n, A, 4))`` drawn with the key named ``name``."""
        pos, quat = self.task.start_poses(self.key_for(name), n)
        return self.with_arms(pos, 1).copy(), self.with_arms(quat, 1).copy()

    def nominal_start(self) -> tuple[np.ndarray, np.ndarray]:
        """The demonstration's start ``(pos (A, 3), quat (A, 4))``."""
        pos, quat = self.task.nominal_start()
        return self.with_arms(pos, 0), self.with_arms(quat, 0)

    def arm_logs(self, res) -> dict:
        """The rollout's robot logs with the arm axis: ``tcp_pos (B, T, A, 3)``, ``tcp_quat``,
        ``ref_pos``, ``ref_quat``, ``K_pos (B, T, A, 3, 3)``, ``wrench (B, T, A, 6)``, ``ff``."""
        lg = res.log
        return {k: self.with_arms(v, 2) for k, v in (
            ("tcp_pos", lg.tcp_pos), ("tcp_quat", lg.tcp_quat), ("ref_pos", lg.ref.pos), ("ref_quat", lg.ref.quat),
            ("K_pos", lg.ref.K_pos), ("wrench", lg.wrench), ("ff", lg.ref.wrench_ff))}

    @property
    def skill(self) -> ex.Skill:
        """The DQ-DMPs (one per arm) of the ``dmp`` stage."""
        if self._skill is None:
            d = load_npz(self.path("dmp.npz"))
            self._skill = ex.Skill(self.dmp_config, dq_dmp.DQDMPParams(
                weights=jnp.asarray(d["weights"]), goal=jnp.asarray(d["goal"]), tau=jnp.asarray(d["tau"])),
                dt=float(self.task.control_dt), feed_twist=self.cfg.eval.feed_twist)
        return self._skill

    @property
    def demo_tau(self) -> float:
        """The DQ-DMPs' temporal scaling [s]: the demonstration's duration, one for every arm."""
        return float(self.skill.params.tau[0])

    def eval_poses(self, condition: str) -> tuple[np.ndarray, np.ndarray]:
        """The ``eval.poses`` held-out start poses of ``condition`` (shared by every cell and the
        generalization study; a draw disjoint from the training poses')."""
        return self.start_poses(f"eval_poses_{condition}", self.cfg.eval.poses)

    def run(self, label: str, condition: str, pos, quat, k_w, weights, rate_hz: float, log_qpos: bool = False) -> tuple:
        """Closed loop of the skill from start poses ``pos (B, A, 3)``, ``quat (B, A, 4)`` with
        feed-forward ``weights (B, A, 6, N)``; returns ``(RolloutResult, physics, log_dt, wall_s)``
        and logs the batch's wall time."""
        t0 = time.time()
        one = (lambda a: a[:, 0]) if self.arms == 1 else (lambda a: a)
        phys = self.task.physics_at(one(pos), one(quat), condition)
        every = rollout.log_every_for(self.task, rate_hz)
        B = len(pos)
        steps = rollout.policy_steps(self.task, self.duration_s)
        with hstages.Progress(steps, f"{label}: policy steps", self.log) as bar:
            res = ex.run(self.backend(condition), self.task, phys, self.skill, dq.from_pose(jnp.asarray(pos), jnp.asarray(quat)),
                         weights, k_w, key=self.key_for(label), duration_s=self.duration_s, log_every=every,
                         damping_ratio=self.cfg.eval.damping_ratio, progress=lambda done, total: bar.update(1),
                         log_qpos=log_qpos)
        wall = time.time() - t0
        self.log(f"  [{label}] {B} worlds x {self.duration_s:.1f} s ({condition}) in {wall:.0f} s "
                 f"({B / wall:.2f} trials/s)")
        return res, phys, every * self.task.control_dt, wall


# ------------------------------------------------------------------------------------------------
# Stages
# ------------------------------------------------------------------------------------------------
def stage_demo(ctx: Context) -> dict:
    """The scripted demonstration from the nominal grasp, recorded at ``demo.rate_hz``."""
    task = ctx.task
    pos, quat = task.nominal_start()
    phys = task.physics_at(pos[None], quat[None], "nominal")
    res = experts.run(task, "nominal", phys, experts.get_expert(task), backend=ctx.backend("nominal"),
                      duration_s=ctx.duration_s)
    every = max(1, int(round(1.0 / (ctx.cfg.demo.rate_hz * task.control_dt))))
    lg = ctx.arm_logs(res)
    p, q, w = (lg[k][0, ::every] for k in ("tcp_pos", "tcp_quat", "wrench"))
    dt = every * task.control_dt
    speed = np.linalg.norm(np.diff(p, axis=0), axis=-1).max(-1) / dt     # the fastest arm
    end = int(np.nonzero(speed > SPEED_EPS)[0].max()) + 2 if (speed > SPEED_EPS).any() else len(p)
    ok = bool(np.asarray(res.success)[0])
    atomic_savez(ctx.path("demo.npz"), pos=p[:end], quat=q[:end], wrench=w[:end], dt=dt, success=ok)
    if not ok:
        ctx.log("  [demo] warning: the scripted demonstration did not succeed")
    return {"samples": end, "rate_hz": 1.0 / dt, "duration_s": (end - 1) * dt, "success": ok}


def stage_dmp(ctx: Context) -> dict:
    """One DQ-DMP per arm from the demonstration (pre-filtered); its reproduction from the
    demonstrated start (the worst arm's RMSE)."""
    d = load_npz(ctx.path("demo.npz"))
    x = dq.from_pose(jnp.asarray(d["pos"]), jnp.asarray(d["quat"]))       # (T, A, 8)
    dt = float(d["dt"])
    params, filt, rep = [], [], []
    for a in range(ctx.arms):
        params.append(dq_dmp.fit(ctx.dmp_config, x[:, a], dt))
        filt.append(dq_dmp.filter_demo(ctx.dmp_config, x[:, a], dt))
        rep.append(dq_dmp.rollout(ctx.dmp_config, params[-1], x[0, a], x.shape[0] - 1, dt))
    stack = lambda k: np.stack([np.asarray(getattr(p, k)) for p in params])
    filt, rep = np.stack(filt, 1), np.stack(rep, 1)
    _, trans, rot = ex.screw_rmse(*dq.to_pose(jnp.moveaxis(rep, 1, 0)), *dq.to_pose(jnp.moveaxis(filt, 1, 0)))
    atomic_savez(ctx.path("dmp.npz"), weights=stack("weights"), goal=stack("goal"), tau=stack("tau"),
                 filtered=filt, reproduced=rep, dt=dt)
    ctx._skill = None
    return {"tau_s": float(stack("tau").max()), "reproduction_rmse_mm": 1e3 * float(np.max(trans)),
            "reproduction_rmse_deg": float(np.degrees(np.max(rot)))}


def fit_primitives(ctx: Context, wrench, log_dt: float) -> np.ndarray:
    """Wrench-primitive weights ``(B, A, 6, N)`` of sensed wrenches ``(B, T, A, 6)`` (eq. 11), on the
    DQ-DMPs' phase (every arm's DQ-DMP has the one demonstration's duration as its ``tau``)."""
    w = jnp.moveaxis(jnp.asarray(wrench), 2, 1)                              # (B, A, T, 6)
    return np.asarray(wrench_primitive.fit(ctx.dmp_config.rbf, w, log_dt, tau=ctx.demo_tau))


def stage_record(ctx: Context) -> dict:
    """Stiff replays of the skill from the training start poses (pose 0: the demonstration's)."""
    n = ctx.cfg.record.train_poses
    pos, quat = ctx.start_poses("train_poses", n)
    pos[0], quat[0] = ctx.nominal_start()
    N = ctx.dmp_config.n_basis
    res, phys, log_dt, _ = ctx.run("record", "nominal", pos, quat, np.full(n, ctx.cfg.record.k_w),
                                   np.zeros((n, ctx.arms, 6, N)), ctx.cfg.record.rate_hz)
    ok, names, peak = ctx.task.trial_outcomes(res, phys)
    wrench = ctx.arm_logs(res)["wrench"]
    weights = fit_primitives(ctx, wrench, log_dt)
    atomic_savez(ctx.path("record.npz"), pos=pos, quat=quat, weights=weights, wrench=wrench,
                 log_dt=log_dt, success=ok, peak=peak)
    return {"poses": n, "success": int(ok.sum()), "outcomes": hresults.count(names),
            "peak_force_n": float(peak.max())}


def stage_eval(ctx: Context, condition: str, models: dict) -> dict:
    """Every method x stiffness x held-out pose in one batch (``models[method]`` from its ``load``)."""
    cfg = ctx.cfg
    P, ks, methods = cfg.eval.poses, np.asarray(cfg.eval.k_w, float), list(cfg.eval.methods)
    pos, quat = ctx.eval_poses(condition)
    x0 = dq.from_pose(jnp.asarray(pos), jnp.asarray(quat))
    cells = [(m, k) for m in methods for k in ks]
    W = np.concatenate([np.repeat(METHODS.get(m).load_impl().feed_forward(models[m], x0)[None], len(ks), 0)
                        .reshape((-1, ctx.arms, 6, ctx.dmp_config.n_basis)) for m in methods])
    tile = lambda a: np.tile(a, (len(cells),) + (1,) * (a.ndim - 1))
    k_w = np.repeat(np.array([k for _, k in cells]), P)
    res, phys, log_dt, wall = ctx.run(f"eval_{condition}", condition, tile(pos), tile(quat), k_w, W, cfg.log_hz)
    ok, names, peak = ctx.task.trial_outcomes(res, phys)
    lg = ctx.arm_logs(res)
    total, trans, rot = arm_rmse(lg)
    atomic_savez(ctx.path(f"eval_{condition}.npz"), method=np.repeat([m for m, _ in cells], P), k_w=k_w,
                 pose=np.tile(np.arange(P), len(cells)), start_pos=tile(pos), start_quat=tile(quat), success=ok,
                 outcome=np.array(names), peak=peak, rmse=total, rmse_trans=trans, rmse_rot=rot, log_dt=log_dt,
                 **{k: v for k, v in lg.items() if k != "K_pos"})
    out: dict = {"trials_per_s": len(k_w) / wall, "cells": {}}
    for i, (m, k) in enumerate(cells):
        s = slice(i * P, (i + 1) * P)
        cell = hresults.summary(ok[s], names[s])
        cell.update(rmse=hresults.mean_ci(total[s]), rmse_trans_mm=hresults.mean_ci(1e3 * trans[s]),
                    rmse_rot_deg=hresults.mean_ci(np.degrees(rot[s])), peak_force_n=hresults.mean_ci(peak[s]))
        out["cells"].setdefault(f"k_w={k:g}", {})[m] = cell
    return out


def arm_rmse(lg: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per trial ``(B,)``: RMS over time and arms of the screw error of eq. 19 between each TCP and
    its primitive, total and its translation [m] and rotation [rad] parts (``lg``: :meth:`Context.arm_logs`)."""
    arm_first = lambda k: jnp.moveaxis(jnp.asarray(lg[k]), 2, 1)               # (B, A, T, .)
    parts = ex.screw_rmse(arm_first("tcp_pos"), arm_first("tcp_quat"), arm_first("ref_pos"), arm_first("ref_quat"))
    return tuple(np.sqrt(np.mean(np.asarray(p) ** 2, axis=1)) for p in parts)


def wrench_rmse(a, b) -> np.ndarray:
    """RMSE [N] of the force part between wrench profiles ``(B, T, A, 6)``, over time and arms: ``(B,)``."""
    return np.sqrt(np.mean(np.sum((np.asarray(a)[..., :3] - np.asarray(b)[..., :3]) ** 2, -1), axis=(1, 2)))


def stage_generalization(ctx: Context, gp_model) -> dict:
    """Held-out evaluation poses replayed stiffly: measured wrench vs the GP's predicted primitive,
    vs the demonstration pose's primitive (no generalization), and vs the pose's own fitted primitive."""
    from cmpjax.methods.dq_cmp.methods import DQCMP
    n = ctx.cfg.eval.generalization_poses
    cond = ctx.cfg.conditions[0]
    pos, quat = (a[:n] for a in ctx.eval_poses(cond))
    N = ctx.dmp_config.n_basis
    res, phys, log_dt, _ = ctx.run("generalization", cond, pos, quat, np.full(n, ctx.cfg.record.k_w),
                                   np.zeros((n, ctx.arms, 6, N)), ctx.cfg.record.rate_hz)
    measured = ctx.arm_logs(res)["wrench"]                                   # (n, T, A, 6)
    t = np.arange(measured.shape[1]) * log_dt
    rbf, tau = ctx.dmp_config.rbf, ctx.demo_tau
    profile = lambda w: np.moveaxis(np.asarray(wrench_primitive.evaluate(rbf, jnp.asarray(w), jnp.asarray(t), tau)), -3, -2)
    pred = profile(DQCMP.predict_weights(gp_model, dq.from_pose(jnp.asarray(pos), jnp.asarray(quat))))
    rec = load_npz(ctx.path("record.npz"))
    nominal = profile(rec["weights"][0])[None]
    own = profile(fit_primitives(ctx, measured, log_dt))
    atomic_savez(ctx.path("generalization.npz"), pos=pos, quat=quat, measured=measured, predicted=pred,
                 nominal=np.broadcast_to(nominal, measured.shape), log_dt=log_dt)
    return {"poses": n, "gp_rmse_n": hresults.mean_ci(wrench_rmse(pred, measured)),
            "nominal_primitive_rmse_n": hresults.mean_ci(wrench_rmse(nominal, measured)),
            "own_primitive_rmse_n": hresults.mean_ci(wrench_rmse(own, measured)),
            "measured_peak_n": hresults.mean_ci(np.abs(measured[..., :3]).max(axis=(1, 2, 3)))}


def pick_clips(method, k_w, success) -> list[int]:
    """Trials of an evaluation batch worth watching: per method its first success and its first
    failure, each at the lowest stiffness where that outcome occurs (``method``, ``k_w``,
    ``success``: per-trial arrays)."""
    picks = []
    for m in dict.fromkeys(method.tolist()):
        for outcome in (True, False):
            idx = np.nonzero((method == m) & (success == outcome))[0]
            if idx.size:
                picks.append(int(idx[np.argmin(k_w[idx])]))   # the first of the lowest stiffness
    return picks


def stage_clips(ctx: Context, condition: str, models: dict) -> dict:
    """Re-simulate the :func:`pick_clips` trials of ``eval_<condition>`` and render them to
    ``clips/<condition>_<method>_<outcome>_k<k_w>.gif`` (skipped with one line without OpenGL)."""
    from cmpjax.sim import render
    reason = render.gl_unavailable()
    if reason:
        ctx.log(f"  [clips] skipped: {reason}")
        return {"skipped": reason}
    d = load_npz(ctx.path(f"eval_{condition}.npz"))
    picks = pick_clips(d["method"], d["k_w"], d["success"])
    pos, quat = d["start_pos"][picks], d["start_quat"][picks]
    x0 = dq.from_pose(jnp.asarray(pos), jnp.asarray(quat))
    W = np.concatenate([METHODS.get(str(d["method"][i])).load_impl().feed_forward(models[str(d["method"][i])], x0[j:j + 1])
                        for j, i in enumerate(picks)])                       # (n, A, 6, N)
    res, phys, log_dt, _ = ctx.run(f"clips_{condition}", condition, pos, quat, d["k_w"][picks], W, ctx.cfg.log_hz,
                                   log_qpos=True)
    ok, names, _ = ctx.task.trial_outcomes(res, phys)
    os.makedirs(os.path.join(ctx.run_dir, "clips"), exist_ok=True)
    clips, lg = [], ctx.arm_logs(res)
    for j, i in enumerate(picks):
        rel = f"clips/{condition}_{d['method'][i]}_{names[j]}_k{d['k_w'][i]:g}.gif"
        render.write_clip(ctx.backend(condition).model, os.path.join(ctx.run_dir, rel), log_dt, res.log.qpos[j],
                          lg["tcp_pos"][j], lg["K_pos"][j], lg["wrench"][j, ..., :3])
        clips.append({"clip": rel, "trial": i, "logged_outcome": str(d["outcome"][i]), "replayed_outcome": names[j]})
    return {"clips": clips}


# ------------------------------------------------------------------------------------------------
# The run
# ------------------------------------------------------------------------------------------------
def stage_plan(cfg: DQCMPConfig) -> list[str]:
    train = [f"train_{m}" for m in cfg.eval.methods]
    gen = ["generalization"] if cfg.eval.generalization_poses and "dq_cmp" in cfg.eval.methods else []
    clips = [f"clips_{c}" for c in cfg.conditions] if cfg.eval.clips else []
    return ["demo", "dmp", "record", *train, *(f"eval_{c}" for c in cfg.conditions), *gen, *clips]


def run_pipeline(cfg: DQCMPConfig, run_dir: str, stages: hstages.StageRunner, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) every stage; returns the results dict also written to ``metrics.json``."""
    from cmpjax.methods.dq_cmp.report import render_report
    ctx = Context(cfg, run_dir, log)
    log(f"[dq_cmp] task {cfg.task}: backend {ctx.backend_kind} on {ctx.device}; {cfg.eval.poses} poses x "
        f"{len(cfg.eval.k_w)} stiffnesses x {len(cfg.eval.methods)} methods per condition")
    step = stages.run
    results: dict = {"demo": step("demo", lambda: stage_demo(ctx), ["data/demo.npz"]),
                     "dmp": step("dmp", lambda: stage_dmp(ctx), ["data/dmp.npz"]),
                     "record": step("record", lambda: stage_record(ctx), ["data/record.npz"]), "train": {}}
    models = {}
    for m in cfg.eval.methods:
        impl = METHODS.get(m).load_impl()
        out = f"data/model_{m}.npz"
        results["train"][m] = step(f"train_{m}", lambda impl=impl, out=out: impl.train(ctx, os.path.join(run_dir, out)), [out])
        models[m] = impl.load(os.path.join(run_dir, out))
    results["eval"] = {c: step(f"eval_{c}", lambda c=c: stage_eval(ctx, c, models), [f"data/eval_{c}.npz"])
                       for c in cfg.conditions}
    if "generalization" in stage_plan(cfg):
        results["generalization"] = step("generalization", lambda: stage_generalization(ctx, models["dq_cmp"]),
                                         ["data/generalization.npz"])
    if cfg.eval.clips:
        results["clips"] = {c: step(f"clips_{c}", lambda c=c: stage_clips(ctx, c, models)) for c in cfg.conditions}
    info = {"task": cfg.task, "backend": ctx.backend_kind, "device": ctx.device, "seed": cfg.seed}
    md = render_report(run_dir, cfg, info, results)
    log(md)
    return results
