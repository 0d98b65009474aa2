"""The uMPC-ART assembly experiment (uMPC-ART Algorithm 1 and Sec. 4), as resumable stages.

Algorithm 1 runs once per task family that ``eval.parts`` needs, on that family's training part T
(``train_parts``: the large cylinder peg, the 3-prong plug, the wheel bearing), its outputs under
``data/<T>/``; every part is then evaluated with its family's skill (Sec. 4: "the operator selects
the task class in advance").

    demo_<T>        the scripted expert on T, nominal, aimed at the true fixture: the kinesthetic
                    stand-in, logged at the control rate
    skill_<T>       alignment and insertion wDMPs fitted to the segmented demonstration (eqs. 1-9)
    assist_<T>      assistive reproductions (oracle goal): alignment checks on the true hole
                    (aligned streams), checks where a run aimed 2-3 mm off it lands, without
                    exploring (jammed streams; each stream labelled by where the peg really was),
                    both at K_max and K_min in turn, and insertions (the GMM's data), in one batch
    classifier_<T>  the grid search of Sec. 4 (features and vigilances) on the assist streams:
                    DDVFA trained on half the aligned streams, scored on the other half and the jammed
    uncertainty_<T> GMM (K by BIC) on the nominal reproductions' ``z = [e_x, edot_x, lambda_m]`` and
                    its chi-square-shell calibration (eqs. 19-22); the covariance floor chosen on
                    closed-loop validation worlds
    eval_<part>     every method x ``eval.trials`` worlds of ``eval.condition`` on one part, ONE batch,
                    the same worlds for every method (paired): success and failure reason, completion
                    time, retrievals, contact forces (Tables 1-3, Figs. 7-8)

Seeds: the demonstration, the assist worlds and each part's evaluation worlds are disjoint draws
(named keys of ``seed``; each family's training draws the same keys, on its own scene); nothing is
chosen on the evaluation worlds.
"""
from __future__ import annotations

import copy
import os
import time
import zlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.control import ampc, exploration, ilqr
from cmpjax.harness import results as hresults
from cmpjax.harness import stages as hstages
from cmpjax.io.runs import atomic_savez, load_npz
from cmpjax.learn import art, gmm as gmm_lib, spectral, uncertainty
from cmpjax.methods import METHODS
from cmpjax.methods.umpc_art import closed_loop as cl
from cmpjax.methods.umpc_art import learning
from cmpjax.methods.umpc_art import policy as pol
from cmpjax.methods.umpc_art.config import UMPCARTConfig
from cmpjax.primitives import cartesian_dmp as cdmp
from cmpjax.primitives import dmp
from cmpjax.sim import backends, experts, robots, rollout
from cmpjax.sim.tasks import assembly, assembly_parts, get_task

N_D = (0.0, 0.0, -1.0)        # the assembly axis: into the hole (world -z)
ASSIST_KINDS = ("aligned", "jammed", "insertion")


