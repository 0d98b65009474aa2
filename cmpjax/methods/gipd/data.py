"""GIPD policy datasets: observation histories, future horizons, normalisation, episode-grouped splits.

One training example (GIPD eqs. 2-3, Sec. III-C) is the observation history ``O_t`` of length ``h_o``
ending at the horizon's first frame ``t``, the boundary state ``s_t`` at ``t`` and the dense target
``X^0 = V(G^0)`` of the future horizon of length ``H`` (from
:func:`cmpjax.methods.gipd.labels.horizon_targets`), with the eq. 18 weights ``nu, gamma``.

Normalisation (reconstruction; the paper does not specify it): the diffusion state is the target
trajectory *relative to the boundary position* (``X - [p_b, 0, ..]``), standardised per channel;
the observation features are standardised per feature; the network's ProDMP parameters are
standardised per (channel, basis) entry with the statistics of the train-split fits (relative to
``p_b``; valid because the decoder is translation-covariant: shifting ``p_b`` and the goal moves the
position trajectory rigidly). All statistics come from the train split only and are saved with the
model (:func:`stats_to_json`).
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cmpjax.eval.metrics import episode_split
from cmpjax.methods.gipd.curriculum import history_windows
from cmpjax.primitives import gip


@struct.dataclass
class Normalizer:
    """Affine standardisation ``z = (x - mean) / std`` broadcasting over leading axes."""

    mean: jnp.ndarray
    std: jnp.ndarray

    def normalize(self, x):
        return (x - self.mean) / self.std

    def denormalize(self, z):
        return z * self.std + self.mean


def fit_normalizer(x, event_ndim: int = 1, min_std: float = 1e-3) -> Normalizer:
    """Per-entry mean/std over all but the last ``event_ndim`` axes; ``std`` floored at ``min_std``.

    The floor keeps (near-)constant channels finite (they normalise to ~0).
    """
    x = np.asarray(x, np.float64)
    axes = tuple(range(x.ndim - event_ndim))
    return Normalizer(mean=jnp.asarray(x.mean(axes), jnp.float32),
                      std=jnp.asarray(np.maximum(x.std(axes), min_std), jnp.float32))


@struct.dataclass
class GIPDataset:
    """Windows of all episodes, leading axis ``M``.

    ``obs (M, h_o, D)`` history (oldest first), ``boundary`` :class:`~cmpjax.primitives.gip.GIPBoundary`
    ``(M,)``, ``X0 (M, H, 15)`` dense target in the boundary's tangent coordinates (absolute positions),
    ``theta (M, 15, N+1)`` the target's ProDMP fit relative to ``p_b``, ``nu, gamma (M, H)`` eq. 18
    weights, ``episode (M,)`` int episode id, ``start (M,)`` first frame of the horizon, ``tcp_p (M, 3)``
    m and ``tcp_q (M, 4)`` the measured TCP pose at the horizon's first frame (the boundary-offset
    conditioning of :func:`cmpjax.methods.gipd.policy.boundary_features`).
    """

    obs: jnp.ndarray
    boundary: gip.GIPBoundary
    X0: jnp.ndarray
    theta: jnp.ndarray
    nu: jnp.ndarray
    gamma: jnp.ndarray
    episode: jnp.ndarray
    start: jnp.ndarray
    tcp_p: jnp.ndarray
    tcp_q: jnp.ndarray

    @property
    def size(self) -> int:
        return int(self.X0.shape[0])


def position_offset(b: gip.GIPBoundary, dim: int = gip.DIM) -> jnp.ndarray:
    """``[p_b, 0, ..., 0]`` of shape ``(..., 1, dim)``: the boundary position in the first 3 channels."""
    z = jnp.zeros(b.p.shape[:-1] + (dim - 3,), b.p.dtype)
    return jnp.concatenate([b.p, z], axis=-1)[..., None, :]


def relative_theta(params: gip.GIPParams, b: gip.GIPBoundary) -> jnp.ndarray:
    """Stacked ``(..., 15, N+1)`` parameters with the position goal taken relative to ``p_b``."""
    theta = params.stack()
    return theta.at[..., :3, -1].add(-b.p)


def make_dataset(obs: Sequence, targets: Sequence, h_o: int, tcp: Sequence | None = None) -> GIPDataset:
    """Cut the per-episode observation histories for each horizon and stack all episodes.

    Args:
      obs: per episode ``(T_e, D)`` observations at the policy rate (frames before the start repeat
        ``o_0``, as :func:`cmpjax.methods.gipd.curriculum.history_windows`).
      targets: per episode :class:`~cmpjax.methods.gipd.labels.HorizonTargets` of the same frames.
      h_o: observation history length (GIPD eq. 2).
      tcp: per episode ``(T_e, 7)`` measured TCP pose ``[p (m), q (wxyz)]`` of the executed episode
        at the same frames; ``None``: the boundary pose (the boundary is the measured state).
    """
    if len(obs) != len(targets) or not obs:
        raise ValueError(f"need one targets entry per episode, got {len(obs)} obs and {len(targets)} targets")
    if tcp is not None and len(tcp) != len(obs):
        raise ValueError(f"need one tcp entry per episode, got {len(tcp)} for {len(obs)} episodes")
    parts = []
    for e, (o, tg) in enumerate(zip(obs, targets)):
        o = jnp.asarray(o)
        if o.ndim != 2:
            raise ValueError(f"obs[{e}] must have shape (T, D), got {o.shape}")
        hist = history_windows(o, h_o)[tg.starts]
        b = tg.boundary.replace(t=jnp.broadcast_to(tg.boundary.t, tg.starts.shape).astype(tg.boundary.p.dtype))
        if tcp is None:
            tcp_p, tcp_q = b.p, b.q
        else:
            pose = jnp.asarray(tcp[e], b.p.dtype)
            if pose.ndim != 2 or pose.shape[-1] != 7 or pose.shape[0] != o.shape[0]:
                raise ValueError(f"tcp[{e}] must have shape ({o.shape[0]}, 7), got {pose.shape}")
            tcp_p, tcp_q = pose[tg.starts, :3], pose[tg.starts, 3:]
        parts.append(GIPDataset(obs=hist, boundary=b, X0=tg.X0,
                                theta=relative_theta(tg.params, tg.boundary), nu=tg.nu, gamma=tg.gamma,
                                episode=jnp.full(tg.starts.shape, e, jnp.int32), start=tg.starts,
                                tcp_p=tcp_p, tcp_q=tcp_q))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)


def take(ds, idx):
    """Rows ``idx`` (int array or boolean mask) of any dataset pytree with leading axis ``M``."""
    idx = np.asarray(idx)
    if idx.dtype == bool:
        idx = np.nonzero(idx)[0]
    return jax.tree_util.tree_map(lambda x: x[idx], ds)


VAL_FRACTION = 0.2   # share of the episodes every method validates on (checkpoint losses, held-out errors)


def split(ds: GIPDataset, val_fraction: float = VAL_FRACTION, seed: int = 0) -> tuple[GIPDataset, GIPDataset]:
    """Episode-grouped train/validation split: whole episodes go to one side (no neighbouring frames leak)."""
    ep = np.asarray(ds.episode)
    n_ep = int(ep.max()) + 1
    if n_ep < 2:
        raise ValueError("an episode-grouped split needs at least 2 episodes")
    val_ep = episode_split(n_ep, val_fraction, seed)
    is_val = val_ep[ep]
    return take(ds, ~is_val), take(ds, is_val)


@struct.dataclass
class Stats:
    """Train-split normalisation: ``obs`` (D,), ``X`` (15,) relative trajectory, ``theta`` (15, N+1)."""

    obs: Normalizer
    X: Normalizer
    theta: Normalizer


def compute_stats(train: GIPDataset, min_std: float = 1e-3) -> Stats:
    """:class:`Stats` of the train split (see the module docstring)."""
    Xrel = np.asarray(train.X0 - position_offset(train.boundary))
    return Stats(obs=fit_normalizer(train.obs, 1, min_std), X=fit_normalizer(Xrel, 1, min_std),
                 theta=fit_normalizer(train.theta, 2, min_std))


def stats_to_json(stats: Stats) -> dict:
    """Nested lists for the checkpoint metadata."""
    return {name: {"mean": np.asarray(nz.mean).tolist(), "std": np.asarray(nz.std).tolist()}
            for name, nz in (("obs", stats.obs), ("X", stats.X), ("theta", stats.theta))}


def stats_from_json(d: dict) -> Stats:
    """Inverse of :func:`stats_to_json`."""
    mk = lambda e: Normalizer(mean=jnp.asarray(e["mean"], jnp.float32), std=jnp.asarray(e["std"], jnp.float32))
    return Stats(obs=mk(d["obs"]), X=mk(d["X"]), theta=mk(d["theta"]))
