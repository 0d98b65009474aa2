"""Where GIPD's command comes from in closed loop: the nominal plan against the executor's correction.

On a finished GIPD run: its saved GIPD policy on the first ``--n`` worlds of the run's own
evaluation key for ``--condition`` (the worlds of its Tables III-IV; a diagnostic, never a way to
choose anything). Eq. 20 splits the commanded position into the nominal ``p0`` and the correction
``rho n``; per episode the JSON gives the outcome, the peak task progress, the peak contact force
along the push (``-wrench . n``, N), the time the correction sits at ``rho_max``, and at
``--frames`` evenly spaced instants (s): progress, the nominal's and the correction's offsets
from the measured TCP (mm, x and z in the base frame), n, the gate and the commanded stiffness
along x and z (N/m). Prints ONE JSON object.

    python benchmarks/measure_gipd_correction.py runs/gipd_boxflip/<ts> [--condition heavy] [--n 4] [--frames 12]
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from cmpjax.control import admittance
from cmpjax.harness import config as hconfig
from cmpjax.io import compile_cache
from cmpjax.methods.gipd import pipeline
from cmpjax.methods.gipd.config import GIPDConfig


def summarise(eps, rho_max: float, frames: int) -> list[dict]:
    """Per-episode summary of :class:`~cmpjax.methods.gipd.episodes.Episodes` with the executor's
    ``nominal_pos`` and ``direction`` (see the module docstring)."""
    T = eps.progress.shape[1]
    idx = np.linspace(0, T - 1, frames).astype(int)
    push, at_max = eps.push_along_direction(), eps.at_rho_max(rho_max)
    lead = (eps.nominal_pos - eps.tcp_pos) * 1e3
    corr = (eps.ref_pos - eps.nominal_pos) * 1e3
    r = lambda x, d=1: np.round(np.asarray(x, np.float64), d).tolist()
    out = []
    for e, outcome in enumerate(eps.failure_reasons()):
        out.append({"outcome": outcome, "peak_progress": round(float(eps.progress[e].max()), 3),
                    "peak_push_N": round(float(push[e].max()), 2),
                    "at_rho_max_share": round(float(at_max[e]), 3),
                    "t_s": r(idx * eps.log_dt, 2), "progress": r(eps.progress[e, idx], 3),
                    "nominal_minus_tcp_x_mm": r(lead[e, idx, 0]), "nominal_minus_tcp_z_mm": r(lead[e, idx, 2]),
                    "correction_x_mm": r(corr[e, idx, 0]), "correction_z_mm": r(corr[e, idx, 2]),
                    "n_x": r(eps.direction[e, idx, 0], 2), "n_z": r(eps.direction[e, idx, 2], 2),
                    "gate": r(eps.gate[e, idx], 0), "K_xx": r(eps.ref_K[e, idx, 0, 0], 0),
                    "K_zz": r(eps.ref_K[e, idx, 2, 2], 0)})
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--condition", default="challenging", help="nominal or the task's challenging condition")
    ap.add_argument("--n", type=int, default=4, help="evaluation worlds (the first n of the run's)")
    ap.add_argument("--frames", type=int, default=12, help="instants per episode in the JSON")
    args = ap.parse_args(argv)
    if not os.path.exists(os.path.join(args.run_dir, "data", "policy_gipd")):
        raise SystemExit(f"{args.run_dir!r} has no trained GIPD policy (data/policy_gipd)")
    if args.n < 1 or args.frames < 2:
        raise SystemExit(f"--n must be >= 1 and --frames >= 2, got {args.n} and {args.frames}")
    cfg = hconfig.load_saved(GIPDConfig, os.path.join(args.run_dir, "config.yaml"))
    compile_cache.enable()
    ctx = pipeline.Context(cfg, args.run_dir, lambda m: None)
    cond = ctx.challenging if args.condition == "challenging" else args.condition
    eps = pipeline.evaluate(ctx, "gipd", cond, args.n, pipeline.load_method(ctx, "gipd"))
    rho_max = float(admittance.DEFAULTS["rho_max"] if cfg.executor.rho_max is None else cfg.executor.rho_max)
    out = {"run": os.path.abspath(args.run_dir), "task": cfg.task, "condition": cond, "rho_max_m": rho_max,
           "episodes": summarise(eps, rho_max, args.frames)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":  # pragma: no cover
    main()
