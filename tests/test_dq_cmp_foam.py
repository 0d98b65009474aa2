"""End-to-end test of experiments/dq_cmp_foam.py (the bimanual task) on a tiny configuration: two
arms, each with its own DQ-DMP, wrench primitives and GP, in one batched rollout.

The physics claim tested is Fig. 6's on the foam: the bent strip pushes the grippers apart with
~5 N, so a 50 N/m controller without feed-forward lets its ends out by ~3 cm, onto the box's
rim (11 mm clearance per side), while with each arm's GP-predicted primitive both ends go in.
"""
import json

import numpy as np
import pytest

from cmpjax.io.runs import load_npz
from cmpjax.methods.dq_cmp import experiment
from conftest import tiny_run

# Batches of 1 world (the demonstration, the generalization replay) and of 2 (the training replays;
# 2 methods x 1 stiffness x 1 pose) share compiled programs.
TINY = ["eval.poses=1", "eval.k_w=[50]", "eval.conditions=[nominal]", "eval.generalization_poses=1",
        "record.train_poses=2", "gp.steps=20", "n_threads=1", "eval.clips=false"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return tiny_run(tmp_path_factory, experiment.experiment("foam"), TINY)


def test_bimanual_run_outputs_per_arm_and_fig6_claim(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["demo"]["success"] and m["record"]["success"] == 2
    cell = m["eval"]["nominal"]["cells"]["k_w=50"]
    assert cell["dq_dmp"]["success"] == 0 and cell["dq_dmp"]["reasons"] == {"not_inserted": 1}
    assert cell["dq_cmp"]["success"] == 1
    d = run_dir / "data"
    rec, dmp, ev = load_npz(d / "record.npz"), load_npz(d / "dmp.npz"), load_npz(d / "eval_nominal.npz")
    assert rec["weights"].shape[:3] == (2, 2, 6) and rec["wrench"].shape[2:] == (2, 6)
    assert dmp["weights"].shape[0] == 2 and ev["tcp_pos"].shape[2:] == (2, 3)
    # Newton at rest (the stiff replays' last 0.2 s): the sensed forces on the two arms sum to the
    # strip's weight (the environment's wrench on the robots), and the bent strip pushes them apart.
    from cmpjax.sim.tasks import foam
    w = rec["wrench"][:, -20:].mean(1)                                       # (poses, arm, 6)
    weight = foam.N_SEG * foam.SEG_MASS * 9.81
    np.testing.assert_allclose(w[:, :, :3].sum(1), np.tile([0.0, 0.0, -weight], (2, 1)), atol=0.15)
    assert (w[:, 0, 1] < -2.0).all() and (w[:, 1, 1] > 2.0).all()
    names = m["record"]["outcomes"]
    assert names == {"success": 2}
    # Each arm's feed-forward opposes its own sensed wrench (the right arm pulls inward).
    dq_cmp = ev["method"] == "dq_cmp"
    ff_y, sensed_y = ev["ff"][dq_cmp][:, -1, :, 1], ev["wrench"][dq_cmp][:, -1, :, 1]
    assert (np.sign(ff_y) == -np.sign(sensed_y)).all()
    for name in ("fig5_wrench_primitive.png", "fig9_10_generalization.png", "tables.md"):
        assert (run_dir / name).is_file(), name
