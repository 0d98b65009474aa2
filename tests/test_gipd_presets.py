"""Every shipped GIPD preset loads against the defaults (no unknown keys, types kept)."""
from pathlib import Path

import pytest

from cmpjax.io import config as config_io
from cmpjax.methods.gipd.defaults import DEFAULTS
from cmpjax.methods.gipd.experiment import resolve_preset

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "gipd"


@pytest.mark.parametrize("name", sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")))
def test_preset_loads(name):
    cfg = config_io.load_config(DEFAULTS, resolve_preset(name, CONFIG_DIR, "boxflip"), ["task=boxflip"])
    assert set(cfg) == set(DEFAULTS) and cfg["eval"]["nominal_trials"] >= 1


def test_presets_are_the_documented_ones():
    assert {"default", "medium", "full"} <= {p.stem for p in CONFIG_DIR.glob("*.yaml")}
