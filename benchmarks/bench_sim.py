"""Simulation throughput: physics world-steps/s and closed-loop control ticks/s, per backend.

Scenes: the BoxFlip task with the floating finger tool (``"boxflip"``) and with the FR3 arm
(``"boxflip_fr3"``, the same fixture on a platform). For each backend and batch size:
  physics: ``step_control`` with a fixed torque (mujoco: includes the per-tick observation copy-out;
           mjx: a jitted ``lax.scan`` of ticks), reported as world physics steps per second;
  closed loop: ``sim.rollout`` with a static impedance target (sensing + impedance + events
           included), reported as world control ticks per second.
Same-run baselines (the bare engine, physics only, same scene and substeps):
  ``baseline``: a single-thread C ``mj_step`` loop on one MjData;
  ``engine`` rows per batch and worker count W: ``mujoco.rollout`` (W threads, GIL released) stepping
      the B worlds' ``substeps`` per call with a constant torque, its state fed back tick after tick
      ("engine_rollout"), and W Python threads each running a plain ``mj_step`` loop on its own
      MjData for its share of the B worlds' steps ("engine_mj_step_threads", no state swapping).
  Every backend row carries ``ratio_closed_loop_vs_engine_rollout`` (closed-loop control ticks/s
  over the engine's ticks/s at the same batch and W) and ``ratio_closed_loop_vs_engine_threads``.

    python benchmarks/bench_sim.py --quick            # CPU, < 1 min
    python benchmarks/bench_sim.py                    # batches 1 .. 16384; adds mjx if JAX has a GPU
    python benchmarks/bench_sim.py --backends mujoco,mjx --batches 1,256,4096
    python benchmarks/bench_sim.py --backends mujoco --parallel process --threads 16
    python benchmarks/bench_sim.py --parallel thread,process,rollout --batches 64,256,1024 \
        --mujoco-ticks 20000 --device-note "2-core CPU, busy"

The ``mujoco`` backend runs once per ``--parallel`` kind: a thread pool (GIL-bound past a few
threads), worker processes, and ``rollout`` (``mujoco.rollout`` substeps in C, then the observation
pass; see ``cmpjax.sim.backends.mujoco``), and its closed loop once per ``--pipeline`` setting:
plain, and pipelined (``sim.rollout(pipeline=True)``: one half of the batch steps while the other
half's controls are computed), the pipelined row with ``ratio_pipelined_vs_plain``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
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


def _hold_torque(task, phys) -> tuple:
    """(model, (B, nstate) FULLPHYSICS initial states, (B, nu) ctrl): every world at its ``qpos0``,
    the robot actuators at the gravity-compensating bias torque of that pose (as ``physics_steps_per_s``)."""
    from cmpjax.sim.backends.common import scene_index
    m = task.build_spec().compile()
    idx = scene_index(m, tuple(task.robot_infos), task.sensors)
    d = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    qpos0 = np.asarray(phys.qpos0, np.float64)
    B = qpos0.shape[0]
    state = np.zeros((B, mujoco.mj_stateSize(m, spec)))
    ctrl = np.zeros((B, m.nu))
    for i in range(B):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos0[i]
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, state[i], spec)
        ctrl[i, idx.arm_act] = (d.qfrc_bias - d.qfrc_gravcomp)[idx.arm_dadr]
    return m, state, ctrl


def engine_rollout_ticks_per_s(task, B, nthread, ticks) -> float:
    """World control ticks/s of bare ``mujoco.rollout``: ``ticks`` calls of B worlds x ``substeps``
    steps under a constant torque, each call starting from the last one's final states."""
    m, state, ctrl = _hold_torque(task, _physics(task, B))
    n = task.physics_substeps
    datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
    control = ctrl[:, None, :]
    out_s = np.zeros((B, n, state.shape[1]))
    out_d = np.zeros((B, n, m.nsensordata))
    with mujoco.rollout.Rollout(nthread=nthread if nthread > 1 else 0) as pool:
        def tick(st):
            pool.rollout(m, datas, st, control, nstep=n, state=out_s, sensordata=out_d)
            return np.array(out_s[:, -1])
        st = tick(state)
        t = time.perf_counter()
        for _ in range(ticks):
            st = tick(st)
        return B * ticks / (time.perf_counter() - t)


