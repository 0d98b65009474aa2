"""The command line every experiment shares (``experiments/<paper>_<task>.py``).

    python experiments/gipd_boxflip.py [--config PRESET|PATH] [--resume [RUN]] [--reuse-data RUN]
                                       [--rerun STAGE ...] [--out runs] [key=value ...]

:func:`main` parses the arguments and the typed config before anything heavy is imported (``--help``
and config errors come at once), opens the run folder ``<out>/<name>/<timestamp>/`` (or reopens
one with ``--resume``), writes the resolved ``config.yaml`` and hands a
:class:`~cmpjax.harness.stages.StageRunner` to the experiment's ``run``. :func:`entry` is
:func:`main` for a terminal: expected errors print one line naming what is wrong (exit 2), and
Ctrl-C says how to resume (exit 130).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from dataclasses import dataclass
from typing import Sequence

from cmpjax.harness import config as hconfig
from cmpjax.harness import presets
from cmpjax.harness.stages import RunError
from cmpjax.io import runs


def _resolve(ref: str):
    module, attr = ref.split(":")
    return getattr(importlib.import_module(module), attr)


@dataclass(frozen=True)
class Experiment:
    """One experiment's entry point.

    Attributes:
      name: run folder name under ``--out`` (``gipd_boxflip``).  prog: the command's name in messages.
      presets: folder of its presets in ``cmpjax/configs``.  schema: ``"module:Class"`` of its typed
        config (a light module: no JAX).  description: ``--help``'s first line.
      fixed: overrides always applied (``task=boxflip``).
      run: ``"module:function"``, ``run(cfg, run_dir, runner, log) -> results``.
      plan: ``"module:function"``, ``plan(cfg) -> stage names`` for ``[stage i/n]`` and ``--rerun``.
      reuse: ``"module:function"``, ``reuse(src_run, run_dir, cfg, log)`` for ``--reuse-data``, with
        ``check_reuse(src_run, cfg)`` run before a run folder is made; None: no ``--reuse-data``.
    """
    name: str
    prog: str
    presets: str
    schema: str
    description: str
    run: str
    plan: str
    fixed: tuple[str, ...] = ()
    reuse: str | None = None
    check_reuse: str | None = None


def task_experiment(paper: str, task: str, *, schema: str, pipeline: str, description: str,
                    reuse: bool = False) -> Experiment:
    """``paper``'s experiment on registered task ``task``: run folder and command ``<paper>_<task>``,
    presets ``cmpjax/configs/<paper>``, ``task=<task>`` fixed, ``run_pipeline``/``stage_plan`` (and
    with ``reuse`` ``reuse_data_stages``/``check_data_reusable``) of module ``pipeline``;
    ``description`` may name ``{task}`` and ``{what}`` (the task's one-line description).

    Raises:
      ValueError: ``task`` is another paper's (naming ``paper``'s tasks).
    """
    from cmpjax.sim.tasks import TASKS
    spec = TASKS.get(task)
    if spec.paper != paper:
        raise ValueError(f"task {task!r} belongs to the {spec.paper} experiment, not the {paper} one; "
                         f"{paper} tasks: {', '.join(TASKS.names(paper=paper))}")
    return Experiment(name=f"{paper}_{task}", prog=f"{paper}_{task}", presets=paper, schema=schema,
                      description=description.format(task=task, what=spec.description),
                      run=f"{pipeline}:run_pipeline", plan=f"{pipeline}:stage_plan", fixed=(f"task={task}",),
                      reuse=f"{pipeline}:reuse_data_stages" if reuse else None,
                      check_reuse=f"{pipeline}:check_data_reusable" if reuse else None)


def parser(exp: Experiment) -> argparse.ArgumentParser:
    schema = _resolve(exp.schema)
    fixed = {f.split("=")[0] for f in exp.fixed}
    keys = "\n".join(line for line in hconfig.keys_help(schema).splitlines() if line.split()[0] not in fixed)
    ap = argparse.ArgumentParser(
        prog=exp.prog, description=exp.description, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"presets (--config): {', '.join(presets.names(exp.presets))}\n\nconfig keys (key=value):\n{keys}")
    ap.add_argument("--config", default="default",
                    help=f"preset name ({', '.join(presets.names(exp.presets))}) or a YAML path (default: default)")
    ap.add_argument("--resume", nargs="?", const="latest", default=None, metavar="RUN",
                    help="reopen a run folder (default: the latest) and skip its finished stages")
    if exp.reuse:
        ap.add_argument("--reuse-data", metavar="RUN", default=None,
                        help="new run that starts from RUN's finished data stages; only training and "
                             "evaluation keys may differ, e.g. train_seed=1")
    ap.add_argument("--rerun", action="append", default=[], metavar="STAGE",
                    help="with --resume: run STAGE again, with every stage after it (repeatable)")
    ap.add_argument("--out", default="runs", help="root folder of run folders (default: runs)")
    ap.add_argument("overrides", nargs="*", help="key=value overrides, e.g. eval.nominal_trials=50 (keys below)")
    return ap


def resolve_run_dir(out: str, name: str, resume: str) -> str:
    """``--resume``'s run folder: ``resume`` itself, or the latest under ``out/name`` for ``"latest"``."""
    run_dir = runs.latest_run_dir(out, name) if resume == "latest" else resume
    if not run_dir or not os.path.isfile(os.path.join(run_dir, "config.yaml")):
        raise RunError(f"--resume: no run folder found ({resume!r}; looked for config.yaml under "
                       f"{run_dir or os.path.join(out, name)})")
    return run_dir


