"""The CRP experiments (CRP Sec. A, Tables 1-5), as resumable stages.

``task=grasp`` (``experiments/crp_grasp.py``): teleoperated grasping of ten objects of different
stiffness, and closing a fist in free space.

    demos             the scripted teleoperator (``crp.teleop``) grasps and lifts every object
                      ``demos.per_object`` times and closes the hand in free space ``demos.free_space``
                      times; failed demonstrations are dropped; an 80/20 split by demonstration
    train_<variant>   one training per variant: ``crp``, ``crp_position_only`` and ``crp_kl<w>``
                      for every other KL weight of ``eval.kl_values`` (Table 4)
    eval_<method>     ``eval.trials`` grasps of every object, the evaluation operator's glove closing
                      fully (nobody regularises: the method must); success = lifted, never crushed
    eval_crp_kl<w>    the same grasps for each other KL weight
    fist_<variant>    free-space fist closing (Table 4) for each KL variant

``task=bottle`` (``experiments/crp_bottle.py``): grasp the empty bottle, lift it, hold it while
250 g of water are poured in (start 4-6 s, over 3-5 s).

    demos, train_*    as above, ``demos.bottle`` demonstrations
    eval_crp_M<m>     Table 3: CRP with ``M`` aggregated chunks, every ``M`` of ``eval.M``
    eval_<baseline>   the position-only policy (``M_default``) and the fixed closure
    eval_crp_kl<w>    Table 5: grasp success per KL weight (``M_default``)

Every evaluation uses the same worlds and intents for every method (another seed than the
demonstrations'). Results: ``data/*.npz``, ``metrics.json``, ``report.md`` and figures.
"""
from __future__ import annotations

import json
import os
import time
from typing import Callable

import jax
import numpy as np

from cmpjax.harness import stages as hstages
from cmpjax.io.runs import atomic_savez, atomic_write_json, load_npz
from cmpjax.methods import METHODS
from cmpjax.methods.crp import current_model as cm
from cmpjax.methods.crp import episodes, methods as mt, teleop
from cmpjax.methods.crp import model as crp_model
from cmpjax.methods.crp.config import CRPConfig
from cmpjax.sim import hand
from cmpjax.sim.tasks import hand_grasp as hg

FREE = "free_space"


def variant_tag(kl: float) -> str:
    return f"crp_kl{kl:g}"


def kl_variants(cfg: CRPConfig) -> dict[str, float]:
    """``{training name: KL weight}`` of the KL tables: CRP's own weight is the ``crp`` training."""
    return {("crp" if kl == cfg.train.kl_max else variant_tag(kl)): kl for kl in cfg.eval.kl_values}


def trainings(cfg: CRPConfig) -> dict[str, tuple[bool, float]]:
    """``{training name: (with_current, kl_max)}`` this run needs."""
    out = {}
    for m in cfg.eval.methods:
        impl = METHODS.get(m).load_impl()
        if impl.trained:
            out[m] = (impl.with_current, cfg.train.kl_max)
    for name, kl in kl_variants(cfg).items():
        out[name] = (True, kl)
    return out


def eval_cells(cfg: CRPConfig) -> dict[str, tuple[str, int]]:
    """``{stage name: (method or training, M)}`` of the evaluations."""
    cells = {}
    for m in cfg.eval.methods:
        Ms = cfg.eval.M if (m == "crp" and cfg.task == "bottle") else (cfg.eval.M_default,)
        for M in Ms:
            cells[f"eval_{m}_M{M}" if (m == "crp" and cfg.task == "bottle") else f"eval_{m}"] = (m, M)
    for name in kl_variants(cfg):
        if name != "crp" or "crp" not in cfg.eval.methods:
            cells[f"eval_{name}"] = (name, cfg.eval.M_default)
        if cfg.task == "grasp":
            cells[f"fist_{name}"] = (name, cfg.eval.M_default)
    return cells


def stage_plan(cfg: CRPConfig) -> list[str]:
    return ["demos"] + [f"train_{n}" for n in trainings(cfg)] + list(eval_cells(cfg))


