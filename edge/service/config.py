"""``edge.toml``: the daemon's configuration, validated before anything starts.

Every key has a default; a file only states what differs. Each key is declared once, in the
section dataclasses below (``setting``: its default, help, and choices or bounds where it
has them); the validation (``CHOICES``, ``BOUNDS``), the command line's choices and the
example with every key (``example_toml``, in ``docs/config.md``) are derived from there.
An unknown key, a value of the wrong type, a number that is not finite or outside its
bounds, a robot id outside ``ROBOT_ID_RULE``, a bundle that is not there, a serial port that
is not a terminal device, a Zenoh endpoint Zenoh cannot use, or a log directory that cannot
be written is a ``ConfigError`` whose one-line message names the key or the path. ``check``
and ``run`` both go through ``load_config`` and ``check_environment``.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import re
import stat
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from edge.inference import BACKENDS, MODES, PRECISIONS
from edge.transport.publish import ZenohConfigError, endpoint_problem, zenoh_config, zenoh_problem
from edge.transport.ros_names import ImuMount, Ros2Config, fully_qualified
from edge.tracking.trajectory import DIRECTIONS
from edge.tracking.uncertainty import CovarianceModel
from firmware_io.bounded import BoundsError, loads_toml
from firmware_io.rotations import quat_from_euler

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 boards (JetPack 6)
    import tomli as tomllib


class ConfigError(ValueError):
    pass


def setting(default, help: str, *, choices: tuple | None = None, bounds: tuple | None = None):
    """A key of ``edge.toml``: its default, its one-line help, and what values it takes."""
    metadata = {"help": help} | ({"choices": tuple(choices)} if choices else {}) | ({"bounds": bounds} if bounds else {})
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass
class SerialConfig:
    port: str = setting("/dev/ttyUSB0", "device path or a symlink to one")
    baud: int = setting(921600, "the link's baud rate", bounds=(300, 4_000_000))
    rate_hz: int = setting(200, "what the device is set to stream", bounds=(1, 1000))
    configure: bool = setting(False, "send rate and baud commands at start")
    stall_s: float = setting(1.0, "connected without frames this long: the stream has stalled ...", bounds=(0.2, 60.0))
    restart_stalled: bool = setting(True, "... and the daemon re-enables the device's output (both firmware generations)")


@dataclass
class ModelConfig:
    bundle: str = setting("models/default", "the bundle directory: model.onnx and manifest.json")
    mode: str = setting("cpu", "where the model runs", choices=MODES)
    backend: str = setting("onnxruntime", "onnxruntime (CPU; in gpu mode its TensorRT, then CUDA provider) | "
                           "tensorrt (engines built and cached here)", choices=BACKENDS)
    precision: str = setting("fp32", "fp16 in GPU mode only", choices=PRECISIONS)
    threads: int = setting(1, "onnxruntime intra-op threads in CPU mode", bounds=(1, 256))
    allow_cpu_fallback: bool = setting(False, "GPU mode without a GPU runs on the CPU instead of refusing")
    trt_cache_dir: str = setting("", "where TensorRT engines are cached (default ~/.cache/neurit/tensorrt)")


@dataclass
class PipelineConfig:
    fill_max_s: float = setting(0.05, "gaps up to this are interpolated; longer ones reset the state", bounds=(0.0, 10.0))
    window_timeout_s: float = setting(30.0, "no window this long: systemd watchdog pings stop, so systemd restarts the daemon",
                                      bounds=(1.0, 86400.0))
    direction: str = setting("model", "model: the network's velocity | heading: its speed along the body's heading "
                             "(a wheeled robot that does not slip sideways; needs [imu_mount] right) | fused: a filter "
                             "weighing the two by their covariances, the yaw bias learnt at rest", choices=DIRECTIONS)


@dataclass
class OdometryConfig:
    """Poses between windows (edge.tracking.highrate)."""

    rate_hz: float = setting(50.0, "0: a pose per window only; at most the sample rate", bounds=(0.0, 1000.0))
    blend_s: float = setting(0.5, "a window's correction fades in over this", bounds=(0.0, 10.0))
    initial_position_std_m: float = setting(0.05, "how well the start position is known, 1 sigma per axis: the pose "
                                            "covariance of ROS 2 and MCAP odometry starts at its square", bounds=(0.0, 1000.0))
    initial_yaw_std_deg: float = setting(1.0, "how well the start heading is known, 1 sigma", bounds=(0.0, 180.0))

    def pose_covariance(self, model: CovarianceModel) -> CovarianceModel:
        """The bundle's covariance model with the start's uncertainty added to its floors."""
        return model.starting_at(self.initial_position_std_m**2, math.radians(self.initial_yaw_std_deg) ** 2)


@dataclass
class ImuMountConfig:
    """The IMU's pose on the body (base_link), as a URDF joint's rpy and xyz."""

    roll_deg: float = setting(0.0, "about the body's x axis", bounds=(-180.0, 180.0))
    pitch_deg: float = setting(0.0, "about its y axis", bounds=(-90.0, 90.0))
    yaw_deg: float = setting(0.0, "about its z axis, e.g. 90 for a board whose x axis points to the robot's left",
                             bounds=(-180.0, 180.0))
    x_m: float = setting(0.0, "the IMU's position in base_link, forward: published on /tf_static only (the "
                         "tracking is planar and rigid, so the lever arm does not enter it)", bounds=(-100.0, 100.0))
    y_m: float = setting(0.0, "... to the left", bounds=(-100.0, 100.0))
    z_m: float = setting(0.0, "... up", bounds=(-100.0, 100.0))

    @property
    def quat_bs(self) -> np.ndarray:
        """The mounting as a quaternion sensor -> body."""
        return quat_from_euler(*np.radians([self.roll_deg, self.pitch_deg, self.yaw_deg]))

    @property
    def mount(self) -> ImuMount:
        """The mounting as /tf_static publishes it."""
        return ImuMount((self.x_m, self.y_m, self.z_m), tuple(float(v) for v in self.quat_bs))


@dataclass
class ZenohConfig:
    robot_id: str = setting("robot", "keys live under neurit/<robot_id>/")
    mode: str = setting("peer", "how the session joins", choices=("peer", "client"))
    listen: list[str] = setting([], 'e.g. ["tcp/0.0.0.0:7447"]')
    connect: list[str] = setting([], 'e.g. ["tcp/192.168.1.10:7447"] (a router, in client mode)')
    multicast_scouting: bool = setting(True, "find peers on the local network by multicast")
    shared_memory: bool = setting(False, "Zenoh's shared-memory transport to peers on this host: tens of MB more resident memory")
    status_interval_s: float = setting(1.0, "how often the status goes out", bounds=(0.05, 3600.0))
    config_file: str = setting("", "a Zenoh JSON5 config (TLS, mTLS, user/password, access control); the keys above go on top")


@dataclass
class RecordsConfig:
    log_dir: str = setting("neurit-logs", "poses, per-sample track, telemetry (see edge.service.records)")
    capture: bool = setting(False, "also keep the raw serial bytes, a new capture file per run (neurit-import --format ch110)")
    mcap: str = setting("", "also record IMU, odometry, tf and status as MCAP here (ROS 2 messages; the ros2 extra)")
    max_mb: float = setting(16.0, "a file is rotated before it passes this size ...", bounds=(0.001, 65536.0))
    max_age_h: float = setting(24.0, "... or this age", bounds=(0.001, 8760.0))
    keep: int = setting(8, "files kept per stream: at most 4 x keep x max_mb on disk", bounds=(1, 10000))
    min_free_mb: float = setting(256.0, "nothing is written while the disk has less free space", bounds=(0.0, 1e7))


@dataclass
class PowerConfig:
    source: str = setting("auto", "the power sensor", choices=("auto", "ina3221", "tegrastats", "rapl", "none"))
    sysfs_root: str = setting("/sys", "where the INA3221 and RAPL sensors are read")
    tegrastats: str = setting("tegrastats", "the tegrastats program")


@dataclass
class EdgeConfig:
    serial: SerialConfig = field(default_factory=SerialConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    imu_mount: ImuMountConfig = field(default_factory=ImuMountConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    records: RecordsConfig = field(default_factory=RecordsConfig)
    power: PowerConfig = field(default_factory=PowerConfig)


SECTIONS = {f.name: f.default_factory for f in dataclasses.fields(EdgeConfig)}
CHOICES = {(section, f.name): f.metadata["choices"] for section, cls in SECTIONS.items()
           for f in dataclasses.fields(cls) if "choices" in f.metadata}
BOUNDS = {(section, f.name): f.metadata["bounds"] for section, cls in SECTIONS.items()
          for f in dataclasses.fields(cls) if "bounds" in f.metadata}


def _field(section: str, key: str) -> dataclasses.Field:
    return next(f for f in dataclasses.fields(SECTIONS[section]) if f.name == key)


def default_of(section: str, key: str):
    """A key's default, for the command line's flags."""
    return _field(section, key).default


def help_of(section: str, key: str) -> str:
    return _field(section, key).metadata["help"]


def toml_value(value) -> str:
    """A key's value in TOML: JSON's scalars, strings and string arrays are TOML's too."""
    return json.dumps(value)


