"""Ablation grids over task physics: cells, per-world physics edits, results and plots.

A grid names values per variable, e.g. ``{"object_mass_scale": [1, 2, 5], "condition":
["nominal"]}``; :func:`expand_grid` gives the cells (the Cartesian product, in a stable order).
Every cell edits the task's randomised :class:`~cmpjax.sim.types.PhysicsParams` per world, so all
cells of one condition stack into ONE batch of worlds (one batched rollout per method and
condition, whatever the grid size).

Variables (:data:`VARIABLES`):
  condition: a task condition (``nominal``, ``challenging`` or the task's own name); it selects
    the compiled scene, so cells are grouped by it.
  object_mass_scale: factor on the mass and inertia of ``task.object_bodies`` (e.g. the box), with
    MuJoCo's derived constants recomputed per world (``scene.with_derived_constants``).
  friction_scale: factor on the sliding friction of every geom (MuJoCo takes the larger of a
    pair's two coefficients, so the contact friction scales by the same factor).
  tool_offset_y: lateral shift of the tool's start position [m] (initial-pose variation).
"""
from __future__ import annotations

import itertools
from typing import Any, Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from cmpjax.eval.metrics import wilson_interval
from cmpjax.sim.tasks.scene import with_derived_constants
from cmpjax.sim.types import PhysicsParams

VARIABLES = ("condition", "object_mass_scale", "friction_scale", "tool_offset_y")


def expand_grid(grid: Mapping[str, Sequence[Any]]) -> list[dict]:
    """Cells of ``grid`` (Cartesian product, last variable fastest). A scalar counts as one value.

    Raises:
      ValueError: for an unknown variable or an empty value list.
    """
    names = list(grid)
    for n in names:
        if n not in VARIABLES:
            raise ValueError(f"unknown sweep variable {n!r}; known: {', '.join(VARIABLES)}")
    values = []
    for n in names:
        v = grid[n]
        v = list(v) if isinstance(v, (list, tuple)) else [v]
        if not v:
            raise ValueError(f"sweep variable {n!r} has no values")
        values.append(v)
    return [dict(zip(names, combo)) for combo in itertools.product(*values)]


def _model_field(physics: PhysicsParams, model, name: str) -> jnp.ndarray:
    B = physics.qpos0.shape[0]
    if name in physics.model:
        return jnp.asarray(physics.model[name])
    return jnp.tile(jnp.asarray(getattr(model, name), jnp.float32)[None], (B,) + (1,) * np.ndim(getattr(model, name)))


def apply_cell(task, model, physics: PhysicsParams, cell: Mapping[str, Any]) -> PhysicsParams:
    """``physics`` (B worlds, from ``task.sample_physics``) with the cell's edits; ``condition`` is
    ignored here (it selects ``model``).

    Raises:
      ValueError: for a variable the task cannot take (e.g. a mass scale without object bodies).
    """
    fields = dict(physics.model)
    qpos = jnp.asarray(physics.qpos0)
    for name, value in cell.items():
        if name == "condition":
            continue
        v = float(value)
        if name == "object_mass_scale":
            if not task.object_bodies:
                raise ValueError(f"task {task.name!r} has no free object body; object_mass_scale is undefined")
            if v <= 0:
                raise ValueError(f"object_mass_scale must be > 0, got {v}")
            ids = np.array([model.body(b).id for b in task.object_bodies])
            fields["body_mass"] = _model_field(physics, model, "body_mass").at[:, ids].multiply(v)
            fields["body_inertia"] = _model_field(physics, model, "body_inertia").at[:, ids].multiply(v)
        elif name == "friction_scale":
            if v <= 0:
                raise ValueError(f"friction_scale must be > 0, got {v}")
            fields["geom_friction"] = _model_field(physics, model, "geom_friction").at[:, :, 0].multiply(v)
        elif name == "tool_offset_y":
            if task.robot != "tool":
                raise ValueError(f"tool_offset_y needs the tool robot, task {task.name!r} uses {task.robot!r}")
            a = model.jnt_qposadr[model.joint("tool_y").id]
            qpos = qpos.at[:, a].add(v)
        else:
            raise ValueError(f"unknown sweep variable {name!r}; known: {', '.join(VARIABLES)}")
    out = physics.replace(qpos0=qpos, model=fields)
    return with_derived_constants(model, out) if "object_mass_scale" in cell else out


def summarize(cells: Sequence[Mapping[str, Any]], success: Mapping[str, np.ndarray]) -> list[dict]:
    """Rows ``{method, **cell, k, n, rate, lo, hi}`` (95% Wilson) from ``success[method]`` of
    shape ``(n_cells, n_trials)`` bool."""
    rows = []
    for m, s in success.items():
        s = np.asarray(s, bool)
        if s.shape[0] != len(cells):
            raise ValueError(f"success[{m!r}] has {s.shape[0]} cells, the grid has {len(cells)}")
        for c, sc in zip(cells, s):
            k, n = int(sc.sum()), int(sc.size)
            lo, hi = (float(x) for x in wilson_interval(k, n))
            rows.append({"method": m, **c, "k": k, "n": n, "rate": k / max(n, 1), "lo": lo, "hi": hi})
    return rows


def marginal(rows: Sequence[Mapping[str, Any]], variable: str) -> dict[str, list[tuple[Any, int, int]]]:
    """Per method, ``[(value, k, n), ...]`` pooled over the other variables, in grid order."""
    out: dict[str, dict] = {}
    for r in rows:
        d = out.setdefault(r["method"], {})
        k, n = d.get(r[variable], (0, 0))
        d[r[variable]] = (k + r["k"], n + r["n"])
    return {m: [(v, k, n) for v, (k, n) in d.items()] for m, d in out.items()}
