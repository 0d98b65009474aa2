"""The GIPD experiment pipeline (GIPD Sec. IV-A), stage by stage, resumable.

    demos      scripted privileged experts (kinesthetic stand-in) on randomised nominal worlds
    labels     interaction direction, validity/confidence and offline stiffness (eqs. 5-7)
    replay     direct replay of each demo with its pose, direction and stiffness (A = 0)
    curriculum Failed -> Nice Try -> Successful: M0 from replay failures, rollouts gated by the
               frozen M_k, M_{k+1} from propagated labels, completion model Z (Sec. III-A)
    timing     Table II: episode-grouped F1 / balanced accuracy of A and Z on held-out episodes
    train_*    GIPD (geometric decoder) and DP (pose chunks) on the curriculum trajectories, ACP on
               the initial demonstrations
    eval       every method on fresh nominal and challenging worlds, fixed policies (Tables III-IV)
    report     tables (k/n with 95% Wilson intervals), metrics JSON, Fig. 4-style plot

Each stage stores its arrays under ``<run>/data`` and its summary in ``stages.json``; ``--resume``
skips finished stages, and :func:`reuse_data_stages` starts a new run from another's data stages.
Policies never see the wrench; GIPD uses it only in the executor.
"""
from __future__ import annotations

import json
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.control import admittance, impedance
from cmpjax.eval import metrics as emetrics
from cmpjax.eval import tables
from cmpjax.io import checkpoints
from cmpjax.io import config as config_io
from cmpjax.io import runs
from cmpjax.io.runs import atomic_write_json, atomic_write_text
from cmpjax.learn import train as tr
from cmpjax.methods.gipd import acp as acp_lib
from cmpjax.methods.gipd import curriculum as cur
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import execution as ex
from cmpjax.methods.gipd import labels as glabels
from cmpjax.methods.gipd import policy as gpolicy
from cmpjax.methods.gipd.defaults import DEFAULTS
from cmpjax.methods.gipd.episodes import LOG_EVERY, Episodes, from_rollout
from cmpjax.primitives import gip
from cmpjax.sim import backends, experts, rollout, sharding
from cmpjax.sim.tasks import get_task

# Table I: which axis carries the correction, and the executor's mode for it.
SELECTION = {"boxflip": "contact", "mcb": "motion", "lego": "motion"}
MODE = {"contact": "search", "motion": "progress"}
CHALLENGING = {"boxflip": "heavy", "mcb": "low_friction", "lego": "diagonal"}

# The data stages (demonstrations, labels, curriculum rollouts, timing classifiers) and their files
# under <run>/data. A run may reuse another's data stages when its config differs only in keys no
# data stage reads: TRAINING_KEYS (prefixes), except policy.obs_history (the classifiers' history).
DATA_STAGES = ("demos", "labels", "curriculum", "timing")
DATA_FILES = ("demos.npz", "labels.npz", "replay.npz", "curriculum_*.npz", "timing_models.npz")
TRAINING_KEYS = ("train_seed", "split_seed", "n_threads", "parallel", "train.", "select.", "eval.", "acp.", "dp.", "policy.")


class Context:
    """Static objects of one run: task, backends, controller and executor parameters, keys.

    ``mesh`` (``cmpjax.sim.sharding.world_mesh()``, mjx backend only) spreads every rollout's
    worlds over the mesh's devices; batches must then divide over them."""

    def __init__(self, cfg: dict, run_dir: str, log: Callable[[str], None], mesh=None):
        self.cfg, self.run_dir, self.log = cfg, run_dir, log
        self.task = get_task(cfg["task"])
        self.data_dir = os.path.join(run_dir, "data")
        os.makedirs(self.data_dir, exist_ok=True)
        self.ticks = int(round(self.task.policy_dt / self.task.control_dt))
        self.selection = SELECTION[self.task.name]
        self.imp = impedance.impedance_params(self.task.robot_info, control_dt=self.task.control_dt,
                                              damping_ratio=cfg["impedance"]["damping_ratio"])
        self.exec_params = admittance.make_params(MODE[self.selection], **cfg["executor"])
        self.exec_init, self.executor_fn = ex.make_executor(self.exec_params, cfg["impedance"]["k_rot"],
                                                             self.task.control_dt)
        self.key = jax.random.PRNGKey(int(cfg["seed"]))
        ts = cfg["train_seed"]
        self.train_seed = int(cfg["seed"] if ts is None else ts)
        self.train_key = jax.random.PRNGKey(self.train_seed)
        ss = cfg["split_seed"]
        self.split_seed = self.train_seed if ss is None else int(ss)
        self._backends: dict = {}
        kind = backends.default_kind() if cfg["backend"] == "auto" else cfg["backend"]
        self.backend_kind = kind
        if mesh is not None and kind != "mjx":
            raise ValueError(f"sharding worlds over devices needs the mjx backend, got backend {kind!r}")
        self.mesh = mesh
        self.device = jax.devices()[0].device_kind

    def key_for(self, name: str, train: bool = False) -> jax.Array:
        """A key named ``name``, from ``seed`` (worlds, data stages) or, with ``train=True``, from
        ``train_seed`` (network init, minibatches, diffusion noise; the policies' validation split
        follows ``split_seed``, which defaults to ``train_seed``)."""
        base = self.train_key if train else self.key
        return jax.random.fold_in(base, sum(ord(c) * 131 ** i for i, c in enumerate(name)) % (2 ** 31))

    def backend(self, condition: str):
        if condition not in self._backends:
            kw = ({"n_threads": int(self.cfg["n_threads"]), "parallel": self.cfg["parallel"]}
                  if self.backend_kind == "mujoco" else {"mesh": self.mesh})
            self._backends[condition] = backends.make_backend(self.backend_kind, self.task, condition, **kw)
        return self._backends[condition]

    def path(self, name: str) -> str:
        return os.path.join(self.data_dir, name)

    def run(self, condition, physics, policy_fn, policy_state0, executor_fn=None, executor_state0=None,
            label="rollout", key_name: str | None = None) -> Episodes:
        """One batched closed-loop rollout -> :class:`Episodes` (log at 50 Hz). Its key (policy and
        sensor noise) is ``key_for(key_name or label)``."""
        B = int(physics.qpos0.shape[0])
        t0 = time.time()
        es0 = _batched(self.exec_init(), B) if executor_state0 is None else executor_state0
        physics, policy_state0, es0 = sharding.shard_worlds((physics, policy_state0, es0), self.mesh, B)
        res = rollout.rollout(self.backend(condition), self.task, physics, policy_fn,
                              executor_fn or self.executor_fn, key=self.key_for(key_name or label),
                              impedance_params=self.imp, policy_state0=policy_state0, executor_state0=es0,
                              states_batched=True, log_every=LOG_EVERY, duration_s=self.cfg["episode_s"])
        eps = from_rollout(res, LOG_EVERY * self.task.control_dt, self.ticks // LOG_EVERY)
        self.log(f"  [{label}] {B} worlds x {eps.tcp_pos.shape[1] * eps.log_dt:.1f} s ({condition}) in "
                 f"{time.time() - t0:.0f} s: {int(eps.success.sum())}/{B} successful")
        return eps


def _batched(tree, B):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (B,) + jnp.shape(x)), tree)