def engine_threads_ticks_per_s(task, B, nthread, ticks) -> float:
    """World control ticks/s of ``nthread`` Python threads each running a plain ``mj_step`` loop
    (one MjData, no state swapping, MuJoCo releases the GIL inside ``mj_step``) for its share of
    the ``B * ticks * substeps`` steps."""
    m, state, ctrl = _hold_torque(task, _physics(task, 1))
    steps = B * ticks * task.physics_substeps
    shares = [len(s) for s in np.array_split(np.arange(steps), max(1, nthread))]

    def loop(k):
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, state[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        d.ctrl[:] = ctrl[0]
        for _ in range(k):
            mujoco.mj_step(m, d)

    threads = [threading.Thread(target=loop, args=(k,)) for k in shares]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return B * ticks / (time.perf_counter() - t)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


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


def control_ticks_per_s(backend, task, B, ticks, pipeline=None) -> tuple[float, float, int]:
    """(world control ticks/s, first-call seconds, ticks run): ``ticks`` rounded to whole policy
    steps; ``pipeline`` as ``sim.rollout.rollout``'s (the C backend's halves overlapping)."""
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
                          duration_s=duration, log_every=ticks_per_policy, pipeline=pipeline)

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
    ap.add_argument("--parallel", default="thread,process,rollout",
                    help="comma list of the mujoco backend's worker kinds: thread, process, rollout (default all)")
    ap.add_argument("--pipeline", default="off,on",
                    help="comma list of the closed loop's pipelining on the mujoco backend (sim.rollout's "
                         "pipeline=): off, on (even batches only); default both, each its own row")
    ap.add_argument("--device-note", default="", help='free text naming the machine, e.g. "2-core CPU, busy"')
    ap.add_argument("--engine-ticks", type=int, default=None,
                    help="world control ticks per bare-engine measurement (default: as --mujoco-ticks)")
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
               device_note=args.device_note, cpu_model=_cpu_model(), cpu_count=os.cpu_count(),
               load_avg_start=os.getloadavg(), mujoco=mujoco.__version__, jax=jax.__version__,
               quick=args.quick, batches=batches, results=[], engine=[], baseline={})
    engine_ticks = args.engine_ticks or mujoco_ticks
    choices = {"off": False, "on": True}
    if not set(args.pipeline.split(",")) <= set(choices):
        raise SystemExit(f"--pipeline takes a comma list of {sorted(choices)}, got {args.pipeline!r}")
    pipes = [choices[v] for v in args.pipeline.split(",")]
    scenes = _scenes()
    if args.scenes:
        unknown = set(args.scenes.split(",")) - set(scenes)
        if unknown:
            raise SystemExit(f"unknown scene(s) {sorted(unknown)}; known: {sorted(scenes)}")
        scenes = {k: v for k, v in scenes.items() if k in args.scenes.split(",")}
    for name, task in scenes.items():
        base = baseline_steps_per_s(task, 1000 if args.quick else 5000)
        out["baseline"][name] = dict(what="bare single-thread C mj_step loop", steps_per_s=base)
        workers = max(1, int(args.threads or os.environ.get("CMPJAX_MUJOCO_THREADS") or os.cpu_count() or 1))
        engine = {}
        for B in batches:
            et = max(2, engine_ticks // B)
            roll = engine_rollout_ticks_per_s(task, B, workers, et)
            thr = engine_threads_ticks_per_s(task, B, workers, et)
            engine[B] = (roll, thr)
            row = dict(scene=name, backend="engine", workers=workers, batch=B, ticks=et,
                       substeps=task.physics_substeps, engine_rollout_ticks_per_s=roll,
                       engine_rollout_steps_per_s=roll * task.physics_substeps,
                       engine_mj_step_threads_ticks_per_s=thr,
                       engine_mj_step_threads_steps_per_s=thr * task.physics_substeps,
                       ratio_rollout_vs_single_thread_baseline=roll * task.physics_substeps / base)
            out["engine"].append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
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
                plain = None
                for pipe in (pipes if kind == "mujoco" and B % 2 == 0 else [False]):
                    tps, first, n_ticks = control_ticks_per_s(be, task, B, loop, pipeline=pipe)
                    row = dict(scene=name, backend=kind, parallel=parallel, workers=getattr(be, "n_threads", None),
                               pipeline=pipe, compiler_options=getattr(be, "compiler_options", None),
                               level_barriers=getattr(be, "level_barriers", None), batch=B,
                               physics_steps_per_s=sps, control_ticks_per_s=tps, closed_loop_ticks=n_ticks,
                               ratio_physics_vs_baseline=sps / base, closed_loop_first_call_s=first,
                               substeps=task.physics_substeps, control_dt=task.control_dt)
                    if B in engine:
                        row.update(ratio_closed_loop_vs_engine_rollout=tps / engine[B][0],
                                   ratio_closed_loop_vs_engine_threads=tps / engine[B][1],
                                   ratio_physics_vs_engine_rollout=sps / (engine[B][0] * task.physics_substeps))
                    if pipe and plain:
                        row["ratio_pipelined_vs_plain"] = tps / plain
                    plain = tps if not pipe else plain
                    out["results"].append(row)
                    print(json.dumps(row), file=sys.stderr, flush=True)   # progress (survives a time limit)
            be.close()
    out["load_avg_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