class Context:
    """Static objects of one run: config, backends per part, the learned skills. ``path`` names the
    training artefacts of ``train_part`` (``data/<train_part>/``; :meth:`trained_on` gives the
    view of another training part, sharing the backends)."""

    def __init__(self, cfg: UMPCARTConfig, run_dir: str, log: Callable[[str], None] = print):
        if not isinstance(cfg, UMPCARTConfig):
            raise TypeError(f"Context needs a UMPCARTConfig (cmpjax.harness.config.parse), got {type(cfg).__name__}")
        self.cfg, self.run_dir, self.log = cfg, run_dir, log
        self.data_dir = os.path.join(run_dir, "data")
        self.train_part = cfg.trainers[0]
        os.makedirs(os.path.join(self.data_dir, self.train_part), exist_ok=True)
        self.key = jax.random.PRNGKey(cfg.seed)
        self.backend_kind = backends.resolve_kind(cfg.backend)
        self.device = jax.devices()[0].device_kind
        self.dmp_config = cdmp.CartesianDMPConfig(dmp.DMPConfig(n_basis=cfg.demo.n_basis))
        self._backends: dict = {}

    def trained_on(self, train_part: str) -> "Context":
        """This context for the training part ``train_part`` (its artefacts under ``data/<train_part>/``)."""
        view = copy.copy(self)
        view.train_part = train_part
        os.makedirs(os.path.join(self.data_dir, train_part), exist_ok=True)
        return view

    def path(self, name: str) -> str:
        """A training artefact of ``train_part``."""
        return os.path.join(self.data_dir, self.train_part, name)

    def eval_path(self, part: str) -> str:
        return os.path.join(self.data_dir, f"eval_{part}.npz")

    def key_for(self, name: str) -> jax.Array:
        return jax.random.fold_in(self.key, zlib.crc32(name.encode()) % (2 ** 31))

    def backend(self, part: str, condition: str):
        if (part, condition) not in self._backends:
            kw = {"n_threads": self.cfg.n_threads} if self.backend_kind == "mujoco" else {}
            self._backends[part, condition] = backends.make_backend(self.backend_kind, get_task(part), condition, **kw)
        return self._backends[part, condition]

    # ---- the skill --------------------------------------------------------------------------
    def stages(self):
        """``(align, insert, insert_offset, demo_goal)`` from the demonstration (a deterministic fit)."""
        d = load_npz(self.path("demo.npz"))
        align, insert, off = learning.fit_stages(self.dmp_config, d["pos"], d["quat"], -d["wrench"], float(d["dt"]),
                                                 int(d["boundary"]), int(d["end"]))
        return align, insert, off, jnp.asarray(d["goal"], jnp.float32)

    def skill(self, part: str, trained: bool = True) -> cl.Skill:
        """The closed loop's shared parameters on ``part``: the wDMPs of its family's training part,
        the MPC on the part's own arm model, and that training's classifier and GMM (placeholders if
        not ``trained``)."""
        if self.cfg.trainer_of(part) != self.train_part:
            return self.trained_on(self.cfg.trainer_of(part)).skill(part, trained)
        cfg, task = self.cfg, get_task(part)
        align, insert, off, goal = self.stages()
        p = cfg.policy
        policy = pol.Params(dmp_config=self.dmp_config, align=align, insert=insert, p_goal=goal,
                            n_d=jnp.asarray(N_D, jnp.float32), dt=task.control_dt, insert_offset=off,
                            explore=exploration.ExplorationParams(amplitude=jnp.asarray(p.explore_amplitude),
                                                                  frequency=jnp.asarray(p.explore_frequency),
                                                                  delta=p.explore_delta),
                            detect=exploration.AlignmentCheckParams(f_max=p.detect_f_max),
                            explore_duration=p.explore_s, detect_duration=p.detect_s, n_confirm=p.n_confirm,
                            retreat_distance=p.retreat_m, retreat_duration=p.retreat_s,
                            explore_press=p.explore_press_n)
        m, n = cfg.mpc, 7
        mpc = ampc.Params(model=cl.arm_model(task.model("nominal")), dt=m.dt, w_q=jnp.full(n, m.w_q),
                          w_qd=jnp.full(n, m.w_qd), w_u=jnp.full(n, m.w_u), q_min=jnp.asarray(robots.FR3_Q_MIN),
                          q_max=jnp.asarray(robots.FR3_Q_MAX), qd_max=jnp.asarray(robots.FR3_QD_MAX),
                          tau_max=jnp.asarray(robots.FR3_TAU_MAX), solver=ilqr.ILQRParams(max_iter=m.iterations),
                          w_task=jnp.asarray([m.w_task_lin] * 3 + [m.w_task_ang] * 3))
        c = cfg.compliance
        comp = ampc.ComplianceParams(alpha_k=c.alpha_k, c_k=c.c_k, f_r_min=c.f_retract[0], f_r_max=c.f_retract[1])
        if trained:
            clf, unc = load_classifier(self.path("classifier.npz")), load_uncertainty(self.path("uncertainty.npz"))
        else:
            clf, unc = learning.placeholder_models(spectral.SpectralParams(window=32, hop=16, pool=4))
        return cl.Skill(policy=policy, demo_goal=goal, mpc=mpc, compliance=comp, classifier=clf, uncertainty=unc,
                        error_scale=c.mpvic_error_m, reach=m.reach, uncertainty_tau=c.uncertainty_tau,
                        lateral_compliance=m.lateral_compliance,
                        horizon=m.horizon, mpc_every=m.every)

    def run(self, label: str, part: str, condition: str, physics, knobs: cl.Knobs, skill: cl.Skill,
            duration_s: float, log_every: int):
        """One closed-loop batch; returns ``(RolloutResult, wall_s)`` and logs its throughput."""
        task = get_task(part)
        B = physics.qpos0.shape[0]
        steps = max(1, int(round(duration_s / task.policy_dt)))
        t0 = time.time()
        with hstages.Progress(steps, f"{label}: policy steps", self.log) as bar:
            res = cl.run(self.backend(part, condition), task, physics, skill, knobs, physics.qpos0[:, :7],
                         key=self.key_for(label), duration_s=duration_s, log_every=log_every,
                         progress=lambda done, total: bar.update(1))
        wall = time.time() - t0
        self.log(f"  [{label}] {B} worlds x {duration_s:.1f} s on {part} ({condition}) in {wall:.0f} s "
                 f"({B / wall:.2f} trials/s)")
        return res, wall


