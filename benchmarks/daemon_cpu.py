"""The running daemon's CPU per window at the device's real rate: the model's steps, and
the pipeline around them (reading, decoding, gaps, windows, features, odometry, publishing,
records), from the daemon's own account (status ``cpu_ms_per_window``: process CPU from the
first window on, less the CPU of the model's session runs).

Each configuration runs the daemon on an emulated CH110 for ``--seconds`` of a test
recording in real time; they run one after the other, so compare them within one result.
Goal (issue 12): the pipeline at most 2 ms of CPU per window.

    python -m benchmarks.daemon_cpu --bundle models/default --data data/bench --seconds 60
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from benchmarks.live_daemon import live_statuses
from benchmarks.report import write_result
from firmware_io.recording import list_sequences

log = logging.getLogger(__name__)

PIPELINE_GOAL_MS = 2.0
CONFIGS = {
    "odometry_50hz_ros2": "[odometry]\nrate_hz = 50\n\n[ros2]\nenabled = true\n",
    "odometry_50hz": "[odometry]\nrate_hz = 50\n",
    "window_poses_only": "[odometry]\nrate_hz = 0\n",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--data", type=Path, default=Path("data/bench"))
    parser.add_argument("--seconds", type=float, default=60.0, help="real-time seconds per configuration")
    parser.add_argument("--configs", nargs="+", choices=sorted(CONFIGS), default=list(CONFIGS))
    parser.add_argument("--no-write", action="store_true", help="print only; leave benchmarks/results alone")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    sequence = list_sequences(args.data, "test-unseen")[0]
    cases = {}
    for name in args.configs:
        last = live_statuses(args.bundle.resolve(), sequence, args.seconds, CONFIGS[name])[-1]
        cpu = last["cpu_ms_per_window"]
        cases[name] = {"config": CONFIGS[name], "windows": last["windows"], "cpu_ms_per_window": cpu,
                       "odometry_poses": last["odometry"]["poses"], "odometry_latency_ms": last["latency_ms"]["odometry"],
                       "window_latency_ms": last["latency_ms"]["end_to_end"], "memory_mb": last["memory"],
                       "pipeline_goal_met": cpu["pipeline"] is not None and cpu["pipeline"] <= PIPELINE_GOAL_MS}
        log.info("%-20s CPU per window %6.1f ms: model %5.1f, pipeline %5.1f (goal %.0f: %s); %d windows, RSS %.0f MB",
                 name, cpu["process"], cpu["model"], cpu["pipeline"], PIPELINE_GOAL_MS,
                 "met" if cases[name]["pipeline_goal_met"] else "NOT met", last["windows"], last["memory"]["rss_mb"])
    result = {"bundle": str(args.bundle), "sequence": str(sequence), "seconds": args.seconds, "cases": cases}
    if not args.no_write:
        log.info("wrote %s", write_result("daemon_cpu", result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
