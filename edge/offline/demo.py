"""``make demo``: the whole product on one machine, each part its own process.

A CH110 emulator streams a recording over a pseudo-terminal; ``neurit-edge run`` tracks it
with the shipped bundle and publishes over Zenoh on loopback; ``neurit-edge watch``
subscribes from another process. At the end: poses received, ATE and RTE against the
recording's ground truth, latency, power, and the path of the trajectory picture.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from edge.offline.evaluation import evaluate_trajectory
from edge.offline.harness import Harness, HarnessError
from edge.service.records import read_json_lines
from edge.offline.replay import metrics_line, plot_paths
from edge.tracking.trajectory import Trajectory
from edge.transport.publish import Status
from firmware_io.recording import read_recording
from firmware_io.logs import setup_logging

log = logging.getLogger("neurit-demo")


def summarise(recording_dir: Path, work: Path, messages: list[dict]) -> dict:
    recording = read_recording(recording_dir)
    poses = [m for m in messages if m.get("schema", "").startswith("neurit.pose/")]
    tracks = sorted((m for m in messages if m.get("schema", "").startswith("neurit.track/")), key=lambda m: m["seq"])
    statuses = [m for m in messages if m.get("schema", "").startswith("neurit.status/")]
    summary: dict = {"poses_received": len(poses), "tracks_received": len(tracks)}
    if tracks:
        # What arrived over Zenoh, scored exactly as replay and the benchmarks score a trajectory.
        received = Trajectory.from_positions(
            np.concatenate([m["t"] for m in tracks]),
            np.column_stack([np.concatenate([m["x"] for m in tracks]), np.concatenate([m["y"] for m in tracks])]),
            np.concatenate([m["heading"] for m in tracks]),
        )
        result = evaluate_trajectory(received, recording, recording_dir.name)
        summary |= {k: round(v, 3) for k, v in result.metrics.items()} | {"alignment": result.alignment}
        summary["trajectory_png"] = str(plot_paths(work / "trajectory.png", result.estimate.pos_m, result.groundtruth.pos_m,
                                                   result.metrics, f"demo: {recording_dir.name}"))
    telemetry = [row for row in read_json_lines(work / "logs", "telemetry") if "e2e_ms" in row]
    if telemetry:
        for key in ("model_ms", "e2e_ms", "preprocess_ms"):
            values = np.array([row[key] for row in telemetry])
            summary[f"{key.removesuffix('_ms')}_latency_ms"] = {"p50": round(float(np.percentile(values, 50)), 2),
                                                               "p99": round(float(np.percentile(values, 99)), 2)}
        power = telemetry[-1].get("power", {})
        summary["power"] = f"{power['total_mw'] / 1000:.2f} W ({power['source']})" if "total_mw" in power else power.get("source", "unavailable")
    if statuses:
        status = Status.from_message(statuses[-1])
        summary["mode"] = status.mode
        summary["daemon_memory"] = status.memory
        summary["daemon_cpu_ms_per_window"] = status.cpu_ms_per_window
        summary["decoder"] = status.decoder
        summary["odometry"] = status.odometry | {"latency_ms": status.latency_ms["odometry"]}
    return summary


def run_demo(recording: Path, bundle: Path, work: Path, speed: float, faults: str | None) -> dict:
    with Harness(work, robot_id="demo") as harness:
        harness.write_config(bundle, serial={"configure": True}, zenoh={"status_interval_s": 1.0})
        # Like a CH110 saved with its output off: the stream starts when the daemon configures and
        # enables it, so the daemon sees the recording from its first sample.
        try:
            emulator = harness.start_emulator(recording, "--speed", str(speed), "--start-disabled",
                                              *(["--faults", faults] if faults else []))
        except HarnessError as exc:
            raise RuntimeError(f"the emulator did not come up ({exc}); see {work / 'emulator.log'}") from exc
        harness.start_watcher("--tracks")
        daemon = harness.start_daemon()
        log.info("emulator, daemon and watcher running; streaming %s at %gx", recording, speed)
        while emulator.poll() is None:
            if daemon.poll() is not None:
                raise RuntimeError(f"the daemon exited early ({daemon.returncode}); see {work / 'daemon.log'}")
            time.sleep(0.2)
        time.sleep(1.5)  # the last window's poses on their way
        daemon_rc = harness.stop("daemon")
        time.sleep(0.5)
        harness.stop("watcher")
        if daemon_rc != 0:
            raise RuntimeError(f"the daemon stopped with exit code {daemon_rc}; see {work / 'daemon.log'}")
        messages = harness.messages()
    summary = summarise(recording, work, messages)
    (work / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="neurit-demo", description=__doc__)
    parser.add_argument("--recording", type=Path, required=True)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--work", type=Path, default=Path("out/demo"))
    parser.add_argument("--speed", type=float, default=4.0, help="emulator time scale")
    parser.add_argument("--faults", help="emulator fault spec, e.g. garbage=0.01,crc=0.005")
    args = parser.parse_args(argv)
    setup_logging()
    started = time.monotonic()
    try:
        summary = run_demo(args.recording, args.bundle.resolve(), args.work.resolve(), args.speed, args.faults)
    except RuntimeError as exc:
        log.error("%s", exc)
        return 1
    lines = [
        "",
        "NeurIT Edge demo",
        f"  recording        {args.recording} ({summary.get('length_m', 0):.0f} m in {summary.get('duration_s', 0):.0f} s)",
        f"  poses received   {summary['poses_received']} (over Zenoh, in another process)",
    ]
    if "ate_m" in summary:
        lines += [f"  accuracy         {metrics_line(summary)}"]
    if "e2e_latency_ms" in summary:
        e2e, model = summary["e2e_latency_ms"], summary["model_latency_ms"]
        lines += [f"  latency p50/p99  end-to-end {e2e['p50']:.1f}/{e2e['p99']:.1f} ms, model {model['p50']:.1f}/{model['p99']:.1f} ms"]
    odometry = summary.get("odometry", {})
    if odometry.get("poses"):
        latency = odometry["latency_ms"]
        lines += [f"  odometry         {odometry['poses']} poses at {odometry['rate_hz']:g} Hz of device time, sample to publication "
                  f"p50/p99 {latency['p50']:.1f}/{latency['p99']:.1f} ms, largest correction step {odometry['largest_correction_step_m']:.3f} m"]
    if (cpu := summary.get("daemon_cpu_ms_per_window")) and cpu.get("process") is not None:
        lines += [f"  daemon CPU       {cpu['process']:.1f} ms per window: the model {cpu['model']:.1f}, "
                  f"the pipeline around it {cpu['pipeline']:.1f}"]
    if summary.get("daemon_memory"):
        lines += [f"  daemon memory    {summary['daemon_memory']['rss_mb']:.0f} MB resident (peak {summary['daemon_memory']['peak_rss_mb']:.0f} MB)"]
    lines += [f"  power            {summary.get('power', 'unavailable')}",
              f"  trajectory       {summary.get('trajectory_png', 'none')}",
              f"  (took {time.monotonic() - started:.0f} s; details in {args.work}/summary.json)", ""]
    sys.stdout.write("\n".join(lines) + "\n")
    return 0 if summary["poses_received"] else 1


if __name__ == "__main__":
    sys.exit(main())