# ------------------------------------------------------------------------------------------------
# Stages
# ------------------------------------------------------------------------------------------------
def _hold(ps, obs, key):
    return ps, ()


def expert_policy(ctx: Context, condition: str, physics):
    """(policy_fn, policy_state0, executor_fn, executor_state0) of the task's privileged scripted
    expert (the demonstrator) on these worlds."""
    expert = experts.get_expert(ctx.task)
    be = ctx.backend(condition)
    obs0 = be.observe(be.reset(sharding.shard_worlds(physics, ctx.mesh, int(physics.qpos0.shape[0]))))

    def executor_fn(es, plan, obs, wrench, t_plan, key):
        return expert.step(es, obs, wrench)

    return _hold, jnp.zeros((physics.qpos0.shape[0],)), executor_fn, jax.vmap(expert.init)(obs0)


def stage_demos(ctx: Context) -> dict:
    """Scripted expert demonstrations on randomised nominal worlds; keep the successful ones."""
    n = int(ctx.cfg["demos"]["n"])
    physics = ctx.task.sample_physics(ctx.key_for("demos"), n, "nominal")
    eps = ctx.run("nominal", physics, *expert_policy(ctx, "nominal", physics), label="demos")
    keep = eps.success | bool(ctx.cfg["demos"]["keep_failed"])
    if keep.sum() < 2:
        raise RuntimeError(f"only {int(keep.sum())}/{n} expert demonstrations succeeded; need >= 2")
    eps.take(keep).save(ctx.path("demos.npz"))
    return {"n_run": n, "n_kept": int(keep.sum()), "expert_success": f"{int(eps.success.sum())}/{n}"}


def _label_params(cfg):
    c = cfg["labels"]
    return glabels.make_label_params(half_width=int(c["half_width"]), f_low=c["f_low"], f_high=c["f_high"],
                                     k_max=c["k_max"], k_min=c["k_min"], k_perp=c["k_perp"])