def stack_knobs(knobs: list[cl.Knobs]) -> cl.Knobs:
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *knobs)


def tile_physics(physics, reps: int):
    """``physics`` (leading ``(B,)``) repeated ``reps`` times along the batch: ``(reps B,)``."""
    return jax.tree_util.tree_map(lambda a: jnp.tile(a, (reps,) + (1,) * (jnp.ndim(a) - 1)), physics)


def hole_top(task, physics) -> np.ndarray:
    """``(B, 3)`` each world's true mating-face centre (the ``fixture`` body's position)."""
    return np.asarray(physics.model["body_pos"])[:, task.model("nominal").body("fixture").id, :]


def with_goal(physics, goal):
    """``physics`` with the known goal ``extra["goal"]`` replaced by ``goal (B, 3)``."""
    return physics.replace(extra={**physics.extra, "goal": jnp.asarray(goal, jnp.float32)})


# ------------------------------------------------------------------------------------------------
# Saved models
# ------------------------------------------------------------------------------------------------
def save_classifier(path: str, c: cl.Classifier) -> None:
    a, m = c.art, c.memory
    atomic_savez(path, window=c.spectral.window, hop=c.spectral.hop, pool=c.spectral.pool, lo=c.scaler.lo,
                 hi=c.scaler.hi, rho_lb=a.rho_lb, rho_ub=a.rho_ub, alpha=a.alpha, beta=a.beta, gamma=a.gamma,
                 gamma_ref=a.gamma_ref, max_nodes=a.max_nodes, max_cats=a.max_cats, linkage=a.linkage, W=m.W,
                 cat_mask=m.cat_mask, counts=m.counts, n_cats=m.n_cats, n_nodes=m.n_nodes, overflow=m.overflow,
                 median_width=c.median_width)


def load_classifier(path: str) -> cl.Classifier:
    d = load_npz(path)
    sp = spectral.SpectralParams(window=int(d["window"]), hop=int(d["hop"]), pool=int(d["pool"]))
    ap = art.DDVFAParams(rho_lb=float(d["rho_lb"]), rho_ub=float(d["rho_ub"]), alpha=float(d["alpha"]),
                         beta=float(d["beta"]), gamma=float(d["gamma"]), gamma_ref=float(d["gamma_ref"]),
                         dim=sp.n_features, max_nodes=int(d["max_nodes"]), max_cats=int(d["max_cats"]),
                         linkage=str(d["linkage"]))
    mem = art.DDVFAState(**{k: jnp.asarray(d[k]) for k in ("W", "cat_mask", "counts", "n_cats", "n_nodes", "overflow")})
    return cl.Classifier(spectral=sp, scaler=spectral.MinMax(lo=jnp.asarray(d["lo"]), hi=jnp.asarray(d["hi"])),
                         art=ap, memory=mem, median_width=int(d["median_width"]))


def save_uncertainty(path: str, u: cl.Uncertainty) -> None:
    atomic_savez(path, weights=u.gmm.weights, means=u.gmm.means, covs=u.gmm.covs, center=u.calib.center,
                 slope=u.calib.slope, loc=u.loc, scale=u.scale)


