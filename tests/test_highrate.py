"""High-rate odometry between windows: the rate, the propagation, and corrections without jumps."""
from __future__ import annotations

import numpy as np
import pytest

from edge.tracking.features import FeatureSpec
from edge.tracking.highrate import HighRateOdometry, highrate_track
from edge.tracking.pipeline import Tracker
from firmware_io.rotations import quat_about_z
from firmware_io.schema import empty_samples
from test_pipeline import ScriptedModel

SPEC = FeatureSpec(magnetometer=False)
RATE = SPEC.rate_hz


def drive(seconds: int, yaw_rate_radps: float = 0.0) -> np.ndarray:
    n = seconds * SPEC.window
    samples = empty_samples(n)
    samples["t_s"] = np.arange(n) / RATE
    samples["host_t_s"] = samples["t_s"]
    samples["acc_mps2"], samples["gyro_radps"] = [0.0, 0.0, 9.8], [0.0, 0.0, yaw_rate_radps]
    samples["quat_wxyz"] = quat_about_z(yaw_rate_radps * samples["t_s"])
    return samples


def nav_velocity(samples: np.ndarray, forward_mps: np.ndarray) -> list[np.ndarray]:
    """Per window, the velocity of a robot driving forwards at ``forward_mps`` (per window) along its yaw."""
    yaw = np.unwrap(2 * np.arctan2(samples["quat_wxyz"][:, 3], samples["quat_wxyz"][:, 0]))
    out = []
    for k, speed in enumerate(forward_mps):
        w = yaw[k * SPEC.window : (k + 1) * SPEC.window]
        out.append((speed * np.column_stack([np.cos(w), np.sin(w)])).astype(np.float32))
    return out


def test_poses_come_at_the_rate_and_follow_a_steady_drive():
    samples = drive(6, yaw_rate_radps=0.3)
    windows = Tracker(ScriptedModel(SPEC, nav_velocity(samples, [0.8] * 6))).push(samples)
    odometry = HighRateOdometry(50.0, RATE)
    assert odometry.samples_to_pose() == 4
    poses = highrate_track(odometry, samples, windows)
    assert len(poses) == (len(samples) - 1) // 4  # the first sample is where the track starts
    assert np.allclose(np.diff([p.t_s for p in poses]), 0.02)
    # after the first window, the propagated pose turns with the body and stays on the true arc
    track_t = np.concatenate([w.t_s for w in windows])
    track_pos = np.concatenate([w.pos_m for w in windows])
    late = [p for p in poses if p.t_s > 2.0]
    error = [np.hypot(*(np.array([p.state.x_m, p.state.y_m]) - track_pos[np.searchsorted(track_t, p.t_s)])) for p in late]
    assert max(error) < 0.02
    assert all(p.state.vel_body_mps == pytest.approx((0.8, 0.0), abs=1e-5) for p in late)
    heading = np.array([p.state.yaw_rad for p in late])
    np.testing.assert_allclose(np.unwrap(heading), 0.3 * np.array([p.t_s for p in late]), atol=1e-4)


def test_without_windows_propagation_goes_on_in_bounded_memory_and_a_late_window_rebases_as_ever():
    """One window, then 40 s of samples without one (a stream that keeps resetting): the poses
    go on along the last velocity, the samples kept to re-propagate stay within twice
    ``KEEP_S``, and a window at the end re-bases the track exactly as with them all kept."""
    from edge.tracking import highrate

    samples = drive(42, yaw_rate_radps=0.1)
    windows = Tracker(ScriptedModel(SPEC, nav_velocity(samples, [0.5] * 42))).push(samples)
    kept_all = HighRateOdometry(50.0, RATE)
    kept_all._keep = 10**9
    bounded = HighRateOdometry(50.0, RATE)
    tracks = []
    for odometry in (kept_all, bounded):
        poses = highrate_track(odometry, samples[: 41 * SPEC.window], windows[:1])
        longest = len(odometry._since_t)
        odometry.on_window(windows[40])  # ends 40 s later, within the last KEEP_S of samples
        poses += odometry.push(samples[41 * SPEC.window :])
        tracks.append((np.array([(p.t_s, p.state.x_m, p.state.y_m) for p in poses]), longest))
    (full, full_longest), (folded, folded_longest) = tracks
    assert full_longest > 40 * RATE - 1 and folded_longest <= 2 * highrate.KEEP_S * RATE
    np.testing.assert_allclose(folded, full, atol=1e-9)


def test_a_new_windows_correction_fades_in_without_a_jump():
    samples = drive(5)
    # the robot slows from 1.0 to 0.5 m/s in window 2: the propagation overshoots until window 2 arrives
    windows = Tracker(ScriptedModel(SPEC, nav_velocity(samples, [1.0, 1.0, 0.5, 0.5, 0.5]))).push(samples)
    odometry = HighRateOdometry(50.0, RATE, blend_s=0.5)
    poses = highrate_track(odometry, samples, windows)
    x = np.array([p.state.x_m for p in poses])
    t = np.array([p.t_s for p in poses])
    steps = np.diff(x)[t[1:] > 1.6]  # after the start-up catch-up (no velocity before the first window)
    # no step bigger than driving at 1 m/s for 20 ms plus a 25th of the correction
    correction = 0.5 * 1.0  # 0.5 m/s too fast for the 1 s of window 2
    assert steps.max() <= 1.0 * 0.02 + correction / 25 + 1e-6
    assert steps.max() > 0.5 * 0.02 + correction / 50  # the correction shows, spread out
    # the largest step of all: the first window's 1 m catch-up, a 25th at a time
    assert odometry.largest_step_m == pytest.approx(1.0 / 25, rel=0.05)
    # the correction is gone 0.5 s later: the pose sits on the window track again
    track_t = np.concatenate([w.t_s for w in windows])
    track_x = np.concatenate([w.pos_m[:, 0] for w in windows])
    settled = (t > 3.0 + 0.55) & (t < 4.0)
    np.testing.assert_allclose(x[settled], np.interp(t[settled], track_t, track_x), atol=0.01)
    assert all(p.correction_m == 0.0 for p, s in zip(poses, settled) if s)


def test_a_rate_above_the_sample_rate_is_refused(tiny_bundle, tmp_path):
    from edge.service.config import ConfigError, EdgeConfig
    from edge.service.daemon import Daemon

    config = EdgeConfig()
    config.model.bundle = str(tiny_bundle)
    config.odometry.rate_hz = 400.0
    with pytest.raises(ConfigError, match=r"odometry\.rate_hz 400 is above the bundle's sample rate of 200 Hz"):
        Daemon(config)
