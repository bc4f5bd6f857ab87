"""MCAP recordings (ROS 2 messages), read back with the mcap library's reader and mcap_ros2's
decoder, not with the rosbags serialiser that wrote them."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import MCAP_START_NS
from edge.inference.bundle import load_bundle
from edge.service.config import Ros2Config
from edge.offline.evaluation import track_windows
from edge.inference.runtime import VelocityModel
from firmware_io.recording import list_sequences, read_recording, wire_samples

pytest.importorskip("mcap_ros2")


def read_mcap(path: Path) -> dict[str, list]:
    """Topic -> [(log_time_ns, decoded message)], and the file's profile under ``profile``."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out["profile"] = reader.get_header().profile
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.setdefault(channel.topic, []).append((message.log_time, schema.name, decoded))
    return out


@pytest.mark.e2e
def test_replay_writes_an_mcap_that_ros2_tools_read(tiny_bundle, replay_mcap, tmp_path):
    sequence, mcap = replay_mcap
    recorded = read_mcap(mcap)
    assert recorded.pop("profile") == "ros2"
    assert set(recorded) == {"/imu/data", "/odom", "/tf", "/tf_static", "/diagnostics"}
    samples = wire_samples(read_recording(sequence))
    windows = track_windows(VelocityModel(load_bundle(tiny_bundle)), samples)
    assert len(recorded["/imu/data"]) == len(samples)
    assert len(recorded["/diagnostics"]) == len(windows)
    # odometry and tf at the live daemon's 50 Hz, every fourth sample's time, stamped on the wall clock with the
    # first sample at --mcap-start (the recording's device clock starts near 0, not in 1970)
    assert len(recorded["/odom"]) == len(recorded["/tf"]) == pytest.approx(len(samples) / 4, abs=2)
    assert {m[1] for m in recorded["/odom"]} == {"nav_msgs/msg/Odometry"}
    assert recorded["/imu/data"][0][0] == MCAP_START_NS
    odom_s = (np.array([m[0] for m in recorded["/odom"]]) - MCAP_START_NS + round(float(samples["t_s"][0]) * 1e9)) / 1e9
    np.testing.assert_allclose(np.diff(odom_s), 0.02, atol=1e-6)
    assert np.isin(np.round(odom_s, 6), np.round(samples["t_s"], 6)).all()
    for log_time, _, odom in recorded["/odom"]:
        assert odom.header.stamp.sec * 10**9 + odom.header.stamp.nanosec == log_time
        assert odom.pose.covariance[0] > 0
    # near each window's end the odometry is about where the window put the robot (the correction fades in)
    nearest = [recorded["/odom"][int(np.argmin(np.abs(odom_s - w.t_s[-1])))][2] for w in windows]
    gaps = [np.hypot(o.pose.pose.position.x - w.pos_m[-1][0], o.pose.pose.position.y - w.pos_m[-1][1]) for o, w in zip(nearest, windows)]
    assert np.median(gaps) < 0.2
    for kind in ("/imu/data", "/odom", "/tf"):
        times = [m[0] for m in recorded[kind]]
        assert times == sorted(times)
    imu = recorded["/imu/data"][100][2]
    np.testing.assert_allclose([imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z],
                               samples["gyro_radps"][100], rtol=1e-6)
    status = recorded["/diagnostics"][-1][2].status[0]
    assert status.name == "neurit_edge" and {v.key for v in status.values} >= {"windows", "model_ms"}
    again = subprocess.run([sys.executable, "-m", "edge.cli", "replay", "--bundle", str(tiny_bundle), "--recording", str(sequence),
                            "--out", str(tmp_path / "out2"), "--mcap", str(mcap)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "never written over" in again.stderr


def test_the_schemas_carry_jazzys_default_values(replay_mcap):
    from mcap.reader import make_reader

    _, mcap = replay_mcap
    with open(mcap, "rb") as f:
        schemas = {s.name: s.data.decode() for s in make_reader(f).get_summary().schemas.values()}
    for name in ("nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/Imu"):
        quaternion = schemas[name].split("MSG: geometry_msgs/Quaternion\n", 1)[1].split("\n=", 1)[0]
        assert quaternion.strip().split("\n") == ["float64 x 0", "float64 y 0", "float64 z 0", "float64 w 1"], name
    assert "float64 x 0" not in schemas["nav_msgs/msg/Odometry"].split("MSG: geometry_msgs/Point\n", 1)[1].split("\n=", 1)[0]


def test_channels_say_what_qos_their_publishers_offered(replay_mcap):
    """rosbag2 writes each channel's offered_qos_profiles, and ros2 bag play reads them: Jazzy's
    form (metadata version 9, policies by name), the depth each live publisher offers."""
    import yaml
    from mcap.reader import make_reader

    _, mcap = replay_mcap
    with open(mcap, "rb") as f:
        channels = {c.topic: c.metadata for c in make_reader(f).get_summary().channels.values()}
    depth = {"/odom": 10, "/tf": 100, "/tf_static": 1, "/imu/data": 10, "/diagnostics": 10}
    infinite = {"sec": 9223372036, "nsec": 854775807}
    assert set(channels) == set(depth)
    for topic, metadata in channels.items():
        (profile,) = yaml.safe_load(metadata["offered_qos_profiles"])
        durability = "transient_local" if topic == "/tf_static" else "volatile"
        assert profile == {"history": "keep_last", "depth": depth[topic], "reliability": "reliable", "durability": durability,
                           "deadline": infinite, "lifespan": infinite, "liveliness": "automatic",
                           "liveliness_lease_duration": infinite, "avoid_ros_namespace_conventions": False}, topic


def test_segments_rotate_by_size_each_readable_and_the_oldest_go(tiny_bundle, tiny_dataset, tmp_path):
    from edge.transport.mcap_record import McapRecorder

    sequence = list_sequences(tiny_dataset, "test-seen")[0]
    samples = wire_samples(read_recording(sequence))
    bundle = load_bundle(tiny_bundle)
    path = tmp_path / "run.mcap"
    path.write_bytes(b"an earlier run")  # never written over
    recorder = McapRecorder(path, Ros2Config(), bundle.covariance, True, max_bytes=100_000, keep=3)
    stamps = np.arange(len(samples), dtype=np.int64) * 5_000_000
    for start in range(0, len(samples), 100):
        recorder.imu(samples[start : start + 100], stamps[start : start + 100])
    recorder.close()
    assert path.read_bytes() == b"an earlier run"
    assert len(recorder.files) == 3 and all(f.exists() for f in recorder.files)
    assert not (tmp_path / "run_1.mcap").exists()  # the oldest segment was removed (keep = 3)
    counts = []
    for f in recorder.files:
        assert f.stat().st_size <= 100_000 + 16 * 1024  # the limit, and room for the summary
        recorded = read_mcap(f)
        counts.append(len(recorded["/imu/data"]))
        # each segment plays alone: the mount on /tf_static comes first, once
        ((static_time, _, static),) = recorded["/tf_static"]
        assert static_time == recorded["/imu/data"][0][0] and static.transforms[0].child_frame_id == "imu_link"
    assert sum(counts) < len(samples) and counts[-1] > 0
    last = read_mcap(recorder.files[-1])["/imu/data"]
    assert last[-1][0] == stamps[-1]  # the newest sample is in the newest segment


@pytest.mark.parametrize("window_odometry", [True, False])
def test_with_high_rate_odometry_the_poses_between_windows_are_the_odometry(tiny_bundle, tiny_dataset, tmp_path,
                                                                         window_odometry):
    """As a sink, the recorder writes each window's last pose as odometry only without
    high-rate odometry; the poses between windows always."""
    from edge.tracking.highrate import HighRateOdometry, highrate_track
    from edge.transport.mcap_record import McapRecorder

    samples = wire_samples(read_recording(list_sequences(tiny_dataset, "test-seen")[0]))
    model = VelocityModel(load_bundle(tiny_bundle))
    windows = track_windows(model, samples)[:4]
    poses = highrate_track(HighRateOdometry(50.0, 200.0), samples, windows)
    path = tmp_path / "run.mcap"
    recorder = McapRecorder(path, Ros2Config(), model.bundle.covariance, True, max_bytes=1 << 24, keep=3,
                            window_odometry=window_odometry)
    for window in windows:
        recorder.window(window, int(window.t_s[-1] * 1e9))
    for pose in poses[:10]:
        recorder.odometry(pose, int(pose.t_s * 1e9))
    recorder.close()
    odometry = read_mcap(path)["/odom"]
    assert len(odometry) == (len(windows) if window_odometry else 0) + 10
    by_stamp = {log_time: odom.pose.pose.position.x for log_time, _, odom in odometry}
    assert by_stamp[int(poses[9].t_s * 1e9)] == pytest.approx(poses[9].state.x_m, abs=1e-9)


def test_a_replays_stamps_are_wall_clock_the_recordings_own_where_it_has_one(tiny_bundle, tmp_path):
    """Device times near 0 are moved to --mcap-start; times already past 2001 (a recording
    imported from a ROS bag, timed by the epoch) are kept; a start without a zone, or no
    time at all, is a one-line error."""
    from edge.offline.replay import wall_offset_ns

    assert wall_offset_ns(12.5, MCAP_START_NS) == MCAP_START_NS - 12_500_000_000
    assert wall_offset_ns(1_766_000_000.25, MCAP_START_NS) == 0
    for start, message in (("2026-12-21T09:00:00", "give the time zone"), ("yesterday", "not an ISO 8601 time")):
        done = subprocess.run([sys.executable, "-m", "edge.cli", "replay", "--bundle", str(tiny_bundle), "--recording", "x",
                               "--out", str(tmp_path / "out"), "--mcap", str(tmp_path / "r.mcap"), "--mcap-start", start],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr
