"""Orientation from a consumer 6-axis IMU, and the simulator's consumer profile behind it."""
import json
import logging

import numpy as np
import pytest

from firmware_io.recording import read_recording
from firmware_io.rotations import (angle_between_rad, integrate_gyro, quat_conjugate, quat_from_euler, quat_rotate, quat_yaw,
                                   vertical_in_sensor, wrap_angle)
from sim.attitude import AttitudeConfig, estimate_orientation, residual_weight, still_windows
from sim.cli import main as sim_main
from sim.fusion import mahony
from sim.generate import SequenceSpec, robot_constants, simulate_with_sensor
from sim.imu import IMU_PROFILES, measured_vertical

UP = np.array([0.0, 0.0, 1.0])


def tilt_error_deg(quat: np.ndarray, vertical: np.ndarray) -> np.ndarray:
    return np.rad2deg(angle_between_rad(vertical_in_sensor(quat), vertical))


@pytest.fixture(scope="module")
def consumer_run():
    imu = IMU_PROFILES["consumer"]
    robot = robot_constants(0, imu)
    recording, sensor = simulate_with_sensor(SequenceSpec("B", 180.0, 101, "none", False), robot, imu)
    return recording, sensor, measured_vertical(sensor, robot, recording.info["gravity_mps2"])


@pytest.mark.slow
def test_the_consumer_profile_is_a_hard_case(consumer_run):
    recording, sensor, _ = consumer_run
    assert 0.5 < np.rad2deg(np.linalg.norm(sensor.gyro_bias_radps[0])) < 5.0
    # warm-up moves the bias during the run
    assert np.rad2deg(np.linalg.norm(sensor.gyro_bias_radps[-1] - sensor.gyro_bias_radps[0])) > 0.05
    ch110 = IMU_PROFILES["ch110"]
    quiet, _ = simulate_with_sensor(SequenceSpec("B", 180.0, 101), robot_constants(0, ch110), ch110)
    shake = np.std(np.linalg.norm(recording.acc_mps2, axis=1))
    assert shake > 1.5 * np.std(np.linalg.norm(quiet.acc_mps2, axis=1))
    # the gated filter the importer used loses the tilt on it
    assert np.percentile(tilt_error_deg(mahony(recording.t_s, recording.gyro_radps, recording.acc_mps2), consumer_run[2]), 99) > 5.0


@pytest.mark.slow
def test_tilt_holds_under_vibration_and_a_degree_per_second_of_bias(consumer_run):
    recording, sensor, vertical = consumer_run
    quat, bias = estimate_orientation(recording.t_s, recording.gyro_radps, recording.acc_mps2)
    assert np.percentile(tilt_error_deg(quat, vertical), 99) < 2.0
    np.testing.assert_allclose(np.rad2deg(bias[0]), np.rad2deg(sensor.gyro_bias_radps[0]), atol=0.1)
    assert recording.quat_wxyz is not None and np.allclose(recording.quat_wxyz, quat)


@pytest.mark.slow
def test_yaw_drifts_less_than_the_gyro_corrected_once_at_the_start(consumer_run):
    recording, sensor, _ = consumer_run
    quat, bias = estimate_orientation(recording.t_s, recording.gyro_radps, recording.acc_mps2)
    dt = np.diff(recording.t_s, prepend=recording.t_s[0] - 1 / recording.rate_hz)
    once = integrate_gyro(sensor.quat_ws[0], recording.gyro_radps - bias[0], dt)[1:]

    def drift(q):
        error = wrap_angle(quat_yaw(q) - quat_yaw(sensor.quat_ws))
        return abs(np.rad2deg(wrap_angle(error[-1] - error[0])))

    assert drift(quat) < drift(once)


def test_a_steady_turn_in_place_is_not_still_and_a_standing_unit_is():
    rate_hz, n = 200.0, 400
    rng = np.random.default_rng(0)
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(0, 0.03, (n, 3))
    standing = rng.normal(0, np.deg2rad(0.1), (n, 3)) + np.deg2rad([1.0, -0.5, 0.8])
    turning = standing + np.deg2rad([0.0, 0.0, 30.0])
    cfg = AttitudeConfig()
    assert still_windows(standing, acc, rate_hz, cfg)[-1]
    assert not still_windows(turning, acc, rate_hz, cfg).any()


def test_a_wrong_tilt_is_always_pulled_back():
    level = np.array([1.0, 0.0, 0.0, 0.0])
    upside_down = quat_from_euler(np.pi - 0.1, 0.0, 0.0)
    assert residual_weight(level, [0.0, 0.0, 9.81], AttitudeConfig()) == pytest.approx(1.0)
    assert residual_weight(upside_down, [0.0, 0.0, 9.81], AttitudeConfig()) >= AttitudeConfig().residual_floor
    # standing still after a start tilted by 20 degrees: the estimate levels within seconds
    n, rate_hz = 2000, 200.0
    t = np.arange(n) / rate_hz
    tilted_start = quat_rotate(quat_conjugate(quat_from_euler(np.deg2rad(20), 0, 0)), np.array([0, 0, 9.81]))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    acc[:100] = tilted_start
    quat, _ = estimate_orientation(t, np.zeros((n, 3)) + 1e-6, acc)
    assert tilt_error_deg(quat[-1:], UP[None])[0] < 0.5


@pytest.mark.e2e
def test_neurit_sim_writes_a_consumer_dataset_without_orientation_or_magnetometer(tmp_path, caplog):
    out = tmp_path / "consumer"
    assert sim_main(["generate", "--preset", "tiny", "--out", str(out), "--seed", "3", "--jobs", "1",
                     "--imu", "consumer", "--no-orientation", "--no-magnetometer"]) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["imu_profile"] == "consumer" and meta["fusion"] == "none" and not meta["magnetometer"]
    recording = read_recording(out / "test-unseen" / "B-000")
    assert not recording.has_magnetometer and recording.info["orientation"].startswith("computed: sim.attitude")
    assert recording.info["imu"]["gyro_turn_on_bias_dps"] == 1.0


def test_a_start_integral_gain_learns_a_horizontal_bias_sooner_and_is_off_unless_asked_for():
    """Driving a slow circle, never still, the gyro 2 deg/s off about x: with k_i_start the
    bias is learnt within the first minute; without it the estimate is the shipped one."""
    n, rate_hz = 60 * 200, 200.0
    t = np.arange(n) / rate_hz
    rng = np.random.default_rng(3)
    # vibration keeps every window from looking still
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(0.0, 0.5, (n, 3))
    gyro = np.column_stack([np.full(n, np.deg2rad(2.0)), np.zeros(n), np.full(n, 0.2)]) + rng.normal(0.0, 0.01, (n, 3))
    shipped, shipped_bias = estimate_orientation(t, gyro, acc)
    same, _ = estimate_orientation(t, gyro, acc, AttitudeConfig(k_i_start=AttitudeConfig().k_i))
    np.testing.assert_array_equal(shipped, same)
    _, started_bias = estimate_orientation(t, gyro, acc, AttitudeConfig(k_i_start=0.5, k_i_start_tau_s=20.0))
    assert abs(np.rad2deg(started_bias[-1, 0]) - 2.0) < 0.3 < abs(np.rad2deg(shipped_bias[-1, 0]) - 2.0)
