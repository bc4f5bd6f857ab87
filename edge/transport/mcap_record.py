"""Recordings in MCAP, as ROS 2 and Foxglove read them (``run --mcap``, ``replay --mcap``).

One MCAP file per segment, profile ``ros2``, schemas ``ros2msg`` (the ``.msg`` text with its
dependencies), messages CDR: what rosbag2's MCAP storage writes, so ``ros2 bag play -s mcap
FILE`` and Foxglove open a file directly. Topics are the ROS 2 ones the daemon publishes
(``edge.transport.ros2``, names resolved in ``ros2.namespace``):

- ``/imu/data`` (``sensor_msgs/msg/Imu``): every raw sample;
- ``/odom`` (``nav_msgs/msg/Odometry``) and ``/tf`` (``tf2_msgs/msg/TFMessage``): what the
  daemon publishes, the high-rate poses (``odometry.rate_hz``) or else a pose per window;
- ``/tf_static``: ``base_link`` -> ``imu_link`` (``[imu_mount]``) at the start of every segment,
  stamped as its first message, so that each file plays alone;
- ``/diagnostics`` (``diagnostic_msgs/msg/DiagnosticArray``): the daemon's status.

Times: the daemon stamps with the wall clock (a sample's arrival), replay with the device
clock (seconds since the device started, as ns).

Rotation by size like the other records: when a file would pass ``max_bytes`` it is finished
(summary and index written) and ``<stem>_1.mcap``, ``<stem>_2.mcap``, ... follow, the
newest ``keep`` files of this run kept. A file that exists is never written over: a run
starts at the first free name. Chunks of 256 kB: a power cut loses at most the open chunk, and
the rest of the file reads in streaming mode. A write that fails is logged and counted and
the recording stops; tracking never does.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import CompressionType, Writer

from edge.tracking.highrate import OdometryState
from edge.transport.ros2 import (OFFERS, ImuEncoder, OdometrySink, PoseEncoder, diagnostics_message, message_definition,
                                 mount_message, offered_qos_profiles, prepare_serialisers, serialize)
from edge.transport.publish import Status
from edge.transport.ros_names import ImuMount, Ros2Config, fully_qualified
from edge.tracking.uncertainty import CovarianceModel

log = logging.getLogger(__name__)

CHUNK_BYTES = 256 * 1024
DIAGNOSTICS_TOPIC = "/diagnostics"


class McapRecorder(OdometrySink):
    """What the daemon would publish over ROS 2, and its status as diagnostics, in MCAP
    files; ``window_odometry`` as ``Ros2Bridge``'s."""

    def __init__(self, path: Path, names: Ros2Config, covariance: CovarianceModel, magnetometer: bool,
                 max_bytes: int, keep: int, window_odometry: bool = True, rate_hz: float = 200.0,
                 mount: ImuMount = ImuMount()) -> None:
        self.path = Path(path)
        self.window_odometry = window_odometry
        self.names, self.mount = names, mount
        self.max_bytes, self.keep = max_bytes, keep  # per segment, and how many segments stay
        self.files: list[Path] = []
        self.messages = 0
        self.failed: str | None = None
        self._topics = {"odom": fully_qualified(names.namespace, names.odom_topic),
                        "tf": fully_qualified(names.namespace, names.tf_topic),
                        "tf_static": fully_qualified(names.namespace, names.tf_static_topic),
                        "imu": fully_qualified(names.namespace, names.imu_topic),
                        "diagnostics": DIAGNOSTICS_TOPIC}
        self._mount_due = False  # the segment's first message brings /tf_static before it
        self._writer: Writer | None = None
        self._stream = None
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._segment = 0
        prepare_serialisers()
        self.poses = PoseEncoder(names.odom_frame, names.base_frame, covariance)
        self.imu_encoder = ImuEncoder(names.imu_frame, magnetometer, rate_hz)  # rate_hz: the device's, for the noise
        self._open(self._next_free())

    def imu(self, samples: np.ndarray, stamps_ns: np.ndarray) -> None:
        for cdr, stamp in zip(self.imu_encoder.encode(samples, stamps_ns), stamps_ns.tolist()):
            self._add("imu", cdr, stamp)

    def odometry_state(self, state: OdometryState, stamp_ns: int) -> None:
        self._add("odom", self.poses.odometry(state, stamp_ns), stamp_ns)
        self._add("tf", self.poses.tf(state, stamp_ns), stamp_ns)

    def status(self, status: Status, stamp_ns: int) -> None:
        self.diagnostics(status.sections(), stamp_ns)

    def diagnostics(self, table: dict, stamp_ns: int) -> None:
        """``table`` (nested sections of values) on /diagnostics, one key per value."""
        self._add("diagnostics", serialize(diagnostics_message(table, stamp_ns, self.names.node), OFFERS["diagnostics"].ros_type), stamp_ns)

    def stats(self) -> dict:
        """The recording's part of the daemon's status."""
        return {"files": [str(p) for p in self.files], "messages": self.messages, "failed": self.failed}

    def close(self) -> None:
        self._finish()

    def _add(self, stream: str, data: bytes, time_ns: int) -> None:
        """A message in CDR on ``stream`` (a key of ``OFFERS``) at ``time_ns``."""
        if self._writer is None:
            return
        try:
            # The writer holds the open chunk in memory: count it, uncompressed, as written.
            if self._stream.tell() != self._flushed_at:
                self._flushed_at, self._chunk_bytes = self._stream.tell(), 0
            if self._flushed_at + self._chunk_bytes + len(data) > self.max_bytes and self._chunk_bytes:
                self._rotate()
                if self._writer is None:
                    return
            if self._mount_due:
                self._mount_due = False
                mount = mount_message(self.mount, time_ns, self.names.base_frame, self.names.imu_frame)
                self._write("tf_static", serialize(mount, OFFERS["tf_static"].ros_type), time_ns)
            self._write(stream, data, time_ns)
        except OSError as exc:
            self._fail(exc)

    def _write(self, stream: str, data: bytes, time_ns: int) -> None:
        self._chunk_bytes += len(data)
        sequence = self._sequence[stream] = self._sequence.get(stream, 0) + 1
        self._writer.add_message(self._channel(stream), log_time=time_ns, data=data, publish_time=time_ns, sequence=sequence)
        self.messages += 1

    def _channel(self, stream: str) -> int:
        if stream not in self._channels:
            ros_type = OFFERS[stream].ros_type
            if ros_type not in self._schemas:
                self._schemas[ros_type] = self._writer.register_schema(ros_type, SchemaEncoding.ROS2,
                                                                       message_definition(ros_type).encode())
            self._channels[stream] = self._writer.register_channel(self._topics[stream], MessageEncoding.CDR, self._schemas[ros_type],
                                                                   {"offered_qos_profiles": offered_qos_profiles(OFFERS[stream])})
        return self._channels[stream]

    def _open(self, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = open(path, "wb")
            self._writer = Writer(self._stream, chunk_size=min(CHUNK_BYTES, self.max_bytes // 4), compression=CompressionType.LZ4)
            self._writer.start(profile=Profile.ROS2, library="neurit-edge")
            self._flushed_at, self._chunk_bytes = self._stream.tell(), 0
        except OSError as exc:
            self._fail(exc)
            return
        self._channels, self._schemas = {}, {}
        self._mount_due = self.names.tf
        self.files.append(path)
        log.info("recording MCAP to %s", path)

    def _finish(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.finish()
            self._stream.close()
        except OSError as exc:
            self._fail(exc)
        self._writer = None

    def _next_free(self) -> Path:
        """The path for the next segment: FILE, then ``<stem>_1``, ... never one that exists."""
        while True:
            path = self.path if self._segment == 0 else self.path.with_name(f"{self.path.stem}_{self._segment}{self.path.suffix}")
            self._segment += 1
            if not path.exists():
                return path

    def _rotate(self) -> None:
        self._finish()
        self._open(self._next_free())
        while len(self.files) > self.keep:
            old = self.files.pop(0)
            old.unlink(missing_ok=True)
            log.info("removed old MCAP segment %s (records.keep = %d)", old, self.keep)

    def _fail(self, exc: OSError) -> None:
        self.failed = f"{exc.strerror or exc}"
        log.error("MCAP recording stopped: %s", self.failed)
        self._writer = None
        if self._stream is not None:
            try:
                self._stream.close()
            except OSError:
                pass