def current_params(p: hand.HandParams = hand.HandParams(), seed: int = 1234, noise_std: float = 0.003) -> cm.CurrentModelParams:
    """The hand's motors (eqs. 19-22): torque constant 0.5 Nm/A (a Dynamixel XC330 with its
    gearbox), the joints' friction and cable spring, fixed per-joint offsets (a repeatable
    calibration error, the same every episode) and torque noise ``noise_std`` [Nm]."""
    I0 = np.random.default_rng(seed).uniform(-0.03, 0.03, len(hand.HAND_JOINTS))
    return cm.CurrentModelParams(k_tau=0.5, I0=I0, eta=1.0, r=1.0, b=p.b, c=p.c, c_s=p.c, v_s=0.05, v_eps=0.01,
                                 k_cable=p.k_cable, q_cable=0.0, noise_std=noise_std)


class Context:
    """The run's config, folder and scene."""

    def __init__(self, cfg: CRPConfig, run_dir: str, log: Callable[[str], None] = print):
        if not isinstance(cfg, CRPConfig):
            raise TypeError(f"Context needs a CRPConfig, got {type(cfg).__name__}")
        self.cfg, self.run_dir, self.log = cfg, run_dir, log
        self.scene = hg.HandScene(cfg.task, cfg.mount)
        os.makedirs(self.data(""), exist_ok=True)

    def data(self, name: str) -> str:
        return os.path.join(self.run_dir, "data", name)

    def rng(self, *stream: int) -> np.random.Generator:
        return np.random.default_rng([self.cfg.seed, *stream])

    def run(self, worlds, controller, label: str, key_stream: int) -> episodes.Log:
        with hstages.Progress(self.scene.n_ticks, label, self.log) as bar:
            return episodes.run(self.scene, worlds, controller, jax.random.PRNGKey(self.cfg.seed * 1000 + key_stream),
                                current_params=current_params(noise_std=self.cfg.sensor.noise_std),
                                sensor_params=cm.SensorParams(quant_step=self.cfg.sensor.quant_step,
                                                              spike_prob=self.cfg.sensor.spike_prob,
                                                              spike_amp=self.cfg.sensor.spike_amp),
                                nthread=self.cfg.n_threads, progress=lambda i, n: bar.update(1))

    def demos(self) -> dict:
        return load_npz(self.data("demos.npz"))

    def split(self) -> dict:
        with open(self.data("split.json")) as f:
            return json.load(f)

    def model(self, name: str):
        d = self.demos()
        with_current = trainings(self.cfg)[name][0]
        obs_dim = mt.demo_observations(self.cfg.task, with_current, {k: d[k][:1] for k in ("q", "current", "glove")}).shape[-1]
        return mt.load(os.path.abspath(self.data(f"model_{name}")), self.cfg, obs_dim, with_current)


# ---------------------------------------------------------------------------------------- outcomes
def outcomes(cfg: CRPConfig, worlds: episodes.Worlds, lg: episodes.Log, intent=None) -> dict:
    """Per-trial scores of one batch (numpy ``(B,)`` arrays and reasons)."""
    lifted_at = lambda i: (lg.obj_z[np.arange(worlds.B), i] - lg.obj_z[:, 0]) > cfg.eval.lifted_m
    over = lg.pad_force.max(axis=2) > lg.crush                                      # (B, T) crushing now
    crushed = over.any(axis=1)
    broken = lg.diverged | lg.bad_command
    T = lg.t.size
    if worlds.condition == FREE:
        h = hand.hand_info(cfg.mount).hand
        fist = teleop.glove(cfg.operator, intent, lg.t[-1], hand.hand_info(cfg.mount))[:, h]
        flex = np.array([not s.endswith("_abd") for s in hand.HAND_JOINTS])
        err = np.abs(lg.q[:, -1, h] - fist)[:, flex].max(axis=1)
        ok = (err < cfg.eval.fist_tolerance) & ~broken
        reason = np.where(ok, "success", np.where(broken, "diverged", "not_closed"))
        return {"success": ok, "reason": reason, "fist_error": err}
    if cfg.task == "bottle":
        i_pour = np.clip(np.searchsorted(lg.t, worlds.pour_start), 0, T - 1) if np.isfinite(worlds.pour_start).all() \
            else np.full(worlds.B, T - 1)
        crushed_early = (over & (np.arange(T)[None] <= i_pour[:, None])).any(axis=1)
        grasp = lifted_at(i_pour) & ~crushed_early & ~broken
        hold = grasp & lifted_at(T - 1) & ~crushed
        reason = np.where(hold, "success", np.where(broken, "diverged", np.where(crushed_early, "crushed_grasping",
                          np.where(~grasp, "no_grasp", np.where(crushed, "crushed_holding", "dropped")))))
        return {"grasp": grasp, "hold": hold, "success": hold, "reason": reason,
                "max_force": lg.pad_force.max(axis=(1, 2)), "end_force": lg.pad_force[:, -1].max(axis=1)}
    lifted = lifted_at(T - 1)
    ok = lifted & ~crushed & ~broken
    reason = np.where(ok, "success", np.where(broken, "diverged", np.where(crushed, "crushed", "dropped")))
    return {"success": ok, "crushed": crushed, "lifted": lifted, "reason": reason,
            "max_force": lg.pad_force.max(axis=(1, 2))}


