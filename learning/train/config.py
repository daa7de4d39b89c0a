"""The training config: typed dataclasses, loaded from TOML and `--set key=value` overrides, validated on load.

Resolution order: the defaults below, then the TOML file (`--config FILE`), then each `--set dotted.key=value`
(the value is a TOML literal: `1e-4`, `true`, `["audio"]`, `"text"`; a bare word is taken as a string). The
model section holds overrides of the policy's config at the chosen preset ("full" = the paper's sizes, "tiny" =
seconds on a CPU); after resolution it holds the complete model config, so `config.json` in a run folder is
self-contained and resolving it again gives the same config.

The dataset and the model must agree on `image_size`, `history` and `action_horizon`: a key set on one side
only is copied to the other; set on both sides with different values it is an error. docs/training.md lists
every key with its default.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from polyumi.learning.data.dataset import DatasetConfig
from polyumi.learning.errors import ConfigError, unknown_key_message

#: Keys the dataset and the model config share (the model's value is what the dataset must produce).
SHARED_KEYS = ("image_size", "history", "action_horizon")
#: Keys that may change when a run is resumed (they do not change what is being trained); see `diff_configs`.
RESUME_COMPATIBLE = frozenset({
    "epochs", "max_steps", "checkpoint_every", "keep_checkpoints", "log_every", "val_every", "device",
    "data.num_workers",
})
SPLIT_BY = ("scene", "episode")


@dataclass
class OptimConfig:
    """AdamW with two learning rates (encoders, the rest), warm-up + cosine schedule, gradient clipping."""

    lr_encoder: float = 1e-4
    lr_head: float = 3e-4
    weight_decay: float = 1e-4  # not applied to norms, biases and embeddings
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    warmup_steps: int = 500
    min_lr_ratio: float = 0.0  # the cosine ends at this fraction of each base LR
    grad_clip: float = 1.0  # max global L2 norm; 0 disables clipping

    def __post_init__(self) -> None:
        for name in ("lr_encoder", "lr_head"):
            _check(getattr(self, name) > 0, f"optim.{name}", "> 0", getattr(self, name))
        _check(self.weight_decay >= 0, "optim.weight_decay", ">= 0", self.weight_decay)
        _check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), "optim.betas",
               "two values in [0, 1)", list(self.betas))
        _check(self.eps > 0, "optim.eps", "> 0", self.eps)
        _check(self.warmup_steps >= 0, "optim.warmup_steps", ">= 0", self.warmup_steps)
        _check(0 <= self.min_lr_ratio <= 1, "optim.min_lr_ratio", "in [0, 1]", self.min_lr_ratio)
        _check(self.grad_clip >= 0, "optim.grad_clip", ">= 0 (0 disables)", self.grad_clip)


@dataclass
class DataConfig(DatasetConfig):
    """The dataset's own keys (DatasetConfig: image_size, history, rate_hz, augment, modalities, ...) plus the
    split and the loader."""

    val_fraction: float = 0.1  # of the scenes (or episodes) held out for the validation loss
    split_by: str = "scene"  # "scene": no scene in both splits (falls back to episodes without scenes)
    batch_size: int = 64  # per process (the global batch is batch_size x WORLD_SIZE)
    num_workers: int = 2  # loader worker processes per training process (0: load in the training process)
    cache: bool = False  # keep every sample in RAM once loaded (small stores; needs num_workers 0, no augment)

    def __post_init__(self) -> None:
        parent = getattr(super(), "__post_init__", None)
        if parent is not None:
            parent()
        _check(0 <= self.val_fraction < 1, "data.val_fraction", "in [0, 1)", self.val_fraction)
        _check(self.split_by in SPLIT_BY, "data.split_by", f"one of {SPLIT_BY}", self.split_by)
        _check(self.batch_size > 0, "data.batch_size", "> 0", self.batch_size)
        _check(self.num_workers >= 0, "data.num_workers", ">= 0", self.num_workers)
        if self.cache and (self.num_workers or self.augment.enabled):
            raise ConfigError(f"data.cache: needs data.num_workers = 0 and data.augment.enabled = false (a cache "
                              f"would freeze the augmentations; each worker would hold its own copy), got "
                              f"num_workers = {self.num_workers}, augment.enabled = {self.augment.enabled}")

    def dataset_config(self) -> DatasetConfig:
        """The plain DatasetConfig (without the loader keys), as EpisodeDataset and the normalizer cache see it."""
        return DatasetConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(DatasetConfig)})


@dataclass
class TrainConfig:
    """Everything a training run depends on; `config.json` in the run folder is `to_dict()` of the resolved one."""

    policy: str = "vista"
    preset: str = "full"  # "full" (the paper's model sizes) or "tiny" (CPU)
    model: dict[str, Any] = field(default_factory=dict)  # the policy's config (resolved: every field)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    epochs: int = 100
    max_steps: int | None = None  # when set, training stops after this many optimizer steps (overrides epochs)
    ema_decay: float = 0.999  # EMA of the weights, used for validation and by load_policy; 0 disables averaging
    seed: int = 0
    checkpoint_every: int = 1000  # steps between checkpoints (one is also written when training ends)
    keep_checkpoints: int = 3  # step checkpoints kept besides latest.pt (0: keep all)
    log_every: int = 50  # steps between log lines / metrics.jsonl records
    val_every: int = 1  # epochs between validation losses (0: never)
    device: str = "auto"  # "auto" (this rank's CUDA device when present, else CPU), "cpu", "cuda", "cuda:N"
    bf16: bool = True  # bf16 autocast of forward and loss; CUDA only (CPU always runs float32)

    def __post_init__(self) -> None:
        from polyumi.learning.models.registry import POLICIES, PRESETS

        _check(self.policy in POLICIES, "policy", f"one of {sorted(POLICIES)}", self.policy)
        _check(self.preset in PRESETS, "preset", f"one of {list(PRESETS)}", self.preset)
        _check(self.epochs > 0, "epochs", "> 0", self.epochs)
        _check(self.max_steps is None or self.max_steps > 0, "max_steps", "> 0 or unset", self.max_steps)
        _check(0 <= self.ema_decay < 1, "ema_decay", "in [0, 1)", self.ema_decay)
        _check(self.checkpoint_every > 0, "checkpoint_every", "> 0", self.checkpoint_every)
        _check(self.keep_checkpoints >= 0, "keep_checkpoints", ">= 0", self.keep_checkpoints)
        _check(self.log_every > 0, "log_every", "> 0", self.log_every)
        _check(self.val_every >= 0, "val_every", ">= 0", self.val_every)
        _check(self.device in {"auto", "cpu"} or self.device.startswith("cuda"), "device",
               "'auto', 'cpu', 'cuda' or 'cuda:N'", self.device)
        from polyumi.learning.models.registry import config_to_dict

        model_cfg = self.model_config()  # validates the model keys (ConfigError names an unknown one)
        self.model = config_to_dict(model_cfg)
        for key in SHARED_KEYS:
            if hasattr(model_cfg, key) and getattr(model_cfg, key) != getattr(self.data, key):
                raise ConfigError(f"data.{key} = {getattr(self.data, key)!r} but model.{key} = "
                                  f"{getattr(model_cfg, key)!r}: they must agree (resolve_config copies one "
                                  f"to the other)")

    def model_config(self) -> Any:
        """The policy's config dataclass (validated by its own __post_init__)."""
        from polyumi.learning.models.registry import config_for

        return config_for(self.policy, self.preset, **self.model)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples as lists), the inverse of `resolve_config`."""
        out: dict[str, Any] = _plain(dataclasses.asdict(self))
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"


def _check(ok: bool, key: str, expected: str, got: Any) -> None:
    if not ok:
        raise ConfigError(f"{key}: expected {expected}, got {got!r}")


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


# Building dataclasses from nested dicts, with types checked against the field annotations.

def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """`value` (from TOML/JSON) as the annotated type, or ConfigError naming `key`."""
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{key}: expected {_type_name(hint)}, got {value!r}")
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a table of keys, got {value!r}")
        return from_dict(hint, value, prefix=f"{key}.")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, key) for v, a in zip(value, args, strict=True))
    if origin is list:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return [_coerce(v, args[0], key) for v in value] if args else list(value)
    if origin is dict or hint is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a table of keys, got {value!r}")
        return dict(value)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: expected one of {list(args)}, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


_T = typing.TypeVar("_T")


def from_dict(cls: type[_T], values: Mapping[str, Any], *, prefix: str = "") -> _T:
    """An instance of dataclass `cls` from a (nested) dict; unknown keys and wrong types raise ConfigError."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key not in names:
            raise ConfigError(unknown_key_message(f"{prefix}{key}", key, names))
        kwargs[key] = _coerce(value, hints[key], f"{prefix}{key}")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{prefix.rstrip('.') or cls.__name__}: {exc}") from exc


