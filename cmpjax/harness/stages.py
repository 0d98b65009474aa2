"""The stage runner: named stages of one run, recorded in ``<run>/stages.json``, resumable.

``StageRunner.run(name, fn, outputs)`` returns the stored result of a finished stage or calls
``fn()``, checks that it wrote its declared ``outputs`` (paths relative to the run folder), and
records ``{"result", "wall_s", "outputs", "finished"}`` atomically. After each stage it drops the
programs the stage compiled from memory (:func:`cmpjax.io.compile_cache.release`: over a long run
they would exhaust the process's memory mappings; the persistent cache reloads any needed again).
A stage killed halfway is not recorded: every file is written atomically (``cmpjax.io.runs``), so
what it leaves is either absent or whole, and ``--resume`` runs it again. ``rerun`` names stages to
run again on resume; they and every stage recorded after them are dropped (later stages may depend
on them).
"""
from __future__ import annotations

import datetime as _dt
import glob
import json
import os
import shutil
import sys
import time
from typing import Any, Callable, Iterable, Sequence

from cmpjax.io import compile_cache
from cmpjax.io.runs import atomic_write_json, to_jsonable


class RunError(RuntimeError):
    """A run folder that cannot be used (corrupt or missing record, missing stage output)."""


def read_stages(run_dir: str) -> dict[str, dict]:
    """``stages.json`` of ``run_dir`` ({} when absent); a corrupt file is a RunError naming it."""
    path = os.path.join(run_dir, "stages.json")
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            done = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"{path} is corrupt ({e}); delete it to rerun every stage, or restore it") from None
    if not isinstance(done, dict) or not all(isinstance(v, dict) and "result" in v for v in done.values()):
        raise RunError(f"{path} is not a cmpjax stage record (expected {{stage: {{result, wall_s, ...}}}})")
    return done


class StageRunner:
    """Runs and records the stages of one run folder; ``log`` receives one line per stage.

    Args:
      run_dir: the run folder.  log: line logger.
      rerun: stage names to run again (with every stage recorded after them).
      plan: the names of the stages this run will ask for, in order (for ``[stage i/n]`` lines).
    """

    def __init__(self, run_dir: str, log: Callable[[str], None] = print, rerun: Iterable[str] = (),
                 plan: Sequence[str] = ()):
        self.run_dir, self.log, self.plan = run_dir, log, list(plan)
        self.path = os.path.join(run_dir, "stages.json")
        self.done = read_stages(run_dir)
        for stale in glob.glob(os.path.join(run_dir, "**", ".tmp-*"), recursive=True):
            os.unlink(stale)   # an atomic write cut off by a kill: never a valid output
        rerun = list(rerun)
        unknown = [r for r in rerun if r not in self.done and r not in self.plan]
        if unknown:
            raise RunError(f"--rerun: no stage {unknown} in this run; its stages: {', '.join(self.plan or self.done)}")
        order = list(self.done)
        first = min((order.index(r) for r in rerun if r in self.done), default=None)
        if first is not None:
            dropped = order[first:]
            self.done = {k: self.done[k] for k in order[:first]}
            atomic_write_json(self.path, self.done)
            log(f"[rerun] dropped stages {', '.join(dropped)}")
        self.t0 = time.time()

    def run(self, name: str, fn: Callable[[], Any], outputs: Sequence[str] = ()) -> Any:
        where = f"[stage {self.plan.index(name) + 1}/{len(self.plan)}]" if name in self.plan else "[stage]"
        if name in self.done:
            missing = [o for o in self.done[name].get("outputs", []) if not os.path.exists(os.path.join(self.run_dir, o))]
            if not missing:
                self.log(f"{where} {name}: done earlier, reusing its outputs")
                return self.done[name]["result"]
            self.log(f"{where} {name}: outputs {missing} are missing, running it again")
        self.log(f"{where} {name} (run time {time.time() - self.t0:.0f} s)")
        t = time.time()
        try:
            result = to_jsonable(fn())
        finally:
            compile_cache.release_if_crowded()    # a long run must not accumulate every stage's programs
        missing = [o for o in outputs if not os.path.exists(os.path.join(self.run_dir, o))]
        if missing:
            raise RunError(f"stage {name!r} finished without writing its outputs {missing}")
        self.done[name] = {"result": result, "wall_s": round(time.time() - t, 2), "outputs": list(outputs),
                           "finished": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
        atomic_write_json(self.path, self.done)
        return result


def copy_stages(src_run: str, dst_run: str, names, patterns, subdir: str = "data") -> dict:
    """Mark stages ``names`` of ``src_run`` done in ``dst_run``, copying their files.

    ``patterns`` (globs) name the files under ``<run>/<subdir>`` those stages wrote. The files are
    copied first and ``stages.json`` is written last (atomically), so an interrupted copy leaves
    the stages to be recomputed, never marked done without their files. Returns the copied
    stages' stored results.

    Raises:
      FileNotFoundError: ``src_run`` has no ``stages.json``.
      ValueError: a stage of ``names`` has not finished in ``src_run``.
    """
    if not os.path.exists(os.path.join(src_run, "stages.json")):
        raise FileNotFoundError(f"{src_run} is not a run folder (no stages.json)")
    done = read_stages(src_run)
    missing = [n for n in names if n not in done]
    if missing:
        raise ValueError(f"{src_run} has not finished stage(s) {missing}; finish it with --resume first")
    dst_data = os.path.join(dst_run, subdir)
    os.makedirs(dst_data, exist_ok=True)
    for pattern in patterns:
        for f in sorted(glob.glob(os.path.join(src_run, subdir, pattern))):
            tmp = os.path.join(dst_data, ".tmp-" + os.path.basename(f))
            shutil.copy2(f, tmp)
            os.replace(tmp, os.path.join(dst_data, os.path.basename(f)))
    out = {n: done[n] for n in names}
    dst = os.path.join(dst_run, "stages.json")
    atomic_write_json(dst, {**read_stages(dst_run), **out})
    return {n: v["result"] for n, v in out.items()}


class Progress:
    """Progress of a long loop with an ETA: a tqdm bar on a terminal, else a log line every
    ``every_s`` seconds (none for a loop shorter than that).

    ``with Progress(total, "rollout", log) as p: ... p.update(1)``."""

    def __init__(self, total: int, desc: str, log: Callable[[str], None] = print, every_s: float = 10.0):
        self.total, self.desc, self.log, self.every_s = int(total), desc, log, every_s
        self.n, self.t0 = 0, time.time()
        self.last = self.t0
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=self.total, desc=desc, leave=False, dynamic_ncols=True)

    def __enter__(self):
        return self

    def update(self, k: int = 1) -> None:
        self.n += k
        if self.bar is not None:
            self.bar.update(k)
            return
        now = time.time()
        if now - self.last >= self.every_s or (self.n >= self.total and now - self.t0 >= self.every_s):
            self.last = now
            el = now - self.t0
            eta = el / self.n * (self.total - self.n) if self.n else float("nan")
            self.log(f"  [{self.desc}] {self.n}/{self.total}, {el:.0f} s elapsed, ETA {eta:.0f} s")

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()
        return False
