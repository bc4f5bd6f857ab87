"""``watch --foxglove``: a real WebSocket client speaking the Foxglove protocol receives the
advertised channels and messages it decodes with protobuf from the advertised schemas."""
from __future__ import annotations

import base64
import json
import struct
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from conftest import Claimant, free_port, wait_matched
from edge.transport.publish import (ODOM_SCHEMA, POSE_SCHEMA, STATUS_SCHEMA, TRACK_SCHEMA, Status, encode, status_message,
                                    zenoh_config)

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

pytestmark = pytest.mark.e2e



def decoder(channel: dict):
    """A protobuf message class from the channel's advertised FileDescriptorSet."""
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def publish_robot(session: zenoh.Session, rounds: int) -> None:
    """``rounds`` windows of a robot claiming its id as a daemon does, 0.2 s apart: a track, a pose, ten
    odometry poses and a status each."""
    claimant = Claimant(session, "r1", "aaaa")
    pubs = {leaf: session.declare_publisher(f"neurit/r1/{leaf}") for leaf in ("pose", "track", "odom", "status")}
    for publisher in pubs.values():
        wait_matched(publisher)
    for seq in range(rounds):
        t = 10.0 + 0.2 * seq  # the device clock runs at the wall clock's pace, as a real one does
        pubs["track"].put(encode({"schema": TRACK_SCHEMA, "robot": "r1", "source": "aaaa", "seq": seq, "t": [t - 0.1 * i for i in range(20, 0, -1)],
                                  "x": [0.1 * seq] * 20, "y": [2.0] * 20, "heading": [0.5] * 20, "flags": []}))
        pubs["pose"].put(encode({"schema": POSE_SCHEMA, "robot": "r1", "source": "aaaa", "seq": seq, "t": t, "x": 0.1 * seq, "y": 2.0, "heading": 0.5,
                                 "course": 0.5, "speed": 0.4, "flags": []}))
        for k in range(10):
            pubs["odom"].put(encode({"schema": ODOM_SCHEMA, "robot": "r1", "source": "aaaa", "t": t + 0.02 * k, "x": 0.1 * seq + 0.002 * k, "y": 2.0,
                                     "heading": 0.5, "forward": 0.4, "lateral": 0.01, "yaw_rate": 0.2, "correction": 0.0}))
        pubs["status"].put(encode(status_message("r1", Status(
            uptime_s=float(seq), mode="cpu", providers=["CPUExecutionProvider"], bundle="b", sample_rate_hz=200.0, windows=seq,
            serial={}, decoder={}, pipeline={}, cpu_ms_per_window={}, latency_ms={}, odometry={}, power={"source": "unavailable"},
            memory={}, records={}, open_files={}), "aaaa")))
        time.sleep(0.2)
    claimant.close()


# What clients old and new offer: Foxglove apps before the SDK know the protocol's old name only.
OFFERS = {"old": ["foxglove.websocket.v1"], "new": ["foxglove.sdk.v1"], "both": ["foxglove.sdk.v1", "foxglove.websocket.v1"]}


