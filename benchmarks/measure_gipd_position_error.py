"""How precisely the trained diffusion policies place the tool: held-out position error of their plans.

On a finished GIPD run: each method's saved policy (``gipd`` and ``dp`` by default) samples one plan
for every window of its training data, from that window's observation history and boundary, as in
closed loop. Against the window's target positions (the nominal GIP's for GIPD, the executed TCP
poses for DP: :func:`cmpjax.methods.gipd.methods.dataset`) it reports the error in mm, lateral (x,
y) and vertical (z), and the rotation angle in degrees, at the plan's first executed step, at the
end of its executed part (``policy.executed`` steps) and at the horizon's end: median and 90th
percentile over windows, for the training split and for the held-out episodes (the episode-grouped
validation split of ``split_seed``), over all windows and over the episodes' first windows (``start
== 0``: the plan made from the start pose, which in closed loop runs ``policy.executed`` steps
before the next); and every first window once more from the boundary each episode starts from at
inference (``all_first_from_rest``: the measured TCP at rest, the chain's initial K and n), where
the training boundary carries the demonstration's first-step rates. Open loop, so it separates the network's precision (and how it carries to unseen
starts) from the closed loop. Prints ONE JSON object.

    python benchmarks/measure_gipd_position_error.py runs/gipd_lego/<ts> [--methods gipd dp]
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

from cmpjax.geometry import quaternion
from cmpjax.harness import config as hconfig
from cmpjax.io import compile_cache
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import methods as gmethods
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd import policy as gpolicy
from cmpjax.methods.gipd.config import GIPDConfig
from cmpjax.primitives import gip

KINDS = {"gipd": "gip", "dp": "dp"}
sample = jax.jit(gpolicy.sample, static_argnames=("steps",))


def position_errors(pred_p: np.ndarray, target_p: np.ndarray, steps: dict[str, int],
                    pred_q: np.ndarray | None = None, target_q: np.ndarray | None = None) -> dict:
    """Median and 90th percentile (mm) of the lateral (x, y) and vertical (z) error of predicted plan
    positions ``pred_p (M, H, 3)`` against ``target_p (M, H, 3)`` (m) at each named horizon step;
    with unit quaternions ``pred_q``, ``target_q (M, H, 4)`` also of the rotation angle between them
    (degrees)."""
    err = (pred_p - target_p) * 1e3
    lateral, vertical = np.linalg.norm(err[..., :2], axis=-1), np.abs(err[..., 2])
    pct = lambda x, q: round(float(np.percentile(x, q)), 2)
    out = {name: {"lateral_median_mm": pct(lateral[:, i], 50), "lateral_p90_mm": pct(lateral[:, i], 90),
                  "vertical_median_mm": pct(vertical[:, i], 50), "vertical_p90_mm": pct(vertical[:, i], 90)}
           for name, i in steps.items()}
    if pred_q is not None:
        angle = np.degrees(np.asarray(quaternion.distance(pred_q, target_q)))
        for name, i in steps.items():
            out[name].update(rotation_median_deg=pct(angle[:, i], 50), rotation_p90_deg=pct(angle[:, i], 90))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--methods", nargs="+", default=list(KINDS), choices=list(KINDS))
    args = ap.parse_args(argv)
    missing = [m for m in args.methods if not os.path.exists(os.path.join(args.run_dir, "data", f"policy_{m}"))]
    if missing:
        raise SystemExit(f"{args.run_dir!r} has no trained policy for {missing} (data/policy_<method>)")
    cfg = hconfig.load_saved(GIPDConfig, os.path.join(args.run_dir, "config.yaml"))
    compile_cache.enable()
    ctx = pipeline.Context(cfg, args.run_dir, lambda m: None)
    H, executed = cfg.policy.horizon, cfg.policy.executed
    steps = {"step_1": 1, f"step_{executed}": executed, f"step_{H - 1}": H - 1}
    out = {"run": os.path.abspath(args.run_dir), "task": cfg.task, "methods": {}}
    for m in args.methods:
        ds, _ = gmethods.dataset(ctx, KINDS[m])
        policy = pipeline.load_method(ctx, m)
        traj = sample(policy, ds.obs, ds.boundary, ctx.key_for(f"position-error {m}"), steps=cfg.policy.ddim_steps,
                      tcp_p=ds.tcp_p, tcp_q=ds.tcp_q)
        pred, target = np.asarray(traj.p), np.asarray(ds.X0[..., :3])
        pred_q, target_q = np.asarray(traj.q), np.asarray(gip.unvectorize(ds.X0, ds.boundary).q)
        held_out = np.isin(np.asarray(ds.episode), np.asarray(gdata.split(ds, gdata.VAL_FRACTION, ctx.split_seed)[1].episode))
        first = np.asarray(ds.start) == 0
        rows = {f"{split}_{subset}": {"windows": int(sel.sum()),
                                      **position_errors(pred[sel], target[sel], steps, pred_q[sel], target_q[sel])}
                for split, in_split in (("train", ~held_out), ("held_out", held_out))
                for subset, sel in (("all", in_split), ("first", in_split & first))}
        # the first windows again from the boundary every episode starts from at inference: the
        # measured TCP at rest with the plan chain's initial K and n (the method's policy state)
        idx = np.nonzero(first)[0]
        b0 = pipeline.method_policy(ctx, m, len(idx))[1].b
        rest = gip.boundary(ds.tcp_p[idx], ds.tcp_q[idx], b0.K, b0.n)
        traj0 = sample(policy, ds.obs[idx], rest, ctx.key_for(f"position-error {m}"), steps=cfg.policy.ddim_steps,
                       tcp_p=ds.tcp_p[idx], tcp_q=ds.tcp_q[idx])
        rows["all_first_from_rest"] = {"windows": len(idx), **position_errors(
            np.asarray(traj0.p), target[idx], steps, np.asarray(traj0.q), target_q[idx])}
        rows["first_boundary_rates"] = {  # what the training boundary of those windows carries
            "median_speed_mm_s": round(float(np.median(np.linalg.norm(np.asarray(ds.boundary.pdot)[idx], axis=-1))) * 1e3, 1),
            "median_turn_rate_deg_s": round(float(np.degrees(np.median(np.linalg.norm(np.asarray(ds.boundary.omega)[idx], axis=-1)))), 1)}
        out["methods"][m] = rows
    print(json.dumps(out))
    return out


if __name__ == "__main__":  # pragma: no cover
    main()
