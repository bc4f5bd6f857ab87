"""The model's input features: written once, used by training, the daemon and replay.

Per sample, following the paper's data preparation (``frame = "navigation"``):

- ``a^g``: specific force rotated into the navigation frame by the onboard quaternion,
  ``q a^b q*`` (m/s^2);
- ``w^g``: angular rate rotated the same way (rad/s);
- ``m-dot^b``: the magnetometer kept in the sensor (body) frame and differentiated in
  time with the real timestamps, ``(m_k - m_{k-1}) / (t_k - t_{k-1})`` (uT/s); or, for the
  paper's magnetometer study, the field itself (``magnetometer_input = "raw"``, uT).

That is 9 channels, or 6 for an IMU without a magnetometer. The derivative looks one
sample back only, so the computation is causal and streaming: ``FeatureStream`` carries
the last sample across calls and produces exactly the numbers a single call over the
whole sequence produces. Normalisation (per channel, fitted on training data) is part of
the spec and travels in the model bundle.

``frame = "sensor"`` passes the samples through as the CH110 reports them, for models
that do their own attitude estimation (the classical baselines): specific force, angular
rate, the field when read, and the onboard quaternion, all unrotated.
"""
from __future__ import annotations

import math

from dataclasses import dataclass, field, replace

import numpy as np

from firmware_io.rotations import quat_rotate

CHANNELS_6 = ("acc_nav_x_mps2", "acc_nav_y_mps2", "acc_nav_z_mps2", "gyro_nav_x_radps", "gyro_nav_y_radps", "gyro_nav_z_radps")
MAG_DOT_CHANNELS = ("mag_dot_x_uTps", "mag_dot_y_uTps", "mag_dot_z_uTps")
CHANNELS_9 = CHANNELS_6 + MAG_DOT_CHANNELS
MAG_CHANNELS = ("mag_x_uT", "mag_y_uT", "mag_z_uT")
SENSOR_CHANNELS = ("acc_x_mps2", "acc_y_mps2", "acc_z_mps2", "gyro_x_radps", "gyro_y_radps", "gyro_z_radps")
QUAT_CHANNELS = ("quat_w", "quat_x", "quat_y", "quat_z")
FRAMES = ("navigation", "sensor")
MAGNETOMETER_INPUTS = ("derivative", "raw")
FEATURE_VERSION = 1
MIN_STD = 1e-6  # of a channel's normalisation: the smallest any bundle here has is 0.0099


@dataclass(frozen=True)
class FeatureSpec:
    rate_hz: float = 200.0
    window: int = 200
    magnetometer: bool = True
    mean: tuple[float, ...] = field(default=())
    std: tuple[float, ...] = field(default=())
    magnetometer_input: str = "derivative"
    frame: str = "navigation"

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ValueError(f"feature frame {self.frame!r}: expected one of {', '.join(FRAMES)}")
        if self.magnetometer_input not in MAGNETOMETER_INPUTS:
            raise ValueError(f"magnetometer input {self.magnetometer_input!r}: expected one of {', '.join(MAGNETOMETER_INPUTS)}")

    @property
    def channels(self) -> tuple[str, ...]:
        if self.frame == "sensor":
            return SENSOR_CHANNELS + (MAG_CHANNELS if self.magnetometer else ()) + QUAT_CHANNELS
        if not self.magnetometer:
            return CHANNELS_6
        return CHANNELS_6 + (MAG_DOT_CHANNELS if self.magnetometer_input == "derivative" else MAG_CHANNELS)

    @property
    def num_channels(self) -> int:
        return len(self.channels)

    def fitted(self, features: np.ndarray) -> "FeatureSpec":
        """The same spec with the normalisation fitted to (N, C) raw features."""
        std = np.maximum(features.std(axis=0), 1e-6)
        return replace(self, mean=tuple(float(v) for v in features.mean(axis=0)), std=tuple(float(v) for v in std))

    def normalise(self, features: np.ndarray) -> np.ndarray:
        if not self.mean:
            return features.astype(np.float32)
        return ((features - np.asarray(self.mean)) / np.asarray(self.std)).astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "version": FEATURE_VERSION,
            "rate_hz": self.rate_hz,
            "window": self.window,
            "magnetometer": self.magnetometer,
            "magnetometer_input": self.magnetometer_input,
            "frame": self.frame,
            "channels": list(self.channels),
            "normalisation": {"mean": list(self.mean), "std": list(self.std)},
        }

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        if d.get("version") != FEATURE_VERSION:
            raise ValueError(f"feature spec version {d.get('version')!r}; this runtime computes version {FEATURE_VERSION}")
        for name, kinds in (("rate_hz", (int, float)), ("window", (int,)), ("magnetometer", (bool,)),
                            ("magnetometer_input", (str,)), ("frame", (str,))):
            value = d.get(name, "" if name in ("magnetometer_input", "frame") else None)
            if not isinstance(value, kinds) or (bool not in kinds and isinstance(value, bool)):
                raise ValueError(f"{name} {str(value)[:40]!r} is not of type {' or '.join(k.__name__ for k in kinds)}")
        spec = cls(
            rate_hz=float(d["rate_hz"]),
            window=int(d["window"]),
            magnetometer=bool(d["magnetometer"]),
            mean=tuple(d["normalisation"]["mean"]),
            std=tuple(d["normalisation"]["std"]),
            magnetometer_input=str(d.get("magnetometer_input", "derivative")),
            frame=str(d.get("frame", "navigation")),
        )
        if not (math.isfinite(spec.rate_hz) and 0 < spec.rate_hz <= 1000 and 0 < spec.window <= 100_000):
            raise ValueError(f"rate_hz {spec.rate_hz!r} and window {spec.window!r} must be positive (at most 1000 Hz)")
        if list(spec.channels) != list(d["channels"]):
            raise ValueError(f"feature channels {d['channels']} are not the ones this runtime computes: {list(spec.channels)}")
        if len(spec.mean) != len(spec.std) or (spec.mean and len(spec.mean) != spec.num_channels):
            raise ValueError(f"normalisation has {len(spec.mean)} means and {len(spec.std)} stds for {spec.num_channels} channels")
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in spec.mean + spec.std):
            raise ValueError("normalisation holds a value that is not a finite number")
        if not all(v > 0 for v in spec.std):
            raise ValueError("normalisation std must be positive for every channel (a zero std divides by zero)")
        for channel, std in zip(spec.channels, spec.std):
            if std < MIN_STD:
                raise ValueError(f"normalisation std {std:g} of channel {channel} is below {MIN_STD:g}: the normalised "
                                 "features would overflow")
        return spec


