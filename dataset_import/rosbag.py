"""A user's ROS 2 bag as a recording: ``neurit-import --format rosbag2``.

Reads a rosbag2 bag directory (SQLite 3 or MCAP storage, with its ``metadata.yaml``) or a
bare ``.mcap`` file through ``rosbags`` (the ``ros2`` extra), with message types from its
ROS 2 Jazzy store where the bag carries none:

- IMU: ``sensor_msgs/msg/Imu`` (REP 145: rad/s, m/s^2 of specific force); its orientation
  is the device's when the message has one (``orientation_covariance[0] != -1``, not all
  zero), else the importer estimates one;
- magnetometer (optional): ``sensor_msgs/msg/MagneticField`` in tesla, interpolated at the
  IMU's times;
- ground truth (optional): ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` or
  ``geometry_msgs/msg/PoseWithCovarianceStamped``.

Times are the messages' header stamps (the sensor's clock; the bag's receive time where a
stamp is zero), so IMU and ground truth share a clock. A topic not given is guessed when
exactly one topic has a fitting type; otherwise the error lists the candidates and the flag
that picks one (``--imu-topic``, ``--mag-topic``, ``--gt-topic``; ``none`` for no magnetometer
or ground truth).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from firmware_io.resample import interpolate

log = logging.getLogger(__name__)

IMU_TYPES = ("sensor_msgs/msg/Imu",)
MAG_TYPES = ("sensor_msgs/msg/MagneticField",)
GT_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
NONE = "none"
TESLA_TO_UT = 1e6


class BagError(ValueError):
    """A bag that cannot be imported as asked; the message names the topic or the file."""


def _open(src: Path):
    """An open ``AnyReader`` on the bag (close it)."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ModuleNotFoundError:
        raise BagError("reading rosbag2 needs the ros2 extra: pip install 'neurit-edge[ros2]'") from None
    try:
        reader = AnyReader([src], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except (AnyReaderError, OSError) as exc:
        raise BagError(f"{src}: not a readable rosbag2 bag or MCAP file ({exc})") from None
    return reader


def pick_topic(topics: dict[str, str], wanted: str | None, types: tuple[str, ...], what: str, flag: str,
               required: bool) -> str | None:
    """The topic to read ``what`` from: the one given, or the only one of a fitting type."""
    if wanted == NONE and not required:
        return None
    if wanted is not None:
        if wanted not in topics:
            raise BagError(f"{flag} {wanted}: the bag has no such topic (it has {', '.join(sorted(topics)) or 'none'})")
        if topics[wanted] not in types:
            raise BagError(f"{flag} {wanted}: its type is {topics[wanted]}, not {' or '.join(types)}")
        return wanted
    fitting = sorted(t for t, kind in topics.items() if kind in types)
    if len(fitting) == 1:
        log.info("%s from %s (%s); %s picks another%s", what, fitting[0], topics[fitting[0]], flag,
                 f", {flag} none reads none" if not required else "")
        return fitting[0]
    if not fitting:
        if required:
            raise BagError(f"the bag has no {what} topic ({' or '.join(types)}); its topics: "
                           + ", ".join(f"{t} ({k})" for t, k in sorted(topics.items())))
        log.info("no %s topic in the bag", what)
        return None
    raise BagError(f"several {what} topics: {', '.join(fitting)}; pass {flag} TOPIC" + (f" (or {flag} none)" if not required else ""))


def _stamp_s(message, log_time_ns: int) -> float:
    stamp = message.header.stamp
    return stamp.sec + stamp.nanosec * 1e-9 if (stamp.sec or stamp.nanosec) else log_time_ns * 1e-9


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def _pose(message):
    """The pose of an Odometry, PoseStamped or PoseWithCovarianceStamped."""
    pose = message.pose
    return pose.pose if hasattr(pose, "pose") else pose


def _by_time(rows: list, width: int) -> np.ndarray:
    table = np.array(rows, dtype=np.float64).reshape(-1, width)
    return table[np.argsort(table[:, 0], kind="stable")]


def read_bag(src: Path, imu_topic: str | None = None, mag_topic: str | None = None, gt_topic: str | None = None) -> dict:
    """The bag's IMU (and magnetometer, ground truth) as arrays in SI units:
    ``t_s, gyro_radps, acc_mps2, mag_uT | None, quat_wxyz | None, gt_t_s, gt_pos_m, gt_quat_wxyz`` (None without)."""
    reader = _open(Path(src))
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        chosen = {"imu": pick_topic(topics, imu_topic, IMU_TYPES, "IMU", "--imu-topic", required=True),
                  "mag": pick_topic(topics, mag_topic, MAG_TYPES, "magnetometer", "--mag-topic", required=False),
                  "gt": pick_topic(topics, gt_topic, GT_TYPES, "ground truth", "--gt-topic", required=False)}
        rows: dict[str, list] = {k: [] for k in chosen}
        wanted = {topic: kind for kind, topic in chosen.items() if topic is not None}
        connections = [c for c in reader.connections if c.topic in wanted]
        for connection, log_time, raw in reader.messages(connections=connections):
            kind = wanted[connection.topic]
            message = reader.deserialize(raw, connection.msgtype)
            t = _stamp_s(message, log_time)
            if kind == "imu":
                q = message.orientation
                has_orientation = message.orientation_covariance[0] != -1 and any((q.w, q.x, q.y, q.z))
                rows[kind].append([t, *_xyz(message.angular_velocity), *_xyz(message.linear_acceleration),
                                   *((q.w, q.x, q.y, q.z) if has_orientation else (np.nan,) * 4)])
            elif kind == "mag":
                rows[kind].append([t, *(TESLA_TO_UT * np.array(_xyz(message.magnetic_field)))])
            else:
                pose = _pose(message)
                o = pose.orientation
                rows[kind].append([t, *_xyz(pose.position), o.w, o.x, o.y, o.z])
    finally:
        reader.close()
    imu = _by_time(rows["imu"], 11)
    if len(imu) < 2:
        raise BagError(f"{src}: topic {chosen['imu']} holds {len(imu)} messages")
    quat = imu[:, 7:11]
    out = {"t_s": imu[:, 0], "gyro_radps": imu[:, 1:4], "acc_mps2": imu[:, 4:7],
           "quat_wxyz": quat if np.isfinite(quat).all() else None, "mag_uT": None,
           "gt_t_s": None, "gt_pos_m": None, "gt_quat_wxyz": None, "topics": chosen}
    if rows["mag"]:
        mag = _by_time(rows["mag"], 4)
        out["mag_uT"] = interpolate(mag[:, 0], mag[:, 1:4], out["t_s"])
    if rows["gt"]:
        gt = _by_time(rows["gt"], 8)
        out["gt_t_s"], out["gt_pos_m"], out["gt_quat_wxyz"] = gt[:, 0], gt[:, 1:4], gt[:, 4:8]
    log.info("read %d IMU samples from %s%s%s", len(imu), chosen["imu"],
             f", magnetometer {chosen['mag']}" if rows["mag"] else "", f", ground truth {chosen['gt']} ({len(rows['gt'])} poses)"
             if rows["gt"] else "")
    return out
