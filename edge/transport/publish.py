"""Publishing over Zenoh (eclipse-zenoh 1.x), and the message encoding.

Key space, under ``neurit/<robot_id>/``:

- ``pose``: the latest pose, once per window; also answered by a queryable.
- ``track``: every sample's pose of the window.
- ``odom``: the pose between windows at ``odometry.rate_hz`` (``edge.tracking.highrate``).
- ``status``: rates, decoder and pipeline counters, latency, power, mode, uptime.
- ``alive``: a liveliness token while the daemon runs, and a queryable answering
  ``neurit.claim/1`` (its robot id and session): the two together claim the id.

Encoding: UTF-8 JSON objects, Zenoh encoding ``application/json`` with the
schema name (``neurit.pose/2``, ``neurit.track/2``, ``neurit.status/1``) as its schema.
Any JSON reader decodes them; times are the device clock in seconds, positions in metres
in the navigation frame, angles in radians about the vertical, counter-clockwise from x:
``heading`` is where the body points (its yaw), ``course`` the direction of motion
(``edge.tracking.trajectory``). Each message's fields are declared once, in ``FIELDS``: the
builders fill exactly those, ``message_problem`` checks them, and the examples in
``docs/daemon.md`` are tested against them. In ``neurit.odom/1`` forward and lateral are the
velocity in the body frame (m/s), yaw_rate in rad/s, correction the metres of the last
window's correction still being faded in.

Publishers use congestion control DROP: with no listener or a slow one, a put returns at
once and the pipeline never waits on the network.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from edge.transport.sink import Sink
from firmware_io.bounded import BoundsError, check_bounds, loads_json

if TYPE_CHECKING:  # a subscriber needs the schema, not the pipeline
    from edge.tracking.highrate import HighRatePose
    from edge.tracking.pipeline import WindowResult

log = logging.getLogger(__name__)

POSE_SCHEMA = "neurit.pose/2"
TRACK_SCHEMA = "neurit.track/2"
STATUS_SCHEMA = "neurit.status/1"
ODOM_SCHEMA = "neurit.odom/1"
CLAIM_SCHEMA = "neurit.claim/1"
# How a session retries a connect endpoint that does not answer yet (Zenoh's own: 1 s, then 4 s at most).
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
# What a subscriber parses of a message: a track (200 samples) is about 30 kB.
MAX_MESSAGE_BYTES = 256 * 1024
MAX_CONFIG_FILE_BYTES = 1024 * 1024


def key(robot_id: str, leaf: str) -> str:
    return f"neurit/{robot_id}/{leaf}"


class RobotIdTaken(RuntimeError):
    """Another live daemon already publishes under this robot id."""


class ZenohConfigError(ValueError):
    """A Zenoh config file that cannot be read or parsed; the message names the file and why."""


def zenoh_problem(exc: zenoh.ZError) -> str:
    """Zenoh's error as one line: where in the file, and what it expected there."""
    text = str(exc)
    at = re.search(r"-->\s*(\d+):(\d+)", text)
    why = re.search(r"=\s*(.+?)(?: at /\S+)?\.?$", text, re.MULTILINE)
    if at and why:
        return f"line {at.group(1)}, column {at.group(2)}: {why.group(1)}"
    return re.sub(r" at /\S+\.?$", "", text.splitlines()[0] if text else type(exc).__name__)[:300]


def read_config_file(path: str) -> zenoh.Config:
    """A Zenoh config file (JSON5 or YAML), checked for size and nesting before Zenoh's parser
    sees it: that parser recurses per level and crashes the process on deep nesting."""
    file = Path(path)
    try:
        text = file.read_bytes().decode("utf-8")
    except IsADirectoryError:
        raise ZenohConfigError(f"{path} is a directory, not a Zenoh config file") from None
    except FileNotFoundError:
        raise ZenohConfigError(f"{path} does not exist") from None
    except OSError as exc:
        raise ZenohConfigError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ZenohConfigError(f"{path}: not a text file (not UTF-8)") from None
    try:
        check_bounds(text, path, MAX_CONFIG_FILE_BYTES, "json5")
    except BoundsError as exc:
        raise ZenohConfigError(str(exc)) from None
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"{path}: {zenoh_problem(exc)}") from None


def decode_message(payload: bytes) -> dict | list | str | int | float | None:
    """A received message's JSON, within ``MAX_MESSAGE_BYTES`` and the nesting limit;
    ValueError (BoundsError, UnicodeDecodeError, json.JSONDecodeError) otherwise."""
    return loads_json(payload, "the message", MAX_MESSAGE_BYTES)