# -------------------------------------------------------------------------------------------- stages
def demo_worlds(ctx: Context, rng) -> tuple[episodes.Worlds, ...]:
    cfg, sc = ctx.cfg, ctx.scene
    if cfg.task == "bottle":
        return (episodes.sample_worlds(sc, "rising_load", ("bottle",) * cfg.demos.bottle, rng),)
    objs = tuple(o for o in sc.object_names for _ in range(cfg.demos.per_object))
    out = [episodes.sample_worlds(sc, "nominal", objs, rng)]
    if cfg.demos.free_space:
        out.append(episodes.sample_worlds(sc, FREE, (sc.object_names[0],) * cfg.demos.free_space, rng))
    return tuple(out)


def stage_demos(ctx: Context) -> dict:
    """Teleoperated demonstrations; keeps the successful ones; the 80/20 split by demonstration."""
    cfg, sc = ctx.cfg, ctx.scene
    rng = ctx.rng(1)
    keep: dict[str, list] = {k: [] for k in ("q", "current", "ctrl", "glove", "pad_force", "obj_z", "mass", "crush")}
    names, conds, n_total, n_ok = [], [], 0, 0
    for w in demo_worlds(ctx, rng):
        intent = teleop.sample_intent(cfg.operator, rng, w.B)
        op = teleop.Teleoperator(cfg.operator, intent, w, sc.info, sc.control_dt, rng)
        lg = ctx.run(w, op, f"demos ({w.condition}): ticks", key_stream=1)
        ok = outcomes(cfg, w, lg, intent)["success"]
        n_total, n_ok = n_total + w.B, n_ok + int(ok.sum())
        glove = np.stack([teleop.glove(cfg.operator, intent, t, sc.info) for t in lg.t], axis=1)
        for k in keep:
            keep[k].append((glove if k == "glove" else getattr(lg, k))[ok])
        names += [o for o, g in zip(w.objects, ok) if g]
        conds += [w.condition] * int(ok.sum())
    if n_ok < 2:
        raise RuntimeError(f"only {n_ok} of {n_total} demonstrations succeeded: the scene or the teleoperator is broken")
    d = {k: np.concatenate(v).astype(np.float32) for k, v in keep.items()}
    atomic_savez(ctx.data("demos.npz"), objects=np.array(names), condition=np.array(conds), **d)
    order = ctx.rng(2).permutation(n_ok)
    n_val = max(1, int(round(cfg.train.val_fraction * n_ok)))
    atomic_write_json(ctx.data("split.json"), {"train": sorted(int(i) for i in order[n_val:]),
                                               "val": sorted(int(i) for i in order[:n_val])})
    return {"demos": n_total, "kept": n_ok, "frames": int(d["q"].shape[0] * d["q"].shape[1]),
            "rate_hz": 1.0 / sc.control_dt, "length_s": sc.max_time_s, "val": n_val}


