"""The energy-tank bearing-ring experiment (Energy tanks Sec. V-B, Figs. 4-6), as resumable stages.

    demos        ``skill.demos`` kinesthetic stand-ins (``sim.experts.RingExpert``) in the world they
                 were given in (``nominal``: no obstacle, the station where it was)
    skill        GMM -> GMR -> KMP over time and ``xi`` (``tank_kmp.skill``)
    threshold    the force-threshold baseline's per-DoF ``F_th``, tuned on validation operators and
                 worlds (another seed), from the uncorrected skill's sensed wrench
    eval_<m>     the ``changed`` world (the obstacle added, the station moved 3-5 cm): every
                 evaluation operator corrects method ``m``'s execution (one batched rollout; the
                 same operators and worlds for every method), then the corrected skill runs again
                 without anyone (the replay: what the correction taught the skill)

Scores per trial: task success (ring on the moved peg, released, obstacle never touched) of the
corrected run and of the replay; detection of each push on its DoF (z: over the obstacle, x: to
the station) and its latency; false detections (a detection beginning far from every intended
tick: ``eval.detection``) during task contact (the grasp, the insertion: ticks within 0.3 s of the
gripper closing or opening, or with the ring touching the peg) and anywhere; the largest change of the DoFs nobody corrected (y and the rotations) between the
learned and the corrected skill; whether the z stiffness was back to 90% of K_P when the gripper
closed (the paper's Fig. 6: a fixed small P_d leaves the robot compliant and the pick fails) and
how long after the person let go of the obstacle push it came back.
"""
from __future__ import annotations

import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.control import energy_tank, impedance
from cmpjax.eval import detection
from cmpjax.harness import results as hresults
from cmpjax.harness import stages as hstages
from cmpjax.io.runs import atomic_savez, load_npz
from cmpjax.methods import METHODS
from cmpjax.methods.tank_kmp import execution as ex
from cmpjax.methods.tank_kmp import skill as sk
from cmpjax.methods.tank_kmp.config import TankRingConfig
from cmpjax.sim import backends, experts, operator, rollout, sensing
from cmpjax.sim.tasks import bearing_ring as br

REGAINED = 0.9          # stiffness counted as regained at this fraction of K_P
CONTACT_WINDOW_S = 0.3  # task contact: this close to the gripper closing or opening
UNCORRECTED = (1, 3, 4, 5)   # y, rx, ry, rz: no operator pushes along them


def stage_plan(cfg: TankRingConfig) -> list[str]:
    return ["demos", "skill", "threshold"] + [f"eval_{m}" for m in cfg.eval.methods]


class Context:
    """The run's config, folder, scene and one backend per condition."""

    def __init__(self, cfg: TankRingConfig, run_dir: str, log: Callable[[str], None] = print):
        if not isinstance(cfg, TankRingConfig):
            raise TypeError(f"Context needs a TankRingConfig, got {type(cfg).__name__}")
        self.cfg, self.run_dir, self.log = cfg, run_dir, log
        self.task = br.BearingRing()
        os.makedirs(os.path.join(run_dir, "data"), exist_ok=True)
        self._backends = {}

    def backend(self, condition: str):
        if condition not in self._backends:
            kind = backends.resolve_kind(self.cfg.backend)
            kw = {"n_threads": self.cfg.n_threads, "parallel": self.cfg.parallel} if kind == "mujoco" else {}
            self._backends[condition] = backends.make_backend(kind, self.task, condition, **kw)
        return self._backends[condition]

    @property
    def log_every(self) -> int:
        return rollout.log_every_for(self.task, self.cfg.log_hz)

    def data(self, name: str) -> str:
        return os.path.join(self.run_dir, "data", name)

    def skill(self) -> sk.Skill:
        d = load_npz(self.data("skill.npz"))
        return sk.Skill(**{k: jnp.asarray(d[k]) for k in ("s", "mu", "var", "kmp_var", "quat0", "duration", "grip")})


