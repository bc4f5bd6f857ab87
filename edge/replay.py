"""Offline replay: the daemon's pipeline over a recording, as fast as it runs.

The recording goes through the CH110 wire format first (``edge.evaluation.track``), so
replay sees what the live daemon sees from an emulated CH110 streaming the same
recording, and it is scored by the one evaluation path (``edge.evaluation``).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from edge.evaluation import SequenceResult, evaluate_trajectory, track
from edge.pipeline import StepModel
from edge.records import tum_lines
from edge.trajectory import Trajectory
from firmware_io.recording import Recording

log = logging.getLogger(__name__)


def replay(model: StepModel, recording: Recording, name: str, alignment: str = "anchor") -> tuple[Trajectory, SequenceResult | None]:
    """The estimated trajectory, and its evaluation where the recording has ground truth."""
    trajectory = track(model, recording)
    if recording.groundtruth is None or len(trajectory) < 2:
        return trajectory, None
    return trajectory, evaluate_trajectory(trajectory, recording, name, alignment)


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