def stage_train(ctx: Context, name: str) -> dict:
    cfg = ctx.cfg
    with_current, kl = trainings(cfg)[name]
    t0 = time.time()
    every = max(1, cfg.train.epochs // 5)
    log = lambda e, m: ctx.log(f"  [train_{name}] epoch {e + 1}/{cfg.train.epochs}: "
                               + ", ".join(f"{k} {v:.4g}" for k, v in m.items())) if (e + 1) % every == 0 else None
    model, summary = mt.train(cfg, ctx.demos(), ctx.split(), with_current, kl,
                              jax.random.PRNGKey(cfg.seed * 100 + len(name)), log=log)
    crp_model.save(os.path.abspath(ctx.data(f"model_{name}")), model)
    atomic_write_json(ctx.data(f"train_{name}.json"), summary)
    return {k: v for k, v in summary.items() if k != "history"} | {"kl_max": kl, "with_current": with_current,
                                                                  "wall_s": time.time() - t0}


def eval_worlds(ctx: Context, free: bool = False):
    """The evaluation worlds and intents (the same for every method: seed stream 3 or 4)."""
    cfg, sc = ctx.cfg, ctx.scene
    rng = ctx.rng(4 if free else 3)
    if free:
        w = episodes.sample_worlds(sc, FREE, (sc.object_names[0],) * cfg.eval.fist_trials, rng)
    elif cfg.task == "bottle":
        w = episodes.sample_worlds(sc, "rising_load", ("bottle",) * cfg.eval.trials, rng)
    else:
        w = episodes.sample_worlds(sc, "nominal", tuple(o for o in sc.object_names for _ in range(cfg.eval.trials)), rng)
    return w, teleop.sample_intent(cfg.operator, rng, w.B)


def stage_eval(ctx: Context, stage: str) -> dict:
    cfg, sc = ctx.cfg, ctx.scene
    name, M = eval_cells(cfg)[stage]
    w, intent = eval_worlds(ctx, free=stage.startswith("fist_"))
    if name == "fixed_closure":
        d = ctx.demos()
        ctl = mt.FixedClosure(mt.fixed_closure_pose(d, ctx.split()["train"], sc.info), cfg.operator, intent,
                              sc.control_dt, sc.info)
    else:
        with_current = trainings(cfg)[name][0]
        ctl = mt.PolicyController(ctx.model(name), M, cfg.eval.alpha, cfg.task, with_current, sc.control_dt, sc.info,
                                  op=cfg.operator, intent=intent)
    t0 = time.time()
    lg = ctx.run(w, ctl, f"{stage}: ticks", key_stream=3)
    wall = time.time() - t0
    r = outcomes(cfg, w, lg, intent)
    atomic_savez(ctx.data(f"{stage}.npz"), objects=np.array(w.objects), pour_start=w.pour_start, **r, **lg.arrays("log_"))
    out = {"method": name, "M": M, "n": int(w.B), "success": int(r["success"].sum()), "trials_per_s": w.B / wall,
           "wall_s": wall, "reasons": {str(u): int((r["reason"] == u).sum()) for u in np.unique(r["reason"])}}
    if "grasp" in r:
        out["grasp"] = int(r["grasp"].sum())
    ctx.log(f"  [{stage}] {w.B} trials in {wall:.0f} s ({out['trials_per_s']:.2f} trials/s): "
            f"{out['success']}/{w.B} succeeded" + (f", {out['grasp']} grasped" if "grasp" in out else ""))
    return out


def run_pipeline(cfg: CRPConfig, run_dir: str, stages: hstages.StageRunner, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) every stage; returns the results written to ``metrics.json``."""
    from cmpjax.methods.crp.report import render_report
    ctx = Context(cfg, run_dir, log)
    log(f"[crp] {ctx.scene.name}: {len(trainings(cfg))} trainings, {len(eval_cells(cfg))} evaluations "
        f"on the C engine ({cfg.n_threads} threads)")
    results = {"demos": stages.run("demos", lambda: stage_demos(ctx), ["data/demos.npz", "data/split.json"])}
    results["train"] = {n: stages.run(f"train_{n}", lambda n=n: stage_train(ctx, n), [f"data/train_{n}.json"])
                        for n in trainings(cfg)}
    results["eval"] = {s: stages.run(s, lambda s=s: stage_eval(ctx, s), [f"data/{s}.npz"]) for s in eval_cells(cfg)}
    log(render_report(run_dir, cfg, results))
    return results
