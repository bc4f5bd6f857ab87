"""ROS 2 over Zenoh, in the wire format of ROS 2's Zenoh middleware, rmw_zenoh.

With ``[ros2] enabled``, the daemon's Zenoh session also appears to a ROS 2 graph as one
node publishing ``nav_msgs/msg/Odometry`` (``odom`` -> ``base_link``), the same transform
on ``/tf`` (``tf2_msgs/msg/TFMessage``), the IMU's mount (``base_link`` -> ``imu_link``) once
on ``/tf_static`` and, optionally, the raw ``sensor_msgs/msg/Imu``.
What rmw_zenoh specifies (``ros2/rmw_zenoh`` ``docs/design.md``), and what this module does:

- Data key expression: ``<domain_id>/<fully qualified topic, no leading slash>/<DDS type
  name>/<type hash>``, e.g. ``0/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc9...``.
- Payload: the message in CDR (little-endian, the 4-byte encapsulation header first).
- Attachment on every put: the publisher's sequence number (int64 LE), the source time in
  ns since the UNIX epoch (int64 LE), the GID's length (one byte, 16) and the 16-byte GID.
  rmw_zenoh derives its GIDs from an XXH3 hash of the entity's token; any 16 bytes unique to
  the publisher serve, and ours are the first 16 bytes of the token's SHA-256.
- Transient-local durability (``/tf_static``): what rmw_zenoh's publisher declares for it, a
  Zenoh advanced publisher with a cache of ``depth`` samples, publisher detection and
  sporadic heartbeats every 0.5 s; a late subscriber's history query gets the cached sample.
- Liveliness tokens, under the hermetic prefix ``@ros2_lv``, that put the node and its
  publishers in ``ros2 node list`` and ``ros2 topic list``:
  ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>`` and
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>``,
  names mangled (``/`` -> ``%``, ``%`` alone for an empty one), the QoS as
  ``reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns``
  with every policy we set written out (empty fields are rmw_zenoh's defaults: infinite).

Types and their RIHS01 hashes (REP 2016) come from ``rosbags``' ROS 2 Jazzy type store,
which also serialises the messages (the odometry, /tf and IMU ones once, as the pre-built
layouts ``PoseEncoder`` and ``ImuEncoder`` pack the numbers of each into); ``std_msgs/msg/String`` hashes to the value in
rmw_zenoh's design document. ``rosbags`` is the ``ros2`` extra: a board without ROS never
imports this module.

Conventions (REP 103, REP 105): the odometry frame is the navigation frame the model's
velocities are in (origin where tracking started); the pose is planar (z = 0, orientation
the body's yaw); the twist is in the child frame: forward and lateral velocity, and the
IMU's angular rate turned into the body frame. Covariances come from the bundle's covariance
model (``edge.tracking.uncertainty``); what the odometry does not estimate (z, roll, pitch and their
rates) has variance ``UNOBSERVED_VARIANCE``. The IMU message is the device's own: its frame,
its orientation (``orientation_covariance`` from the device class, ``-1`` in element 0 when
the stream has no orientation), rates and specific force in SI units (REP 145), their
covariances the device class's white noise at the sample rate (``firmware_io.device_class``).
"""
from __future__ import annotations

import functools
import hashlib
import logging
import math
import struct
import time

from dataclasses import dataclass

import numpy as np
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_typestore

from edge.tracking.highrate import HighRatePose, OdometryState
from edge.tracking.pipeline import WindowResult
from edge.transport.ros_names import ImuMount, Ros2Config, fully_qualified, mangle
from edge.transport.sink import Sink
from edge.tracking.uncertainty import CovarianceModel
from edge.transport.cdr_layout import CdrLayout
from firmware_io.device_class import ORIENTATION_STD_RAD, acc_variance_m2ps4, gyro_variance_rad2ps2

log = logging.getLogger(__name__)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
ROS_DISTRO = "jazzy"
ODOMETRY, TF_MESSAGE, IMU = "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/Imu"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
LIVELINESS_PREFIX = "@ros2_lv"
UNOBSERVED_VARIANCE = 1e6
GID_BYTES = 16

