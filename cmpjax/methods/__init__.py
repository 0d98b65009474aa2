"""cmpjax.methods: each paper's method and baselines, and their registry ``METHODS``.

A paper's folder registers its methods in its ``entries.py`` (no heavy imports) as
:class:`MethodSpec`; ``impl`` names the object that trains, saves, loads and runs it (resolved on
first use). ``python -m cmpjax list`` prints the registry.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Literal

from cmpjax.registry import Registry


@dataclass(frozen=True)
class MethodSpec:
    """One registered method.

    Attributes:
      name: registry name (``"gipd"``, ``"dp"``...), also its file tag in a run folder.
      paper: the experiment it belongs to (``"gipd"``).
      role: ``"method"`` (the paper's) or ``"baseline"``.
      display: name in tables and figures.  description: one line for ``python -m cmpjax list``.
      impl: ``"module:attribute"`` of the implementation (a ``cmpjax.harness.Method``).
    """
    name: str
    paper: str
    role: Literal["method", "baseline"]
    display: str
    description: str
    impl: str

    def load_impl(self):
        module, attr = self.impl.split(":")
        return getattr(importlib.import_module(module), attr)


def _load_entries() -> None:
    for paper in ("gipd", "dq_cmp", "tank_kmp", "umpc_art", "crp"):
        importlib.import_module(f"cmpjax.methods.{paper}.entries")


METHODS: Registry[MethodSpec] = Registry("method", loaders=(_load_entries,))
