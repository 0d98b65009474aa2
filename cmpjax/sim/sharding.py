"""Spreading a batch of worlds over all local devices with ``jax.sharding`` (no home-made scheduler).

A 1-D :class:`jax.sharding.Mesh` with the axis ``"worlds"`` covers the devices; every batched
array (leading axis ``B``, the world axis) is placed with ``NamedSharding(mesh, P("worlds"))``,
so each device holds ``B / n_devices`` worlds, and unbatched leaves (model constants, network
weights, scalars) are replicated. ``jit``-compiled rollouts then run SPMD on 1..N devices
unchanged: worlds never interact, so no collective is needed inside the step.

Multi-host: call ``jax.distributed.initialize()`` on every host first; ``jax.devices()`` then lists
all hosts' devices and :func:`world_mesh` spans them (not tested here: one host only).
"""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "worlds"


def world_mesh(devices=None) -> Mesh:
    """1-D mesh over ``devices`` (default: all of ``jax.devices()``) with the axis ``"worlds"``."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("world_mesh needs at least one device")
    return Mesh(np.asarray(devs), (AXIS,))


def padded_size(n: int, mesh: Mesh | None) -> int:
    """Smallest batch ``>= n`` that divides evenly over the mesh's devices (``n`` without a mesh)."""
    if mesh is None:
        return int(n)
    d = mesh.devices.size
    return -(-int(n) // d) * d


def _spec(x, B: int) -> PartitionSpec:
    return PartitionSpec(AXIS) if np.ndim(x) >= 1 and np.shape(x)[0] == B else PartitionSpec()


def shard_worlds(tree, mesh: Mesh | None, batch: int):
    """Place ``tree`` on ``mesh``: leaves with leading axis ``batch`` split over ``"worlds"``, the
    rest replicated. Identity without a mesh.

    Raises:
      ValueError: if ``batch`` does not divide over the devices (pad with :func:`padded_size`).
    """
    if mesh is None:
        return tree
    if batch % mesh.devices.size:
        raise ValueError(f"a batch of {batch} worlds does not split over {mesh.devices.size} devices; "
                         f"pad it to {padded_size(batch, mesh)}")
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, NamedSharding(mesh, _spec(x, batch))), tree)


def constrain_worlds(tree, mesh: Mesh | None, batch: int):
    """Inside ``jit``: the same placement as :func:`shard_worlds`, as a sharding constraint."""
    if mesh is None:
        return tree
    return jax.tree_util.tree_map(
        lambda x: jax.lax.with_sharding_constraint(x, NamedSharding(mesh, _spec(x, batch))), tree)
