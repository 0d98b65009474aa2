"""The experiment harness: typed configs, presets shipped with the package, the stage runner
(atomic outputs, resume after a kill, --rerun), run-folder files, the registries and the CLI."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np
import pytest

from cmpjax.harness import config as hconfig
from cmpjax.harness import presets
from cmpjax.harness.config import ConfigError
from cmpjax.harness.stages import RunError, StageRunner, copy_stages
from cmpjax.io import runs


@dataclass(frozen=True)
class Sub:
    mass_scale: float = 1.0
    mode: Literal["fast", "slow"] = "fast"
    dims: tuple[int, ...] = (16, 32)


@dataclass(frozen=True)
class Cfg:
    seed: int = 0
    name: Optional[str] = None
    sub: Sub = field(default_factory=Sub)

    def check(self):
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")


# ------------------------------------------------------------------------------------------ config
def test_parse_types_nest_and_freeze(tmp_path):
    cfg = hconfig.parse(Cfg, None, ["seed=3", "sub.mass_scale=5", "sub.dims=[8,4,2]", "name=null"])
    assert cfg.seed == 3 and cfg.sub.mass_scale == 5.0 and isinstance(cfg.sub.mass_scale, float)
    assert cfg.sub.dims == (8, 4, 2) and cfg.name is None
    assert hconfig.parse(Cfg, None, ["sub.mass_scale=2e3"]).sub.mass_scale == 2000.0   # YAML 1.1 reads a string
    with pytest.raises(Exception):
        cfg.seed = 1                                                                    # frozen
    p = tmp_path / "p.yaml"
    p.write_text("sub:\n  mode: slow\n")
    assert hconfig.parse(Cfg, p, ["seed=1"]).sub.mode == "slow"
    assert hconfig.differences(Cfg(), hconfig.parse(Cfg, p, ["seed=1"])) == ["seed", "sub.mode"]


@pytest.mark.parametrize("override, message", [
    ("sub.mas_scale=2", r"unknown config key 'sub.mas_scale' in override .*did you mean sub.mass_scale"),
    ("sead=1", r"unknown config key 'sead'"),
    ("seed=abc", r"config key 'seed' in override 'seed=abc' must be int"),
    ("sub.mass_scale=[1,2]", r"'sub.mass_scale' .* must be float"),
    ("sub.mode=medium", r"'sub.mode' .* must be one of 'fast', 'slow'"),
    ("sub.dims=[1,x]", r"'sub.dims' .* must be list of int"),
    ("seed", r"must look like key=value"),
    ("seed=-1", r"seed must be >= 0"),
])
def test_bad_overrides_are_named(override, message):
    with pytest.raises(ConfigError, match=message):
        hconfig.parse(Cfg, None, [override])


def test_bad_preset_files_are_named(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("sub:\n  colour: red\n")
    with pytest.raises(ConfigError, match=r"unknown config key 'sub.colour' in .*p.yaml"):
        hconfig.parse(Cfg, p)
    p.write_text("[1, 2]\n")
    with pytest.raises(ConfigError, match="must hold a mapping"):
        hconfig.parse(Cfg, p)
    p.write_text("seed: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        hconfig.parse(Cfg, p)
    with pytest.raises(ConfigError, match="config file not found.*nope.yaml"):
        hconfig.parse(Cfg, tmp_path / "nope.yaml")


def test_saved_config_round_trip_and_overrides(tmp_path):
    cfg = hconfig.parse(Cfg, None, ["seed=4", "sub.mode=slow"])
    (tmp_path / "config.yaml").write_text(hconfig.to_yaml(cfg))
    back = hconfig.load_saved(Cfg, tmp_path / "config.yaml")
    assert back == cfg
    assert hconfig.with_overrides(back, ["seed=5"]).seed == 5 and back.seed == 4
    assert hconfig.updated(back, {"sub.mass_scale": 3}).sub.mass_scale == 3.0
    assert "sub.mode" in hconfig.keys_help(Cfg) and "one of 'fast', 'slow'" in hconfig.keys_help(Cfg)


# ----------------------------------------------------------------------------------------- presets
def test_every_preset_loads_from_any_working_directory_and_every_value_takes_effect(tmp_path):
    """Every shipped preset is found through importlib.resources from an empty working directory
    (the non-editable install is the next test) and each of its YAML values reaches the config."""
    code = textwrap.dedent("""
        import json, yaml
        from cmpjax.harness import config, presets
        from cmpjax.methods.gipd.config import GIPDConfig, SweepConfig
        from cmpjax.methods.umpc_art.config import UMPCARTConfig
        out = {}
        for exp, schema in (("gipd", GIPDConfig), ("sweep", SweepConfig), ("umpc_art", UMPCARTConfig)):
            for name in presets.names(exp):
                path = presets.path(exp, name)
                flat = {}
                def walk(d, pre=""):
                    for k, v in d.items():
                        walk(v, pre + k + ".") if isinstance(v, dict) else flat.__setitem__(pre + k, v)
                walk(yaml.safe_load(open(path)) or {})
                full = {}
                def walk2(d, pre=""):
                    for k, v in d.items():
                        walk2(v, pre + k + ".") if isinstance(v, dict) else full.__setitem__(pre + k, v)
                walk2(config.to_dict(config.parse(schema, path)))
                out[f"{exp}/{name}"] = dict(path=str(path), ok=all(full[k] == v for k, v in flat.items()))
        print(json.dumps(out))
    """)
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert {"gipd/default", "gipd/medium", "gipd/full", "sweep/default", "sweep/full", "umpc_art/default",
            "umpc_art/families", "umpc_art/full"} <= set(out)
    for name, r in out.items():
        assert r["ok"], name
    with pytest.raises(ConfigError, match="no preset 'doesnotexist' for gipd; presets: default, full, medium"):
        presets.path("gipd", "doesnotexist")


def test_a_non_editable_install_finds_its_presets(tmp_path):
    """``pip install .`` (no checkout on the path): the presets come from the installed package."""
    root = os.path.join(os.path.dirname(__file__), "..")
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), root],
                   check=True, capture_output=True)
    code = ("import cmpjax, json\n"
            "from cmpjax.harness import config, presets\n"
            "from cmpjax.methods.gipd.config import GIPDConfig\n"
            "p = presets.path('gipd', 'full')\n"
            "print(json.dumps([cmpjax.__file__, str(p), config.parse(GIPDConfig, p).eval.nominal_trials]))")
    env = dict(os.environ, PYTHONPATH=str(site))
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, check=True)
    pkg, preset, trials = json.loads(out.stdout.strip().splitlines()[-1])
    assert pkg.startswith(str(site)) and preset.startswith(str(site)) and trials == 500


def test_full_preset_selects_checkpoints_on_validation_worlds():
    from cmpjax.methods.gipd.config import GIPDConfig
    cfg = hconfig.parse(GIPDConfig, presets.path("gipd", "full"))
    assert cfg.select.trials > 0 and cfg.select.restarts > 1


# ------------------------------------------------------------------------------------ stage runner
_STAGES = textwrap.dedent("""
    import os, sys, time
    import numpy as np
    from cmpjax.harness.stages import StageRunner
    from cmpjax.io import runs
    run, mode = sys.argv[1], sys.argv[2]
    r = StageRunner(run, log=print, plan=["a", "b", "c"])
    def a():
        runs.atomic_savez(os.path.join(run, "a.npz"), x=np.arange(1000.0)); return {"n": 1000}
    def b():
        x = runs.load_npz(os.path.join(run, "a.npz"))["x"]
        if mode == "kill":   # the output is fully written to its temp file, then the process dies
            os.replace = lambda *a: (open(os.path.join(run, "in_b"), "w").close(), time.sleep(120))
        runs.atomic_savez(os.path.join(run, "b.npz"), y=np.sqrt(x)); return {"sum": float(np.sqrt(x).sum())}
    def c():
        return {"total": float(runs.load_npz(os.path.join(run, "b.npz"))["y"].sum()) + 1.0}
    r.run("a", a, ["a.npz"]); r.run("b", b, ["b.npz"]); r.run("c", c)