# rmw_qos_*_policy_e values
RELIABLE, TRANSIENT_LOCAL, VOLATILE, KEEP_LAST = 1, 1, 2, 1
DURABILITY_NAMES = {TRANSIENT_LOCAL: "transient_local", VOLATILE: "volatile"}
HEARTBEAT_S = 0.5  # rmw_zenoh's sample-miss heartbeat for reliable transient-local publishers


@dataclass(frozen=True)
class Offer:
    """What one publisher here offers: its type, reliable, keep-last ``depth`` deep, its
    durability, no deadline, lifespan or lease. The live bridge's liveliness tokens and MCAP's
    channel metadata say the same."""

    ros_type: str
    depth: int
    durability: int = VOLATILE


# Per stream: tf2's broadcasters offer depth 100 on /tf and depth 1, transient local, on /tf_static.
OFFERS = {"odom": Offer(ODOMETRY, 10), "tf": Offer(TF_MESSAGE, 100), "tf_static": Offer(TF_MESSAGE, 1, TRANSIENT_LOCAL),
          "imu": Offer(IMU, 10), "diagnostics": Offer(DIAGNOSTICS, 10)}
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE


_T = TYPESTORE.types


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_``, the name rmw_zenoh keys on."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def type_hash(ros_type: str) -> str:
    return TYPESTORE.hash_rihs01(ros_type)


def topic_key(domain_id: int, topic: str, ros_type: str) -> str:
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def qos_key(depth: int, reliability: int = RELIABLE, durability: int = VOLATILE, history: int = KEEP_LAST) -> str:
    return f"{reliability}:{durability}:{history},{depth}:,:,:,,"


def offered_qos_profiles(offer: Offer) -> str:
    """The ``offered_qos_profiles`` rosbag2 (Jazzy, metadata version 9) writes for a topic, as
    YAML: one publisher's profile, its policies by name."""
    duration = f"\n    sec: {_INFINITE['sec']}\n    nsec: {_INFINITE['nsec']}"
    return (f"- history: keep_last\n  depth: {offer.depth}\n  reliability: reliable\n"
            f"  durability: {DURABILITY_NAMES[offer.durability]}\n"
            f"  deadline:{duration}\n  lifespan:{duration}\n  liveliness: automatic\n  liveliness_lease_duration:{duration}\n"
            "  avoid_ros_namespace_conventions: false\n")


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str) -> str:
    return f"{LIVELINESS_PREFIX}/{domain_id}/{zid}/{node_id}/{node_id}/NN/%/{mangle(namespace)}/{node}"


def publisher_token(domain_id: int, zid: str, node_id: int, entity_id: int, namespace: str, node: str, topic: str,
                    offer: Offer) -> str:
    return (f"{LIVELINESS_PREFIX}/{domain_id}/{zid}/{node_id}/{entity_id}/MP/%/{mangle(namespace)}/{node}/"
            f"{mangle(topic)}/{dds_type_name(offer.ros_type)}/{type_hash(offer.ros_type)}/"
            f"{qos_key(offer.depth, durability=offer.durability)}")


def attachment(sequence: int, source_time_ns: int, gid: bytes) -> bytes:
    return struct.pack("<qqB", sequence, source_time_ns, len(gid)) + gid


def serialize(message, ros_type: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(message, ros_type))


def prepare_serialisers() -> None:
    """Serialise a diagnostics message: rosbags generates a type's serialiser at its first use
    (~40 ms), which would otherwise delay the first status. The per-pose and per-sample types
    are laid out once at start (``PoseEncoder``, ``ImuEncoder``), which does the same for them."""
    serialize(diagnostics_message({}, 0, "neurit_edge"), DIAGNOSTICS)


# Jazzy's default field values in the types written here; rosbags' store keeps none, so its
# .msg text would say "float64 w" where Jazzy's geometry_msgs/Quaternion says "float64 w 1".
JAZZY_DEFAULTS = {"geometry_msgs/Quaternion": {"x": "0", "y": "0", "z": "0", "w": "1"}}


