"""Publishing over Zenoh (eclipse-zenoh 1.x), and the message encoding.

Key space, under ``neurit/<robot_id>/``:

- ``pose``: the latest pose, once per window; also answered by a queryable.
- ``track``: every sample's pose of the window.
- ``status``: rates, decoder and pipeline counters, latency, power, mode, uptime.
- ``alive``: a liveliness token while the daemon runs.

Encoding, version 1: UTF-8 JSON objects, Zenoh encoding ``application/json`` with the
schema name (``neurit.pose/1``, ``neurit.track/1``, ``neurit.status/1``) as its schema.
Any JSON reader decodes them; times are the device clock in seconds, positions in metres
in the navigation frame, angles in radians:

    neurit.pose/1    {"schema", "robot", "seq", "t", "x", "y", "heading", "speed", "flags"}
    neurit.track/1   {"schema", "robot", "seq", "t": [...], "x": [...], "y": [...], "heading": [...], "flags"}
    neurit.status/1  {"schema", "robot", "uptime_s", "mode", ...}

Publishers use congestion control DROP: with no listener or a slow one, a put returns at
once and the pipeline never waits on the network.
"""
from __future__ import annotations

import json
import logging

import zenoh

from edge.pipeline import WindowResult

log = logging.getLogger(__name__)

POSE_SCHEMA = "neurit.pose/1"
TRACK_SCHEMA = "neurit.track/1"
STATUS_SCHEMA = "neurit.status/1"


def key(robot_id: str, leaf: str) -> str:
    return f"neurit/{robot_id}/{leaf}"


def zenoh_config(mode: str, listen: list[str], connect: list[str], multicast_scouting: bool) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    return config


def pose_message(robot_id: str, result: WindowResult) -> dict:
    return {
        "schema": POSE_SCHEMA,
        "robot": robot_id,
        "seq": result.seq,
        "t": float(result.t_s[-1]),
        "x": float(result.pos_m[-1, 0]),
        "y": float(result.pos_m[-1, 1]),
        "heading": float(result.heading_rad[-1]),
        "speed": result.speed_mps,
        "flags": list(result.flags),
    }


def track_message(robot_id: str, result: WindowResult) -> dict:
    return {
        "schema": TRACK_SCHEMA,
        "robot": robot_id,
        "seq": result.seq,
        "t": [round(float(v), 6) for v in result.t_s],
        "x": [round(float(v), 5) for v in result.pos_m[:, 0]],
        "y": [round(float(v), 5) for v in result.pos_m[:, 1]],
        "heading": [round(float(v), 5) for v in result.heading_rad],
        "flags": list(result.flags),
    }


def encode(message: dict) -> bytes:
    return json.dumps(message, separators=(",", ":")).encode()


class Publisher:
    """One Zenoh session with the daemon's publishers, queryable and liveliness token."""

    def __init__(self, robot_id: str, config: zenoh.Config) -> None:
        self.robot_id = robot_id
        self.session = zenoh.open(config)
        drop = zenoh.CongestionControl.DROP
        self._encodings = {s: zenoh.Encoding.APPLICATION_JSON.with_schema(s) for s in (POSE_SCHEMA, TRACK_SCHEMA, STATUS_SCHEMA)}
        self._pose = self.session.declare_publisher(key(robot_id, "pose"), encoding=self._encodings[POSE_SCHEMA], congestion_control=drop)
        self._track = self.session.declare_publisher(key(robot_id, "track"), encoding=self._encodings[TRACK_SCHEMA], congestion_control=drop)
        self._status = self.session.declare_publisher(key(robot_id, "status"), encoding=self._encodings[STATUS_SCHEMA], congestion_control=drop)
        self._latest: bytes | None = None
        # Queries wait in a channel and are answered from the daemon's loop: Zenoh's own
        # threads must not call back into the Zenoh API.
        self._queryable = self.session.declare_queryable(key(robot_id, "pose"), zenoh.handlers.FifoChannel(64))
        self._token = self.session.liveliness().declare_token(key(robot_id, "alive"))

    def answer_queries(self) -> None:
        """Reply to the pose queries waiting now, with the latest pose."""
        while (query := self._queryable.try_recv()) is not None:
            with query:
                if self._latest is not None:
                    query.reply(key(self.robot_id, "pose"), self._latest, encoding=self._encodings[POSE_SCHEMA])

    def publish_window(self, result: WindowResult) -> None:
        pose = encode(pose_message(self.robot_id, result))
        self._latest = pose
        self._pose.put(pose)
        self._track.put(encode(track_message(self.robot_id, result)))

    def publish_status(self, status: dict) -> None:
        self._status.put(encode({"schema": STATUS_SCHEMA, "robot": self.robot_id} | status))

    def close(self) -> None:
        for entity in (self._token, self._queryable, self._pose, self._track, self._status):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        self.session.close()

    def __enter__(self) -> "Publisher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
