"""ROS 2 over Zenoh: what the daemon publishes, decoded in another process by an independent
CDR reader, against rmw_zenoh's specification (ros2/rmw_zenoh docs/design.md)."""
from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port, wait_for, wait_for_route
from edge.offline.harness import Harness
from edge.service.config import ConfigError, parse_config
from firmware_io.recording import list_sequences

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

# RIHS01 type hashes of ROS 2 Jazzy (rosbags' Jazzy store; String's is the design document's example)
HASHES = {
    "nav_msgs::msg::dds_::Odometry_": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "tf2_msgs::msg::dds_::TFMessage_": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "sensor_msgs::msg::dds_::Imu_": "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
}
DOMAIN = 7


def test_type_hashes_are_jazzys():
    from edge.transport.ros2 import type_hash

    assert type_hash("std_msgs/msg/String") == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    for dds, expected in HASHES.items():
        package, kind, _, name = dds.split("::")
        assert type_hash(f"{package}/{kind}/{name[:-1]}") == expected


def qos_from_key(qos: str) -> dict:
    """rmw_zenoh's keyexpr_to_qos: six ':'-separated policies, the timed ones ','-separated."""
    parts = qos.split(":")
    assert len(parts) == 6
    history, depth = parts[2].split(",")
    assert len(parts[3].split(",")) == 2 and len(parts[4].split(",")) == 2 and len(parts[5].split(",")) == 3
    return {"reliability": parts[0], "durability": parts[1], "history": history, "depth": depth}


