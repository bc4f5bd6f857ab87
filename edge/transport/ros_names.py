"""ROS 2 names as rmw_zenoh keys them: the ``[ros2]`` settings that name the node, topics
and frames, resolution against a namespace, and mangling.

Kept apart from ``edge.transport.ros2`` so that the configuration checks them without the
ros2 extra, and so that transport takes its settings from here rather than from the daemon.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Ros2Config:
    enabled: bool = False
    domain_id: int = 0
    namespace: str = ""
    node: str = "neurit_edge"
    odom_topic: str = "odom"
    tf: bool = True
    tf_topic: str = "/tf"
    imu: bool = False
    imu_topic: str = "imu/data"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    imu_frame: str = "imu_link"


def fully_qualified(namespace: str, name: str) -> str:
    """A topic name resolved against the node's namespace: absolute names stay as they are."""
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}" if namespace.strip("/") else f"/{name}"


def mangle(name: str) -> str:
    """``/`` -> ``%`` (a key expression's chunks cannot hold a slash); ``%`` alone for an empty name."""
    return name.replace("/", "%") if name and name != "/" else "%"
