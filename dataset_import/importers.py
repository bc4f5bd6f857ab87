"""Bring recordings from elsewhere into the reference layout: ``neurit-import``.

Formats
-------
``neurit``  the NeurIT layout: a sequence directory (``rawdata.npy``, validated and copied)
            or a raw HDF5 recording with ``synced/{time, gyro, acce, magnet, rv}`` and
            ``pose/{time, fastlio_pos, fastlio_ori}``.
``ronin``   RoNIN ``data.hdf5``: ``synced/{time, gyro, acce, magnet, game_rv}`` and
            ``pose/{tango_pos, tango_ori}``.
``ridi``    RIDI ``processed/data.csv`` (or a directory holding it): ``time`` (ns), then
            ``gyro``, ``acce``, ``linacce``, ``grav``, ``magnet``, ``pos``, ``ori``, ``rv``.
``generic`` any IMU, documented below.
``ch110``   a raw CH110 byte stream (``neurit-ch110 record``, or the daemon's capture),
            decoded with the daemon's decoder; the device clock and the onboard
            orientation are kept.
``rosbag2`` a ROS 2 bag (SQLite 3 or MCAP storage) or an ``.mcap`` file: an IMU topic, an
            optional magnetometer topic and ground-truth topic (``dataset_import.rosbag``;
            ``--imu-topic``, ``--mag-topic``, ``--gt-topic``, guessed when one fits).
``morpinet`` one IMU of the MoRPINet RC car (github.com/ansfl/MoRPINet):
            ``dataset/syncdata/imu/IMU_<trajectory>_<unit>.npy``, (N, 6) accelerometer
            m/s^2 then gyroscope deg/s at 120 Hz in a z-down frame, with the trajectory's
            RTK positions ``dataset/syncdata/rtk/ned_<trajectory>.npy`` (north, east, down,
            10 Hz, one per 12 IMU samples from the first). The sensor frame is turned to
            z up (y and z negated); no magnetometer, no orientation. Unit 5 is refused:
            this project holds it out, unseen, for an independent check.

Generic layout
--------------
A directory holding ``imu.csv`` (header row) or ``imu.npy`` (with ``columns.json``, a JSON
list of column names), and optionally ``groundtruth.csv`` / ``groundtruth.npy`` likewise;
or one IMU table, such as the CSV ``neurit-ch110 decode --format csv`` writes (the column
names are the sample schema's, ``firmware_io.schema.column_names``). ``--groundtruth FILE``
(TUM or a table) gives the ground truth of a table or a CH110 capture.
Column names carry their unit, and values are converted on the way in:

=============== ===================================================== ===========
quantity        columns                                               required
=============== ===================================================== ===========
time            ``t_s`` | ``t_ms`` | ``t_us`` | ``t_ns``              yes
gyroscope       ``gyro_{x,y,z}_radps`` | ``gyro_{x,y,z}_dps``         yes
accelerometer   ``acc_{x,y,z}_mps2`` | ``acc_{x,y,z}_g``              yes
magnetometer    ``mag_{x,y,z}_uT`` | ``_nT`` | ``_mT`` | ``_gauss``  no (6-axis)
orientation     ``quat_{w,x,y,z}`` (sensor to navigation)             no
ground truth    ``t_*``, ``pos_{x,y,z}_m`` | ``_mm``, ``quat_{w,x,y,z}`` (optional)
=============== ===================================================== ===========

Accelerometer values are specific force (gravity included), in the sensor frame, as are
the gyroscope and magnetometer. Any sample rate: everything is resampled to ``--rate``
(200 Hz by default), low-passed first when the source is faster. Without an orientation
``sim.attitude`` estimates one from the gyroscope and accelerometer (a Mahony filter with
gyro bias estimation, smooth accelerometer trust and still-period bias updates), or the
9-axis complementary filter ``sim.fusion.mahony`` with ``--fusion 9axis``. Ground truth at a lower rate is interpolated (linear
positions, spherical-linear orientation) and cropped to the span both cover.

Before anything is resampled, ``dataset_import.plausibility`` checks that the numbers agree with
the units and frame the columns claim (a time column that gives an impossible rate or
disagrees with ``--source-rate``, deg/s under ``_radps`` or the reverse, g under
``_mps2``, a mirrored axis) and refuses with the column's name; ``--allow CHECK``
overrides one for data known to be right.

Frames: the navigation frame is the onboard (or computed) orientation's. Ground-truth
positions come in ENU, NED or latitude/longitude/height (``--gt-frame enu|ned|lla``;
``lat_deg, lon_deg, height_m`` columns for the last) and are converted to ENU
(``dataset_import.groundtruth``), then start at zero. An ENU ground truth with an orientation is
turned about the vertical so that its yaw agrees with the onboard yaw at the first
sample (as RoNIN's own tools do); without one, its course over the first stretch of
motion is matched with the IMU's yaw, and ``info.json`` records the fitted offset and
its residual (``groundtruth_heading``). Ground truth from another system (generic, ch110)
may run on another clock: with an orientation, the offset is estimated by
cross-correlating its yaw rate with the gyro's turn rate (``groundtruth_clock``), or
given with ``--gt-clock-offset``.
"""
from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import sys
from collections.abc import Set
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_io.decoder import decode_capture
from firmware_io.recording import GroundTruth, Recording, RecordingError, load_numeric_npy, read_recording, write_recording
from firmware_io.resample import interpolate, resample_imu, uniform_grid
from firmware_io.rotations import quat_about_z, quat_multiply, quat_rotate, quat_yaw, slerp
from firmware_io.schema import STANDARD_GRAVITY_MPS2
from firmware_io.tum import TumFormatError, read_tum
from sim.attitude import AttitudeConfig, estimate_orientation, still_windows
from sim.fusion import mahony
from dataset_import.groundtruth import (GT_FRAMES, GroundTruthFrameError, estimate_clock_offset, fit_heading, groundtruth_yaw_rate,
                             held_rows, to_enu, vertical_rate)