def zenoh_config(mode: str, listen: list[str], connect: list[str], multicast_scouting: bool, config_file: str = "",
                 shared_memory: bool = False) -> zenoh.Config:
    """A Zenoh config: ``config_file`` (any Zenoh JSON5 config: TLS, mTLS, user/password,
    access control) when given, with our keys on top: mode, multicast scouting and shared
    memory always, listen and connect endpoints where any are set (else the file's stand).

    Shared memory is off unless asked for: with it, a session and a peer on the same host
    move every message over 3 kB (the track) through a 16 MB pool each maps, which cost
    the daemon 27 MB of resident memory once a local subscriber took its tracks, for
    messages it sends once a second."""
    config = read_config_file(config_file) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
        # Zenoh retries a connect endpoint that is not up yet after 1, 2, then every 4 s: a
        # watcher started before its daemon, or a daemon whose router restarted, missed up
        # to 4 s of poses. Every second at most instead, unless the file says otherwise.
        if config.get_json("connect/retry") in ("null", None):
            config.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    config.insert_json5("transport/shared_memory/enabled", json.dumps(shared_memory))
    return config


_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")


def endpoint_problem(endpoint: str, listen: bool = False) -> str | None:
    """Why Zenoh could not use ``endpoint``, or None; to ``listen`` on, port 0 (one the
    system picks, as Zenoh allows) too."""
    try:
        zenoh.Config().insert_json5("listen/endpoints", json.dumps([endpoint]))
    except zenoh.ZError:
        return f"{endpoint!r} is not a Zenoh endpoint (<protocol>/<address>, e.g. tcp/127.0.0.1:7447)"
    protocol, address = endpoint.split("/", 1)
    address = address.split("?", 1)[0].split("#", 1)[0]
    if protocol in _OTHER_PROTOCOLS:
        return None
    if protocol not in _HOST_PORT_PROTOCOLS:
        return f"{endpoint!r}: unknown protocol {protocol!r} (one of {', '.join(_HOST_PORT_PROTOCOLS + _OTHER_PROTOCOLS)})"
    host, sep, port = address.rpartition(":")
    lowest = 0 if listen else 1
    if not sep or not host or not port.isdigit() or not lowest <= int(port) < 65536:
        return f"{endpoint!r}: the address must be host:port with a port from {lowest} to 65535"
    return None


def pose_message(robot_id: str, result: WindowResult, source: str | None = None) -> dict:
    return {
        "schema": POSE_SCHEMA,
        "robot": robot_id,
        **({"source": source} if source else {}),
        "seq": result.seq,
        "t": float(result.t_s[-1]),
        "x": float(result.pos_m[-1, 0]),
        "y": float(result.pos_m[-1, 1]),
        "heading": float(result.heading_rad[-1]),
        "course": float(result.course_rad[-1]),
        "speed": result.speed_mps,
        "flags": list(result.flags),
    }


def track_message(robot_id: str, result: WindowResult, source: str | None = None) -> dict:
    return {
        "schema": TRACK_SCHEMA,
        "robot": robot_id,
        **({"source": source} if source else {}),
        "seq": result.seq,
        # numpy rounds a window's 800 numbers at once (Python's round, one by one, was most
        # of the pipeline's CPU per window).
        "t": np.round(result.t_s.astype(np.float64), 6).tolist(),
        "x": np.round(result.pos_m[:, 0].astype(np.float64), 5).tolist(),
        "y": np.round(result.pos_m[:, 1].astype(np.float64), 5).tolist(),
        "heading": np.round(np.asarray(result.heading_rad, dtype=np.float64), 5).tolist(),
        "flags": list(result.flags),
    }


def odom_message(robot_id: str, pose: HighRatePose, source: str | None = None) -> dict:
    return {
        "schema": ODOM_SCHEMA,
        "robot": robot_id,
        **({"source": source} if source else {}),
        "t": pose.t_s,
        "x": pose.state.x_m,
        "y": pose.state.y_m,
        "heading": pose.state.yaw_rad,
        "forward": pose.state.vel_body_mps[0],
        "lateral": pose.state.vel_body_mps[1],
        "yaw_rate": pose.state.gyro_body_radps[2],
        "correction": pose.correction_m,
    }


