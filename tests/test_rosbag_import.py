"""``neurit-import --format rosbag2``: bags written by rosbags' rosbag2 writer (SQLite 3 and MCAP
storage), and the daemon's own MCAP, back to recordings."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_io.recording import list_sequences, read_recording

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
EPOCH_S = 1_765_000_000.0  # a bag's stamps are wall-clock times


def stamp(t_s: float):
    ns = int(round((EPOCH_S + t_s) * 1e9))
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id="imu_link")


def vector(v):
    return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def quaternion(q):
    return T["geometry_msgs/msg/Quaternion"](w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3]))


def write_bag(path: Path, recording, storage: StoragePlugin, imu_topics=("/imu/data",), with_orientation=True) -> None:
    with Writer(path, version=9, storage_plugin=storage) as writer:
        imus = [writer.add_connection(topic, "sensor_msgs/msg/Imu", typestore=TS) for topic in imu_topics]
        mag = writer.add_connection("/imu/mag", "sensor_msgs/msg/MagneticField", typestore=TS)
        gt = writer.add_connection("/ground_truth", "geometry_msgs/msg/PoseStamped", typestore=TS)
        writer.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=TS)
        g = recording.groundtruth
        for i, t in enumerate(recording.t_s):
            header = stamp(t)
            log_ns = header.stamp.sec * 10**9 + header.stamp.nanosec + 3_000_000  # received 3 ms later
            cov = np.zeros(9) if with_orientation else np.array([-1.0] + [0.0] * 8)
            imu = T["sensor_msgs/msg/Imu"](header=header, orientation=quaternion(recording.quat_wxyz[i]), orientation_covariance=cov,
                                           angular_velocity=vector(recording.gyro_radps[i]), angular_velocity_covariance=np.zeros(9),
                                           linear_acceleration=vector(recording.acc_mps2[i]), linear_acceleration_covariance=np.zeros(9))
            for connection in imus:
                writer.write(connection, log_ns, TS.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
            if i % 2 == 0:  # a 100 Hz magnetometer, in tesla
                field = T["sensor_msgs/msg/MagneticField"](header=header, magnetic_field=vector(recording.mag_uT[i] * 1e-6),
                                                            magnetic_field_covariance=np.zeros(9))
                writer.write(mag, log_ns, TS.serialize_cdr(field, "sensor_msgs/msg/MagneticField"))
            if i % 4 == 0:  # 50 Hz ground truth
                pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=g.pos_m[i, 0], y=g.pos_m[i, 1], z=g.pos_m[i, 2]),
                                                   orientation=quaternion(g.quat_wxyz[i]))
                message = T["geometry_msgs/msg/PoseStamped"](header=stamp(t), pose=pose)
                writer.write(gt, log_ns, TS.serialize_cdr(message, "geometry_msgs/msg/PoseStamped"))


def neurit_import(src: Path, out: Path, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dataset_import.importers", "--format", "rosbag2", str(src), "--out", str(out), *flags],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def recording(tiny_dataset):
    return read_recording(list_sequences(tiny_dataset, "test-seen")[0])


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
@pytest.mark.slow
def test_a_bag_imports_as_the_recording_it_holds(recording, tmp_path, storage):
    bag = tmp_path / "bag"
    write_bag(bag, recording, storage)
    done = neurit_import(bag, tmp_path / "seq")
    assert done.returncode == 0, done.stderr
    assert "IMU from /imu/data" in done.stderr and "ground truth from /ground_truth" in done.stderr
    imported = read_recording(tmp_path / "seq")
    n = min(len(imported), len(recording)) - 2
    # the header stamps, not the bag's receive times: the same 200 Hz grid
    np.testing.assert_allclose(np.diff(imported.t_s[:n]), 0.005, atol=1e-6)
    np.testing.assert_allclose(imported.gyro_radps[:n], recording.gyro_radps[:n], atol=1e-4)
    np.testing.assert_allclose(imported.acc_mps2[:n], recording.acc_mps2[:n], atol=1e-3)
    np.testing.assert_allclose(imported.mag_uT[10:n:2], recording.mag_uT[10:n:2], atol=1e-3)  # tesla back to uT
    np.testing.assert_allclose(np.abs(np.sum(imported.quat_wxyz[:n] * recording.quat_wxyz[:n], axis=1)), 1.0, atol=1e-5)
    gt, original = imported.groundtruth.pos_m[:n], recording.groundtruth.pos_m[:n]
    moved = np.linalg.norm(gt - gt[0], axis=1)
    np.testing.assert_allclose(moved, np.linalg.norm(original - original[0], axis=1), atol=0.02)


@pytest.mark.slow
def test_topics_are_guessed_only_when_one_fits_and_named_otherwise(recording, tmp_path):
    bag = tmp_path / "two-imus"
    write_bag(bag, recording, StoragePlugin.MCAP, imu_topics=("/imu/data", "/imu/raw"), with_orientation=False)
    done = neurit_import(bag, tmp_path / "a")
    assert done.returncode == 2 and "several IMU topics: /imu/data, /imu/raw; pass --imu-topic TOPIC" in done.stderr
    wrong = neurit_import(bag, tmp_path / "b", "--imu-topic", "/cmd_vel")
    assert wrong.returncode == 2 and "--imu-topic /cmd_vel: its type is geometry_msgs/msg/Twist" in wrong.stderr
    missing = neurit_import(bag, tmp_path / "c", "--imu-topic", "/nope")
    assert missing.returncode == 2 and "--imu-topic /nope: the bag has no such topic" in missing.stderr
    chosen = neurit_import(bag, tmp_path / "d", "--imu-topic", "/imu/raw", "--gt-topic", "none", "--mag-topic", "none")
    assert chosen.returncode == 0, chosen.stderr
    imported = read_recording(tmp_path / "d")
    assert imported.groundtruth is None and not imported.has_magnetometer
    assert np.isfinite(imported.quat_wxyz).all()  # no orientation in the bag (covariance -1): estimated on import
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag")
    bad = neurit_import(junk, tmp_path / "e")
    assert bad.returncode == 2 and "not a readable rosbag2 bag or MCAP file" in bad.stderr


@pytest.mark.e2e
def test_the_daemons_own_mcap_imports_back(replay_mcap, tmp_path):
    sequence, mcap = replay_mcap
    back = neurit_import(mcap, tmp_path / "seq", "--gt-topic", "none")
    assert back.returncode == 0, back.stderr
    original, imported = read_recording(sequence), read_recording(tmp_path / "seq")
    n = min(len(original), len(imported)) - 2
    np.testing.assert_allclose(imported.gyro_radps[:n], original.gyro_radps[:n], atol=1e-3)
    np.testing.assert_allclose(np.abs(np.sum(imported.quat_wxyz[:n] * original.quat_wxyz[:n], axis=1)), 1.0, atol=1e-4)
