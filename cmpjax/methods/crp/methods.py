"""CRP's methods on the hand tasks: observations, training on the demonstrations, and the
closed-loop controllers of ``crp.episodes``.

* ``crp``: the current-conditioned predictor (CRP eqs. 4-5: teleoperation observes
  ``[v_intent, q, I]``, the bottle policy ``[q, I, g]``), its chunks aggregated by eq. 18.
* ``crp_position_only``: the same model and training without the currents (``[v_intent, q]`` /
  ``[q, g]``, no auxiliary current head).
* ``fixed_closure``: no learning: the hand closes on the glove's timing to one closure for every
  object, the median final command of the demonstrations, and lifts with the glove.

``g`` (the pouring cup's pose, CRP eq. 5) is the cup's fixed position, as the paper's fixed cup.
The teleoperation intent at evaluation is the operator's glove alone (``crp.teleop.glove``): no
one regularises the command, the model has to.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.learn import act
from cmpjax.methods.crp import aggregation, teleop
from cmpjax.methods.crp import model as crp_model
from cmpjax.methods.crp import preprocess as pp
from cmpjax.sim import hand

CUP = np.array([0.08, 0.0, 0.30])       # the pouring cup's fixed position [m] (CRP eq. 5's g_t)
N_HAND = len(hand.HAND_JOINTS)


def observation(task: str, with_current: bool, q, current, v_intent=None) -> np.ndarray:
    """One frame's observation ``(..., obs_dim)`` (CRP eq. 4 for ``grasp``, eq. 5 for ``bottle``)."""
    q, current = np.asarray(q, np.float32), np.asarray(current, np.float32)
    parts = [np.asarray(v_intent, np.float32)] if task == "grasp" else []
    parts += [q] + ([current] if with_current else [])
    if task == "bottle":
        parts.append(np.broadcast_to(CUP.astype(np.float32), q.shape[:-1] + (3,)))
    return np.concatenate(parts, axis=-1)


def demo_observations(task: str, with_current: bool, demos: dict) -> np.ndarray:
    """Per-tick observations of saved demonstrations ``(N, T, obs_dim)``; the intent velocity is
    the glove's change since the last tick (CRP eq. 1, zero at the first)."""
    glove = demos["glove"]
    v = np.concatenate([np.zeros_like(glove[:, :1]), np.diff(glove, axis=1)], axis=1)
    return observation(task, with_current, demos["q"], demos["current"], v)


def act_config(cfg, obs_dim: int, with_current: bool) -> act.ACTConfig:
    m = cfg.model
    return act.ACTConfig(obs_dim=obs_dim, act_dim=hand.hand_info(cfg.mount).n, current_dim=N_HAND if with_current else 0, H=m.H, K=m.K,
                         feat_dim=m.feat_dim, d_model=m.d_model, n_layers=m.n_layers, n_heads=m.n_heads,
                         dropout=m.dropout, latent_dim=m.latent_dim, enc_layers=m.enc_layers,
                         conv_channels=(m.conv_channels,) * 3, current_hidden=m.current_hidden)


def samples(task: str, with_current: bool, demos: dict, idx, H: int, K: int, eps_move: float = 0.0) -> dict:
    """Training samples (CRP Sec. A.2: windows, chunks, smoothed current labels) of demos ``idx``;
    ``eps_move > 0`` keeps only chunks that move more than it (eq. 7)."""
    obs = demo_observations(task, with_current, demos)
    out = [pp.make_samples(obs[i], demos["ctrl"][i], demos["current"][i], H=H, K=K, eps_move=eps_move or None)
           for i in idx]
    return {k: jnp.concatenate([o[k] for o in out]) for k in ("obs", "actions", "current")}


