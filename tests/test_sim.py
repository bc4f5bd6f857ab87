"""Physics checks on simulated data, and determinism of the generator."""
from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import pytest

from firmware_io.recording import list_sequences, read_recording
from firmware_io.rotations import integrate_gyro, quat_multiply, quat_yaw, wrap_angle
from sim.body import BodySpec, body_kinematics
from sim.buildings import ROBOT_RADIUS_M, get_building
from sim.generate import SequenceSpec, generate_dataset, robot_constants, simulate
from sim.imu import ImuSpec, RobotConstants, measure
from sim.motion import RobotSpec, RouteDriver
from sim.plot import path_in_building, plot_sequence


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny")
    generate_dataset("tiny", root, seed=3, jobs=2)
    return root


@pytest.fixture(scope="module")
def recordings(tiny):
    return [read_recording(p) for split in ("train", "val", "test-seen", "test-unseen") for p in list_sequences(tiny, split)]


def test_every_split_is_there(tiny):
    for split in ("train", "val", "test-seen", "test-unseen"):
        assert list_sequences(tiny, split), split
    buildings = {read_recording(p).info["building"] for p in list_sequences(tiny, "test-unseen")}
    assert buildings == {"B", "C"}
    assert {read_recording(p).info["building"] for p in list_sequences(tiny, "train")} == {"A"}


def test_speed_never_above_the_robots_limit(recordings):
    for rec in recordings:
        assert rec.info["max_speed_mps"] <= 1.5
        pos = rec.groundtruth.pos_m[:, :2]
        speed = np.linalg.norm(pos[20:] - pos[:-20], axis=1) / 0.1  # over 0.1 s
        assert speed.max() <= 1.5
        assert speed.max() > 0.3  # it does move


def test_accelerometer_reads_g_at_rest(recordings):
    for rec in recordings:
        pos = rec.groundtruth.pos_m[:, :2]
        yaw = np.unwrap(quat_yaw(rec.groundtruth.quat_wxyz))
        speed = np.linalg.norm(pos[40:] - pos[:-40], axis=1) / 0.2
        turn = np.abs(yaw[40:] - yaw[:-40]) / 0.2
        rest = np.flatnonzero((speed < 0.02) & (turn < 0.02)) + 20
        assert rest.size > 200
        g = np.linalg.norm(rec.acc_mps2[rest], axis=1).mean()
        assert abs(g - rec.info["gravity_mps2"]) < 0.1


def test_quaternions_are_unit(recordings):
    for rec in recordings:
        np.testing.assert_allclose(np.linalg.norm(rec.quat_wxyz, axis=1), 1.0, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(rec.groundtruth.quat_wxyz, axis=1), 1.0, atol=1e-6)


def test_integrating_the_noise_free_gyro_reproduces_the_true_yaw():
    building = get_building("A")
    rng = np.random.default_rng(11)
    motion = RouteDriver(building.plan, RobotSpec(), rng).drive(60.0)
    fine = motion.upsample(5)
    body = body_kinematics(fine, 1000.0, building.gravity_mps2, building.floor_gradient, BodySpec(), rng)
    ideal = ImuSpec(
        acc_noise_density_ug_rthz=0, acc_turn_on_bias_mg=0, acc_bias_instability_mg=0, acc_scale_error_pct=0,
        acc_misalignment_deg=0, gyro_noise_density_dps_rthz=0, gyro_turn_on_bias_dps=0, gyro_bias_instability_dph=0,
        gyro_scale_error_pct=0, gyro_misalignment_deg=0,
    )
    readings = measure(body, building.field, ideal, RobotConstants.draw(ideal, rng), fine["accel_mps2"], rng)
    q = integrate_gyro(readings.quat_ws[0], readings.gyro_radps[1:], np.full(len(readings.index) - 1, 1 / 200))
    turned = np.abs(np.diff(np.unwrap(quat_yaw(readings.quat_ws)))).sum()
    assert turned > np.pi  # the route turns a good deal
    error = np.degrees(np.abs(wrap_angle(quat_yaw(q) - quat_yaw(readings.quat_ws))))
    assert error.max() < 0.5


