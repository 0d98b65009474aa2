"""Distributed Dual-Vigilance Fuzzy ART (DDVFA), fixed-capacity and masked, in pure JAX.

uMPC-ART Sec. 3.3 (eqs. 13-15) with the DDVFA of Brito da Silva et al. 2020 as filled in by
``shared/papers/README.md``: a global ART whose nodes are Fuzzy ART modules.

* Complement coding (F0): ``I = [x, 1 - x]`` for features ``x in [0, 1]^d`` (inputs are clipped).
* Local category j of node i, gamma-normalised activation and match (eqs. 13-14 with gamma):
  ``T_ij = (|I ^ w_ij|_1 / (alpha + |w_ij|_1))^gamma``, ``M_ij = |w_ij|_1^gamma_ref * T_ij``.
* Global activation/match of node i: a linkage over its categories, ``T_i = link_j T_ij``,
  ``M_i = link_j M_ij`` with link = single (max), complete (min), average (mean), median,
  weighted (mean weighted by category sample counts) or centroid (T, M of the fuzzy AND of all
  the node's weights).
* Learning one sample: nodes are searched in descending ``T_i``; the first with
  ``M_i >= rho_lb * d^gamma_ref`` wins and its Fuzzy ART learns the sample with the local vigilance
  ``rho_ub`` (search in descending ``T_ij`` for ``M_ij >= rho_ub * d^gamma_ref``, update eq. 15
  ``w <- beta (I ^ w) + (1 - beta) w``, else a new category ``w = I``). No node resonates ->
  a new node with one category ``w = I``. "First in descending order" is computed as the
  argmax of T among the resonating candidates (ties -> lowest index, like a stable sort).
* Classification (no learning): the winning node's index, or -1 on mismatch (no node passes
  the global vigilance).

Capacity is fixed (``max_nodes`` x ``max_cats`` categories) so everything jits, scans and vmaps.
When a sample needs a node or category beyond capacity it is not stored: the step reports
``overflow=True``, the state's ``overflow`` counter increments and the label is the node it
resonated with (or -1 if it needed a new node). Merging of nodes (the MergeART post-processing
of the DDVFA paper) is not implemented.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import positive, trailing

LINKAGES = ("single", "average", "complete", "median", "weighted", "centroid")


@struct.dataclass
class DDVFAParams:
    """Hyperparameters. Floats are pytree leaves (vmappable); sizes and linkage are static.

    Attributes:
      rho_lb: global (lower-bound) vigilance, gates node membership.
      rho_ub: local (upper-bound) vigilance of each node's Fuzzy ART.
      alpha: choice parameter alpha_T of eq. 13 (> 0).
      beta: learning rate eta of eq. 15 in [0, 1].
      gamma: activation exponent (>= 1).
      gamma_ref: match / threshold exponent.
      dim: feature dimension d (before complement coding).
      max_nodes: node capacity.
      max_cats: category capacity per node.
      linkage: one of :data:`LINKAGES`.
    """

    rho_lb: float = 0.75
    rho_ub: float = 0.85
    alpha: float = 1e-3
    beta: float = 1.0
    gamma: float = 3.0
    gamma_ref: float = 1.0
    dim: int = struct.field(pytree_node=False, default=6)
    max_nodes: int = struct.field(pytree_node=False, default=32)
    max_cats: int = struct.field(pytree_node=False, default=32)
    linkage: str = struct.field(pytree_node=False, default="single")

    def __post_init__(self):
        positive("dim", self.dim)
        positive("max_nodes", self.max_nodes)
        positive("max_cats", self.max_cats)
        if self.linkage not in LINKAGES:
            raise ValueError(f"linkage must be one of {LINKAGES}, got {self.linkage!r}")


@struct.dataclass
class DDVFAState:
    """Learned memory.

    Attributes:
      W: ``(max_nodes, max_cats, 2 d)`` category weights (complement coded).
      cat_mask: ``(max_nodes, max_cats)`` committed categories.
      counts: ``(max_nodes, max_cats)`` int32 samples learned per category (weighted linkage).
      n_cats: ``(max_nodes,)`` int32 committed categories per node.
      n_nodes: ``()`` int32 committed nodes (node i is committed iff ``i < n_nodes``).
      overflow: ``()`` int32 samples that could not be stored for lack of capacity.
    """

    W: jnp.ndarray
    cat_mask: jnp.ndarray
    counts: jnp.ndarray
    n_cats: jnp.ndarray
    n_nodes: jnp.ndarray
    overflow: jnp.ndarray

    @property
    def node_mask(self) -> jnp.ndarray:
        return jnp.arange(self.n_cats.shape[0]) < self.n_nodes


def init(params: DDVFAParams, dtype=jnp.float32) -> DDVFAState:
    """Empty DDVFA (no nodes)."""
    n, m, d2 = params.max_nodes, params.max_cats, 2 * params.dim
    return DDVFAState(W=jnp.ones((n, m, d2), dtype), cat_mask=jnp.zeros((n, m), bool),
                      counts=jnp.zeros((n, m), jnp.int32), n_cats=jnp.zeros((n,), jnp.int32),
                      n_nodes=jnp.zeros((), jnp.int32), overflow=jnp.zeros((), jnp.int32))


def complement_code(x) -> jnp.ndarray:
    """F0 field: ``(..., d) -> (..., 2d)`` as ``[x, 1 - x]`` after clipping ``x`` to [0, 1]."""
    x = jnp.clip(jnp.asarray(x), 0.0, 1.0)
    return jnp.concatenate([x, 1.0 - x], axis=-1)


def _activation_match(params, I, W):
    """Gamma-normalised T and M (eqs. 13-14) of input ``I (2d,)`` against weights ``W (..., 2d)``."""
    inter = jnp.minimum(I, W).sum(-1)
    wnorm = W.sum(-1)
    T = (inter / (params.alpha + wnorm)) ** params.gamma
    return T, wnorm ** params.gamma_ref * T


def _link(params, state, I, T, M):
    """Node-level activation and match ``(max_nodes,)`` from category-level ``T, M``."""
    mask = state.cat_mask
    lk = params.linkage
    if lk == "single":
        return jnp.where(mask, T, -jnp.inf).max(-1), jnp.where(mask, M, -jnp.inf).max(-1)
    if lk == "complete":
        return jnp.where(mask, T, jnp.inf).min(-1), jnp.where(mask, M, jnp.inf).min(-1)
    if lk in ("average", "weighted"):
        w = mask.astype(T.dtype) if lk == "average" else jnp.where(mask, state.counts, 0).astype(T.dtype)
        tot = jnp.maximum(w.sum(-1), 1.0)
        return (w * T).sum(-1) / tot, (w * M).sum(-1) / tot
    if lk == "median":
        def med(v):
            # Sort with masked entries last; median of the first n valid (mean of the two middles).
            n = mask.sum(-1)
            s = jnp.sort(jnp.where(mask, v, jnp.inf), axis=-1)
            lo = jnp.take_along_axis(s, jnp.maximum((n - 1) // 2, 0)[:, None], -1)[:, 0]
            hi = jnp.take_along_axis(s, jnp.maximum(n // 2, 0)[:, None], -1)[:, 0]
            return jnp.where(n > 0, 0.5 * (lo + hi), -jnp.inf)
        return med(T), med(M)
    # centroid: fuzzy AND (element-wise min) of all the node's category weights.
    Wc = jnp.where(mask[..., None], state.W, 1.0).min(-2)
    return _activation_match(params, I, Wc)


def node_scores(params: DDVFAParams, state: DDVFAState, x):
    """Global activation and match of every node for one feature vector.

    Args:
      x: ``(dim,)`` features in [0, 1].
    Returns:
      ``(T_node, M_node, T_cat, M_cat)`` with shapes ``(max_nodes,)`` and ``(max_nodes, max_cats)``;
      uncommitted nodes get ``-inf``.
    """
    I = complement_code(x).astype(state.W.dtype)
    T, M = _activation_match(params, I, state.W)
    TG, MG = _link(params, state, I, T, M)
    nm = state.node_mask
    return jnp.where(nm, TG, -jnp.inf), jnp.where(nm, MG, -jnp.inf), T, M


def _threshold(params, rho):
    return rho * params.dim ** params.gamma_ref


def classify_one(params: DDVFAParams, state: DDVFAState, x) -> jnp.ndarray:
    """Node index of ``x (dim,)`` without learning, or -1 on mismatch (int32)."""
    x = trailing("x", x, (params.dim,))
    TG, MG, _, _ = node_scores(params, state, x)
    ok = MG >= _threshold(params, params.rho_lb)
    best = jnp.argmax(jnp.where(ok, TG, -jnp.inf))
    return jnp.where(ok.any(), best, -1).astype(jnp.int32)


def classify(params: DDVFAParams, state: DDVFAState, X, batch_size: int | None = None) -> jnp.ndarray:
    """Vectorised :func:`classify_one` over samples: ``X (..., dim) -> (...,)`` int32 (-1 = mismatch).

    Samples are vmapped in chunks of ``batch_size`` (``lax.map``) so the
    ``(chunk, max_nodes, max_cats, 2 dim)`` intermediate fits in cache; default 16 on CPU
    (fastest there in ``benchmarks/bench_assembly_blocks.py``), 1024 on accelerators (~200 MB
    intermediates at 32 x 32 x 48).
    """
    X = trailing("X", X, (params.dim,))
    flat = X.reshape(-1, params.dim)
    if batch_size is None:
        batch_size = 16 if jax.default_backend() == "cpu" else 1024
    fn = lambda x: classify_one(params, state, x)  # noqa: E731
    out = jax.lax.map(fn, flat, batch_size=min(batch_size, max(flat.shape[0], 1)))
    return out.reshape(X.shape[:-1])


def step(params: DDVFAParams, state: DDVFAState, x, learn=True):
    """Present one sample; learn it if ``learn`` (a traced bool is fine), else only classify.

    Args:
      x: ``(dim,)`` features in [0, 1].
      learn: bool scalar switching learning on for this sample.
    Returns:
      ``(state, (label, overflow))``: label int32 node index or -1, overflow bool (the sample
      needed capacity that does not exist and was not stored).
    """
    x = trailing("x", x, (params.dim,))
    learn = jnp.asarray(learn, bool)
    I = complement_code(x).astype(state.W.dtype)
    TG, MG, T, M = node_scores(params, state, x)
    ok_g = MG >= _threshold(params, params.rho_lb)
    found = ok_g.any()
    node = jnp.argmax(jnp.where(ok_g, TG, -jnp.inf))

    # Local Fuzzy ART of the winning node.
    cmask = state.cat_mask[node]
    ok_l = cmask & (M[node] >= _threshold(params, params.rho_ub))
    has_cat = ok_l.any()
    cat = jnp.argmax(jnp.where(ok_l, T[node], -jnp.inf))

    n_nodes, n_cats_node = state.n_nodes, state.n_cats[node]
    room_node = n_nodes < params.max_nodes
    room_cat = n_cats_node < params.max_cats

    update = learn & found & has_cat
    new_cat = learn & found & ~has_cat & room_cat
    new_node = learn & ~found & room_node
    overflow = learn & ((found & ~has_cat & ~room_cat) | (~found & ~room_node))

    # Where to write: (node, cat) for an update; (node, n_cats[node]) for a new category;
    # (n_nodes, 0) for a new node. Indices are clamped so the gather/scatter is always in range.
    wi = jnp.where(found, node, jnp.minimum(n_nodes, params.max_nodes - 1))
    wj = jnp.where(found, jnp.where(has_cat, cat, jnp.minimum(n_cats_node, params.max_cats - 1)), 0)
    w_old = state.W[wi, wj]
    w_new = jnp.where(update, params.beta * jnp.minimum(I, w_old) + (1 - params.beta) * w_old, I)
    write = update | new_cat | new_node
    W = state.W.at[wi, wj].set(jnp.where(write, w_new, w_old))
    cat_mask = state.cat_mask.at[wi, wj].set(state.cat_mask[wi, wj] | write)
    counts = state.counts.at[wi, wj].add(write.astype(jnp.int32))
    n_cats = state.n_cats.at[wi].add((new_cat | new_node).astype(jnp.int32))
    new_state = DDVFAState(W=W, cat_mask=cat_mask, counts=counts, n_cats=n_cats,
                           n_nodes=n_nodes + new_node.astype(jnp.int32),
                           overflow=state.overflow + overflow.astype(jnp.int32))
    label = jnp.where(found, node, jnp.where(new_node, n_nodes, -1)).astype(jnp.int32)
    return new_state, (label, overflow)


def learn(params: DDVFAParams, state: DDVFAState, X, learn_mask=None):
    """Online learning over a stream with ``lax.scan``.

    Args:
      X: ``(T, dim)`` features in [0, 1], presented in order.
      learn_mask: optional ``(T,)`` bool; learning is on only where true (elsewhere the sample
        is only classified). Default: learn everywhere.
    Returns:
      ``(state, (labels (T,), overflow (T,)))``.
    """
    X = trailing("X", X, (params.dim,))
    if X.ndim != 2:
        raise ValueError(f"X must have shape (T, {params.dim}), got {tuple(X.shape)}")
    mask = jnp.ones(X.shape[:1], bool) if learn_mask is None else jnp.asarray(learn_mask, bool)
    if mask.shape != X.shape[:1]:
        raise ValueError(f"learn_mask must have shape {X.shape[:1]}, got {mask.shape}")

    def body(s, xm):
        return step(params, s, xm[0], xm[1])

    return jax.lax.scan(body, state, (X, mask))


@struct.dataclass
class MedianFilterState:
    """Last ``width`` category ids (oldest first) and how many are filled."""

    buffer: jnp.ndarray
    count: jnp.ndarray


def median_filter_init(width: int) -> MedianFilterState:
    positive("width", width)
    return MedianFilterState(buffer=jnp.full((width,), -1, jnp.int32), count=jnp.zeros((), jnp.int32))


def median_filter_step(state: MedianFilterState, label):
    """Causal median filter on category ids (uMPC-ART Sec. 4), scan-able.

    The output is the lower median of the last ``min(count, width)`` ids (always one of them, so
    -1 stays a valid "mismatch" id). Returns ``(state, filtered int32)``.
    """
    width = state.buffer.shape[0]
    buf = jnp.concatenate([state.buffer[1:], jnp.asarray(label, jnp.int32)[None]])
    count = jnp.minimum(state.count + 1, width)
    filled = jnp.arange(width) >= width - count
    s = jnp.sort(jnp.where(filled, buf, jnp.iinfo(jnp.int32).max))
    return MedianFilterState(buffer=buf, count=count), s[(count - 1) // 2]


def median_filter(labels, width: int) -> jnp.ndarray:
    """Causal median filter of a label stream ``(T,) -> (T,)`` (see :func:`median_filter_step`)."""
    labels = jnp.asarray(labels, jnp.int32)
    _, out = jax.lax.scan(median_filter_step, median_filter_init(width), labels)
    return out
