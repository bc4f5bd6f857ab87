"""What the orientation estimator's gains trade on a real wheeled robot: tilt against heading.

``sim.attitude`` holds the tilt with a Mahony filter whose integral term learns the
horizontal gyro bias (1-3 deg/s on MoRPINet's consumer units, never still). A larger
integral gain learns it sooner, and the tilt error falls; it also feeds the residual of
every turn's centripetal acceleration into the bias, and the heading drifts more. For every
trajectory h-o and r of units 1-4, started from the unit's calibrated vertical bias as the
real-data benchmarks import it (or from its horizontal one too), each variant of ``VARIANTS`` is scored as
``benchmarks.real_orientation`` scores the estimator: tilt against the accelerometer
low-passed at 0.3 Hz both ways (p99 over every sample), and heading drift against the RTK
course (deg/min).

    python -m benchmarks.tilt_gains --morpinet PATH
"""
from __future__ import annotations

import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt

from benchmarks.morpinet import imu_file, over_calibrated_sequences, study_data
from benchmarks.real_orientation import REFERENCE_CUTOFF_HZ
from benchmarks.report import write_result
from dataset_import.groundtruth import heading_drift
from dataset_import.importers import import_recording
from firmware_io.logs import setup_logging
from firmware_io.rotations import angle_between_rad, quat_yaw, vertical_in_sensor
from sim.attitude import AttitudeConfig, estimate_orientation

log = logging.getLogger(__name__)

# name -> (gains beside the shipped ones, which calibrated bias the estimator starts from)
VARIANTS = {
    "shipped": ({}, "bias_radps"),
    "k_i 0.1": ({"k_i": 0.1}, "bias_radps"),
    "k_i 0.3": ({"k_i": 0.3}, "bias_radps"),
    "k_p 2, k_i 0.3": ({"k_p": 2.0, "k_i": 0.3}, "bias_radps"),
    "k_i 0.5 at the start, 20 s": ({"k_i_start": 0.5, "k_i_start_tau_s": 20.0}, "bias_radps"),
    "shipped, horizontal bias calibrated too": ({}, "bias_3axis_radps"),
}


def score(data: Path, trajectory: str, unit: str, calibration: dict) -> dict:
    recording = import_recording("morpinet", imu_file(data, trajectory, unit))
    b, a = butter(2, REFERENCE_CUTOFF_HZ, fs=recording.rate_hz)
    reference = filtfilt(b, a, recording.acc_mps2, axis=0)
    up = reference / np.linalg.norm(reference, axis=1, keepdims=True)
    gt = recording.groundtruth
    row = {"trajectory": trajectory, "unit": unit,
           "calibration_dps": {k: calibration[k] for k in ("vertical_dps", "horizontal_dps")}}
    for name, (overrides, bias) in VARIANTS.items():
        quat, _ = estimate_orientation(recording.t_s, recording.gyro_radps, recording.acc_mps2,
                                       dataclasses.replace(AttitudeConfig(), **overrides), gyro_bias_radps=np.asarray(calibration[bias]))
        tilt = np.rad2deg(angle_between_rad(vertical_in_sensor(quat), up))
        drift = heading_drift(recording.t_s, quat_yaw(quat), gt.t_s, gt.pos_m).as_dict()["drift_deg_per_min"]
        row[name] = {"tilt_p99_deg": round(float(np.percentile(tilt, 99)), 2), "drift_deg_per_min": round(drift, 2)}
    return row


def summary(rows: list[dict]) -> dict:
    return {name: {"tilt_p99_deg_max": max(r[name]["tilt_p99_deg"] for r in rows),
                   "tilt_p99_deg_mean": round(float(np.mean([r[name]["tilt_p99_deg"] for r in rows])), 2),
                   "drift_deg_per_min_median_abs": round(float(np.median([abs(r[name]["drift_deg_per_min"]) for r in rows])), 2),
                   "drift_deg_per_min_max_abs": max(abs(r[name]["drift_deg_per_min"]) for r in rows)} for name in VARIANTS}


def main(argv: list[str] | None = None) -> int:
    data, jobs = study_data("benchmarks.tilt_gains", __doc__, argv)
    setup_logging()
    logging.getLogger("dataset_import").setLevel(logging.WARNING)
    rows = over_calibrated_sequences(score, data, jobs)
    result = {"variants": {name: {"gains": gains, "bias": bias} for name, (gains, bias) in VARIANTS.items()},
              "sequences": rows, "summary": summary(rows)}
    for name, s in result["summary"].items():
        log.info("%-28s tilt p99 max %.1f mean %.1f deg; heading drift median |%.1f| max |%.1f| deg/min", name,
                 s["tilt_p99_deg_max"], s["tilt_p99_deg_mean"], s["drift_deg_per_min_median_abs"], s["drift_deg_per_min_max_abs"])
    log.info("wrote %s", write_result("tilt_gains", result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
