"""Orientation from a consumer 6-axis IMU: tilt and yaw of ``sim.attitude`` over long runs.

Simulates runs of the ``consumer`` IMU profile (1 deg/s-class gyro bias, warm-up drift,
motor and floor-joint vibration, no onboard orientation, no magnetometer) in every
building, and scores three ways of getting an orientation from its gyro and accelerometer:

- ``sim.attitude``: what ``neurit-import`` and ``neurit-sim --no-orientation`` use now;
- the gated complementary filter the importer used before (``sim.fusion.mahony``, 6-axis);
- the baseline: the gyro integrated from the true start attitude after subtracting the
  bias measured while the robot stood at the start, which is what a careful user would do
  by hand.

Tilt error is the angle between the vertical the estimate puts in the sensor frame and
gravity as the accelerometer measures it at rest (its bias, scale and misalignment
included): the vertical at which gravity does not leak into horizontal acceleration, and
all that any estimator levelling on gravity can find. The error against the true vertical
is reported beside it. Yaw drift is the heading error against the truth, the start offset
removed. Goals: tilt p99 under 2 deg over 30-minute runs; yaw drift no worse than the
baseline's.
"""
from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from benchmarks.report import write_result
from firmware_io.rotations import angle_between_rad, integrate_gyro, quat_yaw, tilt_rad, vertical_in_sensor, wrap_angle
from sim.attitude import AttitudeConfig, estimate_orientation, still_windows, trailing_mean_std, window_samples
from sim.fusion import mahony
from sim.generate import SequenceSpec, robot_constants, simulate_with_sensor
from sim.imu import IMU_PROFILES, measured_vertical
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

def yaw_error_deg(quat: np.ndarray, truth: np.ndarray) -> np.ndarray:
    error = quat_yaw(quat) - quat_yaw(truth)
    return np.rad2deg(wrap_angle(error - error[0]))


def score(quat: np.ndarray, truth: np.ndarray, vertical: np.ndarray) -> dict:
    tilt = np.rad2deg(angle_between_rad(vertical_in_sensor(quat), vertical))
    tilt_true = np.rad2deg(tilt_rad(quat, truth))
    yaw = yaw_error_deg(quat, truth)
    return {
        "tilt_deg": {"p50": float(np.percentile(tilt, 50)), "p99": float(np.percentile(tilt, 99)), "max": float(tilt.max())},
        "tilt_vs_true_vertical_deg": {"p50": float(np.percentile(tilt_true, 50)), "p99": float(np.percentile(tilt_true, 99))},
        "yaw_drift_deg": {"final": float(abs(yaw[-1])), "max": float(np.abs(yaw).max())},
    }


def run_sequence(building: str, seed: int, duration_s: float, robot_seed: int) -> dict:
    imu = IMU_PROFILES["consumer"]
    robot = robot_constants(robot_seed, imu)
    recording, sensor = simulate_with_sensor(SequenceSpec(building, duration_s, seed, "none", False), robot, imu)
    t, gyro, acc = recording.t_s, recording.gyro_radps, recording.acc_mps2
    truth = sensor.quat_ws
    vertical = measured_vertical(sensor, robot, recording.info["gravity_mps2"])
    rate_hz = recording.rate_hz

    start = time.process_time()
    estimated, bias = estimate_orientation(t, gyro, acc)
    seconds = time.process_time() - start
    still = still_windows(gyro, acc, rate_hz, AttitudeConfig())
    # the baseline's bias: the gyro's mean over the first still window, as measured by hand
    window_means, _ = trailing_mean_std(gyro, window_samples(rate_hz, AttitudeConfig()))
    start_bias = window_means[np.argmax(still)] if still.any() else np.zeros(3)
    dt = np.diff(t, prepend=t[0] - 1.0 / rate_hz)
    baseline = integrate_gyro(truth[0], gyro - start_bias, dt)[1:]
    gated = mahony(t, gyro, acc, None)

    result = {
        "building": building, "seed": seed, "duration_s": duration_s,
        "still_share": float(still.mean()),
        "true_gyro_bias_dps": {"start": np.rad2deg(sensor.gyro_bias_radps[0]).round(3).tolist(),
                               "end": np.rad2deg(sensor.gyro_bias_radps[-1]).round(3).tolist()},
        "estimated_gyro_bias_dps": {"start": np.rad2deg(bias[0]).round(3).tolist(), "end": np.rad2deg(bias[-1]).round(3).tolist()},
        "estimator_cpu_s": round(seconds, 2),
        "systems": {"sim.attitude": score(estimated, truth, vertical),
                    "gated mahony (previous importer)": score(gated, truth, vertical),
                    "bias-corrected gyro (baseline)": score(baseline, truth, vertical)},
    }
    log.info("%s seed %d: tilt p99 %.2f deg (previous %.2f), yaw drift %.1f deg (baseline %.1f)", building, seed,
             result["systems"]["sim.attitude"]["tilt_deg"]["p99"],
             result["systems"]["gated mahony (previous importer)"]["tilt_deg"]["p99"],
             result["systems"]["sim.attitude"]["yaw_drift_deg"]["final"],
             result["systems"]["bias-corrected gyro (baseline)"]["yaw_drift_deg"]["final"])
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=1800.0, help="seconds per run")
    parser.add_argument("--runs", type=int, default=3, help="runs, one building after another (A, B, C, A, ...)")
    parser.add_argument("--robot-seed", type=int, default=0, help="the consumer unit (its biases, mounting, coefficients)")
    args = parser.parse_args(argv)
    setup_logging()

    runs = [run_sequence("ABC"[i % 3], 100 + i, args.duration, args.robot_seed) for i in range(args.runs)]
    names = list(runs[0]["systems"])
    summary = {name: {"tilt_p99_deg_worst": max(r["systems"][name]["tilt_deg"]["p99"] for r in runs),
                      "yaw_drift_final_deg_mean": float(np.mean([r["systems"][name]["yaw_drift_deg"]["final"] for r in runs]))}
               for name in names}
    ours, baseline = summary["sim.attitude"], summary["bias-corrected gyro (baseline)"]
    goals = {"tilt_p99_below_2_deg": ours["tilt_p99_deg_worst"] < 2.0,
             "yaw_drift_no_worse_than_baseline": ours["yaw_drift_final_deg_mean"] <= baseline["yaw_drift_final_deg_mean"]}
    path = write_result("orientation", {"profile": IMU_PROFILES["consumer"].as_dict(), "config": AttitudeConfig().as_dict(),
                                        "runs": runs, "summary": summary, "goals": goals})
    log.info("summary %s; goals %s; wrote %s", summary, goals, path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
