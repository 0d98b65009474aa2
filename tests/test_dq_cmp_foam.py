"""End-to-end test of experiments/dq_cmp_foam.py (the bimanual task) on a tiny configuration: two
arms, each with its own DQ-DMP, wrench primitives and GP, in one batched rollout.

The physics claim tested is Fig. 6's on the foam: the bent strip pushes the grippers apart with
~5 N, so a 50 N/m controller without feed-forward lets its ends out by ~3 cm, onto the box's
rim (11 mm clearance per side), while with each arm's GP-predicted primitive both ends go in.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from cmpjax.io.runs import load_npz
from cmpjax.methods.dq_cmp import experiment

# Training and generalization replays are batches of 2; the evaluation 2 methods x 1 stiffness x 2 poses.
TINY = ["eval.poses=2", "eval.k_w=[50]", "eval.conditions=[nominal]", "eval.generalization_poses=2",
        "record.train_poses=2", "gp.steps=20", "parallel=thread", "eval.clips=false"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from cmpjax.harness import cli
    out = tmp_path_factory.mktemp("runs")
    return Path(cli.main(experiment.experiment("foam"), ["--out", str(out), *TINY]))


def test_bimanual_run_outputs_per_arm_and_fig6_claim(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["demo"]["success"] and m["record"]["success"] == 2
    cell = m["eval"]["nominal"]["cells"]["k_w=50"]
    assert cell["dq_dmp"]["success"] == 0 and cell["dq_dmp"]["reasons"] == {"not_inserted": 2}
    assert cell["dq_cmp"]["success"] == 2
    d = run_dir / "data"
    rec, dmp, ev = load_npz(d / "record.npz"), load_npz(d / "dmp.npz"), load_npz(d / "eval_nominal.npz")
    assert rec["weights"].shape[:3] == (2, 2, 6) and rec["wrench"].shape[2:] == (2, 6)
    assert dmp["weights"].shape[0] == 2 and ev["tcp_pos"].shape[2:] == (2, 3)
    # The two arms' primitives mirror each other: the strip pushes them apart along y.
    wy = rec["wrench"][0, -1, :, 1]
    assert wy[0] < -2.0 and wy[1] > 2.0
    # Each arm's feed-forward opposes its own sensed wrench (the right arm pulls inward).
    dq_cmp = ev["method"] == "dq_cmp"
    ff_y, sensed_y = ev["ff"][dq_cmp][:, -1, :, 1], ev["wrench"][dq_cmp][:, -1, :, 1]
    assert (np.sign(ff_y) == -np.sign(sensed_y)).all()
    for name in ("fig5_wrench_primitive.png", "fig9_10_generalization.png", "tables.md"):
        assert (run_dir / name).is_file(), name
