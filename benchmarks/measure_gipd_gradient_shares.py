"""Each term's share of GIPD eq. 16's gradient norm, with unit and with balanced weights.

On a finished GIPD run: the run's own training windows (rebuilt from its data stages), its trained
GIP policy (``policy_gipd``) and, for comparison, a freshly initialised one. For each set of weights
(``unit``: all 1; ``balanced``: each term over its hold-the-boundary value, ``loss.balanced_weights``)
the share ``|grad lambda_i L_i| / sum_j |grad lambda_j L_j|`` of L_p, L_R, L_K, L_n over ``--batches``
random batches of ``--batch`` windows (noise levels below ``--max-level``, where the estimate tracks
the target; ``--max-level 0``: all levels). Prints ONE JSON object.

    python benchmarks/measure_gipd_gradient_shares.py runs/gipd_boxflip/<ts> [--batch 256] [--batches 4]
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np

from cmpjax.harness import config as hconfig
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import loss as gloss
from cmpjax.methods.gipd import methods as gmethods
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd import policy as gpolicy
from cmpjax.methods.gipd.config import GIPDConfig
from cmpjax.primitives import gip


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--max-level", type=int, default=10, help="noise levels drawn below this (0: all)")
    args = ap.parse_args(argv)
    if not os.path.exists(os.path.join(args.run_dir, "data", "policy_gipd")):
        raise SystemExit(f"{args.run_dir!r} has no trained GIPD policy (data/policy_gipd)")
    cfg = hconfig.load_saved(GIPDConfig, os.path.join(args.run_dir, "config.yaml"))
    ctx = pipeline.Context(cfg, args.run_dir, lambda m: None)
    trained = gpolicy.load_policy(ctx.path("policy_gipd"))[0]
    ds, _ = gmethods.dataset(ctx, "gip")
    train_ds, _ = gdata.split(ds, 0.2, ctx.split_seed)
    b = train_ds.boundary
    balanced = gloss.balanced_weights(gip.unvectorize(train_ds.X0, b), b.p, b.q, b.K, b.n, train_ds.nu, train_ds.gamma)
    fresh = gpolicy.init_policy(jax.random.PRNGKey(0), trained.config, trained.stats)
    rng = np.random.default_rng(0)
    out = {"run": os.path.abspath(args.run_dir), "windows": int(train_ds.size), "batch": args.batch,
           "batches": args.batches, "max_level": args.max_level or None,
           "balanced_weights": {k: float(getattr(balanced, k)) for k in ("lambda_p", "lambda_R", "lambda_K", "lambda_n")},
           "shares": {}}
    for pname, pol in (("trained", trained), ("init", fresh)):
        for wname, w in (("unit", gloss.LossWeights()), ("balanced", balanced)):
            rows = []
            for i in range(args.batches):
                idx = rng.choice(train_ds.size, size=min(args.batch, train_ds.size), replace=False)
                rows.append(gpolicy.gradient_shares(pol.variables, pol.config, pol.stats, gdata.take(train_ds, idx), w,
                                                    jax.random.PRNGKey(i), max_level=args.max_level or None))
            out["shares"][f"{pname}/{wname}"] = {k: round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0]}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
