"""The fused tracker (``pipeline.direction = "fused"``, ``edge.tracking.fusion``): what it takes from
the network, the orientation and rest, through the daemon's own ``Tracker``."""
from __future__ import annotations

import numpy as np
import pytest

from edge.tracking.features import FeatureSpec
from edge.tracking.fusion import PlanarFilter, RestDetector
from edge.tracking.highrate import HighRateOdometry, highrate_track
from edge.tracking.pipeline import Tracker
from firmware_io.rotations import quat_about_z
from firmware_io.schema import empty_samples
from test_pipeline import ScriptedModel

SPEC = FeatureSpec(magnetometer=False)


def stream(yaw_rad: np.ndarray, vibration_mps2: float, seed: int = 0) -> np.ndarray:
    """Samples at the bundle's rate whose orientation's yaw is ``yaw_rad``; a driving robot
    shakes its IMU (``vibration_mps2`` of noise on the accelerometer), a robot at rest does not."""
    n = len(yaw_rad)
    rng = np.random.default_rng(seed)
    samples = empty_samples(n)
    samples["t_s"] = np.arange(n) / SPEC.rate_hz
    samples["acc_mps2"] = np.array([0.0, 0.0, 9.81]) + vibration_mps2 * rng.standard_normal((n, 3))
    samples["gyro_radps"] = [0.0, 0.0, 0.02]  # a constant bias: no deviation at rest
    samples["quat_wxyz"] = quat_about_z(yaw_rad)
    samples["host_t_s"] = samples["t_s"]
    return samples


def test_at_rest_the_filter_learns_the_yaw_drift_as_a_bias_and_holds_the_heading():
    """A robot standing still while its orientation's yaw drifts at 0.01 rad/s: every window
    is at rest, the drift becomes the bias, the heading and the position stay put; plain
    integration's heading drifts with the orientation."""
    windows = 30
    n = windows * SPEC.window
    drift = 0.01 * np.arange(n) / SPEC.rate_hz
    samples = stream(0.3 + drift, vibration_mps2=0.0)
    still = [np.zeros((SPEC.window, 2), np.float32)] * windows
    tracker = Tracker(ScriptedModel(SPEC, still), direction="fused")
    fused = tracker.push(samples)
    plain = Tracker(ScriptedModel(SPEC, still)).push(samples)
    assert len(fused) == windows and all("at_rest" in w.flags for w in fused)
    assert tracker._filter.bias_radps == pytest.approx(0.01, rel=0.05)
    assert abs(fused[-1].heading_rad[-1] - 0.3) < 0.05 < abs(plain[-1].heading_rad[-1] - 0.3)
    np.testing.assert_allclose(fused[-1].pos_m[-1], [0.0, 0.0], atol=1e-3)
    assert fused[-1].heading_correction_rad == pytest.approx(fused[-1].heading_rad[-1] - plain[-1].heading_rad[-1])


def test_the_rest_detector_needs_a_quiet_imu_and_a_slow_network():
    quiet = np.tile([0.0, 0.0, 9.81], (120, 1))
    shaking = quiet + 0.3 * np.random.default_rng(1).standard_normal((120, 3))
    gyro = np.tile([0.01, -0.02, 0.03], (120, 1))  # biased, but steady
    slow, fast = np.full((120, 2), 0.01), np.full((120, 2), 0.5)
    detector = RestDetector()
    assert detector.at_rest(quiet, gyro, slow)
    assert not detector.at_rest(shaking, gyro, slow)
    assert not detector.at_rest(quiet, gyro, fast)
    assert not detector.at_rest(quiet, gyro + 0.1 * np.random.default_rng(2).standard_normal((120, 3)), slow)


def test_the_fused_filter_keeps_the_robot_on_its_heading_and_signs_its_speed():
    """Non-holonomic: the position moves along the heading, forwards and backwards, and the
    filtered speed follows the network's."""
    flt = PlanarFilter(window=SPEC.window)
    n = 10 * SPEC.window
    t = np.arange(n) / SPEC.rate_hz
    heading = np.full(n, 0.7)
    forward = np.column_stack([np.cos(heading), np.sin(heading)])
    pos, vel, fused = flt.step_window(t[: n // 2], heading[: n // 2], 1.0 * forward[: n // 2], at_rest=False)
    back, vel_back, _ = flt.step_window(t[n // 2 :], heading[n // 2 :], -1.0 * forward[n // 2 :], at_rest=False)
    along = np.vstack([pos, back])
    lateral = -np.sin(0.7) * along[:, 0] + np.cos(0.7) * along[:, 1]
    assert np.max(np.abs(lateral)) < 1e-9  # never off the line through the start along the heading
    assert np.dot(vel[-1], forward[0]) == pytest.approx(1.0, abs=0.05)
    assert np.dot(vel_back[-1], forward[0]) == pytest.approx(-1.0, abs=0.05)


def test_high_rate_poses_turn_with_the_fused_heading():
    """Between windows the odometry propagates with the orientation's yaw plus the filter's
    last correction, so its poses point where the fused track does."""
    windows = 6
    n = windows * SPEC.window
    samples = stream(0.3 + 0.01 * np.arange(n) / SPEC.rate_hz, vibration_mps2=0.0)
    still = [np.zeros((SPEC.window, 2), np.float32)] * windows
    results = Tracker(ScriptedModel(SPEC, still), direction="fused").push(samples)
    poses = highrate_track(HighRateOdometry(50.0, SPEC.rate_hz), samples, results)
    last = results[-2]  # the last window applied before the final poses
    after = [p for p in poses if last.t_s[-1] < p.t_s <= results[-1].t_s[0]]
    assert after and abs(last.heading_correction_rad) > 0.02
    for pose in after:
        device_yaw = 0.3 + 0.01 * pose.t_s
        assert pose.state.yaw_rad == pytest.approx(device_yaw + last.heading_correction_rad, abs=1e-6)  # float32 quaternions