def stage_labels(ctx: Context) -> dict:
    """GIPD eqs. 5-7 on each demonstration (log rate): signed direction n, nu, gamma, stiffness K."""
    demos = Episodes.load(ctx.path("demos.npz"))
    lab = glabels.interaction_labels(jnp.asarray(demos.tcp_vel[..., :3]), jnp.asarray(demos.wrench[..., :3]),
                                     _label_params(ctx.cfg), ctx.selection)
    out = {k: np.asarray(getattr(lab, k)) for k in ("n", "nu", "gamma", "K", "m", "s")}
    out["K"] = _smooth(out["K"], int(ctx.cfg["labels"]["smooth_frames"]))
    np.savez(ctx.path("labels.npz"), **out)
    valid = out["nu"] > 0
    eig = np.linalg.eigvalsh(out["K"].reshape(-1, 3, 3))
    return {"valid_fraction": float(valid.mean()), "k_min_eig": float(eig.min()), "k_max_eig": float(eig.max())}


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average over axis 1 (edge-padded). Convex combinations keep SPD matrices SPD;
    it turns eq. 7's force-thresholded stiffness steps into ramps a ProDMP horizon can follow."""
    if width <= 1:
        return x
    pad = [(0, 0), (width // 2, width - 1 - width // 2)] + [(0, 0)] * (x.ndim - 2)
    c = np.cumsum(np.pad(x, pad, mode="edge"), axis=1)
    c = np.concatenate([np.zeros_like(c[:, :1]), c], axis=1)
    return (c[:, width:] - c[:, :-width]) / width


def _demo_control_rate(demos: Episodes, lab, ticks_per_entry: int) -> ex.Demo:
    """Log-rate demo (pose, labelled K and n) resampled to the control rate (linear / slerp)."""
    from cmpjax.geometry import quaternion as quat
    E, T = demos.tcp_pos.shape[:2]
    s = np.arange(T * ticks_per_entry) / ticks_per_entry
    i0 = np.minimum(np.floor(s).astype(int), T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    w = (s - i0)[None, :, None]
    lerp = lambda x: x[:, i0] * (1 - w.reshape((1, -1) + (1,) * (x.ndim - 2))) + \
        x[:, i1] * w.reshape((1, -1) + (1,) * (x.ndim - 2))
    q = quat.slerp(jnp.asarray(demos.tcp_quat[:, i0]), jnp.asarray(demos.tcp_quat[:, i1]), jnp.asarray(w[..., 0]))
    n = lerp(lab["n"])
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return ex.Demo(p=jnp.asarray(lerp(demos.tcp_pos)), q=q, K=jnp.asarray(lerp(lab["K"])), n=jnp.asarray(n))


def _replay_rollout(ctx: Context, a_model, label: str) -> Episodes:
    demos = Episodes.load(ctx.path("demos.npz"))
    with np.load(ctx.path("labels.npz")) as z:
        lab = {k: z[k] for k in z.files}
    E = demos.n
    task = ctx.task
    # The objects are placed anew for every replay / curriculum rollout (as on the real robot): the
    # recorded pose no longer fits exactly, which is why direct replay fails (GIPD Sec. III-A).
    physics = task.sample_physics(ctx.key_for(label), E, "nominal")
    demo = _demo_control_rate(demos, lab, LOG_EVERY)
    h_o = int(ctx.cfg["policy"]["obs_history"])
    ps0 = ex.ReplayState(frame=jnp.zeros((E,), jnp.int32), hist=jnp.zeros((E, h_o, demos.obs.shape[-1])), demo=demo)
    return ctx.run("nominal", physics, ex.replay_policy(task, ctx.ticks, a_model), ps0, label=label)


def _as_rollouts(eps: Episodes, reference_progress: np.ndarray | None) -> cur.Rollouts:
    """Policy-rate :class:`curriculum.Rollouts` with outcomes Failed / Nice Try / Successful
    (Nice Try: failed, but progressed further than the reference, e.g. its direct replay)."""
    obs = eps.frames(eps.obs)
    # An event anywhere inside a policy step counts for that frame.
    Tp = obs.shape[1]
    ev = eps.events[:, :Tp * eps.stride].reshape(eps.n, Tp, eps.stride, -1).any(2)
    # A failed episode without a persistent event stalled where its progress peaked: flag the frames
    # after the peak (the "persistent stall" of Sec. III-A, read off the progress signal).
    pf = eps.frames(eps.progress)[:, :Tp]
    after_peak = np.arange(Tp)[None, :] > np.argmax(pf >= pf.max(1, keepdims=True) - 0.01, axis=1)[:, None]
    silent = ~eps.success & ~ev.any((1, 2))
    ev = np.concatenate([ev, (after_peak & silent[:, None])[..., None]], -1)
    prog = eps.progress.max(1)
    outcome = np.where(eps.success, cur.SUCCESS, cur.FAILED)
    if reference_progress is not None:
        outcome = np.where(~eps.success & (prog > reference_progress + 0.05), cur.NICE_TRY, outcome)
    valid = np.ones(obs.shape[:2], bool)
    return cur.Rollouts(obs=jnp.asarray(obs), valid=jnp.asarray(valid), events=jnp.asarray(ev),
                        outcome=jnp.asarray(outcome, jnp.int32))


def _curriculum_config(ctx):
    t = ctx.cfg["timing"]
    lead = max(1, int(round(t["lead_s"] / ctx.task.policy_dt)))
    return cur.CurriculumConfig(h_o=int(ctx.cfg["policy"]["obs_history"]), persist=1, lead=lead,
                                margin=int(t["margin_frames"]), n_final=int(t["completion_frames"]))


def _fit_config(ctx):
    return cur.FitConfig(steps=int(ctx.cfg["timing"]["steps"]))


def stage_curriculum(ctx: Context) -> dict:
    """Replay (stage 0) then curriculum stages gated by the frozen predecessor (GIPD Sec. III-A)."""
    replay = _replay_rollout(ctx, None, "replay")
    replay.save(ctx.path("replay.npz"))
    ref_prog = replay.progress.max(1)
    n_stages = int(ctx.cfg["timing"]["stages"])
    rollouts = {0: replay}

    def rollout_fn(k, model):
        eps = _replay_rollout(ctx, model, f"curriculum-{k}")
        eps.save(ctx.path(f"curriculum_{k}.npz"))
        rollouts[k] = eps
        return _as_rollouts(eps, ref_prog)

    result = cur.run_curriculum(ctx.key_for("curriculum"), _as_rollouts(replay, None), rollout_fn, n_stages,
                                _curriculum_config(ctx), _fit_config(ctx))
    _save_timing(ctx.path("timing_models.npz"), result.a_models[-1], result.z_model)
    np.savez(ctx.path("curriculum_labels.npz"),
             **{f"{name}_{k}": np.asarray(getattr(lab, name)) for k, lab in enumerate(result.labels)
                for name in ("hist", "a", "a_mask", "z", "z_mask")})
    summary = {}
    for k, eps in rollouts.items():
        oc = np.asarray(_as_rollouts(eps, None if k == 0 else ref_prog).outcome)
        summary[f"stage_{k}"] = {"successful": int((oc == cur.SUCCESS).sum()), "nice_try": int((oc == cur.NICE_TRY).sum()),
                                 "failed": int((oc == cur.FAILED).sum()), "reasons": _count(eps.failure_reasons())}
    return summary


def _count(items):
    out = {}
    for x in items:
        out[x] = out.get(x, 0) + 1
    return out


def _save_timing(path, a_model, z_model):
    flat = {}
    for name, m in (("a", a_model), ("z", z_model)):
        leaves, _ = jax.tree_util.tree_flatten(m)
        for i, x in enumerate(leaves):
            flat[f"{name}_{i}"] = np.asarray(x)
        flat[f"{name}_hidden"] = np.asarray(m.hidden)
    np.savez(path, **flat)


def load_timing(path, obs_dim: int, h_o: int):
    """The (A, Z) timing classifiers saved by the curriculum stage."""
    with np.load(path) as z:
        out = []
        for name in ("a", "z"):
            hidden = tuple(int(h) for h in z[f"{name}_hidden"])
            like = cur.fit_classifier(jax.random.PRNGKey(0), np.zeros((2, h_o, obs_dim), np.float32),
                                      np.array([0, 1], bool), np.ones(2, bool),
                                      cur.FitConfig(steps=1, hidden=hidden))[0]
            treedef = jax.tree_util.tree_structure(like)
            n = treedef.num_leaves
            out.append(jax.tree_util.tree_unflatten(treedef, [jnp.asarray(z[f"{name}_{i}"]) for i in range(n)]))
    return tuple(out)


def stage_timing(ctx: Context) -> dict:
    """Table II: episode-grouped agreement of A and Z with the curriculum labels on held-out episodes
    (classifiers refit on the training episodes only)."""
    with np.load(ctx.path("curriculum_labels.npz")) as z:
        keys = sorted({k.rsplit("_", 1)[1] for k in z.files})
        cat = lambda name: np.concatenate([z[f"{name}_{k}"] for k in keys], 0)
        hist, a, am, zz, zm = (cat(n) for n in ("hist", "a", "a_mask", "z", "z_mask"))
    E = hist.shape[0]
    is_test = emetrics.episode_split(E, 0.3, int(ctx.cfg["seed"]))
    out = {}
    for name, y, m in (("admittance", a, am), ("complete", zz, zm)):
        tr_m, te_m = m & ~is_test[:, None], m & is_test[:, None]
        if te_m.sum() == 0 or y[te_m].min() == y[te_m].max() or y[tr_m].min() == y[tr_m].max():
            out[name] = {"f1": None, "bacc": None, "n_test_frames": int(te_m.sum()),
                         "note": "held-out labels have a single class"}
            continue
        clf, _ = cur.fit_classifier(ctx.key_for("timing-" + name), hist[~is_test].reshape((-1,) + hist.shape[2:]),
                                    y[~is_test].reshape(-1), tr_m[~is_test].reshape(-1), _fit_config(ctx))
        pred = np.asarray(cur.predict_proba(clf, jnp.asarray(hist))) >= 0.5
        sc = emetrics.episode_grouped_scores(jnp.asarray(y[is_test]), jnp.asarray(pred[is_test]),
                                             jnp.asarray(te_m[is_test]))
        out[name] = {"f1": float(sc.f1), "bacc": float(sc.balanced_accuracy), "n_test_frames": int(te_m.sum()),
                     "n_test_episodes": int(is_test.sum())}
    return out


def _training_episodes(ctx: Context):
    """(nominal-source episodes, executed episodes) of the curriculum trajectory dataset: the
    demonstrations plus the successful rollouts of the last curriculum stage (nominal = the
    replayed demonstration, observations and executed poses from the rollout)."""
    demos = Episodes.load(ctx.path("demos.npz"))
    last = int(ctx.cfg["timing"]["stages"]) - 1
    sources, executed = [], []
    for e in range(demos.n):
        sources.append(e)
        executed.append(demos.take([e]))
    if last >= 1 and os.path.exists(ctx.path(f"curriculum_{last}.npz")):
        cu = Episodes.load(ctx.path(f"curriculum_{last}.npz"))
        for e in np.nonzero(cu.success)[0]:
            sources.append(int(e))
            executed.append(cu.take([e]))
    return demos, sources, executed


def _pad_end(x, H):
    return np.concatenate([x, np.repeat(x[-1:], H - 1, axis=0)], 0)


def _dataset(ctx: Context, kind: str):
    """GIPDataset of the curriculum trajectories: ``kind="gip"`` targets the nominal GIP (pose +
    labelled stiffness and direction), ``"dp"`` the executed TCP pose chunks."""
    demos, sources, executed = _training_episodes(ctx)
    with np.load(ctx.path("labels.npz")) as z:
        lab = {k: z[k] for k in z.files}
    H = int(ctx.cfg["policy"]["horizon"])
    h_o = int(ctx.cfg["policy"]["obs_history"])
    cfg_gip = gip.GIPConfig(n_basis=int(ctx.cfg["policy"]["n_basis"]), tau=(H - 1) * ctx.task.policy_dt)
    k_ref = float(ctx.cfg["policy"]["k_ref"])
    obs_l, tg_l = [], []
    for src, eps in zip(sources, executed):
        f = lambda x: _pad_end(eps.frames(x)[0], H)
        fs = lambda x: _pad_end(demos.frames(x)[src], H)
        if kind == "gip":
            p, q, K, n = fs(demos.tcp_pos), fs(demos.tcp_quat), fs(lab["K"]) / k_ref, fs(lab["n"])
            nu, gamma = fs(lab["nu"]), fs(lab["gamma"])
        else:
            p, q = f(eps.tcp_pos), f(eps.tcp_quat)
            K = np.broadcast_to(np.eye(3) * ctx.cfg["dp"]["stiffness"] / k_ref, p.shape[:1] + (3, 3))
            n = np.broadcast_to(np.array([0.0, 0.0, 1.0]), p.shape)
            nu = gamma = np.ones(p.shape[:1])
        T = min(len(p), len(f(eps.obs)))
        tg = glabels.horizon_targets(jnp.asarray(p[:T], jnp.float32), jnp.asarray(q[:T], jnp.float32),
                                     jnp.asarray(K[:T], jnp.float32), jnp.asarray(n[:T], jnp.float32),
                                     ctx.task.policy_dt, H, config=cfg_gip, ridge=1e-6)
        win = np.asarray(tg.starts)[:, None] + np.arange(H)
        tg = tg.replace(nu=jnp.asarray(nu[:T][win], jnp.float32), gamma=jnp.asarray(gamma[:T][win], jnp.float32))
        obs_l.append(f(eps.obs)[:T])
        tg_l.append(tg)
    ds = gdata.make_dataset(obs_l, tg_l, h_o)
    return ds, cfg_gip


def _policy_config(ctx: Context, head: str, obs_dim: int, cfg_gip) -> gpolicy.PolicyConfig:
    p = ctx.cfg["policy"]
    return gpolicy.PolicyConfig(obs_dim=obs_dim, h_o=int(p["obs_history"]), horizon=int(p["horizon"]),
                                dt=ctx.task.policy_dt, gip=cfg_gip, head=head,
                                diffusion_steps=int(p["diffusion_steps"]), sample_steps=int(p["ddim_steps"]),
                                down_dims=tuple(int(d) for d in p["down_dims"]), obs_embed_dim=int(p["obs_embed"]),
                                cond_rates=bool(p["cond_rates"]))


def restart_tag(method: str, restart: int) -> str:
    """File tag of ``method``'s training number ``restart`` (0: ``method``; else ``<method>_r<restart>``):
    its checkpoints are ``ckpt_<tag>``, its final weights ``policy_<tag>``."""
    return method if restart == 0 else f"{method}_r{restart}"


def _train_cfg(ctx: Context, seed_name: str, restart: int = 0) -> tr.TrainConfig:
    """Training settings; restart ``r`` shifts the minibatch seed by ``1000 r``."""
    t = ctx.cfg["train"]
    return tr.TrainConfig(steps=int(t["steps"]), batch_size=int(t["batch_size"]), learning_rate=float(t["lr"]),
                          warmup_steps=int(t["warmup"]), ema_decay=float(t["ema"]),
                          seed=ctx.train_seed + len(seed_name) + 1000 * restart, log_every=max(1, int(t["steps"]) // 5),
                          eval_every=int(t["val_every"]), ckpt_every=int(t["ckpt_every"]),
                          keep=max(3, int(ctx.cfg["select"]["candidates"])))


def stage_train_diffusion(ctx: Context, method: str, restart: int = 0) -> dict:
    """Train the GIPD (``head="gip"``) or DP (``head="trajectory"``) diffusion policy; ``restart``
    > 0 is a further training with its own init and minibatch seeds (same data and split), saved
    under :func:`restart_tag`."""
    head = "gip" if method == "gipd" else "trajectory"
    tag = restart_tag(method, restart)
    ds, cfg_gip = _dataset(ctx, "gip" if method == "gipd" else "dp")
    train_ds, val_ds = gdata.split(ds, 0.2, ctx.split_seed)
    stats = gdata.compute_stats(train_ds)
    pcfg = _policy_config(ctx, head, int(ds.obs.shape[-1]), cfg_gip)
    pol = gpolicy.init_policy(ctx.key_for("init-" + tag, train=True), pcfg, stats)
    ctx.log(f"  [train {tag}] {train_ds.size} train / {val_ds.size} val windows")
    state, hist = tr.train(gpolicy.make_loss(pcfg, stats), pol.variables, train_ds, _train_cfg(ctx, method, restart),
                           val_data=val_ds, ckpt_dir=ctx.path(f"ckpt_{tag}"),
                           metadata={"config": pcfg.to_json(), "stats": gdata.stats_to_json(stats)},
                           log=lambda m: ctx.log(f"  [train {tag}] {m}"))
    final = pol.replace(variables=state.ema_params)
    gpolicy.save_policy(ctx.path(f"policy_{tag}"), final)
    last_val = hist["val"][-1] if hist["val"] else None
    return {"windows": ds.size, "final_val": last_val, "resumed_from": hist["resumed_from"]}


def _n0(ctx: Context) -> np.ndarray:
    with np.load(ctx.path("labels.npz")) as z:
        n = z["n"][:, 0].mean(0)
    return n / np.linalg.norm(n)


def load_method(ctx: Context, method: str, restart: int = 0):
    """The saved trained model of ``method``: a ``gipd.policy.Policy`` (gipd, dp) or an ``ACPModel``.
    ``restart`` > 0: the final weights of that further training (see :func:`restart_tag`)."""
    if method in ("gipd", "dp"):
        return gpolicy.load_policy(ctx.path(f"policy_{restart_tag(method, restart)}"))[0]
    if method == "acp":
        return acp_lib.load(ctx.path(f"policy_{restart_tag(method, restart)}"))
    raise ValueError(f"unknown method {method!r}; known: gipd, dp, acp")


def checkpoint_model(model, mgr: checkpoints.Manager, step: int):
    """``model`` (see :func:`load_method`) with the EMA weights of training checkpoint ``step``."""
    raw = mgr.restore(int(step))[0]["ema_params"]
    return model.replace(variables=jax.tree_util.tree_map(lambda r, v: jnp.asarray(r, v.dtype), raw, model.variables))


def _save_method(ctx: Context, method: str, model) -> None:
    if method == "acp":
        acp_lib.save(ctx.path("policy_acp"), model)
    else:
        gpolicy.save_policy(ctx.path(f"policy_{method}"), model)


def method_policy(ctx: Context, method: str, B: int, model=None):
    """(policy_fn, policy_state0, executor_fn or None, executor_state0 or None) of a trained method
    for ``B`` worlds; ``model`` (see :func:`load_method`) defaults to the saved one."""
    if method not in ("gipd", "dp", "acp"):
        raise ValueError(f"unknown method {method!r}; known: gipd, dp, acp")
    model = load_method(ctx, method) if model is None else model
    h_o = int(ctx.cfg["policy"]["obs_history"])
    obs_dim = Episodes.load(ctx.path("demos.npz")).obs.shape[-1]
    n0 = jnp.asarray(_n0(ctx), jnp.float32)
    k_ref = float(ctx.cfg["policy"]["k_ref"])
    clip = bool(ctx.cfg["policy"]["clip_stiffness"])
    steps = int(ctx.cfg["policy"]["ddim_steps"])   # sampling steps: an execution setting (any <= diffusion_steps)
    if method in ("gipd", "dp"):
        pol = model
        if method == "gipd":
            a_model, z_model = load_timing(ctx.path("timing_models.npz"), obs_dim, h_o)
            K0 = ctx.cfg["labels"]["k_perp"] / k_ref * jnp.eye(3)
            lab = ctx.cfg["labels"]
            k_bounds = (lab["k_min"], max(lab["k_max"], lab["k_perp"])) if clip else None
            fn = ex.gipd_policy(ctx.task, pol, a_model, z_model, ctx.ticks, ctx.task.control_dt, k_ref,
                                chain_rates=ctx.cfg["policy"]["chain_rates"], k_bounds=k_bounds,
                                anchor=ctx.cfg["policy"]["anchor"], steps=steps)
        else:
            K0 = ctx.cfg["dp"]["stiffness"] / k_ref * jnp.eye(3)
            fn = ex.dp_policy(ctx.task, pol, ctx.ticks, ctx.task.control_dt, ctx.cfg["dp"]["stiffness"], steps=steps)
        ps0 = _batched(ex.init_boundary_state(h_o, obs_dim, K0, n0), B)
        return fn, ps0, None, None
    init, fn = acp_lib.make_executor(model.replace(sample_steps=steps), ctx.cfg["acp"], ctx.cfg["impedance"]["k_rot"],
                                     ctx.task, clip)
    return _hold, jnp.zeros((B,)), fn, _batched(init(), B)


def stage_train_acp(ctx: Context, restart: int = 0) -> dict:
    """ACP baseline on the initial demonstrations (GIPD Sec. IV-A/C); ``restart`` as in
    :func:`stage_train_diffusion`."""
    demos = Episodes.load(ctx.path("demos.npz"))
    return acp_lib.train_on_demos(ctx, demos, _train_cfg(ctx, "acp", restart), tag=restart_tag("acp", restart))


def check_select(sel: dict) -> None:
    """Clear errors for the ``select`` settings (before any stage runs)."""
    n, n_cand, restarts, accept = (sel["trials"], sel["candidates"], sel["restarts"], sel["accept"])
    if int(n) < 0 or int(n_cand) < 1 or int(restarts) < 1:
        raise ValueError(f"select.trials must be >= 0, select.candidates and select.restarts >= 1; "
                         f"got {n}, {n_cand} and {restarts}")
    if int(restarts) > 1 and int(n) == 0:
        raise ValueError(f"select.restarts={restarts} needs select.trials > 0: restarts are judged on the "
                         "validation worlds")
    if not 0.0 <= float(accept) <= 1.0:
        raise ValueError(f"select.accept is a success fraction in [0, 1], got {accept}")


def stage_select(ctx: Context, method: str, restart: int = 0, incumbent: int | None = None) -> dict:
    """Checkpoint choice by closed-loop success on validation worlds.

    The last ``select.candidates`` checkpoints of ``method``'s training ``restart`` (their EMA
    weights, one every ``train.ckpt_every`` steps) each run the same ``select.trials`` nominal
    worlds (key ``select-nominal``, not the evaluation worlds' key) with the same rollout noise; the
    most successful (ties: the later step) is saved as the method's policy, for a restart only if
    it has more successes than ``incumbent`` (the best of the earlier trainings). The evaluation
    worlds and the challenging condition are never looked at. One rollout per candidate, all
    sharing one compile (the policies are :class:`cmpjax.sim.rollout.ParamFn`s: weights are arguments).

    Returns:
      ``{"n", "selected_step", "candidates": {step: successes}, "best", "saved"}`` (``best``: the
      selected step's successes; ``saved``: whether it became the method's policy);
      ``selected_step`` is None (and the final weights stay) when ``select.trials`` is 0.
    """
    check_select(ctx.cfg["select"])
    n, n_cand = int(ctx.cfg["select"]["trials"]), int(ctx.cfg["select"]["candidates"])
    if n == 0:
        return {"n": 0, "selected_step": None, "candidates": {}}
    model = load_method(ctx, method, restart)
    mgr = checkpoints.Manager(ctx.path(f"ckpt_{restart_tag(method, restart)}"), keep=None)
    steps = mgr.all_steps()[-n_cand:]
    physics = ctx.task.sample_physics(ctx.key_for("select-nominal"), n, "nominal")
    scores, best = {}, None
    for s in steps:
        cand = checkpoint_model(model, mgr, s)
        fn, ps0, exec_fn, es0 = method_policy(ctx, method, n, cand)
        eps = ctx.run("nominal", physics, fn, ps0, exec_fn, es0, label=f"select {method} step {s}",
                      key_name=f"select {method}")
        scores[s] = int(eps.success.sum())
        if best is None or scores[s] >= scores[best[0]]:
            best = (s, cand)
    mgr.close()
    tag, saved = restart_tag(method, restart), restart == 0 or scores[best[0]] > incumbent
    if saved:
        _save_method(ctx, method, best[1])
    ctx.log(f"  [select {tag}] step {best[0]}: {scores[best[0]]}/{n} validation successes"
            + ("" if restart == 0 else f" ({'saved' if saved else 'kept the earlier'}: best before {incumbent})"))
    return {"n": n, "selected_step": int(best[0]), "candidates": {str(s): v for s, v in scores.items()},
            "best": scores[best[0]], "saved": bool(saved)}


def train_and_select(ctx: Context, method: str, step: Callable[[str, Callable[[], dict]], dict]) -> tuple[dict, dict]:
    """Train ``method`` and choose its policy (:func:`stage_select`), retraining with fresh init and
    minibatch seeds while the best validation success fraction is below ``select.accept``, up to
    ``select.restarts`` trainings in all. ``step(name, fn)`` runs a resumable stage.

    Returns:
      (train, select) results of the first training; with ``select.restarts`` > 1, ``select`` adds
      ``"restarts"``: the select results of every training, and ``"selected_restart"``.
    """
    sel_cfg = ctx.cfg["select"]

    def train(r):
        return stage_train_acp(ctx, r) if method == "acp" else stage_train_diffusion(ctx, method, r)

    train0 = step(f"train_{method}", lambda: train(0))
    sel = [step(f"select_{method}", lambda: stage_select(ctx, method))]
    n, restarts = int(sel_cfg["trials"]), int(sel_cfg["restarts"])
    while len(sel) < restarts and (best := max(r["best"] for r in sel)) < float(sel_cfg["accept"]) * n:
        r = len(sel)
        ctx.log(f"  [select {method}] best {best}/{n} < select.accept={sel_cfg['accept']}: training restart {r}")
        step(f"train_{restart_tag(method, r)}", lambda r=r: train(r))
        sel.append(step(f"select_{restart_tag(method, r)}", lambda r=r: stage_select(ctx, method, r, best)))
    if restarts == 1:
        return train0, sel[0]
    chosen = max(i for i, r in enumerate(sel) if r["saved"])
    return train0, {**sel[chosen], "restarts": sel, "selected_restart": chosen}


def evaluate(ctx: Context, method: str, condition: str, n: int, model=None) -> Episodes:
    """The evaluation rollout of Tables III-IV: the first ``n`` worlds of ``condition``'s evaluation
    key with ``method`` (``model`` defaults to the saved policy; see :func:`load_method`)."""
    physics = ctx.task.sample_physics(ctx.key_for(f"eval-{condition}"), n, condition)
    fn, ps0, exec_fn, es0 = method_policy(ctx, method, n, model)
    return ctx.run(condition, physics, fn, ps0, exec_fn, es0, label=f"eval {method} {condition}")


def stage_eval(ctx: Context, method: str, condition: str, n: int) -> dict:
    """``n`` fresh worlds of ``condition`` with a fixed, trained method."""
    eps = evaluate(ctx, method, condition, n)
    eps.save(ctx.path(f"eval_{method}_{condition}.npz"))
    return {"success": int(eps.success.sum()), "n": n, "reasons": _count(eps.failure_reasons())}


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------
def write_report(ctx: Context, results: dict) -> str:
    """Tables II-IV (Markdown), metrics JSON and the Fig. 4-style plot; returns the Markdown."""
    info = {"task": ctx.task.name, "backend": ctx.backend_kind, "device": ctx.device, "seed": ctx.cfg["seed"],
            "train_seed": ctx.train_seed}
    return render_report(ctx.run_dir, ctx.cfg, info, results, ctx.path("eval_gipd_nominal.npz"))


def render_report(run_dir: str, cfg: dict, info: dict, results: dict, gipd_log: str | None) -> str:
    """:func:`write_report` from saved pieces: ``info`` holds ``task, backend, device, seed,
    train_seed``; ``gipd_log`` is GIPD's nominal evaluation log (``eval_gipd_nominal.npz``) for the
    Fig. 4 plot. Writes ``tables.md``, ``metrics.json`` (``info`` + ``results``) and the plot into
    ``run_dir``; returns the Markdown."""
    task = info["task"]
    seeds = f"seed {cfg['seed']}" + ("" if info["train_seed"] == cfg["seed"] else f" (train seed {info['train_seed']})")
    caption = (f"cmpjax simulation, task {task}, backend {info['backend']} on {info['device']}, {seeds}, "
               f"{cfg['demos']['n']} expert demos, {cfg['eval']['nominal_trials']} nominal / "
               f"{cfg['eval']['challenging_trials']} challenging trials per method")
    tm = results["timing"]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"
    t2 = tables.markdown_table(["Task", "Adm. F1", "Adm. BAcc", "Complete F1", "Complete BAcc"],
                               [[task, fmt(tm["admittance"]["f1"]), fmt(tm["admittance"]["bacc"]),
                                 fmt(tm["complete"]["f1"]), fmt(tm["complete"]["bacc"])]])
    names = {"gipd": "GIPD", "acp": "ACP", "dp": "DP"}
    nominal = {names[m]: {task: (r["success"], r["n"])} for m, r in results["eval"]["nominal"].items()}
    chall = {names[m]: {task: (r["success"], r["n"])} for m, r in results["eval"]["challenging"].items()}
    reasons = tables.markdown_table(
        ["Method", "Condition", "Outcomes"],
        [[names[m], c, ", ".join(f"{k}: {v}" for k, v in sorted(r["reasons"].items()))]
         for c in ("nominal", "challenging") for m, r in results["eval"][c].items()])
    sel = results.get("select", {})
    per_step = lambda r: ", ".join(f"{k}: {v}/{r['n']}" for k, v in r["candidates"].items()) or "-"
    picked = tables.markdown_table(
        ["Method", "Validation successes per checkpoint step", "Selected step"],
        [[names[m] + ("" if i == 0 else f" (restart {i})"), per_step(ri),
          ("final" if ri["selected_step"] is None else str(ri["selected_step"]))
          + (" (policy)" if "restarts" in r and i == r["selected_restart"] else "")]
         for m, r in sel.items() for i, ri in enumerate(r.get("restarts", [r]))])
    md = "\n".join([
        f"# GIPD {task}: results\n",
        f"### Table II: episode-grouped agreement of the timing predictors with curriculum labels\n\n{t2}\n\n_{caption}_\n",
        tables.success_table("Table III: nominal-condition task success", nominal, [task], caption),
        tables.success_table(f"Table IV: challenging-condition task success ({CHALLENGING[task]})", chall, [task],
                             caption),
        f"### Per-trial outcomes\n\n{reasons}\n",
        f"### Checkpoint selection (nominal validation worlds, not the evaluation worlds)\n\n{picked}\n",
        f"### Curriculum\n\n```json\n{json.dumps(results['curriculum'], indent=1)}\n```\n",
    ])
    atomic_write_text(os.path.join(run_dir, "tables.md"), md)
    atomic_write_json(os.path.join(run_dir, "metrics.json"), {**info, **results})
    if cfg["eval"]["plot"] and "gipd" in results["eval"]["nominal"] and gipd_log is not None:
        from cmpjax.eval import plots
        plots.gip_rollout_figure(Episodes.load(gipd_log), 0, os.path.join(run_dir, "fig4_gipd_rollout.png"),
                                 title=f"GIPD {task}")
    return md


def check_data_reusable(src_run: str, cfg: dict) -> None:
    """Raise ``ValueError`` naming the keys if ``cfg`` differs from ``src_run``'s config in a key
    one of its data stages read (only ``TRAINING_KEYS`` may differ)."""
    saved = config_io.merge(DEFAULTS, config_io.load_yaml(os.path.join(src_run, "config.yaml")),
                            where=f"{src_run}/config.yaml")
    clash = [k for k in config_io.differences(saved, cfg)
             if k == "policy.obs_history" or not k.startswith(TRAINING_KEYS)]
    if clash:
        raise ValueError(f"cannot reuse the data stages of {src_run}: its config differs in {clash}, "
                         f"which they depend on (only {', '.join(TRAINING_KEYS)}* may differ)")


def reuse_data_stages(src_run: str, run_dir: str, cfg: dict, log: Callable[[str], None] = print) -> None:
    """Start ``run_dir`` from the finished data stages of ``src_run`` (same task, seed, demos,
    labels, curriculum and timing settings), so that retraining with another ``train_seed`` or
    policy setting sees the same data and is evaluated on the same worlds.

    Raises:
      ValueError: see :func:`check_data_reusable`, or ``src_run`` has not finished its data stages.
    """
    check_data_reusable(src_run, cfg)
    runs.copy_stages(src_run, run_dir, DATA_STAGES, DATA_FILES)
    log(f"[gipd] reusing stages {', '.join(DATA_STAGES)} of {src_run}")


def run_pipeline(cfg: dict, run_dir: str, stages, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) every stage; returns the results dict also written to ``metrics.json``."""
    ex.check_chain_rates(cfg["policy"]["chain_rates"], "policy.chain_rates")   # before any stage runs
    ex.check_anchor(cfg["policy"]["anchor"], "policy.anchor")
    check_select(cfg["select"])
    ctx = Context(cfg, run_dir, log)
    log(f"[gipd] backend {ctx.backend_kind} on {ctx.device}; {cfg['demos']['n']} demos")
    results: dict = {}
    t0 = time.time()

    def step(name, fn):
        log(f"[stage] {name} (t = {time.time() - t0:.0f} s)")
        return stages.run(name, fn)

    results["demos"] = step("demos", lambda: stage_demos(ctx))
    results["labels"] = step("labels", lambda: stage_labels(ctx))
    results["curriculum"] = step("curriculum", lambda: stage_curriculum(ctx))
    results["timing"] = step("timing", lambda: stage_timing(ctx))
    methods = list(cfg["eval"]["methods"])
    unknown = set(methods) - {"gipd", "dp", "acp"}
    if unknown:
        raise ValueError(f"eval.methods has unknown entries {sorted(unknown)}; known: gipd, acp, dp")
    results["train"], results["select"] = {}, {}
    for m in methods:
        results["train"][m], results["select"][m] = train_and_select(ctx, m, step)
    results["eval"] = {"nominal": {}, "challenging": {}}
    for cond, n in (("nominal", cfg["eval"]["nominal_trials"]), ("challenging", cfg["eval"]["challenging_trials"])):
        for m in methods:
            results["eval"][cond][m] = step(f"eval_{m}_{cond}",
                                            lambda m=m, cond=cond, n=n: stage_eval(ctx, m, cond if cond == "nominal"
                                                                                   else CHALLENGING[ctx.task.name], int(n)))
    md = write_report(ctx, results)
    log(md)
    return results
