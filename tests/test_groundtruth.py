"""Position-only ground truth in ENU, NED or latitude/longitude: into the navigation frame."""
import numpy as np
import pymap3d
import pytest

from firmware_io.rotations import quat_about_z, quat_rotate
from sim.generate import SequenceSpec, robot_constants, simulate
from dataset_import.importers import ImportFormatError, import_recording
from dataset_import.plausibility import ImplausibleData

OFFSET_DEG = 40.0  # the reference system's heading origin, against the IMU's


@pytest.fixture(scope="module")
def simulated():
    return simulate(SequenceSpec("B", 60.0, 21), robot_constants(0))


def write(src, recording, gt_columns: dict[str, np.ndarray]):
    src.mkdir(parents=True, exist_ok=True)
    imu = {"t_s": recording.t_s} | {f"gyro_{a}_radps": recording.gyro_radps[:, i] for i, a in enumerate("xyz")}
    imu |= {f"acc_{a}_mps2": recording.acc_mps2[:, i] for i, a in enumerate("xyz")}
    imu |= {f"quat_{a}": recording.quat_wxyz[:, i] for i, a in enumerate("wxyz")}
    for stem, table in (("imu", imu), ("groundtruth", gt_columns)):
        np.savetxt(src / f"{stem}.csv", np.column_stack(list(table.values())), delimiter=",", header=",".join(table),
                   comments="", fmt="%.12g")
    return src


def reference_enu(recording) -> tuple[np.ndarray, np.ndarray]:
    """The truth as a reference system with its own heading origin reports it, at 10 Hz."""
    every = slice(None, None, 20)
    return recording.t_s[every], quat_rotate(quat_about_z(np.deg2rad(OFFSET_DEG)), recording.groundtruth.pos_m[every])


def test_the_heading_offset_is_fitted_from_the_course_and_recorded(tmp_path, simulated):
    t, enu = reference_enu(simulated)
    src = write(tmp_path / "enu", simulated, {"t_s": t, "pos_x_m": enu[:, 0], "pos_y_m": enu[:, 1], "pos_z_m": enu[:, 2]})
    out = import_recording("generic", src)
    heading = out.info["groundtruth_heading"]
    assert heading["method"] == "course" and out.info["groundtruth_frame"] == "enu"
    assert heading["offset_deg"] == pytest.approx(OFFSET_DEG, abs=2.0) and heading["residual_deg"] < 5.0
    truth = np.interp(out.t_s, simulated.t_s, simulated.groundtruth.pos_m[:, 0]) - simulated.groundtruth.pos_m[0, 0]
    assert np.abs(out.groundtruth.pos_m[:, 0] - truth).max() < 1.0


def test_ned_and_lla_import_to_the_same_trajectory_as_enu(tmp_path, simulated):
    t, enu = reference_enu(simulated)
    as_enu = import_recording("generic", write(tmp_path / "enu", simulated,
                                               {"t_s": t, "pos_x_m": enu[:, 0], "pos_y_m": enu[:, 1], "pos_z_m": enu[:, 2]}))
    ned = write(tmp_path / "ned", simulated, {"t_s": t, "pos_x_m": enu[:, 1], "pos_y_m": enu[:, 0], "pos_z_m": -enu[:, 2]})
    lat, lon, height = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], 52.0, 4.37, 12.0)
    lla = write(tmp_path / "lla", simulated, {"t_s": t, "lat_deg": lat, "lon_deg": lon, "height_m": height})
    for src, frame in ((ned, "ned"), (lla, "lla")):
        out = import_recording("generic", src, gt_frame=frame)
        assert out.info["groundtruth_frame"] == frame
        np.testing.assert_allclose(out.groundtruth.pos_m, as_enu.groundtruth.pos_m, atol=1e-3)
    # NED read as if it were ENU is a mirror image: its course cannot follow the IMU's yaw
    with pytest.raises(ImplausibleData, match=r"course does not follow the IMU's yaw .*--gt-frame ned"):
        import_recording("generic", ned)
    mirrored = import_recording("generic", ned, allow={"groundtruth-heading"})
    assert mirrored.info["groundtruth_heading"]["residual_deg"] > 20.0


def test_ground_truth_that_never_moves_or_lacks_columns_is_refused(tmp_path, simulated):
    t = simulated.t_s[::20]
    still = write(tmp_path / "still", simulated, {"t_s": t, "pos_x_m": 0 * t, "pos_y_m": 0 * t, "pos_z_m": 0 * t})
    with pytest.raises(ImportFormatError, match="never moves"):
        import_recording("generic", still)
    crawl = write(tmp_path / "crawl", simulated, {"t_s": t, "pos_x_m": 0.001 * np.arange(len(t)), "pos_y_m": 0 * t,
                                                  "pos_z_m": 0 * t})
    with pytest.raises(ImportFormatError, match="never moves faster than 0.2 m/s"):
        import_recording("generic", crawl)
    with pytest.raises(ImportFormatError, match="--gt-frame lla needs columns lat_deg, lon_deg, height_m; no lat_deg"):
        import_recording("generic", still, gt_frame="lla")


