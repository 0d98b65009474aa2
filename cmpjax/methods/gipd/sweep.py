"""Ablation sweeps of trained GIPD-run policies over task physics (``experiments/sweep.py``).

For every method and condition, all cells x seeds x trials of the grid are stacked into ONE batch
of worlds and run as one batched closed-loop rollout; with the mjx backend and several devices the
batch is sharded over ``cmpjax.sim.sharding.world_mesh()`` (same per-trial results as unsharded).
Worlds of seed ``s`` are drawn once per condition and shared by every cell (common random
numbers), so differences between cells come from the swept physics, not from new initial states.

Outputs in the sweep folder: ``sweep.md`` (k/n with 95% Wilson intervals per cell),
``sweep.json`` (rows and per-trial outcomes), ``sweep.png`` (success against each swept
variable), ``stages.json`` (finished (method, condition) batches, reused by ``--resume``).
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.eval import sweep as esweep
from cmpjax.eval import tables
from cmpjax.harness import config as hconfig
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd.config import GIPDConfig, SweepConfig, sweep_methods
from cmpjax.sim import backends, sharding



def grid_cells(cfg: SweepConfig) -> tuple[list[dict], list[str]]:
    """Cells of the config's grid and the names of the swept variables (non-null entries)."""
    grid = {k: list(v) for k, v in dataclasses.asdict(cfg.grid).items() if v is not None}
    return esweep.expand_grid(grid), list(grid)


def make_context(run_cfg: GIPDConfig, sweep_cfg: SweepConfig, run_dir: str, log: Callable[[str], None]) -> pipeline.Context:
    """A pipeline Context over the trained run, with the sweep's backend, threads, episode length
    and (mjx, ``shard``) a world mesh over all local devices."""
    cfg = dataclasses.replace(run_cfg, backend=sweep_cfg.backend, n_threads=sweep_cfg.n_threads,
                              parallel=sweep_cfg.parallel,
                              episode_s=run_cfg.episode_s if sweep_cfg.episode_s is None else sweep_cfg.episode_s)
    kind = backends.resolve_kind(cfg.backend)
    mesh = sharding.world_mesh() if (sweep_cfg.shard and kind == "mjx") else None
    return pipeline.Context(cfg, run_dir, log, mesh=mesh)


def rollout_cells(ctx: pipeline.Context, method: str, condition: str, cells: list[dict], seeds, trials: int):
    """One batched rollout of ``method`` over every cell x seed x trial of ``condition``.

    Worlds are ordered (cell, seed, trial); the batch is padded (copies of the last world) to divide
    over ``ctx.mesh``. Returns ``(Episodes of all B worlds, n real worlds)``.
    """
    if method not in sweep_methods():
        raise ValueError(f"unknown method {method!r}; known: {', '.join(sweep_methods())}")
    task = ctx.task
    cond = ctx.challenging if condition == "challenging" else condition
    model = task.model(cond)
    base = [task.sample_physics(ctx.key_for(f"sweep-{cond}-seed{int(s)}"), trials, cond) for s in seeds]
    worlds = [esweep.apply_cell(task, model, p, c) for c in cells for p in base]
    physics = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *worlds)
    n = int(physics.qpos0.shape[0])
    B = sharding.padded_size(n, ctx.mesh)
    if B > n:
        physics = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], B - n, 0)]), physics)
    fns = pipeline.expert_policy(ctx, cond, physics) if method == "expert" else pipeline.method_policy(ctx, method, B)
    return ctx.run(cond, physics, *fns, label=f"sweep {method} {cond}", privileged=method == "expert"), n


def run_batch(ctx: pipeline.Context, method: str, condition: str, cells: list[dict], seeds, trials: int) -> dict:
    """:func:`rollout_cells` summarised per trial: ``{"success", "reason", "progress"}`` lists of
    shape ``(n_cells, n_seeds, trials)`` (bool, outcome name, final task progress), ``wall_s``,
    ``worlds`` (padded batch) and ``devices``."""
    t0 = time.time()
    eps, n = rollout_cells(ctx, method, condition, cells, seeds, trials)
    shape = (len(cells), len(seeds), trials)
    return {"success": eps.success[:n].reshape(shape).tolist(),
            "reason": np.asarray(eps.failure_reasons()[:n]).reshape(shape).tolist(),
            "progress": eps.progress[:n, -1].reshape(shape).round(4).tolist(),
            "wall_s": time.time() - t0, "worlds": eps.n, "devices": 1 if ctx.mesh is None else int(ctx.mesh.devices.size)}


