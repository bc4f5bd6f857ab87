"""The pose covariance: the track's extent, the fit, its calibration, and what a bundle carries."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from edge.inference.bundle import BundleError, load_bundle, write_manifest
from edge.offline.evaluation import SequenceResult
from edge.tracking.trajectory import Trajectory
from edge.tracking.uncertainty import SIGMA_RADIUS_2D, CovarianceModel, calibration, extent_along
from export.covariance import fit_covariance, sequence_errors

TRUE = CovarianceModel(position_floor_m2=0.01, position_per_m_m2=0.02, position_per_m2=1e-4, position_per_s_m2=0.001,
                       heading_floor_rad2=1e-4, heading_per_s_rad2=2e-5, heading_per_rad_rad2=1e-3,
                       velocity_forward_m2ps2=0.01, velocity_lateral_m2ps2=0.004, yaw_rate_rad2ps2=0.002)


def test_the_extent_streams_window_by_window_as_over_the_whole_track():
    rng = np.random.default_rng(0)
    t = np.arange(2000) * 0.005
    pos = np.cumsum(rng.normal(0, 0.01, (2000, 2)), axis=0)
    heading = np.cumsum(rng.normal(0, 0.02, 2000))
    whole, _ = extent_along(t, pos, heading)
    parts, previous = [], None
    for piece in np.split(np.arange(2000), [200, 201, 202, 400, 1400, 1401]):  # and single samples, as the 50 Hz odometry's
        part, previous = extent_along(t[piece], pos[piece], heading[piece], previous)
        parts.append(part)
    np.testing.assert_allclose(np.concatenate(parts), whole, atol=1e-9)
    np.testing.assert_allclose(whole[-1], [t[-1], np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)),
                                           np.sum(np.abs(np.diff(heading)))], rtol=1e-9)
    # a heading that wraps from +179 to -179 degrees turned 2 degrees, not 358
    wrapped, _ = extent_along(t[:2], pos[:2], np.radians([179.0, -179.0]))
    assert wrapped[-1, 2] == pytest.approx(np.radians(2.0))


def synthetic_results(model: CovarianceModel, sequences: int, seed: int) -> list[SequenceResult]:
    """Straight drives whose position and heading errors are Gaussian with the model's variance
    at every sample (one unit draw per sequence, so each estimate is a smooth path)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 60.0, 0.1)
    results = []
    for i in range(sequences):
        speed = rng.uniform(0.3, 1.5)
        gt_pos = np.column_stack([speed * t, np.zeros_like(t)])
        gt_heading = 0.2 * np.sin(0.1 * t)
        extent, _ = extent_along(t, gt_pos, gt_heading)
        pos = gt_pos + np.sqrt(model.position_variance_m2(extent))[:, None] * rng.standard_normal(2)
        heading = gt_heading + np.sqrt(model.heading_variance_rad2(extent)) * rng.standard_normal()
        results.append(SequenceResult(f"s{i}", Trajectory.from_positions(t, pos, heading),
                                      Trajectory.from_positions(t, gt_pos, gt_heading), {}, "anchor"))
    return results


@pytest.mark.slow
def test_the_fit_recovers_a_known_model_and_is_calibrated_on_fresh_data():
    fitted = fit_covariance(synthetic_results(TRUE, 1000, seed=1))
    extent = np.array([[30.0, 30.0, 0.5], [60.0, 80.0, 1.0]])
    np.testing.assert_allclose(fitted.position_variance_m2(extent), TRUE.position_variance_m2(extent), rtol=0.25)
    np.testing.assert_allclose(fitted.heading_variance_rad2(extent), TRUE.heading_variance_rad2(extent), rtol=0.25)
    fresh = [sequence_errors(r) for r in synthetic_results(TRUE, 1000, seed=2)]
    shares = calibration(fitted, fresh)
    assert shares["position"]["within_1_sigma"] == pytest.approx(0.683, abs=0.05)
    assert shares["position"]["within_2_sigma"] == pytest.approx(0.954, abs=0.05)
    assert shares["position_unit_ellipses"]["within_1_sigma"] == pytest.approx(0.393, abs=0.05)
    assert shares["heading"]["within_1_sigma"] == pytest.approx(0.683, abs=0.06)
    # a model that claims half the variance is caught out
    overconfident = CovarianceModel(**{k: v / 4 for k, v in TRUE.to_dict().items() if k != "schema"})
    assert calibration(overconfident, fresh)["position"]["within_1_sigma"] < 0.45
    assert SIGMA_RADIUS_2D[1] == pytest.approx(1.515, abs=1e-3) and SIGMA_RADIUS_2D[2] == pytest.approx(2.486, abs=1e-3)


