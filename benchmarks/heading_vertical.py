"""Which vertical should a 6-axis IMU's yaw turn about? Heading drift on MoRPINet by choice.

Yaw is the gyro's turn about the vertical, integrated; with no magnetometer nothing corrects
it, so any error in the vertical the gyro is projected on (a tilt error times the roll and
pitch rates of a slithering drive) becomes heading drift of its own. For every trajectory
h-o and r of units 1-4, each unit's gyro with its calibrated bias (``benchmarks.morpinet``)
is projected on:

- the accelerometer low-passed causally (second-order Butterworth) at 1.5 and 0.5 Hz;
- the accelerometer low-passed both ways at 0.5 Hz (no lag; an import could, a daemon cannot);
- the vertical of ``sim.attitude``'s estimate, and that estimate's own yaw (what imports use).

Each yaw's drift against the RTK course (``dataset_import.groundtruth.heading_drift``), deg/min.

    python -m benchmarks.heading_vertical --morpinet PATH
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt, lfilter, lfilter_zi

from benchmarks.morpinet import imu_file, over_calibrated_sequences, study_data
from benchmarks.report import write_result
from firmware_io.rotations import quat_yaw, vertical_in_sensor
from sim.attitude import estimate_orientation
from dataset_import.groundtruth import heading_drift, to_enu
from dataset_import.importers import read_morpinet
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

CHOICES = ("causal 1.5 Hz", "causal 0.5 Hz", "zero-phase 0.5 Hz", "estimate's vertical", "estimate's yaw")


def integrate(t_s: np.ndarray, rate: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t_s))])


def lowpassed_vertical(acc: np.ndarray, rate_hz: float, cutoff_hz: float, zero_phase: bool) -> np.ndarray:
    b, a = butter(2, cutoff_hz, fs=rate_hz)
    up = filtfilt(b, a, acc, axis=0) if zero_phase else lfilter(b, a, acc, axis=0, zi=lfilter_zi(b, a)[:, None] * acc[:1])[0]
    return up / np.linalg.norm(up, axis=1, keepdims=True)


def drifts(data: Path, trajectory: str, unit: str, calibration: dict) -> dict:
    """``calibration``: the unit's ``benchmarks.morpinet.calibrate``; its vertical bias is used."""
    raw = read_morpinet(imu_file(data, trajectory, unit))
    t, rate_hz, bias = raw.t_s, 1.0 / float(np.median(np.diff(raw.t_s))), np.asarray(calibration["bias_radps"])
    gyro, gt = raw.gyro_radps - bias, to_enu(raw.gt_pos_m, "ned")
    quat, _ = estimate_orientation(t, raw.gyro_radps, raw.acc_mps2, gyro_bias_radps=bias)
    verticals = {"causal 1.5 Hz": lowpassed_vertical(raw.acc_mps2, rate_hz, 1.5, False),
                 "causal 0.5 Hz": lowpassed_vertical(raw.acc_mps2, rate_hz, 0.5, False),
                 "zero-phase 0.5 Hz": lowpassed_vertical(raw.acc_mps2, rate_hz, 0.5, True),
                 "estimate's vertical": vertical_in_sensor(quat)}
    yaws = {name: integrate(t, np.einsum("ij,ij->i", gyro, up)) for name, up in verticals.items()}
    yaws["estimate's yaw"] = quat_yaw(quat)
    return {"trajectory": trajectory, "unit": unit,
            "drift_deg_per_min": {name: heading_drift(t, yaw, raw.gt_t_s, gt).as_dict()["drift_deg_per_min"] for name, yaw in yaws.items()}}


def summary(rows: list[dict]) -> dict:
    return {name: {"median_abs": float(np.median([abs(r["drift_deg_per_min"][name]) for r in rows])),
                   "r_units": [round(r["drift_deg_per_min"][name], 1) for r in rows if r["trajectory"] == "r"]} for name in CHOICES}


def main(argv: list[str] | None = None) -> int:
    data, jobs = study_data("benchmarks.heading_vertical", __doc__, argv)
    setup_logging()
    logging.getLogger("sim").setLevel(logging.WARNING)
    rows = over_calibrated_sequences(drifts, data, jobs)
    for row in rows:
        log.info("%s_%s %s", row["trajectory"], row["unit"], "  ".join(f"{k} {v:+.1f}" for k, v in row["drift_deg_per_min"].items()))
    result = {"sequences": rows, "summary": summary(rows)}
    for name, s in result["summary"].items():
        log.info("%-20s median |drift| %.1f deg/min; r units 1-4: %s", name, s["median_abs"], s["r_units"])
    log.info("wrote %s", write_result("heading_vertical", result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
