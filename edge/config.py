"""``edge.toml``: the daemon's configuration, validated before anything starts.

Every key has a default; a file only states what differs. An unknown key, a value of the
wrong type, a bundle that is not there or a serial port that does not exist is a
``ConfigError`` whose one-line message names the key or the path.

    [serial]
    port = "/dev/ttyUSB0"     # device path or a symlink to one
    baud = 921600
    rate_hz = 200             # what the device is set to stream
    configure = false         # send rate and baud commands at start

    [model]
    bundle = "models/default"
    mode = "cpu"              # cpu | gpu (TensorRT, then CUDA)
    threads = 1               # onnxruntime intra-op threads in CPU mode
    allow_cpu_fallback = false
    trt_cache_dir = ""

    [pipeline]
    fill_max_s = 0.05         # gaps up to this are interpolated; longer ones reset the state

    [zenoh]
    robot_id = "robot"        # keys live under neurit/<robot_id>/
    mode = "peer"             # peer | client
    listen = []               # e.g. ["tcp/0.0.0.0:7447"]
    connect = []              # e.g. ["tcp/192.168.1.10:7447"] (a router, in client mode)
    multicast_scouting = true
    status_interval_s = 1.0

    [records]
    log_dir = "neurit-logs"   # pose log, TUM trajectory, telemetry, appended across runs
    capture = false           # also keep the raw serial bytes, a capture-<UTC>.bin per run (neurit-import --format ch110)

    [power]
    source = "auto"           # auto | ina3221 | tegrastats | rapl | none
    sysfs_root = "/sys"
    tegrastats = "tegrastats"
"""
from __future__ import annotations

import dataclasses
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 boards (JetPack 6)
    import tomli as tomllib


class ConfigError(ValueError):
    pass


@dataclass
class SerialConfig:
    port: str = "/dev/ttyUSB0"
    baud: int = 921600
    rate_hz: int = 200
    configure: bool = False


@dataclass
class ModelConfig:
    bundle: str = "models/default"
    mode: str = "cpu"
    threads: int = 1
    allow_cpu_fallback: bool = False
    trt_cache_dir: str = ""


@dataclass
class PipelineConfig:
    fill_max_s: float = 0.05


@dataclass
class ZenohConfig:
    robot_id: str = "robot"
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = True
    status_interval_s: float = 1.0


@dataclass
class RecordsConfig:
    log_dir: str = "neurit-logs"
    capture: bool = False


@dataclass
class PowerConfig:
    source: str = "auto"
    sysfs_root: str = "/sys"
    tegrastats: str = "tegrastats"


@dataclass
class EdgeConfig:
    serial: SerialConfig = field(default_factory=SerialConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    records: RecordsConfig = field(default_factory=RecordsConfig)
    power: PowerConfig = field(default_factory=PowerConfig)


CHOICES = {
    ("model", "mode"): ("cpu", "gpu"),
    ("zenoh", "mode"): ("peer", "client"),
    ("power", "source"): ("auto", "ina3221", "tegrastats", "rapl", "none"),
}

_TYPE_NAMES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list of strings"}


def _coerce(section: str, key: str, value, expected):
    where = f"{section}.{key}"
    base = list if getattr(expected, "__origin__", None) is list else expected
    if base is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    ok = isinstance(value, base) and not (base in (int, float) and isinstance(value, bool))
    if base is list:
        ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
    if not ok:
        raise ConfigError(f"{where} must be {_TYPE_NAMES[base]}, got {value!r}")
    if (section, key) in CHOICES and value not in CHOICES[(section, key)]:
        raise ConfigError(f"{where} must be one of {', '.join(CHOICES[(section, key)])}, got {value!r}")
    return value


def _types(cls) -> dict:
    hints = {"int": int, "float": float, "str": str, "bool": bool, "list[str]": list[str]}
    return {f.name: hints[f.type] if isinstance(f.type, str) else f.type for f in dataclasses.fields(cls)}


def parse_config(data: dict, source: str = "config") -> EdgeConfig:
    config = EdgeConfig()
    for section, values in data.items():
        if section not in {f.name for f in dataclasses.fields(EdgeConfig)}:
            raise ConfigError(f"{source}: unknown section [{section}]")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{section}] must be a table")
        target = getattr(config, section)
        types = _types(type(target))
        for key, value in values.items():
            if key not in types:
                raise ConfigError(f"{source}: unknown key {section}.{key}")
            setattr(target, key, _coerce(section, key, value, types[key]))
    return config


def load_config(path: Path | None) -> EdgeConfig:
    if path is None:
        return EdgeConfig()
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_config(data, str(path))


def apply_overrides(config: EdgeConfig, overrides: dict[str, object]) -> EdgeConfig:
    """Command-line flags over the file: keys are ``section.key``."""
    for dotted, value in overrides.items():
        if value is None:
            continue
        section, key = dotted.split(".")
        target = getattr(config, section)
        setattr(target, key, _coerce(section, key, value, _types(type(target))[key]))
    return config


def check_paths(config: EdgeConfig) -> None:
    """What must exist before the daemon starts."""
    if not Path(config.model.bundle).is_dir():
        raise ConfigError(f"model.bundle: {config.model.bundle} does not exist")
    if not os.path.exists(config.serial.port):
        raise ConfigError(f"serial.port: {config.serial.port} does not exist")
    if config.serial.baud <= 0 or config.serial.rate_hz <= 0:
        raise ConfigError("serial.baud and serial.rate_hz must be positive")
    if not config.zenoh.robot_id or any(c in config.zenoh.robot_id for c in "/*$?#"):
        raise ConfigError(f"zenoh.robot_id {config.zenoh.robot_id!r} must be non-empty and free of / * $ ? #")
    if config.pipeline.fill_max_s < 0:
        raise ConfigError("pipeline.fill_max_s must not be negative")
