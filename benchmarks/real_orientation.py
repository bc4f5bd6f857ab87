"""Orientation on a real wheeled robot: tilt and heading drift of ``sim.attitude`` on MoRPINet.

MoRPINet (github.com/ansfl/MoRPINet) is an RC car carrying five consumer 6-axis IMUs with
RTK ground truth; units 1-4 are read here, unit 5 never (the importer refuses it). Each
trajectory and unit is imported as ``neurit-import --format morpinet`` does, twice: as it
comes, and with the unit's vertical gyro bias from a calibration, the median over the short
runs b-g (``dataset_import.groundtruth.vertical_gyro_bias``: the gyro's turn about gravity against the
RTK course), which belong to no split of the real-data benchmark.

- Tilt error: the angle between the vertical the estimate puts in the sensor frame and the
  accelerometer low-passed at 0.3 Hz both ways, p50 and p99 over every sample, and over the
  quiet ones, where that reference is gravity: turning under 0.1 rad/s and accelerating
  under 0.2 m/s^2 by the RTK (elsewhere a turn's centripetal force tilts the reference by
  degrees, whatever the estimate does).
- Heading drift: the slope of the estimate's yaw minus the RTK course over the moving fixes
  (``dataset_import.groundtruth.heading_drift``), deg/min, with the RMS left about it.

    python -m benchmarks.real_orientation --morpinet PATH   # PATH: a MoRPINet checkout, or its dataset/syncdata
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt

from benchmarks import plots
from benchmarks.morpinet import TRAJECTORIES, UNITS, calibrate, imu_file, syncdata
from benchmarks.report import RESULTS_DIR, write_result
from firmware_io.rotations import angle_between_rad, quat_yaw, vertical_in_sensor
from dataset_import.groundtruth import heading_drift
from dataset_import.importers import import_recording
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

REFERENCE_CUTOFF_HZ = 0.3
QUIET_TURN_RADPS = 0.1
QUIET_ACCELERATION_MPS2 = 0.2


def quiet_samples(t_s: np.ndarray, gyro: np.ndarray, reference: np.ndarray, gt_pos_m: np.ndarray) -> np.ndarray:
    """Where the low-passed accelerometer (``reference``) is gravity: a slow turn about it
    and a steady speed, both low-passed as it is."""
    rate_hz = 1.0 / float(np.median(np.diff(t_s)))
    b, a = butter(2, REFERENCE_CUTOFF_HZ, fs=rate_hz)
    up = reference / np.linalg.norm(reference, axis=1, keepdims=True)
    turn = np.abs(filtfilt(b, a, np.einsum("ij,ij->i", gyro, up)))
    velocity = np.gradient(filtfilt(b, a, gt_pos_m[:, :2], axis=0), t_s, axis=0)
    acceleration = np.linalg.norm(np.gradient(velocity, t_s, axis=0), axis=1)
    return (turn < QUIET_TURN_RADPS) & (acceleration < QUIET_ACCELERATION_MPS2)


def score(data: Path, trajectory: str, unit: str, bias_radps: list[float] | None) -> dict:
    started = time.process_time()
    recording = import_recording("morpinet", imu_file(data, trajectory, unit),
                                 gyro_bias_radps=None if bias_radps is None else np.asarray(bias_radps))
    t, acc, gt = recording.t_s, recording.acc_mps2, recording.groundtruth
    b, a = butter(2, REFERENCE_CUTOFF_HZ, fs=recording.rate_hz)
    reference = filtfilt(b, a, acc, axis=0)
    tilt = np.rad2deg(angle_between_rad(vertical_in_sensor(recording.quat_wxyz), reference / np.linalg.norm(reference, axis=1, keepdims=True)))
    quiet = quiet_samples(t, recording.gyro_radps, reference, gt.pos_m)
    drift = heading_drift(t, quat_yaw(recording.quat_wxyz), gt.t_s, gt.pos_m)
    return {"trajectory": trajectory, "unit": unit, "calibrated": bias_radps is not None, "duration_s": float(t[-1] - t[0]),
            "tilt_deg": {"p50": float(np.percentile(tilt, 50)), "p99": float(np.percentile(tilt, 99))},
            "tilt_quiet_deg": {"p50": float(np.percentile(tilt[quiet], 50)) if quiet.any() else None,
                               "p99": float(np.percentile(tilt[quiet], 99)) if quiet.any() else None, "share": float(quiet.mean())},
            "heading": drift.as_dict(), "gyro_bias_dps": recording.info["gyro_bias_dps"],
            "estimator_cpu_s": round(time.process_time() - started, 1)}


def summary(rows: list[dict]) -> dict:
    out = {}
    for calibrated in (False, True):
        chosen = [r for r in rows if r["calibrated"] == calibrated]
        out["calibrated" if calibrated else "as it comes"] = {
            "tilt_p99_deg_max": max(r["tilt_deg"]["p99"] for r in chosen),
            "tilt_quiet_p99_deg_max": max((r["tilt_quiet_deg"]["p99"] for r in chosen if r["tilt_quiet_deg"]["p99"] is not None),
                                          default=None),
            "heading_drift_deg_per_min_median_abs": float(np.median([abs(r["heading"]["drift_deg_per_min"]) for r in chosen])),
            "heading_drift_deg_per_min_max_abs": max(abs(r["heading"]["drift_deg_per_min"]) for r in chosen),
        }
    return out


def _degrees(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def table(rows: list[dict]) -> str:
    lines = ["| sequence | tilt p50 / p99 deg | quiet p50 / p99 deg (share) | drift deg/min | calibrated: tilt p99 | quiet p99 | drift deg/min |",
             "|---|---|---|---|---|---|---|"]
    by_key = {(r["trajectory"], r["unit"], r["calibrated"]): r for r in rows}
    for trajectory, unit in sorted({(r["trajectory"], r["unit"]) for r in rows}, key=lambda k: (TRAJECTORIES.find(k[0]), k[1])):
        plain, cal = by_key[(trajectory, unit, False)], by_key[(trajectory, unit, True)]
        lines.append(f"| {trajectory}_{unit} | {plain['tilt_deg']['p50']:.1f} / {plain['tilt_deg']['p99']:.1f} | "
                     f"{_degrees(plain['tilt_quiet_deg']['p50'])} / {_degrees(plain['tilt_quiet_deg']['p99'])} "
                     f"({plain['tilt_quiet_deg']['share']:.0%}) | {plain['heading']['drift_deg_per_min']:+.1f} | "
                     f"{cal['tilt_deg']['p99']:.1f} | {_degrees(cal['tilt_quiet_deg']['p99'])} | "
                     f"{cal['heading']['drift_deg_per_min']:+.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.real_orientation", description=__doc__.split("\n\n")[0])
    parser.add_argument("--morpinet", type=Path, required=True, help="a MoRPINet checkout (or its dataset/syncdata)")
    parser.add_argument("--trajectories", default=TRAJECTORIES, help=f"which of {TRAJECTORIES} (default all)")
    parser.add_argument("--units", default="".join(UNITS), help="which of units 1-4 (default all)")
    parser.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--no-write", action="store_true", help="print, do not write benchmarks/results/")
    args = parser.parse_args(argv)
    setup_logging()
    logging.getLogger("dataset_import.importers").setLevel(logging.WARNING)
    if set(args.units) - set(UNITS) or set(args.trajectories) - set(TRAJECTORIES):
        parser.error(f"--units from {''.join(UNITS)} (unit 5 is held out), --trajectories from {TRAJECTORIES}")
    data = syncdata(args.morpinet)
    calibrations = {unit: calibrate(data, unit) for unit in args.units}
    for unit, cal in calibrations.items():
        log.info("unit %s: vertical gyro bias %+.3f deg/s (runs %s)", unit, cal["vertical_dps"], cal["runs_dps"])
    jobs = [(data, trajectory, unit, bias) for trajectory in args.trajectories for unit in args.units
            for bias in (None, calibrations[unit]["bias_radps"])]
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(score, *zip(*jobs)))
    for row in rows:
        log.info("%s_%s %s: tilt p99 %.1f (quiet %s) deg, heading drift %+.1f deg/min", row["trajectory"], row["unit"],
                 "calibrated" if row["calibrated"] else "as it comes", row["tilt_deg"]["p99"], _degrees(row["tilt_quiet_deg"]["p99"]),
                 row["heading"]["drift_deg_per_min"])
    result = {"calibrations": calibrations, "sequences": rows, "summary": summary(rows)}
    log.info("summary: %s", result["summary"])
    if not args.no_write:
        log.info("wrote %s", write_result("real_orientation", result))
        (RESULTS_DIR / "real_orientation.md").write_text(table(rows))
        plots.plot_orientation_per_unit(RESULTS_DIR / "real_orientation.png", rows, args.trajectories, tuple(args.units))
    return 0


if __name__ == "__main__":
    sys.exit(main())
