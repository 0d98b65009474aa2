"""One comparison report from per-method GIPD runs (Tables II-IV over all their methods).

The methods of one comparison may train and evaluate as separate processes, e.g. side by side on
one GPU: ``--reuse-data DATA_RUN eval.methods=[gipd]``, ``[acp]``, ``[dp]``, each under its own
``--out``. A method's training seed and its evaluation worlds depend on the run's seeds and the
method's name only (``Context.key_for``, ``_train_cfg``), never on which other methods the run
holds, so such runs give the numbers one run of all methods gives. :func:`merge_runs` checks that
the runs really are one comparison (same config but ``MAY_DIFFER``, same data-stage results,
same backend and device, each method once) and writes the combined ``tables.md``,
``metrics.json`` (with ``merged_from``), ``config.yaml`` and the Fig. 4 plot into a new folder.
"""
from __future__ import annotations

import os

from cmpjax.harness import config as hconfig
from cmpjax.io import runs
from cmpjax.methods import METHODS
from cmpjax.methods.gipd.config import GIPDConfig
from cmpjax.methods.gipd.pipeline import DATA_STAGES
from cmpjax.methods.gipd.report import render_report

# Config keys the runs of one comparison may differ in: which methods each ran, and how the C
# engine spread its worlds over workers (every world steps alone: the same floats either way).
MAY_DIFFER = ("eval.methods", "n_threads", "parallel")

INFO_KEYS = ("task", "backend", "device", "seed", "train_seed")


def load_run(run_dir: str) -> tuple[GIPDConfig, dict]:
    """``(config, metrics)`` of a finished GIPD run folder (``FileNotFoundError`` otherwise)."""
    for name in ("config.yaml", "metrics.json"):
        if not os.path.isfile(os.path.join(run_dir, name)):
            raise FileNotFoundError(f"{run_dir}: no {name} (not a finished GIPD run)")
    cfg = hconfig.load_saved(GIPDConfig, os.path.join(run_dir, "config.yaml"))
    return cfg, runs.read_json(os.path.join(run_dir, "metrics.json"))


def merge_runs(run_dirs, out_dir: str) -> str:
    """Merge finished runs ``run_dirs`` (each evaluating some of the methods) into ``out_dir``.

    Raises:
      FileNotFoundError: a folder is not a finished run. ValueError: the runs differ in a config
        key other than ``MAY_DIFFER``, in their data stages' results or in ``INFO_KEYS``, or a
        method appears in two runs. Returns the Markdown report.
    """
    run_dirs = list(run_dirs)
    if not run_dirs:
        raise ValueError("merge_runs needs at least one run folder")
    if os.path.exists(os.path.join(out_dir, "metrics.json")):
        raise FileExistsError(f"{out_dir} already holds a report; choose another --out")
    loaded = [load_run(d) for d in run_dirs]
    cfg0, m0 = loaded[0]
    owner: dict[str, str] = {}
    for d, (cfg, m) in zip(run_dirs, loaded):
        clash = [k for k in hconfig.differences(cfg0, cfg) if k not in MAY_DIFFER]
        if clash:
            raise ValueError(f"{d} differs from {run_dirs[0]} in {clash}: not one comparison")
        for k in (*INFO_KEYS, *DATA_STAGES):
            if m.get(k) != m0.get(k):
                raise ValueError(f"{d} differs from {run_dirs[0]} in {k!r} "
                                 f"({m.get(k)!r} vs {m0.get(k)!r}): not one comparison")
        for meth in m["eval"]["nominal"]:
            if meth in owner:
                raise ValueError(f"method {meth!r} is in both {owner[meth]} and {d}")
            owner[meth] = d
    order = [x for x in METHODS.names(paper="gipd") if x in owner]
    metrics = {d: m for d, (_, m) in zip(run_dirs, loaded)}
    results = {k: m0[k] for k in DATA_STAGES}
    for section in ("train", "select"):
        results[section] = {x: metrics[owner[x]][section][x] for x in order if x in metrics[owner[x]][section]}
    results["eval"] = {c: {x: metrics[owner[x]]["eval"][c][x] for x in order} for c in ("nominal", "challenging")}
    cfg = hconfig.updated(cfg0, {"eval.methods": order})
    os.makedirs(out_dir, exist_ok=True)
    runs.atomic_write_text(os.path.join(out_dir, "config.yaml"), hconfig.to_yaml(cfg))
    info = {k: m0[k] for k in INFO_KEYS}
    info["merged_from"] = {x: os.path.abspath(owner[x]) for x in order}
    logs = {x: os.path.join(owner[x], "data", f"eval_{x}_nominal.npz") for x in order}
    logs = {x: p for x, p in logs.items() if os.path.isfile(p)}   # logs not kept (an unpacked run.tgz): no Fig. 4
    return render_report(out_dir, cfg, info, results, logs)