def test_a_bundle_carries_its_covariance_and_refuses_a_broken_one(tiny_bundle, tmp_path):
    bundle = load_bundle(tiny_bundle)
    assert bundle.covariance is not None
    report = bundle.manifest["covariance"]
    assert report["fitted_on"]["splits"] == ["val"]
    for split in ("fitted", "test-seen", "test-unseen"):
        shares = report["calibration"][split]["position"]
        assert 0.0 <= shares["within_1_sigma"] <= shares["within_2_sigma"] <= 1.0
    broken = tmp_path / "broken"
    shutil.copytree(tiny_bundle, broken)
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["covariance"]["position_per_m_m2"] = -1.0
    write_manifest(broken, manifest)
    with pytest.raises(BundleError, match=r"covariance\.position_per_m_m2 must be a finite number >= 0"):
        load_bundle(broken)


@pytest.mark.slow
def test_the_covariance_may_be_fitted_on_other_recordings(tiny_bundle, tiny_dataset, tmp_path):
    from export.onnx_export import ExportError, score_bundle

    report = score_bundle(tiny_bundle, tiny_dataset, [tiny_dataset / "test-seen"])
    covariance = report["covariance"]
    assert covariance["fitted_on"] == {"splits": [str(tiny_dataset / "test-seen")], "sequences": len(report["metrics"]["test-seen"]["per_sequence"])}
    assert {"fitted", "val", "test-seen", "test-unseen"} <= covariance["calibration"].keys()
    (tmp_path / "other" / "val").mkdir(parents=True)
    with pytest.raises(ExportError, match="no recordings there"):
        score_bundle(tiny_bundle, tiny_dataset, [tmp_path / "other" / "val"])
    with pytest.raises(ExportError, match="not a split directory"):
        score_bundle(tiny_bundle, tiny_dataset, [tmp_path / "other"])


def test_the_calibration_benchmark_scores_the_shipped_covariance_as_the_manifest_does(tiny_bundle, tiny_dataset):
    """benchmarks/covariance.py takes the same evaluation path as the bundle's scoring: on the
    split the manifest scored, the pooled shares are the manifest's; per sequence they spread
    around them."""
    from benchmarks.covariance import split_calibration
    from edge.inference.runtime import VelocityModel
    from firmware_io.recording import list_sequences

    bundle = load_bundle(tiny_bundle)
    sequences = list_sequences(tiny_dataset, "test-unseen")
    result = split_calibration(VelocityModel(bundle), sequences)
    shipped = bundle.manifest["covariance"]["calibration"]["test-unseen"]
    assert result["sequences"] == len(sequences) and result["samples"] == shipped["samples"]
    assert result["position"] == pytest.approx(shipped["position"], abs=1e-9)
    for share, spread in result["per_sequence_position"].items():
        assert spread["min"] - 1e-3 <= result["position"][share] <= spread["max"] + 1e-3
        assert (spread["standard_error_of_mean"] is None) == (len(sequences) < 2)
    goal = result["goal"]
    assert result["goal_met"] == all(abs(result["position"][k] - goal[k]) <= 0.05 for k in goal)


def test_the_pose_covariance_starts_at_the_configured_uncertainty_of_the_start():
    """The model is fitted on tracks aligned at their start (its floor near 0); the daemon's and
    replay's odometry add what the configuration says of the start, and grow as the model does."""
    from edge.service.config import OdometryConfig

    fitted = CovarianceModel(**{**TRUE.__dict__, "position_floor_m2": 1e-12, "heading_floor_rad2": 0.0})
    started = OdometryConfig(initial_position_std_m=0.2, initial_yaw_std_deg=3.0).pose_covariance(fitted)
    at_start, later = np.zeros(3), np.array([60.0, 25.0, 4.0])
    assert float(started.position_variance_m2(at_start)) == pytest.approx(0.04)
    assert float(started.heading_variance_rad2(at_start)) == pytest.approx(np.radians(3.0) ** 2)
    grown = started.position_variance_m2(later) - started.position_variance_m2(at_start)
    assert float(grown) == pytest.approx(float(fitted.position_variance_m2(later) - fitted.position_variance_m2(at_start)))
    assert OdometryConfig(initial_position_std_m=0.0, initial_yaw_std_deg=0.0).pose_covariance(fitted) == fitted
