"""End-to-end test of experiments/dq_cmp_shoe.py on a tiny configuration (every stage, its outputs,
--resume), the composed learning path (demonstration -> DQ-DMP -> stiff replay -> wrench primitive
-> GP) checked against what the run measured, and the config errors.

The physics claim tested is the robust one of Fig. 6: without feed-forward, a 50 N/m controller
cannot pull the sole off (its peel force of ~10 N would need a lag of ~20 cm); with the GP-predicted
primitive it can, while a stiff controller succeeds with both.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from cmpjax.harness import config as hconfig
from cmpjax.harness import presets
from cmpjax.io.runs import load_npz
from cmpjax.methods.dq_cmp import experiment
from cmpjax.methods.dq_cmp.config import DQCMPConfig
from conftest import tiny_run

# Batches of 4 worlds (training replays, generalization replays, the notebook's 2 x 2 trials) share
# one compiled program; the evaluation is 2 methods x 2 stiffnesses x 4 poses. The clips stage is
# off (its rendering is tested through the replay below and in test_render.py).
TINY = ["eval.poses=4", "eval.k_w=[50,400]", "eval.conditions=[nominal]", "eval.generalization_poses=4",
        "record.train_poses=4", "gp.steps=40", "parallel=thread", "eval.clips=false"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return tiny_run(tmp_path_factory, experiment.experiment("shoe"), TINY)


def test_outputs_and_fig6_claim(run_dir):
    for name in ("config.yaml", "stages.json", "metrics.json", "tables.md", "log.txt", "fig6_rmse_success_nominal.png",
                 "fig_success_nominal.png", "fig5_wrench_primitive.png", "fig9_10_generalization.png"):
        assert (run_dir / name).is_file(), name
    m = json.loads((run_dir / "metrics.json").read_text())
    cells = m["eval"]["nominal"]["cells"]
    assert set(cells) == {"k_w=50", "k_w=400"}
    assert cells["k_w=50"]["dq_dmp"]["success"] == 0                      # trajectory only, compliant: fails
    assert cells["k_w=50"]["dq_cmp"]["success"] == 4                      # with the learned wrench: succeeds
    assert cells["k_w=400"]["dq_dmp"]["success"] == 4
    assert cells["k_w=50"]["dq_cmp"]["rmse"]["mean"] < 0.5 * cells["k_w=50"]["dq_dmp"]["rmse"]["mean"]
    assert m["record"]["success"] == 4 and m["demo"]["success"]
    md = (run_dir / "tables.md").read_text()
    assert "Fig. 6" in md and "Figs. 9-10" in md and "4/4 [" in md and "0/4 [" in md


def test_learning_path_is_consistent(run_dir):
    """The DQ-DMP reproduces its demonstration; the primitives fit the wrenches they encode; the GP
    interpolates its training weights; the generalization error sits between the encoding floor
    and the no-generalization baseline's scale."""
    d = run_dir / "data"
    dmp, rec = load_npz(d / "dmp.npz"), load_npz(d / "record.npz")
    from cmpjax.geometry import dual_quaternion as dq
    import jax.numpy as jnp
    p_rep, _ = dq.to_pose(jnp.asarray(dmp["reproduced"]))
    p_fil, _ = dq.to_pose(jnp.asarray(dmp["filtered"]))
    assert float(jnp.abs(p_rep - p_fil).max()) < 5e-3
    from cmpjax.methods.dq_cmp.methods import DQCMP
    from cmpjax.primitives import dq_dmp, wrench_primitive
    model = DQCMP.load(str(d / "model_dq_cmp.npz"))
    X = dq.from_pose(jnp.asarray(rec["pos"]), jnp.asarray(rec["quat"]))
    w = DQCMP.predict_weights(model, X)
    scale = np.abs(rec["weights"]).max()
    assert np.abs(w - rec["weights"]).max() < 0.25 * scale               # GP near-interpolates its training set
    rbf = dq_dmp.DQDMPConfig(n_basis=int(model["n_basis"])).rbf
    t = np.arange(rec["wrench"].shape[1]) * float(rec["log_dt"])
    # weights (J, A, 6, N), wrench (J, T, A, 6): one arm here
    fit = np.moveaxis(np.asarray(wrench_primitive.evaluate(rbf, jnp.asarray(rec["weights"]), jnp.asarray(t), dmp["tau"][0])), 1, 2)
    err = np.sqrt(np.mean((fit[..., :3] - rec["wrench"][..., :3]) ** 2))
    assert err < 0.2 * np.abs(rec["wrench"][..., :3]).max()
    g = json.loads((run_dir / "metrics.json").read_text())["generalization"]
    assert g["own_primitive_rmse_n"]["mean"] < g["gp_rmse_n"]["mean"]


def test_resume_reuses_every_stage(run_dir, capsys):
    from cmpjax.harness import cli
    cli.main(experiment.experiment("shoe"), ["--out", str(run_dir.parents[1]), "--resume", str(run_dir)])
    out = capsys.readouterr().out
    assert out.count("done earlier, reusing its outputs") == 7


def test_config_errors_are_named():
    with pytest.raises(hconfig.ConfigError, match="not a DQ-CMP-experiment method"):
        hconfig.parse(DQCMPConfig, presets.path("dq_cmp", "default"), ["eval.methods=[gipd]"])
    with pytest.raises(hconfig.ConfigError, match="belongs to the gipd experiment"):
        hconfig.parse(DQCMPConfig, presets.path("dq_cmp", "default"), ["task=boxflip"])
    with pytest.raises(hconfig.ConfigError, match="eval.k_w"):
        hconfig.parse(DQCMPConfig, presets.path("dq_cmp", "default"), ["eval.k_w=[50,-1]"])
    with pytest.raises(hconfig.ConfigError, match="must be <= eval.poses"):
        hconfig.parse(DQCMPConfig, presets.path("dq_cmp", "default"), ["eval.poses=3", "eval.generalization_poses=4"])
    with pytest.raises(hconfig.ConfigError, match="not a condition"):
        hconfig.parse(DQCMPConfig, presets.path("dq_cmp", "default"), ["eval.conditions=[icy]"])
    with pytest.raises(ValueError, match="belongs to the dq_cmp experiment, not the gipd one"):
        __import__("cmpjax.methods.gipd.experiment", fromlist=["experiment"]).experiment("shoe")


def test_tour_notebook_runs(run_dir, run_tour):
    text = run_tour("dq_cmp_tour", run_dir)
    assert "unit dual quaternions: True" in text
    assert "DQ-CMP at k_w = 50: success:" in text


@pytest.mark.slow     # re-simulates a trial (about 40 s); replay's default check is GIPD's (test_gipd_pipeline.py)
def test_replay_reproduces_a_logged_trial(run_dir):
    """``python -m cmpjax replay`` on a DQ-CMP run: DQ-DMP's trial 0 (k_w = 50, a failure) re-simulated
    alone gives the logged TCP path and outcome, a plot and (with OpenGL) a clip."""
    from cmpjax.__main__ import main
    from cmpjax.methods.dq_cmp.replay import replay
    from cmpjax.sim import render
    out = replay(str(run_dir), "dq_dmp", 0, clip=render.gl_unavailable() is None)
    assert out["k_w"] == 50.0 and out["reason"] == out["logged_reason"] == "not_detached"
    assert out["matches_log"] and out["max_abs_diff_m"] < 1e-4 and Path(out["png"]).is_file()
    assert out["gif"] is None or Path(out["gif"]).stat().st_size > 10_000
    assert main(["replay", str(run_dir), "--method", "dq_dmp", "--trial", "8", "--no-clip"]) == 2   # 2 x 4 trials
