"""ROS 2 names as rmw_zenoh keys them: the ``[ros2]`` settings that name the node, topics
and frames, resolution against a namespace, and mangling.

Kept apart from ``edge.transport.ros2`` so that the configuration checks them without the
ros2 extra, and so that transport takes its settings from here rather than from the daemon.
"""
from __future__ import annotations

from dataclasses import dataclass, field


def _key(default, help: str, **limits):
    """A key of ``[ros2]``, declared as ``edge.service.config.setting`` declares the others."""
    return field(default=default, metadata={"help": help, **limits})


@dataclass
class Ros2Config:
    """ROS 2 over Zenoh as rmw_zenoh speaks it (edge.transport.ros2; the ros2 extra)."""

    enabled: bool = _key(False, "publish odometry (and tf, the IMU) as ROS 2 messages")
    domain_id: int = _key(0, "ROS_DOMAIN_ID", bounds=(0, 232))
    namespace: str = _key("", 'e.g. "/robot1"')
    node: str = _key("neurit_edge", "the node's name")
    odom_topic: str = _key("odom", "nav_msgs/msg/Odometry; relative names resolve in the namespace")
    tf: bool = _key(True, "also the odom -> base_link transform ...")
    tf_topic: str = _key("/tf", "... on this topic (tf2_msgs/msg/TFMessage)")
    tf_static_topic: str = _key("/tf_static", "... and base_link -> imu_link ([imu_mount]) on this one, transient local")
    imu: bool = _key(False, "also every raw sample as sensor_msgs/msg/Imu ...")
    imu_topic: str = _key("imu/data", "... on this topic")
    odom_frame: str = _key("odom", "the odometry's frame")
    base_frame: str = _key("base_link", "the body's frame")
    imu_frame: str = _key("imu_link", "the IMU's frame")


@dataclass(frozen=True)
class ImuMount:
    """Where the IMU sits on the body: ``imu_link`` in ``base_link``, as a URDF joint."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # sensor -> body


def fully_qualified(namespace: str, name: str) -> str:
    """A topic name resolved against the node's namespace: absolute names stay as they are."""
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}" if namespace.strip("/") else f"/{name}"


def mangle(name: str) -> str:
    """``/`` -> ``%`` (a key expression's chunks cannot hold a slash); ``%`` alone for an empty name."""
    return name.replace("/", "%") if name and name != "/" else "%"
