"""MJX step time against kinematic-tree depth, with and without XLA's fusion passes.

Why: an FR3 scene (tree depth 9: world > link0 > link1..7 > tool) steps ~28x slower than the
floating-tool scene (depth 2) on CPU MJX over 2 worlds, ~200x unbatched, and ``mjx.kinematics`` is
where the time goes. Each tree level's
body pose is built from its parent's pose; XLA's fusion inlines each level into the next and
re-evaluates the shared parent values once per use, so the work grows exponentially with depth.

Cases (each in a fresh subprocess under ``--timeout`` seconds, so one blow-up does not stop the
rest): a plain chain of ``n`` hinge bodies (``mjx.kinematics`` only, and a full ``mjx.step``) and
the tasks' BoxFlip scenes (``mjx.step``), vmapped over ``--batch`` worlds, for each mode in
``--options``: ``default`` (XLA's), ``no_fusion`` (``DEEP_TREE_OPTIONS``) and ``barriers``
(``tree_level_barriers``: an optimization barrier per tree level, fusion on) and
``barriers_no_fusion`` (both). Prints one JSON row
per case (stderr, as they finish) and a summary (stdout).

    python benchmarks/bench_mjx_depth.py --depths 4,7,9 --batch 1   # CPU, a few minutes
    python benchmarks/bench_mjx_depth.py --batch 1024               # GPU
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time

from timing import run_in_fresh_process

with contextlib.redirect_stdout(sys.stderr):   # MJX prints a warp notice on import: keep stdout JSON
    from cmpjax.sim.backends.mjx import DEEP_TREE_OPTIONS, tree_depth, tree_level_barriers

OPTION_SETS = {"default": ({}, False), "no_fusion": (DEEP_TREE_OPTIONS, False), "barriers": ({}, True),
               "barriers_no_fusion": (DEEP_TREE_OPTIONS, True)}


def chain_xml(n: int) -> str:
    """MJCF of ``n`` hinge bodies in series (tree depth ``n``), each with a capsule."""
    bodies = "".join('<body pos="0 0 .1"><joint type="hinge" axis="0 1 0"/>'
                     '<geom type="capsule" size=".02" fromto="0 0 0 0 0 .1"/>' for _ in range(n))
    return f"<mujoco><worldbody>{bodies}{'</body>' * n}</worldbody></mujoco>"


def _model(case: str):
    import mujoco
    if case.startswith("chain"):
        return mujoco.MjModel.from_xml_string(chain_xml(int(case.split(":")[1])))
    from cmpjax.sim.tasks import get_task
    return get_task(case).build_spec().compile()


def run_case(case: str, fn: str, opts: str, batch: int, reps: int) -> dict:
    """Compile and time ``fn`` ("kinematics" or "step") of ``case`` in this process."""
    import jax
    import mujoco
    from mujoco import mjx
    from mujoco.mjx._src import smooth
    m = _model(case)
    mx = mjx.put_model(m)
    d = mjx.make_data(mx)
    f = {"kinematics": smooth.kinematics, "step": mjx.step}[fn]
    compiler_options, barriers = OPTION_SETS[opts]

    def one(dd):
        with tree_level_barriers(barriers):
            return f(mx, dd)

    batched = jax.vmap(one)
    dB = jax.tree_util.tree_map(lambda a: jax.numpy.broadcast_to(a, (batch,) + a.shape), d)
    t = time.perf_counter()
    comp = jax.jit(batched, compiler_options=compiler_options).lower(dB).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(comp(dB))
    t = time.perf_counter()
    for _ in range(reps):
        out = comp(dB)
    jax.block_until_ready(out)
    dt = (time.perf_counter() - t) / reps
    depth = tree_depth(m)
    return dict(case=case, fn=fn, options=opts, batch=batch, tree_depth=depth, nbody=m.nbody,
                compile_s=compile_s, call_s=dt, world_calls_per_s=batch / dt,
                device=str(jax.devices()[0].device_kind), mujoco=mujoco.__version__, jax=jax.__version__)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--depths", default="2,4,6,7,8,9")
    ap.add_argument("--scenes", default="boxflip,boxflip_fr3")
    ap.add_argument("--options", default=",".join(OPTION_SETS))
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per case (compile + run)")
    ap.add_argument("--one", nargs=3, metavar=("CASE", "FN", "OPTS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_case(*args.one, args.batch, args.reps)))
        return
    unknown = set(args.options.split(",")) - set(OPTION_SETS)
    if unknown:
        raise SystemExit(f"unknown option set(s) {sorted(unknown)}; known: {sorted(OPTION_SETS)}")
    cases = [(f"chain:{n}", fn) for n in map(int, filter(None, args.depths.split(","))) for fn in ("kinematics", "step")]
    cases += [(s, "step") for s in args.scenes.split(",") if s]
    rows = []
    for case, fn in cases:
        for opts in args.options.split(","):
            rows.append(run_in_fresh_process([__file__, "--one", case, fn, opts, "--batch", str(args.batch),
                                              "--reps", str(args.reps)], args.timeout,
                                             case=case, fn=fn, options=opts, batch=args.batch))
    print(json.dumps(dict(benchmark="bench_mjx_depth", batch=args.batch, results=rows), indent=1))


if __name__ == "__main__":
    main()
