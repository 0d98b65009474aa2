"""GIPD, DP and ACP as registered methods (``entries.py``): training, saving, loading, policies.

GIPD (``head="gip"``) and DP (``head="trajectory"``) are diffusion policies trained on the
curriculum trajectories (GIPD Sec. III-B); ACP trains on the initial demonstrations (Sec. IV-C).
Every model's checkpoint carries its normalisations (observation statistics, history length,
horizon, the stiffness unit ``k_ref``), so :meth:`load` needs no run config.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.io import checkpoints
from cmpjax.learn import train as tr
from cmpjax.methods.gipd import acp as acp_lib
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import execution as ex
from cmpjax.methods.gipd import labels as glabels
from cmpjax.methods.gipd import policy as gpolicy
from cmpjax.methods.gipd.episodes import Episodes
from cmpjax.methods.gipd.loss import LossWeights, balanced_weights
from cmpjax.primitives import gip, prodmp


def restart_tag(method: str, restart: int) -> str:
    """File tag of ``method``'s training number ``restart`` (0: ``method``; else ``<method>_r<restart>``):
    its checkpoints are ``ckpt_<tag>``, its final weights ``policy_<tag>``."""
    return method if restart == 0 else f"{method}_r{restart}"


def train_config(ctx, seed_name: str, restart: int = 0) -> tr.TrainConfig:
    """Training settings; restart ``r`` shifts the minibatch seed by ``1000 r``."""
    t = ctx.cfg.train
    return tr.TrainConfig(steps=t.steps, batch_size=t.batch_size, learning_rate=t.lr, warmup_steps=t.warmup,
                          ema_decay=t.ema, seed=ctx.train_seed + len(seed_name) + 1000 * restart,
                          log_every=max(1, t.steps // 5), eval_every=t.val_every, ckpt_every=t.ckpt_every,
                          keep=max(3, ctx.cfg.select.candidates))


def checkpoint_model(model, mgr: checkpoints.Manager, step: int):
    """``model`` with the EMA weights of training checkpoint ``step``."""
    raw = mgr.restore(int(step))[0]["ema_params"]
    return model.replace(variables=jax.tree_util.tree_map(lambda r, v: jnp.asarray(r, v.dtype), raw, model.variables))


def batched(tree, B):
    """``tree`` (one world) broadcast to a leading ``(B,)`` world axis."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (B,) + jnp.shape(x)), tree)


def _training_episodes(ctx):
    """(sources, executed episodes) of the curriculum trajectory dataset: the demonstrations plus
    the successful rollouts of the last curriculum stage (nominal = the replayed demonstration,
    observations and executed poses from the rollout)."""
    demos = ctx.demos
    last = ctx.cfg.timing.stages - 1
    sources = list(range(demos.n))
    executed = [demos.take([e]) for e in sources]
    if last >= 1 and os.path.exists(ctx.path(f"curriculum_{last}.npz")):
        cu = Episodes.load(ctx.path(f"curriculum_{last}.npz"))
        for e in np.nonzero(cu.success)[0]:
            sources.append(int(e))
            executed.append(cu.take([e]))
    return sources, executed


def _pad_end(x, H):
    return np.concatenate([x, np.repeat(x[-1:], H - 1, axis=0)], 0)