def test_a_slow_receiver_logged_at_a_higher_rate_imports_as_its_fixes(tmp_path, simulated, caplog):
    t, enu = reference_enu(simulated)  # 10 Hz
    fixes = slice(None, None, 10)  # a 1 Hz receiver ...
    held = np.repeat(enu[fixes], 10, axis=0)[: len(t)]  # ... whose last fix a logger repeats at 10 Hz
    columns = {"t_s": t, "pos_x_m": held[:, 0], "pos_y_m": held[:, 1], "pos_z_m": held[:, 2]}
    with caplog.at_level("INFO", logger="dataset_import.importers"):
        out = import_recording("generic", write(tmp_path / "held", simulated, columns))
    assert any("repeat the previous position" in r.getMessage() for r in caplog.records)
    only_fixes = {"t_s": t[fixes], "pos_x_m": enu[fixes, 0], "pos_y_m": enu[fixes, 1], "pos_z_m": enu[fixes, 2]}
    expected = import_recording("generic", write(tmp_path / "fixes", simulated, only_fixes))
    n = min(len(out), len(expected))
    np.testing.assert_allclose(out.groundtruth.pos_m[:n], expected.groundtruth.pos_m[:n], atol=1e-9)
    assert out.info["groundtruth_heading"]["residual_deg"] < 5.0


def test_a_vertical_gyro_bias_is_read_off_the_drift_against_the_course():
    """A robot on a circle, its gyro off by 0.3 deg/s about a tilted vertical: the
    calibration finds the 0.3, and a yaw drifting at 2 deg/min drifts at 2 by the course."""
    from conftest import synthetic_recording
    from dataset_import.groundtruth import heading_drift, vertical_gyro_bias

    rec = synthetic_recording(seconds=120.0, rate_hz=100.0)  # 0.3 rad/s at 0.5 m/s, yaw from the start's course
    up = np.array([np.sin(np.deg2rad(8.0)), 0.0, np.cos(np.deg2rad(8.0))])  # the mount leans 8 degrees
    bias = np.deg2rad(0.3) * up
    acc = np.tile(up * 9.81, (len(rec.t_s), 1))
    gyro = np.outer(rec.gyro_radps[:, 2], up) + bias
    found = vertical_gyro_bias(rec.t_s, gyro, acc, rec.t_s, rec.groundtruth.pos_m)
    assert np.rad2deg(found.rate_radps) == pytest.approx(0.3, abs=0.01) and found.residual_rad < np.deg2rad(1.0)
    course = 0.3 * rec.t_s  # the direction of travel on the circle
    drifting = course + np.deg2rad(2.0 / 60.0) * rec.t_s + 1.0
    assert heading_drift(rec.t_s, drifting, rec.t_s, rec.groundtruth.pos_m).as_dict()["drift_deg_per_min"] == pytest.approx(2.0, abs=0.05)


def test_an_import_starts_from_a_given_gyro_bias_and_records_it(tmp_path):
    from conftest import synthetic_recording
    from test_formats import write_morpinet

    rec = synthetic_recording(seconds=10, rate_hz=120.0)
    imu = write_morpinet(tmp_path, rec)
    plain = import_recording("morpinet", imu)
    given = import_recording("morpinet", imu, gyro_bias_radps=np.deg2rad([0.0, 0.0, 0.5]))
    assert plain.info["gyro_bias_dps"]["calibration"] is None
    assert given.info["gyro_bias_dps"]["calibration"] == [0.0, 0.0, 0.5] and given.info["gyro_bias_dps"]["start"][2] == pytest.approx(0.5)
    turned = np.unwrap(np.arctan2(2 * given.quat_wxyz[:, 0] * given.quat_wxyz[:, 3], 1 - 2 * given.quat_wxyz[:, 3] ** 2))
    turned_plain = np.unwrap(np.arctan2(2 * plain.quat_wxyz[:, 0] * plain.quat_wxyz[:, 3], 1 - 2 * plain.quat_wxyz[:, 3] ** 2))
    # 0.5 deg/s taken off the turn: about 5 degrees less over the 10 s
    assert np.rad2deg((turned_plain[-1] - turned_plain[0]) - (turned[-1] - turned[0])) == pytest.approx(5.0, abs=0.5)
