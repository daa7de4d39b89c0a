"""The daemon's configuration: a TOML file loaded into typed, validated dataclasses.

Every section is a frozen dataclass whose defaults match the paper's sensor specifications
(tactile 1152x648 MJPEG at 20 fps, contact audio 16 kHz). Unknown keys, wrong types and values out
of range are refused with the key, what was expected and what was found, so a typo in
`/etc/polyumi/daemon.toml` stops the service at start-up instead of silently recording wrong data.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from polyumi.daemon.devices.audio import AudioConfig
from polyumi.daemon.devices.camera import CameraConfig
from polyumi.daemon.errors import ConfigError

SESSION_KINDS = ("demonstration", "mapping", "calibration")


@dataclass(frozen=True)
class StorageConfig:
    """Where sessions go and how much of the disk they may take."""

    data_dir: Path = Path("/var/lib/polyumi")
    min_free_mb: int = 500  # refuse to start a recording below this
    stop_free_mb: int = 200  # finalize a running recording when free space drops below this
    checkpoint_s: float = 1.0  # fsync interval: at most this much data is at risk on power loss

    def __post_init__(self) -> None:
        _check(self.min_free_mb >= 0, "min_free_mb", ">= 0", self.min_free_mb)
        _check(0 <= self.stop_free_mb <= self.min_free_mb, "stop_free_mb", "0..min_free_mb", self.stop_free_mb)
        _check(0.05 <= self.checkpoint_s <= 1.0, "checkpoint_s", "0.05..1.0 s", self.checkpoint_s)


@dataclass(frozen=True)
class McuConfig:
    """The gripper microcontroller link."""

    port: str = ""  # empty: find the Pico by the pinout's USB ids
    link_timeout_s: float = 3.0
    connect_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        _check(0.5 <= self.link_timeout_s <= 60, "link_timeout_s", "0.5..60 s", self.link_timeout_s)
        _check(0.5 <= self.connect_timeout_s <= 60, "connect_timeout_s", "0.5..60 s", self.connect_timeout_s)


@dataclass(frozen=True)
class LightingSettings:
    """The tactile LED: mode and the MCU's PI loop (see docs/firmware.md)."""

    mode: str = "closed_loop"  # off | fixed | closed_loop
    fixed_duty: float = 0.5
    setpoint: float = 0.5
    safe_duty: float = 0.4
    duty_min: float = 0.0
    duty_max: float = 1.0
    kp: float = 0.05
    ki: float = 8.0
    slew_per_s: float = 2.0

    def __post_init__(self) -> None:
        _check(self.mode in ("off", "fixed", "closed_loop"), "mode", "off, fixed or closed_loop", self.mode)
        for name in ("fixed_duty", "setpoint", "safe_duty", "duty_min", "duty_max"):
            value = getattr(self, name)
            _check(0.0 <= value <= 1.0, name, "0..1", value)
        _check(self.duty_min <= self.duty_max, "duty_min", "<= duty_max", self.duty_min)
        _check(self.kp >= 0 and self.ki >= 0, "kp/ki", ">= 0", (self.kp, self.ki))
        _check(self.slew_per_s > 0, "slew_per_s", "> 0", self.slew_per_s)


@dataclass(frozen=True)
class ChecksConfig:
    """Thresholds of the live data checks (docs/daemon.md explains each)."""

    silence_rms: float = 3.0  # int16 units: a contact channel quieter than this is dead
    frozen_s: float = 1.0  # identical audio samples for this long: a frozen stream
    clipping_fraction: float = 0.001  # share of samples at full scale that counts as clipping
    stall_s: float = 1.0  # no frame or audio period for this long: a stalled stream
    dark_below: float = 0.08  # mean tactile brightness (0..1) that counts as under-exposed
    bright_above: float = 0.92  # ... and over-exposed

    def __post_init__(self) -> None:
        _check(self.silence_rms >= 0, "silence_rms", ">= 0", self.silence_rms)
        _check(self.frozen_s > 0 and self.stall_s > 0, "frozen_s/stall_s", "> 0", (self.frozen_s, self.stall_s))
        _check(0 < self.clipping_fraction < 1, "clipping_fraction", "0..1", self.clipping_fraction)
        _check(0 <= self.dark_below < self.bright_above <= 1, "dark_below/bright_above", "0 <= dark < bright <= 1",
               (self.dark_below, self.bright_above))


