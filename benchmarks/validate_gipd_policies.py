"""Saved policies of finished GIPD-pipeline runs on their validation worlds, per condition.

For each run and method: successes and failure reasons on the first ``--n`` validation worlds of
each ``--conditions`` entry (``pipeline.validate``: key ``select-<condition>``, the checkpoint
selection's worlds for ``nominal``; never the evaluation worlds, key ``eval-<condition>``). What a
training option is chosen by when the checkpoint selection's nominal worlds cannot tell the
candidates apart (e.g. both at 10/10): compare the runs of each candidate on the same data and
training seeds. ``challenging`` names the task's challenging condition. Prints ONE JSON object
(each run's row also goes to stderr as it finishes).

    python benchmarks/validate_gipd_policies.py RUN [RUN ...] [--methods gipd] [--conditions nominal challenging] [--n 20]
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys

from cmpjax.harness import config as hconfig
from cmpjax.io import compile_cache
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd.config import GIPDConfig


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--methods", nargs="+", default=["gipd"])
    ap.add_argument("--conditions", nargs="+", default=["nominal", "challenging"])
    ap.add_argument("--n", type=int, default=20, help="validation worlds per condition")
    args = ap.parse_args(argv)
    if args.n < 1:
        raise SystemExit(f"--n must be >= 1, got {args.n}")
    for run in args.runs:
        for m in args.methods:
            if not os.path.exists(os.path.join(run, "data", f"policy_{m}")):
                raise SystemExit(f"{run!r} has no trained {m} policy (data/policy_{m})")
    compile_cache.enable()
    out = {"validation_worlds": args.n, "runs": []}
    for run in args.runs:
        cfg = hconfig.load_saved(GIPDConfig, os.path.join(run, "config.yaml"))
        ctx = pipeline.Context(cfg, run, lambda m: None)
        row = {"run": os.path.abspath(run), "task": cfg.task, "seed": cfg.seed, "train_seed": ctx.train_seed}
        for m in args.methods:
            for c in args.conditions:
                cond = ctx.challenging if c == "challenging" else c
                eps = pipeline.validate(ctx, m, cond, args.n)
                row[f"{m}_{cond}"] = {"successes": int(eps.success.sum()),
                                      "outcomes": dict(collections.Counter(eps.failure_reasons()))}
        out["runs"].append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    totals = collections.Counter()
    for row in out["runs"]:
        for k, v in row.items():
            if isinstance(v, dict):
                totals[k] += v["successes"]
    out["totals"] = {k: f"{v}/{args.n * len(out['runs'])}" for k, v in totals.items()}
    print(json.dumps(out))
    return out


if __name__ == "__main__":  # pragma: no cover
    main()
