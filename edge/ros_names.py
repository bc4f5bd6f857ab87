"""ROS 2 names as rmw_zenoh keys them: resolution against a namespace, and mangling.

Kept apart from ``edge.ros2`` so that the configuration checks them without the ros2 extra.
"""
from __future__ import annotations


def fully_qualified(namespace: str, name: str) -> str:
    """A topic name resolved against the node's namespace: absolute names stay as they are."""
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}" if namespace.strip("/") else f"/{name}"


def mangle(name: str) -> str:
    """``/`` -> ``%`` (a key expression's chunks cannot hold a slash); ``%`` alone for an empty name."""
    return name.replace("/", "%") if name and name != "/" else "%"
