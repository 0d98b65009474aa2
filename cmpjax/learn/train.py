"""Generic training loop: AdamW with warm-up + cosine decay, EMA weights, checkpoint/resume, validation.

The loop is deterministic from ``TrainConfig.seed``: the minibatch and the loss's PRNG key at step
``s`` depend only on ``(seed, s)`` (minibatches are slices of a per-epoch permutation), so a run
resumed from a checkpoint continues exactly as the uninterrupted run would.

``loss_fn(params, batch, key) -> (loss, metrics)`` is any differentiable scalar loss with a dict of
scalar metrics; ``data`` is a pytree of arrays with a common leading example axis (kept on device).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from cmpjax.io.checkpoints import Manager

# optax >= 0.2.5 names it tree_norm; older releases only have tree_l2_norm
_tree_norm = getattr(optax.tree_utils, "tree_norm", None) or optax.tree_utils.tree_l2_norm

LossFn = Callable[[Any, Any, jnp.ndarray], tuple[jnp.ndarray, dict]]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of :func:`train` (static).

    Attributes:
      steps: total optimisation steps.
      batch_size: minibatch size (clipped to the dataset size).
      learning_rate: peak learning rate after warm-up.
      warmup_steps: linear warm-up from 0 to ``learning_rate``.
      end_lr_ratio: final learning rate of the cosine decay as a fraction of the peak.
      weight_decay: AdamW decoupled weight decay.
      grad_clip: global-norm gradient clipping (``<= 0`` disables).
      ema_decay: EMA decay of the weights; the effective decay at step ``s`` is
        ``min(ema_decay, (1 + s) / (10 + s))`` so early averages are not dominated by the init.
      seed: seed of the minibatch order and of the loss keys.
      log_every: print a progress line every this many steps (``0``: never).
      eval_every: validate every this many steps and at the end (``0``: only at the end).
      ckpt_every: save a checkpoint every this many steps and at the end (``0``: only at the end).
      keep: number of checkpoints kept.
    """

    steps: int = 2000
    batch_size: int = 64
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    end_lr_ratio: float = 0.0
    weight_decay: float = 1e-6
    grad_clip: float = 1.0
    ema_decay: float = 0.995
    seed: int = 0
    log_every: int = 200
    eval_every: int = 0
    ckpt_every: int = 1000
    keep: int = 3

    def __post_init__(self):
        for name in ("steps", "batch_size", "learning_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if self.warmup_steps < 0 or self.warmup_steps >= self.steps:
            raise ValueError(f"warmup_steps must be in [0, steps), got {self.warmup_steps!r}")


@struct.dataclass
class TrainState:
    """Optimiser state of :func:`train`: step counter, weights, EMA weights, optax state."""

    step: jnp.ndarray
    params: Any
    ema_params: Any
    opt_state: Any


def lr_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up to ``learning_rate`` then cosine decay to ``end_lr_ratio * learning_rate``."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=cfg.learning_rate, warmup_steps=cfg.warmup_steps,
        decay_steps=cfg.steps, end_value=cfg.learning_rate * cfg.end_lr_ratio)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """AdamW on :func:`lr_schedule`, after global-norm clipping when ``grad_clip > 0``."""
    opt = optax.adamw(lr_schedule(cfg), weight_decay=cfg.weight_decay)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), opt) if cfg.grad_clip > 0 else opt


def init_state(params, cfg: TrainConfig) -> TrainState:
    """Fresh :class:`TrainState` at step 0 (EMA initialised to ``params``)."""
    return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                      ema_params=jax.tree_util.tree_map(jnp.asarray, params),
                      opt_state=make_optimizer(cfg).init(params))


def _num_examples(data) -> int:
    leaves = jax.tree_util.tree_leaves(data)
    if not leaves:
        raise ValueError("data must be a non-empty pytree of arrays")
    if any(np.ndim(x) == 0 for x in leaves):
        raise ValueError("every data leaf needs a leading example axis (found a scalar leaf)")
    n = {int(np.shape(x)[0]) for x in leaves}
    if len(n) != 1:
        raise ValueError(f"data leaves must share the leading example axis, got sizes {sorted(n)}")
    return n.pop()


