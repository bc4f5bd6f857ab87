"""The running daemon's CPU per window at the device's real rate: the model's steps, and
the pipeline around them (reading, decoding, gaps, windows, features, odometry, publishing,
records), from the daemon's own account (status ``cpu_ms_per_window``: process CPU from the
first window on, less the CPU of the model's session runs).

Each configuration runs the daemon on an emulated CH110 for ``--seconds`` of a test
recording in real time; they run one after the other, so compare them within one result.
Goals: the pipeline at most 2 ms of CPU per window (issue 12); at most 5 ms with ROS 2, MCAP
and the records on (issue 32, ``odometry_50hz_ros2_mcap``).

Beside them, what this machine charges for the daemon's way of working (``wake_costs``):
the CPU of a thread's timed wake and of a wake by another thread, and a 100-frame decode
and the 50 Hz odometry's four-frame batch, each warm against the same work right after a
20 ms sleep. On this project's VM the pipeline's CPU is mostly these: each wake costs tens
of microseconds, and the first half millisecond of work after one runs several times slower
(each distinct numpy call ~20 x: its code and data are no longer in the caches).

    python -m benchmarks.daemon_cpu --bundle models/default --data data/bench --seconds 60
"""
from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.live_daemon import IN_WORK, live_statuses
from benchmarks.report import write_result
from edge.tracking.highrate import HighRateOdometry
from edge.tracking.pipeline import valid_samples
from firmware_io.decoder import StreamDecoder
from firmware_io.protocol import IMUSOL_FRAME_LEN, encode_imusol_frames
from firmware_io.recording import list_sequences, read_recording, wire_samples
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

PIPELINE_GOAL_MS = 2.0
PIPELINE_WITH_OUTPUTS_GOAL_MS = 5.0  # issue 32, ROS 2 and MCAP on
CONFIGS = {
    # issue 32's goal: ROS 2, MCAP and the records (always on) at 1x, the pipeline <= 5 ms a window
    "odometry_50hz_ros2_mcap": {"odometry": {"rate_hz": 50}, "ros2": {"enabled": True}, "records": {"mcap": f"{IN_WORK}/run.mcap"}},
    "odometry_50hz_ros2": {"odometry": {"rate_hz": 50}, "ros2": {"enabled": True}},
    "odometry_50hz": {"odometry": {"rate_hz": 50}},
    "window_poses_only": {"odometry": {"rate_hz": 0}},
}


def wake_costs(sequence: Path, repeats: int = 200) -> dict[str, float]:
    """Thread CPU (us) of a timed wake, of a wake by another thread, of decoding 100 frames
    of ``sequence``, and of the 50 Hz odometry's batch of four frames (decoded, checked,
    propagated into a pose), each warm and after a 20 ms sleep (median of ``repeats``)."""
    def cpu_of(work, before=lambda: None) -> float:
        spent = []
        for _ in range(repeats):
            before()
            started = time.thread_time()
            work()
            spent.append(time.thread_time() - started)
        return round(float(np.median(spent)) * 1e6, 1)

    chunks = queue.SimpleQueue()

    def producer() -> None:
        for _ in range(repeats):
            time.sleep(0.005)
            chunks.put(b"")

    feeder = threading.Thread(target=producer)
    feeder.start()
    woken = cpu_of(chunks.get)
    feeder.join()
    samples = wire_samples(read_recording(sequence))[: 100 * repeats]
    samples = samples[: len(samples) // 100 * 100]  # whole 100-frame blocks, repeated if short
    capture = encode_imusol_frames(samples, 5 * np.arange(len(samples)))
    decoder, offset = StreamDecoder(rate_hz=200.0), [0]

    def decode() -> None:
        decoder.feed(capture[offset[0] : offset[0] + 100 * IMUSOL_FRAME_LEN], 0.0)
        offset[0] = (offset[0] + 100 * IMUSOL_FRAME_LEN) % len(capture)

    warm = cpu_of(decode)
    offset[0] = 0
    cold = cpu_of(decode, lambda: time.sleep(0.02))
    # The 50 Hz odometry's batch as the daemon's loop takes it: four frames decoded, checked, propagated into a pose.
    pose_decoder, odometry, pose_offset = StreamDecoder(rate_hz=200.0), HighRateOdometry(50.0, 200.0), [0]
    pose_bytes = odometry.every * IMUSOL_FRAME_LEN

    def pose_batch() -> None:
        samples = pose_decoder.feed(capture[pose_offset[0] : pose_offset[0] + pose_bytes], time.monotonic())
        odometry.push(samples[valid_samples(samples, magnetometer=True)])
        pose_offset[0] = (pose_offset[0] + pose_bytes) % len(capture)

    return {"timed_wake_us": cpu_of(lambda: time.sleep(0.005)), "woken_by_thread_us": woken,
            "decode_100_frames_us": warm, "decode_100_frames_after_sleep_us": cold,
            "pose_batch_us": cpu_of(pose_batch), "pose_batch_after_sleep_us": cpu_of(pose_batch, lambda: time.sleep(0.02))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--data", type=Path, default=Path("data/bench"))
    parser.add_argument("--seconds", type=float, default=60.0, help="real-time seconds per configuration")
    parser.add_argument("--configs", nargs="+", choices=sorted(CONFIGS), default=list(CONFIGS))
    parser.add_argument("--no-write", action="store_true", help="print only; leave benchmarks/results alone")
    args = parser.parse_args(argv)
    setup_logging()
    sequence = list_sequences(args.data, "test-unseen")[0]
    cases = {}
    for name in args.configs:
        last = live_statuses(args.bundle.resolve(), sequence, args.seconds, CONFIGS[name])[-1]
        cpu = last["cpu_ms_per_window"]
        cases[name] = {"config": CONFIGS[name], "windows": last["windows"], "cpu_ms_per_window": cpu,
                       "odometry_poses": last["odometry"]["poses"], "odometry_latency_ms": last["latency_ms"]["odometry"],
                       "window_latency_ms": last["latency_ms"]["end_to_end"], "memory_mb": last["memory"],
                       "pipeline_goal_met": cpu["pipeline"] is not None and cpu["pipeline"] <= PIPELINE_GOAL_MS,
                       "pipeline_with_outputs_goal_met": cpu["pipeline"] is not None and cpu["pipeline"] <= PIPELINE_WITH_OUTPUTS_GOAL_MS}
        log.info("%-20s CPU per window %6.1f ms: model %5.1f, pipeline %5.1f (goal %.0f: %s); %d windows, RSS %.0f MB",
                 name, cpu["process"], cpu["model"], cpu["pipeline"], PIPELINE_GOAL_MS,
                 "met" if cases[name]["pipeline_goal_met"] else "NOT met", last["windows"], last["memory"]["rss_mb"])
    costs = wake_costs(sequence)
    log.info("this machine: a timed wake %.0f us of CPU, a wake by another thread %.0f us; 100 frames decoded in %.0f us warm, "
             "%.0f us after a 20 ms sleep; a 50 Hz pose's batch %.0f us warm, %.0f us after a 20 ms sleep", costs["timed_wake_us"],
             costs["woken_by_thread_us"], costs["decode_100_frames_us"], costs["decode_100_frames_after_sleep_us"],
             costs["pose_batch_us"], costs["pose_batch_after_sleep_us"])
    result = {"bundle": str(args.bundle), "sequence": str(sequence), "seconds": args.seconds, "wake_costs": costs, "cases": cases}
    if not args.no_write:
        log.info("wrote %s", write_result("daemon_cpu", result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