def load_uncertainty(path: str) -> cl.Uncertainty:
    d = {k: jnp.asarray(v, jnp.float32) for k, v in load_npz(path).items()}
    return cl.Uncertainty(gmm=gmm_lib.GMM(weights=d["weights"], means=d["means"], covs=d["covs"]),
                          calib=uncertainty.Calibration(center=d["center"], slope=d["slope"]),
                          loc=d["loc"], scale=d["scale"])


# ------------------------------------------------------------------------------------------------
# Stages
# ------------------------------------------------------------------------------------------------
def stage_demo(ctx: Context) -> dict:
    """The scripted expert on the training part (nominal, aimed at the true fixture), segmented."""
    task = get_task(ctx.train_part)
    phys = task.sample_physics(ctx.key_for("demo"), 1, "nominal")
    res = experts.run(task, "nominal", phys, experts.get_expert(task), backend=ctx.backend(task.name, "nominal"),
                      duration_s=ctx.cfg.demo.duration_s)
    lg = res.log
    pos, quat, wrench = (np.asarray(a[0]) for a in (lg.tcp_pos, lg.tcp_quat, lg.wrench))
    top = hole_top(task, phys)[0]
    b, e = learning.segment_demo(pos, float(top[2]), dt=task.control_dt)
    ok = bool(np.asarray(res.success)[0])
    atomic_savez(ctx.path("demo.npz"), pos=pos, quat=quat, wrench=wrench, boundary=b, end=e, goal=top,
                 dt=task.control_dt, success=ok)
    if not ok:
        ctx.log("  [demo] warning: the scripted demonstration did not succeed")
    return {"success": ok, "align_s": b * task.control_dt, "insert_s": (e - b) * task.control_dt,
            "peak_applied_force_n": float(np.abs(wrench[:e + 1, :3]).max())}


def stage_skill(ctx: Context) -> dict:
    """The stage wDMPs reproduced from the demonstration's start: their RMSE against it."""
    from cmpjax.primitives import wrench_dmp
    d = load_npz(ctx.path("demo.npz"))
    align, insert, off, _ = ctx.stages()
    b, e, dt = int(d["boundary"]), int(d["end"]), float(d["dt"])
    p, q, w = wrench_dmp.rollout_stages(ctx.dmp_config, [align, insert], d["pos"][0], d["quat"][0], -d["wrench"][0],
                                        [b, e - b], dt)
    p, w = np.asarray(p), np.asarray(w)
    atomic_savez(ctx.path("skill.npz"), pos=p, wrench=w, demo_pos=d["pos"][:e + 1], demo_wrench=-d["wrench"][:e + 1], dt=dt)
    return {"reproduction_rmse_mm": 1e3 * float(np.sqrt(np.mean(np.sum((p - d["pos"][:e + 1]) ** 2, -1)))),
            "wrench_rmse_n": float(np.sqrt(np.mean(np.sum((w - (-d["wrench"][:e + 1]))[:, :3] ** 2, -1)))),
            "insert_offset_mm": (1e3 * np.asarray(off)).round(2).tolist()}


def assist_knobs(cfg: UMPCARTConfig, label: int, explore: bool = True, soft: bool = False) -> cl.Knobs:
    """An assistive run: uMPC-ART as it behaves when certain (``S = 0``: stiffness ``K_max``; with
    ``soft``, as when uncertain: ``K_min``), no retraction (the GMM does not exist yet),
    exploration (unless not ``explore``: the check then runs where the alignment wDMP ended) and
    an alignment check fed the constant ``label`` (-1: the whole check runs; 0: it confirms as
    soon as it can), no retrieval."""
    c = cfg.compliance
    i = 0 if soft else 1
    return cl.make_knobs(mpc=True, law=cl.LAW_UNCERTAINTY, k_lin=(c.k_lin[i],) * 2, k_ang=(c.k_ang[i],) * 2,
                         retract=False, explore_s=cfg.policy.explore_s if explore else 0.0, check_alignment=True,
                         max_retries=0, label=label)