def orthogonal_executed(p_cmd: np.ndarray, p_exec: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``(T, 3)`` m: the executed positions ``p_exec`` orthogonal to the unit directions ``n (T, 3)``,
    with the commanded ``p_cmd``'s component along ``n``: ``p_cmd + (I - n n^T)(p_exec - p_cmd)``.

    GIPD's targets for a curriculum rollout with ``policy.gip_targets="executed"``: what the rollout
    did in the orthogonal subspace (e.g. a brick sliding off a chamfer onto its post), while along n,
    where the executor corrects and the reference leads the TCP to make the contact force, the
    nominal stays the commanded one."""
    d = p_exec - p_cmd
    return p_cmd + d - np.sum(d * n, -1, keepdims=True) * n


def dataset(ctx, kind: str):
    """GIPDataset of the curriculum trajectories: ``kind="gip"`` targets the nominal GIP (pose +
    labelled stiffness in units of ``policy.k_ref`` and direction; a curriculum rollout's position
    per ``policy.gip_targets``: :func:`orthogonal_executed`), ``"dp"`` the executed TCP pose
    chunks. Returns ``(dataset, GIPConfig)``."""
    demos, lab = ctx.demos, ctx.labels
    sources, executed = _training_episodes(ctx)
    pc = ctx.cfg.policy
    H = pc.horizon
    cfg_gip = gip.GIPConfig(prodmp.ProDMPConfig(n_basis=pc.n_basis, tau=(H - 1) * ctx.task.policy_dt))
    obs_l, tg_l, tcp_l = [], [], []
    for src, eps in zip(sources, executed):
        f = lambda x: _pad_end(eps.frames(x)[0], H)
        fs = lambda x: _pad_end(demos.frames(x)[src], H)
        if kind == "gip":
            p, q, K, n = fs(demos.tcp_pos), fs(demos.tcp_quat), fs(lab["K"]) / pc.k_ref, fs(lab["n"])
            if pc.gip_targets == "executed":
                pe = f(eps.tcp_pos)
                m = min(len(p), len(pe))
                p = np.concatenate([orthogonal_executed(p[:m], pe[:m], n[:m]), p[m:]])
            nu, gamma = fs(lab["nu"]), fs(lab["gamma"])
        else:
            p, q = f(eps.tcp_pos), f(eps.tcp_quat)
            K = np.broadcast_to(np.eye(3) * ctx.cfg.dp.stiffness / pc.k_ref, p.shape[:1] + (3, 3))
            n = np.broadcast_to(np.array([0.0, 0.0, 1.0]), p.shape)
            nu = gamma = np.ones(p.shape[:1])
        T = min(len(p), len(f(eps.obs)))
        tg = glabels.horizon_targets(jnp.asarray(p[:T], jnp.float32), jnp.asarray(q[:T], jnp.float32),
                                     jnp.asarray(K[:T], jnp.float32), jnp.asarray(n[:T], jnp.float32),
                                     ctx.task.policy_dt, H, config=cfg_gip, ridge=1e-6)
        win = np.asarray(tg.starts)[:, None] + np.arange(H)
        tg = tg.replace(nu=jnp.asarray(nu[:T][win], jnp.float32), gamma=jnp.asarray(gamma[:T][win], jnp.float32))
        obs_l.append(f(eps.obs)[:T])
        tcp_l.append(np.concatenate([f(eps.tcp_pos), f(eps.tcp_quat)], -1)[:T])
        tg_l.append(tg)
    return gdata.make_dataset(obs_l, tg_l, pc.obs_history, tcp=tcp_l), cfg_gip


class DiffusionMethod:
    """GIPD (``head="gip"``: the geometric decoder, admittance-gated executor) or the DP baseline
    (``head="trajectory"``: pose chunks at the fixed stiffness ``dp.stiffness``)."""

    def __init__(self, name: str, head: str):
        self.name, self.head = name, head

    def _policy_config(self, ctx, obs_dim: int, cfg_gip) -> gpolicy.PolicyConfig:
        p = ctx.cfg.policy
        return gpolicy.PolicyConfig(obs_dim=obs_dim, h_o=p.obs_history, horizon=p.horizon, dt=ctx.task.policy_dt,
                                    gip=cfg_gip, head=self.head, diffusion_steps=p.diffusion_steps,
                                    sample_steps=p.ddim_steps, down_dims=tuple(p.down_dims),
                                    obs_embed_dim=p.obs_embed, cond_rates=p.cond_rates, k_ref=p.k_ref,
                                    cond_boundary=p.cond_boundary, boundary_noise=tuple(p.boundary_noise),
                                    boundary_noise_prob=(p.boundary_noise_prob if self.head == "gip"
                                                         else ctx.cfg.dp.boundary_noise_prob),
                                    chain_rates=p.chain_rates,
                                    prediction="sample" if self.head == "gip" else ctx.cfg.dp.prediction,
                                    rest_start=p.rest_start)

    def _loss_weights(self, ctx, train_ds: gdata.GIPDataset) -> LossWeights:
        """Eq. 16's weights: each term over its label scale on the train split (``policy.loss_weights``)."""
        if self.head != "gip" or ctx.cfg.policy.loss_weights == "unit":
            return LossWeights()
        b = train_ds.boundary
        target = gip.unvectorize(train_ds.X0, b)
        return balanced_weights(target, b.p, b.q, b.K, b.n, train_ds.nu, train_ds.gamma)

    def train(self, ctx, restart: int = 0) -> dict:
        """Train on the curriculum trajectories; ``restart`` > 0 is a further training with its own
        init and minibatch seeds (same data and split), saved under :func:`restart_tag`."""
        tag = restart_tag(self.name, restart)
        ds, cfg_gip = dataset(ctx, "gip" if self.head == "gip" else "dp")
        train_ds, val_ds = gdata.split(ds, gdata.VAL_FRACTION, ctx.split_seed)
        pcfg = self._policy_config(ctx, int(ds.obs.shape[-1]), cfg_gip)
        stats = gpolicy.training_stats(pcfg, train_ds, ctx.key_for("stats-" + tag, train=True))
        pol = gpolicy.init_policy(ctx.key_for("init-" + tag, train=True), pcfg, stats)
        weights = self._loss_weights(ctx, train_ds)
        ctx.log(f"  [train {tag}] {train_ds.size} train / {val_ds.size} val windows; loss weights "
                + ", ".join(f"{k} {float(getattr(weights, k)):.3g}" for k in ("lambda_p", "lambda_R", "lambda_K", "lambda_n")))
        state, hist = tr.train(gpolicy.make_loss(pcfg, stats, weights), pol.variables, train_ds,
                               train_config(ctx, self.name, restart), val_data=val_ds,
                               ckpt_dir=ctx.path(f"ckpt_{tag}"),
                               metadata={"config": pcfg.to_json(), "stats": gdata.stats_to_json(stats)},
                               log=lambda m: ctx.log(f"  [train {tag}] {m}"))
        self.save(ctx.path(f"policy_{tag}"), pol.replace(variables=state.ema_params))
        return {"windows": ds.size, "final_val": hist["val"][-1] if hist["val"] else None,
                "resumed_from": hist["resumed_from"]}

    def load(self, path: str):
        return gpolicy.load_policy(path)[0]

    def save(self, path: str, model) -> None:
        gpolicy.save_policy(path, model)

    def policy(self, ctx, model, n_worlds: int):
        cfg, pc = ctx.cfg, model.config
        n0 = jnp.asarray(ctx.n0, jnp.float32)
        if self.head == "gip":
            a_model, z_model = ctx.timing_models
            lab = cfg.labels
            k_bounds = (lab.k_min, max(lab.k_max, lab.k_perp)) if cfg.policy.clip_stiffness else None
            fn = ex.gipd_policy(ctx.task, model, a_model, z_model, ctx.ticks, ctx.task.control_dt,
                                k_bounds=k_bounds, anchor=cfg.policy.anchor, steps=cfg.policy.ddim_steps,
                                execute=cfg.policy.executed)
            K0 = lab.k_perp / pc.k_ref * jnp.eye(3)
        else:
            fn = ex.dp_policy(ctx.task, model, ctx.ticks, ctx.task.control_dt, cfg.dp.stiffness,
                              steps=cfg.policy.ddim_steps, execute=cfg.policy.executed)
            K0 = cfg.dp.stiffness / pc.k_ref * jnp.eye(3)
        span = cfg.policy.executed * ctx.ticks
        ps0 = batched(ex.init_boundary_state(pc.h_o, pc.obs_dim, K0, n0, span), n_worlds)
        return fn, ps0, None, None


class ACPMethod:
    """The Adaptive Compliance Policy baseline (:mod:`cmpjax.methods.gipd.acp`), trained on the
    initial demonstrations; its policy runs inside the executor (it needs the control-side wrench)."""

    name = "acp"

    def train(self, ctx, restart: int = 0) -> dict:
        return acp_lib.train_on_demos(ctx, ctx.demos, train_config(ctx, "acp", restart), tag=restart_tag("acp", restart))

    def load(self, path: str):
        return acp_lib.load(path)

    def save(self, path: str, model) -> None:
        acp_lib.save(path, model)

    def policy(self, ctx, model, n_worlds: int):
        init, fn = acp_lib.make_executor(model.replace(sample_steps=ctx.cfg.policy.ddim_steps), ctx.cfg.acp,
                                         ctx.cfg.impedance.k_rot, ctx.task, ctx.cfg.policy.clip_stiffness,
                                         execute=ctx.cfg.policy.executed)
        return hold, jnp.zeros((n_worlds,)), fn, batched(init(), n_worlds)


def hold(ps, obs, key):
    """A policy that plans nothing (the executor does all): ``(state, ())``."""
    return ps, ()


GIPD = DiffusionMethod("gipd", "gip")
DP = DiffusionMethod("dp", "trajectory")
ACP = ACPMethod()