from dataset_import.plausibility import CHECKS, ImplausibleData, check_heading_residual, check_imu, sample_rate_hz
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

FORMATS = ("neurit", "ronin", "ridi", "generic", "ch110", "rosbag2", "morpinet")


class ImportFormatError(ValueError):
    """A source file is not what its format says; the message names the file, column or value."""


TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
GYRO_UNITS = {"radps": 1.0, "dps": np.pi / 180.0}
ACC_UNITS = {"mps2": 1.0, "g": STANDARD_GRAVITY_MPS2}
MAG_UNITS = {"uT": 1.0, "nT": 1e-3, "mT": 1e3, "gauss": 100.0}
POS_UNITS = {"m": 1.0, "mm": 1e-3}
LLA_COLUMNS = ("lat_deg", "lon_deg", "height_m")
GAP_FACTOR = 10.0  # a step this many sample intervals long is a gap, not jitter
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 1000.0  # a resampling grid beyond these is a typo, and 1e7 Hz runs for minutes


@dataclass
class RawImu:
    """A recording as read, before resampling; SI units, any rate."""

    t_s: np.ndarray
    gyro_radps: np.ndarray
    acc_mps2: np.ndarray
    mag_uT: np.ndarray | None
    quat_wxyz: np.ndarray | None
    gt_t_s: np.ndarray | None = None
    gt_pos_m: np.ndarray | None = None
    gt_quat_wxyz: np.ndarray | None = None
    # how the source names its time, gyro and accelerometer data, for messages
    columns: dict[str, str] = field(default_factory=lambda: {"t": "time", "gyro": "gyroscope", "acc": "accelerometer"})


# -- table reading ------------------------------------------------------------------------
def read_table(path: Path) -> dict[str, np.ndarray]:
    """Columns of a CSV (header row) or NPY (+ columns.json) file, as float arrays."""
    if path.suffix == ".npy":
        names_path = path.parent / "columns.json"
        if not names_path.exists():
            raise ImportFormatError(f"{path}: an .npy table needs {names_path.name} beside it, a JSON list of column names")
        try:
            names = json.loads(names_path.read_bytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ImportFormatError(f"{names_path}: not valid JSON ({type(exc).__name__})") from None
        if isinstance(names, dict):
            names = names.get(path.stem)
        try:
            data = load_numeric_npy(path)
        except RecordingError as exc:
            raise ImportFormatError(str(exc)) from None
        if data.ndim != 2 or not isinstance(names, list) or data.shape[1] != len(names):
            raise ImportFormatError(f"{path}: shape {data.shape} does not match the {len(names or [])} names in {names_path.name}")
        return {str(name): data[:, i].astype(np.float64) for i, name in enumerate(names)}
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader)]
            rows = list(reader)
    except StopIteration:
        raise ImportFormatError(f"{path}: empty file") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ImportFormatError(f"{path}: not a text CSV file ({type(exc).__name__}: {str(exc)[:80]})") from None
    if not rows:
        raise ImportFormatError(f"{path}: no data rows under the header")
    columns: dict[str, np.ndarray] = {}
    for c, name in enumerate(header):
        values = np.empty(len(rows))
        for r, row in enumerate(rows):
            try:
                values[r] = float(row[c])
            except (ValueError, IndexError):
                text = row[c] if c < len(row) else "<missing>"
                raise ImportFormatError(f"{path}: row {r + 2}, column {name!r}: {text!r} is not a number") from None
        columns[name] = values
    return columns


