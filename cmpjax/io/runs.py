"""Run folders and atomic writes.

A run lives in ``runs/<experiment>/<timestamp>/`` and holds the resolved ``config.yaml``,
``stages.json`` (which pipeline stages finished, with their outputs), metrics JSON, Markdown
tables, PNG plots and checkpoints. Every file is written atomically (temp file in the same folder,
fsync, ``os.replace``), so an interrupted run never leaves a half-written result, and
``--resume`` reopens the latest folder and skips the stages already marked done.
"""
from __future__ import annotations

import datetime as _dt
import glob
import json
import os
import shutil
import tempfile
from typing import Any, Callable

import numpy as np


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (readers see the old file or the new, never half)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    if hasattr(x, "shape") and hasattr(x, "tolist"):
        return np.asarray(x).tolist()
    return x


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(_to_jsonable(obj), indent=2, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    with open(path) as f:
        return json.load(f)


def new_run_dir(root: str | os.PathLike, experiment: str) -> str:
    """Create ``root/experiment/<UTC timestamp>`` (unique) and return its path."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = os.path.join(os.fspath(root), experiment, stamp)
    path, i = base, 1
    while os.path.exists(path):
        path, i = f"{base}-{i}", i + 1
    os.makedirs(path)
    return path


def latest_run_dir(root: str | os.PathLike, experiment: str) -> str | None:
    """The most recent run folder of ``experiment`` under ``root``, or None."""
    folder = os.path.join(os.fspath(root), experiment)
    if not os.path.isdir(folder):
        return None
    runs = sorted(d for d in os.listdir(folder) if os.path.isdir(os.path.join(folder, d)))
    return os.path.join(folder, runs[-1]) if runs else None


class Stages:
    """Record of finished pipeline stages in ``<run>/stages.json`` (atomic), for ``--resume``.

    ``stages.run(name, fn)`` returns the stored result of a finished stage, or calls ``fn()``,
    stores its JSON-able result and marks the stage done.
    """

    def __init__(self, run_dir: str, log: Callable[[str], None] = print):
        self.path = os.path.join(run_dir, "stages.json")
        self.log = log
        self.done: dict[str, Any] = read_json(self.path) if os.path.exists(self.path) else {}

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        if name in self.done:
            self.log(f"[resume] stage {name!r} already done, reusing its outputs")
            return self.done[name]
        result = fn()
        self.done[name] = _to_jsonable(result)
        atomic_write_json(self.path, self.done)
        return self.done[name]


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
    path = os.path.join(src_run, "stages.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{src_run} is not a run folder (no stages.json)")
    done = read_json(path)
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
    atomic_write_json(dst, {**(read_json(dst) if os.path.exists(dst) else {}), **out})
    return out


class Tee:
    """A log function: print a line to stdout (flushed) and append it to ``path``."""

    def __init__(self, path: str | os.PathLike):
        self.path = path

    def __call__(self, msg: str) -> None:
        print(msg, flush=True)
        with open(self.path, "a") as f:
            f.write(msg + "\n")
