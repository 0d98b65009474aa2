"""The GIPD experiment pipeline (GIPD Sec. IV-A), stage by stage, on the experiment harness.

    demos      scripted privileged experts (kinesthetic stand-in) on randomised nominal worlds
    labels     interaction direction, validity/confidence and offline stiffness (eqs. 5-7)
    curriculum direct replay of each demo (A = 0), then Failed -> Nice Try -> Successful: M0 from
               replay failures, rollouts gated by the frozen M_k, M_{k+1} from propagated labels,
               completion model Z (Sec. III-A)
    timing     Table II: episode-grouped F1 / balanced accuracy of A and Z on held-out episodes
    train_*    every method of ``eval.methods`` (the registry's GIPD, DP, ACP), then select_*:
               checkpoint choice on validation worlds
    eval_*     every method on fresh nominal and challenging worlds, fixed policies (Tables III-IV)
    report     tables (k/n with 95% Wilson intervals), metrics JSON, figures

Each stage stores its arrays under ``<run>/data`` and its summary in ``stages.json``
(:class:`cmpjax.harness.stages.StageRunner`); ``--resume`` skips finished stages and
:func:`reuse_data_stages` starts a new run from another's data stages. Policies never see the
wrench; GIPD uses it only in the executor.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.control import admittance, impedance
from cmpjax.eval import metrics as emetrics
from cmpjax.harness import config as hconfig
from cmpjax.harness import stages as hstages
from cmpjax.io import checkpoints
from cmpjax.io.runs import atomic_savez, load_npz
from cmpjax.methods import METHODS
from cmpjax.methods.gipd import curriculum as cur
from cmpjax.methods.gipd import execution as ex
from cmpjax.methods.gipd import labels as glabels
from cmpjax.methods.gipd.config import GIPDConfig
from cmpjax.methods.gipd.episodes import LOG_EVERY, Episodes, from_rollout
from cmpjax.methods.gipd.methods import batched, checkpoint_model, hold, restart_tag
from cmpjax.harness import results as hresults
from cmpjax.harness.results import count
from cmpjax.methods.gipd.report import render_report
from cmpjax.sim import backends, camera, experts, rollout, sharding
from cmpjax.sim.tasks import TASKS, get_task

# The executor's mode for the task's interaction axis (GIPD Table I).
MODE = {"contact": "search", "motion": "progress"}

# The data stages (demonstrations, labels, curriculum rollouts, timing classifiers) and their files
# under <run>/data. A run may reuse another's data stages when its config differs only in keys no
# data stage reads: TRAINING_KEYS (prefixes), except policy.obs_history (the classifiers' history).
DATA_STAGES = ("demos", "labels", "curriculum", "timing")
DATA_FILES = ("demos.npz", "labels.npz", "replay.npz", "curriculum_*.npz", "timing_models.npz")
TRAINING_KEYS = ("train_seed", "split_seed", "n_threads", "parallel", "train.", "select.", "eval.", "acp.", "dp.", "policy.")


class Context:
    """Static objects of one run: typed config, task, backends, controller and executor parameters,
    keys, and the run's data (demonstrations, labels, timing models: loaded once, when first read).

    ``mesh`` (``cmpjax.sim.sharding.world_mesh()``, mjx backend only) spreads every rollout's
    worlds over the mesh's devices; batches must then divide over them."""

    def __init__(self, cfg: GIPDConfig, run_dir: str, log: Callable[[str], None], mesh=None):
        if not isinstance(cfg, GIPDConfig):
            raise TypeError(f"Context needs a GIPDConfig (cmpjax.harness.config.parse), got {type(cfg).__name__}")
        self.cfg, self.run_dir, self.log = cfg, run_dir, log
        self.spec = TASKS.get(cfg.task)
        self.task = get_task(cfg.task)
        self.data_dir = os.path.join(run_dir, "data")
        os.makedirs(self.data_dir, exist_ok=True)
        self.ticks = int(round(self.task.policy_dt / self.task.control_dt))
        self.selection = self.spec.interaction
        self.challenging = self.spec.challenging
        self.imp = impedance.impedance_params(self.task.robot_info, control_dt=self.task.control_dt,
                                              damping_ratio=cfg.impedance.damping_ratio)
        given = {k: v for k, v in dataclasses.asdict(cfg.executor).items() if v is not None}
        self.exec_params = admittance.make_params(MODE[self.selection], **given)
        self.exec_init, self.executor_fn = ex.make_executor(self.exec_params, cfg.impedance.k_rot,
                                                             self.task.control_dt)
        c = cfg.camera
        self.camera = (camera.camera_params(control_dt=self.task.control_dt, **{
            k: v for k, v in dataclasses.asdict(c).items() if k != "enabled"}) if c.enabled else None)
        self.key = jax.random.PRNGKey(cfg.seed)
        self.train_seed = cfg.seed if cfg.train_seed is None else cfg.train_seed
        self.train_key = jax.random.PRNGKey(self.train_seed)
        self.split_seed = self.train_seed if cfg.split_seed is None else cfg.split_seed
        self._backends: dict = {}
        self.backend_kind = backends.resolve_kind(cfg.backend)
        if mesh is not None and self.backend_kind != "mjx":
            raise ValueError(f"sharding worlds over devices needs the mjx backend, got backend {self.backend_kind!r}")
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
            kw = ({"n_threads": self.cfg.n_threads, "parallel": self.cfg.parallel}
                  if self.backend_kind == "mujoco" else {"mesh": self.mesh})
            self._backends[condition] = backends.make_backend(self.backend_kind, self.task, condition, **kw)
        return self._backends[condition]

    def path(self, name: str) -> str:
        return os.path.join(self.data_dir, name)

    @functools.cached_property
    def demos(self) -> Episodes:
        """The kept expert demonstrations (``demos.npz``, written by the demos stage)."""
        return Episodes.load(self.path("demos.npz"))

    @functools.cached_property
    def labels(self) -> dict[str, np.ndarray]:
        """The demonstrations' interaction labels (``labels.npz``: n, nu, gamma, K, m, s at 50 Hz)."""
        return load_npz(self.path("labels.npz"))

    @functools.cached_property
    def n0(self) -> np.ndarray:
        """Mean initial interaction direction of the demonstrations (unit (3,)): every plan chain's first n."""
        n = self.labels["n"][:, 0].mean(0)
        return n / np.linalg.norm(n)

    @functools.cached_property
    def timing_models(self):
        """The (A, Z) timing classifiers saved by the curriculum stage."""
        return load_timing(self.path("timing_models.npz"), int(self.demos.obs.shape[-1]), self.cfg.policy.obs_history)

    def run(self, condition, physics, policy_fn, policy_state0, executor_fn=None, executor_state0=None,
            label="rollout", key_name: str | None = None, log_qpos: bool = False,
            privileged: bool = False) -> Episodes:
        """One batched closed-loop rollout -> :class:`Episodes` (log at 50 Hz). Its key (policy and
        sensor noise) is ``key_for(key_name or label)``; ``log_qpos`` keeps the scene's positions (clips).
        With ``camera.enabled`` everything sees the objects through the camera, except a
        ``privileged`` executor (the scripted demonstrator); the logged observations are the camera's."""
        B = int(physics.qpos0.shape[0])
        t0 = time.time()
        es0 = batched(self.exec_init(), B) if executor_state0 is None else executor_state0
        physics, policy_state0, es0 = sharding.shard_worlds((physics, policy_state0, es0), self.mesh, B)
        steps = rollout.policy_steps(self.task, self.cfg.episode_s)
        with hstages.Progress(steps, f"{label}: policy steps", self.log) as bar:
            res = rollout.rollout(self.backend(condition), self.task, physics, policy_fn,
                                  executor_fn or self.executor_fn, key=self.key_for(key_name or label),
                                  impedance_params=self.imp, policy_state0=policy_state0, executor_state0=es0,
                                  states_batched=True, log_every=LOG_EVERY, duration_s=self.cfg.episode_s,
                                  progress=lambda done, total: bar.update(1), log_qpos=log_qpos,
                                  camera=self.camera, privileged_executor=privileged)
        eps = from_rollout(res, LOG_EVERY * self.task.control_dt, self.ticks // LOG_EVERY)
        self.log(f"  [{label}] {B} worlds x {eps.tcp_pos.shape[1] * eps.log_dt:.1f} s ({condition}) in "
                 f"{time.time() - t0:.0f} s: {int(eps.success.sum())}/{B} successful")
        return eps


# ------------------------------------------------------------------------------------------------
# Data stages
# ------------------------------------------------------------------------------------------------
def expert_policy(ctx: Context, condition: str, physics):
    """(policy_fn, policy_state0, executor_fn, executor_state0) of the task's privileged scripted
    expert (the demonstrator) on these worlds. It also logs the wrench of every control tick
    (``aux["wrench_ticks"]``: the last ``LOG_EVERY`` ticks at each log entry), the stream ACP's
    spectrogram is cut from."""
    expert = experts.get_expert(ctx.task)
    be = ctx.backend(condition)
    B = int(physics.qpos0.shape[0])
    obs0 = be.observe(be.reset(sharding.shard_worlds(physics, ctx.mesh, B)))

    def executor_fn(es, plan, obs, wrench, t_plan, key):
        state, ticks = es
        ticks = jnp.concatenate([ticks[1:], wrench[None]], 0)
        state, ref = expert.step(state, obs, wrench)
        return (state, ticks), ref, {"wrench_ticks": ticks}

    return hold, jnp.zeros((B,)), executor_fn, (jax.vmap(expert.init)(obs0), jnp.zeros((B, LOG_EVERY, 6)))


def stage_demos(ctx: Context) -> dict:
    """Scripted expert demonstrations on randomised nominal worlds; keep the successful ones."""
    n = ctx.cfg.demos.n
    physics = ctx.task.sample_physics(ctx.key_for("demos"), n, "nominal")
    eps = ctx.run("nominal", physics, *expert_policy(ctx, "nominal", physics), label="demos", privileged=True)
    keep = eps.success | ctx.cfg.demos.keep_failed
    if keep.sum() < 2:
        raise RuntimeError(f"only {int(keep.sum())}/{n} expert demonstrations succeeded; need >= 2")
    eps.take(keep).save(ctx.path("demos.npz"))
    return {"n_run": n, "n_kept": int(keep.sum()), "expert_success": f"{int(eps.success.sum())}/{n}"}


def _label_params(cfg: GIPDConfig):
    c = cfg.labels
    return glabels.make_label_params(half_width=c.half_width, f_low=c.f_low, f_high=c.f_high,
                                     k_max=c.k_max, k_min=c.k_min, k_perp=c.k_perp,
                                     settle=c.settle_frames, n_stable=c.stable_frames)


def _pre_contact_direction(lab, params, how: str):
    """Direction of the demonstrations' pre-contact frames: ``"demo"`` each one's first stable
    contact (None: :func:`labels.interaction_labels` computes it), ``"task"`` the task's nominal
    direction, their mean (:func:`labels.nominal_direction`): every demonstration of one task
    approaches the same face, so a per-demonstration difference there is label noise."""
    if how == "demo":
        return None
    d = glabels.pre_contact_direction(lab.n, lab.nu > 0, lab.gamma, params)
    has_valid = jnp.any(lab.nu > 0, axis=-1)
    return glabels.nominal_direction(d, has_valid.astype(d.dtype))


def stage_labels(ctx: Context) -> dict:
    """GIPD eqs. 5-7 on each demonstration (log rate): signed direction n, nu, gamma, stiffness K.
    Pre-contact frames (before a demonstration's first valid frame) get the direction of
    ``labels.pre_contact`` (:func:`_pre_contact_direction`), never the transient of the first
    valid frame."""
    demos = ctx.demos
    params = _label_params(ctx.cfg)
    v, f = jnp.asarray(demos.tcp_vel[..., :3]), jnp.asarray(demos.wrench[..., :3])
    lab = glabels.interaction_labels(v, f, params, ctx.selection)
    pre = _pre_contact_direction(lab, params, ctx.cfg.labels.pre_contact)
    if pre is not None:
        lab = glabels.interaction_labels(v, f, params, ctx.selection, pre_contact=pre)
    out = {k: np.asarray(getattr(lab, k)) for k in ("n", "nu", "gamma", "K", "m", "s")}
    out["K"] = _smooth(out["K"], ctx.cfg.labels.smooth_frames)
    atomic_savez(ctx.path("labels.npz"), **out)
    valid = out["nu"] > 0
    eig = np.linalg.eigvalsh(out["K"].reshape(-1, 3, 3))
    before = np.arange(valid.shape[1])[None] < np.argmax(valid, 1)[:, None]
    n_y = np.abs(out["n"][..., 1])[before]
    return {"valid_fraction": float(valid.mean()), "k_min_eig": float(eig.min()), "k_max_eig": float(eig.max()),
            "pre_contact_n": [float(x) for x in out["n"][0, 0]] if before[0, 0] else None,
            "pre_contact_abs_ny_max": float(n_y.max()) if n_y.size else None}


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


def _replay_rollout(ctx: Context, a_model, label: str, z_model=None) -> Episodes:
    """Replay every demonstration on freshly placed objects; ``a_model`` (and ``z_model``) frozen
    timing predictors gate the directional correction (and terminate on completion): a curriculum
    rollout. Without them: the direct replay."""
    demos, E, task = ctx.demos, ctx.demos.n, ctx.task
    # The objects are placed anew for every replay / curriculum rollout (as on the real robot): the
    # recorded pose no longer fits exactly, which is why direct replay fails (GIPD Sec. III-A).
    physics = task.sample_physics(ctx.key_for(label), E, "nominal")
    demo = _demo_control_rate(demos, ctx.labels, LOG_EVERY)
    h_o = ctx.cfg.policy.obs_history
    ps0 = ex.ReplayState(frame=jnp.zeros((E,), jnp.int32), hist=jnp.zeros((E, h_o, demos.obs.shape[-1])), demo=demo)
    return ctx.run("nominal", physics, ex.replay_policy(task, ctx.ticks, a_model, z_model), ps0, label=label)


def _success_frame(eps: Episodes, Tp: int) -> np.ndarray:
    """``(E,)`` first policy frame of the recorded success event, -1 where none. The task's event
    detector latches progress at 1 from the success on (``cmpjax.sim.tasks.events``), so the event
    starts the final run of progress 1; a policy frame counts from its observation (the first log
    entry of the step) on. An event after the last policy frame gives ``Tp`` (no complete frame)."""
    at1 = eps.progress >= 1.0 - 1e-6
    T = at1.shape[1]
    below = ~at1
    last_below = np.where(below.any(1), T - 1 - np.argmax(below[:, ::-1], 1), -1)
    frame = np.minimum(-(-(last_below + 1) // eps.stride), Tp)
    return np.where(at1[:, -1], frame, -1).astype(np.int32)


def _policy_frames_any(x: np.ndarray, Tp: int, stride: int) -> np.ndarray:
    """``(E, Tp)`` True where any log entry of the policy step is True."""
    return x[:, :Tp * stride].reshape(x.shape[0], Tp, stride, *x.shape[2:]).any(2)


def _reached_progress(r: cur.Rollouts, cfg: cur.CurriculumConfig) -> np.ndarray:
    """``(E,)`` progress reached before each rollout's failure frontier (1 once its success event
    was recorded)."""
    _, frontier, _, _ = cur.episode_frontiers(r, cfg)
    prog = np.asarray(r.progress)
    t = np.arange(prog.shape[1])[None]
    reached = np.max(np.where(t < np.asarray(frontier)[:, None], prog, 0.0), axis=1)
    return np.where(np.asarray(r.complete_frame) >= 0, 1.0, reached)


def _nice_try_reference(replay: Episodes, ctx) -> float | None:
    """The direct replays' failure frontier in task-progress terms: the median progress the failing
    replays reached before their failure frontier (None if every replay succeeded)."""
    r = _as_rollouts(replay, None, ctx)
    cfg = _curriculum_config(ctx)
    r = r.replace(progress=jnp.asarray(replay.frames(replay.progress)[:, :r.obs.shape[1]], jnp.float32),
                  complete_frame=jnp.asarray(_success_frame(replay, r.obs.shape[1])))
    failed = np.asarray(cur.episode_frontiers(r, cfg)[2])        # admittance failures
    if not failed.any():
        return None
    return float(np.median(_reached_progress(r, cfg)[failed]))


def _as_rollouts(eps: Episodes, nice_try_ref: float | None, ctx=None) -> cur.Rollouts:
    """Policy-rate :class:`curriculum.Rollouts` with outcomes Failed / Nice Try / Successful,
    per-frame task progress, tool-object contact and the success-event frame.

    Nice Try (partial progress): failed, but reached further than the direct replays' failure
    frontier before its own failure (:func:`_nice_try_reference` plus ``timing.nice_try_margin``;
    a rollout that reached its success event and was not terminated counts as having reached 1).
    The reference is the replays' failure frontier pooled over the stage, not the progress of each
    episode's own replay: every rollout places the objects anew, so one replay's progress is a
    noisy reference for another placement, and any rollout that gets past the place where the
    replays failed has made the partial progress Nice Try stands for. Contact: any log entry of
    the policy step with a sensed force above ``timing.contact_force`` (0.5 N without ``ctx``)."""
    t_cfg = None if ctx is None else ctx.cfg.timing
    obs = eps.frames(eps.obs)
    # An event anywhere inside a policy step counts for that frame.
    Tp = obs.shape[1]
    ev = _policy_frames_any(eps.events, Tp, eps.stride)
    complete = _success_frame(eps, Tp)
    # A failed episode without a persistent event stalled where its progress peaked: flag the frames
    # after the peak (the "persistent stall" of Sec. III-A, read off the progress signal); not one
    # that reached its success event (a termination failure, see curriculum.episode_frontiers).
    pf = eps.frames(eps.progress)[:, :Tp]
    after_peak = np.arange(Tp)[None, :] > np.argmax(pf >= pf.max(1, keepdims=True) - 0.01, axis=1)[:, None]
    silent = ~eps.success & ~ev.any((1, 2)) & (complete < 0)
    ev = np.concatenate([ev, (after_peak & silent[:, None])[..., None]], -1)
    f_contact = 0.5 if t_cfg is None else t_cfg.contact_force
    contact = _policy_frames_any(np.linalg.norm(eps.wrench[..., :3], axis=-1) > f_contact, Tp, eps.stride)
    outcome = np.where(eps.success, cur.SUCCESS, cur.FAILED)
    valid = np.ones(obs.shape[:2], bool)
    r = cur.Rollouts(obs=jnp.asarray(obs), valid=jnp.asarray(valid), events=jnp.asarray(ev),
                     outcome=jnp.asarray(outcome, jnp.int32), complete_frame=jnp.asarray(complete),
                     progress=jnp.asarray(pf, jnp.float32), contact=jnp.asarray(contact))
    if t_cfg is not None and not t_cfg.contact_phase:
        r = r.replace(progress=None, contact=None,
                      complete_frame=jnp.asarray(np.where(eps.success, complete, -1), jnp.int32))
    if nice_try_ref is not None:
        margin = 0.02 if t_cfg is None else t_cfg.nice_try_margin
        reached = _reached_progress(r.replace(progress=jnp.asarray(pf, jnp.float32),
                                              complete_frame=jnp.asarray(complete)),
                                    cur.CurriculumConfig(persist=1) if ctx is None else _curriculum_config(ctx))
        outcome = np.where(~eps.success & (reached > nice_try_ref + margin), cur.NICE_TRY, outcome)
        r = r.replace(outcome=jnp.asarray(outcome, jnp.int32))
    return r


def _curriculum_config(ctx):
    t = ctx.cfg.timing
    lead = max(1, int(round(t.lead_s / ctx.task.policy_dt)))
    return cur.CurriculumConfig(h_o=ctx.cfg.policy.obs_history, persist=1, lead=lead,
                                margin=t.margin_frames, n_final=max(1, t.completion_frames),
                                z_window=t.completion_frames)


def _fit_config(ctx):
    return cur.FitConfig(steps=ctx.cfg.timing.steps)


def _label_summary(lab: cur.StageLabels, r: cur.Rollouts) -> dict:
    """Label counts of one stage: admittance positives / negatives in succeeding and other rollouts,
    completion positives / negatives."""
    a, am, z, zm = (np.asarray(getattr(lab, k)) for k in ("a", "a_mask", "z", "z_mask"))
    succ = np.asarray(r.outcome) == cur.SUCCESS
    pos, neg = (a & am).sum(1), (~a & am).sum(1)
    return {"a_pos_successful": int(pos[succ].sum()), "a_neg_successful": int(neg[succ].sum()),
            "a_pos_unsuccessful": int(pos[~succ].sum()), "a_neg_unsuccessful": int(neg[~succ].sum()),
            "z_pos": int((z & zm).sum()), "z_neg": int((~z & zm).sum())}


def stage_curriculum(ctx: Context) -> dict:
    """Replay (stage 0) then curriculum stages gated by the frozen predecessors (GIPD Sec. III-A):
    the admittance model M_{k-1} and, with ``timing.z_in_rollouts``, the completion model Z_{k-1}
    (fit on stages 0..k-1), which terminates a rollout once it reports completion. Admittance
    labels mark the contact phase (``timing.contact_phase``, :mod:`curriculum`)."""
    replay = _replay_rollout(ctx, None, "replay")
    replay.save(ctx.path("replay.npz"))
    nice_ref = _nice_try_reference(replay, ctx)
    rollouts = {0: replay}

    def rollout_fn(k, model, z_model=None):
        eps = _replay_rollout(ctx, model, f"curriculum-{k}", z_model)
        eps.save(ctx.path(f"curriculum_{k}.npz"))
        rollouts[k] = eps
        return _as_rollouts(eps, nice_ref, ctx)

    result = cur.run_curriculum(ctx.key_for("curriculum"), _as_rollouts(replay, None, ctx), rollout_fn,
                                ctx.cfg.timing.stages, _curriculum_config(ctx), _fit_config(ctx),
                                with_z=ctx.cfg.timing.z_in_rollouts)
    _save_timing(ctx.path("timing_models.npz"), result.a_models[-1], result.z_model)
    atomic_savez(ctx.path("curriculum_labels.npz"),
                 **{f"{name}_{k}": np.asarray(getattr(lab, name)) for k, lab in enumerate(result.labels)
                    for name in ("hist", "a", "a_mask", "z", "z_mask")})
    summary = {}
    if result.phase is not None:
        summary["contact_phase_progress"] = [float(x) for x in np.asarray(result.phase)]
    summary["nice_try_reference"] = nice_ref
    for k, eps in rollouts.items():
        r = result.batches[k]
        oc = np.asarray(r.outcome)
        summary[f"stage_{k}"] = {"successful": int((oc == cur.SUCCESS).sum()), "nice_try": int((oc == cur.NICE_TRY).sum()),
                                 "failed": int((oc == cur.FAILED).sum()), "reasons": count(eps.failure_reasons()),
                                 "labels": _label_summary(result.labels[k], r)}
    return summary


def _save_timing(path, a_model, z_model):
    flat = {}
    for name, m in (("a", a_model), ("z", z_model)):
        leaves, _ = jax.tree_util.tree_flatten(m)
        for i, x in enumerate(leaves):
            flat[f"{name}_{i}"] = np.asarray(x)
        flat[f"{name}_hidden"] = np.asarray(m.hidden)
    atomic_savez(path, **flat)


def _classifier_shapes(obs_dim: int, h_o: int, hidden: tuple[int, ...]):
    """The abstract :class:`curriculum.TimingClassifier` of these sizes (``jax.eval_shape``: no
    training step is compiled to learn the structure of a saved classifier)."""
    F = h_o * obs_dim

    def like():
        params = cur.TimingMLP(hidden).init(jax.random.PRNGKey(0), jnp.zeros((1, F), jnp.float32))["params"]
        return cur.TimingClassifier(params=params, mean=jnp.zeros((F,)), std=jnp.ones((F,)), hidden=hidden)

    return jax.eval_shape(like)


def load_timing(path, obs_dim: int, h_o: int):
    """The (A, Z) timing classifiers saved by the curriculum stage."""
    z = load_npz(path)
    out = []
    for name in ("a", "z"):
        hidden = tuple(int(h) for h in z[f"{name}_hidden"])
        treedef = jax.tree_util.tree_structure(_classifier_shapes(obs_dim, h_o, hidden))
        out.append(jax.tree_util.tree_unflatten(treedef, [jnp.asarray(z[f"{name}_{i}"]) for i in range(treedef.num_leaves)]))
    return tuple(out)


def stage_timing(ctx: Context) -> dict:
    """Table II: episode-grouped agreement of A and Z with the curriculum labels on held-out episodes
    (classifiers refit on the training episodes only)."""
    with np.load(ctx.path("curriculum_labels.npz")) as z:
        keys = sorted({k.rsplit("_", 1)[1] for k in z.files})
        cat = lambda name: np.concatenate([z[f"{name}_{k}"] for k in keys], 0)
        hist, a, am, zz, zm = (cat(n) for n in ("hist", "a", "a_mask", "z", "z_mask"))
    E = hist.shape[0]
    is_test = emetrics.episode_split(E, 0.3, int(ctx.cfg.seed))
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


# ------------------------------------------------------------------------------------------------
# Methods: training, checkpoint selection, evaluation (every method through the registry)
# ------------------------------------------------------------------------------------------------
def method_impl(name: str):
    """The implementation of registered method ``name`` (a ``cmpjax.harness.method.Method``)."""
    return METHODS.get(name).load_impl()


def load_method(ctx: Context, method: str, restart: int = 0):
    """The saved trained model of ``method``; ``restart`` > 0: the final weights of that further
    training (see :func:`restart_tag`)."""
    return method_impl(method).load(ctx.path(f"policy_{restart_tag(method, restart)}"))


def method_policy(ctx: Context, method: str, B: int, model=None):
    """(policy_fn, policy_state0, executor_fn or None, executor_state0 or None) of a trained method
    for ``B`` worlds; ``model`` (see :func:`load_method`) defaults to the saved one."""
    impl = method_impl(method)
    return impl.policy(ctx, load_method(ctx, method) if model is None else model, B)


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
    n, n_cand = ctx.cfg.select.trials, ctx.cfg.select.candidates
    if n == 0:
        return {"n": 0, "selected_step": None, "candidates": {}}
    model = load_method(ctx, method, restart)
    mgr = checkpoints.Manager(ctx.path(f"ckpt_{restart_tag(method, restart)}"), keep=None)
    steps = mgr.all_steps()[-n_cand:]
    scores, best = {}, None
    for s in steps:
        cand = checkpoint_model(model, mgr, s)
        eps = validate(ctx, method, "nominal", n, cand, label=f"select {method} step {s}")
        scores[s] = int(eps.success.sum())
        if best is None or scores[s] >= scores[best[0]]:
            best = (s, cand)
    mgr.close()
    tag, saved = restart_tag(method, restart), restart == 0 or scores[best[0]] > incumbent
    if saved:
        method_impl(method).save(ctx.path(f"policy_{method}"), best[1])
    ctx.log(f"  [select {tag}] step {best[0]}: {scores[best[0]]}/{n} validation successes"
            + ("" if restart == 0 else f" ({'saved' if saved else 'kept the earlier'}: best before {incumbent})"))
    return {"n": n, "selected_step": int(best[0]), "candidates": {str(s): v for s, v in scores.items()},
            "best": scores[best[0]], "saved": bool(saved)}


def train_and_select(ctx: Context, method: str, step: Callable[..., dict]) -> tuple[dict, dict]:
    """Train ``method`` and choose its policy (:func:`stage_select`), retraining with fresh init and
    minibatch seeds while the best validation success fraction is below ``select.accept``, up to
    ``select.restarts`` trainings in all. ``step(name, fn)`` runs a resumable stage.

    Returns:
      (train, select) results of the first training; with ``select.restarts`` > 1, ``select`` adds
      ``"restarts"``: the select results of every training, and ``"selected_restart"``.
    """
    sel_cfg = ctx.cfg.select

    train = functools.partial(method_impl(method).train, ctx)
    train0 = step(f"train_{method}", lambda: train(0))
    sel = [step(f"select_{method}", lambda: stage_select(ctx, method))]
    n, restarts = sel_cfg.trials, sel_cfg.restarts
    while len(sel) < restarts and (best := max(r["best"] for r in sel)) < sel_cfg.accept * n:
        r = len(sel)
        ctx.log(f"  [select {method}] best {best}/{n} < select.accept={sel_cfg.accept}: training restart {r}")
        step(f"train_{restart_tag(method, r)}", lambda r=r: train(r))
        sel.append(step(f"select_{restart_tag(method, r)}", lambda r=r: stage_select(ctx, method, r, best)))
    if restarts == 1:
        return train0, sel[0]
    chosen = max(i for i, r in enumerate(sel) if r["saved"])
    return train0, {**sel[chosen], "restarts": sel, "selected_restart": chosen}


def validate(ctx: Context, method: str, condition: str, n: int, model=None, label: str | None = None) -> Episodes:
    """A rollout on ``condition``'s validation worlds: the first ``n`` worlds of key
    ``select-<condition>`` with the rollout noise of key ``select <method>`` (the checkpoint
    selection's, :func:`stage_select`, for ``"nominal"``), never the evaluation worlds (key
    ``eval-<condition>``, :func:`evaluate`). ``model`` defaults to the saved policy."""
    physics = ctx.task.sample_physics(ctx.key_for(f"select-{condition}"), n, condition)
    fn, ps0, exec_fn, es0 = method_policy(ctx, method, n, model)
    return ctx.run(condition, physics, fn, ps0, exec_fn, es0, label=label or f"validate {method} {condition}",
                   key_name=f"select {method}")


def evaluate(ctx: Context, method: str, condition: str, n: int, model=None, log_qpos: bool = False) -> Episodes:
    """The evaluation rollout of Tables III-IV: the first ``n`` worlds of ``condition``'s evaluation
    key with ``method`` (``model`` defaults to the saved policy; see :func:`load_method`)."""
    physics = ctx.task.sample_physics(ctx.key_for(f"eval-{condition}"), n, condition)
    fn, ps0, exec_fn, es0 = method_policy(ctx, method, n, model)
    return ctx.run(condition, physics, fn, ps0, exec_fn, es0, label=f"eval {method} {condition}", log_qpos=log_qpos)


def stage_eval(ctx: Context, method: str, condition: str, n: int) -> dict:
    """``n`` fresh worlds of ``condition`` with a fixed, trained method (scene positions logged, for clips)."""
    eps = evaluate(ctx, method, condition, n, log_qpos=True)
    eps.save(ctx.path(f"eval_{method}_{condition}.npz"))
    return hresults.summary(eps.success, eps.failure_reasons())


def stage_clips(ctx: Context, cells) -> dict:
    """GIFs ``clips/<method>_<condition>_<outcome>_<trial>.gif`` of the first successful and the first
    failed trial of each ``(method, condition)`` evaluation, rendered from its logged states (skipped
    with one line without OpenGL)."""
    from cmpjax.sim import render
    reason = render.gl_unavailable()
    if reason:
        ctx.log(f"  [clips] skipped: {reason}")
        return {"skipped": reason}
    os.makedirs(os.path.join(ctx.run_dir, "clips"), exist_ok=True)
    clips = []
    for m, c in cells:
        eps = Episodes.load(ctx.path(f"eval_{m}_{c}.npz"))
        if eps.qpos is None:
            continue
        reasons = eps.failure_reasons()
        for want in (True, False):
            hit = np.nonzero(eps.success == want)[0]
            if hit.size:
                i = int(hit[0])
                rel = f"clips/{m}_{c}_{reasons[i]}_{i}.gif"
                render.write_clip(ctx.backend(c).model, os.path.join(ctx.run_dir, rel), eps.log_dt, eps.qpos[i],
                                  eps.tcp_pos[i], eps.ref_K[i], eps.wrench[i, :, :3])
                clips.append({"clip": rel, "method": m, "condition": c, "trial": i, "outcome": reasons[i]})
    return {"clips": clips}


def write_report(ctx: Context, results: dict) -> str:
    """Tables II-IV (Markdown), metrics JSON and figures; returns the Markdown."""
    info = {"task": ctx.task.name, "backend": ctx.backend_kind, "device": ctx.device, "seed": ctx.cfg.seed,
            "train_seed": ctx.train_seed}
    return render_report(ctx.run_dir, ctx.cfg, info, results,
                         {m: ctx.path(f"eval_{m}_nominal.npz") for m in ctx.cfg.eval.methods})


def check_data_reusable(src_run: str, cfg: GIPDConfig) -> None:
    """Raise ``ValueError`` naming the keys if ``cfg`` differs from ``src_run``'s config in a key
    one of its data stages read (only ``TRAINING_KEYS`` may differ)."""
    saved = hconfig.load_saved(GIPDConfig, os.path.join(src_run, "config.yaml"))
    clash = [k for k in hconfig.differences(saved, cfg)
             if k == "policy.obs_history" or not k.startswith(TRAINING_KEYS)]
    if clash:
        raise ValueError(f"cannot reuse the data stages of {src_run}: its config differs in {clash}, "
                         f"which they depend on (only {', '.join(TRAINING_KEYS)}* may differ)")


def reuse_data_stages(src_run: str, run_dir: str, cfg: GIPDConfig, log: Callable[[str], None] = print) -> None:
    """Start ``run_dir`` from the finished data stages of ``src_run`` (same task, seed, demos,
    labels, curriculum and timing settings), so that retraining with another ``train_seed`` or
    policy setting sees the same data and is evaluated on the same worlds.

    Raises:
      ValueError: see :func:`check_data_reusable`, or ``src_run`` has not finished its data stages.
    """
    check_data_reusable(src_run, cfg)
    hstages.copy_stages(src_run, run_dir, DATA_STAGES, DATA_FILES)
    log(f"[gipd] reusing stages {', '.join(DATA_STAGES)} of {src_run}")


def stage_plan(cfg: GIPDConfig) -> list[str]:
    """The names of the stages a run of ``cfg`` asks for, in order (restarts come on top)."""
    methods = list(cfg.eval.methods)
    return [*DATA_STAGES, *(s for m in methods for s in (f"train_{m}", f"select_{m}")),
            *(f"eval_{m}_{c}" for c in ("nominal", "challenging") for m in methods), *(["clips"] if cfg.eval.clips else [])]


def run_pipeline(cfg: GIPDConfig, run_dir: str, stages: hstages.StageRunner, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) every stage; returns the results dict also written to ``metrics.json``."""
    ctx = Context(cfg, run_dir, log)
    log(f"[gipd] task {cfg.task}: backend {ctx.backend_kind} on {ctx.device}; {cfg.demos.n} demos")
    step = stages.run
    results: dict = {}
    results["demos"] = step("demos", lambda: stage_demos(ctx), ["data/demos.npz"])
    results["labels"] = step("labels", lambda: stage_labels(ctx), ["data/labels.npz"])
    results["curriculum"] = step("curriculum", lambda: stage_curriculum(ctx),
                                 ["data/replay.npz", "data/timing_models.npz", "data/curriculum_labels.npz"])
    results["timing"] = step("timing", lambda: stage_timing(ctx))
    methods = list(cfg.eval.methods)
    results["train"], results["select"] = {}, {}
    for m in methods:
        results["train"][m], results["select"][m] = train_and_select(ctx, m, step)
    results["eval"] = {"nominal": {}, "challenging": {}}
    for cond, n in (("nominal", cfg.eval.nominal_trials), ("challenging", cfg.eval.challenging_trials)):
        c = cond if cond == "nominal" else ctx.challenging
        for m in methods:
            results["eval"][cond][m] = step(f"eval_{m}_{cond}", lambda m=m, c=c, n=n: stage_eval(ctx, m, c, n),
                                            [f"data/eval_{m}_{c}.npz"])
    if cfg.eval.clips:
        cells = [(m, c) for c in ("nominal", ctx.challenging) for m in methods]
        results["clips"] = step("clips", lambda: stage_clips(ctx, cells))
    md = write_report(ctx, results)
    log(md)
    return results
