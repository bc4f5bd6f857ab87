"""Offline replay: the daemon's pipeline over a recording, as fast as it runs.

The recording goes through the CH110 wire format first (``edge.offline.evaluation.track``), so
replay sees what the live daemon sees from an emulated CH110 streaming the same
recording, and it is scored by the one evaluation path (``edge.offline.evaluation``).
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from edge.offline.evaluation import SequenceResult, evaluate_trajectory, track_windows, trajectory_from_windows
from edge.tracking.features import FeatureSpec
from edge.tracking.pipeline import StepModel, WindowResult
from edge.service.records import tum_lines
from edge.tracking.trajectory import Trajectory
from edge.tracking.uncertainty import CovarianceModel
from firmware_io.recording import Recording, wire_samples

log = logging.getLogger(__name__)


EPOCH_S = 1e9  # device times past this (2001-09-09 on) are the UNIX epoch's: the recording's own wall clock


def wall_offset_ns(t0_s: float, start_ns: int) -> int:
    """What makes device times wall-clock in a replay's MCAP: nothing where the recording is
    timed by the epoch already (an import of a ROS bag), else the offset that puts its first
    sample at ``start_ns``."""
    return 0 if t0_s >= EPOCH_S else start_ns - round(t0_s * 1e9)


def replay(model: StepModel, recording: Recording, name: str, alignment: str = "anchor", mcap: Path | None = None,
           covariance: CovarianceModel | None = None, direction: str = "model",
           mcap_start_ns: int | None = None) -> tuple[Trajectory, SequenceResult | None]:
    """The estimated trajectory, and its evaluation where the recording has ground truth;
    with ``mcap``, the samples and windows also recorded there (``edge.transport.mcap_record``),
    its first sample stamped ``mcap_start_ns`` (default: now) unless the recording is timed by
    the epoch; ``direction`` as the daemon's ``pipeline.direction``."""
    samples = wire_samples(recording)
    windows = track_windows(model, samples, direction=direction, covariance=covariance)
    if mcap is not None:
        start_ns = time.time_ns() if mcap_start_ns is None else mcap_start_ns
        write_mcap(mcap, samples, windows, covariance, model.features, wall_offset_ns(float(samples["t_s"][0]), start_ns))
    trajectory = trajectory_from_windows(windows)
    if recording.groundtruth is None or len(trajectory) < 2:
        return trajectory, None
    return trajectory, evaluate_trajectory(trajectory, recording, name, alignment)


def write_mcap(path: Path, samples: np.ndarray, windows: list[WindowResult], covariance: CovarianceModel | None,
               features: FeatureSpec, offset_ns: int = 0) -> None:
    """The replay as the daemon would have recorded it, stamped with the device clock plus
    ``offset_ns`` (``wall_offset_ns``): every sample, the odometry and tf at the live
    daemon's ``odometry.rate_hz`` (each window's last pose where that is 0), and a status per
    window."""
    from edge.service.config import EdgeConfig
    from edge.tracking.highrate import HighRateOdometry, highrate_track
    from edge.transport.mcap_record import McapRecorder  # the ros2 extra

    if covariance is None:
        raise ValueError("--mcap records odometry with a covariance, and this bundle has none "
                         "(neurit-export --rescore BUNDLE --data DIR fits it)")
    config = EdgeConfig()
    rate_hz = config.odometry.rate_hz
    poses = (highrate_track(HighRateOdometry(rate_hz, features.rate_hz, config.odometry.blend_s, config.imu_mount.quat_bs),
                            samples, windows) if 0 < rate_hz <= features.rate_hz else [])
    recorder = McapRecorder(path, config.ros2, config.odometry.pose_covariance(covariance), features.magnetometer,
                            max_bytes=int(config.records.max_mb * 2**20), keep=config.records.keep,
                            window_odometry=not poses, rate_hz=features.rate_hz, mount=config.imu_mount.mount)
    stamps = np.round(samples["t_s"] * 1e9).astype(np.int64) + offset_ns
    done = shown = 0
    for window in windows:
        until = int(np.searchsorted(samples["t_s"], window.t_s[-1], side="right"))
        recorder.imu(samples[done:until], stamps[done:until])
        done = until
        while shown < len(poses) and poses[shown].t_s <= window.t_s[-1]:
            recorder.odometry(poses[shown], round(poses[shown].t_s * 1e9) + offset_ns)
            shown += 1
        stamp = round(window.t_s[-1] * 1e9) + offset_ns
        recorder.window(window, stamp)
        recorder.diagnostics({"windows": window.seq + 1, "flags": ",".join(window.flags) or "-",
                         "model_ms": round(window.model_ms, 3), "preprocess_ms": round(window.preprocess_ms, 3)}, stamp)
    recorder.imu(samples[done:], stamps[done:])
    for pose in poses[shown:]:
        recorder.odometry(pose, round(pose.t_s * 1e9) + offset_ns)
    recorder.close()
    if recorder.failed:
        raise OSError(f"{path}: {recorder.failed}")
    log.info("wrote %d messages to %s", recorder.messages, ", ".join(str(p) for p in recorder.files))


def write_outputs(out: Path, trajectory: Trajectory, result: SequenceResult | None, name: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    tum = out / "trajectory.tum"
    tum.write_text(tum_lines(trajectory.t_s, trajectory.pos_m, trajectory.heading_rad))
    written.append(tum)
    if result is not None:
        (out / "metrics.json").write_text(json.dumps({"alignment": result.alignment, **result.metrics}, indent=2) + "\n")
        written.append(out / "metrics.json")
    try:
        gt = result.groundtruth.pos_m if result is not None else None
        est = result.estimate.pos_m if result is not None else trajectory.pos_m
        written.append(plot_paths(out / "trajectory.png", est, gt, result.metrics if result else {}, name))
    except ModuleNotFoundError:
        log.warning("matplotlib is not installed: no trajectory.png (pip install 'neurit-edge[plot]')")
    return written


def metrics_line(metrics: dict) -> str:
    """The headline metrics in one line, units included."""
    return (f"ATE {metrics['ate_m']:.2f} m, RTE {metrics['rte_m']:.2f} m, PDE {metrics['pde']:.4f}, "
            f"AYE {metrics['aye']:.3f} (course {metrics['course_rmse_deg']:.1f} deg, heading {metrics['heading_rmse_deg']:.1f} deg)")


def plot_paths(path: Path, est_m: np.ndarray, gt_m: np.ndarray | None, metrics: dict, title: str) -> Path:
    """Estimate against ground truth, top view, metrics in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    if gt_m is not None:
        ax.plot(gt_m[:, 0], gt_m[:, 1], color="black", lw=1.2, label="ground truth")
    ax.plot(est_m[:, 0], est_m[:, 1], color="tab:red", lw=1.0, label="NeurIT Edge")
    ax.plot(est_m[:1, 0], est_m[:1, 1], "o", color="tab:green", label="start")
    if metrics:
        title += "\n" + metrics_line(metrics)
    ax.set_title(title)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