def batch_indices(seed: int, step, num_examples: int, batch_size: int) -> jnp.ndarray:
    """Minibatch ``step`` of epoch-wise permutations of ``num_examples`` (deterministic in ``(seed, step)``)."""
    per_epoch = max(num_examples // batch_size, 1)
    epoch, pos = step // per_epoch, step % per_epoch
    perm = jax.random.permutation(jax.random.fold_in(jax.random.PRNGKey(seed), epoch), num_examples)
    return jax.lax.dynamic_slice_in_dim(perm, pos * batch_size, batch_size)


def make_train_step(loss_fn: LossFn, cfg: TrainConfig, num_examples: int):
    """Jitted ``step(state, data) -> (state, metrics)`` for one minibatch drawn by :func:`batch_indices`.

    ``metrics`` holds ``loss``, ``lr``, ``grad_norm``, ``skipped`` and the loss's own metrics. A step
    whose loss or gradient is not finite leaves the weights, EMA and optimiser state as they were
    (``skipped = 1``; the step counter still advances, so minibatches and keys stay those of the
    uninterrupted schedule): one bad minibatch (e.g. an untrained network's extreme stiffness)
    does not turn every weight into NaN. :func:`train` raises when a whole logging window is skipped.
    """
    opt = make_optimizer(cfg)
    sched = lr_schedule(cfg)
    bs = min(cfg.batch_size, num_examples)
    loss_key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 0x5EED)

    @jax.jit
    def step(state: TrainState, data):
        idx = batch_indices(cfg.seed, state.step, num_examples, bs)
        batch = jax.tree_util.tree_map(lambda x: x[idx], data)
        key = jax.random.fold_in(loss_key, state.step)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        s = state.step.astype(jnp.float32)
        decay = jnp.minimum(cfg.ema_decay, (1.0 + s) / (10.0 + s))
        ema = jax.tree_util.tree_map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, params)
        grad_norm = _tree_norm(grads)
        ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)
        metrics = dict(aux, loss=loss, lr=sched(state.step), grad_norm=grad_norm,
                       skipped=(~ok).astype(jnp.float32))
        return TrainState(step=state.step + 1, params=keep(params, state.params), ema_params=keep(ema, state.ema_params),
                          opt_state=keep(opt_state, state.opt_state)), metrics

    return step


def make_eval(loss_fn: LossFn, batch_size: int, seed: int = 0):
    """``evaluate(params, data) -> metrics``: mean of ``loss_fn`` metrics over full chunks of ``data``.

    Chunks of ``batch_size`` (the trailing partial chunk is dropped unless it is the only one), with a
    fixed key, so validation numbers are comparable across steps.
    """
    key = jax.random.PRNGKey(seed)

    @jax.jit
    def one(params, chunk):
        loss, aux = loss_fn(params, chunk, key)
        return dict(aux, loss=loss)

    def evaluate(params, data) -> dict:
        n = _num_examples(data)
        bs = min(batch_size, n)
        outs = [one(params, jax.tree_util.tree_map(lambda x: x[i:i + bs], data))
                for i in range(0, n - bs + 1, bs)]
        return {k: float(np.mean([o[k] for o in outs])) for k in outs[0]}

    return evaluate


