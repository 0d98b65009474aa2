"""End-to-end test of experiments/tank_kmp_fixed_pose.py on a tiny configuration: every method's
stage, its saved timelines and the report, with the detection scores checked against the saved
ground truth, and the config errors."""
import json
import runpy
from pathlib import Path

import numpy as np
import pytest

from cmpjax.harness import config as hconfig
from cmpjax.harness import presets
from cmpjax.io.runs import load_npz
from cmpjax.methods.tank_kmp.config import TankFixedPoseConfig
from conftest import tiny_run

ROOT = Path(__file__).resolve().parents[1]
TINY = ["eval.operators=2", "eval.directions=[y]", "episode_s=3.0", "operator.t_start=[0.3,0.5]",
        "operator.force=[50,55]", "operator.distance=[0.05,0.06]", "operator.links=[7]", "parallel=thread"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    exp = runpy.run_path(str(ROOT / "experiments" / "tank_kmp_fixed_pose.py"))["EXPERIMENT"]
    return tiny_run(tmp_path_factory, exp, TINY)


def test_every_method_runs_and_the_report_matches_the_saved_timelines(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    assert set(m["eval"]) == {"tank_kmp", "tank_fixed_pd", "force_threshold"}
    for name in ("tables.md", "fig3_y.png", "data/eval_tank_kmp.npz"):
        assert (run_dir / name).is_file(), name
    for method, r in m["eval"].items():
        d = load_npz(run_dir / "data" / f"eval_{method}.npz")
        c = r["directions"]["y"]
        assert c["n"] == 2 and d["trigger"].shape == d["intent"].shape == (2, 300, 6)
        assert d["intent"][:, :, 1].any(axis=1).all() and not d["intent"][:, :, [0, 2, 3, 4, 5]].any()
        meant_y = d["intent"][:, :, 1]
        answered = (d["trigger"][:, :, 1] & meant_y).any(axis=1)
        assert c["detected"] == int(answered.sum())                       # within the grace window, at least these
        assert c["detected"] == 2, method                                 # 50 N at the wrist: every method notices
    # The threshold reacts at once; the tanks need energy (a few hundred ms).
    lat = {k: r["directions"]["y"]["latency_s"]["mean"] for k, r in m["eval"].items()}
    assert lat["force_threshold"] < 0.15 < lat["tank_kmp"]
    md = (run_dir / "tables.md").read_text()
    assert "Correction along y" in md and "2/2 [" in md


def test_config_errors_are_named():
    base = presets.path("tank_kmp", "default")
    with pytest.raises(hconfig.ConfigError, match="not an energy-tank-experiment method"):
        hconfig.parse(TankFixedPoseConfig, base, ["eval.methods=[gipd]"])
    with pytest.raises(hconfig.ConfigError, match="eval.directions entry 'w'"):
        hconfig.parse(TankFixedPoseConfig, base, ["eval.directions=[w]"])
    with pytest.raises(hconfig.ConfigError, match="needs 6 values"):
        hconfig.parse(TankFixedPoseConfig, base, ["tank.K_P=[1000,1000]"])
    with pytest.raises(hconfig.ConfigError, match="operator.force"):
        hconfig.parse(TankFixedPoseConfig, base, ["operator.force=[60,30]"])
