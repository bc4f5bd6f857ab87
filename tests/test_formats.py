"""Round trips of every recording format, and importer errors that name the problem."""
from __future__ import annotations

import json
import logging
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import synthetic_recording
from firmware_io.recording import RecordingError, read_recording, write_recording
from firmware_io.rotations import quat_yaw
from dataset_import.importers import ImportFormatError, import_recording

DEG = np.pi / 180


def test_reference_layout_round_trip(tmp_path):
    rec = synthetic_recording(seconds=2)
    write_recording(tmp_path / "seq", rec)
    back = read_recording(tmp_path / "seq")
    for field in ("t_s", "gyro_radps", "acc_mps2", "mag_uT", "quat_wxyz"):
        np.testing.assert_array_equal(getattr(back, field), getattr(rec, field))
    np.testing.assert_array_equal(back.groundtruth.pos_m, rec.groundtruth.pos_m)
    assert back.info == rec.info
    with pytest.raises(FileExistsError):
        write_recording(tmp_path / "seq", rec)


def test_six_axis_recording_round_trips_with_nan_magnetometer(tmp_path):
    rec = synthetic_recording(seconds=1, magnetometer=False)
    write_recording(tmp_path / "seq", rec)
    back = read_recording(tmp_path / "seq")
    assert not back.has_magnetometer and np.isnan(back.mag_uT).all()


def test_reference_layout_errors_name_the_problem(tmp_path):
    with pytest.raises(RecordingError, match="rawdata.npy is missing"):
        read_recording(tmp_path)
    np.save(tmp_path / "rawdata.npy", np.zeros((10, 13)))
    with pytest.raises(RecordingError, match=r"expected shape \(N, 14\)"):
        read_recording(tmp_path)
    raw = np.zeros((10, 14))
    raw[:, 0] = np.arange(10)
    raw[4, 2] = np.inf
    np.save(tmp_path / "rawdata.npy", raw)
    with pytest.raises(RecordingError, match="row 4, column 2"):
        read_recording(tmp_path)
    raw[4, 2] = 0
    raw[3, 0] = 9
    np.save(tmp_path / "rawdata.npy", raw)
    with pytest.raises(RecordingError, match="must increase"):
        read_recording(tmp_path)


def write_generic(src, rec, rate_div=1, gt_div=4, units="si", mag=True, quat=True, fmt="csv"):
    """The synthetic recording in the generic layout, in the given units."""
    src.mkdir(parents=True, exist_ok=True)
    idx = slice(None, None, rate_div)
    if units == "si":
        cols = {"t_s": rec.t_s[idx]}
        cols |= {f"gyro_{a}_radps": rec.gyro_radps[idx, i] for i, a in enumerate("xyz")}
        cols |= {f"acc_{a}_mps2": rec.acc_mps2[idx, i] for i, a in enumerate("xyz")}
        if mag:
            cols |= {f"mag_{a}_uT": rec.mag_uT[idx, i] for i, a in enumerate("xyz")}
    else:
        cols = {"t_ms": rec.t_s[idx] * 1000}
        cols |= {f"gyro_{a}_dps": rec.gyro_radps[idx, i] / DEG for i, a in enumerate("xyz")}
        cols |= {f"acc_{a}_g": rec.acc_mps2[idx, i] / 9.80665 for i, a in enumerate("xyz")}
        if mag:
            cols |= {f"mag_{a}_gauss": rec.mag_uT[idx, i] / 100 for i, a in enumerate("xyz")}
    if quat:
        cols |= {f"quat_{a}": rec.quat_wxyz[idx, i] for i, a in enumerate("wxyz")}
    gidx = slice(None, None, gt_div)
    gt = {"t_s": rec.t_s[gidx]} | {f"pos_{a}_m": rec.groundtruth.pos_m[gidx, i] for i, a in enumerate("xyz")}
    gt |= {f"quat_{a}": rec.groundtruth.quat_wxyz[gidx, i] for i, a in enumerate("wxyz")}
    for stem, table in (("imu", cols), ("groundtruth", gt)):
        names = list(table)
        data = np.column_stack([table[n] for n in names])
        if fmt == "csv":
            np.savetxt(src / f"{stem}.csv", data, delimiter=",", header=",".join(names), comments="", fmt="%.12g")
        else:
            np.save(src / f"{stem}.npy", data)
    if fmt == "npy":
        (src / "columns.json").write_text(json.dumps({"imu": list(cols), "groundtruth": list(gt)}))