def main(exp: Experiment, argv: Sequence[str] | None = None) -> str:
    """Parse ``argv``, open the run folder and run the experiment; returns the run folder.

    Raises:
      ConfigError / RunError / FileNotFoundError / ValueError: bad arguments, config or run folder,
        each raised before any stage runs and naming what is wrong.
    """
    args = parser(exp).parse_args(argv)
    schema = _resolve(exp.schema)
    reuse = getattr(args, "reuse_data", None)
    if args.resume and reuse:
        raise hconfig.ConfigError("--resume and --reuse-data exclude each other: --resume reopens a run, "
                                  "--reuse-data starts a new one")
    if args.rerun and not args.resume:
        raise hconfig.ConfigError("--rerun needs --resume: it reruns stages of an existing run")
    if args.resume:
        run_dir = resolve_run_dir(args.out, exp.name, args.resume)
        cfg = hconfig.load_saved(schema, os.path.join(run_dir, "config.yaml"))
        changed = hconfig.differences(cfg, hconfig.with_overrides(cfg, args.overrides)) if args.overrides else []
        if changed or args.config != "default":
            raise hconfig.ConfigError(f"--resume reuses the run's saved config; the overrides would change {changed or '--config'}. "
                                      "Start a new run instead (--reuse-data RUN keeps its data stages).")
    else:
        cfg = hconfig.parse(schema, presets.path(exp.presets, args.config), [*exp.fixed, *args.overrides])
        if reuse:
            if not os.path.isdir(reuse):
                raise FileNotFoundError(f"--reuse-data: no run folder {reuse!r}")
            _resolve(exp.check_reuse)(reuse, cfg)
        run_dir = runs.new_run_dir(args.out, exp.name)
        runs.atomic_write_text(os.path.join(run_dir, "config.yaml"), hconfig.to_yaml(cfg))
    log = runs.Tee(os.path.join(run_dir, "log.txt"))
    log(f"[{exp.prog}] preset={args.config} run={run_dir}")
    from cmpjax.harness.stages import StageRunner
    from cmpjax.io import compile_cache
    log(f"[{exp.prog}] compilation cache: {compile_cache.enable() or 'off'}")
    runner = StageRunner(run_dir, log, rerun=args.rerun, plan=_resolve(exp.plan)(cfg))
    if reuse:
        _resolve(exp.reuse)(reuse, run_dir, cfg, log)
        runner = StageRunner(run_dir, log, plan=runner.plan)
    t0 = time.time()
    try:
        _resolve(exp.run)(cfg, run_dir, runner, log)
    except KeyboardInterrupt:
        log(f"[{exp.prog}] interrupted after {time.time() - t0:.0f} s; finished stages are saved. Continue with:\n"
            f"    {exp.prog} --resume {run_dir}")
        raise
    except Exception as e:
        log(f"[{exp.prog}] failed: {type(e).__name__}: {e}\n[{exp.prog}] finished stages are saved; once fixed, "
            f"continue with: {exp.prog} --resume {run_dir}")
        raise
    log(f"[{exp.prog}] done in {time.time() - t0:.0f} s; results in {run_dir}")
    return run_dir


EXPECTED = (hconfig.ConfigError, RunError, FileNotFoundError, FileExistsError, ValueError)


def entry(exp: Experiment, argv: Sequence[str] | None = None) -> None:
    """:func:`main` for a terminal: one line per expected error (exit 2), a resume hint on Ctrl-C (130)."""
    try:
        main(exp, sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:
        sys.exit(130)
    except EXPECTED as e:
        print(f"{exp.prog}: error: {e}", file=sys.stderr)
        sys.exit(2)