@dataclass
class StreamTail:
    """What the next call needs from the previous one: the last sample's time and field."""

    t_s: float
    mag_uT: np.ndarray


def raw_features(
    t_s: np.ndarray,
    acc_mps2: np.ndarray,
    gyro_radps: np.ndarray,
    mag_uT: np.ndarray,
    quat_wxyz: np.ndarray,
    spec: FeatureSpec,
    tail: StreamTail | None = None,
) -> tuple[np.ndarray, StreamTail]:
    """Unnormalised (N, C) float64 features in the spec's channels, and the tail for the next call.

    The first sample of a stream has no predecessor; its field derivative is zero. A
    non-increasing timestamp also gives zero rather than a division by zero.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    mag = np.asarray(mag_uT, dtype=np.float64)
    next_tail = StreamTail(float(t_s[-1]), mag[-1].copy())
    if spec.frame == "sensor":
        parts = [acc_mps2, gyro_radps] + ([mag] if spec.magnetometer else []) + [quat_wxyz]
        return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts], axis=1), next_tail
    parts = [quat_rotate(quat_wxyz, acc_mps2), quat_rotate(quat_wxyz, gyro_radps)]
    if spec.magnetometer and spec.magnetometer_input == "raw":
        parts.append(mag)
    elif spec.magnetometer:
        prev_t = np.concatenate([[tail.t_s if tail else t_s[0]], t_s[:-1]])
        prev_m = np.concatenate([[tail.mag_uT if tail else mag[0]], mag[:-1]])
        dt = t_s - prev_t
        with np.errstate(divide="ignore", invalid="ignore"):
            mag_dot = np.where(dt[:, None] > 0, (mag - prev_m) / dt[:, None], 0.0)
        parts.append(mag_dot)
    return np.concatenate(parts, axis=1), next_tail


def sample_features(samples: np.ndarray, spec: FeatureSpec, tail: StreamTail | None = None) -> tuple[np.ndarray, StreamTail]:
    """Normalised float32 features of a block of samples (the schema's structured array)."""
    raw, tail = raw_features(
        samples["t_s"], samples["acc_mps2"], samples["gyro_radps"], samples["mag_uT"], samples["quat_wxyz"], spec, tail
    )
    return spec.normalise(raw), tail


class FeatureStream:
    """Features sample block by sample block, identical to one call over the whole stream."""

    def __init__(self, spec: FeatureSpec) -> None:
        self.spec = spec
        self._tail: StreamTail | None = None

    def push(self, samples: np.ndarray) -> np.ndarray:
        if len(samples) == 0:
            return np.zeros((0, self.spec.num_channels), dtype=np.float32)
        features, self._tail = sample_features(samples, self.spec, self._tail)
        return features

    def reset(self) -> None:
        self._tail = None
