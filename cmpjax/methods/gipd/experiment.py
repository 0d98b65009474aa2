"""Command-line entry point shared by ``experiments/gipd_{boxflip,mcb,lego}.py``.

    python experiments/gipd_boxflip.py [--config default|full|PATH] [--resume [RUN_DIR]]
                                       [--reuse-data RUN_DIR] [--out runs] [key=value ...]

Resolves the config (defaults <- preset <- overrides, unknown keys rejected), opens a run folder
``<out>/gipd_<task>/<timestamp>/`` (or reopens one with ``--resume``), writes the resolved
``config.yaml`` and runs :func:`cmpjax.methods.gipd.pipeline.run_pipeline`, whose stages are
skipped on resume when already done. ``--reuse-data RUN_DIR`` starts a new run from the finished
data stages (demos, labels, curriculum, timing) of RUN_DIR, e.g. to retrain with ``train_seed=1``.
Everything printed is also appended to ``<run>/log.txt``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from cmpjax.io import compile_cache
from cmpjax.io import config as config_io
from cmpjax.io import runs
from cmpjax.methods.gipd.defaults import DEFAULTS

TASKS = ("boxflip", "mcb", "lego")


def resolve_preset(name_or_path: str, config_dir: Path, task: str) -> Path:
    """``default``/``full`` name a preset in ``config_dir`` (task-specific file first)."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        if not p.exists():
            raise FileNotFoundError(f"config file not found: {p}")
        return p
    for cand in (config_dir / f"{task}_{name_or_path}.yaml", config_dir / f"{name_or_path}.yaml"):
        if cand.exists():
            return cand
    raise FileNotFoundError(f"no preset {name_or_path!r} in {config_dir} "
                            f"(expected {task}_{name_or_path}.yaml or {name_or_path}.yaml)")


def main(task: str, argv: list[str] | None = None, config_dir: str | os.PathLike | None = None) -> str:
    """Parse ``argv``, run the GIPD pipeline for ``task``; returns the run folder."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    config_dir = Path(config_dir) if config_dir else Path(__file__).resolve().parents[3] / "configs" / "gipd"
    ap = argparse.ArgumentParser(prog=f"gipd_{task}", description=f"GIPD vs DP vs ACP on {task} (GIPD Tables II-IV)")
    ap.add_argument("--config", default="default", help="preset name in configs/gipd (default, full) or a YAML path")
    ap.add_argument("--resume", nargs="?", const="latest", default=None,
                    help="reopen a run folder (default: the latest) and skip its finished stages")
    ap.add_argument("--reuse-data", metavar="RUN_DIR", default=None,
                    help="new run that starts from RUN_DIR's finished data stages (demos, labels, curriculum, "
                         "timing); only training and evaluation keys may differ, e.g. train_seed=1")
    ap.add_argument("--out", default="runs", help="root folder for run folders")
    ap.add_argument("overrides", nargs="*", help="key=value overrides, e.g. eval.nominal_trials=50")
    args = ap.parse_args(argv)

    preset = resolve_preset(args.config, config_dir, task)
    cfg = config_io.load_config(DEFAULTS, preset, [f"task={task}", *args.overrides])
    name = f"gipd_{task}"
    if args.resume and args.reuse_data:
        raise ValueError("--resume and --reuse-data exclude each other: --resume reopens a run, "
                         "--reuse-data starts a new one")
    if args.reuse_data:
        if not os.path.isdir(args.reuse_data):
            raise FileNotFoundError(f"--reuse-data: no run folder {args.reuse_data!r}")
        from cmpjax.methods.gipd import pipeline
        pipeline.check_data_reusable(args.reuse_data, cfg)   # before a run folder is made
    if args.resume:
        run_dir = runs.latest_run_dir(args.out, name) if args.resume == "latest" else args.resume
        if not run_dir or not os.path.isdir(run_dir):
            raise FileNotFoundError(f"--resume: no run folder found ({args.resume!r} under {args.out}/{name})")
        saved = config_io.load_yaml(os.path.join(run_dir, "config.yaml"))
        if args.overrides or args.config != "default":
            changed = config_io.apply_overrides(saved, args.overrides)
            if changed != saved:
                raise ValueError("--resume reuses the run's saved config; overrides would change it. "
                                 "Start a new run instead.")
        cfg = config_io.merge(DEFAULTS, saved, where=f"{run_dir}/config.yaml")   # keys added since keep defaults
    else:
        run_dir = runs.new_run_dir(args.out, name)
        runs.atomic_write_text(os.path.join(run_dir, "config.yaml"), config_io.dump_yaml(cfg))
    log = runs.Tee(os.path.join(run_dir, "log.txt"))
    log(f"[gipd] task={task} preset={preset.name} run={run_dir}")
    log(f"[gipd] compilation cache: {compile_cache.enable() or 'off'}")
    from cmpjax.methods.gipd import pipeline  # heavy imports after argument errors are reported

    if args.reuse_data:
        pipeline.reuse_data_stages(args.reuse_data, run_dir, cfg, log)

    t0 = time.time()
    pipeline.run_pipeline(cfg, run_dir, runs.Stages(run_dir, log=log), log)
    log(f"[gipd] done in {time.time() - t0:.0f} s; results in {run_dir}")
    return run_dir


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1] if len(sys.argv) > 1 else "boxflip", sys.argv[2:])