def message_definition(ros_type: str) -> str:
    """The type's ``.msg`` text with its dependencies, as rosbag2 and MCAP's ``ros2msg``
    schemas hold it, Jazzy's default values included."""
    text, _ = TYPESTORE.generate_msgdef(ros_type, ros_version=2)
    lines, section = [], ros_type.replace("/msg/", "/")
    for line in text.split("\n"):
        if line.startswith("MSG: "):
            section = line[len("MSG: "):]
        parts = line.split()
        defaults = JAZZY_DEFAULTS.get(section, {})
        if len(parts) == 2 and parts[1] in defaults:
            line = f"{line} {defaults[parts[1]]}"
        lines.append(line)
    return "\n".join(lines)


def _header(sec: int, nanosec: int, frame_id: str):
    return _T["std_msgs/msg/Header"](stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id)


def _header_at(time_ns: int, frame_id: str):
    return _header(*stamp_parts(time_ns), frame_id)


def _vector(v) -> object:
    return _T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def stamp_parts(time_ns: int) -> tuple[int, int]:
    """A stamp's seconds and nanoseconds, as ``builtin_interfaces/Time`` holds it."""
    return divmod(time_ns, 1_000_000_000)


def _yaw_zw(yaw_rad: float) -> tuple[float, float]:
    """The z and w of the planar yaw's quaternion (x and y are 0)."""
    return math.sin(yaw_rad / 2), math.cos(yaw_rad / 2)


def _diagonal(values) -> np.ndarray:
    return np.diag(np.asarray(values, dtype=np.float64)).reshape(36)


def _flatten(table: dict, prefix: str = "") -> list[tuple[str, str]]:
    pairs = []
    for key, value in table.items():
        name = f"{prefix}{key}"
        pairs += _flatten(value, f"{name}.") if isinstance(value, dict) else [(name, str(value))]
    return pairs


def diagnostics_message(status: dict, time_ns: int, node: str):
    """The daemon's status as one ``diagnostic_msgs/DiagnosticStatus``: every field a key/value
    (nested keys joined by dots); WARN once the model's state was reset, the stream dropped samples or
    another session claims the robot id."""
    pipeline, decoder = status.get("pipeline", {}), status.get("decoder", {})
    rivals = (status.get("robot_id") or {}).get("also_claimed_by") or []
    troubled = pipeline.get("state_resets", 0) or decoder.get("dropped_samples", 0) or rivals
    level = 1 if troubled else 0  # DiagnosticStatus.WARN, .OK (a byte)
    summary = (f"{status.get('windows', 0)} windows, {pipeline.get('state_resets', 0)} state resets, "
               f"{decoder.get('dropped_samples', 0)} samples ({decoder.get('lost_bytes', 0)} bytes) lost"
               + (f"; robot id also claimed by {', '.join(rivals)}" if rivals else ""))
    values = [_T["diagnostic_msgs/msg/KeyValue"](key=k, value=v) for k, v in _flatten(status)]
    entry = _T["diagnostic_msgs/msg/DiagnosticStatus"](level=level, name=node, message=summary, hardware_id="ch110", values=values)
    return _T[DIAGNOSTICS](header=_header_at(time_ns, ""), status=[entry])


def odometry_numbers(state: OdometryState, time_ns: int, covariance: CovarianceModel) -> tuple:
    """What varies in an odometry message, in ``ODOMETRY_KINDS``: the stamp, position, yaw
    quaternion's z and w, the pose's variances, the twist."""
    elapsed, distance, turned = state.extent
    pos_var = float(covariance.position_variance_at(elapsed, distance))
    yaw_var = float(covariance.heading_variance_at(elapsed, turned))
    return (*stamp_parts(time_ns), state.x_m, state.y_m, *_yaw_zw(state.yaw_rad), pos_var, yaw_var, *state.vel_body_mps,
            *state.gyro_body_radps)


ODOMETRY_KINDS = "iI" + "d" * 11


