"""Share of trials where DIRECT REPLAY of a recorded expert demonstration fails (GIPD Sec. III-A).

For each task: record N expert demonstrations (privileged scripted experts, nominal condition),
then replay each recorded TCP pose trajectory with a stiff isotropic impedance (``experts.Replay``,
no force feedback):

* ``same``: in the very world it was recorded in (identical initial conditions): isolates what the
  pose alone lacks (force).
* ``fresh``: in a new trial drawn from the task's nominal reset distribution (the object is placed
  again, as on the real robot): the failure that the GIPD curriculum learns from.

A replay failure is the task's physical success test failing; each failure is attributed to its
first persistent event (contact_lost, stall, jam, slip; "no_contact" if the tool never touched the
object, "none" if no event fired). Prints ONE JSON
object. ``--quick``: 3 worlds per task. ``--camera``: the expert sees the objects through the GIPD
experiment's default camera (``cmpjax.sim.camera``, ``camera.*`` of ``GIPDConfig``; the replay
reads no object state); ``--privileged`` with it: the expert sees the truth, as in the demos stage.

    python benchmarks/measure_replay_failure.py [--quick] [--n 16] [--tasks boxflip,mcb,lego] [--camera]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from cmpjax.methods.gipd.config import CameraConfig
from cmpjax.sim import camera, experts
from cmpjax.sim.tasks import TASKS, get_task

EVENTS = ("contact_lost", "stall", "jam", "slip")


def _first_events(events, fail_mask):
    """Counts of the first persistent event per failed world ("no_contact": the tool never touched
    the object; "none": touched, but no event fired)."""
    counts = {k: 0 for k in EVENTS + ("no_contact", "none")}
    touched = np.asarray(events.contact).any(1)
    first = {k: np.where(np.asarray(getattr(events, k)).any(1), np.asarray(getattr(events, k)).argmax(1), 1 << 30)
             for k in EVENTS}
    for i in np.flatnonzero(fail_mask):
        t = {k: first[k][i] for k in EVENTS}
        k = min(t, key=t.get)
        counts[k if t[k] < (1 << 30) else ("none" if touched[i] else "no_contact")] += 1
    return counts


def measure(name: str, n: int, seed: int = 0, use_camera: bool = False, privileged: bool = False) -> dict:
    task = get_task(name)
    out = {"task": name, "n": n}
    t0 = time.perf_counter()
    phys = task.sample_physics(jax.random.PRNGKey(seed), n, "nominal")
    cam = None
    if use_camera:
        c = dataclasses.asdict(CameraConfig())
        c.pop("enabled")
        cam = camera.camera_params(control_dt=task.control_dt, **c)
        out["camera"], out["privileged"] = c, privileged
    demo = experts.run(task, "nominal", phys, experts.get_expert(task), camera=cam, privileged=privileged)
    ok = np.asarray(demo.success)
    out["expert_success"] = float(ok.mean())
    rec = experts.recording(demo)
    rp = experts.Replay()
    same = experts.run(task, "nominal", phys, rp, state0=rp.init_state(rec))
    fresh_phys = task.sample_physics(jax.random.PRNGKey(seed + 1000), n, "nominal")
    fresh = experts.run(task, "nominal", fresh_phys, rp, state0=rp.init_state(rec))
    for label, res in (("same", same), ("fresh", fresh)):
        fail = ok & ~np.asarray(res.success)
        out[f"replay_{label}_fail_share"] = float(fail.sum() / max(ok.sum(), 1))
        out[f"replay_{label}_first_event"] = _first_events(res.log.events, fail)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--tasks", default=",".join(TASKS.names(paper="gipd")))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--camera", action="store_true", help="the expert sees the objects through the default camera")
    ap.add_argument("--privileged", action="store_true", help="with --camera: the expert sees the true state")
    a = ap.parse_args()
    n = 3 if a.quick else a.n
    dev = jax.devices()[0]
    res = {"device": getattr(dev, "device_kind", dev.platform), "platform": dev.platform, "backend": "mujoco",
           "replay": {"k_pos_N_per_m": experts.Replay().k_pos, "k_rot_Nm_per_rad": experts.Replay().k_rot},
           "tasks": [measure(t, n, a.seed, a.camera, a.privileged) for t in a.tasks.split(",")]}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