def encode(message: dict) -> bytes:
    """Strict JSON: a non-finite number here is a bug upstream, never sent."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _numbers(value) -> bool:
    return isinstance(value, list) and all(_is_number(v) for v in value)


def _strings(value) -> bool:
    return isinstance(value, list) and all(isinstance(v, str) for v in value)


KINDS = {
    "text": lambda v: isinstance(v, str),
    "count": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
    "number": _is_number,
    "numbers": _numbers,
    "flags": _strings,
    "texts": _strings,
    "section": lambda v: isinstance(v, dict),
}


@dataclass(frozen=True)
class Status:
    """``neurit.status/1``, section by section (each section's keys: docs/daemon.md). The
    daemon builds one a status interval; readers take one with ``from_message``."""

    uptime_s: float
    mode: str  # "cpu" or "gpu"
    providers: list[str]  # the execution providers that run
    bundle: str
    sample_rate_hz: float
    windows: int
    serial: dict  # port, connected, reconnects, disconnects, the reader's counters
    decoder: dict  # frames, crc_errors, resyncs, bytes_skipped, bad_lengths, dropped_samples, lost_bytes, frames_rejected
    pipeline: dict  # gaps_filled, samples_filled, state_resets, partial_dropped, invalid_dropped, nonfinite_steps
    cpu_ms_per_window: dict  # process, model, pipeline
    latency_ms: dict  # model, end_to_end, odometry, odometry_from_stamp: p50, p99, max each
    odometry: dict  # rate_hz, poses, largest_correction_step_m
    power: dict  # source, and total_mw / rails_mw where a sensor reads
    memory: dict  # rss_mb, peak_rss_mb and the parts of the heap
    records: dict  # dir, bytes_written, records_dropped, write_errors, rotations, last_error, streams
    mcap: dict | None = None  # files, messages, failed; only with records.mcap
    # open, limit (the soft RLIMIT_NOFILE; -1 for none); optional, so that a status from a
    # daemon before it still reads as neurit.status/1
    open_files: dict | None = None
    robot_id: dict | None = None  # id, also_claimed_by (other sessions claiming it), checks; optional likewise
    load: dict | None = None  # shedding, episodes, odometry_shed, imu_batches_shed, lag_s_max; optional likewise

    @classmethod
    def from_message(cls, message: dict) -> "Status":
        return cls(**{f.name: message.get(f.name) for f in dataclasses.fields(cls)})

    def sections(self) -> dict:
        """Its fields by name, the optional ones only where set (the sections themselves, not copies)."""
        return {f.name: value for f in dataclasses.fields(self) if (value := getattr(self, f.name)) is not None}


_STATUS_KINDS = {"float": "number", "str": "text", "int": "count", "list[str]": "texts", "dict": "section"}
# Every field of each message beside "schema" (and the optional "source" of a replay), and
# what it holds: the builders fill exactly these, ``message_problem`` checks them.
FIELDS = {
    POSE_SCHEMA: {"robot": "text", "seq": "count", "t": "number", "x": "number", "y": "number", "heading": "number",
                  "course": "number", "speed": "number", "flags": "flags"},
    TRACK_SCHEMA: {"robot": "text", "seq": "count", "t": "numbers", "x": "numbers", "y": "numbers", "heading": "numbers",
                   "flags": "flags"},
    ODOM_SCHEMA: {"robot": "text", "t": "number", "x": "number", "y": "number", "heading": "number", "forward": "number",
                  "lateral": "number", "yaw_rate": "number", "correction": "number"},
    CLAIM_SCHEMA: {"robot": "text", "source": "text"},
    # the optional sections (a default of None) are left out
    STATUS_SCHEMA: {"robot": "text"} | {f.name: _STATUS_KINDS[f.type] for f in dataclasses.fields(Status)
                                        if f.default is dataclasses.MISSING},
}


def claim_message(robot_id: str, source: str) -> dict:
    return {"schema": CLAIM_SCHEMA, "robot": robot_id, "source": source}


def status_message(robot_id: str, status: Status, source: str | None = None) -> dict:
    return {"schema": STATUS_SCHEMA, "robot": robot_id, **({"source": source} if source else {}),
            **status.sections()}


def claim_source(payload: bytes, robot_id: str) -> str | None:
    """The session a ``neurit.claim/1`` answer names as holding ``robot_id``, or None where
    the payload is no such claim."""
    try:
        message = decode_message(payload)
    except ValueError:
        return None
    if message_problem(message) is None and message["schema"] == CLAIM_SCHEMA and message["robot"] == robot_id:
        return message["source"]
    return None


def message_problem(message) -> str | None:
    """Why a received message is not a valid ``neurit.*`` message of the current versions, or None."""
    if not isinstance(message, dict):
        return f"not a JSON object but {type(message).__name__}"
    schema = message.get("schema")
    fields = FIELDS.get(schema) if isinstance(schema, str) else None  # a list or an object as the schema: unhashable
    if fields is None:
        return f"unknown schema {str(message.get('schema'))[:40]!r}"
    for name, kind in fields.items():
        if name not in message or not KINDS[kind](message[name]):
            return f"{message['schema']}: field {name!r} missing or malformed"
    if message["schema"] == TRACK_SCHEMA and not len(message["t"]) == len(message["x"]) == len(message["y"]) == len(message["heading"]):
        return f"{TRACK_SCHEMA}: arrays of different lengths"
    return None


MAX_WAITING_QUERIES = 64  # pose queries held for the daemon's loop; beyond, a peer's flood is dropped
ID_RECHECK_S = 5.0  # how often a running daemon asks again who claims its robot id
ID_RETRY_S = 0.1  # between the start's questions while routes come up


class Publisher(Sink):
    """One Zenoh session with the daemon's publishers, queryables and liveliness token; as a
    sink it puts each window's pose and track, each pose between windows and each status.

    It refuses a robot id another daemon claims: two daemons under one id would interleave
    their poses. A claim is an answer to a query on ``neurit/<id>/alive`` naming the id and
    a session other than this one: what every daemon gives (it also holds the liveliness
    token there), and a peer that only declares a token, a wildcard such as
    ``neurit/*/alive`` or the exact one, does not. (Without access control a peer can still
    answer as a daemon would; the ACL that ties certificates to robot ids stops that.)
    Sessions that connect later, or that a network partition hid at start, are found while
    running: every ``id_recheck_s`` the claims are asked again, and other claimants are
    logged and reported in ``robot_id_status()`` (status's ``robot_id``), by both daemons.
    """

    def __init__(self, robot_id: str, config: zenoh.Config, id_check_s: float = 1.0,
                 on_query: Callable[[], None] | None = None, id_recheck_s: float = ID_RECHECK_S) -> None:
        """``on_query`` is called (on a Zenoh thread) when a query arrives, so that the
        daemon's loop wakes to answer it rather than polling for queries."""
        self.robot_id = robot_id
        self.on_query = on_query
        self.session = zenoh.open(config)
        # Which session sent a message: two daemons under one robot id show as a conflict.
        self.source = str(self.session.info.zid())
        self.rivals: list[str] = []
        self.id_checks = 0
        if id_check_s > 0:
            try:
                self._check_robot_id(id_check_s)
            except RobotIdTaken:
                self.session.close()
                raise
        drop = zenoh.CongestionControl.DROP
        self._encodings = {s: zenoh.Encoding.APPLICATION_JSON.with_schema(s)
                           for s in (POSE_SCHEMA, TRACK_SCHEMA, STATUS_SCHEMA, ODOM_SCHEMA)}
        self._pose = self.session.declare_publisher(key(robot_id, "pose"), encoding=self._encodings[POSE_SCHEMA], congestion_control=drop)
        self._track = self.session.declare_publisher(key(robot_id, "track"), encoding=self._encodings[TRACK_SCHEMA], congestion_control=drop)
        self._status = self.session.declare_publisher(key(robot_id, "status"), encoding=self._encodings[STATUS_SCHEMA], congestion_control=drop)
        self._odom = self.session.declare_publisher(key(robot_id, "odom"), encoding=self._encodings[ODOM_SCHEMA], congestion_control=drop)
        self._latest: bytes | None = None
        # Queries wait in queues, since Zenoh's own threads must not call back into the Zenoh
        # API: pose queries for the daemon's loop, claim queries for a thread of their own,
        # which answers them even while the loop is busy starting the device.
        self._queries: queue.SimpleQueue[zenoh.Query] = queue.SimpleQueue()
        self._claims: queue.SimpleQueue[zenoh.Query | None] = queue.SimpleQueue()
        self._claimer = threading.Thread(target=self._answer_claims, args=(encode(claim_message(robot_id, self.source)),),
                                         name="robot-id-claim", daemon=True)
        self._claimer.start()
        self._queryables = [self.session.declare_queryable(key(robot_id, "pose"), self._on_query),
                            self.session.declare_queryable(key(robot_id, "alive"), self._on_claim_query)]
        self._token = self.session.liveliness().declare_token(key(robot_id, "alive"))
        self._stopping = threading.Event()
        self._rechecker = None
        if id_recheck_s > 0:
            self._rechecker = threading.Thread(target=self._recheck_robot_id, args=(id_recheck_s,), name="robot-id-recheck", daemon=True)
            self._rechecker.start()

    def _other_claimants(self, timeout_s: float) -> set[str]:
        """The other sessions answering a claim on this robot id now."""
        alive = key(self.robot_id, "alive")
        answers = self.session.get(alive, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)  # one per claimant
        return {source for reply in answers
                if reply.ok and str(reply.ok.key_expr) == alive
                and (source := claim_source(reply.ok.payload.to_bytes(), self.robot_id)) not in (None, self.source)}

    def _recheck_robot_id(self, interval_s: float) -> None:
        while not self._stopping.wait(interval_s):
            try:
                rivals = sorted(self._other_claimants(min(interval_s, 2.0)))
            except zenoh.ZError as exc:  # the session closing under it
                log.debug("robot id recheck: %s", exc)
                continue
            self.id_checks += 1
            if rivals != self.rivals:
                if rivals:
                    log.warning("zenoh.robot_id %r is claimed by another session too (%s): two daemons publish under "
                                "neurit/%s/; give each robot its own id", self.robot_id, ", ".join(rivals)[:200], self.robot_id)
                else:
                    log.warning("zenoh.robot_id %r: no other session claims it any more", self.robot_id)
            self.rivals = rivals

    def robot_id_status(self) -> dict:
        """Status's ``robot_id``: the id, the other sessions claiming it at the last check, and the checks made."""
        return {"id": self.robot_id, "also_claimed_by": list(self.rivals), "checks": self.id_checks}

    def _check_robot_id(self, timeout_s: float) -> None:
        # The answers decide, not the token: through a peer that relays queries a daemon's
        # token may not be seen at all, and a token alone (a wildcard) names no daemon. Just
        # after connecting, a router or peer may not have told this session of the
        # queryables behind it yet (the query then ends unanswered at once): connected to
        # any, ask again until ``timeout_s`` has passed.
        deadline = time.monotonic() + timeout_s
        while not (claimants := self._other_claimants(timeout_s)) and time.monotonic() < deadline:
            if not (list(self.session.info.routers_zid()) or list(self.session.info.peers_zid())):
                break
            time.sleep(ID_RETRY_S)
        if claimants:
            raise RobotIdTaken(f"zenoh.robot_id {self.robot_id!r} is taken: the daemon of session {min(claimants)} is alive "
                               f"under neurit/{self.robot_id}/; give each robot its own id")
        alive = key(self.robot_id, "alive")
        tokens = {str(r.ok.key_expr) for r in self.session.liveliness().get(alive, timeout=timeout_s) if r.ok}
        if alive in tokens:
            log.warning("a liveliness token holds %s but nothing answers for it as a daemon does: not taken as a claim on "
                        "robot id %r", alive, self.robot_id)
        elif tokens:
            log.warning("ignoring liveliness tokens %s: a wildcard names no robot", ", ".join(sorted(tokens))[:200])

    def answer_queries(self) -> None:
        """Reply to the pose queries waiting now, with the latest pose."""
        while not self._queries.empty():
            with self._queries.get_nowait() as query:
                if self._latest is not None:
                    query.reply(key(self.robot_id, "pose"), self._latest, encoding=self._encodings[POSE_SCHEMA])

    def _on_query(self, query: zenoh.Query) -> None:
        if self._queries.qsize() >= MAX_WAITING_QUERIES:
            return  # a flood of queries: these go unanswered (finalised empty) rather than queued
        self._queries.put(query)
        if self.on_query is not None:
            self.on_query()

    def _on_claim_query(self, query: zenoh.Query) -> None:
        if self._claims.qsize() < MAX_WAITING_QUERIES:
            self._claims.put(query)

    def _answer_claims(self, claim: bytes) -> None:
        while (query := self._claims.get()) is not None:
            with query:
                try:
                    query.reply(key(self.robot_id, "alive"), claim, encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(CLAIM_SCHEMA))
                except zenoh.ZError as exc:  # the session closing under it
                    log.debug("claim reply: %s", exc)

    def window(self, result: WindowResult, stamp_ns: int = 0) -> None:
        self._latest = encode(pose_message(self.robot_id, result, self.source))
        self._pose.put(self._latest)
        self._track.put(encode(track_message(self.robot_id, result, self.source)))

    def odometry(self, pose: HighRatePose, stamp_ns: int = 0) -> None:
        self._odom.put(encode(odom_message(self.robot_id, pose, self.source)))

    def status(self, status: Status, stamp_ns: int = 0) -> None:
        self._status.put(encode(status_message(self.robot_id, status, self.source)))

    def close(self) -> None:
        self._stopping.set()
        for entity in (self._token, *self._queryables, self._pose, self._track, self._status, self._odom):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        self._claims.put(None)
        self._claimer.join(timeout=5.0)
        self.session.close()  # a recheck under way returns at once, with an error it ignores
        if self._rechecker is not None:
            self._rechecker.join(timeout=5.0)

    def __enter__(self) -> "Publisher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