def _run(ctx: Context, condition: str, physics, executor, es0, guides, label: str):
    task = ctx.task
    steps = rollout.policy_steps(task)
    dt = task.control_dt
    with hstages.Progress(steps, label, ctx.log) as bar:
        return rollout.rollout(ctx.backend(condition), task, physics, lambda ps, o, k: (ps, ()), executor,
                               key=jax.random.PRNGKey(ctx.cfg.seed),
                               impedance_params=impedance.impedance_params(task.robot_info, control_dt=dt),
                               sensing_params=sensing.sensing_params(dt=dt, cutoff_hz=ctx.cfg.eval.observer_hz),
                               executor_state0=es0, states_batched=True, event_state0=task.event_state(physics, guides),
                               log_every=ctx.log_every, progress=lambda done, total: bar.update(1))


def stage_demos(ctx: Context) -> dict:
    """Record the demonstrations: TCP pose and gripper state at ``log_hz``."""
    cfg, task = ctx.cfg, ctx.task
    n = cfg.skill.demos
    ex_ = experts.RingExpert(task)
    phys = task.with_grip(task.sample_physics(jax.random.PRNGKey(cfg.seed), n, "nominal"), ex_.T_CLOSE, ex_.T_OPEN)
    st = ex_.init_state(*ex_.demo_keyframes(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 7), n))
    res = _run(ctx, "nominal", phys, lambda es, plan, obs, w, tp, k: ex_.step(es, obs, w), st, None, "demos: policy steps")
    ok, names = task.trial_outcomes(res)
    if not ok.all():
        raise RuntimeError(f"a demonstration failed ({names}): the scene or the expert is broken")
    t = np.asarray(res.log.time)
    grip = ((t >= ex_.T_CLOSE) & (t < ex_.T_OPEN)).astype(np.float32)
    xi = sk.demo_xi(res.log.tcp_pos, res.log.tcp_quat, np.asarray(br.Q_DOWN, np.float32), grip)
    atomic_savez(ctx.data("demos.npz"), t=t, xi=xi)
    return {"demos": n, "succeeded": int(ok.sum())}


def stage_skill(ctx: Context) -> dict:
    """Fit the skill (GMM, GMR, KMP) to the demonstrations."""
    cfg = ctx.cfg
    d = load_npz(ctx.data("demos.npz"))
    from cmpjax.methods.tank_kmp.methods import kmp_params
    s = sk.fit_skill(jax.random.PRNGKey(cfg.seed), d["t"], d["xi"], ctx.task.max_time_s, np.asarray(br.Q_DOWN, np.float32),
                     n_components=cfg.skill.n_components, n_ref=cfg.skill.n_ref, params=kmp_params(cfg))
    atomic_savez(ctx.data("skill.npz"), **{k: np.asarray(getattr(s, k)) for k in
                                            ("s", "mu", "var", "kmp_var", "quat0", "duration", "grip")})
    grid = np.asarray(s.s) * float(s.duration)
    err = np.abs(np.stack([np.interp(grid, d["t"][0], d["xi"][:, :, j].mean(0)) for j in range(3)], -1) - np.asarray(s.mu)[:, :3])
    return {"grip_s": [float(g) for g in np.asarray(s.grip)], "mean_error_mm": float(1e3 * err.max())}


def sample_world(ctx: Context, n: int, which: int):
    """``n`` changed worlds and their operators; ``which`` 0 for evaluation, 1 for validation
    (another seed: the threshold never sees the evaluation operators)."""
    cfg, task, o = ctx.cfg, ctx.task, ctx.cfg.operator
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 100 + which)
    k1, k2 = jax.random.split(key)
    skill = ctx.skill()
    phys = task.with_grip(task.sample_physics(k1, n, "changed"), *np.asarray(skill.grip))
    shift = np.asarray(phys.extra["station_shift"])
    x0 = float(experts.RingExpert.keyframes()[1][[k[1] for k in experts.RingExpert.KEYS].index("on_peg")][0])
    plans = (operator.PushPlan(direction=(0.0, 0.0, 1.0), level_from=o.obstacle_from, level=o.obstacle_level,
                               t_start=o.obstacle_start, t_end=o.obstacle_end, lead_s=o.obstacle_lead, force=o.force, ramp_s=o.ramp_s, links=o.links),
             operator.PushPlan(direction=(1.0, 0.0, 0.0), level_from=(x0, x0), level=(x0 + o.station_aim[0], x0 + o.station_aim[1]),
                               t_start=o.station_start, t_end=o.station_end, lead_s=o.station_lead, force=o.force, ramp_s=o.ramp_s, links=o.links))
    guides = operator.sample_guides(k2, n, plans, level_offset=np.stack([np.zeros(n), shift], 1))
    return phys, guides


