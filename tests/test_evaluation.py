"""The one evaluation path: metrics as the paper defines them, association, anchoring,
alignment, and the same numbers for a network in training and its exported bundle."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from edge.inference.bundle import load_bundle
from edge.offline.evaluation import (EvaluationError, align_se2, anchor, associate, evaluate_dataset, evaluate_recording,
                             evaluate_trajectory, groundtruth_trajectory, track)
from edge.tracking.features import FeatureSpec
from edge.tracking.metrics import aye, course_rmse_deg, heading_rmse_deg, pde, rte_m, rte_pairs, trajectory_metrics
from edge.inference.runtime import VelocityModel
from edge.tracking.trajectory import Trajectory
from export.evaluate import TorchStepModel, WindowRecorder, validate
from export.onnx_export import load_checkpoint
from firmware_io.recording import GroundTruth, Recording, read_split
from conftest import synthetic_recording


def random_walk(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.01, (n, 2)), axis=0)


def test_metrics_follow_the_papers_definitions():
    t = np.arange(0, 10, 0.005)
    gt = np.column_stack([t, np.zeros_like(t)])
    v = np.column_stack([np.ones_like(t), np.zeros_like(t)])
    est = gt + np.array([0.3, 0.4])
    heading = np.full_like(t, np.radians(179.0))
    m = trajectory_metrics(t, est, gt, v, v, heading, heading - np.radians(358.0))
    assert m["ate_m"] == pytest.approx(0.5) and m["ate_per_axis_m"] == pytest.approx(0.5 / np.sqrt(2))
    assert m["rte_m"] == pytest.approx(0.0, abs=1e-9) and m["aye"] == pytest.approx(0.0)
    assert m["heading_rmse_deg"] == pytest.approx(2.0)  # wrapped: 358 degrees apart is 2
    assert heading_rmse_deg(np.zeros(3), np.radians([10.0, -10.0, 10.0])) == pytest.approx(10.0)
    assert pde(est, gt) == pytest.approx(0.5 / gt[-1, 0])
    # AYE is the RMS length of the difference of unit vectors, not an angle.
    turned = np.column_stack([np.zeros_like(t), -np.ones_like(t)])
    assert aye(turned, v) == pytest.approx(np.sqrt(2)) and course_rmse_deg(turned, v) == pytest.approx(90.0)
    assert aye(-v, v) == pytest.approx(2.0) and course_rmse_deg(-v, v) == pytest.approx(180.0)
    assert aye(np.zeros_like(v), v) == pytest.approx(1.0)  # at rest where the truth moves
    assert np.isnan(aye(v, np.zeros_like(v)))  # the truth never moves: no direction to compare
    # Courses of +179 and -179 degrees are 2 degrees apart, not 358.
    a, b = np.radians(179.0), np.radians(-179.0)
    assert course_rmse_deg(np.array([[np.cos(a), np.sin(a)]]), np.array([[np.cos(b), np.sin(b)]])) == pytest.approx(2.0)


def test_rte_pairs_are_60_s_apart_and_a_short_sequence_has_one_pair():
    t = np.arange(0, 100, 0.005)
    i, j = rte_pairs(t)
    assert len(i) == len(t) - 12000 and np.allclose(t[j] - t[i], 60.0)
    short = np.arange(0, 30, 0.005)
    i, j = rte_pairs(short)
    assert (i.tolist(), j.tolist()) == ([0], [len(short) - 1])
    est, gt = np.zeros((len(short), 2)), np.column_stack([short, np.zeros_like(short)])
    assert rte_m(short, est, gt) == pytest.approx(short[-1])
    # A gap (a state reset dropped samples): pairs still span 60 s of time, not 12000 samples.
    gappy = np.concatenate([np.arange(0, 50, 0.005), np.arange(60, 130, 0.005)])
    i, j = rte_pairs(gappy)
    assert np.all(gappy[j] - gappy[i] >= 60.0 - 0.0025) and np.all(gappy[j] - gappy[i] < 70.01)


def test_ate_and_rte_agree_with_evo():
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    t = np.arange(0, 150, 0.005)
    gt, est = random_walk(len(t), 1), random_walk(len(t), 2)

    def evo_trajectory(xy: np.ndarray) -> PoseTrajectory3D:
        quats = np.tile([1.0, 0, 0, 0], (len(xy), 1))
        return PoseTrajectory3D(positions_xyz=np.column_stack([xy, np.zeros(len(xy))]), orientations_quat_wxyz=quats, timestamps=t)

    ref, traj = evo_trajectory(gt), evo_trajectory(est)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, traj))
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=12000, delta_unit=evo_metrics.Unit.frames, all_pairs=True)
    rpe.process_data((ref, traj))
    ours = trajectory_metrics(t, est, gt, np.gradient(est, t, axis=0), np.gradient(gt, t, axis=0), np.zeros_like(t), np.zeros_like(t))
    assert ours["ate_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
    assert ours["rte_m"] == pytest.approx(rpe.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)


def circle_recording(seconds: float = 20.0) -> Recording:
    return synthetic_recording(seconds=seconds, rate_hz=100.0)


def test_association_interpolates_the_truth_and_keeps_to_its_span():
    rec = circle_recording()
    gt = groundtruth_trajectory(rec)
    t = np.arange(-1.0, 25.0, 0.005)  # starts before and ends after the ground truth
    est = Trajectory.from_positions(t, np.zeros((len(t), 2)))
    est_a, gt_a = associate(est, gt)
    assert est_a.t_s[0] >= gt.t_s[0] and est_a.t_s[-1] <= gt.t_s[-1]
    np.testing.assert_allclose(gt_a.pos_m[:, 0], np.interp(est_a.t_s, gt.t_s, gt.pos_m[:, 0]))
    with pytest.raises(EvaluationError, match="share fewer than 2"):
        associate(Trajectory.from_positions(t + 100, np.zeros((len(t), 2))), gt)


def test_anchoring_and_se2_alignment():
    rec = circle_recording()
    gt = groundtruth_trajectory(rec)
    # The truth turned by 30 degrees and shifted: the initial heading error of dead reckoning.
    est = gt.transformed(np.radians(30.0), np.array([5.0, -2.0]))
    anchored = evaluate_trajectory(est, rec, "circle")
    assert anchored.alignment == "anchor" and anchored.metrics["ate_m"] > 1.0
    np.testing.assert_allclose(anchored.groundtruth.pos_m[0], anchored.estimate.pos_m[0])
    aligned = evaluate_trajectory(est, rec, "circle", alignment="se2")
    assert aligned.metrics["ate_m"] < 1e-9 and aligned.metrics["aye"] < 1e-6
    fitted = align_se2(est, anchor(est, gt))
    np.testing.assert_allclose(fitted.heading_rad - gt.heading_rad, 0.0, atol=1e-9)
    with pytest.raises(EvaluationError, match="alignment 'sim3'"):
        evaluate_trajectory(est, rec, alignment="sim3")


class Oracle:
    """A model that knows the answer: the ground-truth velocity, window after window."""

    def __init__(self, recording: Recording) -> None:
        self._features = FeatureSpec(rate_hz=recording.rate_hz, window=100)
        self.velocity = groundtruth_trajectory(recording).vel_mps.astype(np.float32)
        self.reset()

    @property
    def features(self) -> FeatureSpec:
        return self._features

    def reset(self) -> None:
        self.next = 0

    def step(self, window: np.ndarray) -> np.ndarray:
        v = self.velocity[self.next : self.next + len(window)]
        self.next += len(window)
        return v


def test_a_model_with_the_right_velocity_scores_near_zero_through_the_tracker():
    rec = circle_recording(seconds=30.0)
    result = evaluate_recording(Oracle(rec), rec, "circle")
    assert len(result.estimate) == 3000  # 30 windows of 100 samples, all of the recording
    assert result.metrics["ate_m"] < 0.01 and result.metrics["aye"] < 0.01
    assert result.metrics["duration_s"] == pytest.approx(29.99, abs=0.01)


def test_a_recording_shorter_than_a_window_is_a_clear_error():
    rec = circle_recording(seconds=0.5)
    with pytest.raises(EvaluationError, match="shorter than one model window"):
        evaluate_recording(Oracle(rec), rec, "short")
    no_truth = Recording(rec.t_s, rec.gyro_radps, rec.acc_mps2, rec.mag_uT, rec.quat_wxyz)
    with pytest.raises(EvaluationError, match="no groundtruth"):
        groundtruth_trajectory(no_truth)


def test_training_validation_and_the_bundle_report_the_same_numbers(tiny_run, tiny_bundle, tiny_dataset):
    """The metric that picks best.pt is the one the manifest reports."""
    model, spec, ckpt = load_checkpoint(tiny_run / "best.pt")
    val = read_split(tiny_dataset, "val")
    in_training = validate(model, spec, val, torch.device("cpu")).mean
    bundle = load_bundle(tiny_bundle)
    exported = evaluate_dataset(VelocityModel(bundle), val).mean
    for key in ("ate_m", "rte_m", "pde", "aye"):
        assert exported[key] == pytest.approx(in_training[key], abs=1e-4)
        assert ckpt["val_metrics"][key] == pytest.approx(in_training[key], abs=1e-4)
    manifest = json.loads((tiny_bundle / "manifest.json").read_text())
    assert manifest["metrics"]["val"]["mean"]["ate_m"] == pytest.approx(in_training["ate_m"], abs=1e-4)
    assert manifest["metrics"]["test-unseen"]["alignment"] == "anchor"
    assert len(manifest["metrics"]["test-unseen"]["per_sequence"]) == 2


def with_gap(recording: Recording, start_s: float, seconds: float) -> Recording:
    """The recording with ``seconds`` of samples missing from ``start_s`` on."""
    t = recording.t_s - recording.t_s[0]
    keep = (t < start_s) | (t >= start_s + seconds)
    return Recording(recording.t_s[keep], recording.gyro_radps[keep], recording.acc_mps2[keep], recording.mag_uT[keep],
                     recording.quat_wxyz[keep], recording.groundtruth, recording.info)


def test_batched_validation_scores_what_stepping_window_by_window_does(tiny_run, tiny_dataset):
    """The streams stepped together, the shorter ones padded and one reset by a gap, give
    every sequence the metrics of the one-window-at-a-time adapter."""
    model, spec, _ = load_checkpoint(tiny_run / "best.pt")
    recordings = dict(read_split(tiny_dataset, "test-unseen")) | dict(read_split(tiny_dataset, "test-seen"))
    first = next(iter(recordings))
    recordings["gapped"] = with_gap(recordings[first], 7.3, 1.0)  # a long gap: the pipeline resets the state
    recordings["short"] = with_gap(recordings[first], 12.0, 1e9)  # fewer windows than the others
    one_by_one = evaluate_dataset(TorchStepModel(model, spec, torch.device("cpu")), recordings)
    batched = validate(model, spec, recordings, torch.device("cpu"), batch=3)
    assert [r.name for r in batched.sequences] == [r.name for r in one_by_one.sequences]
    for ours, reference in zip(batched.sequences, one_by_one.sequences):
        for key in ("ate_m", "rte_m", "pde", "aye"):
            assert ours.metrics[key] == pytest.approx(reference.metrics[key], rel=1e-4, abs=1e-5), (ours.name, key)
    recorder = WindowRecorder(spec)
    evaluate_recording(recorder, recordings["gapped"], "gapped")
    assert len(recorder.streams) == 2 and all(recorder.streams)  # the gap split it into two streams
    assert model.training is False  # load_checkpoint's eval mode is left as it was


def test_the_torch_adapter_carries_the_state_like_the_runtime(tiny_run, tiny_bundle, tiny_dataset):
    model, spec, _ = load_checkpoint(tiny_run / "best.pt")
    recording = next(iter(read_split(tiny_dataset, "test-seen").values()))
    torch_track = track(TorchStepModel(model, spec, torch.device("cpu")), recording)
    onnx_track = track(VelocityModel(load_bundle(tiny_bundle)), recording)
    np.testing.assert_allclose(torch_track.pos_m, onnx_track.pos_m, atol=1e-3)
    assert np.abs(torch_track.pos_m).max() > 0.1


def test_groundtruth_at_a_lower_rate_than_the_imu():
    rec = circle_recording()
    slow = GroundTruth(rec.t_s[::10], rec.groundtruth.pos_m[::10], rec.groundtruth.quat_wxyz[::10])
    gt = groundtruth_trajectory(Recording(rec.t_s, rec.gyro_radps, rec.acc_mps2, rec.mag_uT, rec.quat_wxyz, slow))
    est, gt_a = associate(groundtruth_trajectory(rec), gt)
    assert np.abs(est.pos_m - gt_a.pos_m).max() < 0.01  # a 10 Hz truth interpolated at 100 Hz
