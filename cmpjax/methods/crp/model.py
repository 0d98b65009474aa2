"""CRP model wiring: normalised training of the ACT-style predictor and the deployed policy step.

Training (CRP Sec. A.4, Table 2): AdamW (lr ``1e-4``), batch 32, loss eqs. 13-16 with the KL weight
annealed per epoch (eq. 17); inputs and labels are min-max normalised with train-split statistics
(eq. 8), which are kept next to the parameters (:class:`CRPModel`) and saved with each checkpoint.

Deployment: raw observation window -> normalise -> zero-style prediction -> denormalise -> the
exponential aggregation of eq. 18 (:mod:`cmpjax.methods.crp.aggregation`); the auxiliary current head
is not used.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from cmpjax._checks import trailing
from cmpjax.learn import act
from cmpjax.methods.crp import aggregation
from cmpjax.methods.crp.preprocess import MinMax, fit_minmax


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters (CRP Table 2)."""

    learning_rate: float = 1e-4
    weight_decay: float = 1e-4   # reconstruction: AdamW decay is not given
    batch_size: int = 32
    epochs: int = 300
    kl_max: float = 1e-5
    anneal_epochs: int = 100
    current_weight: float = 0.1


@struct.dataclass
class CRPModel:
    """Trained predictor: parameters plus the normalisation statistics saved with them (CRP eq. 8)."""

    params: dict
    obs_norm: MinMax
    act_norm: MinMax
    cur_norm: MinMax
    cfg: act.ACTConfig = struct.field(pytree_node=False)


def fit_normalizers(train: dict) -> tuple[MinMax, MinMax, MinMax]:
    """Min-max statistics of the training split's ``obs``, ``actions`` and ``current`` (CRP eq. 8)."""
    return fit_minmax(train["obs"]), fit_minmax(train["actions"]), fit_minmax(train["current"])


def normalize_batch(norms: tuple[MinMax, MinMax, MinMax], batch: dict) -> dict:
    """Apply ``(obs, actions, current)`` statistics to a raw batch of samples."""
    on, an, cn = norms
    return {"obs": on.normalize(batch["obs"]), "actions": an.normalize(batch["actions"]),
            "current": cn.normalize(batch["current"])}


def make_train_step(cfg: act.ACTConfig, tcfg: TrainConfig) -> tuple[optax.GradientTransformation, Callable]:
    """AdamW and a jitted ``train_step(params, opt_state, batch, key, epoch) -> (params, opt_state, metrics)``.

    Cached on the configuration (the epoch count and batch size do not matter), so repeated training
    runs reuse one compiled step.
    """
    return _make_train_step(cfg, dataclasses.replace(tcfg, epochs=0, batch_size=0))


@functools.lru_cache(maxsize=16)
def _make_train_step(cfg: act.ACTConfig, tcfg: TrainConfig):
    opt = optax.adamw(tcfg.learning_rate, weight_decay=tcfg.weight_decay)
    weights = act.LossWeights(kl_max=tcfg.kl_max, current=tcfg.current_weight, anneal_epochs=tcfg.anneal_epochs)

    @jax.jit
    def train_step(params, opt_state, batch, key, epoch):
        grads, metrics = jax.grad(act.loss_fn, has_aux=True)(params, cfg, batch, key, epoch, weights)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    return opt, train_step


def train(cfg: act.ACTConfig, tcfg: TrainConfig, train_data: dict, key: jax.Array,
          log: Optional[Callable[[int, dict], None]] = None) -> tuple[CRPModel, list]:
    """Train a CRP predictor on raw samples (:func:`cmpjax.methods.crp.preprocess.make_samples`).

    Each epoch shuffles the samples into batches of ``tcfg.batch_size`` (a last partial batch is
    dropped unless it is the only one). Returns the model and per-epoch mean metrics.
    """
    norms = fit_normalizers(train_data)
    data = normalize_batch(norms, train_data)
    n = data["obs"].shape[0]
    bs = min(tcfg.batch_size, n)
    key, k_init = jax.random.split(key)
    params = act.init_params(cfg, k_init)
    opt, train_step = make_train_step(cfg, tcfg)
    opt_state = opt.init(params)
    history = []
    for epoch in range(tcfg.epochs):
        key, k_perm = jax.random.split(key)
        perm = np.asarray(jax.random.permutation(k_perm, n))
        sums = None
        n_batches = n // bs
        for b in range(n_batches):
            idx = perm[b * bs:(b + 1) * bs]
            key, k_step = jax.random.split(key)
            params, opt_state, m = train_step(params, opt_state, {k: v[idx] for k, v in data.items()}, k_step, epoch)
            sums = m if sums is None else jax.tree_util.tree_map(jnp.add, sums, m)
        metrics = {k: float(v) / n_batches for k, v in sums.items()}
        history.append(metrics)
        if log is not None:
            log(epoch, metrics)
    return CRPModel(params=params, obs_norm=norms[0], act_norm=norms[1], cur_norm=norms[2], cfg=cfg), history


@jax.jit
def predict_chunk(model: CRPModel, obs_window: jnp.ndarray) -> jnp.ndarray:
    """Raw ``(..., H, obs_dim)`` window -> raw CRP chunk ``(..., K, act_dim)`` (zero style, no dropout).

    Raises:
      ValueError: a window of another length or width than the model's (at trace time).
    """
    obs_window = trailing("obs_window", obs_window, (model.cfg.H, model.cfg.obs_dim))
    y = act.predict(model.params, model.cfg, model.obs_norm.normalize(obs_window))
    return model.act_norm.denormalize(y)


def policy_init(model: CRPModel, agg: aggregation.Params, batch_shape=()) -> aggregation.State:
    """Aggregation buffer for the deployed policy (``agg``: ``aggregation.make_params(M=3)`` as in CRP)."""
    return aggregation.init(agg, model.cfg.K, model.cfg.act_dim, batch_shape)


@jax.jit
def policy_step(model: CRPModel, agg: aggregation.Params, state: aggregation.State, obs_window: jnp.ndarray):
    """One control step: predict a chunk and return the aggregated position reference (CRP eqs. 12, 18).

    Returns:
      ``(state, q_exec (..., act_dim))``, the reference for the low-level PD controller (CRP eq. 26).
    """
    return aggregation.step(agg, state, predict_chunk(model, obs_window))


def save(path: str, model: CRPModel) -> None:
    """Save parameters and normalisation statistics together (orbax) at ``path``."""
    import orbax.checkpoint as ocp

    norm = lambda m: {"lo": np.asarray(m.lo), "scale": np.asarray(m.scale)}
    ckpt = {"params": jax.tree_util.tree_map(np.asarray, model.params), "obs_norm": norm(model.obs_norm),
            "act_norm": norm(model.act_norm), "cur_norm": norm(model.cur_norm)}
    with ocp.StandardCheckpointer() as c:
        c.save(os.path.abspath(path), ckpt)


def load(path: str, cfg: act.ACTConfig) -> CRPModel:
    """Restore a :func:`save` checkpoint for the model configuration ``cfg``."""
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as c:
        r = c.restore(os.path.abspath(path))
    mm = lambda d: MinMax(lo=jnp.asarray(d["lo"]), scale=jnp.asarray(d["scale"]))
    params = jax.tree_util.tree_map(jnp.asarray, r["params"])
    return CRPModel(params=params, obs_norm=mm(r["obs_norm"]), act_norm=mm(r["act_norm"]),
                    cur_norm=mm(r["cur_norm"]), cfg=cfg)
