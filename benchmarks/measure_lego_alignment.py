"""Where LEGO trials fail: the brick's lateral offset from the post against its insertion depth.

On a finished ``gipd_lego`` run: for every saved evaluation batch (``data/eval_<method>_<condition>.npz``)
the per-trial lateral offset of the brick's cavity opening from the post axis (mm) when the
opening is lowest above the post top (the moment the brick lands or enters), the peak progress
(depth / seat depth) and the outcome, with per-batch counts of trials that land outside the
post's chamfer (``lego.CHAMFER``: the walls then sit on the post top and cannot enter) and the
median offset. The post pose comes from the logged observation (its exact pose, or the camera's
when ``camera.enabled``). Prints ONE JSON object.

    python benchmarks/measure_lego_alignment.py runs/gipd_lego/<ts>
"""
from __future__ import annotations

import argparse
import glob
import json
import os
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

from cmpjax.methods.gipd.episodes import Episodes
from cmpjax.sim.tasks import lego

POST_OBS = slice(7, 10)   # the post's position in Lego.observe: [tcp_pos, tcp_quat, post_pos, post_quat]


def opening_positions(tcp_pos: np.ndarray, tcp_quat: np.ndarray) -> np.ndarray:
    """``(..., 3)`` m: the cavity opening's centre (:meth:`lego.Lego.opening`) from logged TCP poses
    ``tcp_pos (..., 3)``, ``tcp_quat (..., 4)`` wxyz."""
    robot = SimpleNamespace(tcp_pos=jnp.asarray(tcp_pos), tcp_quat=jnp.asarray(tcp_quat))
    return np.asarray(lego.Lego.opening(SimpleNamespace(robot=robot)))


def alignment(eps: Episodes) -> dict:
    """Per-trial lateral offset (mm) at the opening's lowest height above the post top, peak
    progress and outcome, and the batch's counts (see the module docstring)."""
    opening = opening_positions(eps.tcp_pos, eps.tcp_quat)
    post = eps.obs[..., POST_OBS]
    lateral = np.linalg.norm(opening[..., :2] - post[..., :2], axis=-1) * 1e3
    height = opening[..., 2] - (post[..., 2] + lego.POST_H)
    at = np.argmin(np.maximum(height, 0.0) + 1e3 * (height < -lego.SEAT_DEPTH), axis=1)
    lat = lateral[np.arange(len(at)), at]
    outside = lat > lego.CHAMFER * 1e3
    return {"trials": len(at), "successes": int(eps.success.sum()),
            "landed_outside_chamfer": int(outside.sum()),
            "failures_outside_chamfer": int((outside & ~eps.success).sum()),
            "median_lateral_mm": round(float(np.median(lat)), 2),
            "lateral_mm": np.round(lat, 2).tolist(),
            "peak_progress": np.round(eps.progress.max(1), 3).tolist(),
            "outcomes": eps.failure_reasons()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    args = ap.parse_args(argv)
    files = sorted(glob.glob(os.path.join(args.run_dir, "data", "eval_*_*.npz")))
    if not files:
        raise SystemExit(f"{args.run_dir!r} has no evaluation batches (data/eval_<method>_<condition>.npz)")
    out = {"run": os.path.abspath(args.run_dir), "chamfer_mm": lego.CHAMFER * 1e3, "batches": {}}
    for f in files:
        out["batches"][os.path.basename(f)[len("eval_"):-len(".npz")]] = alignment(Episodes.load(f))
    print(json.dumps(out))
    return out


if __name__ == "__main__":  # pragma: no cover
    main()