def run_sweep(ctx: pipeline.Context, sweep_cfg: SweepConfig, stages, log: Callable[[str], None]) -> dict:
    """Every method x condition batch (resumable through ``stages``, a StageRunner) -> summary rows and outcomes."""
    cells, variables = grid_cells(sweep_cfg)
    methods, seeds, trials = list(sweep_cfg.methods), list(sweep_cfg.seeds), sweep_cfg.trials
    conditions = list(dict.fromkeys(c.get("condition", "nominal") for c in cells))
    log(f"[sweep] {len(cells)} cells x {len(seeds)} seeds x {trials} trials, methods {methods}, "
        f"backend {ctx.backend_kind}, {1 if ctx.mesh is None else ctx.mesh.devices.size} device(s)")
    success = {m: np.zeros((len(cells), len(seeds), trials), bool) for m in methods}
    outcomes: dict = {}
    for m in methods:
        for cond in conditions:
            idx = [i for i, c in enumerate(cells) if c.get("condition", "nominal") == cond]
            res = stages.run(f"{m}_{cond}", lambda m=m, cond=cond, idx=idx:
                             run_batch(ctx, m, cond, [cells[i] for i in idx], seeds, trials))
            success[m][idx] = np.asarray(res["success"], bool)
            outcomes[f"{m}_{cond}"] = res
    rows = esweep.summarize(cells, {m: s.reshape(len(cells), -1) for m, s in success.items()})
    return {"cells": cells, "variables": variables, "rows": rows, "outcomes": outcomes}


def report_markdown(result: dict, caption: str) -> str:
    """``sweep.md``: one row per method and cell, ``k/n [lo, hi]``."""
    var = result["variables"]
    body = tables.markdown_table(["Method", *var, "Success"],
                                 [[r["method"], *[r[v] for v in var], tables.success_cell(r["k"], r["n"])]
                                  for r in result["rows"]])
    return f"# Sweep\n\n{body}\n\n_{caption}_\n"


def main(argv: list[str] | None = None) -> str:
    """``experiments/sweep.py``: parse ``argv``, run (or resume) a sweep; returns the sweep folder."""
    import argparse
    import json

    from cmpjax.eval import plots
    from cmpjax.harness import presets
    from cmpjax.harness.cli import resolve_run_dir
    from cmpjax.harness.stages import RunError, StageRunner
    from cmpjax.io import compile_cache, runs

    ap = argparse.ArgumentParser(prog="sweep", description="Batched ablation sweep of a trained GIPD run over task physics",
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=f"presets (--config): {', '.join(presets.names('sweep'))}\n\n"
                                        f"config keys (key=value):\n{hconfig.keys_help(SweepConfig)}")
    ap.add_argument("--config", default="default", help=f"preset ({', '.join(presets.names('sweep'))}) or a YAML path")
    ap.add_argument("--task", default="boxflip", help="with run=null: use the latest finished run of this task")
    ap.add_argument("--out", default="runs", help="root folder of the GIPD runs")
    ap.add_argument("--resume", nargs="?", const="latest", default=None,
                    help="reopen a sweep folder (default: the latest of the run) and skip its finished batches")
    ap.add_argument("overrides", nargs="*", help="key=value, e.g. run=runs/gipd_boxflip/<ts> grid.friction_scale=[0.5,1]")
    args = ap.parse_args(argv)
    cfg = hconfig.parse(SweepConfig, presets.path("sweep", args.config), args.overrides)
    run_dir = cfg.run or runs.latest_run_dir(args.out, f"gipd_{args.task}")
    if not run_dir or not os.path.exists(os.path.join(run_dir, "stages.json")):
        raise RunError(f"no trained GIPD run found (run={cfg.run!r}, looked under {args.out}/gipd_{args.task}); "
                       f"train one with `python experiments/gipd_{args.task}.py` or pass run=RUN_DIR")
    cfg = dataclasses.replace(cfg, run=run_dir)
    if args.resume:
        sweep_dir = resolve_run_dir(run_dir, "sweeps", args.resume)
        cfg = hconfig.load_saved(SweepConfig, os.path.join(sweep_dir, "config.yaml"))
    else:
        sweep_dir = runs.new_run_dir(run_dir, "sweeps")
        runs.atomic_write_text(os.path.join(sweep_dir, "config.yaml"), hconfig.to_yaml(cfg))
    log = runs.Tee(os.path.join(sweep_dir, "log.txt"))
    log(f"[sweep] run={run_dir} sweep={sweep_dir}")
    log(f"[sweep] compilation cache: {compile_cache.enable() or 'off'}")
    run_cfg = hconfig.load_saved(GIPDConfig, os.path.join(run_dir, "config.yaml"))
    ctx = make_context(run_cfg, cfg, run_dir, log)
    t0 = time.time()
    result = run_sweep(ctx, cfg, StageRunner(sweep_dir, log=log), log)
    wall = time.time() - t0
    n_trials = sum(r["n"] for r in result["rows"])
    caption = (f"cmpjax sweep of {run_dir}, task {ctx.task.name}, backend {ctx.backend_kind} on {ctx.device} x "
               f"{1 if ctx.mesh is None else ctx.mesh.devices.size}, seeds {list(cfg.seeds)}, {cfg.trials} trials "
               f"per cell and seed; {n_trials} trials in {wall:.0f} s")
    md = report_markdown(result, caption)
    runs.atomic_write_text(os.path.join(sweep_dir, "sweep.md"), md)
    runs.atomic_write_json(os.path.join(sweep_dir, "sweep.json"),
                           {**result, "config": hconfig.to_dict(cfg), "backend": ctx.backend_kind, "device": ctx.device,
                            "wall_s": wall, "trials_total": n_trials})
    plots.sweep_figure(result["rows"], result["variables"], os.path.join(sweep_dir, "sweep.png"),
                       f"{ctx.task.name}: success vs swept physics")
    log(md)
    log(json.dumps({"trials": n_trials, "wall_s": round(wall, 1)}))
    return sweep_dir
