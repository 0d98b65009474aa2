"""The CRP experiments end to end on their tiny presets (experiments/crp_grasp.py, crp_bottle.py),
one run of each shared by the checks: every stage's outputs, the tables with intervals, scores that
agree with the saved timelines, resume; the tour notebook runs; bad input gets a clear error."""
import json
import runpy

import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.harness import config as hconfig
from cmpjax.harness import presets
from cmpjax.io.runs import load_npz
from cmpjax.methods.crp import aggregation, pipeline
from cmpjax.methods.crp import model as crp_model
from cmpjax.methods.crp.config import CRPConfig
from conftest import tiny_run


@pytest.fixture(scope="module")
def grasp_run(tmp_path_factory):
    return tiny_run(tmp_path_factory, runpy.run_path("experiments/crp_grasp.py")["EXPERIMENT"], ["--config", "tiny"])


@pytest.fixture(scope="module")
def bottle_run(tmp_path_factory):
    return tiny_run(tmp_path_factory, runpy.run_path("experiments/crp_bottle.py")["EXPERIMENT"], ["--config", "tiny"])


def test_grasp_run_writes_every_stage_and_its_tables(grasp_run):
    cfg = hconfig.load_saved(CRPConfig, grasp_run / "config.yaml")
    plan = pipeline.stage_plan(cfg)
    assert plan == ["demos", "train_crp", "train_crp_position_only", "train_crp_kl0", "eval_crp",
                    "eval_crp_position_only", "eval_fixed_closure", "eval_crp_kl0", "fist_crp_kl0", "fist_crp"]
    stages = json.loads((grasp_run / "stages.json").read_text())
    assert list(stages) == plan
    m = json.loads((grasp_run / "metrics.json").read_text())
    assert m["demos"]["kept"] >= 18 and m["train"]["crp"]["with_current"] and not m["train"]["crp_position_only"]["with_current"]
    for r in m["train"].values():       # the held-out error with the posterior's style: the decoder saw it in training
        assert 0 < r["val_action_mse_posterior"] and np.isfinite(r["val_action_mse"])
    md = (grasp_run / "tables.md").read_text()
    assert (grasp_run / "time_series.png").is_file() and (grasp_run / "outcomes.png").is_file()
    assert "| grape |" in md and "Table 4" in md and "| 0 |" in md and "[" in md      # intervals
    d = load_npz(grasp_run / "data" / "eval_crp.npz")
    assert d["objects"].size == 10 and len(set(d["objects"])) == 10                  # one grasp per object
    # the saved scores agree with the saved timelines
    lifted = d["log_obj_z"][:, -1] - d["log_obj_z"][:, 0] > cfg.eval.lifted_m
    crushed = (d["log_pad_force"].max(-1) > d["log_crush"]).any(-1)
    np.testing.assert_array_equal(d["success"], lifted & ~crushed & ~d["log_diverged"] & ~d["log_bad_command"])
    assert d["log_current"].shape == (10, 180, 16) and np.isfinite(d["log_current"]).all()


def test_position_only_model_never_sees_a_current(grasp_run):
    cfg = hconfig.load_saved(CRPConfig, grasp_run / "config.yaml")
    ctx = pipeline.Context(cfg, str(grasp_run))
    with_c, without = ctx.model("crp"), ctx.model("crp_position_only")
    assert with_c.cfg.obs_dim == 17 + 17 + 16 and without.cfg.obs_dim == 17 + 17
    assert with_c.cfg.current_dim == 16 and without.cfg.current_dim == 0


def test_bottle_run_prints_table_3_and_resumes(bottle_run):
    cfg = hconfig.load_saved(CRPConfig, bottle_run / "config.yaml")
    assert pipeline.stage_plan(cfg) == ["demos", "train_crp", "train_crp_position_only", "train_crp_kl0", "eval_crp_M1",
                                        "eval_crp_M3", "eval_crp_position_only", "eval_fixed_closure", "eval_crp_kl0"]
    md = (bottle_run / "tables.md").read_text()
    assert "Table 3" in md and "| 1 |" in md and "| 3 (CRP's) |" in md and "Table 5" in md
    for f in ("outcomes.png", "time_series.png", "data/eval_crp_M1.npz", "data/model_crp"):
        assert (bottle_run / f).exists(), f
    d = load_npz(bottle_run / "data" / "eval_crp_M1.npz")
    assert (d["hold"] <= d["grasp"]).all() and d["log_mass"][:, -1].max() == pytest.approx(0.28, abs=1e-5)
    from cmpjax.harness import cli
    before = (bottle_run / "stages.json").read_text()
    cli.main(runpy.run_path("experiments/crp_bottle.py")["EXPERIMENT"], ["--resume", str(bottle_run)])
    assert (bottle_run / "stages.json").read_text() == before          # nothing ran again


def test_tour_notebook_runs(bottle_run, run_tour):
    text = run_tour("crp_tour", bottle_run)
    assert "demonstrations of 360 ticks" in text and "M=1: grasped" in text


def test_bad_input_gets_a_clear_error(bottle_run):
    cfg = hconfig.load_saved(CRPConfig, bottle_run / "config.yaml")
    model = pipeline.Context(cfg, str(bottle_run)).model("crp")
    agg = aggregation.make_params(M=3)
    st = crp_model.policy_init(model, agg, (2,))
    with pytest.raises(ValueError, match=r"obs_window must have shape \(\.\.\., 10, 36\), got \(2, 7, 36\)"):
        crp_model.policy_step(model, agg, st, jnp.zeros((2, 7, model.cfg.obs_dim)))
    with pytest.raises(ValueError, match="M must be >= 1"):
        aggregation.make_params(M=0)
    with pytest.raises(hconfig.ConfigError, match="M >= 1"):
        hconfig.parse(CRPConfig, presets.path("crp_bottle", "default"), ["eval.M=[0,3]"])
    with pytest.raises(hconfig.ConfigError, match="not a CRP-experiment method"):
        hconfig.parse(CRPConfig, presets.path("crp_grasp", "default"), ["eval.methods=[gipd]"])
    with pytest.raises(hconfig.ConfigError, match="eval.trials"):
        hconfig.parse(CRPConfig, presets.path("crp_grasp", "default"), ["eval.trials=0"])
    with pytest.raises(hconfig.ConfigError, match="spike_prob in"):
        hconfig.parse(CRPConfig, presets.path("crp_grasp", "default"), ["sensor.spike_prob=2"])


@pytest.mark.parametrize("exp", ["crp_grasp", "crp_bottle"])
def test_every_preset_loads(exp):
    for name in presets.names(exp):
        cfg = hconfig.parse(CRPConfig, presets.path(exp, name), [])
        assert cfg.task == exp.split("_")[1]