def _pick(columns: dict[str, np.ndarray], path: Path, what: str, prefix: str, axes: str, units: dict[str, float], required: bool = True):
    """Stack ``prefix_<axis>_<unit>`` columns in SI; the unit is whichever is present."""
    for unit, scale in units.items():
        names = [f"{prefix}_{axis}_{unit}" if unit else f"{prefix}_{axis}" for axis in axes]
        if names[0] in columns:
            missing = [n for n in names if n not in columns]
            if missing:
                raise ImportFormatError(f"{path}: has {names[0]} but no {missing[0]}")
            return np.column_stack([columns[n] for n in names]) * scale
    if required:
        choices = " or ".join(f"{prefix}_{axes[0]}_{u}" if u else f"{prefix}_{axes[0]}" for u in units)
        raise ImportFormatError(f"{path}: no {what} columns (expected {choices}, ...)")
    return None


def _column(columns: dict[str, np.ndarray], prefix: str, axis: str, units: dict[str, float]) -> str:
    """The name of the first axis's column as the file spells it, unit included."""
    return next(f"{prefix}{axis}_{unit}" for unit in units if f"{prefix}{axis}_{unit}" in columns)


def _time(columns: dict[str, np.ndarray], path: Path) -> np.ndarray:
    for unit, scale in TIME_UNITS.items():
        if f"t_{unit}" in columns:
            t = columns[f"t_{unit}"] * scale
            back = np.flatnonzero(np.diff(t) <= 0)
            if back.size:
                raise ImportFormatError(f"{path}: column t_{unit}: time does not increase at row {back[0] + 3}")
            return t
    raise ImportFormatError(f"{path}: no time column (expected one of {', '.join('t_' + u for u in TIME_UNITS)})")


def _check_finite(path: Path, **arrays) -> None:
    for name, a in arrays.items():
        if a is not None and not np.isfinite(a).all():
            row = int(np.argwhere(~np.isfinite(a))[0][0])
            raise ImportFormatError(f"{path}: {name} is not finite at row {row + 2}")


def _find(src: Path, stem: str) -> Path | None:
    for suffix in (".csv", ".npy"):
        if (src / f"{stem}{suffix}").exists():
            return src / f"{stem}{suffix}"
    return None


def _absent_if_nan(values: np.ndarray | None) -> np.ndarray | None:
    """A column group that is NaN throughout (a decoded stream without it) is absent."""
    return None if values is None or np.isnan(values).all() else values


def read_imu_table(imu_path: Path) -> RawImu:
    """The IMU columns of one table (``imu.csv``, or a CSV that ``neurit-ch110 decode`` wrote)."""
    cols = read_table(imu_path)
    t = _time(cols, imu_path)
    gyro = _pick(cols, imu_path, "gyroscope", "gyro", "xyz", GYRO_UNITS)
    acc = _pick(cols, imu_path, "accelerometer", "acc", "xyz", ACC_UNITS)
    mag = _absent_if_nan(_pick(cols, imu_path, "magnetometer", "mag", "xyz", MAG_UNITS, required=False))
    quat = _absent_if_nan(_pick(cols, imu_path, "orientation", "quat", "wxyz", {"": 1.0}, required=False))
    _check_finite(imu_path, gyroscope=gyro, accelerometer=acc, magnetometer=mag, orientation=quat)
    return RawImu(t, gyro, acc, mag, quat, columns={
        "t": f"{imu_path.name}: {_column(cols, 't', '', TIME_UNITS)}",
        "gyro": f"{imu_path.name}: {_column(cols, 'gyro', '_x', GYRO_UNITS)}",
        "acc": f"{imu_path.name}: {_column(cols, 'acc', '_x', ACC_UNITS)}",
    })


def read_groundtruth(raw: RawImu, gt_path: Path, gt_frame: str = "enu") -> None:
    """Ground truth from a TUM file (``.tum`` or ``.txt``: ``t x y z qx qy qz qw``) or a table."""
    if gt_path.suffix in (".tum", ".txt"):
        try:
            table = read_tum(gt_path)
        except (OSError, TumFormatError) as exc:
            raise ImportFormatError(str(exc)) from None
        raw.gt_t_s, raw.gt_pos_m, raw.gt_quat_wxyz = table[:, 0], table[:, 1:4], table[:, [7, 4, 5, 6]]
        return
    gcols = read_table(gt_path)
    raw.gt_t_s = _time(gcols, gt_path)
    if gt_frame == "lla":
        missing = [name for name in LLA_COLUMNS if name not in gcols]
        if missing:
            raise ImportFormatError(f"{gt_path}: --gt-frame lla needs columns {', '.join(LLA_COLUMNS)}; no {missing[0]}")
        raw.gt_pos_m = np.column_stack([gcols[name] for name in LLA_COLUMNS])
    else:
        raw.gt_pos_m = _pick(gcols, gt_path, "position", "pos", "xyz", POS_UNITS)
    raw.gt_quat_wxyz = _pick(gcols, gt_path, "orientation", "quat", "wxyz", {"": 1.0}, required=False)
    _check_finite(gt_path, position=raw.gt_pos_m, orientation=raw.gt_quat_wxyz)


