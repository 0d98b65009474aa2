"""End-to-end smoke test of the main job (experiments/gipd_boxflip.py) on a tiny configuration,
its --resume path, and the tour notebook executed against the run it produced.

The configuration is far too small to learn the task; the test checks that every stage runs, that
every output the README promises is written and well-formed, that resuming reuses finished stages,
and that bad input fails with a clear error.
"""
import json
import re
from pathlib import Path

import numpy as np
import pytest

from cmpjax.methods.gipd import experiment
from conftest import load_script

ROOT = Path(__file__).resolve().parents[1]
TINY = ["demos.n=3", "eval.nominal_trials=2",
        "eval.challenging_trials=2", "train.steps=12", "train.warmup=2", "train.val_every=6",
        "train.ckpt_every=6", "train.batch_size=16", "timing.steps=10", "timing.stages=2",
        "policy.down_dims=[16,32]", "policy.obs_embed=16", "policy.horizon=8", "policy.ddim_steps=2",
        "select.trials=2", "episode_s=2.4", "eval.clips=false"]   # the scripted expert flips the box by ~2.2 s
# select.trials equals the evaluation's trials, so selection and evaluation share their compiled
# rollouts (the batch size is part of the program): 18 s less for the module's run.
# The module's run keeps the default mujoco worker processes; later runs use the thread pool
# (bit-for-bit the same, see test_sim_backends) and skip the ~0.5 s worker start per backend.
BASE, TINY = TINY, [*TINY, "parallel=thread"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    d = experiment.main("boxflip", ["--out", str(out), *BASE])
    return Path(d)


def test_outputs_written(run_dir):
    for name in ("config.yaml", "stages.json", "metrics.json", "tables.md", "log.txt", "fig4_gipd_rollout.png",
                 "fig4_dp_rollout.png", "fig4_acp_rollout.png",
                 "fig_success.png"):
        assert (run_dir / name).is_file(), name
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["backend"] == "mujoco" and m["task"] == "boxflip"
    for cond in ("nominal", "challenging"):
        for method in ("gipd", "acp", "dp"):
            r = m["eval"][cond][method]
            assert r["n"] == 2 and 0 <= r["success"] <= 2
            assert sum(r["reasons"].values()) == 2
    md = (run_dir / "tables.md").read_text()
    assert "Table II" in md and "Table III" in md and "Table IV" in md
    assert len(re.findall(r"\d/2 \[\d\.\d\d, \d\.\d\d\]", md)) == 6  # k/n [Wilson 95%] per cell


def test_every_registered_method_trains_and_evaluates(run_dir):
    from cmpjax.methods import METHODS
    m = json.loads((run_dir / "metrics.json").read_text())
    for name in METHODS.names(paper="gipd"):
        assert name in m["train"] and name in m["select"], name
        assert all(name in m["eval"][c] for c in ("nominal", "challenging")), name
        assert (run_dir / "data" / f"policy_{name}").is_dir(), name


def test_results_unchanged_by_the_harness_move(run_dir):
    """The same tiny run as recorded in tests/data/gipd_tiny_golden.json (first before the
    experiment harness, commit e7503e5; regenerated after issue 29's method changes and for GIPD's
    chart-only boundary noise) and now: the same trained weights
    and the same per-trial outcomes and trajectories. Bit-identical only on the same CPU model (XLA
    compiles for the host's instruction set): on another machine the weights agree to about 1e-8
    and closed-loop rollouts amplify that, one trajectory sum by 1.4e-4 (2026-12-22), hence rtol 1e-3
    on trajectories; a changed pipeline moves the weights far beyond their 1e-6."""
    import jax
    import numpy as np
    from cmpjax.io import checkpoints
    from cmpjax.methods.gipd.episodes import Episodes
    golden = json.loads((ROOT / "tests" / "data" / "gipd_tiny_golden.json").read_text())
    for name, g in golden["eval"].items():
        eps = Episodes.load(run_dir / "data" / name)
        assert eps.success.astype(int).tolist() == g["success"], name
        np.testing.assert_allclose(float(np.asarray(eps.tcp_pos, np.float64).sum()), g["tcp_pos_sum"], rtol=1e-3)
    for m, g in golden["weights"].items():
        leaves = [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(
            checkpoints.restore(str(run_dir / "data" / f"policy_{m}"))[0]["variables"])]
        assert len(leaves) == g["n"], m
        np.testing.assert_allclose([sum(x.sum() for x in leaves), sum((x ** 2).sum() for x in leaves)],
                                   [g["sum"], g["sumsq"]], rtol=1e-6, err_msg=m)
    assert json.loads((run_dir / "metrics.json").read_text())["eval"] == golden["metrics"]


def test_demonstrations_log_the_control_rate_wrench(run_dir):
    """ACP's spectrogram is cut from the demonstrator's wrench at every control tick: its every
    LOG_EVERY-th sample is the logged (50 Hz) entry, and the ticks between are their own samples."""
    from cmpjax.methods.gipd.episodes import LOG_EVERY, Episodes
    demos = Episodes.load(run_dir / "data" / "demos.npz")
    stream, k = demos.control_rate_wrench()
    assert k == LOG_EVERY and stream.shape == (demos.n, 1 + (demos.wrench.shape[1] - 1) * k, 6)
    np.testing.assert_array_equal(stream[:, ::k], demos.wrench)
    assert np.all(np.isfinite(stream)) and np.abs(stream[:, 1::k] - stream[:, ::k][:, :-1]).max() > 0


def test_gipd_trials_log_the_executor_decomposition(run_dir):
    """The evaluation trials keep the executor's nominal position and interaction direction, so
    GIPD's commanded position splits into eq. 20's ``p0 + rho n`` (exact until Z can latch the held
    command), and DP's, never corrected, is its nominal."""
    import numpy as np
    from cmpjax.methods.gipd.episodes import Episodes
    eps = Episodes.load(run_dir / "data" / "eval_gipd_nominal.npz")
    assert eps.nominal_pos.shape == eps.direction.shape == eps.ref_pos.shape
    np.testing.assert_allclose(np.linalg.norm(eps.direction, axis=-1), 1.0, atol=1e-4)
    before_z = np.cumsum(eps.Z > 0.8, axis=1) == 0                  # no Z latch possible yet
    assert before_z.any()
    eq20 = eps.nominal_pos + eps.rho[..., None] * eps.direction
    np.testing.assert_allclose(eps.ref_pos[before_z], eq20[before_z], atol=1e-5)
    dp = Episodes.load(run_dir / "data" / "eval_dp_nominal.npz")
    assert not dp.rho.any() and not dp.gate.any()
    np.testing.assert_allclose(dp.ref_pos, dp.nominal_pos, atol=1e-6)


def test_checkpoint_selection(run_dir):
    """Every method's checkpoints (steps 6 and 12) ran the validation worlds; the saved policy is the
    EMA of the best one (ties: the later), read back from the orbax checkpoint itself."""
    import jax
    import numpy as np
    from cmpjax.io import checkpoints
    m = json.loads((run_dir / "metrics.json").read_text())
    for method in ("gipd", "acp", "dp"):
        r = m["select"][method]
        assert r["n"] == 2 and set(r["candidates"]) == {"6", "12"}
        assert all(0 <= v <= 2 for v in r["candidates"].values())          # successes of 2
        best = max(r["candidates"].items(), key=lambda kv: (kv[1], int(kv[0])))[0]
        assert r["selected_step"] == int(best)
        ema = checkpoints.Manager(str(run_dir / "data" / f"ckpt_{method}"), keep=None).restore(int(best))[0]
        saved = checkpoints.restore(str(run_dir / "data" / f"policy_{method}"))[0]["variables"]
        a, b = jax.tree_util.tree_leaves(ema["ema_params"]), jax.tree_util.tree_leaves(saved)
        assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert "Checkpoint selection" in (run_dir / "tables.md").read_text()


def test_checkpoint_diagnostic_reproduces_the_evaluation(run_dir):
    """experiments/gipd_checkpoints.py re-evaluates every checkpoint on the run's evaluation worlds;
    the selected checkpoint reproduces the run's own Table III cell exactly (same worlds, keys)."""
    mod = load_script("experiments", "gipd_checkpoints")
    out = mod.main([str(run_dir), "--methods", "gipd", "--challenging", "0"])
    m = json.loads((run_dir / "metrics.json").read_text())
    rows = out["methods"]["gipd"]
    assert set(rows) == {"6", "12"} and json.loads((run_dir / "checkpoints.json").read_text()) == out
    assert rows[str(m["select"]["gipd"]["selected_step"])]["nominal"] == {
        "success": m["eval"]["nominal"]["gipd"]["success"], "n": 2}
    saved = mod.main([str(run_dir), "--methods", "gipd", "--challenging", "0", "--steps", "saved", "--out", "saved.json",
                      "policy.anchor=reference"])     # an execution override equal to the run's value
    assert saved["methods"]["gipd"]["saved"]["nominal"] == rows[str(m["select"]["gipd"]["selected_step"])]["nominal"]
    assert (run_dir / "saved.json").is_file()
    with pytest.raises(SystemExit, match="only execution settings"):
        mod.main([str(run_dir), "train.steps=3"])
    with pytest.raises(SystemExit, match="no checkpoints"):
        mod.main([str(run_dir), "--steps", "7"])


def test_validation_worlds_reproduce_the_checkpoint_selection(run_dir):
    """benchmarks/validate_gipd_policies.py: the saved GIPD policy on the nominal validation worlds
    scores what its checkpoint selection recorded (same worlds, same rollout noise), and the
    challenging condition's validation worlds run too (their own key, never the evaluation's), the
    same worlds that choose_gipd_executor.py --condition challenging runs."""
    mod = load_script("benchmarks", "validate_gipd_policies")
    out = mod.main([str(run_dir), "--n", "2"])
    m = json.loads((run_dir / "metrics.json").read_text())
    row = out["runs"][0]
    assert row["gipd_nominal"]["successes"] == m["select"]["gipd"]["best"]
    assert sum(row["gipd_heavy"]["outcomes"].values()) == 2
    assert out["totals"]["gipd_nominal"] == f"{m['select']['gipd']['best']}/2"
    with pytest.raises(SystemExit, match="no trained"):
        mod.main([str(run_dir), "--methods", "nope"])
    # choose_gipd_executor.py --condition challenging: the same heavy validation worlds and noise
    from cmpjax.harness import config as hconfig
    from cmpjax.methods.gipd import pipeline
    from cmpjax.methods.gipd.config import GIPDConfig
    ctx = pipeline.Context(hconfig.load_saved(GIPDConfig, run_dir / "config.yaml"), str(run_dir), lambda m: None)
    rho = float(ctx.exec_params.rho_max)
    ch = load_script("benchmarks", "choose_gipd_executor").main(
        [str(run_dir), "--key", "rho_max", "--values", repr(rho), "--n", "2", "--condition", "challenging"])
    assert ch["condition"] == "heavy" and ch["candidates"][0]["outcomes"] == row["gipd_heavy"]["outcomes"]


def test_resume_reuses_stages(run_dir, capsys):
    before = json.loads((run_dir / "stages.json").read_text())
    experiment.main("boxflip", ["--resume", str(run_dir)])
    out = capsys.readouterr().out
    assert out.count("done earlier, reusing its outputs") == len(before)
    assert json.loads((run_dir / "stages.json").read_text()) == before


def test_resume_refuses_changed_config(run_dir):
    with pytest.raises(ValueError, match="saved config"):
        experiment.main("boxflip", ["--resume", str(run_dir), "seed=5"])


@pytest.mark.slow     # a second training and evaluation run (about 50 s of the suite on 2 cores)
def test_per_method_runs_merge_into_the_full_comparison(run_dir, tmp_path):
    """A DP-only run on the same data (--reuse-data, eval.methods=[dp]) trains the same weights and
    scores the same evaluation cells as the all-methods run; merged with that run's GIPD+ACP half,
    experiments/gipd_merge.py writes the all-methods report. Mismatched runs are refused by name."""
    import shutil
    import jax
    import numpy as np
    import yaml
    from cmpjax.methods.gipd import policy as gpolicy
    from cmpjax.methods.gipd.merge import merge_runs
    dp = Path(experiment.main("boxflip", ["--out", str(tmp_path / "dp"), "--reuse-data", str(run_dir), *TINY,
                                          "eval.methods=[dp]"]))
    full = json.loads((run_dir / "metrics.json").read_text())
    a = jax.tree_util.tree_leaves(gpolicy.load_policy(str(run_dir / "data" / "policy_dp"))[0].variables)
    b = jax.tree_util.tree_leaves(gpolicy.load_policy(str(dp / "data" / "policy_dp"))[0].variables)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    half = tmp_path / "gipd_acp"
    shutil.copytree(run_dir, half)
    cfg = yaml.safe_load((half / "config.yaml").read_text())
    cfg["eval"]["methods"] = ["gipd", "acp"]
    (half / "config.yaml").write_text(yaml.safe_dump(cfg))
    m = json.loads((half / "metrics.json").read_text())
    for sec in (m["train"], m["select"], m["eval"]["nominal"], m["eval"]["challenging"]):
        sec.pop("dp")
    (half / "metrics.json").write_text(json.dumps(m))
    out = Path(load_script("experiments", "gipd_merge").main([str(dp), str(half), "--out", str(tmp_path / "merged")]))
    merged = json.loads((out / "metrics.json").read_text())
    assert merged["eval"] == full["eval"] and merged["select"] == full["select"]
    assert list(merged["eval"]["nominal"]) == ["gipd", "acp", "dp"]
    assert merged["merged_from"]["dp"] == str(dp) and (out / "fig4_gipd_rollout.png").is_file()
    assert (out / "tables.md").read_text().split("### Per-trial")[0] == (run_dir / "tables.md").read_text().split("### Per-trial")[0]
    with pytest.raises(ValueError, match="'dp' is in both"):
        merge_runs([str(run_dir), str(dp)], str(tmp_path / "m2"))
    cfg["seed"] = 4
    (half / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match=r"in \['seed'\]"):
        merge_runs([str(dp), str(half)], str(tmp_path / "m3"))
    with pytest.raises(FileExistsError, match="already holds a report"):
        merge_runs([str(dp)], str(out))
    with pytest.raises(FileNotFoundError, match="no config.yaml"):
        merge_runs([str(tmp_path)], str(tmp_path / "m4"))


def test_bad_input_is_named(tmp_path):
    from cmpjax.harness.config import ConfigError
    with pytest.raises(ConfigError, match="unknown config key 'train.step'"):
        experiment.main("boxflip", ["--out", str(tmp_path), "train.step=3"])
    with pytest.raises(ConfigError, match="config file not found.*nope.yaml"):
        experiment.main("boxflip", ["--config", str(tmp_path / "nope.yaml")])
    with pytest.raises(ValueError, match="unknown task 'boxflipp'; known: boxflip, boxflip_fr3"):
        experiment.main("boxflipp", [])
    with pytest.raises(ValueError, match="exclude each other"):
        experiment.main("boxflip", ["--resume", str(tmp_path), "--reuse-data", str(tmp_path)])
    with pytest.raises(FileNotFoundError, match="--reuse-data: no run folder"):
        experiment.main("boxflip", ["--out", str(tmp_path), "--reuse-data", str(tmp_path / "nope")])
    with pytest.raises(ConfigError, match="'policy.chain_rates' .* must be one of 'pose', 'all'"):
        experiment.main("boxflip", ["--out", str(tmp_path), "policy.chain_rates=velocity"])
    with pytest.raises(ConfigError, match="'policy.anchor' .* must be one of 'reference', 'measured'"):
        experiment.main("boxflip", ["--out", str(tmp_path), "policy.anchor=tcp"])


def test_tour_notebook_runs(run_dir, run_tour):
    text = run_tour("gipd_tour", run_dir)
    assert "unit q: True | SPD K: True | unit n: True" in text
    assert "success:" in text


def test_sweep_cli_over_trained_run(run_dir):
    """experiments/sweep.py on the tiny run: 2 mass cells x 1 seed x 2 trials for GIPD and the
    expert, then --resume reuses both batches; outputs are well-formed and counted right."""
    from cmpjax.methods.gipd import sweep

    args = [f"run={run_dir}", "grid.object_mass_scale=[1,5]", "methods=[gipd,expert]", "seeds=[0]", "trials=2"]
    d = Path(sweep.main(args))
    assert d.parent == run_dir / "sweeps"
    for name in ("sweep.md", "sweep.json", "sweep.png", "config.yaml", "stages.json", "log.txt"):
        assert (d / name).is_file(), name
    res = json.loads((d / "sweep.json").read_text())
    assert [c["object_mass_scale"] for c in res["cells"]] == [1, 5]
    assert len(res["rows"]) == 4 and all(r["n"] == 2 and 0 <= r["k"] <= 2 for r in res["rows"])
    assert res["trials_total"] == 8
    out = res["outcomes"]["expert_nominal"]
    assert sum(map(sum, out["success"][0])) == next(r["k"] for r in res["rows"]
                                                      if r["method"] == "expert" and r["object_mass_scale"] == 1)
    assert len(re.findall(r"\d/2 \[\d\.\d\d, \d\.\d\d\]", (d / "sweep.md").read_text())) == 4
    sweep.main(["--resume", str(d), f"run={run_dir}"])
    assert (d / "log.txt").read_text().count("done earlier, reusing its outputs") == 2
    with pytest.raises(ValueError, match="unknown config key .grid.mass."):
        sweep.main([f"run={run_dir}", "grid.mass=[1]"])


def _context(run_dir, **changes):
    """The pipeline Context of the module's run, its saved config updated with dotted ``changes``."""
    from cmpjax.harness import config as hconfig
    from cmpjax.methods.gipd import pipeline
    from cmpjax.methods.gipd.config import GIPDConfig
    cfg = hconfig.updated(hconfig.load_saved(GIPDConfig, run_dir / "config.yaml"), changes)
    return pipeline.Context(cfg, str(run_dir), log=lambda m: None)


def test_unknown_method_is_named(run_dir):
    from cmpjax.methods.gipd import pipeline
    ctx = _context(run_dir)
    with pytest.raises(ValueError, match="unknown method 'bc'"):
        pipeline.method_policy(ctx, "bc", 2, model=object())
    with pytest.raises(ValueError, match="unknown method 'bc'"):
        pipeline.load_method(ctx, "bc")


def test_sampling_steps_are_an_execution_setting(run_dir):
    """``policy.ddim_steps`` of the run's config (not the value saved with the weights) sets every
    method's reverse steps at execution, so experiments/gipd_checkpoints.py can override it."""
    import jax
    import numpy as np
    from cmpjax.methods.gipd import pipeline
    plans, fns = {}, {}
    for steps in (1, 2):
        ctx = _context(run_dir, **{"policy.ddim_steps": steps})
        be = ctx.backend("nominal")
        obs0 = be.observe(be.reset(ctx.task.sample_physics(jax.random.PRNGKey(0), 2, "nominal")))
        for method in ("gipd", "dp"):
            fn, ps0, _, _ = pipeline.method_policy(ctx, method, 2)
            fns[method, steps] = fn.fn
            plans[method, steps] = np.asarray(jax.vmap(lambda ps, o: fn(ps, o, jax.random.PRNGKey(3))[1].p)(ps0, obs0))
        assert pipeline.method_policy(ctx, "acp", 2)[2].params.sample_steps == steps
    assert np.abs(plans["gipd", 1] - plans["gipd", 2]).max() > 1e-6
    # the tiny run's DP (12 training steps) can have a clipped clean estimate whose plans coincide;
    # its policy is built for the steps asked for
    assert fns["dp", 1] is not fns["dp", 2]


def test_split_seed_fixes_the_validation_split(run_dir, monkeypatch):
    """``split_seed`` alone sets the policies' validation episodes (GIPD/DP and ACP): at a fixed
    split seed two train seeds validate on the same windows, another split seed on other ones, and
    by default the split follows ``train_seed`` as before. Training itself is cut off at tr.train."""
    import numpy as np
    from cmpjax.learn import train as tr
    from cmpjax.methods.gipd import pipeline

    class Captured(Exception):
        pass

    def capture(loss, variables, train_data, cfg, val_data=None, **kw):
        raise Captured(np.asarray(val_data["hist"] if isinstance(val_data, dict) else val_data.obs))

    monkeypatch.setattr(tr, "train", capture)

    def val_windows(method, **seeds):
        ctx = _context(run_dir, **seeds)
        with pytest.raises(Captured) as e:
            pipeline.method_impl(method).train(ctx)
        return e.value.args[0]

    for method in ("dp", "acp"):
        a = val_windows(method, train_seed=1, split_seed=4)
        assert np.array_equal(a, val_windows(method, train_seed=2, split_seed=4))
        others = [val_windows(method, train_seed=1, split_seed=s) for s in (5, 6)]
        assert any(o.shape != a.shape or not np.array_equal(o, a) for o in others)
        assert np.array_equal(val_windows(method, train_seed=3), val_windows(method, train_seed=5, split_seed=3))


@pytest.mark.slow     # restarts are an option, not the default; about 80 s of the suite's budget
def test_reuse_data_retrains_with_restarts_until_validation_accepts(run_dir, tmp_path):
    """--reuse-data with another train_seed and select.restarts (DP only), end to end. The data
    stages are copied (same bytes, not rerun) and training starts from another init than the
    all-methods run's. The trainings stop at the first one whose best checkpoint passes
    select.accept of the validation worlds, the saved policy is the EMA of the chosen training's
    selected checkpoint, and --resume reruns nothing. A restart trained on the same data has other
    weights; its selection replaces the policy only when it beats the incumbent. A key the data
    depends on, and settings that cannot work, are refused up front."""
    import jax
    import numpy as np
    from cmpjax.harness import config as hconfig
    from cmpjax.io import checkpoints
    from cmpjax.methods.gipd import pipeline
    args = ["--reuse-data", str(run_dir), *TINY, "train_seed=7", "eval.methods=[dp]", "select.restarts=2",
            "select.accept=1.0", "eval.plot=false"]
    new = Path(experiment.main("boxflip", ["--out", str(tmp_path), *args]))
    log = (new / "log.txt").read_text()
    for stage in pipeline.DATA_STAGES:
        assert f"{stage}: done earlier, reusing its outputs" in log
    for name in ("demos.npz", "labels.npz", "replay.npz", "curriculum_labels.npz", "timing_models.npz"):
        assert (new / "data" / name).read_bytes() == (run_dir / "data" / name).read_bytes(), name
    m = json.loads((new / "metrics.json").read_text())
    assert m["seed"] == 0 and m["train_seed"] == 7 and list(m["eval"]["nominal"]) == ["dp"]
    sel = m["select"]["dp"]
    n_done = next((i + 1 for i, r in enumerate(sel["restarts"]) if r["best"] == r["n"]), 2)
    assert len(sel["restarts"]) == n_done and sel["restarts"][0]["n"] == 2
    stages = json.loads((new / "stages.json").read_text())
    assert {f"train_dp_r{r}" for r in range(1, n_done)} <= set(stages) and f"train_dp_r{n_done}" not in stages
    best = [r["best"] for r in sel["restarts"]]
    assert sel["selected_restart"] == best.index(max(best))          # strictly better replaces; ties keep the earlier
    leaves = lambda run, tag, step: jax.tree_util.tree_leaves(checkpoints.Manager(
        str(run / "data" / f"ckpt_{tag}"), keep=None).restore(step)[0]["ema_params"])
    policy = lambda: jax.tree_util.tree_leaves(checkpoints.restore(str(new / "data" / "policy_dp"))[0]["variables"])
    same = lambda a, b: len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not same(leaves(new, "dp", 12), leaves(run_dir, "dp", 12))    # train_seed 7, not 0
    chosen = pipeline.restart_tag("dp", sel["selected_restart"])
    assert same(leaves(new, chosen, sel["selected_step"]), policy())
    experiment.main("boxflip", ["--resume", str(new)])
    assert json.loads((new / "stages.json").read_text()) == stages
    # restart 1 stage by stage (the tiny DP may pass both its validation worlds, ending the loop above)
    ctx = _context(new)
    if n_done == 1:
        pipeline.method_impl("dp").train(ctx, 1)
    assert any(not np.allclose(x, y) for x, y in zip(leaves(new, "dp", 12), leaves(new, "dp_r1", 12)))
    before = policy()
    kept = pipeline.stage_select(ctx, "dp", 1, incumbent=10 ** 6)
    assert not kept["saved"] and same(policy(), before)
    won = pipeline.stage_select(ctx, "dp", 1, incumbent=-1)
    assert won["saved"] and same(leaves(new, "dp_r1", won["selected_step"]), policy())
    # select.trials=0 (the full preset's setting): no selection, the final weights stay, the report says so
    cfg0 = hconfig.updated(ctx.cfg, {"select.trials": 0, "select.restarts": 1})
    before = policy()
    unselected = pipeline.stage_select(pipeline.Context(cfg0, str(new), log=lambda m: None), "dp")
    assert unselected == {"n": 0, "selected_step": None, "candidates": {}} and same(policy(), before)
    info = {k: m[k] for k in ("task", "backend", "device", "seed", "train_seed")}
    report = tmp_path / "report"
    report.mkdir()
    md = pipeline.render_report(str(report), cfg0, info, dict(m, select={"dp": unselected}), None)
    assert "| DP | - | final |" in md
    with pytest.raises(ValueError, match="needs select.trials > 0"):
        experiment.main("boxflip", ["--out", str(tmp_path), "select.restarts=2", "select.trials=0"])
    with pytest.raises(ValueError, match="select.accept is a success fraction"):
        experiment.main("boxflip", ["--out", str(tmp_path), "select.accept=2"])
    n_runs = len(list((tmp_path / "gipd_boxflip").iterdir()))
    with pytest.raises(ValueError, match=r"differs in \['seed'\]"):
        experiment.main("boxflip", ["--out", str(tmp_path), "--reuse-data", str(run_dir), *TINY, "seed=3"])
    assert len(list((tmp_path / "gipd_boxflip").iterdir())) == n_runs   # no run folder made


def test_restart_loop_follows_the_validation_scores(monkeypatch):
    """train_and_select with scripted validation scores (10 worlds, accept 0.5, up to 3 trainings):
    it trains again only while the best so far is below 5, passes the incumbent to each restart's
    selection, and reports the last training whose selection was saved as the policy."""
    import types
    from cmpjax.methods.gipd import pipeline
    from cmpjax.methods.gipd.config import SelectConfig

    class Ctx:
        cfg = types.SimpleNamespace(select=SelectConfig(trials=10, candidates=3, restarts=3, accept=0.5))
        log = staticmethod(lambda m: None)

    def run(scores):
        names, incumbents = [], []

        def select(ctx, method, restart=0, incumbent=None):
            incumbents.append(incumbent)
            b = scores[restart]
            return {"n": 10, "selected_step": 6, "candidates": {"6": b}, "best": b,
                    "saved": restart == 0 or b > incumbent}

        monkeypatch.setattr(pipeline, "method_impl", lambda m: types.SimpleNamespace(train=lambda ctx, r=0: {"restart": r}))
        monkeypatch.setattr(pipeline, "stage_select", select)
        train, sel = pipeline.train_and_select(Ctx(), "dp", lambda name, fn: names.append(name) or fn())
        return names, incumbents, sel

    names, inc, sel = run([7])
    assert names == ["train_dp", "select_dp"] and inc == [None] and sel["selected_restart"] == 0
    names, inc, sel = run([2, 9])
    assert names == ["train_dp", "select_dp", "train_dp_r1", "select_dp_r1"] and inc == [None, 2]
    assert sel["selected_restart"] == 1 and sel["best"] == 9
    names, inc, sel = run([3, 1, 4])
    assert len(names) == 6 and inc == [None, 3, 3] and sel["selected_restart"] == 2
    names, inc, sel = run([4, 4, 2])
    assert len(names) == 6 and inc == [None, 4, 4] and sel["selected_restart"] == 0


def test_checkpoint_diagnostic_help_is_whole():
    """--help of experiments/gipd_checkpoints.py shows its docstring's whole first paragraph."""
    import ast
    import subprocess
    import sys
    script = ROOT / "experiments" / "gipd_checkpoints.py"
    doc = ast.get_docstring(ast.parse(script.read_text()))
    res = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, check=True)
    first = " ".join(doc.split("\n\n")[0].split())
    assert " ".join(res.stdout.split()).count(first) == 1


