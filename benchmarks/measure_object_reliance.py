"""Does a trained diffusion policy read the object's state, or the phase of its own motion?

A counterfactual on a finished GIPD run: for the demonstrations' own training windows, the
method's saved policy samples its plan three times with the same noise (deterministic DDIM):

- ``true``: the window's observation history as recorded;
- ``object_at_rest``: the object channels (``obs[..., 7:]``, after the TCP pose) replaced by the
  episode's first frame, every other input unchanged: what the policy sees when the object has not
  moved (BoxFlip's heavy box that the push does not tip);
- ``robot_at_rest``: the TCP channels (``obs[..., :7]``) replaced by the episode's first frame, the
  object as recorded (the boundary conditioning still carries the measured TCP);
- ``chart_at_start`` (GIPD only): the boundary's stiffness and direction ``K_b, n_b`` replaced by the
  episode's first window's, the observations as recorded: how much of the phase the plan chain's own
  state carries.

Per window the JSON gives how far each counterfactual plan moves from the true one (the largest
position difference over the horizon, mm, and the mean angle between the directions ``n``, deg),
binned by the task progress at the window's first frame. If the ``object_at_rest`` plan stays close
to the true plan while the object moves, the policy does not condition on the object's state there.
A diagnostic of a run's training data, never a way to choose anything. Prints ONE JSON object.

    python benchmarks/measure_object_reliance.py RUN [--method gipd|dp] [--stride 2] [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.harness import config as hconfig
from cmpjax.io import compile_cache
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import methods as gmethods
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd import policy as gpolicy
from cmpjax.methods.gipd.config import GIPDConfig

ROBOT = 7                                      # obs[..., :7] is the TCP pose of every GIPD task
BINS = (0.0, 0.02, 0.33, 0.67, 1.01)           # task progress at the window's first frame


def counterfactual_obs(obs: np.ndarray, first: np.ndarray, which: str) -> np.ndarray:
    """``obs (M, h_o, D)`` with the ``which`` channels ("object" or "robot") set to ``first (M, D)``,
    each window's episode's first frame, over the whole history."""
    out = np.array(obs, copy=True)
    sl = slice(ROBOT, None) if which == "object" else slice(0, ROBOT)
    out[..., sl] = first[:, None, sl]
    return out


def plan_distance(a, b) -> tuple[np.ndarray, np.ndarray]:
    """``(M,)`` largest position difference over the horizon (mm) and mean direction angle (deg)
    between two :class:`~cmpjax.primitives.gip.GIPTrajectory` batches."""
    dp = np.linalg.norm(np.asarray(a.p) - np.asarray(b.p), axis=-1).max(-1) * 1e3
    cos = np.clip(np.sum(np.asarray(a.n) * np.asarray(b.n), -1), -1.0, 1.0)
    return dp, np.degrees(np.arccos(cos)).mean(-1)


def summarise(progress: np.ndarray, rise: np.ndarray, dists: dict) -> list[dict]:
    """Per progress bin: window count, the true plan's z rise over its horizon (mm) and each
    counterfactual's median / 90th-percentile distance from the true plan."""
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (progress >= lo) & (progress < hi)
        if not m.any():
            continue
        row = {"progress": [lo, min(hi, 1.0)], "windows": int(m.sum()),
               "true_plan_rise_mm_median": round(float(np.median(rise[m])), 2)}
        for name, (dp, dn) in dists.items():
            row[name] = {"dp_mm_median": round(float(np.median(dp[m])), 2),
                         "dp_mm_p90": round(float(np.percentile(dp[m], 90)), 2),
                         "dn_deg_median": round(float(np.median(dn[m])), 2)}
        rows.append(row)
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--method", default="gipd", choices=("gipd", "dp"))
    ap.add_argument("--stride", type=int, default=2, help="every stride-th window of each demonstration")
    ap.add_argument("--seed", type=int, default=0, help="the sampler's noise (shared by the three plans)")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args(argv)
    if not os.path.exists(os.path.join(args.run_dir, "data", f"policy_{args.method}")):
        raise SystemExit(f"{args.run_dir!r} has no trained {args.method} policy (data/policy_{args.method})")
    if args.stride < 1:
        raise SystemExit(f"--stride must be >= 1, got {args.stride}")
    cfg = hconfig.load_saved(GIPDConfig, os.path.join(args.run_dir, "config.yaml"))
    compile_cache.enable()
    ctx = pipeline.Context(cfg, args.run_dir, lambda m: None)
    policy = pipeline.load_method(ctx, args.method)
    ds, _ = gmethods.dataset(ctx, "gip" if args.method == "gipd" else "dp")
    demos = ctx.demos
    keep = np.asarray(ds.episode) < demos.n                       # the demonstrations' own windows
    keep &= (np.asarray(ds.start) % args.stride) == 0
    ds = gdata.take(ds, keep)
    ep, start = np.asarray(ds.episode), np.asarray(ds.start)
    frames = demos.frames(demos.obs)
    progress = demos.frames(demos.progress)[ep, np.minimum(start, frames.shape[1] - 1)]
    first = frames[ep, 0]
    b = gpolicy.chain_boundary(ds.boundary, policy.config.chain_rates)
    key = jax.random.PRNGKey(args.seed)
    plan = lambda obs, bnd=b: gpolicy.jit_sample(policy, jnp.asarray(obs, jnp.float32), bnd, key,
                                                 tcp_p=ds.tcp_p, tcp_q=ds.tcp_q)
    true = plan(ds.obs)
    obs = np.asarray(ds.obs)
    dists = {f"{w}_at_rest": plan_distance(true, plan(counterfactual_obs(obs, first, w)))
             for w in ("object", "robot")}
    if args.method == "gipd":
        first_window = {e: np.flatnonzero(ep == e)[np.argmin(start[ep == e])] for e in np.unique(ep)}
        i0 = np.array([first_window[e] for e in ep])
        dists["chart_at_start"] = plan_distance(true, plan(obs, b.replace(K=b.K[i0], n=b.n[i0])))
    rise = (np.asarray(true.p)[:, -1, 2] - np.asarray(true.p)[:, 0, 2]) * 1e3
    out = {"run": os.path.abspath(args.run_dir), "task": cfg.task, "method": args.method,
           "windows": int(keep.sum()), "object_channels": f"obs[..., {ROBOT}:]",
           "bins": summarise(progress, rise, dists)}
    text = json.dumps(out)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return out


if __name__ == "__main__":  # pragma: no cover
    main()