def read_generic(src: Path) -> RawImu:
    """The IMU table of a directory holding ``imu.csv``/``imu.npy``, or one IMU table."""
    if src.is_file():
        return read_imu_table(src)
    imu_path = _find(src, "imu")
    if imu_path is None:
        raise ImportFormatError(f"{src}: no imu.csv or imu.npy")
    return read_imu_table(imu_path)


def read_ch110_capture(path: Path, rate_hz: float | None = None) -> RawImu:
    """A raw CH110 byte stream (``neurit-ch110 record``, or the daemon's capture), decoded
    with the daemon's own decoder: the device clock and the onboard orientation are kept."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ImportFormatError(f"{path}: cannot read the capture ({exc})") from None
    samples, stats = decode_capture(data, rate_hz=rate_hz)
    if len(samples) < 2:
        raise ImportFormatError(f"{path}: {len(samples)} samples decoded from {len(data)} bytes: not a CH110 capture "
                                f"({stats.crc_errors} CRC errors)")
    t = samples["t_s"]
    if not np.isfinite(t).all():
        raise ImportFormatError(f"{path}: its frames carry no device time (no 0x91 system time): pass --source-rate")
    log.info("decoded %d samples from %s (%d CRC errors, %d bytes skipped)", len(samples), path, stats.crc_errors,
             stats.bytes_skipped)
    as_float = {field: samples[field].astype(np.float64) for field in ("gyro_radps", "acc_mps2", "mag_uT", "quat_wxyz")}
    return RawImu(t.astype(np.float64), as_float["gyro_radps"], as_float["acc_mps2"], _absent_if_nan(as_float["mag_uT"]),
                  _absent_if_nan(as_float["quat_wxyz"]),
                  columns={"t": f"{path.name}: device clock", "gyro": f"{path.name}: gyroscope", "acc": f"{path.name}: accelerometer"})


def read_rosbag2(src: Path, imu_topic: str | None, mag_topic: str | None, gt_topic: str | None) -> RawImu:
    from dataset_import.rosbag import BagError, read_bag

    try:
        bag = read_bag(src, imu_topic, mag_topic, gt_topic)
    except BagError as exc:
        raise ImportFormatError(str(exc)) from None
    topics = bag["topics"]
    return RawImu(bag["t_s"], bag["gyro_radps"], bag["acc_mps2"], bag["mag_uT"], bag["quat_wxyz"], bag["gt_t_s"],
                  bag["gt_pos_m"], bag["gt_quat_wxyz"],
                  columns={"t": f"{topics['imu']}: header stamps", "gyro": f"{topics['imu']}: angular_velocity",
                           "acc": f"{topics['imu']}: linear_acceleration"})


MORPINET_RATE_HZ = 120.0
MORPINET_RTK_EVERY = 12  # IMU samples per RTK fix
MORPINET_HELD_OUT_UNIT = "5"
# The sync files' frame has z down (x forward, y right); ours has z up: a half turn about x.
MORPINET_TO_Z_UP = np.array([1.0, -1.0, -1.0])


def read_morpinet(path: Path) -> RawImu:
    """One IMU of a MoRPINet trajectory, with the trajectory's RTK positions (NED)."""
    name = path.name
    parts = path.stem.split("_")
    if path.suffix != ".npy" or len(parts) != 3 or parts[0] != "IMU" or not parts[2].isdigit():
        raise ImportFormatError(f"{path}: a MoRPINet IMU file is named IMU_<trajectory>_<unit>.npy")
    trajectory, unit = parts[1], parts[2]
    if unit == MORPINET_HELD_OUT_UNIT:
        raise ImportFormatError(f"{path}: MoRPINet's unit {MORPINET_HELD_OUT_UNIT} is held out for an independent check "
                                "and is never imported here; use units 1-4")
    rtk_path = path.parent.parent / "rtk" / f"ned_{trajectory}.npy"
    if not rtk_path.exists():
        raise ImportFormatError(f"{path}: its RTK positions {rtk_path} are missing (dataset/syncdata/rtk/ beside imu/)")
    try:
        imu, ned = load_numeric_npy(path), load_numeric_npy(rtk_path)
    except RecordingError as exc:
        raise ImportFormatError(str(exc)) from None
    if imu.ndim != 2 or imu.shape[1] != 6 or len(imu) < 2:
        raise ImportFormatError(f"{path}: shape {imu.shape}, expected (N, 6): accelerometer m/s^2, then gyroscope deg/s")
    if ned.ndim != 2 or ned.shape[1] != 3 or len(ned) < 2:
        raise ImportFormatError(f"{rtk_path}: shape {ned.shape}, expected (M, 3): north, east, down in m")
    if (len(ned) - 1) * MORPINET_RTK_EVERY >= len(imu) + MORPINET_RTK_EVERY:
        raise ImportFormatError(f"{rtk_path}: {len(ned)} fixes outlast {name}'s {len(imu)} samples: not the same trajectory")
    for file, values in ((path, imu), (rtk_path, ned)):
        if not np.isfinite(values).all():
            raise ImportFormatError(f"{file}: not finite at row {int(np.argwhere(~np.isfinite(values))[0][0])} (from 0)")
    return RawImu(t_s=np.arange(len(imu)) / MORPINET_RATE_HZ,
                  gyro_radps=np.deg2rad(imu[:, 3:]) * MORPINET_TO_Z_UP, acc_mps2=imu[:, :3] * MORPINET_TO_Z_UP,
                  mag_uT=None, quat_wxyz=None,
                  gt_t_s=np.arange(len(ned)) * MORPINET_RTK_EVERY / MORPINET_RATE_HZ, gt_pos_m=ned.astype(np.float64),
                  columns={"t": f"{name}: sample index / 120 Hz", "gyro": f"{name}: columns 4-6 (deg/s)",
                           "acc": f"{name}: columns 1-3 (m/s^2)"})


