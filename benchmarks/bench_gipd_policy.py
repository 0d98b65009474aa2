"""Benchmark the GIPD diffusion policy: action-chunk latency and throughput, training-step throughput.

Prints one JSON object: latency of one action chunk (DDIM 4/8/16 steps) at batch 1, throughput at a
large batch (4096 worlds; ``--quick``: 256), and one training step's throughput. The same-run
baseline is the DP variant (same U-Net backbone, plain trajectory head, no geometric decoding);
``ratio_gipd_over_dp`` is the cost of the ProDMP-parameterised x0 estimate. The Diffusion Policy
paper's figure (~100 ms per chunk, DDIM 10 steps, RTX 3080) is reported for reference.

    python benchmarks/bench_gipd_policy.py [--quick]
"""
from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from timing import best_time

from cmpjax.learn import train as tr
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import policy as gp
from cmpjax.primitives import gip, prodmp


def _stats(cfg: gp.PolicyConfig) -> gdata.Stats:
    nz = lambda shape, s: gdata.Normalizer(jnp.zeros(shape), jnp.full(shape, s))
    return gdata.Stats(obs=nz((cfg.obs_dim,), 1.0), X=nz((gip.DIM,), 0.05),
                       theta=nz((gip.DIM, cfg.gip.n_params), 0.05))


def _inputs(cfg: gp.PolicyConfig, batch: int, key):
    k1, k2 = jax.random.split(key)
    obs = jax.random.normal(k1, (batch, cfg.h_o, cfg.obs_dim))
    p = 0.1 * jax.random.normal(k2, (batch, 3)) + jnp.array([0.4, 0.0, 0.3])
    b = gip.boundary(p, jnp.tile(jnp.array([1.0, 0, 0, 0]), (batch, 1)), jnp.tile(800.0 * jnp.eye(3), (batch, 1, 1)),
                     jnp.tile(jnp.array([0.0, 0, 1.0]), (batch, 1)))
    return obs, b


_time = best_time


def _dataset(cfg: gp.PolicyConfig, n: int, key) -> gdata.GIPDataset:
    obs, b = _inputs(cfg, n, key)
    b = b.replace(t=jnp.zeros(n))
    X0 = jnp.concatenate([jnp.broadcast_to(b.p[:, None], (n, cfg.horizon, 3)),
                          jnp.zeros((n, cfg.horizon, gip.DIM - 3))], -1)
    ones = jnp.ones((n, cfg.horizon))
    return gdata.GIPDataset(obs=obs, boundary=b, X0=X0, theta=jnp.zeros((n, gip.DIM, cfg.gip.n_params)),
                            nu=ones, gamma=ones, episode=jnp.zeros(n, jnp.int32), start=jnp.zeros(n, jnp.int32))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small CPU run (< 1 min)")
    ap.add_argument("--big-batch", type=int, default=None, help="throughput batch (default 4096; quick 256)")
    args = ap.parse_args()
    big = args.big_batch or (256 if args.quick else 4096)
    train_batch = 64 if args.quick else 256
    reps = 5 if args.quick else 20
    step_list = (4, 8, 16)
    dev = jax.devices()[0]
    out = {"benchmark": "gipd_policy", "device": getattr(dev, "device_kind", str(dev)), "platform": dev.platform,
           "backend": jax.default_backend(), "quick": bool(args.quick), "jax": jax.__version__}
    key = jax.random.PRNGKey(0)
    for head in ("gip", "trajectory"):
        cfg = gp.PolicyConfig(obs_dim=10, h_o=2, horizon=16, dt=0.1, gip=gip.GIPConfig(prodmp.ProDMPConfig(n_basis=6, tau=1.5)), head=head)
        pol = gp.init_policy(key, cfg, _stats(cfg))
        res = {"n_params": int(sum(np.size(x) for x in jax.tree_util.tree_leaves(pol.variables)))}
        obs1, b1 = _inputs(cfg, 1, key)
        obsB, bB = _inputs(cfg, big, key)
        for s in step_list:
            res[f"latency_ms_b1_ddim{s}"] = 1e3 * _time(lambda: gp.jit_sample(pol, obs1, b1, key, steps=s), reps)
        for s in ((8,) if args.quick else step_list):
            t = _time(lambda: gp.jit_sample(pol, obsB, bB, key, steps=s), max(2, reps // 4))
            res[f"throughput_chunks_per_s_b{big}_ddim{s}"] = big / t
        ds = _dataset(cfg, train_batch * 4, key)
        tcfg = tr.TrainConfig(steps=1000, batch_size=train_batch, warmup_steps=10)
        step = tr.make_train_step(gp.make_loss(cfg, pol.stats), tcfg, ds.size)
        state = tr.init_state(pol.variables, tcfg)
        t = _time(lambda: step(state, ds)[1]["loss"], reps)
        res["train_step_ms"] = 1e3 * t
        res["train_examples_per_s"] = train_batch / t
        out["gipd" if head == "gip" else "dp_baseline"] = res
    g, d = out["gipd"], out["dp_baseline"]
    out["sizes"] = {"horizon": 16, "obs_dim": 10, "h_o": 2, "n_basis": 6, "down_dims": [32, 64],
                    "diffusion_steps": 50, "big_batch": big, "train_batch": train_batch}
    out["ratio_gipd_over_dp"] = {k: g[k] / d[k] for k in g if k.startswith(("latency", "train_step"))}
    out["reference"] = {"diffusion_policy_ms_per_chunk_rtx3080_ddim10": 100.0,
                        "gipd_ddim8_b1_ms_vs_reference": g["latency_ms_b1_ddim8"] / 100.0}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
