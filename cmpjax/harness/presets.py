"""Experiment presets shipped with the package (``cmpjax/configs/<experiment>/<name>.yaml``).

Read through ``importlib.resources``, so they are found from a non-editable install, from any
working directory. ``--config`` takes a preset name or a path to a YAML file.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from cmpjax.harness.config import ConfigError


def names(experiment: str) -> list[str]:
    """Preset names of ``experiment`` (e.g. ``"gipd"``), sorted."""
    folder = resources.files("cmpjax.configs") / experiment
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def path(experiment: str, name_or_path: str) -> Path:
    """The preset file: a shipped preset ``name`` of ``experiment``, or a ``.yaml``/``.yml`` path.

    Raises:
      ConfigError: no such preset (the message lists the shipped ones) or no such file.
    """
    if name_or_path.endswith((".yaml", ".yml")) or "/" in name_or_path:
        p = Path(name_or_path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        return p
    f = resources.files("cmpjax.configs") / experiment / f"{name_or_path}.yaml"
    if not f.is_file():
        raise ConfigError(f"no preset {name_or_path!r} for {experiment}; presets: {', '.join(names(experiment))} "
                          "(or give a path to a YAML file)")
    return Path(str(f))
