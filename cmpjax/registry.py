"""A small named registry (tasks, methods): entries registered once, looked up with a clear error.

``cmpjax.sim.tasks.TASKS`` and ``cmpjax.methods.METHODS`` are instances; ``python -m cmpjax list``
prints both. This module imports nothing of cmpjax, so any layer may hold a registry.
"""
from __future__ import annotations

from typing import Callable, Generic, Iterator, TypeVar

E = TypeVar("E")


class Registry(Generic[E]):
    """Entries by name, in registration order. Entries are objects with a ``name`` attribute.

    ``loaders`` are called once, on the first lookup, to import the modules that register entries
    (so importing the registry stays cheap)."""

    def __init__(self, kind: str, loaders: tuple[Callable[[], None], ...] = ()):
        self.kind = kind
        self._entries: dict[str, E] = {}
        self._loaders = list(loaders)

    def _load(self) -> None:
        while self._loaders:
            self._loaders.pop(0)()

    def register(self, entry: E) -> E:
        name = entry.name
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._entries[name] = entry
        return entry

    def get(self, name: str, what: str | None = None) -> E:
        """The entry called ``name``; an unknown name raises ``ValueError`` listing the known ones."""
        self._load()
        if name not in self._entries:
            raise ValueError(f"unknown {what or self.kind} {name!r}; known: {', '.join(self._entries)}")
        return self._entries[name]

    def names(self, **match) -> tuple[str, ...]:
        """Names of the entries whose attributes equal ``match`` (all with no arguments)."""
        return tuple(e.name for e in self if all(getattr(e, k) == v for k, v in match.items()))

    def __iter__(self) -> Iterator[E]:
        self._load()
        return iter(list(self._entries.values()))