def _h5(path: Path):
    try:
        import h5py
    except ModuleNotFoundError:
        raise ImportFormatError("reading HDF5 recordings needs h5py: pip install 'neurit-edge[formats]'") from None
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise ImportFormatError(f"{path}: not a readable HDF5 file ({exc})") from None


def _dataset(f, path: Path, key: str, width: int | None) -> np.ndarray:
    if key not in f:
        raise ImportFormatError(f"{path}: no dataset {key!r}")
    data = np.asarray(f[key], dtype=np.float64)
    if width is not None and (data.ndim != 2 or data.shape[1] != width):
        raise ImportFormatError(f"{path}: {key} has shape {data.shape}, expected (N, {width})")
    return data


def read_ronin(path: Path) -> RawImu:
    if path.is_dir():
        path = path / "data.hdf5"
    with _h5(path) as f:
        t = _dataset(f, path, "synced/time", None).reshape(-1)
        raw = RawImu(
            t_s=t,
            gyro_radps=_dataset(f, path, "synced/gyro", 3),
            acc_mps2=_dataset(f, path, "synced/acce", 3),
            mag_uT=_dataset(f, path, "synced/magnet", 3) if "synced/magnet" in f else None,
            quat_wxyz=_dataset(f, path, "synced/game_rv", 4),
            gt_t_s=t,
            gt_pos_m=_dataset(f, path, "pose/tango_pos", 3),
            gt_quat_wxyz=_dataset(f, path, "pose/tango_ori", 4),
        )
    return raw


def read_neurit_hdf5(path: Path) -> RawImu:
    with _h5(path) as f:
        return RawImu(
            t_s=_dataset(f, path, "synced/time", None).reshape(-1),
            gyro_radps=_dataset(f, path, "synced/gyro", 3),
            acc_mps2=_dataset(f, path, "synced/acce", 3),
            mag_uT=_dataset(f, path, "synced/magnet", 3) if "synced/magnet" in f else None,
            quat_wxyz=_dataset(f, path, "synced/rv", 4),
            gt_t_s=_dataset(f, path, "pose/time", None).reshape(-1),
            gt_pos_m=_dataset(f, path, "pose/fastlio_pos", 3),
            gt_quat_wxyz=_dataset(f, path, "pose/fastlio_ori", 4),
        )


RIDI_GROUPS = {"gyro": "xyz", "acce": "xyz", "magnet": "xyz", "pos": "xyz", "ori": "wxyz", "rv": "wxyz"}


def read_ridi(path: Path) -> RawImu:
    if path.is_dir():
        path = path / "processed" / "data.csv" if (path / "processed" / "data.csv").exists() else path / "data.csv"
    if not path.exists():
        raise ImportFormatError(f"{path}: no RIDI data.csv")
    cols = read_table(path)
    if "time" not in cols:
        raise ImportFormatError(f"{path}: no 'time' column (RIDI stores nanoseconds)")
    t = cols["time"] * 1e-9
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise ImportFormatError(f"{path}: column 'time': time does not increase at row {back[0] + 3}")
    groups = {}
    for group, axes in RIDI_GROUPS.items():
        names = [f"{group}_{axis}" for axis in axes]
        missing = [n for n in names if n not in cols]
        if missing:
            raise ImportFormatError(f"{path}: no column {missing[0]!r}")
        groups[group] = np.column_stack([cols[n] for n in names])
    _check_finite(path, **groups)
    return RawImu(t, groups["gyro"], groups["acce"], groups["magnet"], groups["rv"], t, groups["pos"], groups["ori"])


