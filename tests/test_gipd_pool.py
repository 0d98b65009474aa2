"""experiments/gipd_pool.py: success pooled over runs that differ only in their seeds."""
import json

import pytest

from cmpjax.eval.metrics import wilson_interval
from cmpjax.harness import config as hconfig
from cmpjax.methods.gipd.config import GIPDConfig
from conftest import load_script


def _run(tmp_path, name, cells, **changes):
    d = tmp_path / name
    d.mkdir()
    cfg = hconfig.updated(GIPDConfig(), changes)
    (d / "config.yaml").write_text(hconfig.to_yaml(cfg))
    ev = {cond: {m: {"success": k, "n": n} for m, (k, n) in row.items()} for cond, row in cells.items()}
    (d / "metrics.json").write_text(json.dumps({"eval": ev, "device": "cpu", "backend": "mujoco"}))
    return str(d)


def test_pool_sums_counts_and_measures_the_spread(tmp_path):
    mod = load_script("experiments", "gipd_pool")
    a = _run(tmp_path, "a", {"nominal": {"gipd": (18, 20), "dp": (5, 20)}}, seed=0, train_seed=0)
    b = _run(tmp_path, "b", {"nominal": {"gipd": (6, 20), "dp": (7, 20)}}, seed=0, train_seed=1)
    c = _run(tmp_path, "c", {"nominal": {"gipd": (12, 20), "dp": (6, 20)}}, seed=1, train_seed=1)
    summary = mod.main([a, b, c, "--out", str(tmp_path / "pool")])
    g = summary["cells"]["nominal"]["gipd"]
    assert (g["k"], g["n"]) == (36, 60) and g["spread_pp"] == pytest.approx(60.0)
    assert summary["cells"]["nominal"]["dp"]["spread_pp"] == pytest.approx(10.0)
    md = (tmp_path / "pool" / "pool.md").read_text()
    lo, hi = wilson_interval(36, 60)
    assert f"36/60 [{float(lo):.2f}, {float(hi):.2f}]" in md and "18/20 6/20 12/20" in md
    assert json.loads((tmp_path / "pool" / "pool.json").read_text())["runs"][2]["seed"] == 1


def test_pool_refuses_runs_that_are_not_one_config(tmp_path):
    from cmpjax.methods.gipd.pool import pool_runs
    a = _run(tmp_path, "a", {"nominal": {"gipd": (1, 2)}}, seed=0, train_seed=0)
    b = _run(tmp_path, "b", {"nominal": {"gipd": (1, 2)}}, seed=0, train_seed=1, **{"train.steps": 10})
    with pytest.raises(ValueError, match="train.steps"):
        pool_runs([a, b])
    c = _run(tmp_path, "c", {"nominal": {"gipd": (1, 2)}}, seed=0, train_seed=0)
    with pytest.raises(ValueError, match="repeats the seeds"):
        pool_runs([a, c])
    with pytest.raises(FileNotFoundError, match="not a finished GIPD run"):
        pool_runs([str(tmp_path)])