def _odometry(numbers: tuple, odom_frame: str, base_frame: str, covariance: CovarianceModel):
    sec, nanosec, x, y, qz, qw, pos_var, yaw_var, forward, lateral, wx, wy, wz = numbers
    pose = _T["geometry_msgs/msg/Pose"](position=_T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                        orientation=_T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=qz, w=qw))
    twist = _T["geometry_msgs/msg/Twist"](linear=_vector((forward, lateral, 0.0)), angular=_vector((wx, wy, wz)))
    u = UNOBSERVED_VARIANCE
    return _T[ODOMETRY](
        header=_header(sec, nanosec, odom_frame),
        child_frame_id=base_frame,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=_diagonal([pos_var, pos_var, u, u, u, yaw_var])),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=_diagonal([
            covariance.velocity_forward_m2ps2, covariance.velocity_lateral_m2ps2, u, u, u, covariance.yaw_rate_rad2ps2])),
    )


def odometry_message(state: OdometryState, time_ns: int, odom_frame: str, base_frame: str, covariance: CovarianceModel):
    return _odometry(odometry_numbers(state, time_ns, covariance), odom_frame, base_frame, covariance)


def tf_numbers(state: OdometryState, time_ns: int) -> tuple:
    """What varies in a /tf message, in ``TF_KINDS``: the stamp, translation, yaw quaternion's z and w."""
    return (*stamp_parts(time_ns), state.x_m, state.y_m, *_yaw_zw(state.yaw_rad))


TF_KINDS = "iI" + "d" * 4


def _tf(numbers: tuple, odom_frame: str, base_frame: str):
    sec, nanosec, x, y, qz, qw = numbers
    transform = _T["geometry_msgs/msg/Transform"](translation=_vector((x, y, 0.0)),
                                                  rotation=_T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=qz, w=qw))
    stamped = _T["geometry_msgs/msg/TransformStamped"](header=_header(sec, nanosec, odom_frame), child_frame_id=base_frame,
                                                       transform=transform)
    return _T[TF_MESSAGE](transforms=[stamped])


def tf_message(state: OdometryState, time_ns: int, odom_frame: str, base_frame: str):
    return _tf(tf_numbers(state, time_ns), odom_frame, base_frame)


def mount_message(mount: ImuMount, time_ns: int, base_frame: str, imu_frame: str):
    """``base_link`` -> ``imu_link``, /tf_static's one transform."""
    w, x, y, z = (float(v) for v in mount.quat_wxyz)
    transform = _T["geometry_msgs/msg/Transform"](translation=_vector(mount.translation_m),
                                                  rotation=_T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    stamped = _T["geometry_msgs/msg/TransformStamped"](header=_header_at(time_ns, base_frame), child_frame_id=imu_frame,
                                                       transform=transform)
    return _T[TF_MESSAGE](transforms=[stamped])


def imu_message(sample: np.void, time_ns: int, frame_id: str, magnetometer: bool, rate_hz: float = 200.0):
    """One sample of the device as ``sensor_msgs/msg/Imu`` in its own frame (REP 145), the
    rates' and specific force's covariances those of the device class at ``rate_hz``."""
    numbers = imu_numbers(sample["quat_wxyz"].tolist(), sample["gyro_radps"].tolist(), sample["acc_mps2"].tolist(), time_ns)
    return _imu(numbers, frame_id, magnetometer, rate_hz)


def imu_numbers(quat_wxyz: list[float], gyro: list[float], acc: list[float], time_ns: int) -> tuple:
    """What varies in an IMU message: in ``IMU_KINDS``, or in ``IMU_UNORIENTED_KINDS`` for a
    sample without a finite orientation."""
    w, x, y, z = quat_wxyz
    orientation = (x, y, z, w) if math.isfinite(w + x + y + z) else ()
    return (*stamp_parts(time_ns), *orientation, *gyro, *acc)


IMU_KINDS = "iI" + "d" * 10  # the stamp, orientation x y z w, angular rate, specific force
IMU_UNORIENTED_KINDS = "iI" + "d" * 6  # a stream without orientation: the stamp, rate and force


def _imu(numbers: tuple, frame_id: str, magnetometer: bool, rate_hz: float):
    """From ``IMU_KINDS`` numbers, or ``IMU_UNORIENTED_KINDS`` ones: orientation unknown,
    ``-1`` in its covariance's element 0 (REP 145)."""
    sec, nanosec, *rest = numbers
    if len(numbers) == len(IMU_KINDS):
        x, y, z, w = rest[:4]
        orientation = _T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)
        yaw_std = ORIENTATION_STD_RAD["yaw_9axis" if magnetometer else "yaw_6axis"]
        orientation_cov = np.diag([ORIENTATION_STD_RAD["roll"] ** 2, ORIENTATION_STD_RAD["pitch"] ** 2, yaw_std**2]).reshape(9)
    else:
        orientation = _T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
        orientation_cov = np.zeros(9)
        orientation_cov[0] = -1.0
    gyro_cov, acc_cov = _imu_noise(rate_hz)
    return _T[IMU](header=_header(sec, nanosec, frame_id), orientation=orientation, orientation_covariance=orientation_cov,
                   angular_velocity=_vector(rest[-6:-3]), angular_velocity_covariance=gyro_cov,
                   linear_acceleration=_vector(rest[-3:]), linear_acceleration_covariance=acc_cov)