@dataclass(frozen=True)
class SessionDefaults:
    """What a new session is, unless the operator says otherwise."""

    kind: str = "demonstration"
    task: str = ""
    gripper: str = ""  # empty: the host name

    def __post_init__(self) -> None:
        _check(self.kind in SESSION_KINDS, "kind", " | ".join(SESSION_KINDS), self.kind)


GOPRO_RESOLUTIONS = ("1080", "2.7K")
GOPRO_LENSES = ("linear", "wide")


@dataclass(frozen=True)
class GoProSettings:
    """The wrist GoPro HERO12 over BLE (docs/daemon-gopro.md)."""

    enabled: bool = True  # false: sessions are recorded without a GoPro
    required: bool = True  # a missing, busy or card-less camera keeps the daemon out of ready
    address: str = ""  # empty: the camera saved by `polyumi gopro pair`
    fps: int = 60
    resolution: str = "1080"  # 1080 | 2.7K
    lens: str = "linear"  # linear | wide
    command_timeout_s: float = 5.0  # every BLE call
    connect_timeout_s: float = 15.0
    encoding_timeout_s: float = 5.0  # shutter on -> status "encoding"
    keepalive_s: float = 3.0
    reconnect_min_s: float = 1.0  # reconnection backoff doubles from this ...
    reconnect_max_s: float = 30.0  # ... up to this
    busy_grace_s: float = 2.0  # a camera busy this long (not just finishing a file) counts as a problem
    align_clock: bool = True  # send the date/time just after a whole second of the Pi's clock

    def __post_init__(self) -> None:
        _check(self.fps in (24, 25, 30, 50, 60), "fps", "24, 25, 30, 50 or 60", self.fps)
        _check(self.resolution in GOPRO_RESOLUTIONS, "resolution", " | ".join(GOPRO_RESOLUTIONS), self.resolution)
        _check(self.lens in GOPRO_LENSES, "lens", " | ".join(GOPRO_LENSES), self.lens)
        for name in ("command_timeout_s", "connect_timeout_s", "encoding_timeout_s"):
            _check(0.1 <= getattr(self, name) <= 120, name, "0.1..120 s", getattr(self, name))
        _check(0.5 <= self.keepalive_s <= 10, "keepalive_s", "0.5..10 s (the camera sleeps without it)",
               self.keepalive_s)
        _check(0 < self.reconnect_min_s <= self.reconnect_max_s <= 600, "reconnect_min_s/reconnect_max_s",
               "0 < min <= max <= 600 s", (self.reconnect_min_s, self.reconnect_max_s))
        _check(0 <= self.busy_grace_s <= 60, "busy_grace_s", "0..60 s", self.busy_grace_s)


@dataclass(frozen=True)
class ChirpSettings:
    """The sync chirps played at the start and end of every session (docs/sync-chirps.md)."""

    enabled: bool = True
    device: str = "default"  # ALSA playback device of the Pi's audio output
    sample_rate: int = 48_000

    def __post_init__(self) -> None:
        _check(self.sample_rate in (16000, 32000, 44100, 48000), "sample_rate", "16000, 32000, 44100 or 48000",
               self.sample_rate)


#: The live tactile preview's rates (frames/s): `preview_fps` and `GET /api/preview?fps=` stay within them. The
#: preview only forwards the camera's own JPEGs; the cap bounds the Wi-Fi it takes from a recording gripper.
MIN_PREVIEW_FPS = 0.2
MAX_PREVIEW_FPS = 10.0