""")


def test_stage_killed_halfway_leaves_no_output_and_resume_finishes_the_same(tmp_path):
    script = tmp_path / "stages.py"
    script.write_text(_STAGES)
    run_k, run_u = tmp_path / "killed", tmp_path / "whole"
    run_k.mkdir(), run_u.mkdir()
    p = subprocess.Popen([sys.executable, str(script), str(run_k), "kill"], stdout=subprocess.DEVNULL)
    t0 = time.time()
    while not (run_k / "in_b").exists():
        assert time.time() - t0 < 60 and p.poll() is None
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (run_k / "b.npz").exists()                               # no half-written output
    assert list(json.loads((run_k / "stages.json").read_text())) == ["a"]
    assert [f for f in os.listdir(run_k) if f.startswith(".tmp-")]     # the cut-off write's temp file
    subprocess.run([sys.executable, str(script), str(run_k), "resume"], check=True, stdout=subprocess.DEVNULL)
    subprocess.run([sys.executable, str(script), str(run_u), "whole"], check=True, stdout=subprocess.DEVNULL)
    res = lambda d: {k: v["result"] for k, v in json.loads((d / "stages.json").read_text()).items()}
    assert res(run_k) == res(run_u) and list(res(run_k)) == ["a", "b", "c"]
    np.testing.assert_array_equal(runs.load_npz(run_k / "b.npz")["y"], runs.load_npz(run_u / "b.npz")["y"])
    assert not [f for f in os.listdir(run_k) if f.startswith(".tmp-")]


def test_stage_runner_records_timings_reruns_and_checks_outputs(tmp_path):
    d = runs.new_run_dir(tmp_path, "exp")
    calls = []
    r = StageRunner(d, log=lambda m: None, plan=["a", "b"])
    assert r.run("a", lambda: calls.append("a") or {"x": 1}) == {"x": 1}
    assert r.run("b", lambda: calls.append("b") or 2) == 2
    rec = json.loads(open(os.path.join(d, "stages.json")).read())
    assert rec["a"]["result"] == {"x": 1} and rec["a"]["wall_s"] >= 0 and "finished" in rec["a"]
    r2 = StageRunner(d, log=lambda m: None, plan=["a", "b"])
    assert r2.run("a", lambda: calls.append("a2")) == {"x": 1} and calls == ["a", "b"]
    r3 = StageRunner(d, log=lambda m: None, rerun=["a"], plan=["a", "b"])   # a and every later stage
    assert r3.done == {}
    r3.run("a", lambda: calls.append("a3") or 5)
    r3.run("b", lambda: calls.append("b3") or 6)
    assert calls[-2:] == ["a3", "b3"]
    with pytest.raises(RunError, match=r"--rerun: no stage \['z'\]"):
        StageRunner(d, log=lambda m: None, rerun=["z"], plan=["a", "b"])
    with pytest.raises(RunError, match="without writing its outputs"):
        r3.run("c", lambda: 1, ["never.npz"])


def test_corrupt_files_are_named(tmp_path):
    (tmp_path / "stages.json").write_text("{not json")
    with pytest.raises(RunError, match=r"stages.json is corrupt"):
        StageRunner(str(tmp_path), log=lambda m: None)
    (tmp_path / "x.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"x.npz is corrupt .*--rerun"):
        runs.load_npz(tmp_path / "x.npz")
    with pytest.raises(FileNotFoundError, match="missing file .*y.npz"):
        runs.load_npz(tmp_path / "y.npz")


def test_atomic_writes_keep_the_old_file_and_get_the_usual_mode(tmp_path, monkeypatch):
    path = tmp_path / "m.json"
    runs.atomic_write_json(path, {"a": 1})
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert os.stat(path).st_mode & 0o777 == os.stat(plain).st_mode & 0o777   # not mkstemp's 0600

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        runs.atomic_write_json(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")] == []


def test_copy_stages_copies_files_then_marks_done(tmp_path):
    src, dst = runs.new_run_dir(tmp_path, "a"), runs.new_run_dir(tmp_path, "b")
    s = StageRunner(src, log=lambda m: None)
    os.makedirs(os.path.join(src, "data"))
    for name in ("demos.npz", "curriculum_0.npz", "policy_x.npz"):
        with open(os.path.join(src, "data", name), "w") as f:
            f.write(name)
    s.run("demos", lambda: {"n": 3})
    s.run("curriculum", lambda: {"k": 1})
    with pytest.raises(ValueError, match=r"not finished stage\(s\) \['timing'\]"):
        copy_stages(src, dst, ["demos", "timing"], ["demos.npz"])
    assert not os.path.exists(os.path.join(dst, "stages.json"))
    assert copy_stages(src, dst, ["demos", "curriculum"], ["demos.npz", "curriculum_*.npz"]) == \
        {"demos": {"n": 3}, "curriculum": {"k": 1}}
    assert sorted(os.listdir(os.path.join(dst, "data"))) == ["curriculum_0.npz", "demos.npz"]
    calls = []
    assert StageRunner(dst, log=lambda m: None).run("demos", lambda: calls.append(1)) == {"n": 3}
    assert calls == []
    with pytest.raises(FileNotFoundError, match="no stages.json"):
        copy_stages(str(tmp_path), dst, ["demos"], [])


def test_latest_finished_run_looks_up_from_the_working_directory(tmp_path, monkeypatch):
    old = runs.new_run_dir(tmp_path / "runs", "exp")
    (tmp_path / "runs" / "exp" / os.path.basename(old) / "metrics.json").write_text("{}")
    runs.new_run_dir(tmp_path / "runs", "exp")                           # newer, unfinished
    (tmp_path / "notebooks").mkdir()
    monkeypatch.chdir(tmp_path / "notebooks")
    assert runs.latest_finished_run("exp") == os.path.join(str(tmp_path), "runs", "exp", os.path.basename(old))
    with pytest.raises(FileNotFoundError, match="no finished other run"):
        runs.latest_finished_run("other")


# ------------------------------------------------------------------------------------------ CLI
def test_help_is_fast_lists_keys_and_presets_and_imports_no_jax():
    code = ("import sys, contextlib, io\n"
            "from cmpjax.methods.gipd.experiment import experiment\n"
            "from cmpjax.harness import cli\n"
            "buf = io.StringIO()\n"
            "with contextlib.redirect_stdout(buf):\n"
            "    try: cli.main(experiment('boxflip'), ['--help'])\n"
            "    except SystemExit: pass\n"
            "print(buf.getvalue()); print('JAX', 'jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "JAX False" in out
    assert "presets (--config): default, full, medium" in out
    assert "eval.nominal_trials" in out and "policy.anchor" in out and "one of 'reference', 'measured'" in out


def test_cli_errors_are_one_line_and_make_no_run_folder(tmp_path):
    script = os.path.join(os.path.dirname(__file__), "..", "experiments", "gipd_boxflip.py")
    for args, message in ((["eval.nominal_trials=abc"], "'eval.nominal_trials' in override 'eval.nominal_trials=abc' must be int"),
                          (["--config", "doesnotexist"], "presets: default, full, medium"),
                          (["eval.challenging_trials=0"], "config key 'eval.challenging_trials' must be >= 1, got 0"),
                          (["--resume"], "--resume: no run folder found"),
                          (["--rerun", "demos"], "--rerun needs --resume")):
        res = subprocess.run([sys.executable, script, "--out", str(tmp_path), *args], capture_output=True, text=True)
        assert res.returncode == 2, res.stderr
        assert res.stderr.strip().count("\n") == 0 and message in res.stderr, res.stderr
    assert not (tmp_path / "gipd_boxflip").exists()


# ------------------------------------------------------------------------------------- registries
def test_registries_list_and_refuse_unknown_names():
    from cmpjax.__main__ import list_registries
    from cmpjax.methods import METHODS
    from cmpjax.sim.tasks import TASKS
    text = list_registries()
    for name in (*TASKS.names(), *METHODS.names()):
        assert f"  {name} " in text
    for spec in TASKS:   # the command it names runs a file that exists
        assert os.path.isfile(spec.command.split()[0]), spec.command
    assert METHODS.names(paper="gipd") == ("gipd", "acp", "dp")
    assert METHODS.get("gipd").role == "method" and {METHODS.get(m).role for m in ("acp", "dp")} == {"baseline"}
    with pytest.raises(ValueError, match="unknown task 'box'; known: boxflip"):
        TASKS.get("box")
    with pytest.raises(ValueError, match="registered twice"):
        TASKS.register(TASKS.get("boxflip"))
    for spec in TASKS:   # every registered task's conditions exist in its scene
        from cmpjax.sim.tasks import get_task
        assert set(spec.conditions) <= set(get_task(spec.name).conditions), spec.name


def test_progress_logs_eta_lines_off_a_terminal():
    from cmpjax.harness.stages import Progress
    lines = []
    with Progress(4, "rollout", lines.append, every_s=0.0) as p:
        for _ in range(4):
            p.update(1)
    assert len(lines) == 4 and lines[-1].startswith("  [rollout] 4/4") and "ETA 0 s" in lines[-1]
    quiet = []
    with Progress(3, "short", quiet.append) as p:      # shorter than every_s: no lines
        for _ in range(3):
            p.update(1)
    assert quiet == []


def test_ctrl_c_and_failures_leave_a_resumable_run_and_say_how(tmp_path, monkeypatch, capsys):
    """An experiment interrupted after its first stage: exit 130, the hint names --resume RUN, and
    --resume finishes without rerunning the finished stage; a failing stage says the same."""
    import types
    from cmpjax.harness import cli
    calls = []
    mod = types.ModuleType("fake_experiment")

    @dataclass(frozen=True)
    class Schema:
        seed: int = 0
        interrupt: bool = False

    def run(cfg, run_dir, runner, log):
        runner.run("first", lambda: calls.append("first") or 1)
        if cfg.interrupt and "ctrl-c" not in calls:
            calls.append("ctrl-c")
            raise KeyboardInterrupt
        runner.run("second", lambda: calls.append("second") or 2)

    mod.Schema, mod.run, mod.plan = Schema, run, lambda cfg: ["first", "second"]
    monkeypatch.setitem(sys.modules, "fake_experiment", mod)
    exp = cli.Experiment(name="fake", prog="fake", presets="gipd", schema="fake_experiment:Schema",
                         description="a fake", run="fake_experiment:run", plan="fake_experiment:plan")
    (tmp_path / "p.yaml").write_text("seed: 1\n")
    with pytest.raises(SystemExit) as e:
        cli.entry(exp, ["--out", str(tmp_path), "--config", str(tmp_path / "p.yaml"), "interrupt=true"])
    assert e.value.code == 130
    run_dir = runs.latest_run_dir(tmp_path, "fake")
    assert f"fake --resume {run_dir}" in open(os.path.join(run_dir, "log.txt")).read()
    assert cli.main(exp, ["--out", str(tmp_path), "--resume"]) == run_dir
    assert calls == ["first", "ctrl-c", "second"]          # the finished stage did not run again

    def broken(cfg, run_dir, runner, log):
        raise RuntimeError("expert demonstrations failed")
    mod.run = broken
    with pytest.raises(RuntimeError):
        cli.main(exp, ["--out", str(tmp_path), "--config", str(tmp_path / "p.yaml")])
    log = open(os.path.join(runs.latest_run_dir(tmp_path, "fake"), "log.txt")).read()
    assert "failed: RuntimeError: expert demonstrations failed" in log and "--resume" in log
    with pytest.raises(SystemExit) as e:
        cli.entry(exp, ["--out", str(tmp_path), "--config", str(tmp_path / "p.yaml"), "sead=1"])
    assert e.value.code == 2 and "unknown config key 'sead'" in capsys.readouterr().err
