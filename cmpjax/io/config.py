"""Experiment configuration: YAML presets, dotted ``key=value`` overrides, strict key checking.

A config is a nested ``dict``. ``load_config(defaults, preset_path, overrides)`` starts from the
defaults (a nested dict, the schema: every legal key appears there), merges a YAML preset, then
applies ``key=value`` overrides. Values are parsed as YAML (``3`` -> int, ``1e-3`` -> float,
``[1,2]`` -> list, ``true`` -> bool). Any key not in the defaults raises ``ValueError`` naming it
and the closest legal keys, so a typo never silently runs the default.
"""
from __future__ import annotations

import copy
import difflib
import os
from typing import Any, Iterable, Mapping

import yaml


def _flat_keys(tree: Mapping[str, Any], prefix: str = "") -> list[str]:
    keys = []
    for k, v in tree.items():
        path = f"{prefix}{k}"
        keys.append(path)
        if isinstance(v, Mapping):
            keys.extend(_flat_keys(v, path + "."))
    return keys


def _unknown(key: str, schema: Mapping[str, Any], where: str) -> ValueError:
    close = difflib.get_close_matches(key, _flat_keys(schema), n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return ValueError(f"unknown config key {key!r} in {where}{hint}")


def merge(base: Mapping[str, Any], update: Mapping[str, Any], where: str = "config",
          _schema: Mapping[str, Any] | None = None, _prefix: str = "") -> dict:
    """Recursively merge ``update`` into a copy of ``base``; keys must already exist in ``base``.

    Raises:
      ValueError: for a key of ``update`` absent from ``base``, or a mapping given where ``base``
        holds a scalar (and vice versa).
    """
    schema = base if _schema is None else _schema
    out = copy.deepcopy(dict(base))
    for k, v in update.items():
        path = f"{_prefix}{k}"
        if k not in out:
            raise _unknown(path, schema, where)
        if isinstance(out[k], Mapping):
            if not isinstance(v, Mapping):
                raise ValueError(f"config key {path!r} in {where} is a section; got {v!r}")
            out[k] = merge(out[k], v, where, schema, path + ".")
        else:
            if isinstance(v, Mapping):
                raise ValueError(f"config key {path!r} in {where} is a value, not a section")
            out[k] = v
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``"a.b.c=value"`` into (["a", "b", "c"], parsed value)."""
    if "=" not in text:
        raise ValueError(f"override {text!r} must look like key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ValueError(f"override {text!r} has an empty key")
    value = yaml.safe_load(raw) if raw.strip() else ""
    if isinstance(value, str):  # YAML 1.1 reads "2e3" as a string; numbers win
        try:
            value = float(value)
        except ValueError:
            pass
    return key.split("."), value


def apply_overrides(cfg: Mapping[str, Any], overrides: Iterable[str]) -> dict:
    """Apply dotted ``key=value`` strings; unknown keys raise ``ValueError``."""
    out = copy.deepcopy(dict(cfg))
    for text in overrides:
        path, value = parse_override(text)
        nested: Any = value
        for part in reversed(path):
            nested = {part: nested}
        out = merge(out, nested, where=f"override {text!r}")
    return out


def load_yaml(path: str | os.PathLike) -> dict:
    """Read a YAML mapping; a missing file or a non-mapping raises a clear error."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"config file not found: {path}")
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, Mapping):
        raise ValueError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    return dict(data)


def load_config(defaults: Mapping[str, Any], preset: str | os.PathLike | None = None,
                overrides: Iterable[str] = ()) -> dict:
    """Defaults <- YAML preset <- ``key=value`` overrides, each step strictly checked."""
    cfg = copy.deepcopy(dict(defaults))
    if preset is not None:
        cfg = merge(cfg, load_yaml(preset), where=str(preset))
    return apply_overrides(cfg, overrides)


def differences(a: Mapping[str, Any], b: Mapping[str, Any], _prefix: str = "") -> list[str]:
    """Dotted paths of the leaf values that differ between two configs (or exist in only one)."""
    out = []
    for k in sorted(set(a) | set(b), key=str):
        path = f"{_prefix}{k}"
        va, vb = a.get(k), b.get(k)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out.extend(differences(va, vb, path + "."))
        elif k not in a or k not in b or va != vb:
            out.append(path)
    return out


def dump_yaml(cfg: Mapping[str, Any]) -> str:
    return yaml.safe_dump(dict(cfg), sort_keys=False)
