"""A ROS 2 subscriber's view of a Zenoh network, for tests, in its own process: every rmw_zenoh
data sample under a domain decoded with mcap_ros2's CDR reader (not the rosbags serialiser
the daemon uses), its attachment read with Zenoh's own deserialiser, the ``@ros2_lv``
liveliness tokens, and the daemon's own JSON messages (poses, odometry, status) for comparison. Prints one JSON object
once ODOMETRY messages have come on an odometry topic, or after TIMEOUT_S (default 120) with what came. Then, as a
late-joining transient-local subscription of rmw_zenoh does (an advanced subscriber asking for the history of
publishers it detects), it asks for what transient-local publishers kept: ``late`` in the output.

    python ros2_listener.py ENDPOINT DOMAIN ODOMETRY [TIMEOUT_S]
"""
from __future__ import annotations

import json
import sys
import threading
import time

import zenoh
import zenoh.ext
from mcap_ros2._dynamic import generate_dynamic
from rosbags.typesys import Stores, get_typestore

DEFINITIONS = get_typestore(Stores.ROS2_JAZZY)  # message definitions (text) only; decoding is mcap_ros2's


def plain(value):
    if isinstance(value, (int, float, str, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "__slots__"):
        return {name: plain(getattr(value, name)) for name in value.__slots__}
    return [plain(v) for v in value]


def main() -> None:
    endpoint, domain, wanted = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    timeout_s = float(sys.argv[4]) if len(sys.argv) > 4 else 120.0
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    decoders, received, poses = {}, [], []
    odometry, enough = [0], threading.Event()

    def decoded(sample: zenoh.Sample) -> dict:
        key = str(sample.key_expr)
        dds_type, type_hash = key.split("/")[-2:]
        package, kind, _, name = dds_type.split("::")
        ros_type = f"{package}/{kind}/{name.rstrip('_')}"
        if ros_type not in decoders:
            text, _ = DEFINITIONS.generate_msgdef(ros_type, ros_version=2)
            decoders[ros_type] = generate_dynamic(ros_type, text)[ros_type]
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else b""
        seq, stamp_ns, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, list[zenoh.ext.UInt8]],
                                                     zenoh.ZBytes(attachment))
        return {"key": key, "type": ros_type, "hash": type_hash, "attachment_bytes": len(attachment),
                "seq": seq, "stamp_ns": stamp_ns, "gid": bytes(gid).hex(), "received_ns": time.time_ns(),
                "message": plain(decoders[ros_type](sample.payload.to_bytes()))}

    def on_sample(sample: zenoh.Sample) -> None:
        received.append(decoded(sample))
        if received[-1]["type"] == "nav_msgs/msg/Odometry":
            odometry[0] += 1
            if odometry[0] >= wanted:
                enough.set()

    with zenoh.open(config) as session:
        data = session.declare_subscriber(f"{domain}/**", on_sample)
        own = session.declare_subscriber("neurit/*/*", lambda s: poses.append(json.loads(s.payload.to_bytes())))
        enough.wait(timeout_s)
        tokens = sorted(str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=3.0) if r.ok)
        late: list[dict] = []
        histories = [zenoh.ext.declare_advanced_subscriber(
            session, key, lambda s: late.append(decoded(s)), subscriber_detection=True,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True), recovery=zenoh.ext.RecoveryConfig(heartbeat=True))
            for key in transient_local_keys(tokens, domain)]
        time.sleep(2.0)
        for history in histories:
            history.undeclare()
        data.undeclare()
        own.undeclare()
    print(json.dumps({"messages": received, "tokens": tokens, "poses": poses, "late": late}))


def transient_local_keys(tokens: list[str], domain: int) -> list[str]:
    """The data keys of the publishers whose tokens offer transient-local durability."""
    keys = []
    for token in tokens:
        parts = token.split("/")
        if len(parts) == 13 and parts[5] == "MP" and parts[12].split(":")[1] == "1":
            topic, dds_type, type_hash = parts[9:12]
            keys.append(f"{domain}/{topic.replace('%', '/').strip('/')}/{dds_type}/{type_hash}")
    return keys


if __name__ == "__main__":
    main()
