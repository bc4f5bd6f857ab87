"""The recording layout on disk (the NeurIT reference layout) and its conversion to samples.

``<root>/<split>/<sequence>/``

- ``rawdata.npy``: float64 (N, 14) = ``[t, gyro xyz, acce xyz, magn xyz, rv wxyz]``.
  ``t`` in s; gyro in rad/s, acce in m/s^2 (specific force, gravity included), magn in uT,
  all in the sensor frame; rv is the sensor's onboard orientation (sensor -> navigation
  frame), a unit quaternion w, x, y, z. A recording without a magnetometer holds NaN in
  the magn columns.
- ``groundtruth.npy``: float64 (N, 8) = ``[t, pos xyz, ori wxyz]``, same N and times as
  rawdata; positions in m in the navigation frame (z up, gravity-aligned), ori the body
  orientation in that frame. Absent for recordings without ground truth.
- ``info.json``: how the recording came about (generator parameters and seed, or the
  importer and source), free-form beyond the keys ``rate_hz``, ``source`` and
  ``groundtruth_heading``: ``{"method": "course", ...}`` when the reference measured
  positions only, so that groundtruth.npy's ori is not a measurement (the body's yaw is
  then taken to be the direction of motion).

Splits are ``train``, ``val``, ``test-seen`` and ``test-unseen``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_io.decoder import decode_capture
from firmware_io.protocol import encode_imusol_frames
from firmware_io.schema import empty_samples

SPLITS = ("train", "val", "test-seen", "test-unseen")
RAWDATA_FILE = "rawdata.npy"
GROUNDTRUTH_FILE = "groundtruth.npy"
INFO_FILE = "info.json"


# Seconds of a device clock or of the UNIX epoch; beyond this float64 cannot hold a
# millisecond and the values are another unit.
MAX_TIME_S = 1e10


class RecordingError(ValueError):
    """A recording on disk does not follow the layout; the message names what is wrong."""


@dataclass(frozen=True)
class GroundTruth:
    t_s: np.ndarray  # (N,)
    pos_m: np.ndarray  # (N, 3)
    quat_wxyz: np.ndarray  # (N, 4)


@dataclass(frozen=True)
class Recording:
    t_s: np.ndarray  # (N,)
    gyro_radps: np.ndarray  # (N, 3)
    acc_mps2: np.ndarray  # (N, 3)
    mag_uT: np.ndarray  # (N, 3), NaN when the IMU has no magnetometer
    quat_wxyz: np.ndarray  # (N, 4)
    groundtruth: GroundTruth | None = None
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def has_magnetometer(self) -> bool:
        return bool(np.isfinite(self.mag_uT).all())

    @property
    def groundtruth_orientation_measured(self) -> bool:
        """False where the reference measured positions only (its ori is a placeholder)."""
        return (self.info.get("groundtruth_heading") or {}).get("method") != "course"

    @property
    def rate_hz(self) -> float:
        if "rate_hz" in self.info:
            return float(self.info["rate_hz"])
        return float(1.0 / np.median(np.diff(self.t_s)))


def to_samples(recording: Recording) -> np.ndarray:
    """The recording as a block of samples (the schema the live stream produces)."""
    samples = empty_samples(len(recording))
    samples["t_s"] = recording.t_s
    samples["acc_mps2"] = recording.acc_mps2
    samples["gyro_radps"] = recording.gyro_radps
    samples["mag_uT"] = recording.mag_uT
    samples["quat_wxyz"] = recording.quat_wxyz
    return samples


def write_recording(seq_dir: Path | str, recording: Recording, overwrite: bool = False) -> Path:
    """Write one sequence directory; refuses to replace an existing one unless told to."""
    seq_dir = Path(seq_dir)
    if (seq_dir / RAWDATA_FILE).exists() and not overwrite:
        raise FileExistsError(f"{seq_dir} already holds a recording; refusing to overwrite it")
    seq_dir.mkdir(parents=True, exist_ok=True)
    raw = np.column_stack(
        [recording.t_s, recording.gyro_radps, recording.acc_mps2, recording.mag_uT, recording.quat_wxyz]
    ).astype(np.float64)
    np.save(seq_dir / RAWDATA_FILE, raw)
    gt = recording.groundtruth
    if gt is not None:
        np.save(seq_dir / GROUNDTRUTH_FILE, np.column_stack([gt.t_s, gt.pos_m, gt.quat_wxyz]).astype(np.float64))
    (seq_dir / INFO_FILE).write_text(json.dumps(recording.info, indent=2, sort_keys=True, default=_json_default) + "\n")
    return seq_dir


def read_recording(seq_dir: Path | str) -> Recording:
    seq_dir = Path(seq_dir)
    raw_path = seq_dir / RAWDATA_FILE
    if not raw_path.is_file():
        raise RecordingError(f"{seq_dir} is not a recording: {RAWDATA_FILE} is missing")
    raw = _load_matrix(raw_path, 14, nan_columns=slice(7, 10))
    mag_finite = np.isfinite(raw[:, 7:10])
    if mag_finite.any() and not mag_finite.all():
        row = int(np.argwhere(~mag_finite)[0][0])
        raise RecordingError(f"{raw_path}: magn columns are NaN in row {row} but not everywhere")
    if not np.all(np.diff(raw[:, 0]) > 0):
        raise RecordingError(f"{raw_path}: column 0 (t) must increase strictly")
    if np.abs(raw[:, 0]).max() > MAX_TIME_S:
        raise RecordingError(f"{raw_path}: times reach {np.abs(raw[:, 0]).max():.3g} s; column 0 is seconds (below {MAX_TIME_S:.0e}), "
                             "not milliseconds or nanoseconds")
    groundtruth = None
    gt_path = seq_dir / GROUNDTRUTH_FILE
    if gt_path.exists():
        gt = _load_matrix(gt_path, 8)
        if len(gt) != len(raw) or not np.allclose(gt[:, 0], raw[:, 0]):
            raise RecordingError(f"{gt_path}: must have the same rows and times as {RAWDATA_FILE}")
        groundtruth = GroundTruth(t_s=gt[:, 0], pos_m=gt[:, 1:4], quat_wxyz=gt[:, 4:8])
    info = _load_info(seq_dir / INFO_FILE)
    return Recording(
        t_s=raw[:, 0],
        gyro_radps=raw[:, 1:4],
        acc_mps2=raw[:, 4:7],
        mag_uT=raw[:, 7:10],
        quat_wxyz=raw[:, 10:14],
        groundtruth=groundtruth,
        info=info,
    )


def list_sequences(root: Path | str, split: str) -> list[Path]:
    """Sequence directories of one split, sorted by name."""
    if split not in SPLITS:
        raise RecordingError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    split_dir = Path(root) / split
    if not split_dir.is_dir():
        return []
    return sorted(p for p in split_dir.iterdir() if (p / RAWDATA_FILE).is_file())


def read_split(root: Path | str, split: str) -> dict[str, Recording]:
    """Every recording of one split, by sequence name, in name order."""
    return {path.name: read_recording(path) for path in list_sequences(root, split)}


def _load_info(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        info = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise RecordingError(f"{path}: not valid JSON ({type(exc).__name__})") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot be read ({exc.strerror})") from None
    if not isinstance(info, dict):
        raise RecordingError(f"{path}: must hold a JSON object, not a {type(info).__name__}")
    return info


def load_numeric_npy(path: Path) -> np.ndarray:
    """An .npy array of numbers, or a ``RecordingError`` naming what the file holds instead."""
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise RecordingError(f"{path}: not a readable .npy array ({exc})") from None
    if data.dtype.kind not in "fiu":
        raise RecordingError(f"{path}: holds {data.dtype} values; a recording holds numbers (float64)")
    return data


def _load_matrix(path: Path, columns: int, nan_columns: slice | None = None) -> np.ndarray:
    data = load_numeric_npy(path)
    if data.ndim != 2 or data.shape[1] != columns:
        raise RecordingError(f"{path}: expected shape (N, {columns}), found {data.shape}")
    if len(data) < 2:
        raise RecordingError(f"{path}: holds {len(data)} rows; a recording needs at least 2")
    data = data.astype(np.float64)
    finite = np.isfinite(data)
    if nan_columns is not None:
        finite[:, nan_columns] = True  # a missing magnetometer is NaN by convention
    if not finite.all():
        row, col = np.argwhere(~finite)[0]
        raise RecordingError(f"{path}: non-finite value in row {row}, column {col}")
    return data


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def wire_samples(recording: Recording) -> np.ndarray:
    """The recording as a CH110 would deliver it: encoded as 0x91 frames and decoded.

    Replay, training and the benchmarks read recordings through this, so they see the same
    float32 values, unit conversions and millisecond timestamps as the live daemon reading
    the emulator streaming the same recording.
    """
    time_ms = np.rint(recording.t_s * 1000.0).astype(np.int64)
    samples, _ = decode_capture(encode_imusol_frames(to_samples(recording), time_ms))
    if not recording.has_magnetometer:
        samples["mag_uT"] = np.nan  # the wire has no "absent"; the recording knows
    return samples
