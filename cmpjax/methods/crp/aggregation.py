"""Exponential execution aggregation of overlapping action chunks, CRP eq. 18.

At every control step the model predicts a chunk ``q_hat^(t)_{t:t+K-1}``. The executed command is

    q_exec_t = sum_{m=0}^{M'-1} alpha^m q_hat^(t-m)_t / sum_{m=0}^{M'-1} alpha^m,

where ``q_hat^(t-m)_t`` is the entry for time ``t`` of the chunk predicted ``m`` steps earlier and
``M' = min(M, K, steps seen so far)`` (fewer candidates exist at the start). ``m = 0`` is the newest
prediction; ``alpha < 1`` favours it. CRP uses ``M = 3``; it does not give ``alpha`` (default 0.5 here:
reconstruction, configurable).

``init(params, ...) -> State`` / ``step(params, state, chunk) -> (State, q)`` keep the last ``M``
chunks in a shift buffer and are ``lax.scan``-able; ``alpha`` is a leaf of :class:`Params`, so a
sweep can ``vmap`` over it.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing


@struct.dataclass
class Params:
    """Eq. 18 hyperparameters: ``alpha`` (decay per step of age, ``(...)``) and ``M`` (static,
    chunks aggregated; CRP uses 3)."""
    alpha: jnp.ndarray
    M: int = struct.field(pytree_node=False, default=3)


def make_params(M: int = 3, alpha: float = 0.5) -> Params:
    """Validated :class:`Params` (``alpha`` default 0.5: a reconstruction, the paper gives none)."""
    if not 1 <= int(M):
        raise ValueError(f"M must be >= 1, got {M}")
    if not float(alpha) > 0:
        raise ValueError(f"alpha must be > 0, got {alpha}")
    return Params(alpha=jnp.asarray(alpha, jnp.result_type(float)), M=int(M))


@struct.dataclass
class State:
    """Buffer of the last ``M`` chunks, newest first.

    Attributes:
      chunks: ``(..., M, K, n)``; ``chunks[..., m]`` was predicted ``m`` steps ago.
      count: number of chunks received so far, capped at ``M``, int ``(...)``.
    """

    chunks: jnp.ndarray
    count: jnp.ndarray


def weights(M: int, alpha: float, available=None) -> jnp.ndarray:
    """Normalised eq. 18 weights ``alpha^m / sum alpha^m`` for ``m < M`` (zero beyond ``available``); ``(M,)``."""
    m = jnp.arange(M)
    w = jnp.asarray(alpha, jnp.result_type(float)) ** m
    if available is not None:
        w = jnp.where(m[..., :] < jnp.asarray(available)[..., None], w, 0.0)
    return w / jnp.sum(w, axis=-1, keepdims=True)


def init(params: Params, K: int, n: int, batch_shape=(), dtype=None) -> State:
    """Empty buffer for ``params.M`` chunks of ``K`` frames of ``n`` joints."""
    dtype = dtype or jnp.zeros(()).dtype
    return State(chunks=jnp.zeros(tuple(batch_shape) + (params.M, K, n), dtype),
                 count=jnp.zeros(tuple(batch_shape), jnp.int32))


def step(params: Params, state: State, chunk: jnp.ndarray) -> tuple[State, jnp.ndarray]:
    """Push the newest chunk ``(..., K, n)`` and return the executed command ``(..., n)`` (CRP eq. 18).

    Candidates older than ``K - 1`` steps have no entry for the current time and are skipped.
    """
    M, K, n = state.chunks.shape[-3:]
    chunk = trailing("chunk", chunk, (K, n))
    chunks = jnp.concatenate([chunk[..., None, :, :], state.chunks[..., :-1, :, :]], axis=-3)
    count = jnp.minimum(state.count + 1, M)
    m = jnp.arange(M)
    cand = chunks[..., m, jnp.minimum(m, K - 1), :]               # (..., M, n): entry for "now"
    w = weights(M, params.alpha, jnp.minimum(count, K))
    q = jnp.sum(w[..., :, None] * cand, axis=-2)
    return State(chunks=chunks, count=count), q