# Loading: TOML file + --set overrides -> resolved TrainConfig.

def parse_value(text: str) -> Any:
    """A `--set` value as a TOML literal (`3`, `1e-4`, `true`, `["a"]`, `"s"`); anything else is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_set(raw: dict[str, Any], assignment: str) -> None:
    """Apply one `dotted.key=value` to the nested dict `raw` (keys are checked later, in `resolve_config`)."""
    key, sep, text = assignment.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {assignment!r}: expected key=value, e.g. optim.lr_head=3e-4")
    node = raw
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {key}: {'.'.join(parts[:i + 1])} is a value, not a table of keys")
        node = child
    node[parts[-1]] = parse_value(text.strip())


def load_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as exc:
        raise ConfigError(f"--config {path}: no such file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML ({exc})") from exc


def resolve_config(raw: Mapping[str, Any]) -> TrainConfig:
    """The validated TrainConfig for a nested dict of keys (partial: defaults fill the rest).

    The model section becomes the complete model config; shared keys are reconciled with the data section.
    """
    raw = json.loads(json.dumps(raw))  # a deep copy of plain values (TOML dates and such are refused below)
    if not isinstance(raw, dict):
        raise ConfigError(f"config: expected a table of keys, got {raw!r}")
    top = [f.name for f in dataclasses.fields(TrainConfig)]
    for key in raw:
        if key not in top:
            raise ConfigError(unknown_key_message(key, key, top))
    model_raw = raw.get("model", {})
    data_raw = raw.get("data", {})
    if not isinstance(model_raw, dict):
        raise ConfigError(f"model: expected a table of keys, got {model_raw!r}")
    if not isinstance(data_raw, dict):
        raise ConfigError(f"data: expected a table of keys, got {data_raw!r}")
    from polyumi.learning.models.registry import POLICIES, PRESETS, config_for, config_to_dict

    policy = _coerce(raw.get("policy", "vista"), str, "policy")
    preset = _coerce(raw.get("preset", "full"), str, "preset")
    _check(policy in POLICIES, "policy", f"one of {sorted(POLICIES)}", policy)
    _check(preset in PRESETS, "preset", f"one of {list(PRESETS)}", preset)
    model_fields = {f.name for f in dataclasses.fields(POLICIES[policy].config_cls)}
    for key in SHARED_KEYS:
        if key not in model_fields or key not in data_raw:
            continue
        if key in model_raw and model_raw[key] != data_raw[key]:
            raise ConfigError(f"data.{key} = {data_raw[key]!r} but model.{key} = {model_raw[key]!r}: "
                              f"set one of them (the other follows)")
        model_raw[key] = data_raw[key]
    model_cfg = config_for(policy, preset, **model_raw)
    for key in SHARED_KEYS:
        if key in model_fields:
            data_raw[key] = getattr(model_cfg, key)
    raw["model"] = config_to_dict(model_cfg)
    raw["data"] = data_raw
    return from_dict(TrainConfig, raw)


def load_config(config_file: Path | None = None, sets: Iterable[str] = (), **fixed: Any) -> TrainConfig:
    """TOML file, then `--set` assignments, then `fixed` top-level keys (e.g. policy from --policy)."""
    raw: dict[str, Any] = load_toml(config_file) if config_file is not None else {}
    for assignment in sets:
        apply_set(raw, assignment)
    for key, value in fixed.items():
        if value is not None:
            raw[key] = value
    return resolve_config(raw)


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"optim.lr_head": 3e-4, ...}: the dotted form `--set` uses."""
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def diff_configs(old: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """{dotted key: (old, new)} for every key whose value differs (missing keys show as None)."""
    a, b = flatten(old), flatten(new)
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def incompatible_changes(old: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """The differences that make `new` a different run than `old` (anything outside RESUME_COMPATIBLE)."""
    return {k: v for k, v in diff_configs(old, new).items() if k not in RESUME_COMPATIBLE}