def train(cfg, demos: dict, split: dict, with_current: bool, kl_max: float, key: jax.Array, log=None):
    """Train one predictor on the training demonstrations; returns ``(model, summary)`` with the
    per-epoch losses and the action MSE (normalised units) on the held-out 20%, with the zero style
    the policy deploys and with the action encoder's posterior mean (which sees the future chunk)."""
    eps = cfg.train.small_motion if cfg.task == "bottle" else 0.0       # policy data only (CRP Sec. A.2)
    tr = samples(cfg.task, with_current, demos, split["train"], cfg.model.H, cfg.model.K, eps)
    va = samples(cfg.task, with_current, demos, split["val"], cfg.model.H, cfg.model.K, eps)
    acfg = act_config(cfg, tr["obs"].shape[-1], with_current)
    t = cfg.train
    tcfg = crp_model.TrainConfig(learning_rate=t.learning_rate, weight_decay=t.weight_decay, batch_size=t.batch_size,
                                 epochs=t.epochs, kl_max=kl_max, anneal_epochs=t.anneal_epochs,
                                 current_weight=t.current_weight if with_current else 0.0)
    data = {k: tr[k] for k in ("obs", "actions", "current")}
    model, history = crp_model.train(acfg, tcfg, data, key, log=log)
    o, a = model.obs_norm.normalize(va["obs"]), model.act_norm.normalize(va["actions"])
    mse = lambda actions: float(jnp.mean((act.ACT(acfg).apply({"params": model.params}, o, actions).actions - a) ** 2))
    return model, {"train_samples": int(tr["obs"].shape[0]), "val_samples": int(va["obs"].shape[0]),
                   "val_action_mse": mse(None), "val_action_mse_posterior": mse(a), "final": history[-1],
                   "history": history}


@dataclasses.dataclass
class PolicyState:
    window: np.ndarray | None
    agg: aggregation.State


class PolicyController:
    """A trained predictor closing the loop (``crp.episodes`` controller): each tick the newest
    frame joins the ``H``-frame window (padded with the first frame, as in training), the model
    predicts a chunk and eq. 18 aggregates the last ``M``.

    Args:
      model: a trained ``CRPModel``.  M, alpha: eq. 18.  task: ``grasp`` (teleoperation: needs
        ``intent`` and ``op``, the evaluation glove) or ``bottle``.  with_current: its observation.
      info: the hand (its arm's lift map, for the glove).
    """

    def __init__(self, model, M: int, alpha: float, task: str, with_current: bool, dt: float, info: hand.HandInfo,
                 op=None, intent=None):
        self.model, self.agg = model, aggregation.make_params(M=M, alpha=alpha)
        self.task, self.with_current, self.dt, self.info, self.op, self.intent = task, with_current, dt, info, op, intent
        if task == "grasp" and (op is None or intent is None):
            raise ValueError("a teleoperation policy needs the operator's intent (op and intent)")

    def init(self, B: int) -> PolicyState:
        return PolicyState(window=None, agg=crp_model.policy_init(self.model, self.agg, (B,)))

    def step(self, st: PolicyState, t: float, obs, current):
        v = None
        if self.task == "grasp":
            g = lambda s: teleop.glove(self.op, self.intent, s, self.info)
            v = g(t) - g(max(t - self.dt, 0.0))
        f = observation(self.task, self.with_current, obs.q, current, v)
        H = self.model.cfg.H
        window = np.repeat(f[:, None], H, axis=1) if st.window is None else np.concatenate([st.window[:, 1:], f[:, None]], 1)
        agg, q = crp_model.policy_step(self.model, self.agg, st.agg, jnp.asarray(window))
        return PolicyState(window=window, agg=agg), np.asarray(q)


class FixedClosure:
    """The fixed-closure grasp: the glove's timing, one closure pose ``q_close (16,)`` for every object."""

    def __init__(self, q_close, op, intent, dt: float, info: hand.HandInfo):
        self.q_close, self.op, self.intent, self.dt, self.info = np.asarray(q_close, float), op, intent, dt, info

    def init(self, B: int):
        return None

    def step(self, st, t: float, obs, current):
        c = teleop.closure(self.intent, t + self.dt)
        return st, np.concatenate([self.info.arm_ref(teleop.lift(self.op, self.intent, t + self.dt)),
                                   c[:, None] * self.q_close[None]], axis=1)


def fixed_closure_pose(demos: dict, idx, info: hand.HandInfo) -> np.ndarray:
    """The demonstrations' median final hand command ``(16,)`` (the closure of :class:`FixedClosure`)."""
    return np.median(demos["ctrl"][np.asarray(idx), -1, info.hand], axis=0)


def load(path: str, cfg, obs_dim: int, with_current: bool):
    """A predictor saved by ``crp.model.save`` for this config's model sizes."""
    return crp_model.load(path, act_config(cfg, obs_dim, with_current))


class CRP:
    """``crp``: the current-conditioned predictor (trained by :func:`train`, run by
    :class:`PolicyController`)."""
    name = "crp"
    with_current = True
    trained = True


class CRPPositionOnly(CRP):
    """``crp_position_only``: the same predictor without currents."""
    name = "crp_position_only"
    with_current = False


class FixedClosureMethod:
    """``fixed_closure``: no training (:class:`FixedClosure`)."""
    name = "fixed_closure"
    with_current = False
    trained = False