# -- to the reference layout --------------------------------------------------------------
def _drop_held_fixes(raw: RawImu) -> None:
    held = held_rows(raw.gt_pos_m)
    if (~held).sum() < 2:
        raise ImportFormatError(f"ground truth: all {len(held)} rows hold one position: it never moves")
    if held.any():
        log.info("ground truth: %d of %d rows repeat the previous position (a slower receiver logged at a higher rate); "
                 "keeping the %d fixes", int(held.sum()), len(held), int((~held).sum()))
        raw.gt_t_s, raw.gt_pos_m = raw.gt_t_s[~held], raw.gt_pos_m[~held]
        raw.gt_quat_wxyz = raw.gt_quat_wxyz[~held] if raw.gt_quat_wxyz is not None else None


def _fit_clock(raw: RawImu, gt_frame: str) -> tuple[float, dict | None]:
    """The seconds to add to the ground truth's times, estimated from the yaw rates, and
    what to record of it; zero (nothing recorded) where it cannot be estimated but the
    two spans overlap."""
    overlap = min(raw.t_s[-1], raw.gt_t_s[-1]) > max(raw.t_s[0], raw.gt_t_s[0])
    try:
        if raw.gt_quat_wxyz is None or gt_frame != "enu":
            raise GroundTruthFrameError("its clock offset is estimated from its orientation, and it has none "
                                        "(pass --gt-clock-offset SECONDS if the clocks differ)")
        fitted = estimate_clock_offset(raw.t_s, vertical_rate(raw.gyro_radps, raw.acc_mps2), raw.gt_t_s,
                                       groundtruth_yaw_rate(raw.gt_t_s, quat_yaw(raw.gt_quat_wxyz)))
    except GroundTruthFrameError as exc:
        if not overlap:
            raise ImportFormatError(f"ground truth: {exc}") from None
        log.warning("ground truth: %s; taken to share the IMU's clock", exc)
        return 0.0, None
    log.info("ground-truth clock: %+.3f s from the IMU's (yaw-rate correlation %.2f)", fitted.offset_s, fitted.correlation)
    if fitted.correlation < 0.5:
        log.warning("the ground truth's turns match the IMU's only weakly (correlation %.2f): check its clock and frame",
                    fitted.correlation)
    # within a sample of zero the clocks agree: the estimate's own error is that large
    applied = 0.0 if abs(fitted.offset_s) < 1.0 / sample_rate_hz(raw.t_s) else fitted.offset_s
    return applied, fitted.as_dict() | {"applied_s": applied}


