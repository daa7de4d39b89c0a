"""The explicit table of policy models: name -> config class + builder. Nothing registers itself on import.

Adding a policy (e.g. MulSA, Sparsh-X, PolyTouch-style fusion) = one model file with a config dataclass (with
`tiny()` and `masked_modalities`) and a `PolicyModel` subclass, plus one line in `POLICIES` below.
"""

from __future__ import annotations

import dataclasses
import logging
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from polyumi.learning.errors import ConfigError
from polyumi.learning.models.base import PolicyModel
from polyumi.learning.models.dp import DiffusionPolicy, DPConfig
from polyumi.learning.models.vista import Vista, VistaConfig

logger = logging.getLogger(__name__)

PRESETS = ("full", "tiny")


@dataclass(frozen=True)
class PolicySpec:
    """A policy's name, its config dataclass (with a `tiny()` classmethod) and the function that builds it."""

    name: str
    config_cls: type
    build: Callable[[Any], PolicyModel]


POLICIES: dict[str, PolicySpec] = {
    "vista": PolicySpec("vista", VistaConfig, Vista),
    "dp": PolicySpec("dp", DPConfig, DiffusionPolicy),
}


def spec(name: str) -> PolicySpec:
    """The registry entry for `name`; ConfigError naming the known policies otherwise."""
    try:
        return POLICIES[name]
    except KeyError:
        raise ConfigError(f"policy: expected one of {sorted(POLICIES)}, got {name!r}") from None


def build_policy(name: str, config: Any) -> PolicyModel:
    """Construct policy `name` from its config (an instance of the spec's config class)."""
    entry = spec(name)
    if not isinstance(config, entry.config_cls):
        raise ConfigError(f"policy {name!r}: expected a {entry.config_cls.__name__}, got {type(config).__name__}")
    return entry.build(config)


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Turn JSON/TOML values (lists) back into what the dataclass field declares (tuples)."""
    origin = typing.get_origin(hint)
    if origin is tuple and isinstance(value, list | tuple):
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key) for v in value)
        return tuple(_coerce(v, a, key) for v, a in zip(value, args, strict=False))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if origin in (typing.Union, types.UnionType):
        return value
    return value


def _fields(config_cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(config_cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(config_cls)}


def _apply(config_cls: type, base: Mapping[str, Any], overrides: Mapping[str, Any], where: str) -> Any:
    fields = _fields(config_cls)
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; expected some of {sorted(fields)}")
    values = dict(base)
    for key, value in overrides.items():
        values[key] = _coerce(value, fields[key], key)
    try:
        return config_cls(**values)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def config_for(name: str, preset: str = "full", **overrides: Any) -> Any:
    """The config of policy `name` at `preset` ("full" = the paper's size, "tiny" = CPU tests) with overrides.

    Override values may be JSON/TOML-style (lists for tuples); unknown keys raise ConfigError.
    """
    entry = spec(name)
    if preset not in PRESETS:
        raise ConfigError(f"preset: expected one of {PRESETS}, got {preset!r}")
    base = entry.config_cls() if preset == "full" else entry.config_cls.tiny()  # type: ignore[attr-defined]
    return _apply(entry.config_cls, config_to_dict(base), overrides, f"model ({name}, {preset})")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise ConfigError(f"config_to_dict: expected a config dataclass instance, got {type(cfg).__name__}")

    def plain(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    return {f.name: plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def config_from_dict(name: str, d: Mapping[str, Any]) -> Any:
    """Rebuild policy `name`'s config from `config_to_dict` output (e.g. a checkpoint's); validates it."""
    entry = spec(name)
    return _apply(entry.config_cls, {}, d, f"model ({name})")