@pytest.mark.slow
def test_boxflip_fr3_runs_through_the_pipeline(tmp_path):
    """The FR3 variant of BoxFlip, a registered task, through every GIPD stage (slow: the 7-DoF arm's rollouts)."""
    d = Path(experiment.main("boxflip_fr3", ["--out", str(tmp_path), *[a for a in TINY if not a.startswith("episode_s")],
                                             "demos.n=4", "eval.plot=false"]))
    m = json.loads((d / "metrics.json").read_text())
    assert m["task"] == "boxflip_fr3" and set(m["eval"]["challenging"]) == {"gipd", "acp", "dp"}
    assert "heavy" in (d / "tables.md").read_text()


def test_clips_render_the_logged_trials(run_dir):
    """The clips stage renders, from the evaluation's logged states, the first success and the first
    failure of a cell (one cell here; the module's run has the stage off to save suite time)."""
    from cmpjax.harness import config as hconfig
    from cmpjax.methods.gipd import pipeline
    from cmpjax.methods.gipd.config import GIPDConfig
    from cmpjax.methods.gipd.episodes import Episodes
    from cmpjax.sim import render
    eps = Episodes.load(run_dir / "data" / "eval_dp_nominal.npz")
    assert eps.qpos is not None and eps.qpos.shape[:2] == eps.tcp_pos.shape[:2]
    ctx = pipeline.Context(hconfig.load_saved(GIPDConfig, str(run_dir / "config.yaml")), str(run_dir), lambda m: None)
    out = pipeline.stage_clips(ctx, [("dp", "nominal")])
    if render.gl_unavailable() is not None:
        assert out == {"skipped": render.gl_unavailable()}
        return
    reasons = eps.failure_reasons()
    assert [c["outcome"] for c in out["clips"]] == [reasons[c["trial"]] for c in out["clips"]]
    assert len(out["clips"]) == len({bool(s) for s in eps.success})     # one per outcome that occurred
    assert all((run_dir / c["clip"]).stat().st_size > 10_000 for c in out["clips"])
    assert "### Clips" in pipeline.render_report.__globals__["_clips_markdown"](out)


def test_replay_reproduces_a_logged_trial(run_dir):
    """``python -m cmpjax replay`` re-simulates ACP's nominal trial 1 from the saved config and
    weights: the same TCP path as the logged evaluation, bit for bit, and a plot."""
    from cmpjax.__main__ import main
    from cmpjax.methods.gipd.episodes import Episodes
    from cmpjax.methods.gipd.replay import replay
    out = replay(str(run_dir), "acp", 1)
    assert out["matches_log"] and out["max_abs_diff_m"] == 0.0 and Path(out["png"]).is_file()
    from cmpjax.sim import render
    if render.gl_unavailable() is None:
        assert Path(out["gif"]).is_file() and Path(out["gif"]).stat().st_size > 10_000     # the rendered clip
    else:
        assert out["gif"] is None and out["clip_skipped"]
    logged = Episodes.load(run_dir / "data" / "eval_acp_nominal.npz")
    assert out["success"] == bool(logged.success[1]) and out["reason"] == logged.failure_reasons()[1]
    np.testing.assert_array_equal(Episodes.load(out["npz"]).wrench[0], logged.wrench[1])
    assert main(["replay", str(run_dir), "--method", "acp", "--trial", "5"]) == 2      # 2 trials only
