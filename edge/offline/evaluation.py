"""Evaluation: one path from a model and a recording to a trajectory and its metrics.

Training validation, the bundle's manifest metrics, ``neurit-edge replay``, the
benchmarks and the demo all score through this module, so the number that picks a
checkpoint is the number a bundle and the README report. Each step is its own function:

1. ``track``: the recording as a CH110 delivers it (``wire_samples``) through the
   daemon's own ``Tracker``: gap handling, streaming features, one step per window with
   the state carried across the whole sequence, integration with the real timestamps.
   The model is anything with the runtime's contract (``StepModel``): the onnxruntime
   session of a bundle, a PyTorch network during training, a classical filter.
2. ``associate``: the ground truth (measured positions, their central-difference
   velocity, the body yaw) interpolated at the estimate's sample times, over the span
   both cover.
3. ``anchor``: the ground truth translated to start where the estimate starts. Dead
   reckoning knows only where it started, so this is the paper's protocol and the default.
4. ``align_se2`` (optional, ``alignment="se2"``): the estimate additionally turned about
   the vertical and shifted onto the ground truth by least squares (Umeyama without
   scale, in the plane: evo's ``--align`` for a ground robot). It removes the initial
   heading error; every result says which alignment it used.
5. ``edge.tracking.metrics``: ATE, RTE, PDE, AYE, the course and the heading errors on the associated pair.
6. ``evaluate_dataset``: the mean of each metric over sequences (every sequence counts
   once, as in the paper's tables), with the per-sequence results kept.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
import numpy as np

from edge.tracking.metrics import METRIC_KEYS, trajectory_metrics
from edge.tracking.pipeline import StepModel, Tracker, WindowResult
from edge.tracking.trajectory import Trajectory, velocity_from_positions
from edge.tracking.uncertainty import CovarianceModel
from firmware_io.recording import Recording, wire_samples
from firmware_io.resample import interpolate
from firmware_io.rotations import interpolate_angle, quat_yaw

ALIGNMENTS = ("anchor", "se2")


class EvaluationError(ValueError):
    """A recording that cannot be scored; the message says why."""


@dataclass(frozen=True)
class SequenceResult:
    name: str
    estimate: Trajectory
    groundtruth: Trajectory  # associated with the estimate: the same times, anchored or aligned
    metrics: dict[str, float]
    alignment: str


@dataclass(frozen=True)
class DatasetResult:
    alignment: str
    mean: dict[str, float]
    sequences: list[SequenceResult]

    def to_dict(self) -> dict:
        return {
            "alignment": self.alignment,
            "sequences": len(self.sequences),
            "mean": self.mean,
            "per_sequence": [{"sequence": r.name, **r.metrics} for r in self.sequences],
        }


def track_windows(model: StepModel, samples: np.ndarray, chunk: int = 4096, direction: str = "model",
                  covariance: CovarianceModel | None = None) -> list[WindowResult]:
    """Every window the daemon's pipeline produces from these samples, the state reset first
    (``direction``: the daemon's ``pipeline.direction``; ``covariance``: the bundle's, which
    the fused filter weighs the network's velocity by)."""
    model.reset()
    tracker = Tracker(model, direction=direction, covariance=covariance)
    windows = []
    for start in range(0, len(samples), chunk):
        windows += tracker.push(samples[start : start + chunk])
    return windows


def trajectory_from_windows(windows: list[WindowResult]) -> Trajectory:
    if not windows:
        return Trajectory(np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    return Trajectory(
        np.concatenate([w.t_s for w in windows]),
        np.concatenate([w.pos_m for w in windows]),
        np.concatenate([w.vel_mps for w in windows]).astype(np.float64),
        np.concatenate([w.heading_rad for w in windows]),
    )


def track(model: StepModel, recording: Recording, direction: str = "model", covariance: CovarianceModel | None = None) -> Trajectory:
    """The model's trajectory over a recording, as the live daemon would estimate it."""
    return trajectory_from_windows(track_windows(model, wire_samples(recording), direction=direction, covariance=covariance))


def groundtruth_trajectory(recording: Recording) -> Trajectory:
    gt = recording.groundtruth
    if gt is None:
        raise EvaluationError("the recording has no groundtruth.npy")
    pos = gt.pos_m[:, :2]
    if not recording.groundtruth_orientation_measured:  # positions only: the body's yaw is the course
        return Trajectory.from_positions(gt.t_s, pos)
    return Trajectory(gt.t_s, pos, velocity_from_positions(gt.t_s, pos), quat_yaw(gt.quat_wxyz))


def associate(estimate: Trajectory, groundtruth: Trajectory) -> tuple[Trajectory, Trajectory]:
    """The estimate over the span the ground truth covers, and the ground truth at its times."""
    inside = (estimate.t_s >= groundtruth.t_s[0]) & (estimate.t_s <= groundtruth.t_s[-1])
    if inside.sum() < 2:
        raise EvaluationError(f"the estimate ({len(estimate)} samples) and the ground truth share fewer than 2 sample times")
    est = estimate.select(inside)

    gt = groundtruth
    return est, Trajectory(est.t_s, interpolate(gt.t_s, gt.pos_m, est.t_s), interpolate(gt.t_s, gt.vel_mps, est.t_s),
                           interpolate_angle(gt.t_s, gt.heading_rad, est.t_s))


def anchor(estimate: Trajectory, groundtruth: Trajectory) -> Trajectory:
    """The ground truth translated so that both start at the same point."""
    return groundtruth.transformed(0.0, estimate.pos_m[0] - groundtruth.pos_m[0])


def align_se2(estimate: Trajectory, groundtruth: Trajectory) -> Trajectory:
    """The estimate turned about the vertical and shifted to fit the ground truth in the
    least-squares sense (Umeyama 1991, rotation and translation only)."""
    est_mean, gt_mean = estimate.pos_m.mean(axis=0), groundtruth.pos_m.mean(axis=0)
    cov = (groundtruth.pos_m - gt_mean).T @ (estimate.pos_m - est_mean)  # (2, 2)
    angle = float(np.arctan2(cov[1, 0] - cov[0, 1], cov[0, 0] + cov[1, 1]))
    c, s = np.cos(angle), np.sin(angle)
    return estimate.transformed(angle, gt_mean - np.array([[c, -s], [s, c]]) @ est_mean)


def evaluate_trajectory(estimate: Trajectory, recording: Recording, name: str = "", alignment: str = "anchor") -> SequenceResult:
    """Associate, anchor (and align when asked), and score an estimated trajectory."""
    if alignment not in ALIGNMENTS:
        raise EvaluationError(f"alignment {alignment!r}: expected one of {', '.join(ALIGNMENTS)}")
    if len(estimate) < 2:
        raise EvaluationError(f"{name or 'the recording'}: the estimate has {len(estimate)} samples; "
                              "a recording shorter than one model window cannot be scored")
    est, gt = associate(estimate, groundtruth_trajectory(recording))
    gt = anchor(est, gt)
    if alignment == "se2":
        est = align_se2(est, gt)
    metrics = trajectory_metrics(est.t_s, est.pos_m, gt.pos_m, est.vel_mps, gt.vel_mps, est.heading_rad, gt.heading_rad)
    return SequenceResult(name, est, gt, metrics, alignment)


def evaluate_recording(model: StepModel, recording: Recording, name: str = "", alignment: str = "anchor",
                       direction: str = "model", covariance: CovarianceModel | None = None) -> SequenceResult:
    return evaluate_trajectory(track(model, recording, direction, covariance), recording, name, alignment)


def mean_metrics(results: list[SequenceResult]) -> dict[str, float]:
    return {k: float(np.mean([r.metrics[k] for r in results])) for k in METRIC_KEYS}


def evaluate_dataset(model: StepModel, recordings: Mapping[str, Recording], alignment: str = "anchor",
                     direction: str = "model", covariance: CovarianceModel | None = None) -> DatasetResult:
    """Every recording through ``evaluate_recording``, and the mean over them."""
    if not recordings:
        raise EvaluationError("no recordings to evaluate")
    results = [evaluate_recording(model, recording, name, alignment, direction, covariance) for name, recording in recordings.items()]
    return DatasetResult(alignment, mean_metrics(results), results)
