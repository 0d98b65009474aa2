"""Diagnostic: how much the checkpoint choice matters. Evaluates EVERY kept checkpoint of each
trained method of a finished GIPD run on that run's own evaluation worlds (same keys as its
Tables III-IV) and writes ``checkpoints.json`` into the run folder.

This looks at the evaluation worlds, so it must never be used to choose a checkpoint (the
pipeline's ``select`` stage chooses on validation worlds); it measures what a choice costs.

``--steps saved`` evaluates only the run's saved (selected) policies; ``key=value`` overrides of
execution settings (:data:`EXECUTION_KEYS`: the trained weights do not depend on them) measure an
execution change on the same policies and worlds, e.g. ``policy.clip_stiffness=true``.

    python experiments/gipd_checkpoints.py runs/gipd_boxflip/<ts> [--methods gipd,acp] [--nominal 50] \
        [--challenging 20] [--steps all|saved|6,12] [--restart R] [--out checkpoints.json] [key=value ...]

``--restart R`` looks at the checkpoints of training restart ``R`` (``select.restarts``; default 0, the first).
"""
from __future__ import annotations

import argparse
import os

from cmpjax.harness import config as hconfig
from cmpjax.io import checkpoints, compile_cache, runs
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd.config import GIPDConfig

# Settings read only at execution time (prefixes): changing them needs no retraining.
EXECUTION_KEYS = ("policy.clip_stiffness", "policy.anchor", "policy.execute_steps", "policy.ddim_steps", "executor.",
                  "impedance.", "dp.stiffness", "acp.max_pos_step", "acp.max_rot_step")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="gipd_checkpoints", description=" ".join(__doc__.split("\n\n")[0].split()))
    ap.add_argument("run_dir")
    ap.add_argument("--methods", default=None, help="comma list (default: the run's eval.methods)")
    ap.add_argument("--nominal", type=int, default=None, help="nominal trials (default: the run's; 0 skips)")
    ap.add_argument("--challenging", type=int, default=None, help="challenging trials (default: the run's; 0 skips)")
    ap.add_argument("--steps", default="all", help="all | saved (the run's selected policies) | comma list")
    ap.add_argument("--restart", type=int, default=0, help="which training's checkpoints (select.restarts; 0: the first)")
    ap.add_argument("--out", default="checkpoints.json", help="JSON written into the run folder")
    ap.add_argument("overrides", nargs="*", help=f"execution settings key=value ({', '.join(EXECUTION_KEYS)})")
    args = ap.parse_intermixed_args(argv)
    cfg_path = os.path.join(args.run_dir, "config.yaml")
    if not os.path.isfile(cfg_path):
        raise SystemExit(f"no run folder {args.run_dir!r} (missing config.yaml)")
    cfg = hconfig.load_saved(GIPDConfig, cfg_path)
    changed = hconfig.with_overrides(cfg, args.overrides)
    bad = [k for k in hconfig.differences(cfg, changed) if not k.startswith(EXECUTION_KEYS)]
    if bad:
        raise SystemExit(f"only execution settings may be overridden ({', '.join(EXECUTION_KEYS)}); got {bad}")
    cfg = changed
    compile_cache.enable()
    ctx = pipeline.Context(cfg, args.run_dir, print)
    methods = args.methods.split(",") if args.methods else list(cfg.eval.methods)
    pick = lambda given, default: default if given is None else given
    conds = [(c, n) for c, n in (("nominal", pick(args.nominal, cfg.eval.nominal_trials)),
                                 (ctx.challenging, pick(args.challenging, cfg.eval.challenging_trials)))
             if n > 0]
    out = {"run": os.path.abspath(args.run_dir), "overrides": list(args.overrides), "methods": {}}
    for method in methods:
        tag = pipeline.restart_tag(method, args.restart)
        if not os.path.isdir(ctx.path(f"ckpt_{tag}")):
            raise SystemExit(f"{method} has no training restart {args.restart} in this run (no ckpt_{tag})")
        model = pipeline.load_method(ctx, method) if args.steps == "saved" else pipeline.load_method(ctx, method, args.restart)
        mgr = checkpoints.Manager(ctx.path(f"ckpt_{tag}"), keep=None)
        if args.steps == "saved":
            steps = ["saved"]
        else:
            steps = mgr.all_steps() if args.steps == "all" else [int(s) for s in args.steps.split(",")]
            missing = sorted(set(steps) - set(mgr.all_steps()))
            if missing:
                raise SystemExit(f"{method} has no checkpoints {missing}; kept: {mgr.all_steps()}")
        rows = {}
        for step in steps:
            cand = model if step == "saved" else pipeline.checkpoint_model(model, mgr, step)
            rows[str(step)] = {}
            for cond, n in conds:
                eps = pipeline.evaluate(ctx, method, cond, n, cand)
                rows[str(step)][cond] = {"success": int(eps.success.sum()), "n": n}
            print(f"[checkpoints] {method} step {step}: {rows[str(step)]}", flush=True)
        mgr.close()
        out["methods"][method] = rows
    runs.atomic_write_json(os.path.join(args.run_dir, args.out), out)
    return out


if __name__ == "__main__":
    main()
