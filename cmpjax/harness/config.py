"""Typed experiment configs: frozen dataclasses parsed once from a YAML preset plus overrides.

A config schema is a frozen ``@dataclass`` whose fields carry the only defaults (nested sections
are dataclass fields, choices are ``typing.Literal``). :func:`parse` builds the instance from
the defaults <- a YAML preset <- dotted ``key=value`` overrides; the merge and the type checks are
OmegaConf structured configs (the convention of Hydra-based robot-learning code such as Diffusion
Policy). Whatever is refused (unknown key, wrong type, value outside a ``Literal``, missing file)
raises :class:`ConfigError` naming the key, the expected type, the allowed values and the source,
before any stage runs. Below the entry point nothing reads a dict: code sees the dataclass.
"""
from __future__ import annotations

import dataclasses
import difflib
import os
import typing
from pathlib import Path
from typing import Any, Iterable, Mapping, TypeVar

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

T = TypeVar("T")


class ConfigError(ValueError):
    """A config that cannot be used: the message names the key, what it must be and where it came from."""


def flat_keys(schema: type) -> dict[str, Any]:
    """Dotted key -> field type of every leaf of ``schema`` (a dataclass type)."""
    out: dict[str, Any] = {}
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out.update({f"{f.name}.{k}": v for k, v in flat_keys(tp).items()})
        else:
            out[f.name] = tp
    return out


def type_name(tp: Any) -> str:
    """``int``, ``float or null``, ``one of 'a', 'b'``, ``list of int`` ... for messages and --help."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is typing.Union:
        inner = [a for a in args if a is not type(None)]
        return " or ".join(type_name(a) for a in inner) + (" or null" if len(inner) < len(args) else "")
    if origin in (list, tuple):
        return f"list of {type_name(args[0])}" if args else "list"
    return getattr(tp, "__name__", str(tp))


def _error(schema: type, err: OmegaConfBaseException, where: str, key_hint: str = "") -> ConfigError:
    keys = flat_keys(schema)
    key = str(getattr(err, "full_key", "") or "") or key_hint
    msg = str(err).splitlines()[0]
    if "$VALUE" in msg:   # OmegaConf leaves list-element messages unformatted
        msg = "a list element could not be converted"
    if key in keys:
        return ConfigError(f"config key {key!r} in {where} must be {type_name(keys[key])}: {msg}")
    if "not in" in msg or "Key '" in msg:
        close = difflib.get_close_matches(key, list(keys), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else "; `--help` lists the keys"
        return ConfigError(f"unknown config key {key!r} in {where}{hint}")
    prefix = key.split("[")[0]
    if prefix in keys:
        return ConfigError(f"config key {prefix!r} in {where} must be {type_name(keys[prefix])}: got {msg}")
    return ConfigError(f"invalid config in {where}: {msg}" + (f" (key {key!r})" if key else ""))


def _parse_override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key=value")
    key, raw = (s.strip() for s in text.split("=", 1))
    if not key:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: cannot read the value ({e.problem})") from None
    return key, value


def _nested(key: str, value: Any) -> dict:
    for part in reversed(key.split(".")):
        value = {part: value}
    return value


def load_yaml(path: str | os.PathLike) -> dict:
    """A YAML mapping from ``path``; a missing, unreadable or non-mapping file is a ConfigError naming it."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
    if not isinstance(data, Mapping):
        raise ConfigError(f"config file {p} must hold a mapping, got {type(data).__name__}")
    return dict(data)


def _merge(schema: type[T], base: Any, layers: Iterable[tuple]):
    """Merge ``(mapping, where[, key])`` layers into ``base`` (``key``: the override's key, for messages)."""
    node = base
    for layer, where, *key in layers:
        try:
            node = OmegaConf.merge(node, OmegaConf.create(dict(layer)))
        except OmegaConfBaseException as e:
            raise _error(schema, e, where, *key) from None
    return node


def _override_layers(overrides: Iterable[str]) -> list[tuple]:
    out = []
    for t in overrides:
        key, value = _parse_override(t)
        out.append((_nested(key, value), f"override {t!r}", key))
    return out


def _build(schema: type[T], node, where: str) -> T:
    try:
        obj = OmegaConf.to_object(node)
    except OmegaConfBaseException as e:
        raise _error(schema, e, where) from None
    check = getattr(obj, "check", None)
    if check is not None:
        check()
    return obj


def parse(schema: type[T], preset: str | os.PathLike | None = None, overrides: Iterable[str] = ()) -> T:
    """``schema``'s defaults <- YAML ``preset`` <- dotted ``key=value`` ``overrides``, checked.

    Values of overrides are read as YAML (``3``, ``1e-3``, ``[16,32]``, ``true``, ``null``). A
    schema may define ``check(self)`` for rules across fields; it runs on the built instance.

    Raises:
      ConfigError: unknown key, wrong type, value outside the allowed ones, or a bad preset file.
    """
    layers = [(load_yaml(preset), str(preset))] if preset is not None else []
    layers += _override_layers(overrides)
    return _build(schema, _merge(schema, OmegaConf.structured(schema), layers), "config")


def with_overrides(cfg: T, overrides: Iterable[str]) -> T:
    """``cfg`` (a parsed config) with dotted ``key=value`` overrides applied, checked as in :func:`parse`."""
    schema = type(cfg)
    return _build(schema, _merge(schema, OmegaConf.structured(cfg), _override_layers(overrides)), "config")


def updated(cfg: T, changes: Mapping[str, Any]) -> T:
    """``cfg`` with dotted keys set to Python values, e.g. ``{"select.trials": 0}``, checked."""
    schema = type(cfg)
    layers = [(_nested(k, v), f"key {k!r}", k) for k, v in changes.items()]
    return _build(schema, _merge(schema, OmegaConf.structured(cfg), layers), "config")


def load_saved(schema: type[T], path: str | os.PathLike) -> T:
    """A run's saved ``config.yaml`` as ``schema`` (keys added to the schema since keep their defaults)."""
    return _build(schema, _merge(schema, OmegaConf.structured(schema), [(load_yaml(path), str(path))]), str(path))


def to_dict(cfg: Any) -> dict:
    """Plain nested dict of a parsed config (tuples as lists), e.g. for JSON."""
    def plain(x):
        if isinstance(x, Mapping):
            return {k: plain(v) for k, v in x.items()}
        return [plain(v) for v in x] if isinstance(x, (list, tuple)) else x
    return plain(OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True))


def to_yaml(cfg: Any) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def differences(a: Any, b: Any) -> list[str]:
    """Dotted keys whose values differ between two configs (dataclasses or mappings)."""
    def flat(x, prefix=""):
        d = x if isinstance(x, Mapping) else to_dict(x)
        out = {}
        for k, v in d.items():
            if isinstance(v, Mapping):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[f"{prefix}{k}"] = v
        return out
    fa, fb = flat(a), flat(b)
    return sorted(k for k in set(fa) | set(fb) if fa.get(k, object()) != fb.get(k, object()))


def keys_help(schema: type) -> str:
    """One line per key, ``key  type  (default value)``, for an experiment's ``--help``."""
    defaults = {}

    def walk(obj, prefix=""):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(v, f"{prefix}{f.name}.")
            else:
                defaults[f"{prefix}{f.name}"] = v
    walk(schema())
    keys = flat_keys(schema)
    width = max(map(len, keys))
    return "\n".join(f"  {k:<{width}}  {type_name(tp)} (default {defaults[k]!r})" for k, tp in keys.items())