@pytest.mark.parametrize("units,fmt", [("si", "csv"), ("other", "csv"), ("si", "npy")])
def test_generic_import_converts_units_and_interpolates_ground_truth(tmp_path, units, fmt):
    rec = synthetic_recording(seconds=4)
    write_generic(tmp_path / "src", rec, units=units, fmt=fmt)
    out = import_recording("generic", tmp_path / "src")
    n = len(out)
    np.testing.assert_allclose(out.t_s, rec.t_s[:n], atol=1e-9)
    np.testing.assert_allclose(out.gyro_radps, rec.gyro_radps[:n], atol=1e-9)
    np.testing.assert_allclose(out.acc_mps2, rec.acc_mps2[:n], atol=1e-9)
    np.testing.assert_allclose(out.mag_uT, rec.mag_uT[:n], atol=1e-8)
    # ground truth at a quarter of the rate, interpolated back
    np.testing.assert_allclose(out.groundtruth.pos_m, rec.groundtruth.pos_m[:n] - rec.groundtruth.pos_m[0], atol=2e-3)


def test_generic_import_of_a_faster_six_axis_imu_without_orientation(tmp_path, caplog):
    fast = synthetic_recording(seconds=6, rate_hz=400, magnetometer=False)
    write_generic(tmp_path / "src", fast, mag=False, quat=False)
    with caplog.at_level(logging.INFO, logger="dataset_import.importers"):
        out = import_recording("generic", tmp_path / "src", rate_hz=200)
    assert out.rate_hz == 200 and not out.has_magnetometer
    np.testing.assert_allclose(np.diff(out.t_s), 1 / 200, atol=1e-9)
    assert out.info["orientation"].startswith("computed: sim.attitude")
    # the synthetic robot turns all the time: nothing tells its vertical gyro bias, and the import says so
    assert any(r.levelname == "WARNING" and "never still" in r.getMessage() for r in caplog.records)
    # the filter's yaw follows the 0.3 rad/s turn of the synthetic robot
    yaw = np.unwrap(quat_yaw(out.quat_wxyz))
    assert yaw[-1] - yaw[0] == pytest.approx(0.3 * (out.t_s[-1] - out.t_s[0]), rel=0.05)


def test_generic_import_errors_name_the_column_or_value(tmp_path):
    rec = synthetic_recording(seconds=1)
    src = tmp_path / "src"
    write_generic(src, rec)
    text = (src / "imu.csv").read_text().splitlines()
    (src / "imu.csv").write_text("\n".join([text[0].replace("acc_y_mps2", "accel_y")] + text[1:]))
    with pytest.raises(ImportFormatError, match="has acc_x_mps2 but no acc_y_mps2"):
        import_recording("generic", src)
    bad = text[:5] + [text[5].replace(text[5].split(",")[2], "abc", 1)] + text[6:]
    (src / "imu.csv").write_text("\n".join(bad))
    with pytest.raises(ImportFormatError, match="row 6, column 'gyro_y_radps': 'abc' is not a number"):
        import_recording("generic", src)
    (src / "imu.csv").write_text("\n".join([text[0].replace("t_s", "time")] + text[1:]))
    with pytest.raises(ImportFormatError, match="no time column"):
        import_recording("generic", src)
    swapped = text[:3] + [text[4], text[3]] + text[5:]
    (src / "imu.csv").write_text("\n".join(swapped))
    with pytest.raises(ImportFormatError, match="time does not increase"):
        import_recording("generic", src)
    with pytest.raises(ImportFormatError, match="no imu.csv"):
        import_recording("generic", tmp_path)