class PoseEncoder:
    """Odometry and /tf messages of one frame pair and covariance model, as CDR bytes from
    pre-built layouts (``edge.transport.cdr_layout``): what ``serialize`` makes of
    ``odometry_message`` and ``tf_message``, at a fraction of the cost."""

    def __init__(self, odom_frame: str, base_frame: str, covariance: CovarianceModel) -> None:
        self.covariance = covariance
        self._odometry = CdrLayout(lambda *n: serialize(_odometry(n, odom_frame, base_frame, covariance), ODOMETRY), ODOMETRY_KINDS)
        self._tf = CdrLayout(lambda *n: serialize(_tf(n, odom_frame, base_frame), TF_MESSAGE), TF_KINDS)

    def odometry(self, state: OdometryState, time_ns: int) -> bytes:
        return self._odometry.pack(odometry_numbers(state, time_ns, self.covariance))

    def tf(self, state: OdometryState, time_ns: int) -> bytes:
        return self._tf.pack(tf_numbers(state, time_ns))


class ImuEncoder:
    """``imu_message`` of every sample of a batch as CDR bytes, from pre-built layouts."""

    def __init__(self, frame_id: str, magnetometer: bool, rate_hz: float) -> None:
        def layout(kinds: str) -> CdrLayout:
            return CdrLayout(lambda *n: serialize(_imu(n, frame_id, magnetometer, rate_hz), IMU), kinds)

        self._oriented, self._unoriented = layout(IMU_KINDS), layout(IMU_UNORIENTED_KINDS)

    def encode(self, samples: np.ndarray, stamps_ns: np.ndarray) -> list[bytes]:
        """One message per sample (``firmware_io.schema``), stamped ``stamps_ns``."""
        # a few column conversions for the batch, then Python floats: numpy's cost is per call
        quats, gyros, accs = samples["quat_wxyz"].tolist(), samples["gyro_radps"].tolist(), samples["acc_mps2"].tolist()
        messages = []
        for quat, gyro, acc, stamp in zip(quats, gyros, accs, stamps_ns.tolist()):
            numbers = imu_numbers(quat, gyro, acc, stamp)
            messages.append((self._oriented if len(numbers) == len(IMU_KINDS) else self._unoriented).pack(numbers))
        return messages


