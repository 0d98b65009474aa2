"""Run folders and atomic writes.

A run lives in ``runs/<experiment>/<timestamp>/`` and holds the resolved ``config.yaml``,
``stages.json`` (which pipeline stages finished, with their outputs), metrics JSON, Markdown
tables, PNG plots and checkpoints. Every file is written atomically (temp file in the same folder,
fsync, ``os.replace``), so an interrupted run never leaves a half-written result, and
``--resume`` reopens the latest folder and skips the stages already marked done.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import tempfile
from typing import Any

import numpy as np


_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (readers see the old file or the new, never half)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)   # mkstemp makes 0600; give the file the mode open() would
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


def to_jsonable(x: Any) -> Any:
    """Nested dicts/lists of plain Python values (numpy scalars and arrays converted)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    if hasattr(x, "shape") and hasattr(x, "tolist"):
        return np.asarray(x).tolist()
    return x


def atomic_savez(path: str | os.PathLike, **arrays) -> None:
    """``np.savez`` written atomically (a reader sees the whole archive or none)."""
    import io
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz``; a missing or corrupt file is an error naming it."""
    import zipfile
    if not os.path.exists(path):
        raise FileNotFoundError(f"missing file {path}")
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path} is corrupt ({e}); rerun the stage that writes it (--rerun STAGE)") from None


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n")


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


class Tee:
    """A log function: print a line to stdout (flushed) and append it to ``path``."""

    def __init__(self, path: str | os.PathLike):
        self.path = path

    def __call__(self, msg: str) -> None:
        print(msg, flush=True)
        with open(self.path, "a") as f:
            f.write(msg + "\n")


def latest_finished_run(experiment: str, root: str = "runs") -> str:
    """The newest run folder of ``experiment`` that finished (has ``metrics.json``), looked for in
    ``root`` under the working directory and each of its parents (a notebook starts in ``notebooks/``).

    Raises:
      FileNotFoundError: none found; the message says where it looked and how to make one.
    """
    here = os.path.abspath(os.getcwd())
    looked = []
    for folder in [here, *_parents(here)]:
        base = os.path.join(folder, root, experiment)
        looked.append(base)
        if os.path.isdir(base):
            done = sorted(d for d in os.listdir(base) if os.path.isfile(os.path.join(base, d, "metrics.json")))
            if done:
                return os.path.join(base, done[-1])
    raise FileNotFoundError(f"no finished {experiment} run (a folder with metrics.json) in {', '.join(looked)}; "
                            f"run the experiment first, or set the run folder explicitly")


def _parents(path: str) -> list[str]:
    out = []
    while os.path.dirname(path) != path:
        path = os.path.dirname(path)
        out.append(path)
    return out