def stage_assist(ctx: Context) -> dict:
    """Aligned, jammed and insertion runs on the training part in one batch (module docstring)."""
    cfg, part = ctx.cfg, ctx.train_part
    task, n = get_task(part), cfg.assist.worlds
    phys = task.sample_physics(ctx.key_for("assist"), 3 * n, "nominal")
    top = hole_top(task, phys)
    k1, k2 = jax.random.split(ctx.key_for("assist_jam"))
    dist = np.asarray(jax.random.uniform(k1, (n,), minval=cfg.assist.jam_offset[0], maxval=cfg.assist.jam_offset[1]))
    ang = np.asarray(jax.random.uniform(k2, (n,), minval=-np.pi, maxval=np.pi))
    goal = top.copy()
    goal[n:2 * n, :2] += dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    # the checks alternate K_max and K_min: the check runs at either, as S decides in evaluation
    checks = [assist_knobs(cfg, -1, explore=e, soft=bool(i % 2)) for e in (True, False) for i in range(n)]
    knobs = stack_knobs(checks + [assist_knobs(cfg, 0)] * n)
    res, wall = ctx.run("assist", part, "nominal", with_goal(phys, goal), knobs, ctx.skill(part, trained=False),
                        cfg.assist.duration_s, log_every=1)
    lg = res.log
    z = np.asarray(cl.uncertainty_features(lg.tcp_pos, lg.tcp_quat, lg.tcp_vel, lg.ref.ref.pos, lg.ref.ref.quat,
                                           lg.wrench), np.float32)
    ok, names = task.trial_outcomes(res)
    stage = np.asarray(lg.aux["stage"], np.int8)
    in_hole = entered_during_check(np.asarray(lg.body_pos)[:, :, 0, 2], top[:, 2], stage)
    atomic_savez(ctx.path("assist.npz"), wrench=np.asarray(lg.wrench, np.float32), stage=stage, z=z,
                 kind=np.repeat(ASSIST_KINDS, n), in_hole=in_hole, success=ok, outcome=np.array(names),
                 dt=task.control_dt)
    detect = lambda s: float(np.mean([(st == pol.Stage.DETECT).sum() * task.control_dt for st in stage[s]]))  # noqa: E731
    return {"worlds": 3 * n, "wall_s": wall, "detect_s": {"aligned": detect(slice(0, n)), "jammed": detect(slice(n, 2 * n))},
            "in_hole_at_check": {"aligned": int(in_hole[:n].sum()), "jammed": int(in_hole[n:2 * n].sum()), "of": n},
            "insertions": hresults.summary(ok[2 * n:], names[2 * n:])}


def entered_during_check(part_z, top_z, stage) -> np.ndarray:
    """``(B,)`` the oracle's label of each world's alignment-check stream: whether the part's tip
    went into its mate during the check, at least the fixture's chamfer plus the part's tip chamfer
    below the mating face (deeper than a part resting on the surface or the chamfer can reach) in a
    tenth of its ticks. ``part_z (B, T)`` the part body's height [m] (tracked; its tip is
    ``assembly.TIP_Z`` below it, the tilt's share negligible), ``top_z (B,)``, ``stage (B, T)``.
    An aimed-off run that slid in is aligned, not jammed; a world that never checked is not."""
    depth = top_z[:, None] - (part_z - assembly.TIP_Z)
    det = stage == pol.Stage.DETECT
    return np.array([bool(d.any()) and float(np.percentile(x[d], 90)) >= assembly_parts.CHAMFER + assembly_parts.PEG_CHAMFER
                     for x, d in zip(depth, det)])


