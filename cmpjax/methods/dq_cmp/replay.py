"""Replay one evaluation trial of a finished DQ-CMP run (``python -m cmpjax replay RUN ...``).

Trial ``N`` of a method is its ``N``-th world in the evaluation batch (stiffness-major, then start
pose: ``N = k_index * eval.poses + pose``). The world is re-simulated alone from its saved start
pose, stiffness and the run's learned skill and GP, and saved beside the logged one with a plot of
its pose against the primitive, the sensed wrench and the feed-forward over time, and a rendered
clip (skipped with a note where there is no OpenGL); ``viewer=True`` plays it in MuJoCo's viewer.
Every world of a batch is independent here (no sensor noise), so the re-simulation reproduces the
logged trial; ``max_abs_diff_m`` says how closely.
"""
from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from cmpjax.harness import config as hconfig
from cmpjax.io.runs import atomic_savez, load_npz
from cmpjax.methods.dq_cmp.config import DQCMPConfig


def replay(run_dir: str, method: str, trial: int, condition: str = "nominal", log=print, clip: bool = True,
           viewer: bool = False, arm: int = 0) -> dict:
    """Re-simulate ``method``'s trial ``trial`` of the ``condition`` evaluation of ``run_dir``; writes
    ``replay/<method>_<condition>_<trial>.{npz,png,gif}`` (the plot shows arm ``arm``; the npz and
    the clip every arm).

    Returns:
      ``{"npz", "png", "gif", "k_w", "pose", "success", "reason", "matches_log", "max_abs_diff_m"}``.

    Raises:
      ValueError: unknown method or condition for this run, trial out of range.
    """
    from cmpjax.geometry import dual_quaternion as dq
    from cmpjax.methods import METHODS
    from cmpjax.methods.dq_cmp import pipeline
    from cmpjax.methods.dq_cmp.report import trial_figure
    from cmpjax.sim.tasks import TASKS

    cfg = hconfig.load_saved(DQCMPConfig, os.path.join(run_dir, "config.yaml"))
    if method not in cfg.eval.methods:
        raise ValueError(f"run {run_dir} evaluated {list(cfg.eval.methods)}, not {method!r}")
    if condition == "challenging":
        condition = TASKS.get(cfg.task).challenging
    if condition not in cfg.conditions:
        raise ValueError(f"run {run_dir} evaluated the conditions {list(cfg.conditions)}, not {condition!r}")
    n = len(cfg.eval.k_w) * cfg.eval.poses
    if not 0 <= trial < n:
        raise ValueError(f"trial must be in [0, {n}) ({len(cfg.eval.k_w)} stiffnesses x {cfg.eval.poses} poses), got {trial}")
    ctx = pipeline.Context(cfg, run_dir, log)
    d = load_npz(ctx.path(f"eval_{condition}.npz"))
    i = int(np.nonzero(d["method"] == method)[0][trial])
    pos, quat = d["start_pos"][i:i + 1], d["start_quat"][i:i + 1]
    impl = METHODS.get(method).load_impl()
    model = impl.load(ctx.path(f"model_{method}.npz"))
    W = impl.feed_forward(model, dq.from_pose(jnp.asarray(pos), jnp.asarray(quat)))
    res, phys, log_dt, _ = ctx.run("replay", condition, pos, quat, d["k_w"][i:i + 1], W, cfg.log_hz,
                                   log_qpos=clip or viewer)
    ok, names, peak = ctx.task.trial_outcomes(res, phys)
    lg = {k: v[0] for k, v in ctx.arm_logs(res).items()}                    # (T, A, ...)
    tcp = lg["tcp_pos"]
    out_dir = os.path.join(run_dir, "replay")
    os.makedirs(out_dir, exist_ok=True)
    stem = os.path.join(out_dir, f"{method}_{condition}_{trial}")
    atomic_savez(stem + ".npz", tcp_pos=tcp, tcp_quat=lg["tcp_quat"], ref_pos=lg["ref_pos"], wrench=lg["wrench"],
                 ff=lg["ff"], log_dt=log_dt, success=bool(ok[0]), outcome=names[0], k_w=float(d["k_w"][i]))
    k = float(d["k_w"][i])
    if not 0 <= arm < ctx.arms:
        raise ValueError(f"arm must be in [0, {ctx.arms}) for {cfg.task}, got {arm}")
    trial_figure(np.arange(tcp.shape[0]) * log_dt, tcp[:, arm], lg["ref_pos"][:, arm], lg["wrench"][:, arm],
                 lg["ff"][:, arm], stem + ".png",
                 f"{method} on {cfg.task} ({condition}), k_w = {k:g}, trial {trial}{f', arm {arm}' if ctx.arms > 1 else ''}: "
                 f"{names[0]}")
    out = {"gif": None}
    if clip or viewer:
        from cmpjax.sim import render
        mdl = ctx.backend(condition).model
        if clip:
            out["gif"] = render.write_clip(mdl, stem + ".gif", log_dt, res.log.qpos[0], tcp, lg["K_pos"],
                                           lg["wrench"][..., :3])
            if out["gif"] is None:
                out["clip_skipped"] = render.gl_unavailable()
        if viewer:
            render.play(mdl, res.log.qpos[0], log_dt)
    diff = float(np.abs(d["tcp_pos"][i] - tcp).max())
    return {"npz": stem + ".npz", "png": stem + ".png", **out, "k_w": k, "pose": int(d["pose"][i]),
            "success": bool(ok[0]), "reason": names[0], "logged_reason": str(d["outcome"][i]),
            "matches_log": bool(names[0] == str(d["outcome"][i]) and diff < 1e-4), "max_abs_diff_m": diff}