@functools.lru_cache(maxsize=8)
def _imu_noise(rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The gyroscope's and accelerometer's covariance matrices (row-major 9) at ``rate_hz``."""
    return (np.diag([gyro_variance_rad2ps2(rate_hz)] * 3).reshape(9), np.diag([acc_variance_m2ps4(rate_hz)] * 3).reshape(9))


class _RosPublisher:
    """One rmw_zenoh publisher: its key, its liveliness token, its sequence and GID."""

    def __init__(self, session: zenoh.Session, names: Ros2Config, zid: str, entity_id: int, topic: str, offer: Offer) -> None:
        self.topic = fully_qualified(names.namespace, topic)
        self.key = topic_key(names.domain_id, self.topic, offer.ros_type)
        self.token_key = publisher_token(names.domain_id, zid, 0, entity_id, names.namespace, names.node, self.topic, offer)
        self.gid = hashlib.sha256(self.token_key.encode()).digest()[:GID_BYTES]
        if offer.durability == TRANSIENT_LOCAL:
            self._publisher = zenoh.ext.declare_advanced_publisher(
                session, self.key, congestion_control=zenoh.CongestionControl.DROP, cache=zenoh.ext.CacheConfig(offer.depth),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=HEARTBEAT_S), publisher_detection=True)
        else:
            self._publisher = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP)
        self._token = session.liveliness().declare_token(self.token_key)
        self._sequence = 0

    def put(self, cdr: bytes, time_ns: int) -> None:
        """A message already in CDR, its source time ``time_ns``."""
        self._sequence += 1
        self._publisher.put(cdr, attachment=attachment(self._sequence, time_ns, self.gid))

    def close(self) -> None:
        for entity in (self._token, self._publisher):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)


class OdometrySink(Sink):
    """A sink of ROS odometry: each window's last pose, unless ``window_odometry`` is off
    (high-rate odometry then publishes the poses between windows), and each pose between."""

    window_odometry = True

    def window(self, result: WindowResult, stamp_ns: int) -> None:
        if self.window_odometry:
            self.odometry_state(OdometryState.from_window(result), stamp_ns)

    def odometry(self, pose: HighRatePose, stamp_ns: int) -> None:
        self.odometry_state(pose.state, stamp_ns)

    def odometry_state(self, state: OdometryState, stamp_ns: int) -> None:
        raise NotImplementedError


class Ros2Bridge(OdometrySink):
    """The daemon's poses (and, if asked, its IMU samples) as a ROS 2 node on a Zenoh session."""

    def __init__(self, session: zenoh.Session, config: Ros2Config, covariance: CovarianceModel, magnetometer: bool = True,
                 window_odometry: bool = True, rate_hz: float = 200.0, mount: ImuMount = ImuMount()) -> None:
        """``window_odometry``: each window's last pose as odometry; off where high-rate
        odometry publishes the poses between windows instead. ``rate_hz``: the device's.
        ``mount`` goes out on /tf_static where ``config.tf`` is on, stamped now."""
        self.config = config
        self.window_odometry = window_odometry
        prepare_serialisers()
        self.poses = PoseEncoder(config.odom_frame, config.base_frame, covariance)
        self.imu_encoder = ImuEncoder(config.imu_frame, magnetometer, rate_hz) if config.imu else None
        zid = str(session.info.zid())
        self.node_token_key = node_token(config.domain_id, zid, 0, config.namespace, config.node)
        self._node_token = session.liveliness().declare_token(self.node_token_key)
        self.odometry_publisher = _RosPublisher(session, config, zid, 1, config.odom_topic, OFFERS["odom"])
        self.tf_publisher = _RosPublisher(session, config, zid, 2, config.tf_topic, OFFERS["tf"]) if config.tf else None
        self.imu_publisher = _RosPublisher(session, config, zid, 3, config.imu_topic, OFFERS["imu"]) if config.imu else None
        self.tf_static_publisher = (_RosPublisher(session, config, zid, 4, config.tf_static_topic, OFFERS["tf_static"])
                                    if config.tf else None)
        self.publishers = [p for p in (self.odometry_publisher, self.tf_publisher, self.imu_publisher, self.tf_static_publisher)
                           if p is not None]
        if self.tf_static_publisher is not None:
            now_ns = time.time_ns()
            self.tf_static_publisher.put(serialize(mount_message(mount, now_ns, config.base_frame, config.imu_frame), TF_MESSAGE), now_ns)

    def odometry_state(self, state: OdometryState, stamp_ns: int) -> None:
        self.odometry_publisher.put(self.poses.odometry(state, stamp_ns), stamp_ns)
        if self.tf_publisher is not None:
            self.tf_publisher.put(self.poses.tf(state, stamp_ns), stamp_ns)

    def imu(self, samples: np.ndarray, stamps_ns: np.ndarray) -> None:
        if self.imu_publisher is None:
            return
        for cdr, stamp in zip(self.imu_encoder.encode(samples, stamps_ns), stamps_ns.tolist()):
            self.imu_publisher.put(cdr, stamp)

    def close(self) -> None:
        for publisher in self.publishers:
            publisher.close()
        try:
            self._node_token.undeclare()
        except zenoh.ZError as exc:
            log.debug("undeclare: %s", exc)
