"""The energy-tank fixed-pose experiment (Energy tanks Sec. V-A), as resumable stages of one run.

    threshold       force_threshold's per-DoF F_th, tuned (``eval.detection.tune_thresholds``) on
                    the sensed wrench of ``eval.validation_operators`` other operators per direction
                    pushing the stiff held pose (another seed: never the evaluation operators)
    eval_<method>   the FR3 holds its pose (``sim.tasks.fixed_pose``) while every simulated
                    operator (``eval.operators`` per direction of ``eval.directions``, the same
                    operators for every method) pushes it to move it along that direction; one
                    batched rollout per method

Per trial, against the operator's ground truth (``sim.operator``; ``eval.detection``): whether
the meant DoF was detected and how fast, whether any other DoF was taken for an intention (a
false alarm), how much of the correction the held pose kept (the via-points, eq. 17), and whether
and when the meant DoF regained 90% of its stiffness after the last detection (counted over the
trials where the method detected anything, the only ones whose stiffness changed).
"""
from __future__ import annotations

import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.control import impedance
from cmpjax.eval import detection
from cmpjax.harness import results as hresults
from cmpjax.harness import stages as hstages
from cmpjax.io.runs import atomic_savez, load_npz
from cmpjax.methods import METHODS
from cmpjax.methods.tank_kmp import execution as ex
from cmpjax.methods.tank_kmp.config import DIRECTIONS, TankFixedPoseConfig
from cmpjax.sim import backends, operator, rollout, sensing
from cmpjax.sim.tasks.fixed_pose import FixedPose

REGAINED = 0.9        # stiffness counted as regained at this fraction of K_P


def stage_plan(cfg: TankFixedPoseConfig) -> list[str]:
    return ["threshold"] + [f"eval_{m}" for m in cfg.eval.methods]


def sample_operators(cfg: TankFixedPoseConfig, validation: bool = False) -> tuple[operator.OperatorParams, np.ndarray]:
    """Every direction's ``eval.operators`` (``eval.validation_operators``, from another seed)
    operators, stacked ``(D n,)``, and each one's direction index."""
    o, n = cfg.operator, cfg.eval.validation_operators if validation else cfg.eval.operators
    key = jax.random.PRNGKey(cfg.seed)
    key = jax.random.fold_in(key, 1000) if validation else key
    per = [operator.sample_operators(jax.random.fold_in(key, i), n, DIRECTIONS[d], force=o.force, distance=o.distance,
                                     t_start=o.t_start, ramp_s=o.ramp_s, links=o.links)
           for i, d in enumerate(cfg.eval.directions)]
    ops = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *per)
    return ops, np.repeat(np.arange(len(per)), n)


def run_method(ctx: "Context", method: str, validation: bool = False) -> dict:
    """One method's batch: returns the per-trial logs and scores (module docstring), arrays over trials."""
    cfg, task, be, log = ctx.cfg, ctx.task, ctx.backend(), ctx.log
    dt = task.control_dt
    ops, dirs = sample_operators(cfg, validation)
    F_th = None if validation else load_npz(os.path.join(ctx.run_dir, "data", "threshold.npz"))["F_th"]
    B = dirs.size
    phys = task.sample_physics(jax.random.PRNGKey(cfg.seed), B)
    obs0 = be.observe(be.reset(phys))
    es0 = ex.init_hold(obs0.robot.tcp_pos, obs0.robot.tcp_quat, jnp.asarray(cfg.tank.sigma2))
    ev0 = task.operator_event_state(ops, obs0)
    every = rollout.log_every_for(task, cfg.log_hz)
    t0 = time.time()
    steps = rollout.policy_steps(task, cfg.episode_s)
    with hstages.Progress(steps, f"{method}: policy steps", log) as bar:
        res = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), METHODS.get(method).load_impl().executor(cfg, dt, F_th),
                              key=jax.random.PRNGKey(cfg.seed), impedance_params=impedance.impedance_params(task.robot_info, control_dt=dt),
                              sensing_params=sensing.sensing_params(dt=dt, cutoff_hz=cfg.eval.observer_hz),
                              executor_state0=es0, states_batched=True, event_state0=ev0, log_every=every,
                              duration_s=cfg.episode_s, progress=lambda done, total: bar.update(1))
    wall = time.time() - t0
    lg, log_dt = res.log, every * dt
    trig, K = np.asarray(lg.aux["trigger"]), np.asarray(lg.aux["K"])
    force, intent = (np.asarray(a) for a in jax.vmap(operator.replay)(ops, ev0[1], lg.time, lg.tcp_pos))
    ev = detection.intention_events(trig, intent, log_dt, cfg.eval.grace_s)
    axis = np.array([int(np.argmax(np.abs(DIRECTIONS[cfg.eval.directions[i]]))) for i in dirs])     # meant DoF
    sign = np.array([np.sign(DIRECTIONS[cfg.eval.directions[i]][a]) for i, a in zip(dirs, axis)])
    w = np.arange(B)
    others = np.ones((B, 6), bool)
    others[w, axis] = False
    kept = (np.asarray(res.executor_state.xi) - np.asarray(es0.xi))[w, axis] * sign
    K_P = np.asarray(cfg.tank.K_P)[axis]
    t = np.arange(trig.shape[1]) * log_dt
    regain = np.full(B, np.nan)
    softened = trig.any(axis=(1, 2))
    for b in range(B):
        fired = np.nonzero(trig[b].any(-1))[0]
        if fired.size:
            back = np.nonzero((K[b, :, axis[b]] >= REGAINED * K_P[b]) & (np.arange(t.size) > fired.max()))[0]
            regain[b] = t[back[0]] - t[fired.max()] if back.size else np.nan
    return {"direction": dirs, "axis": axis, "detected": ev["detected"][w, axis], "latency_s": ev["latency_s"][w, axis],
            "false_alarm": (ev["false_alarm"] & others).any(-1), "kept_m": kept, "regain_s": regain,
            "softened": softened, "meant_m": np.asarray(ops.distance), "force_n": np.asarray(ops.force), "link": np.asarray(ops.link),
            "trigger": trig, "intent": intent, "K": K, "wrench": np.asarray(lg.wrench), "push": force,
            "E": np.asarray(lg.aux.get("E", np.zeros_like(K))), "log_dt": log_dt, "trials_per_s": B / wall, "wall_s": wall}