@pytest.mark.e2e
def test_the_daemon_is_a_ros2_node_publishing_odometry_tf_and_imu(tiny_bundle, tiny_dataset, tmp_path):
    harness = Harness(tmp_path, robot_id="r1")
    endpoint = harness.endpoint
    harness.write_config(tiny_bundle, ros2={"enabled": True, "domain_id": DOMAIN, "namespace": "/robot1", "imu": True},
                         records={"mcap": str(tmp_path / "run.mcap")}, imu_mount={"yaw_deg": 90.0, "x_m": 0.12, "z_m": 0.05},
                         odometry={"initial_position_std_m": 0.3})
    recording = list_sequences(tiny_dataset, "test-unseen")[0]
    with harness:
        harness.start_emulator(recording, "--speed", "2", timeout_s=60)
        listener = subprocess.Popen([sys.executable, str(Path(__file__).with_name("ros2_listener.py")), endpoint, str(DOMAIN), "250"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        daemon = harness.start_daemon()
        try:
            out, err = listener.communicate(timeout=180)
            assert listener.returncode == 0, err
            daemon.send_signal(signal.SIGTERM)
            assert daemon.wait(20) == 0
        finally:
            if listener.poll() is None:
                listener.kill()
                listener.wait()
    seen = json.loads(out)
    messages, tokens, own, late = seen["messages"], seen["tokens"], seen["poses"], seen["late"]
    poses = [m for m in own if m["schema"].startswith("neurit.pose/")]
    odom_json: dict[tuple, list[dict]] = {}
    for m in own:
        if m["schema"] == "neurit.odom/1":
            odom_json.setdefault((m["x"], m["y"]), []).append(m)

    # The graph: one node, four publishers, under the daemon's Zenoh session id.
    zid = poses[0]["source"]
    node = f"@ros2_lv/{DOMAIN}/{zid}/0/0/NN/%/%robot1/neurit_edge"
    assert node in tokens and len(tokens) == 5
    publishers = {}
    for token in tokens:
        if token == node:
            continue
        m = re.fullmatch(rf"@ros2_lv/{DOMAIN}/{zid}/0/(\d+)/MP/%/%robot1/neurit_edge/([^/]+)/([^/]+)/([^/]+)/([^/]+)", token)
        assert m, token
        publishers[m.group(2).replace("%", "/")] = (m.group(3), m.group(4), qos_from_key(m.group(5)))
    assert {t: (dds, h) for t, (dds, h, _) in publishers.items()} == {
        "/robot1/odom": ("nav_msgs::msg::dds_::Odometry_", HASHES["nav_msgs::msg::dds_::Odometry_"]),
        "/tf": ("tf2_msgs::msg::dds_::TFMessage_", HASHES["tf2_msgs::msg::dds_::TFMessage_"]),
        "/robot1/imu/data": ("sensor_msgs::msg::dds_::Imu_", HASHES["sensor_msgs::msg::dds_::Imu_"]),
        "/tf_static": ("tf2_msgs::msg::dds_::TFMessage_", HASHES["tf2_msgs::msg::dds_::TFMessage_"]),
    }
    assert publishers["/robot1/odom"][2] == {"reliability": "1", "durability": "2", "history": "1", "depth": "10"}
    assert publishers["/tf"][2]["depth"] == "100"
    assert publishers["/tf_static"][2] == {"reliability": "1", "durability": "1", "history": "1", "depth": "1"}  # transient local

    # /tf_static: the mount, base_link -> imu_link, published once at start and handed to a subscriber that joins late.
    tf_static_key = f"{DOMAIN}/tf_static/tf2_msgs::msg::dds_::TFMessage_/{HASHES['tf2_msgs::msg::dds_::TFMessage_']}"
    (kept,) = [m for m in late if m["key"] == tf_static_key]
    (mount,) = kept["message"]["transforms"]
    assert mount["header"]["frame_id"] == "base_link" and mount["child_frame_id"] == "imu_link"
    assert mount["transform"]["translation"] == pytest.approx({"x": 0.12, "y": 0.0, "z": 0.05})
    assert mount["transform"]["rotation"] == pytest.approx({"x": 0.0, "y": 0.0, "z": math.sin(math.pi / 4), "w": math.cos(math.pi / 4)})
    assert abs(kept["stamp_ns"] - time.time_ns()) < 300e9 and kept["attachment_bytes"] == 33
    assert [m["key"] for m in messages].count(tf_static_key) <= 1  # once (the listener may have come after it)

    by_key: dict[str, list[dict]] = {}
    for message in messages:
        by_key.setdefault(message["key"], []).append(message)
    odom_key = f"{DOMAIN}/robot1/odom/nav_msgs::msg::dds_::Odometry_/{HASHES['nav_msgs::msg::dds_::Odometry_']}"
    tf_key = f"{DOMAIN}/tf/tf2_msgs::msg::dds_::TFMessage_/{HASHES['tf2_msgs::msg::dds_::TFMessage_']}"
    imu_key = f"{DOMAIN}/robot1/imu/data/sensor_msgs::msg::dds_::Imu_/{HASHES['sensor_msgs::msg::dds_::Imu_']}"
    assert set(by_key) - {tf_static_key} == {odom_key, tf_key, imu_key}
    odometry, tf, imu = by_key[odom_key], by_key[tf_key], by_key[imu_key]
    # Each pose goes out as odometry, then tf: the listener's first and last may catch only one of the two.
    both = {m["stamp_ns"] for m in odometry} & {m["stamp_ns"] for m in tf}
    assert len(both) >= max(len(odometry), len(tf)) - 2
    odometry, tf = ([m for m in stream if m["stamp_ns"] in both] for stream in (odometry, tf))
    # high-rate odometry: a pose every 4th sample of 200 Hz
    assert len(odometry) >= 200 and len(imu) / len(odometry) == pytest.approx(4.0, rel=0.1)

    # Attachments: 8 + 8 + 1 + 16 bytes, sequence numbers counting up by one per publisher, the
    # source time equal to the header's stamp, one GID per publisher.
    for stream in (odometry, tf, imu):
        assert all(m["attachment_bytes"] == 33 for m in stream)
        seqs = [m["seq"] for m in stream]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert len({m["gid"] for m in stream}) == 1 and len(bytes.fromhex(stream[0]["gid"])) == 16
    assert len({odometry[0]["gid"], tf[0]["gid"], imu[0]["gid"]}) == 3

    variances = []
    for message, transform in zip(odometry, tf):
        odom = message["message"]
        stamp = odom["header"]["stamp"]
        stamp_ns = stamp["sec"] * 1_000_000_000 + stamp["nanosec"]
        assert message["stamp_ns"] == stamp_ns and abs(message["received_ns"] - stamp_ns) < 60e9  # the wall clock (not the device's, of 1970)
        assert odom["header"]["frame_id"] == "odom" and odom["child_frame_id"] == "base_link"
        position, q = odom["pose"]["pose"]["position"], odom["pose"]["pose"]["orientation"]
        assert position["z"] == 0.0 and q["x"] == q["y"] == 0.0
        same = odom_json[(position["x"], position["y"])]  # the same pose on our own key
        if len(same) > 1:
            continue  # standing at the origin before the first window: several poses share a position
        sent = same[0]
        assert math.atan2(2 * q["w"] * q["z"], 1 - 2 * q["z"] ** 2) == pytest.approx(sent["heading"], abs=1e-9)
        linear, angular = odom["twist"]["twist"]["linear"], odom["twist"]["twist"]["angular"]
        assert (linear["x"], linear["y"], linear["z"]) == (sent["forward"], sent["lateral"], 0.0)  # body frame
        assert angular["z"] == sent["yaw_rate"]
        cov = np.array(odom["pose"]["covariance"]).reshape(6, 6)
        assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
        assert cov[0, 0] == cov[1, 1] > 0 and cov[2, 2] == cov[3, 3] == cov[4, 4] == 1e6 and cov[5, 5] > 0
        assert cov[0, 0] >= 0.3**2 and cov[5, 5] >= math.radians(1.0) ** 2  # from the configured start's uncertainty
        variances.append(cov[0, 0])
        twist_cov = np.diag(np.array(odom["twist"]["covariance"]).reshape(6, 6))
        assert twist_cov[0] > 0 and twist_cov[1] > 0 and twist_cov[5] > 0
        (stamped,) = transform["message"]["transforms"]
        assert stamped["header"] == odom["header"] and stamped["child_frame_id"] == "base_link"
        assert stamped["transform"]["translation"] == {"x": position["x"], "y": position["y"], "z": 0.0}
        assert stamped["transform"]["rotation"] == q
    # the high-rate poses meet each window's pose without a jump: within a few cm of it
    by_time = sorted((m for same in odom_json.values() for m in same), key=lambda m: m["t"])
    for pose in poses[2:]:
        nearest = min(by_time, key=lambda m: abs(m["t"] - pose["t"]))
        if abs(nearest["t"] - pose["t"]) < 0.011:
            assert math.hypot(nearest["x"] - pose["x"], nearest["y"] - pose["y"]) < 0.5
    assert variances[-1] > variances[0]  # dead reckoning grows less certain

    # specific force in m/s^2, gravity included: about 9.8 (not 1 as in g, nor 0 without gravity);
    # a few seconds of driving, whichever part of the recording they were, move its mean by tenths
    acc = np.array([[m["message"]["linear_acceleration"][a] for a in "xyz"] for m in imu])
    assert np.median(np.linalg.norm(acc, axis=1)) == pytest.approx(9.8, abs=1.0)
    for message in imu[:: max(1, len(imu) // 50)]:
        sample = message["message"]
        assert sample["header"]["frame_id"] == "imu_link"
        q = sample["orientation"]
        assert math.isclose(math.sqrt(q["w"] ** 2 + q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2), 1.0, abs_tol=1e-5)
        assert sample["orientation_covariance"][0] > 0
        # the device class's white noise at 200 Hz, not zeros ("known exactly"): 0.008 deg/s/rtHz, 100 ug/rtHz
        gyro_var, acc_var = np.diag(np.reshape(sample["angular_velocity_covariance"], (3, 3))), \
            np.diag(np.reshape(sample["linear_acceleration_covariance"], (3, 3)))
        np.testing.assert_allclose(gyro_var, math.radians(0.008) ** 2 * 100, rtol=1e-9)
        np.testing.assert_allclose(acc_var, (100e-6 * 9.80665) ** 2 * 100, rtol=1e-9)
        assert np.count_nonzero(sample["angular_velocity_covariance"]) == np.count_nonzero(sample["linear_acceleration_covariance"]) == 3

    # The same run recorded as MCAP, finished cleanly at SIGTERM: what went out is what was recorded.
    from test_mcap import read_mcap

    recorded = read_mcap(tmp_path / "run.mcap")
    assert set(recorded) - {"profile"} == {"/robot1/odom", "/tf", "/tf_static", "/robot1/imu/data", "/diagnostics"}
    ((first_time, _, static),) = recorded["/tf_static"]
    assert first_time == min(m[0] for topic, stream in recorded.items() if topic != "profile" for m in stream)
    assert static.transforms[0].child_frame_id == "imu_link" and static.transforms[0].transform.translation.x == pytest.approx(0.12)
    published = {m["stamp_ns"]: m["message"]["pose"]["pose"]["position"] for m in odometry}
    matched = 0
    for log_time, _, odom in recorded["/robot1/odom"]:
        if log_time in published:
            assert (odom.pose.pose.position.x, odom.pose.pose.position.y) == (published[log_time]["x"], published[log_time]["y"])
            matched += 1
    assert matched >= len(odometry) - 2
    assert len(recorded["/robot1/odom"]) >= len(odometry) and len(recorded["/diagnostics"]) >= 3
    status = json.loads(next(v.value for v in recorded["/diagnostics"][-1][2].status[0].values if v.key == "mcap.messages"))
    assert status > 0


def test_ros2_configuration_is_checked():
    with pytest.raises(ConfigError, match=r"ros2\.namespace must be empty or absolute"):
        parse_config({"ros2": {"namespace": "robot1"}})
    with pytest.raises(ConfigError, match=r"ros2\.node must be letters"):
        parse_config({"ros2": {"node": "neurit-edge"}})
    with pytest.raises(ConfigError, match=r"ros2\.domain_id must be between 0 and 232"):
        parse_config({"ros2": {"domain_id": 300}})
    from edge.service.config import check_ros2

    with pytest.raises(ConfigError, match="must be distinct"):
        check_ros2(parse_config({"ros2": {"enabled": True, "odom_topic": "/tf"}}).ros2)


def test_without_high_rate_odometry_each_window_goes_out_as_odometry(tiny_bundle, tiny_dataset):
    """``odometry.rate_hz = 0``: the bridge publishes each window's last pose, decoded here by mcap_ros2."""
    import zenoh
    from mcap_ros2._dynamic import generate_dynamic

    from edge.inference.bundle import load_bundle
    from edge.service.config import Ros2Config
    from edge.offline.evaluation import track_windows
    from edge.transport.publish import zenoh_config
    from edge.transport.ros2 import ODOMETRY, Ros2Bridge, message_definition
    from edge.inference.runtime import VelocityModel
    from firmware_io.recording import read_recording, wire_samples

    bundle = load_bundle(tiny_bundle)
    windows = track_windows(VelocityModel(bundle), wire_samples(read_recording(list_sequences(tiny_dataset, "test-seen")[0])))
    decode = generate_dynamic(ODOMETRY, message_definition(ODOMETRY))[ODOMETRY]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    received = []
    with zenoh.open(zenoh_config("peer", [endpoint], [], False)) as daemon_side, \
            zenoh.open(zenoh_config("peer", [], [endpoint], False)) as listener:
        sub = listener.declare_subscriber(f"{DOMAIN}/odom/**", lambda s: received.append(decode(s.payload.to_bytes())))
        bridge = Ros2Bridge(daemon_side, Ros2Config(enabled=True, domain_id=DOMAIN, tf=False), bundle.covariance)
        wait_for_route(daemon_side, listener, f"{DOMAIN}/probe")
        for k, window in enumerate(windows[:3]):
            bridge.window(window, 1_765_000_000_000_000_000 + k)
        wait_for(lambda: len(received) >= 3, 30, "three odometry messages")
        time.sleep(0.2)  # and no more
        bridge.close()
        sub.undeclare()
    assert len(received) == 3
    for odom, window in zip(received, windows):
        assert (odom.pose.pose.position.x, odom.pose.pose.position.y) == pytest.approx(tuple(window.pos_m[-1]), abs=1e-9)
        forward = odom.twist.twist.linear.x
        lateral = odom.twist.twist.linear.y
        assert math.hypot(forward, lateral) == pytest.approx(float(np.linalg.norm(window.vel_mps[-1])), rel=1e-5)
        assert odom.pose.covariance[0] == pytest.approx(float(bundle.covariance.position_variance_m2(window.extent[-1])))
