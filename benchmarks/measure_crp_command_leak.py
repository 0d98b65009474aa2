"""How much of the previous command a CRP observation gives away (a causal-confusion check).

The hand's position actuators are the PD law of CRP eq. 26. At rest, the motor torque is
``K_p (q_cmd - q)``, and the current is that torque through the torque constant (eq. 19). So
``q + k_tau (I - I0) / K_p`` recovers the command sent one tick earlier from this tick's position
and current. A policy that observes currents can therefore copy its own last command and learn only
the small per-tick change, which is the copycat shortcut of imitation learning from observation
histories. From positions alone the command is not recoverable.

For a finished CRP run's demonstrations, this prints ONE JSON object with:
- the R^2 and rms error of the previous hand command predicted from
  - ``q`` alone (per-joint least squares),
  - ``q`` and ``I`` (least squares),
  - the PD statics;
- the mean per-tick change of the command.

    python benchmarks/measure_crp_command_leak.py RUN      # a runs/crp_grasp/<ts> or crp_bottle folder
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np


def main(run: str) -> dict:
    from cmpjax.harness import config as hconfig
    from cmpjax.io.runs import load_npz
    from cmpjax.methods.crp import pipeline
    from cmpjax.methods.crp.config import CRPConfig
    from cmpjax.sim import hand

    cfg = hconfig.load_saved(CRPConfig, os.path.join(run, "config.yaml"))
    info = hand.hand_info(cfg.mount)
    d = load_npz(os.path.join(run, "data", "demos.npz"))
    h = info.hand
    q, I, c = (np.asarray(d[k], float) for k in ("q", "current", "ctrl"))
    prev, qn, In = c[:, :-1, h], q[:, 1:, h], I[:, 1:]
    kp, _ = hand.HandParams().joint_gains()
    p = pipeline.current_params(noise_std=cfg.sensor.noise_std)
    y = prev.ravel()

    def score(pred):
        res = y - pred
        return {"r2": float(1 - (res ** 2).sum() / ((y - y.mean()) ** 2).sum()), "rms_rad": float(np.sqrt((res ** 2).mean()))}

    out = {"run": run, "task": cfg.task, "demos": int(q.shape[0])}
    for name, cols in (("from_q", [qn.ravel()]), ("from_q_and_current", [qn.ravel(), In.ravel()])):
        X = np.stack(cols + [np.ones(y.size)], 1)
        w, *_ = np.linalg.lstsq(X, y, rcond=None)
        out[name] = score(X @ w)
    out["from_pd_statics"] = score((qn + (In - np.asarray(p.I0)) * float(p.k_tau) / kp).ravel())
    out["mean_command_change_per_tick_rad"] = float(np.abs(c[:, 1:, h] - c[:, :-1, h]).mean())
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    print(json.dumps(main(sys.argv[1]), indent=1))
