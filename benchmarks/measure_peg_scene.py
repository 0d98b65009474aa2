"""Does the peg-in-hole scene discriminate? (uMPC-ART Table 1 scene, ``sim/tasks/assembly.py``.)

For each peg and condition, N worlds as one batch per controller (C engine):

* ``expert``: the privileged insertion aimed at the TRUE hole (the demonstrator);
* ``blind``: the same insertion aimed at the KNOWN goal (what a method without search is told);
* ``hold``: do nothing.

Reports successes k/N, the outcome counts and each batch's wall time ``wall_s`` (its compile
included). Prints ONE JSON object.

    python benchmarks/measure_peg_scene.py [--n 16] [--pegs cyl8,cyl12,cyl16] [--seed 0]
"""
from __future__ import annotations

import argparse
import collections
import json
import time

import jax

from cmpjax.sim import experts
from cmpjax.sim.tasks import get_task


def _run(task, condition, phys, which):
    ex = experts.PegExpert(task) if which != "hold" else experts.Hold()
    obs0 = experts.initial_obs(task, condition, phys)
    s0 = jax.vmap(ex.init_at)(obs0, task.known_goal(phys)) if which == "blind" else jax.vmap(ex.init)(obs0)
    t = time.perf_counter()
    res = experts.run(task, condition, phys, ex, state0=s0)
    wall = time.perf_counter() - t
    ok, names = task.trial_outcomes(res)
    return dict(success=int(ok.sum()), n=int(ok.size), outcomes=dict(collections.Counter(names)), wall_s=round(wall, 2))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--pegs", default="cyl8,cyl12,cyl16")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out = {"n": a.n, "seed": a.seed, "cells": {}}
    for peg in a.pegs.split(","):
        task = get_task(f"peg_{peg}")
        for condition in ("nominal", "uncertain"):
            phys = task.sample_physics(jax.random.PRNGKey(a.seed), a.n, condition)
            out["cells"][f"{peg}/{condition}"] = {w: _run(task, condition, phys, w) for w in ("expert", "blind", "hold")}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