def summarize(cfg: TankFixedPoseConfig, r: dict) -> dict:
    """Per direction: detections, latency, false alarms, kept correction and stiffness regain."""
    out = {"trials_per_s": float(r["trials_per_s"]), "directions": {}}
    for i, d in enumerate(cfg.eval.directions):
        s = r["direction"] == i
        n = int(s.sum())
        det = r["detected"][s]
        out["directions"][d] = {
            "n": n, "detected": int(det.sum()), "false_alarm": int(r["false_alarm"][s].sum()),
            "latency_s": hresults.mean_ci(r["latency_s"][s]), "kept_mm": hresults.mean_ci(1e3 * r["kept_m"][s]),
            "meant_mm": hresults.mean_ci(1e3 * r["meant_m"][s]),
            "softened": int(r["softened"][s].sum()), "regained": int(np.isfinite(r["regain_s"][s]).sum()),
            "regain_s": hresults.mean_ci(r["regain_s"][s])}
    return out


def stage_threshold(ctx) -> dict:
    """Tune force_threshold's F_th on validation operators pushing the stiff held pose."""
    r = run_method(ctx, "no_correction", validation=True)
    F_th, score = detection.tune_thresholds(r["wrench"], r["intent"], r["log_dt"], ctx.cfg.eval.grace_s)
    atomic_savez(os.path.join(ctx.run_dir, "data", "threshold.npz"), F_th=F_th, score=score)
    return {"F_th": [float(f) for f in F_th], "validation_score": [float(s) for s in score],
            "operators": int(r["direction"].size)}


def stage_eval(ctx, method: str) -> dict:
    r = run_method(ctx, method)
    ctx.log(f"  [eval_{method}] {r['direction'].size} trials x {ctx.cfg.episode_s:.1f} s in {r['wall_s']:.0f} s "
            f"({r['trials_per_s']:.2f} trials/s)")
    atomic_savez(os.path.join(ctx.run_dir, "data", f"eval_{method}.npz"),
                 **{k: v for k, v in r.items() if isinstance(v, np.ndarray)}, log_dt=r["log_dt"])
    return summarize(ctx.cfg, r)


class Context:
    """The run's config, folder, scene and one shared backend (one scene object, so every method's
    rollout compiles the same way)."""

    def __init__(self, cfg: TankFixedPoseConfig, run_dir: str, log: Callable[[str], None] = print):
        if not isinstance(cfg, TankFixedPoseConfig):
            raise TypeError(f"Context needs a TankFixedPoseConfig, got {type(cfg).__name__}")
        self.cfg, self.run_dir, self.log = cfg, run_dir, log
        self.task = FixedPose(max_time_s=cfg.episode_s)
        os.makedirs(os.path.join(run_dir, "data"), exist_ok=True)
        self._backend = None

    def backend(self):
        if self._backend is None:
            kind = backends.resolve_kind(self.cfg.backend)
            kw = {"n_threads": self.cfg.n_threads, "parallel": self.cfg.parallel} if kind == "mujoco" else {}
            self._backend = backends.make_backend(kind, self.task, **kw)
        return self._backend


def run_pipeline(cfg: TankFixedPoseConfig, run_dir: str, stages: hstages.StageRunner, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) every method's stage; returns the results written to ``metrics.json``."""
    from cmpjax.methods.tank_kmp.report import render_report
    ctx = Context(cfg, run_dir, log)
    log(f"[tank_kmp] fixed pose: {cfg.eval.operators} operators x {len(cfg.eval.directions)} directions x "
        f"{len(cfg.eval.methods)} methods on {backends.resolve_kind(cfg.backend)}")
    results = {"threshold": stages.run("threshold", lambda: stage_threshold(ctx), ["data/threshold.npz"])}
    results["eval"] = {m: stages.run(f"eval_{m}", lambda m=m: stage_eval(ctx, m), [f"data/eval_{m}.npz"])
                       for m in cfg.eval.methods}
    log(render_report(run_dir, cfg, run_info(cfg), results))
    return results


def run_info(cfg) -> dict:
    """What a report names about the run: seed, physics backend and the JAX device."""
    return {"seed": cfg.seed, "backend": backends.resolve_kind(cfg.backend), "device": jax.devices()[0].device_kind}
