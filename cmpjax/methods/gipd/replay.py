"""Replay one evaluation trial of a finished GIPD run (``python -m cmpjax replay RUN ...``).

The trial is re-simulated from the run's saved config, seeds and trained weights: the evaluation
rollout of its method and condition runs again (the same worlds, keys and batch, so the same
floats; a trial's sensor noise is drawn with its batch), and trial ``N`` of it is saved beside
the logged one with a plot of its pose, reference, wrench, stiffness and gate signals over time,
a rendered clip (``cmpjax.sim.render``; skipped with a note where there is no OpenGL) and, with
``viewer=True`` where a display exists, MuJoCo's interactive viewer playing it back.
"""
from __future__ import annotations

import os

import numpy as np

from cmpjax.harness import config as hconfig
from cmpjax.methods.gipd.config import GIPDConfig


def replay(run_dir: str, method: str, trial: int, condition: str = "nominal", log=print, clip: bool = True,
           viewer: bool = False) -> dict:
    """Re-simulate trial ``trial`` of ``method``'s ``condition`` evaluation (``"nominal"`` or
    ``"challenging"``) of ``run_dir``. Writes ``replay/<method>_<condition>_<trial>.{npz,png,gif}``.

    Returns:
      ``{"npz", "png", "gif", "success", "reason", "matches_log", "max_abs_diff_m"}``: ``gif`` is
      None with ``clip=False`` or without OpenGL (``clip_skipped`` then says why); ``matches_log``
      compares the replayed TCP path with the run's logged one (None when the run kept no log).

    Raises:
      FileNotFoundError / ValueError: not a GIPD run, unknown method or condition, trial out of range.
    """
    from cmpjax.eval import plots
    from cmpjax.methods.gipd import pipeline
    from cmpjax.methods.gipd.episodes import Episodes

    cfg = hconfig.load_saved(GIPDConfig, os.path.join(run_dir, "config.yaml"))
    if method not in cfg.eval.methods:
        raise ValueError(f"run {run_dir} evaluated {list(cfg.eval.methods)}, not {method!r}")
    if condition not in ("nominal", "challenging"):
        raise ValueError(f"condition must be 'nominal' or 'challenging', got {condition!r}")
    n = cfg.eval.nominal_trials if condition == "nominal" else cfg.eval.challenging_trials
    if not 0 <= trial < n:
        raise ValueError(f"trial must be in [0, {n}) for the {condition} evaluation, got {trial}")
    ctx = pipeline.Context(cfg, run_dir, log)
    cond = "nominal" if condition == "nominal" else ctx.challenging
    eps = pipeline.evaluate(ctx, method, cond, n, log_qpos=clip or viewer).take([trial])
    out = os.path.join(run_dir, "replay")
    os.makedirs(out, exist_ok=True)
    stem = os.path.join(out, f"{method}_{cond}_{trial}")
    eps.save(stem + ".npz")
    plots.trial_figure(eps, 0, stem + ".png", f"{method} on {cfg.task}, {cond} trial {trial}")
    out = {"gif": None}
    model = ctx.backend(cond).model
    if clip:
        from cmpjax.sim import render
        out["gif"] = render.write_clip(model, stem + ".gif", eps.log_dt, eps.qpos[0], eps.tcp_pos[0], eps.ref_K[0],
                                       eps.wrench[0, :, :3])
        if out["gif"] is None:
            out["clip_skipped"] = render.gl_unavailable()
    if viewer:
        from cmpjax.sim import render
        render.play(model, eps.qpos[0], eps.log_dt)
    logged = ctx.path(f"eval_{method}_{cond}.npz")
    diff = None
    if os.path.exists(logged):
        diff = float(np.abs(Episodes.load(logged).take([trial]).tcp_pos - eps.tcp_pos).max())
    return {"npz": stem + ".npz", "png": stem + ".png", **out, "success": bool(eps.success[0]),
            "reason": eps.failure_reasons()[0], "matches_log": None if diff is None else diff == 0.0,
            "max_abs_diff_m": diff}
