"""The interface a registered method implements (``cmpjax.methods.MethodSpec.impl``).

A method trains from a run's data stages, saves and loads its model (a checkpoint folder that
carries every normalisation it needs), and turns a model into the closed-loop functions of
``cmpjax.sim.rollout.rollout`` for a batch of worlds. The experiment (``ctx``) gives it the run's
typed config, task, keys and data; code iterates the registry instead of testing method names.
"""
from __future__ import annotations

from typing import Any, Callable, Optional, Protocol


class Method(Protocol):
    name: str

    def train(self, ctx, restart: int = 0) -> dict:
        """Train on ``ctx``'s data; save ``policy_<tag>`` and checkpoints ``ckpt_<tag>``; a JSON-able summary."""

    def load(self, path: str) -> Any:
        """The model saved at ``path`` (no run config needed)."""

    def save(self, path: str, model: Any) -> None:
        """Write ``model`` as a checkpoint folder at ``path``."""

    def policy(self, ctx, model: Any, n_worlds: int) -> tuple[Callable, Any, Optional[Callable], Any]:
        """``(policy_fn, policy_state0, executor_fn or None, executor_state0 or None)`` for ``n_worlds``."""