def to_recording(raw: RawImu, rate_hz: float = 200.0, fusion: str = "6axis", source: str = "",
                 source_rate_hz: float | None = None, allow: Set[str] = frozenset(), gt_frame: str = "enu",
                 gt_clock_offset_s: float | None = 0.0, gyro_bias_radps: np.ndarray | None = None) -> Recording:
    """Check the data is plausible, resample to ``rate_hz``, fill in a missing orientation
    (from ``gyro_bias_radps``, the unit's calibration, where it does not start still),
    bring the ground truth (in ``gt_frame``) onto the IMU's clock (``gt_clock_offset_s``
    seconds later, or estimated when None) and into the navigation frame. ``allow`` names
    the plausibility checks to skip."""
    check_imu(raw.t_s, raw.gyro_radps, raw.acc_mps2, raw.columns, source_rate_hz, allow)
    clock = None
    if raw.gt_t_s is not None:
        _drop_held_fixes(raw)
        offset, clock = (gt_clock_offset_s, None) if gt_clock_offset_s is not None else _fit_clock(raw, gt_frame)
        if offset:
            raw.gt_t_s = raw.gt_t_s + offset
            clock = clock or {"method": "given", "offset_s": float(offset), "applied_s": float(offset)}
    t_start, t_end = raw.t_s[0], raw.t_s[-1]
    if raw.gt_t_s is not None:
        t_start, t_end = max(t_start, raw.gt_t_s[0]), min(t_end, raw.gt_t_s[-1])
        if t_end <= t_start:
            raise ImportFormatError("the ground truth does not overlap the IMU recording in time")
    t = uniform_grid(t_start, t_end, rate_hz)
    if len(t) < 2:
        raise ImportFormatError(f"recording spans {t_end - t_start:.3f} s: too short to resample at {rate_hz:g} Hz")
    steps = np.diff(raw.t_s)
    gaps = steps > GAP_FACTOR * np.median(steps)
    if gaps.any():
        log.warning("the source has %d gaps in time (longest %.3f s at %.3f s); the resampling interpolates across them",
                    int(gaps.sum()), float(steps[gaps].max()), float(raw.t_s[:-1][gaps][np.argmax(steps[gaps])]))
    gyro = resample_imu(raw.t_s, raw.gyro_radps, t)
    acc = resample_imu(raw.t_s, raw.acc_mps2, t)
    mag = resample_imu(raw.t_s, raw.mag_uT, t) if raw.mag_uT is not None else np.full((len(t), 3), np.nan)
    gyro_bias = None
    if raw.quat_wxyz is not None:
        quat = slerp(raw.t_s, raw.quat_wxyz, t)
        orientation = "recorded"
    else:
        if fusion == "9axis" and raw.mag_uT is None:
            raise ImportFormatError("--fusion 9axis needs a magnetometer, and this recording has none")
        if fusion == "9axis":
            quat = mahony(t, gyro, acc, mag)
            orientation = "computed: mahony 9axis"
        else:
            quat, bias = estimate_orientation(t, gyro, acc, gyro_bias_radps=gyro_bias_radps)
            orientation = "computed: sim.attitude (ahrs Mahony, gyro bias from still periods)"
            gyro_bias = {"start": np.rad2deg(bias[0]).round(4).tolist(), "end": np.rad2deg(bias[-1]).round(4).tolist(),
                         "calibration": None if gyro_bias_radps is None else np.rad2deg(gyro_bias_radps).round(4).tolist()}
            still = float(np.mean(still_windows(gyro, acc, rate_hz, AttitudeConfig())))
            if still == 0.0 and gyro_bias_radps is None:
                log.warning("the IMU is never still in this recording: its gyro bias is only estimated on the tilt axes, "
                            "and the yaw drifts with the vertical axis's bias (--gyro-bias gives a calibration)")
            log.info("orientation: still %.0f %% of the time, gyro bias %s deg/s at the start, %s at the end", 100 * still,
                     np.round(np.rad2deg(bias[0]), 2).tolist(), np.round(np.rad2deg(bias[-1]), 2).tolist())
    groundtruth = None
    heading = None
    if raw.gt_t_s is not None:
        gt_quat_src = raw.gt_quat_wxyz
        if gt_quat_src is not None and gt_frame != "enu":
            log.warning("ground truth in %s: its orientation is dropped (only ENU orientations are read) and its heading "
                        "is fitted from its course", gt_frame)
            gt_quat_src = None
        try:
            pos = interpolate(raw.gt_t_s, to_enu(raw.gt_pos_m, gt_frame), t)
            pos = pos - pos[0]
            if gt_quat_src is not None:
                gt_quat = slerp(raw.gt_t_s, gt_quat_src, t)
                offset = float(quat_yaw(gt_quat[0]) - quat_yaw(quat[0]))
                heading = {"method": "orientation", "offset_deg": float(np.rad2deg(offset))}
            else:
                fit = fit_heading(t, pos, t, quat_yaw(quat))
                check_heading_residual(fit.residual_rad, gt_frame, allow, fit.mirrored_residual_rad)
                offset, heading = fit.offset_rad, fit.as_dict()
                gt_quat = np.tile([1.0, 0, 0, 0], (len(t), 1))
                log.info("ground-truth heading: %.1f deg off the IMU's yaw, residual %.1f deg over %.0f s of motion",
                         heading["offset_deg"], heading["residual_deg"], fit.span_s)
        except GroundTruthFrameError as exc:
            raise ImportFormatError(f"ground truth: {exc}") from None
        turn = quat_about_z(-offset)
        pos = quat_rotate(turn, pos)
        gt_quat = quat_multiply(np.broadcast_to(turn, gt_quat.shape), gt_quat)
        groundtruth = GroundTruth(t_s=t, pos_m=pos, quat_wxyz=gt_quat)
    info = {
        "source": source,
        "rate_hz": rate_hz,
        "source_rate_hz": float(1.0 / np.median(np.diff(raw.t_s))),
        "orientation": orientation,
        "gyro_bias_dps": gyro_bias,
        "magnetometer": raw.mag_uT is not None,
        "groundtruth_frame": gt_frame if raw.gt_t_s is not None else None,
        "groundtruth_heading": heading,
        "groundtruth_clock": clock,
    }
    return Recording(t, gyro, acc, mag, quat, groundtruth, info)


