"""Success pooled over GIPD runs that differ only in their seeds (issue 29's seed protocol).

One training per method and run: the runs of a pool are the same config with other ``seed`` (the
data: worlds, demonstrations, curriculum) and ``train_seed`` (network init, minibatches) values.
:func:`pool_runs` checks that, then gives per condition and method the pooled ``k/n`` with its 95%
Wilson interval, each run's rate and the spread between runs (max - min, percentage points), and
writes ``pool.md`` and ``pool.json``.
"""
from __future__ import annotations

import os

import numpy as np

from cmpjax.eval.tables import markdown_table, success_cell
from cmpjax.harness import config as hconfig
from cmpjax.io import runs
from cmpjax.methods.gipd.merge import load_run

SEED_KEYS = ("seed", "train_seed", "split_seed")


def pool_runs(run_dirs, out_dir: str | None = None) -> tuple[str, dict]:
    """Pool finished runs ``run_dirs``; ``(markdown, summary)``, also written into ``out_dir``.

    Raises:
      FileNotFoundError: a folder is not a finished run. ValueError: fewer than one run, runs that
        differ in a config key other than :data:`SEED_KEYS`, or the same seeds twice.
    """
    run_dirs = list(run_dirs)
    if not run_dirs:
        raise ValueError("pool_runs needs at least one run folder")
    loaded = [load_run(d) for d in run_dirs]
    cfg0 = loaded[0][0]
    seen = set()
    for d, (cfg, _) in zip(run_dirs, loaded):
        clash = [k for k in hconfig.differences(cfg0, cfg) if k not in SEED_KEYS]
        if clash:
            raise ValueError(f"{d} differs from {run_dirs[0]} in {clash}: runs of a pool differ in their seeds only")
        seeds = tuple(getattr(cfg, k) for k in SEED_KEYS)
        if seeds in seen:
            raise ValueError(f"{d} repeats the seeds {dict(zip(SEED_KEYS, seeds))} of another run")
        seen.add(seeds)
    summary = {"task": cfg0.task, "runs": [], "cells": {}}
    for d, (cfg, m) in zip(run_dirs, loaded):
        summary["runs"].append({"dir": os.path.abspath(d), **{k: getattr(cfg, k) for k in SEED_KEYS},
                                "device": m.get("device"), "backend": m.get("backend")})
    rows = []
    for cond in loaded[0][1]["eval"]:
        for method in loaded[0][1]["eval"][cond]:
            per = [(int(m["eval"][cond][method]["success"]), int(m["eval"][cond][method]["n"])) for _, m in loaded]
            k, n = sum(a for a, _ in per), sum(b for _, b in per)
            rates = np.array([a / b for a, b in per]) if all(b for _, b in per) else np.zeros(0)
            spread = float(100 * (rates.max() - rates.min())) if rates.size else 0.0
            summary["cells"].setdefault(cond, {})[method] = {"k": k, "n": n, "per_run": per, "spread_pp": spread}
            rows.append([cond, method, success_cell(k, n), " ".join(f"{a}/{b}" for a, b in per), f"{spread:.0f}"])
    md = (f"# {cfg0.task}: success pooled over {len(loaded)} runs (one training per method and run)\n\n"
          + markdown_table(["condition", "method", "pooled [95% Wilson]", "per run", "spread (pp)"], rows)
          + "\n\nRuns (seed / train_seed): " + ", ".join(f"{r['seed']}/{r['train_seed']}" for r in summary["runs"]) + "\n")
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        runs.atomic_write_text(os.path.join(out_dir, "pool.md"), md)
        runs.atomic_write_json(os.path.join(out_dir, "pool.json"), summary)
    return md, summary
