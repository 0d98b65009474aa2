"""Simulation throughput: physics world-steps/s and closed-loop control ticks/s, per backend.

Scenes: the BoxFlip task with the floating finger tool (``"boxflip"``) and with the FR3 arm
(``"boxflip_fr3"``, the same fixture on a platform). For each backend and batch size:
  physics: ``step_control`` with a fixed torque (mujoco: includes the per-tick observation copy-out;
           mjx: a jitted ``lax.scan`` of ticks), reported as world physics steps per second;
  closed loop: ``sim.rollout`` with a static impedance target (sensing + impedance + events
           included), reported as world control ticks per second.
Same-run baseline: a bare single-thread C ``mj_step`` loop on one MjData of the same scene.

    python benchmarks/bench_sim.py --quick            # CPU, < 1 min
    python benchmarks/bench_sim.py                    # batches 1 .. 16384; adds mjx if JAX has a GPU
    python benchmarks/bench_sim.py --backends mujoco,mjx --batches 1,256,4096
    python benchmarks/bench_sim.py --backends mujoco --parallel process --threads 16

The ``mujoco`` backend runs once per ``--parallel`` kind: a thread pool (GIL-bound past a few
threads) and worker processes (see ``cmpjax.sim.backends.mujoco``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cmpjax.control import impedance as imp
from cmpjax.sim import rollout as ro
from cmpjax.sim.backends import default_kind, make_backend


def _scenes():
    from cmpjax.sim.tasks import get_task
    return {"tool_boxflip": get_task("boxflip"), "fr3_boxflip": get_task("boxflip_fr3")}


def _physics(task, B):
    return task.sample_physics(jax.random.PRNGKey(0), B)


def baseline_steps_per_s(task, n=4000) -> float:
    m = task.build_spec().compile()
    d = mujoco.MjData(m)
    phys = _physics(task, 1)
    d.qpos[:] = np.asarray(phys.qpos0[0])
    mujoco.mj_forward(m, d)
    d.ctrl[:] = 0.0
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    return n / (time.perf_counter() - t)


def physics_steps_per_s(backend, task, B, ticks) -> float:
    phys = _physics(task, B)
    worlds = backend.reset(phys)
    tau = backend.observe(worlds).robot.bias
    if backend.is_jax:
        run = jax.jit(lambda w: jax.lax.scan(lambda w, _: (backend.step_control(w, tau), None), w, None,
                                             length=ticks)[0], compiler_options=backend.compiler_options)
        jax.block_until_ready(run(worlds))
        t = time.perf_counter()
        jax.block_until_ready(run(worlds))
    else:
        tau = np.asarray(tau)
        backend.step_control(worlds, tau)
        t = time.perf_counter()
        for _ in range(ticks):
            backend.step_control(worlds, tau)
    return B * ticks * task.physics_substeps / (time.perf_counter() - t)


def _hold_policy(policy_state, obs, key):
    return policy_state, ()


def control_ticks_per_s(backend, task, B, ticks) -> tuple[float, float, int]:
    """(world control ticks/s, first-call seconds, ticks run): ``ticks`` rounded to whole policy steps."""
    phys = _physics(task, B)
    ticks_per_policy = int(round(task.policy_dt / task.control_dt))
    duration = max(1, round(ticks / ticks_per_policy)) * task.policy_dt
    obs0 = backend.observe(backend.reset(phys))
    target = (obs0.robot.tcp_pos[0] + jnp.array([0.01, 0.0, 0.0]), obs0.robot.tcp_quat[0])

    def executor(es, plan, obs, wrench, t, key):
        return es, imp.impedance_ref(target[0], target[1], 500.0, 20.0)

    def go():
        return ro.rollout(backend, task, phys, _hold_policy, executor, key=jax.random.PRNGKey(0),
                          impedance_params=imp.impedance_params(task.robot_info, control_dt=task.control_dt),
                          duration_s=duration, log_every=ticks_per_policy)

    t = time.perf_counter()
    jax.block_until_ready(go())          # warm-up (compiles for these shapes)
    first = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(go())
    n_ticks = int(round(duration / task.control_dt))
    return B * n_ticks / (time.perf_counter() - t), first, n_ticks


def _mjx_options(value: str):
    """``--mjx-compiler-options``: "unfused" (resolved when the mjx backend is built, so a
    mujoco-only run never imports MJX) or a JSON dict."""
    return value if value == "unfused" else json.loads(value)


def _barriers(value: str):
    """``--mjx-level-barriers``: "auto", "on" or "off"."""
    choices = {"auto": "auto", "on": True, "off": False}
    if value not in choices:
        raise argparse.ArgumentTypeError(f"must be one of {sorted(choices)}, got {value!r}")
    return choices[value]


def _mjx_backend_options(value):
    if value == "unfused":
        from cmpjax.sim.backends.mjx import DEEP_TREE_OPTIONS
        return DEEP_TREE_OPTIONS
    return value or None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small CPU run (< 1 min)")
    ap.add_argument("--backends", default=None, help="comma list of mujoco,mjx (default: mujoco, + mjx on GPU)")
    ap.add_argument("--batches", default=None, help="comma list of batch sizes")
    ap.add_argument("--scenes", default=None, help="comma list of scenes (default: all)")
    ap.add_argument("--threads", type=int, default=None, help="mujoco backend workers (default: all cores)")
    ap.add_argument("--parallel", default="thread,process",
                    help="comma list of the mujoco backend's worker kinds: thread, process (default both)")
    ap.add_argument("--mujoco-ticks", type=int, default=None,
                    help="world control ticks per mujoco-backend measurement (default 400000, quick 2000); "
                         "the batch's ticks are cut to fit, never below one policy step")
    ap.add_argument("--mjx-compiler-options", default="{}", type=_mjx_options,
                    help='XLA options for the mjx backend and its rollout: JSON (default \'{}\', XLA\'s '
                         'defaults) or "unfused" (DEEP_TREE_OPTIONS, see bench_mjx_depth.py)')
    ap.add_argument("--mjx-level-barriers", default="auto", type=_barriers,
                    help='the mjx backend\'s level_barriers: auto (default: on for deep trees), on, off')
    args = ap.parse_args()
    backends = args.backends.split(",") if args.backends else (["mujoco", "mjx"] if default_kind() == "mjx" else ["mujoco"])
    if args.batches:
        batches = [int(b) for b in args.batches.split(",")]
    else:
        batches = [1, 32] if args.quick else [1, 16, 256, 1024, 4096, 16384]
    mujoco_ticks = args.mujoco_ticks or (2_000 if args.quick else 400_000)
    phys_ticks = 20 if args.quick else 50
    loop_ticks = 50 if args.quick else 100
    dev = jax.devices()[0]
    out = dict(benchmark="bench_sim", device=getattr(dev, "device_kind", str(dev)), platform=dev.platform,
               cpu_count=os.cpu_count(), quick=args.quick, batches=batches, results=[], baseline={})
    scenes = _scenes()
    if args.scenes:
        unknown = set(args.scenes.split(",")) - set(scenes)
        if unknown:
            raise SystemExit(f"unknown scene(s) {sorted(unknown)}; known: {sorted(scenes)}")
        scenes = {k: v for k, v in scenes.items() if k in args.scenes.split(",")}
    for name, task in scenes.items():
        base = baseline_steps_per_s(task, 1000 if args.quick else 5000)
        out["baseline"][name] = dict(what="bare single-thread C mj_step loop", steps_per_s=base)
        runs = [(k, p) for k in backends for p in (args.parallel.split(",") if k == "mujoco" else [None])]
        for kind, parallel in runs:
            kw = (dict(n_threads=args.threads, parallel=parallel) if kind == "mujoco"
                  else dict(compiler_options=_mjx_backend_options(args.mjx_compiler_options),
                            level_barriers=args.mjx_level_barriers))
            be = make_backend(kind, task, **kw)
            for B in batches:
                if kind == "mujoco" and B * loop_ticks > mujoco_ticks:
                    loop = max(task.physics_substeps, mujoco_ticks // B)
                else:
                    loop = loop_ticks
                sps = physics_steps_per_s(be, task, B, max(2, min(phys_ticks, loop)))
                tps, first, n_ticks = control_ticks_per_s(be, task, B, loop)
                row = dict(scene=name, backend=kind, parallel=parallel, workers=getattr(be, "n_threads", None),
                           compiler_options=getattr(be, "compiler_options", None),
                           level_barriers=getattr(be, "level_barriers", None), batch=B, physics_steps_per_s=sps,
                           control_ticks_per_s=tps, closed_loop_ticks=n_ticks, ratio_physics_vs_baseline=sps / base,
                           closed_loop_first_call_s=first, substeps=task.physics_substeps,
                           control_dt=task.control_dt)
                out["results"].append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)   # progress (survives a time limit)
            be.close()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
