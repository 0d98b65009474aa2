"""cmpjax.sim.tasks: the GIPD task scenes (BoxFlip, MCB toggle, LEGO insertion) and a registry.

``get_task(name)`` returns a task instance (one per name, so its compiled-model cache is shared);
``TASKS`` lists the names.
"""
from __future__ import annotations

import functools

TASKS = ("boxflip", "mcb", "lego", "boxflip_fr3")


@functools.lru_cache(maxsize=None)
def get_task(name: str):
    """The task scene called ``name`` (one of ``TASKS``)."""
    if name == "boxflip":
        from cmpjax.sim.tasks.boxflip import BoxFlip
        return BoxFlip()
    if name == "boxflip_fr3":
        from cmpjax.sim.tasks.boxflip import BoxFlip
        return BoxFlip("fr3")
    if name == "mcb":
        from cmpjax.sim.tasks.mcb import MCB
        return MCB()
    if name == "lego":
        from cmpjax.sim.tasks.lego import Lego
        return Lego()
    raise ValueError(f"task name must be one of {TASKS}, got {name!r}")