@pytest.mark.slow
def test_onboard_yaw_drift_grows_with_time():
    early, late = [], []
    for seed in range(4):
        constants = robot_constants(seed)
        rec = simulate(SequenceSpec("A", 150.0, seed=100 + seed), constants)
        sensor_truth = quat_multiply(rec.groundtruth.quat_wxyz, constants.mount_quat_bs)
        drift = np.abs(wrap_angle(quat_yaw(rec.quat_wxyz) - quat_yaw(sensor_truth)))
        early.append(drift[200:2000].mean())
        late.append(drift[-2000:].mean())
    assert np.mean(late) > 3 * np.mean(early)


def test_magnetometer_is_realistic_and_varies_along_the_path(recordings):
    for rec in recordings:
        norm = np.linalg.norm(rec.mag_uT, axis=1)
        assert 15 < np.percentile(norm, 1) and np.percentile(norm, 99) < 120
        # rotate into the navigation frame: what is left varies with position, not heading
        from firmware_io.rotations import quat_rotate

        nav = quat_rotate(rec.quat_wxyz, rec.mag_uT)
        moving = np.linalg.norm(np.diff(rec.groundtruth.pos_m[:, :2], axis=0), axis=1) > 0.002
        assert nav[1:][moving].std(axis=0).max() > 1.0


def test_trajectories_stay_inside_the_floor_plan(recordings):
    for rec in recordings:
        plan = get_building(rec.info["building"]).plan
        path = path_in_building(rec)
        assert plan.footprint_free(path[:, 0], path[:, 1], ROBOT_RADIUS_M - 0.05).all()


def test_buildings_b_and_c_differ_from_a():
    a, b, c = (get_building(n) for n in "ABC")
    sizes = {(x.plan.width_m, x.plan.height_m) for x in (a, b, c)}
    assert len(sizes) == 3
    assert len({a.x_azimuth_deg, b.x_azimuth_deg, c.x_azimuth_deg}) == 3  # every pair differs, A and C too
    for other in (b, c):
        common = np.minimum(a.plan.occupancy.shape, other.plan.occupancy.shape)
        sa = a.plan.occupancy[: common[0], : common[1]]
        so = other.plan.occupancy[: common[0], : common[1]]
        assert (sa != so).mean() > 0.2
        assert not np.allclose(a.field.grid_uT.std(axis=(0, 1)), other.field.grid_uT.std(axis=(0, 1)), rtol=0.05)


@pytest.mark.slow
def test_same_seed_same_bytes_and_another_seed_differs(tmp_path, tiny):
    again = tmp_path / "again"
    generate_dataset("tiny", again, seed=3, jobs=1)
    for path in sorted(tiny.rglob("*")):
        if path.is_file():
            assert filecmp.cmp(path, again / path.relative_to(tiny), shallow=False), path
    other = tmp_path / "other"
    generate_dataset("tiny", other, seed=4, jobs=1)
    a = np.load(tiny / "train" / "A-000" / "rawdata.npy")
    b = np.load(other / "train" / "A-000" / "rawdata.npy")
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_generate_refuses_to_overwrite(tiny):
    with pytest.raises(FileExistsError, match="--overwrite"):
        generate_dataset("tiny", tiny, seed=3)


def test_plot_writes_a_png(tmp_path, recordings):
    out = plot_sequence(recordings[0], tmp_path / "seq.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_ranking_preset_has_the_bench_training_data_and_larger_test_splits():
    from sim.generate import dataset_plan

    bench, ranked = dataset_plan("bench", 0), dataset_plan("bench-eval", 0)
    for split in ("train", "val"):
        assert [(n, s) for sp, n, s in ranked if sp == split] == [(n, s) for sp, n, s in bench if sp == split]
    count = {split: sum(1 for sp, _, _ in ranked if sp == split) for split in ("test-seen", "test-unseen")}
    assert count == {"test-seen": 20, "test-unseen": 30}
    assert {s.building for sp, _, s in ranked if sp == "test-unseen"} == {"B", "C"}
    assert len({s.seed for _, _, s in ranked}) == len(ranked)