def test_ronin_import(tmp_path):
    rec = synthetic_recording(seconds=3)
    yaw_offset = 0.7  # Tango's world frame is turned against the phone's game_rv frame
    turn = np.array([np.cos(yaw_offset / 2), 0, 0, np.sin(yaw_offset / 2)])
    from firmware_io.rotations import quat_multiply, quat_rotate

    with h5py.File(tmp_path / "data.hdf5", "w") as f:
        f["synced/time"] = rec.t_s
        f["synced/gyro"] = rec.gyro_radps
        f["synced/acce"] = rec.acc_mps2
        f["synced/magnet"] = rec.mag_uT
        f["synced/game_rv"] = rec.quat_wxyz
        f["pose/tango_pos"] = quat_rotate(turn, rec.groundtruth.pos_m) + [3.0, -2.0, 1.0]
        f["pose/tango_ori"] = quat_multiply(np.broadcast_to(turn, rec.quat_wxyz.shape), rec.groundtruth.quat_wxyz)
    out = import_recording("ronin", tmp_path)
    assert out.info["groundtruth_heading"] == {"method": "orientation", "offset_deg": pytest.approx(np.rad2deg(yaw_offset))}
    np.testing.assert_allclose(out.groundtruth.pos_m, rec.groundtruth.pos_m - rec.groundtruth.pos_m[0], atol=1e-9)
    np.testing.assert_allclose(out.gyro_radps, rec.gyro_radps, atol=1e-12)


def test_neurit_hdf5_import(tmp_path):
    rec = synthetic_recording(seconds=2)
    with h5py.File(tmp_path / "raw.hdf5", "w") as f:
        f["synced/time"] = rec.t_s
        f["synced/gyro"] = rec.gyro_radps
        f["synced/acce"] = rec.acc_mps2
        f["synced/magnet"] = rec.mag_uT
        f["synced/rv"] = rec.quat_wxyz
        f["pose/time"] = rec.t_s[::20]  # FAST-LIO at 10 Hz
        f["pose/fastlio_pos"] = rec.groundtruth.pos_m[::20]
        f["pose/fastlio_ori"] = rec.groundtruth.quat_wxyz[::20]
    out = import_recording("neurit", tmp_path / "raw.hdf5")
    assert out.t_s[-1] == pytest.approx(rec.t_s[::20][-1])  # cropped to what the ground truth covers
    np.testing.assert_allclose(out.groundtruth.pos_m, rec.groundtruth.pos_m[: len(out)] - rec.groundtruth.pos_m[0], atol=5e-3)
    with h5py.File(tmp_path / "broken.hdf5", "w") as f:
        f["synced/time"] = rec.t_s
    with pytest.raises(ImportFormatError, match="no dataset 'synced/gyro'"):
        import_recording("neurit", tmp_path / "broken.hdf5")


def test_ridi_import(tmp_path):
    rec = synthetic_recording(seconds=2)
    names = ["time"] + [f"{g}_{a}" for g, axes in (("gyro", "xyz"), ("acce", "xyz"), ("linacce", "xyz"), ("grav", "xyz"),
                                                     ("magnet", "xyz"), ("pos", "xyz"), ("ori", "wxyz"), ("rv", "wxyz")) for a in axes]
    n = len(rec)
    data = np.column_stack([rec.t_s * 1e9, rec.gyro_radps, rec.acc_mps2, np.zeros((n, 3)), np.zeros((n, 3)), rec.mag_uT,
                            rec.groundtruth.pos_m, rec.groundtruth.quat_wxyz, rec.quat_wxyz])
    (tmp_path / "processed").mkdir()
    np.savetxt(tmp_path / "processed" / "data.csv", data, delimiter=",", header=",".join(names), comments="", fmt="%.15g")
    out = import_recording("ridi", tmp_path)
    np.testing.assert_allclose(out.acc_mps2, rec.acc_mps2, atol=1e-9)
    np.testing.assert_allclose(out.groundtruth.pos_m, rec.groundtruth.pos_m - rec.groundtruth.pos_m[0], atol=1e-9)


def write_morpinet(root, rec, trajectory: str = "h", unit: int = 1):
    """The recording as a MoRPINet unit: 120 Hz, z down, gyro in deg/s, RTK NED every 12th sample."""
    imu_dir, rtk_dir = root / "syncdata" / "imu", root / "syncdata" / "rtk"
    imu_dir.mkdir(parents=True, exist_ok=True)
    rtk_dir.mkdir(parents=True, exist_ok=True)
    z_down = np.array([1.0, -1.0, -1.0])
    np.save(imu_dir / f"IMU_{trajectory}_{unit}.npy", np.column_stack([rec.acc_mps2 * z_down, np.rad2deg(rec.gyro_radps) * z_down]))
    east, north, up = rec.groundtruth.pos_m[::12].T
    np.save(rtk_dir / f"ned_{trajectory}.npy", np.column_stack([north, east, -up]))
    return imu_dir / f"IMU_{trajectory}_{unit}.npy"