def _fmt_time(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def train(loss_fn: LossFn, params, data, cfg: TrainConfig, *, val_data=None,
          ckpt_dir: str | None = None, metadata: dict | None = None,
          log: Callable[[str], None] | None = print) -> tuple[TrainState, dict]:
    """Train ``params`` on ``data`` for ``cfg.steps`` steps; resume from ``ckpt_dir`` if it has steps.

    Args:
      loss_fn: ``(params, batch, key) -> (loss, metrics)``.
      params: initial parameters (ignored, except for their structure, when resuming).
      data: pytree of arrays ``(N, ...)``; minibatches are rows of it.
      cfg: :class:`TrainConfig`.
      val_data: optional validation pytree; evaluated with the EMA weights every ``cfg.eval_every``
        steps and at the end.
      ckpt_dir: checkpoint folder (:class:`cmpjax.io.checkpoints.Manager`); saves every
        ``cfg.ckpt_every`` steps and at the end, keeping ``cfg.keep``. ``metadata`` (JSON) is stored
        with every checkpoint (e.g. normalisation statistics) together with the loop's history.
      log: progress printer (``None``: silent). Prints ``step s/S loss .. lr .. ms/step ETA ..``.

    Returns:
      ``(state, history)``; ``history`` has ``train`` (step, mean window metrics) and ``val`` (step,
      metrics) lists and ``resumed_from`` (the restored step or None).
    """
    n = _num_examples(data)
    data = jax.tree_util.tree_map(jnp.asarray, data)
    state = init_state(params, cfg)
    history: dict = {"train": [], "val": [], "resumed_from": None}
    mgr = Manager(ckpt_dir, keep=cfg.keep) if ckpt_dir is not None else None
    if mgr is not None and mgr.latest_step() is not None:
        state, meta = mgr.restore(like=state)
        history = dict(meta.pop("history", history), resumed_from=int(state.step))
        meta.pop("step", None)
        metadata = {**meta, **(metadata or {})}  # the stored metadata survives a resume
        if log:
            log(f"resumed from step {int(state.step)} in {ckpt_dir}")
    step_fn = make_train_step(loss_fn, cfg, n)
    evaluate = make_eval(loss_fn, cfg.batch_size) if val_data is not None else None
    if val_data is not None:
        val_data = jax.tree_util.tree_map(jnp.asarray, val_data)

    def save(s):
        if mgr is not None:
            mgr.save(s, state, dict(metadata or {}, history=history, step=s))

    window: list = []
    t_last, s_last = time.perf_counter(), int(state.step)
    start = int(state.step)
    for s in range(start, cfg.steps):
        state, m = step_fn(state, data)
        window.append(m)
        done = s + 1
        last = done == cfg.steps
        if (cfg.log_every and done % cfg.log_every == 0) or last:
            good = [w for w in window if float(w["skipped"]) == 0.0]
            if not good:
                raise FloatingPointError(
                    f"training: every step from {done - len(window) + 1} to {done} had a non-finite loss or "
                    f"gradient (loss {float(window[-1]['loss'])}); the weights are those of step "
                    f"{done - len(window)}. Check the data (NaN or inf inputs or labels) and the loss "
                    f"for this configuration")
            skipped = len(window) - len(good)
            means = {k: float(np.mean([float(w[k]) for w in good])) for k in window[0]}  # finite steps'
            means["skipped"] = skipped / len(window)
            history["train"].append({"step": done, **means})
            window = []
            now = time.perf_counter()
            ms = 1e3 * (now - t_last) / max(done - s_last, 1)
            t_last, s_last = now, done
            if log:
                log(f"step {done}/{cfg.steps} loss {means['loss']:.4g} lr {means['lr']:.2e} "
                    f"{ms:.2f} ms/step ETA {_fmt_time(ms * (cfg.steps - done) / 1e3)}"
                    + (f" ({skipped} non-finite steps skipped)" if skipped else ""))
        if evaluate is not None and ((cfg.eval_every and done % cfg.eval_every == 0) or last):
            vm = evaluate(state.ema_params, val_data)
            history["val"].append({"step": done, **vm})
            if log:
                log(f"step {done}/{cfg.steps} val " + " ".join(f"{k} {v:.4g}" for k, v in vm.items()))
        if (cfg.ckpt_every and done % cfg.ckpt_every == 0) or last:
            save(done)
    if mgr is not None:
        mgr.close()
    return state, history
