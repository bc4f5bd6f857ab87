"""Offline replay: the daemon's pipeline over a recording, as fast as it runs.

The recording goes through the CH110 wire format first (``wire_samples``), so replay
sees what the live daemon sees from an emulated CH110 streaming the same recording.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.metrics import trajectory_metrics
from edge.pipeline import Tracker, WindowResult
from edge.records import tum_lines
from edge.runtime import VelocityModel
from firmware_io.recording import Recording, wire_samples

log = logging.getLogger(__name__)


@dataclass
class Trajectory:
    t_s: np.ndarray
    pos_m: np.ndarray
    heading_rad: np.ndarray
    vel_mps: np.ndarray
    windows: list[WindowResult]

    @classmethod
    def from_windows(cls, windows: list[WindowResult]) -> "Trajectory":
        if not windows:
            empty = np.zeros((0, 2))
            return cls(np.zeros(0), empty, np.zeros(0), empty, [])
        return cls(
            np.concatenate([w.t_s for w in windows]),
            np.concatenate([w.pos_m for w in windows]),
            np.concatenate([w.heading_rad for w in windows]),
            np.concatenate([w.vel_mps for w in windows]),
            windows,
        )


def run_tracker(model: VelocityModel, samples: np.ndarray, chunk: int = 4096) -> Trajectory:
    model.reset()
    tracker = Tracker(model)
    windows = []
    for start in range(0, len(samples), chunk):
        windows += tracker.push(samples[start : start + chunk])
    return Trajectory.from_windows(windows)


def groundtruth_at(recording: Recording, t_s: np.ndarray) -> np.ndarray:
    """Ground-truth positions (N, 2) at the trajectory's times, relative to the start."""
    gt = recording.groundtruth
    pos = np.column_stack([np.interp(t_s, gt.t_s, gt.pos_m[:, i]) for i in range(2)])
    return pos - np.array([np.interp(recording.t_s[0], gt.t_s, gt.pos_m[:, i]) for i in range(2)])


def evaluate(model: VelocityModel, recording: Recording) -> tuple[Trajectory, dict]:
    traj = run_tracker(model, wire_samples(recording))
    if recording.groundtruth is None or len(traj.t_s) < 2:
        return traj, {}
    return traj, trajectory_metrics(traj.t_s, traj.pos_m, groundtruth_at(recording, traj.t_s), model.bundle.rate_hz)


def write_outputs(out: Path, recording: Recording, traj: Trajectory, metrics: dict, name: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    tum = out / "trajectory.tum"
    tum.write_text(tum_lines(traj.t_s, traj.pos_m, traj.heading_rad))
    written.append(tum)
    if metrics:
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        written.append(out / "metrics.json")
    try:
        written.append(plot_trajectory(out / "trajectory.png", traj, recording, metrics, name))
    except ModuleNotFoundError:
        log.warning("matplotlib is not installed: no trajectory.png (pip install 'neurit-edge[plot]')")
    return written


def plot_trajectory(path: Path, traj: Trajectory, recording: Recording, metrics: dict, title: str) -> Path:
    gt = groundtruth_at(recording, traj.t_s) if recording.groundtruth is not None and len(traj.t_s) else None
    return plot_paths(path, traj.pos_m, gt, metrics, title)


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
        title += f"\nATE {metrics['ate_m']:.2f} m, RTE {metrics['rte_m']:.2f} m, AYE {metrics['aye_deg']:.1f} deg"
    ax.set_title(title)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