def _batched(state, n):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state)


def stage_threshold(ctx: Context) -> dict:
    """Tune the threshold on validation operators pushing the uncorrected skill."""
    cfg = ctx.cfg
    n = cfg.eval.validation_operators
    phys, guides = sample_world(ctx, n, which=1)
    skill = ctx.skill()
    spec = METHODS.get("no_correction").load_impl()
    res = _run(ctx, "changed", phys, spec.skill_executor(cfg, ctx.task.control_dt, skill), _batched(ex.init_skill(skill), n),
               guides, "threshold (validation): policy steps")
    intent = _intent(guides, res.log)
    log_dt = ctx.log_every * ctx.task.control_dt
    F_th, score = detection.tune_thresholds(res.log.wrench, intent, log_dt, cfg.eval.grace_s)
    atomic_savez(ctx.data("threshold.npz"), F_th=F_th, score=score)
    return {"F_th": [float(f) for f in F_th], "validation_score": [float(s) for s in score], "operators": n}


def _intent(guides, lg) -> np.ndarray:
    """``(B, T, 6)`` ground-truth intention at the logged ticks."""
    f = jax.vmap(jax.vmap(lambda g, t, p: operator.guide_step(g, t, p)[1], in_axes=(None, 0, 0)))
    return np.asarray(f(guides, lg.time, lg.tcp_pos))


def run_method(ctx: Context, method: str) -> dict:
    """One method's corrected runs and replays on the evaluation operators (module docstring)."""
    cfg, task = ctx.cfg, ctx.task
    n, dt = cfg.eval.operators, task.control_dt
    phys, guides = sample_world(ctx, n, which=0)
    skill = ctx.skill()
    F_th = load_npz(ctx.data("threshold.npz"))["F_th"]
    executor = METHODS.get(method).load_impl().skill_executor(cfg, dt, skill, F_th)
    es0 = _batched(ex.init_skill(skill), n)
    t0 = time.time()
    res = _run(ctx, "changed", phys, executor, es0, guides, f"{method}: corrected runs")
    es1 = res.executor_state.replace(tank=energy_tank.State(E=jnp.zeros((n, 6), jnp.float32)))
    rep = _run(ctx, "changed", phys, executor, es1, None, f"{method}: replays")
    wall = time.time() - t0
    ok, names = task.trial_outcomes(res)
    ok_r, names_r = task.trial_outcomes(rep)
    lg = res.log
    log_dt = ctx.log_every * dt
    t = np.asarray(lg.time[0])
    trig, K = np.asarray(lg.aux["trigger"]), np.broadcast_to(np.asarray(lg.aux["K"]), np.shape(lg.aux["trigger"]))
    intent = _intent(guides, lg)
    ev = detection.intention_events(trig, intent, log_dt, cfg.eval.grace_s)
    grip = np.asarray(phys.extra["grip"])
    peg_touch = np.asarray(lg.contact_force)[..., len(br.OBSTACLE_PAIRS)] > 0
    contact = (np.abs(t[None] - grip[:, :1]) < CONTACT_WINDOW_S) | (np.abs(t[None] - grip[:, 1:]) < CONTACT_WINDOW_S) | peg_touch
    false_trig = detection.onsets(trig) & detection.far_from_intent(intent, log_dt, cfg.eval.grace_s)
    K_P = np.asarray(cfg.tank.K_P)
    close_i = np.clip(np.searchsorted(t, grip[:, 0]), 0, t.size - 1)
    stiff_at_pick = K[np.arange(n), close_i, 2] >= REGAINED * K_P[2]
    release = np.asarray(guides.t_end[:, 0] + guides.ramp_s[:, 0])
    regain = np.full(n, np.nan)
    for b in range(n):
        back = np.nonzero((t >= release[b]) & (K[b, :, 2] >= REGAINED * K_P[2]))[0]
        regain[b] = t[back[0]] - release[b] if back.size else np.nan
    mu0 = np.asarray(skill.mu)[:, :6]
    dev = np.abs(np.asarray(res.executor_state.mu) - mu0[None])[:, :, UNCORRECTED].max(1)       # (n, 4)
    out = {"success": ok, "outcome": np.array(names), "replay_success": ok_r, "replay_outcome": np.array(names_r),
           "detected_z": ev["detected"][:, 2], "latency_z": ev["latency_s"][:, 2],
           "detected_x": ev["detected"][:, 0], "latency_x": ev["latency_s"][:, 0],
           "false_contact": (false_trig & contact[..., None]).any((1, 2)), "false_any": false_trig.any((1, 2)),
           "dev_pos_mm": 1e3 * dev[:, 0], "dev_rot_deg": np.degrees(dev[:, 1:].max(1)),
           "stiff_at_pick": stiff_at_pick, "regain_s": regain, "station_shift": np.asarray(phys.extra["station_shift"]),
           "trials_per_s": 2 * n / wall, "wall_s": wall, "log_dt": log_dt,
           # time series for the figures
           "t": t, "trigger": trig, "intent": intent, "K": K, "wrench": np.asarray(lg.wrench), "tcp_pos": np.asarray(lg.tcp_pos),
           "E": np.asarray(lg.aux.get("E", np.zeros(trig.shape))), "h": np.asarray(lg.aux.get("h", np.zeros(trig.shape))),
           "P_d": np.asarray(lg.aux.get("P_d", np.zeros(trig.shape))), "replay_tcp_pos": np.asarray(rep.log.tcp_pos),
           "mu": np.asarray(res.executor_state.mu), "via": np.asarray(res.executor_state.via)}
    return out