def import_recording(fmt: str, src: Path, rate_hz: float = 200.0, fusion: str = "6axis",
                     source_rate_hz: float | None = None, allow: Set[str] = frozenset(), gt_frame: str = "enu",
                     groundtruth: Path | None = None, gt_clock_offset_s: float | None = None,
                     topics: dict[str, str | None] | None = None, gyro_bias_radps: np.ndarray | None = None) -> Recording:
    """``gt_clock_offset_s`` applies to ground truth from another system (the generic and
    ch110 formats): None estimates it; the other formats share one clock by construction.
    ``topics`` (rosbag2): ``imu``, ``mag``, ``gt`` topic names, None to guess.
    ``gyro_bias_radps``: the unit's gyro bias from a calibration, for an estimated orientation."""
    src = Path(src)
    if not src.exists():
        raise ImportFormatError(f"{src}: no such file or directory")
    for name, rate in (("--rate", rate_hz), ("--source-rate", source_rate_hz)):
        if rate is not None and not (math.isfinite(rate) and MIN_RATE_HZ <= rate <= MAX_RATE_HZ):
            raise ImportFormatError(f"{name} {rate:g} Hz: an IMU rate is between {MIN_RATE_HZ:g} and {MAX_RATE_HZ:g} Hz")
    if fmt == "neurit":
        if src.is_dir():
            try:
                return read_recording(src)
            except RecordingError as exc:
                raise ImportFormatError(str(exc)) from None
        raw = read_neurit_hdf5(src)
    elif fmt == "ronin":
        raw = read_ronin(src)
    elif fmt == "ridi":
        raw = read_ridi(src)
    elif fmt == "generic":
        raw = read_generic(src)
        groundtruth = groundtruth or (_find(src, "groundtruth") if src.is_dir() else None)
    elif fmt == "ch110":
        raw = read_ch110_capture(src, source_rate_hz)
    elif fmt == "rosbag2":
        topics = topics or {}
        raw = read_rosbag2(src, topics.get("imu"), topics.get("mag"), topics.get("gt"))
    elif fmt == "morpinet":
        raw = read_morpinet(src)
        gt_frame = "ned"  # the format's own
    else:
        raise ImportFormatError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
    if groundtruth is not None:
        if fmt not in ("generic", "ch110"):
            raise ImportFormatError(f"--groundtruth goes with the generic and ch110 formats; {fmt} brings its own")
        if not Path(groundtruth).exists():
            raise ImportFormatError(f"{groundtruth}: no such ground-truth file")
        read_groundtruth(raw, Path(groundtruth), gt_frame)
    return to_recording(raw, rate_hz, fusion, source=f"{fmt}:{src}", source_rate_hz=source_rate_hz, allow=allow, gt_frame=gt_frame,
                        gt_clock_offset_s=gt_clock_offset_s if fmt in ("generic", "ch110") else 0.0, gyro_bias_radps=gyro_bias_radps)


def _clock_offset(text: str) -> float | None:
    return None if text == "auto" else float(text)


def _gyro_bias(text: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) and abs(v) < 30.0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: three finite rates X,Y,Z in deg/s, each under 30")
    return np.deg2rad(values)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="neurit-import", description="Convert a recording into the reference layout.")
    parser.add_argument("--format", choices=FORMATS, required=True)
    parser.add_argument("src", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="sequence directory to write")
    parser.add_argument("--rate", type=float, default=200.0, help="target sample rate, Hz")
    parser.add_argument("--fusion", choices=("6axis", "9axis"), default="6axis", help="filter for a missing orientation")
    parser.add_argument("--source-rate", type=float, help="the rate the IMU was set to, Hz: refuse a time column that disagrees")
    parser.add_argument("--allow", action="append", choices=CHECKS, default=[], metavar="CHECK",
                        help=f"skip a plausibility check for data known to be right ({', '.join(CHECKS)}); repeatable")
    parser.add_argument("--groundtruth", type=Path, help="ground truth for the generic and ch110 formats: TUM (.tum, .txt) or CSV")
    parser.add_argument("--gt-clock-offset", type=_clock_offset, default=None, metavar="auto|SECONDS",
                        help="seconds to add to the ground truth's times (generic, ch110); auto (default) estimates it")
    parser.add_argument("--gt-frame", choices=GT_FRAMES, default="enu",
                        help="the ground truth's frame: pos_{x,y,z}_m in ENU or NED, or lat_deg, lon_deg, height_m")
    parser.add_argument("--imu-topic", help="rosbag2: the sensor_msgs/msg/Imu topic (guessed when the bag has one)")
    parser.add_argument("--mag-topic", help="rosbag2: the sensor_msgs/msg/MagneticField topic, or none")
    parser.add_argument("--gt-topic", help="rosbag2: the ground truth (Odometry, PoseStamped or PoseWithCovarianceStamped), or none")
    parser.add_argument("--gyro-bias", type=_gyro_bias, metavar="X,Y,Z",
                        help="the unit's gyro bias in deg/s from a calibration (sensor axes), where no still period starts the run")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    setup_logging()
    try:
        recording = import_recording(args.format, args.src, args.rate, args.fusion, args.source_rate, frozenset(args.allow),
                                     args.gt_frame, args.groundtruth, args.gt_clock_offset,
                                     {"imu": args.imu_topic, "mag": args.mag_topic, "gt": args.gt_topic}, args.gyro_bias)
        if args.format == "neurit" and args.src.is_dir():
            if args.out.resolve() != args.src.resolve():
                write_recording(args.out, recording, overwrite=args.overwrite)
        else:
            write_recording(args.out, recording, overwrite=args.overwrite)
    except (ImportFormatError, ImplausibleData, FileExistsError) as exc:
        log.error("%s", exc)
        return 2
    log.info("wrote %s: %d samples at %g Hz, %s", args.out, len(recording), recording.rate_hz,
             "with ground truth" if recording.groundtruth is not None else "no ground truth")
    return 0


if __name__ == "__main__":
    sys.exit(main())
