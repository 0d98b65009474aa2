"""Every shipped GIPD preset loads against the defaults (no unknown keys, types kept)."""
from pathlib import Path

import pytest

from cmpjax.io import config as config_io
from cmpjax.methods.gipd.defaults import DEFAULTS
from cmpjax.methods.gipd.experiment import resolve_preset

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "gipd"


def _leaves(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


@pytest.mark.parametrize("name", sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")))
def test_preset_loads_and_every_value_takes_effect(name):
    path = resolve_preset(name, CONFIG_DIR, "boxflip")
    cfg = dict(_leaves(config_io.load_config(DEFAULTS, path, ["task=boxflip"])))
    for key, value in _leaves(config_io.load_yaml(path) or {}):
        assert cfg[key] == value, key


def test_presets_are_the_documented_ones():
    assert {"default", "medium", "full"} <= {p.stem for p in CONFIG_DIR.glob("*.yaml")}