def test_morpinet_import_turns_the_frame_up_and_reads_its_rtk_as_ned(tmp_path):
    rec = synthetic_recording(seconds=20, rate_hz=120.0)  # a left turn of 0.3 rad/s at 0.5 m/s
    out = import_recording("morpinet", write_morpinet(tmp_path, rec))
    assert out.rate_hz == 200.0 and not out.has_magnetometer and out.info["orientation"].startswith("computed: sim.attitude")
    assert np.median(out.acc_mps2[:, 2]) == pytest.approx(9.80665, abs=1e-3)  # z up: gravity reads +g
    assert np.median(out.gyro_radps[:, 2]) == pytest.approx(0.3, abs=1e-3)  # a left turn turns about +z
    assert out.info["groundtruth_frame"] == "ned" and out.info["groundtruth_heading"]["residual_deg"] < 2.0
    step = np.linalg.norm(np.diff(out.groundtruth.pos_m[:, :2], axis=0), axis=1).sum()
    assert step == pytest.approx(0.5 * (out.t_s[-1] - out.t_s[0]), rel=0.02)  # the circle, not a mirror or a scale of it
    turned = np.unwrap(np.arctan2(*np.gradient(out.groundtruth.pos_m[:, :2], axis=0).T[::-1]))
    assert turned[-100] > turned[100]  # counter-clockwise from above, as the gyro says


def test_positions_only_ground_truth_scores_the_heading_against_the_course(tmp_path):
    """RTK gives no orientation: the imported ground truth's ori is a placeholder, so the
    heading error is the recording's yaw against the direction of motion (the robot drives
    forwards on its circle), not against one constant quaternion."""
    from edge.offline.evaluation import evaluate_trajectory, groundtruth_trajectory
    from edge.tracking.trajectory import Trajectory
    from firmware_io.rotations import quat_yaw

    out = import_recording("morpinet", write_morpinet(tmp_path, synthetic_recording(seconds=20, rate_hz=120.0)))
    assert not out.groundtruth_orientation_measured
    truth = groundtruth_trajectory(out)
    estimate = Trajectory(out.t_s, truth.pos_m, truth.vel_mps, quat_yaw(out.quat_wxyz))
    metrics = evaluate_trajectory(estimate, out).metrics
    assert metrics["heading_rmse_deg"] < 3.0 and metrics["ate_m"] < 1e-6


def test_morpinet_import_refuses_unit_5_and_files_not_its_own(tmp_path):
    rec = synthetic_recording(seconds=2, rate_hz=120.0)
    with pytest.raises(ImportFormatError, match="unit 5 is held out"):
        import_recording("morpinet", write_morpinet(tmp_path, rec, unit=5))
    renamed = write_morpinet(tmp_path, rec, trajectory="k").rename(tmp_path / "syncdata" / "imu" / "imu_k.npy")
    with pytest.raises(ImportFormatError, match=r"named IMU_<trajectory>_<unit>\.npy"):
        import_recording("morpinet", renamed)
    imu = write_morpinet(tmp_path, rec, trajectory="m")
    (tmp_path / "syncdata" / "rtk" / "ned_m.npy").unlink()
    with pytest.raises(ImportFormatError, match="RTK positions .* are missing"):
        import_recording("morpinet", imu)


@pytest.mark.e2e
def test_neurit_import_cli(tmp_path):
    rec = synthetic_recording(seconds=1)
    write_generic(tmp_path / "src", rec)
    cmd = [sys.executable, "-m", "dataset_import.importers", "--format", "generic", str(tmp_path / "src"), "--out", str(tmp_path / "out")]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert read_recording(tmp_path / "out").groundtruth is not None
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
    missing = subprocess.run(cmd[:5] + [str(tmp_path / "nope"), "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "no such file or directory" in missing.stderr