def toml_text(tables: dict[str, dict]) -> str:
    """``{section: {key: value}}`` as an ``edge.toml``."""
    return "\n".join(f"[{section}]\n" + "".join(f"{key} = {toml_value(value)}\n" for key, value in keys.items())
                     for section, keys in tables.items())


def example_toml() -> str:
    """Every key with its default and help, as an ``edge.toml`` would state it."""
    lines = []
    for section, cls in SECTIONS.items():
        lines.append(f"[{section}]" + (f"  # {cls.__doc__.strip()}" if cls.__doc__ and not cls.__doc__.startswith(cls.__name__ + "(") else ""))
        for f in dataclasses.fields(cls):
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            help = f.metadata["help"]
            if "choices" in f.metadata and " | " not in help:
                help += f" ({' | '.join(f.metadata['choices'])})"
            lines.append(f"{f.name} = {toml_value(default)}  # {help}")
        lines.append("")
    return "\n".join(lines)


MAX_CONFIG_BYTES = 1024 * 1024
ROBOT_ID_RULE = "1 to 64 characters: letters, digits, _ and -, starting with a letter or digit"
_ROBOT_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")

# ROS 2 names (design.ros2.org, "Topic and Service names"): tokens of letters, digits and
# underscores, not starting with a digit, joined by "/"; a node name is a single token.
ROS_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_ROS_TOPIC = (re.compile(rf"/?{ROS_TOKEN}(/{ROS_TOKEN})*"), 'a topic name, e.g. "odom", "imu/data" or "/tf"')
_ROS_FRAME = (re.compile(r"[A-Za-z0-9_][A-Za-z0-9_/.-]{0,127}"), "a frame id: letters, digits, _ . - /")
_ROS_NAMES = {
    "namespace": (re.compile(rf"(/{ROS_TOKEN})*"), 'empty or absolute, e.g. "/robot1"'),
    "node": (re.compile(ROS_TOKEN), "letters, digits and _, not starting with a digit"),
    "odom_topic": _ROS_TOPIC, "tf_topic": _ROS_TOPIC, "tf_static_topic": _ROS_TOPIC, "imu_topic": _ROS_TOPIC,
    "odom_frame": _ROS_FRAME, "base_frame": _ROS_FRAME, "imu_frame": _ROS_FRAME,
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
    if base is float and not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    if (section, key) in BOUNDS:
        low, high = BOUNDS[(section, key)]
        if not low <= value <= high:
            raise ConfigError(f"{where} must be between {low:g} and {high:g}, got {value!r}")
    if section == "ros2" and key in _ROS_NAMES and not _ROS_NAMES[key][0].fullmatch(value):
        raise ConfigError(f"{where} must be {_ROS_NAMES[key][1]}, got {value[:80]!r}")
    if (section, key) == ("zenoh", "robot_id") and not _ROBOT_ID.fullmatch(value):
        raise ConfigError(f"{where} must be {ROBOT_ID_RULE}, got {value[:80]!r}")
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
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (not UTF-8)") from None
    try:
        data = loads_toml(text, str(path), MAX_CONFIG_BYTES)
    except BoundsError as exc:
        raise ConfigError(str(exc)) from None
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


def check_environment(config: EdgeConfig, port_may_be_missing: bool = False) -> None:
    """What must hold on this machine before the daemon starts. ``run`` lets a port that
    does not exist yet pass (a USB adapter enumerates after boot; the link waits for it);
    a path that exists must be a serial device."""
    if not Path(config.model.bundle).is_dir():
        raise ConfigError(f"model.bundle: {config.model.bundle} does not exist")
    check_model(config.model)
    if not (port_may_be_missing and not os.path.lexists(config.serial.port)):
        check_serial_device(config.serial.port)
    check_zenoh(config.zenoh)
    check_ros2(config.ros2, config.records.mcap)
    check_log_dir(Path(config.records.log_dir))
    if config.records.mcap:
        check_log_dir(Path(config.records.mcap).parent, "records.mcap")


def check_model(m: ModelConfig) -> None:
    """The model keys that only make sense together."""
    if m.backend == "tensorrt" and m.mode != "gpu":
        raise ConfigError('model.backend "tensorrt" runs in GPU mode: set model.mode = "gpu"')
    if m.precision == "fp16" and m.mode != "gpu":
        raise ConfigError('model.precision "fp16" is for GPU mode; the CPU runs fp32 (or an --int8 bundle)')


def check_zenoh(z: ZenohConfig) -> None:
    """Endpoints Zenoh can use, and a config file Zenoh reads, merged as ``run`` merges it."""
    for key in ("listen", "connect"):
        for endpoint in getattr(z, key):
            if problem := endpoint_problem(endpoint, listen=key == "listen"):
                raise ConfigError(f"zenoh.{key}: {problem}")
    try:
        zenoh_config(z.mode, z.listen, z.connect, z.multicast_scouting, z.config_file, z.shared_memory)
    except ZenohConfigError as exc:
        raise ConfigError(f"zenoh.config_file: {exc}") from None
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh.config_file: {z.config_file}: {zenoh_problem(exc)}") from None


def check_ros2(r: Ros2Config, mcap: str = "") -> None:
    """ROS 2 and MCAP records need the ros2 extra, and the publishers distinct topics."""
    if not (r.enabled or mcap):
        return
    if importlib.util.find_spec("rosbags") is None or importlib.util.find_spec("mcap") is None:
        raise ConfigError("ros2.enabled and records.mcap need the ros2 extra: pip install 'neurit-edge[ros2]'")
    topics = [r.odom_topic] + ([r.tf_topic, r.tf_static_topic] if r.tf else []) + ([r.imu_topic] if r.imu else [])
    resolved = [fully_qualified(r.namespace, t) for t in topics]
    if len(set(resolved)) != len(resolved):
        raise ConfigError(f"ros2: the topics {', '.join(topics)} must be distinct")


def check_serial_device(port: str) -> None:
    """The port must be a terminal device this user can open (a USB serial adapter, a
    UART, a pty); a regular file, a directory or /dev/null would track nothing."""
    where = f"serial.port: {port}"
    try:
        mode = os.stat(port).st_mode
    except FileNotFoundError:
        raise ConfigError(f"{where} does not exist") from None
    except OSError as exc:
        raise ConfigError(f"{where}: {exc.strerror}") from None
    if not stat.S_ISCHR(mode):
        kind = "a directory" if stat.S_ISDIR(mode) else "a regular file" if stat.S_ISREG(mode) else "not a character device"
        raise ConfigError(f"{where} is {kind}, not a serial device")
    try:
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        hint = " (add the service user to the dialout group)" if exc.errno == 13 else ""
        raise ConfigError(f"{where} cannot be opened: {exc.strerror}{hint}") from None
    try:
        if not os.isatty(fd):
            raise ConfigError(f"{where} is not a serial device (not a terminal)")
    finally:
        os.close(fd)


def check_log_dir(log_dir: Path, key: str = "records.log_dir") -> None:
    """The directory must be one this process can create and write a file in: tried, as ``run``
    will, with whatever the check made removed again (permission bits say nothing to root,
    and /proc or a read-only mount refuse what they seem to allow)."""
    probe = log_dir
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ConfigError(f"{key}: {probe} is not a directory")
    made = [d for d in (log_dir, *log_dir.parents) if not d.exists()]
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=".neurit-check-", dir=log_dir)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise ConfigError(f"{key}: cannot write in {log_dir}: {exc.strerror}") from None
    finally:
        for directory in made:  # deepest first
            try:
                directory.rmdir()
            except OSError:
                pass