@pytest.mark.parametrize("offer", ["old", "both"])
def test_foxglove_clients_see_the_robot(tmp_path, offer):
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    watcher = subprocess.Popen([sys.executable, "-m", "edge.cli", "watch", "--listen", endpoint, "--no-multicast", "--robot", "r1",
                                "--foxglove", "--port", str(port)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    channels, received = {}, {}
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                client = websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=OFFERS[offer], open_timeout=2)
                break
            except OSError:
                assert time.monotonic() < deadline, "the Foxglove server never came up"
                time.sleep(0.2)
        assert client.subprotocol == OFFERS[offer][0]
        with client, zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
            publisher = threading.Thread(target=publish_robot, args=(session, 15))
            publisher.start()
            subscribed = {}
            quiet_since, deadline = None, time.monotonic() + 120
            while time.monotonic() < deadline and (quiet_since is None or time.monotonic() - quiet_since < 1.0):
                try:
                    frame = client.recv(timeout=0.2)
                except TimeoutError:
                    if not publisher.is_alive() and quiet_since is None:
                        quiet_since = time.monotonic()  # then what the last round sent, until a second without frames
                    continue
                quiet_since = None
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        new = [c for c in op["channels"] if c["id"] not in channels]
                        channels.update({c["id"]: c for c in new})
                        subs = [{"id": 100 + c["id"], "channelId": c["id"]} for c in new]
                        subscribed.update({s["id"]: s["channelId"] for s in subs})
                        client.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    continue
                assert frame[0] == 0x01  # message data
                subscription, log_time = struct.unpack_from("<IQ", frame, 1)
                received.setdefault(channels[subscribed[subscription]]["topic"], []).append((log_time, frame[13:]))
            publisher.join()
    finally:
        watcher.terminate()
        watcher.communicate(timeout=20)
    by_topic = {c["topic"]: c for c in channels.values()}
    assert set(by_topic) == {"/neurit/r1/pose", "/neurit/r1/odom", "/neurit/r1/trajectory", "/neurit/r1/status", "/tf"}
    assert by_topic["/neurit/r1/pose"]["schemaName"] == "foxglove.PoseInFrame"
    assert by_topic["/neurit/r1/odom"]["schemaName"] == "foxglove.Odometry"
    assert set(received) == set(by_topic)

    pose = decoder(by_topic["/neurit/r1/pose"]).FromString(received["/neurit/r1/pose"][-1][1])
    # one robot watched: the ROS 2 bridge's frame names
    assert pose.frame_id == "odom" and pose.pose.position.y == pytest.approx(2.0)
    assert pose.pose.orientation.z == pytest.approx(0.247404, abs=1e-6)  # sin(0.25): yaw 0.5 rad
    odom = decoder(by_topic["/neurit/r1/odom"]).FromString(received["/neurit/r1/odom"][-1][1])
    assert odom.body_frame_id == "base_link" and odom.linear_velocity.x == pytest.approx(0.4) and odom.angular_velocity.z == pytest.approx(0.2)
    assert len(received["/neurit/r1/odom"]) >= 5 * len(received["/neurit/r1/pose"])
    trajectories = [decoder(by_topic["/neurit/r1/trajectory"]).FromString(p) for _, p in received["/neurit/r1/trajectory"]]
    assert len(trajectories[-1].poses) > len(trajectories[0].poses)  # the trajectory so far grows
    tf = decoder(by_topic["/tf"]).FromString(received["/tf"][-1][1])
    assert tf.transforms[0].parent_frame_id == "odom" and tf.transforms[0].child_frame_id == "base_link"
    # one clock: every stream's log times are wall-clock, within a minute of now (the device clock says 10-13 s)
    now_ns = time.time_ns()
    for topic in ("/neurit/r1/pose", "/neurit/r1/odom", "/tf", "/neurit/r1/trajectory", "/neurit/r1/status"):
        assert all(abs(log_time - now_ns) < 60e9 for log_time, _ in received[topic]), topic
    assert abs(pose.timestamp.seconds * 10**9 + pose.timestamp.nanos - received["/neurit/r1/pose"][-1][0]) < 1e6
    odom_times = [t for t, _ in received["/neurit/r1/odom"]]
    assert odom_times == sorted(odom_times)
    status = json.loads(received["/neurit/r1/status"][-1][1])
    assert status["schema"] == STATUS_SCHEMA and status["robot"] == "r1"
    assert watcher.returncode == 0


def test_frames_are_the_ros_bridges_for_one_robot_and_prefixed_for_all():
    from edge.transport.foxglove_view import FoxgloveView

    for one_robot, expected in ((True, ("odom", "base_link")), (False, ("r7/odom", "r7/base_link"))):
        view = FoxgloveView("127.0.0.1", 0, one_robot=one_robot)
        try:
            assert view.frames("r7") == expected
        finally:
            view.close()


def test_every_name_of_the_protocol_connects_and_an_unknown_one_is_refused():
    """Old clients (foxglove.websocket.v1 only), new ones (foxglove.sdk.v1) and those offering
    both get the server's first message; a client offering neither is refused at the handshake,
    as the SDK's own server refuses one."""
    from websockets.exceptions import InvalidHandshake

    from edge.transport.foxglove_view import FoxgloveView

    view = FoxgloveView("127.0.0.1", 0, one_robot=True)
    try:
        for offer in OFFERS.values():
            with websockets_sync.connect(f"ws://127.0.0.1:{view.port}", subprotocols=offer, open_timeout=5) as client:
                info = json.loads(client.recv(timeout=5))
                assert client.subprotocol == offer[0] and info["op"] == "serverInfo" and info["name"] == "neurit-edge"
        with pytest.raises(InvalidHandshake):
            with websockets_sync.connect(f"ws://127.0.0.1:{view.port}", subprotocols=["foxglove.other.v9"], open_timeout=5):
                pass
    finally:
        view.close()