def stage_classifier(ctx: Context) -> dict:
    """Grid search (Sec. 4): train on the first half of the aligned streams, score on the rest
    and on the jammed ones; a stream's label is where the peg was during the check
    (:func:`entered_during_check`), not where its run was aimed."""
    c = ctx.cfg.classifier
    d = load_npz(ctx.path("assist.npz"))
    streams = learning.detect_streams(d["wrench"], d["stage"], int(pol.Stage.DETECT))
    check = d["kind"] != "insertion"          # the runs whose whole alignment check was recorded
    aligned = [s for s, chk, h in zip(streams, check, d["in_hole"]) if chk and h]
    jammed = [s for s, chk, h in zip(streams, check, d["in_hole"]) if chk and not h]
    half = max(1, len(aligned) // 2)
    best, rows = learning.grid_search(aligned[:half], aligned[half:], jammed, windows=c.windows, overlaps=c.overlaps,
                                      pools=c.pools, rho_lb=c.rho_lb, rho_ub=c.rho_ub, median_width=c.median_width,
                                      art_params=art.DDVFAParams(max_nodes=c.max_nodes, max_cats=c.max_cats))
    save_classifier(ctx.path("classifier.npz"), best)
    return {"chosen": rows[0], "grid_points": len(rows), "top": rows[:5],
            "train_streams": half, "val_aligned": len(aligned) - half, "val_jammed": len(jammed)}


def stage_uncertainty(ctx: Context) -> dict:
    """GMM and calibration on the insertion runs (every tick: the nominal reproduction, so that
    every stage of a nominal run is in distribution, not only the insertion's). Its covariance
    floor is chosen on ``gmm.validation_worlds`` fresh worlds (their own key, never the evaluation
    worlds) run through uMPC-ART r+'s loop with each candidate model: the fraction of their
    alignment ticks it scores certain, against the fraction of the jammed runs' contact it scores
    uncertain (:func:`learning.select_uncertainty`)."""
    cfg = ctx.cfg
    d = load_npz(ctx.path("assist.npz"))
    ins = d["kind"] == "insertion"
    z = d["z"]
    jam = ((d["kind"] != "insertion") & ~d["in_hole"])[:, None] & np.isin(d["stage"], [pol.Stage.EXPLORE, pol.Stage.DETECT])
    part, V = ctx.train_part, cfg.gmm.validation_worlds
    task = get_task(part)
    phys = task.sample_physics(ctx.key_for("gmm_validation"), V, cfg.eval.condition)
    knobs = stack_knobs([METHODS.get("umpc_art_r").load_impl().knobs(cfg)] * V)
    align_s = float(load_npz(ctx.path("demo.npz"))["boundary"]) * task.control_dt
    skill = ctx.skill(part, trained=False).replace(classifier=load_classifier(ctx.path("classifier.npz")))

    def validate(u):
        res, _ = ctx.run("gmm_validation", part, cfg.eval.condition, phys, knobs, skill.replace(uncertainty=u),
                         align_s, rollout.log_every_for(task, cfg.log_hz))
        S, stage = np.asarray(res.log.aux["S"]), np.asarray(res.log.aux["stage"])
        return float(np.mean(S[stage == pol.Stage.ALIGN] < 0.5))

    u, rows = learning.select_uncertainty(ctx.key_for("gmm"), z[ins].reshape(-1, z.shape[-1]), z[jam], cfg.gmm.regs,
                                          validate, ks=cfg.gmm.ks, eps=cfg.gmm.eps)
    save_uncertainty(ctx.path("uncertainty.npz"), u)
    sc = jax.jit(jax.vmap(lambda v: cl.score(u, v)))
    insert = d["stage"][ins] == pol.Stage.INSERT
    return {**rows[0], "samples": int(ins.sum() * z.shape[1]), "regs": rows,
            "S_insertion": float(np.median(np.asarray(sc(jnp.asarray(z[ins][insert]))))),
            "S_jammed": float(np.median(np.asarray(sc(jnp.asarray(z[jam]))))) if jam.any() else None}


def completion_time(tcp_z, top_z, log_dt: float, depth: float) -> np.ndarray:
    """Per trial the first logged time [s] the TCP is ``depth`` below its hole's top (NaN if never):
    ``tcp_z (B, T)``, ``top_z (B,)``."""
    deep = (top_z[:, None] - tcp_z) >= depth
    first = np.argmax(deep, axis=1).astype(float) * log_dt
    return np.where(deep.any(1), first, np.nan)


def stage_eval(ctx: Context, part: str) -> dict:
    """Every method x ``eval.trials`` worlds on ``part``, one batch, with the skill of its family
    (module docstring)."""
    cfg = ctx.cfg
    task, P, methods = get_task(part), cfg.eval.trials, list(cfg.eval.methods)
    cond = cfg.eval.condition
    phys0 = task.sample_physics(ctx.key_for(f"eval_{part}"), P, cond)
    phys = tile_physics(phys0, len(methods))
    knobs = stack_knobs([METHODS.get(m).load_impl().knobs(cfg) for m in methods for _ in range(P)])
    every = rollout.log_every_for(task, cfg.log_hz)
    res, wall = ctx.run(f"eval_{part}", part, cond, phys, knobs, ctx.skill(part), cfg.eval.episode_s, every)
    ok, names = task.trial_outcomes(res)
    lg = res.log
    log_dt = every * task.control_dt
    top = hole_top(task, phys)
    tcp = np.asarray(lg.tcp_pos)
    t_done = completion_time(tcp[..., 2], top[:, 2], log_dt, assembly.INSERT_DEPTH)
    force = np.asarray(lg.contact_force)[..., 0]
    peak = np.asarray(res.event_state.peak_n)
    attempts = np.asarray(lg.aux["attempt"]).max(1)
    assembled = top - np.array([0.0, 0.0, assembly.INSERT_DEPTH])
    goal_dist = np.linalg.norm(tcp - assembled[:, None], axis=-1)
    method = np.repeat(methods, P)
    atomic_savez(ctx.eval_path(part), method=method, trial=np.tile(np.arange(P), len(methods)), success=ok,
                 outcome=np.array(names), completion_s=t_done, peak=peak, retrievals=attempts, force=force.astype(np.float32),
                 goal_dist=goal_dist.astype(np.float32), stage=np.asarray(lg.aux["stage"], np.int8),
                 S=np.asarray(lg.aux["S"], np.float32), K_z=np.asarray(lg.aux["K_z"], np.float32), log_dt=log_dt)
    out: dict = {"trials_per_s": len(method) / wall, "wall_s": wall, "cells": {}}
    for i, m in enumerate(methods):
        s = slice(i * P, (i + 1) * P)
        cell = hresults.summary(ok[s], names[s])
        in_contact = np.where(force[s] > 0.5, force[s], np.nan)
        cell.update(completion_s=hresults.mean_ci(t_done[s][ok[s]]), peak_force_n=hresults.mean_ci(peak[s]),
                    contact_force_n=hresults.mean_ci(np.nanmean(in_contact, axis=1)),
                    retrievals=float(attempts[s].mean()))
        out["cells"][m] = cell
    return out


# ------------------------------------------------------------------------------------------------
# The run
# ------------------------------------------------------------------------------------------------
TRAINING_STAGES = (("demo", stage_demo, "demo.npz"), ("skill", stage_skill, "skill.npz"),
                   ("assist", stage_assist, "assist.npz"), ("classifier", stage_classifier, "classifier.npz"),
                   ("uncertainty", stage_uncertainty, "uncertainty.npz"))


def stage_plan(cfg: UMPCARTConfig) -> list[str]:
    return [*(f"{name}_{t}" for t in cfg.trainers for name, _, _ in TRAINING_STAGES),
            *(f"eval_{p}" for p in cfg.eval.parts)]


def run_pipeline(cfg: UMPCARTConfig, run_dir: str, stages: hstages.StageRunner, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) every stage; returns the results dict also written to ``metrics.json``."""
    from cmpjax.methods.umpc_art.report import render_report
    ctx = Context(cfg, run_dir, log)
    log(f"[umpc_art] trained on {', '.join(cfg.trainers)}; backend {ctx.backend_kind} on {ctx.device}; "
        f"{len(cfg.eval.methods)} methods x {cfg.eval.trials} trials on {', '.join(cfg.eval.parts)} ({cfg.eval.condition})")
    step = stages.run
    results: dict = {"training": {}}
    for t in cfg.trainers:
        tctx = ctx.trained_on(t)
        results["training"][t] = {name: step(f"{name}_{t}", lambda fn=fn: fn(tctx), [f"data/{t}/{out}"])
                                  for name, fn, out in TRAINING_STAGES}
    results["eval"] = {p: step(f"eval_{p}", lambda p=p: stage_eval(ctx, p), [f"data/eval_{p}.npz"])
                       for p in cfg.eval.parts}
    info = {"train_parts": list(cfg.trainers), "backend": ctx.backend_kind, "device": ctx.device, "seed": cfg.seed}
    md = render_report(run_dir, cfg, info, results)
    log(md)
    return results
