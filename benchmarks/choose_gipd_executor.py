"""GIPD's executor constants (eqs. 19-23, which the paper leaves unset) chosen on validation worlds.

On a finished GIPD run: its saved GIPD policy on the run's validation worlds (``--condition
nominal``, the default: the checkpoint selection's ``select-nominal`` worlds and rollout key;
``challenging``: the task's challenging condition's ``select-<condition>`` worlds; never the
evaluation worlds) once per candidate value of one ``executor.*`` key, everything else as the run
was configured. On the nominal worlds the run's own value reproduces its checkpoint selection's
score (``select_gipd`` in ``stages.json``), which the JSON repeats as a check. Per candidate: validation successes, the
failure reasons, and the median over episodes of the peak push along the interaction direction
(``-wrench . n``, N) and of the share of the episode the correction sits at ``rho_max``.
Prints ONE JSON object.

    python benchmarks/choose_gipd_executor.py runs/gipd_lego/<ts> --key rho_max --values 0.03 0.06 0.1 \
        [--n 10] [--condition nominal|challenging]
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from cmpjax.harness import config as hconfig
from cmpjax.io import compile_cache
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd.config import ExecutorConfig, GIPDConfig

KEYS = tuple(f.name for f in dataclasses.fields(ExecutorConfig))


def candidate_summary(eps, rho_max: float) -> dict:
    """Successes, failure reasons and the medians described in the module docstring, for one
    :class:`~cmpjax.methods.gipd.episodes.Episodes` batch."""
    push, at_max = eps.push_along_direction().max(1), eps.at_rho_max(rho_max)
    return {"successes": int(eps.success.sum()), "n": int(eps.success.shape[0]),
            "outcomes": dict(collections.Counter(eps.failure_reasons())),
            "median_peak_push_N": round(float(np.median(push)), 2),
            "median_at_rho_max_share": round(float(np.median(at_max)), 3)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--key", required=True, choices=KEYS, help="the executor.* key to vary")
    ap.add_argument("--values", type=float, nargs="+", required=True, help="candidate values (SI units)")
    ap.add_argument("--n", type=int, default=None, help="validation worlds (default: the run's select.trials)")
    ap.add_argument("--condition", choices=("nominal", "challenging"), default="nominal",
                    help="whose validation worlds: nominal (the checkpoint selection's) or the task's challenging one")
    args = ap.parse_args(argv)
    if not os.path.exists(os.path.join(args.run_dir, "data", "policy_gipd")):
        raise SystemExit(f"{args.run_dir!r} has no trained GIPD policy (data/policy_gipd)")
    cfg = hconfig.load_saved(GIPDConfig, os.path.join(args.run_dir, "config.yaml"))
    n = cfg.select.trials if args.n is None else args.n
    if n < 1:
        raise SystemExit(f"--n must be >= 1 (the run's select.trials is {cfg.select.trials}), got {n}")
    compile_cache.enable()
    stages = Path(args.run_dir, "stages.json")
    selected = json.loads(stages.read_text()).get("select_gipd") if stages.exists() else None
    out = {"run": os.path.abspath(args.run_dir), "task": cfg.task, "key": f"executor.{args.key}",
           "run_value": getattr(cfg.executor, args.key), "validation_worlds": n, "condition": None,
           "select_gipd": selected, "candidates": []}
    for v in args.values:
        c = dataclasses.replace(cfg, executor=dataclasses.replace(cfg.executor, **{args.key: v}))
        ctx = pipeline.Context(c, args.run_dir, lambda m: None)
        out["condition"] = cond = ctx.challenging if args.condition == "challenging" else "nominal"
        eps = pipeline.validate(ctx, "gipd", cond, n, label=f"validate {args.key}={v}")
        rho_max = float(ctx.exec_params.rho_max)
        out["candidates"].append({"value": v, **candidate_summary(eps, rho_max)})
    print(json.dumps(out))
    return out


if __name__ == "__main__":  # pragma: no cover
    main()
