"""High-rate odometry: its accuracy against the window poses, its corrections, its latency.

Accuracy (offline, the shipped bundle on the test splits): the poses the daemon emits at
``--rate`` between windows (``edge.tracking.highrate``, fed as the daemon feeds it) against the
window poses a consumer had before (one per window, at its last sample), both scored by
``edge.offline.evaluation`` against the ground truth at their own times. Goal: the high-rate ATE at
most 110 % of the window poses'. Reported: the largest correction step between two poses.

Latency (live, ``--live-s`` > 0): the daemon on an emulated CH110 (a real pty, real time,
ROS 2 on), its status's ``latency_ms.odometry``: from a sample's arrival to the publication
of its pose, over every pose of the run. Goal: p99 under 10 ms.

    python -m benchmarks.highrate --bundle models/default --data data/bench --live-s 60
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from benchmarks.live_daemon import live_statuses
from benchmarks.report import write_result
from edge.inference.backends import open_model
from edge.inference.bundle import load_bundle
from edge.offline.evaluation import evaluate_trajectory, track_windows
from edge.tracking.highrate import HighRateOdometry, highrate_track
from edge.tracking.trajectory import Trajectory
from firmware_io.recording import list_sequences, read_recording, wire_samples
from firmware_io.rotations import rotate_planar
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)


def window_poses(windows) -> Trajectory:
    return Trajectory(np.array([w.t_s[-1] for w in windows]), np.array([w.pos_m[-1] for w in windows]),
                      np.array([w.vel_mps[-1] for w in windows], dtype=np.float64), np.array([w.heading_rad[-1] for w in windows]))


def highrate_poses(poses) -> Trajectory:
    yaw = np.array([p.state.yaw_rad for p in poses])
    body = np.array([p.state.vel_body_mps for p in poses])
    vel = rotate_planar(body, yaw)
    return Trajectory(np.array([p.t_s for p in poses]), np.array([[p.state.x_m, p.state.y_m] for p in poses]), vel, yaw)


def accuracy(bundle_dir: Path, data: Path, splits: list[str], rate_hz: float, blend_s: float) -> dict:
    model = open_model(load_bundle(bundle_dir))
    rows = []
    for split in splits:
        for sequence in list_sequences(data, split):
            recording = read_recording(sequence)
            samples = wire_samples(recording)
            windows = track_windows(model, samples)
            odometry = HighRateOdometry(rate_hz, model.features.rate_hz, blend_s)
            poses = highrate_track(odometry, samples, windows)
            high = evaluate_trajectory(highrate_poses(poses), recording, sequence.name)
            low = evaluate_trajectory(window_poses(windows), recording, sequence.name)
            rows.append({"split": split, "sequence": sequence.name, "poses": len(poses), "windows": len(windows),
                         "ate_highrate_m": round(high.metrics["ate_m"], 4), "ate_window_poses_m": round(low.metrics["ate_m"], 4),
                         "largest_correction_step_m": round(odometry.largest_step_m, 4)})
            log.info("%s/%s: ATE %.3f m at %g Hz against %.3f m per window; largest correction step %.4f m", split,
                     sequence.name, high.metrics["ate_m"], rate_hz, low.metrics["ate_m"], odometry.largest_step_m)
    high, low = np.mean([r["ate_highrate_m"] for r in rows]), np.mean([r["ate_window_poses_m"] for r in rows])
    return {"sequences": rows, "mean_ate_highrate_m": round(float(high), 4), "mean_ate_window_poses_m": round(float(low), 4),
            "ate_ratio": round(float(high / low), 4), "largest_correction_step_m": max(r["largest_correction_step_m"] for r in rows)}


def live_latency(bundle_dir: Path, sequence: Path, seconds: float, rate_hz: float) -> dict:
    """The running daemon's own measure of sample arrival -> pose publication."""
    last = live_statuses(bundle_dir, sequence, seconds, {"odometry": {"rate_hz": rate_hz}, "ros2": {"enabled": True}})[-1]
    return {"seconds": seconds, "poses": last["odometry"]["poses"], "windows": last["windows"],
            "latency_ms": last["latency_ms"]["odometry"], "latency_from_stamp_ms": last["latency_ms"]["odometry_from_stamp"],
            "window_latency_ms": last["latency_ms"]["end_to_end"],
            "largest_correction_step_m": last["odometry"]["largest_correction_step_m"],
            "cpu_ms_per_window": last.get("cpu_ms_per_window")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--data", type=Path, default=Path("data/bench"))
    parser.add_argument("--splits", nargs="+", default=["test-seen", "test-unseen"])
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--blend-s", type=float, default=0.5)
    parser.add_argument("--live-s", type=float, default=60.0, help="seconds of the live daemon (0: skip)")
    parser.add_argument("--live-sequence", type=Path, help="the recording the emulator streams (default: the first test-unseen)")
    args = parser.parse_args(argv)
    setup_logging()
    result = {"rate_hz": args.rate, "blend_s": args.blend_s,
              "accuracy": accuracy(args.bundle, args.data, args.splits, args.rate, args.blend_s)}
    if args.live_s > 0:
        sequence = args.live_sequence or list_sequences(args.data, "test-unseen")[0]
        result["live"] = live_latency(args.bundle.resolve(), sequence, args.live_s, args.rate)
    a = result["accuracy"]
    result["goals"] = {
        "ate_at_most_110_percent_of_window_poses": {"measured": a["ate_ratio"], "met": a["ate_ratio"] <= 1.10},
        **({"latency_p99_under_10_ms": {"measured": result["live"]["latency_ms"]["p99"],
                                         "met": result["live"]["latency_ms"]["p99"] < 10.0}} if "live" in result else {}),
    }
    if "live" in result:
        stamp = result["live"]["latency_from_stamp_ms"]
        log.info("odometry latency from the sample's stamp (its least-delay arrival): p50 %.1f, p99 %.1f ms", stamp["p50"], stamp["p99"])
    log.info("wrote %s", write_result("highrate", result))
    sys.stdout.write(json.dumps(result["goals"], indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