@dataclass(frozen=True)
class WebSettings:
    """The status page and its API (docs/status-page.md)."""

    host: str = "0.0.0.0"  # every interface: the operator's phone is on the gripper's network
    port: int = 8080
    public_status: bool = False  # true: GET /api/status (read-only) is served without a token
    max_body_bytes: int = 16_384  # larger request bodies get 413
    preview_fps: float = 2.0  # the live tactile preview's rate (the recording is never slowed)
    auth_failures: int = 10  # failed authentications per client within auth_window_s before 429
    auth_window_s: float = 60.0

    def __post_init__(self) -> None:
        _check(bool(self.host), "host", "an address such as 0.0.0.0 or 127.0.0.1", self.host)
        _check(1 <= self.port <= 65535, "port", "1..65535", self.port)
        _check(256 <= self.max_body_bytes <= 1 << 20, "max_body_bytes", "256..1048576", self.max_body_bytes)
        _check(MIN_PREVIEW_FPS <= self.preview_fps <= MAX_PREVIEW_FPS, "preview_fps",
               f"{MIN_PREVIEW_FPS:g}..{MAX_PREVIEW_FPS:g}", self.preview_fps)
        _check(1 <= self.auth_failures <= 1000, "auth_failures", "1..1000", self.auth_failures)
        _check(1 <= self.auth_window_s <= 3600, "auth_window_s", "1..3600 s", self.auth_window_s)


@dataclass(frozen=True)
class BatterySettings:
    """The gripper's battery, read from the PiSugar power manager's local TCP server when present."""

    pisugar: str = "127.0.0.1:8423"  # host:port of pisugar-server; empty: no battery readout
    poll_s: float = 10.0

    def __post_init__(self) -> None:
        if self.pisugar:
            host, _, port = self.pisugar.rpartition(":")
            _check(bool(host) and port.isdigit() and 1 <= int(port) <= 65535, "pisugar", "host:port or empty",
                   self.pisugar)
        _check(1 <= self.poll_s <= 600, "poll_s", "1..600 s", self.poll_s)


@dataclass(frozen=True)
class DaemonConfig:
    """The whole configuration; `load_config` builds it from TOML."""

    storage: StorageConfig = field(default_factory=StorageConfig)
    mcu: McuConfig = field(default_factory=McuConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    audio: AudioConfig = field(default_factory=AudioConfig)
    lighting: LightingSettings = field(default_factory=LightingSettings)
    checks: ChecksConfig = field(default_factory=ChecksConfig)
    session: SessionDefaults = field(default_factory=SessionDefaults)
    gopro: GoProSettings = field(default_factory=GoProSettings)
    chirp: ChirpSettings = field(default_factory=ChirpSettings)
    web: WebSettings = field(default_factory=WebSettings)
    battery: BatterySettings = field(default_factory=BatterySettings)

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration, JSON-ready (saved in every session's manifest)."""
        out: dict[str, Any] = _jsonable(dataclasses.asdict(self))
        return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def _check(ok: bool, key: str, expected: str, got: object) -> None:
    if not ok:
        raise ValueError(f"{key}: expected {expected}, got {got!r}")


def _convert(section: str, key: str, hint: Any, value: Any) -> Any:
    where = f"[{section}].{key}"
    origin = typing.get_origin(hint)
    if hint is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a path string, got {value!r}")
        return Path(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(f"{where}: expected a list of {len(args)} values, got {value!r}")
        return tuple(_convert(section, f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin in (types.UnionType, typing.Union):
        raise ConfigError(f"{where}: unsupported option type")  # pragma: no cover - none in use
    raise ConfigError(f"{where}: unsupported option type {hint!r}")  # pragma: no cover


def _build(section: str, cls: type[Any], table: Any) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}]: expected a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - fields)
    if unknown:
        raise ConfigError(f"[{section}]: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    kwargs = {k: _convert(section, k, hints[k], v) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ConfigError(f"[{section}].{exc}") from exc


def parse_config(data: dict[str, Any]) -> DaemonConfig:
    """Validate a parsed TOML document."""
    sections = {f.name: f for f in dataclasses.fields(DaemonConfig)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"unknown section(s) {', '.join(unknown)}; known: {', '.join(sorted(sections))}")
    hints = typing.get_type_hints(DaemonConfig)
    built = {name: _build(name, hints[name], table) for name, table in data.items()}
    return DaemonConfig(**built)


def load_config(path: Path | None) -> DaemonConfig:
    """Load and validate `path`; None gives the defaults."""
    if path is None:
        return DaemonConfig()
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {path} is not valid TOML: {exc}") from exc
    return parse_config(data)


def with_overrides(config: DaemonConfig, **sections: Any) -> DaemonConfig:
    """A copy with some fields of some sections replaced: `with_overrides(c, storage={"data_dir": p})`."""
    return dataclasses.replace(
        config, **{name: dataclasses.replace(getattr(config, name), **values) for name, values in sections.items()}
    )
