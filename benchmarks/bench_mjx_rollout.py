"""Wall time of a closed-loop expert rollout on the ``mjx`` backend: compile against run.

``experts.run`` (scripted expert, impedance + sensing, ``sim.rollout``'s scanned jit) on a scene,
for each backend mode in ``--modes`` (``bench_mjx_depth.OPTION_SETS``: ``barriers``, ``no_fusion``,
``default``, ``barriers_no_fusion``, passed as the backend's ``level_barriers`` and
``compiler_options``) and each simulated duration in ``--durations``. Each case runs in a fresh process (nothing cached), so its
wall time is compile + run; two durations give both, ``wall = compile + duration * run_s_per_sim_s``,
fitted per mode in the summary. One JSON row per case on stderr, the summary on stdout.

    python benchmarks/bench_mjx_rollout.py           # FR3 BoxFlip, 2 worlds, barriers vs no_fusion (CPU: ~20 min)
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time

from bench_mjx_depth import OPTION_SETS
from timing import run_in_fresh_process


def run_case(scene: str, mode: str, duration: float, batch: int) -> dict:
    import jax
    with contextlib.redirect_stdout(sys.stderr):   # MJX prints a warp notice on import
        from cmpjax.sim import experts
        from cmpjax.sim.backends import make_backend
        from cmpjax.sim.tasks import get_task
    task = get_task(scene)
    compiler_options, barriers = OPTION_SETS[mode]
    be = make_backend("mjx", task, compiler_options=compiler_options or None, level_barriers=barriers)
    phys = task.sample_physics(jax.random.PRNGKey(0), batch)
    t = time.perf_counter()
    res = experts.run(task, "nominal", phys, experts.get_expert(task), duration_s=duration, backend=be)
    jax.block_until_ready(res.log.tcp_pos)
    return dict(scene=scene, mode=mode, duration_s=duration, batch=batch, wall_s=time.perf_counter() - t,
                failed=int(jax.numpy.sum(res.failed)), device=str(jax.devices()[0].device_kind))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="boxflip_fr3")
    ap.add_argument("--modes", default="barriers,no_fusion")
    ap.add_argument("--durations", default="0.2,3.2",
                    help="simulated seconds, comma list (compile time varies ~10%% between processes, so "
                         "spread them for the fit)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per case")
    ap.add_argument("--one", nargs=3, metavar=("SCENE", "MODE", "DURATION"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_case(args.one[0], args.one[1], float(args.one[2]), args.batch)))
        return
    modes = args.modes.split(",")
    if set(modes) - set(OPTION_SETS):
        raise SystemExit(f"unknown mode(s) {sorted(set(modes) - set(OPTION_SETS))}; known: {list(OPTION_SETS)}")
    durations = [float(d) for d in args.durations.split(",")]
    rows = []
    for mode in modes:
        for dur in durations:
            rows.append(run_in_fresh_process([__file__, "--one", args.scene, mode, str(dur), "--batch",
                                              str(args.batch)], args.timeout, mode=mode, duration_s=dur))
    fits = {}
    for mode in modes:
        pts = [(r["duration_s"], r["wall_s"]) for r in rows if r.get("mode") == mode and "wall_s" in r]
        if len({d for d, _ in pts}) >= 2:
            (d0, w0), (d1, w1) = min(pts), max(pts)
            rate = (w1 - w0) / (d1 - d0)
            fits[mode] = dict(compile_s=w0 - rate * d0, run_s_per_sim_s=rate)
    print(json.dumps(dict(benchmark="bench_mjx_rollout", scene=args.scene, batch=args.batch, results=rows,
                          fit=fits), indent=1))


if __name__ == "__main__":
    main()
