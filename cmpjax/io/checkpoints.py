"""Checkpoints of any pytree plus JSON metadata, over orbax.

Two entry points:

- :func:`save` / :func:`restore`: one checkpoint in one folder (e.g. a trained model and its
  normalisation statistics).
- :class:`Manager`: numbered steps in a folder, keeping the last ``keep``; :meth:`Manager.latest_step`
  finds where to resume after an interruption.

Writes are atomic (orbax writes to a temporary folder and renames it when complete), so an
interrupted save leaves the previous checkpoint intact and is never picked up as the latest step.
``restore(like=...)`` rebuilds the exact pytree structure (dataclasses, dtypes) of ``like``; without it
the tree comes back as nested dicts/lists of NumPy-compatible arrays.
"""
from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from cmpjax.io.runs import to_jsonable

_STATE, _META = "state", "metadata"


def _as_saveable(tree):
    """Host NumPy copies of the leaves (typed PRNG keys become their raw uint32 data)."""
    def leaf(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)
    return jax.tree_util.tree_map(leaf, tree)


def _restore_args(like):
    if like is None:
        return ocp.args.StandardRestore()
    return ocp.args.StandardRestore(_as_saveable(like))


def _typed_like(tree, like):
    """Cast restored leaves back to the structure/dtypes of ``like`` (re-wrapping typed keys)."""
    if like is None:
        return tree

    def leaf(x, ref):
        if isinstance(ref, jax.Array) and jax.dtypes.issubdtype(ref.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(x, impl=jax.random.key_impl(ref))
        return jax.numpy.asarray(x, dtype=np.asarray(ref).dtype) if hasattr(ref, "dtype") else x
    return jax.tree_util.tree_map(leaf, tree, like)


class Manager:
    """Numbered checkpoints of a pytree + JSON metadata in ``directory``, keeping the last ``keep``.

    Example::

        mgr = Manager("runs/x/ckpt", keep=3)
        mgr.save(step, train_state, {"config": cfg})
        state, meta = mgr.restore(like=train_state)        # latest step
    """

    def __init__(self, directory: str | os.PathLike, keep: int | None = 3):
        if keep is not None and int(keep) < 1:
            raise ValueError(f"keep must be >= 1 or None, got {keep!r}")
        self.directory = os.path.abspath(os.fspath(directory))
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
        self._mgr = ocp.CheckpointManager(self.directory, options=opts, item_names=(_STATE, _META))

    def save(self, step: int, tree: Any, metadata: dict | None = None, force: bool = True) -> None:
        """Write ``tree`` and ``metadata`` (JSON-serialisable; arrays become lists) as ``step``."""
        args = ocp.args.Composite(**{_STATE: ocp.args.StandardSave(_as_saveable(tree)),
                                     _META: ocp.args.JsonSave(to_jsonable(metadata or {}))})
        self._mgr.save(int(step), args=args, force=force)
        self._mgr.wait_until_finished()

    def all_steps(self) -> list[int]:
        self._mgr.reload()
        return sorted(int(s) for s in self._mgr.all_steps())

    def latest_step(self) -> int | None:
        """The newest complete step, or None if the folder has none."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def restore(self, step: int | None = None, like: Any = None) -> tuple[Any, dict]:
        """Return ``(tree, metadata)`` of ``step`` (default: latest). Raises FileNotFoundError if none."""
        step = self.latest_step() if step is None else int(step)
        if step is None or step not in self.all_steps():
            raise FileNotFoundError(f"no checkpoint step {step!r} in {self.directory}")
        out = self._mgr.restore(step, args=ocp.args.Composite(**{_STATE: _restore_args(like),
                                                                 _META: ocp.args.JsonRestore()}))
        return _typed_like(out[_STATE], like), dict(out[_META] or {})

    def close(self) -> None:
        self._mgr.close()


def save(path: str | os.PathLike, tree: Any, metadata: dict | None = None) -> None:
    """Save one checkpoint (pytree + JSON metadata) to the folder ``path``.

    Overwrites atomically: the new version is written as the next step and the old one is deleted
    only after it is complete.
    """
    mgr = Manager(path, keep=1)
    try:
        last = mgr.latest_step()
        mgr.save(0 if last is None else last + 1, tree, metadata)
    finally:
        mgr.close()


def restore(path: str | os.PathLike, like: Any = None) -> tuple[Any, dict]:
    """Load ``(tree, metadata)`` written by :func:`save`. ``like`` gives the pytree structure/dtypes."""
    if not os.path.isdir(os.fspath(path)):
        raise FileNotFoundError(f"no checkpoint folder {os.fspath(path)!r}")
    mgr = Manager(path, keep=1)
    try:
        return mgr.restore(like=like)
    finally:
        mgr.close()
