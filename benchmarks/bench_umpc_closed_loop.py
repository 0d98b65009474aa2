"""Closed-loop throughput of the uMPC-ART assembly loop on the peg scene, against the scripted
expert's loop (the same scene and impedance controller, no stage policy, classifier or MPC) timed
in the same run.

    python benchmarks/bench_umpc_closed_loop.py                       # mujoco backend, 6 and 24 worlds
    python benchmarks/bench_umpc_closed_loop.py --backend mjx --worlds 96,384,1536

Each case runs twice (the first compiles); the second is timed. The uMPC-ART batch cycles through
the six methods' settings (``eval.methods``), so it costs what an evaluation batch costs. Rows:
``{"case", "backend", "device", "worlds", "control_ticks_per_s", "trials_per_s"}`` (trials of
``eval.episode_s``, extrapolated from ``--seconds`` of simulated time); then a summary with the
ratio of the uMPC-ART loop to the expert loop at each batch size.
"""
from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time

import jax

from cmpjax.harness import config as hconfig
from cmpjax.methods import METHODS
from cmpjax.methods.umpc_art import closed_loop as cl
from cmpjax.methods.umpc_art import pipeline
from cmpjax.methods.umpc_art.config import UMPCARTConfig
from cmpjax.sim import experts
from cmpjax.sim.tasks import get_task


def _timed(fn) -> float:
    fn()
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default="mujoco", choices=("mujoco", "mjx"))
    ap.add_argument("--worlds", default="6,24")
    ap.add_argument("--seconds", type=float, default=0.4, help="simulated seconds per timed run")
    ap.add_argument("--threads", type=int, default=2, help="mujoco backend workers")
    a = ap.parse_args(argv)
    cfg = hconfig.parse(UMPCARTConfig, None, [f"backend={a.backend}", f"n_threads={a.threads}"])
    ctx = pipeline.Context(cfg, tempfile.mkdtemp(prefix="bench-umpc-"), log=lambda s: None)
    pipeline.stage_demo(ctx)
    part, cond = ctx.train_part, cfg.eval.condition
    task = get_task(part)
    skill = ctx.skill(part, trained=False)
    be = ctx.backend(part, cond)
    ticks = int(round(a.seconds / task.control_dt))
    episode_ticks = int(round(cfg.eval.episode_s / task.control_dt))
    device = jax.devices()[0].device_kind
    expert_ctl = experts.get_expert(task)
    rows, summary = [], {}
    for B in (int(b) for b in a.worlds.split(",")):
        phys = task.sample_physics(jax.random.PRNGKey(0), B, cond)
        knobs = pipeline.stack_knobs([METHODS.get(m).load_impl().knobs(cfg)
                                      for m, _ in zip(itertools.cycle(cfg.eval.methods), range(B))])
        umpc = _timed(lambda: cl.run(be, task, phys, skill, knobs, phys.qpos0[:, :7], key=jax.random.PRNGKey(1),
                                     duration_s=a.seconds, log_every=5).success)
        expert = _timed(lambda: experts.run(task, cond, phys, expert_ctl, backend=be,
                                            duration_s=a.seconds).success)
        for case, wall in (("umpc_art", umpc), ("expert", expert)):
            row = {"case": case, "backend": a.backend, "device": device, "worlds": B,
                   "control_ticks_per_s": B * ticks / wall, "trials_per_s": B * ticks / wall / episode_ticks}
            rows.append(row)
            print(json.dumps(row), flush=True)
        summary[f"umpc_over_expert_at_{B}"] = expert / umpc
    print(json.dumps({"summary": summary, "device": device, "backend": a.backend, "seconds": a.seconds,
                      "episode_s": cfg.eval.episode_s, "cases": len(rows)}), flush=True)


if __name__ == "__main__":
    main()