def summarize(r: dict) -> dict:
    k = lambda a: int(np.sum(a))
    outcomes = lambda names: {str(u): int((names == u).sum()) for u in np.unique(names)}
    return {"n": int(r["success"].size), "success": k(r["success"]), "replay_success": k(r["replay_success"]),
            "outcomes": outcomes(r["outcome"]), "replay_outcomes": outcomes(r["replay_outcome"]),
            "detected_z": k(r["detected_z"]), "latency_z": hresults.mean_ci(r["latency_z"]),
            "detected_x": k(r["detected_x"]), "latency_x": hresults.mean_ci(r["latency_x"]),
            "false_contact": k(r["false_contact"]), "false_any": k(r["false_any"]),
            "dev_pos_mm": hresults.mean_ci(r["dev_pos_mm"]), "dev_rot_deg": hresults.mean_ci(r["dev_rot_deg"]),
            "stiff_at_pick": k(r["stiff_at_pick"]), "regain_s": hresults.mean_ci(r["regain_s"]),
            "regained": int(np.isfinite(r["regain_s"]).sum()), "trials_per_s": float(r["trials_per_s"])}


def stage_eval(ctx: Context, method: str) -> dict:
    r = run_method(ctx, method)
    ctx.log(f"  [eval_{method}] {2 * r['success'].size} trials x {ctx.task.max_time_s:.0f} s in {r['wall_s']:.0f} s "
            f"({r['trials_per_s']:.2f} trials/s); corrected {int(r['success'].sum())}/{r['success'].size}, "
            f"replay {int(r['replay_success'].sum())}/{r['success'].size}")
    atomic_savez(ctx.data(f"eval_{method}.npz"), **{k: v for k, v in r.items() if isinstance(v, np.ndarray)},
                 log_dt=r["log_dt"])
    return summarize(r)


def run_pipeline(cfg: TankRingConfig, run_dir: str, stages: hstages.StageRunner, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) every stage; returns the results written to ``metrics.json``."""
    from cmpjax.methods.tank_kmp.pipeline import run_info
    from cmpjax.methods.tank_kmp.ring_report import render_report
    ctx = Context(cfg, run_dir, log)
    log(f"[tank_kmp] bearing ring: {cfg.skill.demos} demonstrations, {cfg.eval.operators} operators x "
        f"{len(cfg.eval.methods)} methods on {backends.resolve_kind(cfg.backend)}")
    results = {"demos": stages.run("demos", lambda: stage_demos(ctx), ["data/demos.npz"]),
               "skill": stages.run("skill", lambda: stage_skill(ctx), ["data/skill.npz"]),
               "threshold": stages.run("threshold", lambda: stage_threshold(ctx), ["data/threshold.npz"])}
    results["eval"] = {m: stages.run(f"eval_{m}", lambda m=m: stage_eval(ctx, m), [f"data/eval_{m}.npz"])
                       for m in cfg.eval.methods}
    log(render_report(run_dir, cfg, run_info(cfg), results))
    return results
