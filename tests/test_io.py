import json
import os

import pytest

from cmpjax.io import config, runs

DEFAULTS = {"seed": 0, "task": {"name": "boxflip", "mass_scale": 1.0}, "train": {"steps": 100}}


def test_overrides_parse_types_and_nest():
    cfg = config.apply_overrides(DEFAULTS, ["seed=3", "task.mass_scale=5", "train.steps=2e3",
                                            "task.name=mcb"])
    assert cfg["seed"] == 3 and cfg["task"]["mass_scale"] == 5 and cfg["task"]["name"] == "mcb"
    assert cfg["train"]["steps"] == 2000.0
    assert DEFAULTS["seed"] == 0  # defaults untouched


def test_list_override_for_sweeps():
    cfg = config.apply_overrides(DEFAULTS, ["task.mass_scale=[1,2,5]"])
    assert cfg["task"]["mass_scale"] == [1, 2, 5]


@pytest.mark.parametrize("bad", ["task.mas_scale=2", "sead=1", "train.steps.x=1"])
def test_unknown_key_named(bad):
    with pytest.raises(ValueError) as e:
        config.apply_overrides(DEFAULTS, [bad])
    assert bad.split("=")[0].split(".")[0] in str(e.value) or "train.steps" in str(e.value)


def test_unknown_key_suggests_close_match():
    with pytest.raises(ValueError, match="did you mean task.mass_scale"):
        config.apply_overrides(DEFAULTS, ["task.mass_scal=2"])


def test_override_without_equals():
    with pytest.raises(ValueError, match="key=value"):
        config.apply_overrides(DEFAULTS, ["seed"])


def test_preset_file_checked(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("task:\n  mass_scale: 2.0\n")
    assert config.load_config(DEFAULTS, p)["task"]["mass_scale"] == 2.0
    p.write_text("task:\n  colour: red\n")
    with pytest.raises(ValueError, match="task.colour"):
        config.load_config(DEFAULTS, p)
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        config.load_config(DEFAULTS, tmp_path / "nope.yaml")


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "m.json"
    runs.atomic_write_json(path, {"a": 1})

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        runs.atomic_write_json(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")] == []


def test_stages_resume_skips_done(tmp_path):
    d = runs.new_run_dir(tmp_path, "exp")
    calls = []
    s = runs.Stages(d, log=lambda m: None)
    assert s.run("a", lambda: calls.append(1) or {"x": 1}) == {"x": 1}
    s2 = runs.Stages(d, log=lambda m: None)
    assert s2.run("a", lambda: calls.append(2) or {"x": 2}) == {"x": 1}
    assert calls == [1]
    assert runs.latest_run_dir(tmp_path, "exp") == d


def test_differences_names_changed_leaves():
    a = {"seed": 0, "train": {"steps": 100, "lr": 1e-3}, "eval": {"methods": ["gipd"]}}
    b = {"seed": 0, "train": {"steps": 200, "lr": 1e-3}, "eval": {"methods": ["gipd", "dp"]}, "extra": 1}
    assert config.differences(a, b) == ["eval.methods", "extra", "train.steps"]
    assert config.differences(a, a) == []


def test_copy_stages_copies_files_then_marks_done(tmp_path):
    src, dst = runs.new_run_dir(tmp_path, "a"), runs.new_run_dir(tmp_path, "b")
    s = runs.Stages(src, log=lambda m: None)
    os.makedirs(os.path.join(src, "data"))
    for name in ("demos.npz", "curriculum_0.npz", "policy_x.npz"):
        with open(os.path.join(src, "data", name), "w") as f:
            f.write(name)
    s.run("demos", lambda: {"n": 3})
    s.run("curriculum", lambda: {"k": 1})
    with pytest.raises(ValueError, match=r"not finished stage\(s\) \['timing'\]"):
        runs.copy_stages(src, dst, ["demos", "timing"], ["demos.npz"])
    assert not os.path.exists(os.path.join(dst, "stages.json"))
    assert runs.copy_stages(src, dst, ["demos", "curriculum"], ["demos.npz", "curriculum_*.npz"]) == \
        {"demos": {"n": 3}, "curriculum": {"k": 1}}
    assert sorted(os.listdir(os.path.join(dst, "data"))) == ["curriculum_0.npz", "demos.npz"]
    assert open(os.path.join(dst, "data", "demos.npz")).read() == "demos.npz"
    calls = []
    assert runs.Stages(dst, log=lambda m: None).run("demos", lambda: calls.append(1)) == {"n": 3}
    assert calls == []
    with pytest.raises(FileNotFoundError, match="no stages.json"):
        runs.copy_stages(str(tmp_path), dst, ["demos"], [])
