"""Where a closed-loop control tick of the ``mujoco`` backend spends its time, per world (JSON).

Runs ``bench_sim.control_ticks_per_s`` (static impedance target, ``sim.rollout``'s Python loop)
with timers around the backend's calls: ``wait_tau`` (the JAX tick's result: sensing, impedance,
events), ``step_control`` (physics + observation copy-out), ``engine`` (``mujoco.rollout``'s
substeps) and ``obs_pass`` (``mujoco_worlds.observe_worlds``: ``mj_forward`` + copy-out, summed
over threads) in rollout mode, ``observe`` (the batch to JAX), ``status``, ``reset``. Values are
microseconds per world control tick; thread-summed entries can exceed wall time.

    python benchmarks/profile_closed_loop.py --scene fr3_boxflip --batch 1024 --parallel rollout
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_sim  # noqa: E402

from cmpjax.sim.backends import make_backend, mujoco_worlds  # noqa: E402


def _timed(acc: dict, key: str, fn, block: bool = False):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        if block:
            jax.block_until_ready(out)
        acc[key] = acc.get(key, 0.0) + time.perf_counter() - t
        return out
    return wrapper


def profile(scene: str, B: int, parallel: str, threads: int, ticks: int) -> dict:
    task = bench_sim._scenes()[scene]
    be = make_backend("mujoco", task, n_threads=threads, parallel=parallel)
    acc: dict = {}
    step = _timed(acc, "step_control", be.step_control)

    def step_control(worlds, ctrl, *rest):
        t = time.perf_counter()
        jax.block_until_ready(ctrl)               # the JAX tick's torques
        acc["wait_tau"] = acc.get("wait_tau", 0.0) + time.perf_counter() - t
        return step(worlds, ctrl, *rest)

    be.step_control = step_control
    for name in ("observe", "status", "reset"):
        setattr(be, name, _timed(acc, name, getattr(be, name), block=name != "reset"))
    observe_worlds = mujoco_worlds.observe_worlds
    if parallel == "rollout":
        be._roll.rollout = _timed(acc, "engine", be._roll.rollout)
        mujoco_worlds.observe_worlds = _timed(acc, "obs_pass", observe_worlds)
    try:
        bench_sim.control_ticks_per_s(be, task, B, ticks)          # compiles
        acc.clear()
        rate, _, n = bench_sim.control_ticks_per_s(be, task, B, ticks)
    finally:
        mujoco_worlds.observe_worlds = observe_worlds
        be.close()
    per = 2 * n * B                        # control_ticks_per_s runs the rollout twice
    return dict(scene=scene, batch=B, parallel=parallel, workers=threads, control_ticks_per_s=rate,
                us_per_world_tick=1e6 / rate, us_per_world_tick_by_call={k: 1e6 * v / per for k, v in acc.items()})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="fr3_boxflip", choices=sorted(bench_sim._scenes()))
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--parallel", default="rollout", choices=("thread", "process", "rollout"))
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument("--device-note", default="")
    a = ap.parse_args()
    row = profile(a.scene, a.batch, a.parallel, a.threads, a.ticks)
    row.update(benchmark="profile_closed_loop", device=jax.default_backend(), device_note=a.device_note,
               cpu_count=os.cpu_count())
    print(json.dumps(row, indent=1))


if __name__ == "__main__":
    main()
