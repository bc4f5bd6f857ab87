"""``neurit-edge watch --foxglove``: the robots' poses as a Foxglove WebSocket server.

``watch`` hands every valid message it receives to ``FoxgloveView.show``, which logs it on
the server (``foxglove-sdk``, the ``view`` extra) so that Foxglove, opened on
``ws://HOST:PORT``, shows the robot move. Per robot id ``R``, channels appear with its first
message:

- ``/neurit/R/pose`` (``foxglove.PoseInFrame``): the pose per window;
- ``/neurit/R/odom`` (``foxglove.Odometry``): the high-rate odometry (``edge.tracking.highrate``),
  twist in the body frame, covariance zero ("unknown": it lives in the ROS 2 messages);
- ``/neurit/R/trajectory`` (``foxglove.PosesInFrame``): the trajectory so far, from the
  tracks, every ``TRAJECTORY_EVERY``-th sample, the newest ``MAX_TRAJECTORY_POSES`` kept;
- ``/tf`` (``foxglove.FrameTransforms``): ``R/odom`` -> ``R/base_link`` at every pose;
- ``/neurit/R/status`` (JSON): the daemon's status as it publishes it.

Frames are named per robot (``R/odom``, ``R/base_link``) so that several robots share one
view; pick ``R/odom`` as the 3D panel's display frame. Times are the device clock.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque

import foxglove
import foxglove.channels
from foxglove.messages import (FrameTransform, FrameTransforms, Odometry, Pose, PoseInFrame, PosesInFrame, Quaternion, Timestamp,
                               Vector3)

log = logging.getLogger(__name__)

TRAJECTORY_EVERY = 10  # 20 Hz of a 200 Hz track
MAX_TRAJECTORY_POSES = 36_000  # 30 minutes at 20 Hz


def _timestamp(t_s: float):
    sec = math.floor(t_s)
    return Timestamp(sec=int(sec), nsec=int(round((t_s - sec) * 1e9)) % 1_000_000_000)


def _pose(x: float, y: float, yaw: float):
    return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


class FoxgloveView:
    def __init__(self, host: str = "127.0.0.1", port: int = 8765) -> None:
        self.server = foxglove.start_server(name="neurit-edge", host=host, port=port)
        self.port = self.server.port
        self._channels: dict[str, object] = {}
        self._trajectories: dict[str, deque] = {}
        log.info("Foxglove: open ws://%s:%d (display frame <robot>/odom)", host, self.port)

    def show(self, message: dict) -> None:
        """Log one valid ``neurit.*`` message on its robot's channels."""
        robot, schema = message["robot"], message["schema"]
        if schema.startswith("neurit.pose/"):
            self._pose(robot, message)
        elif schema.startswith("neurit.odom/"):
            self._odom(robot, message)
        elif schema.startswith("neurit.track/"):
            self._track(robot, message)
        elif schema.startswith("neurit.status/"):
            self._channel(f"/neurit/{robot}/status", None).log(message, log_time=time.time_ns())

    def close(self) -> None:
        self.server.stop()

    def _channel(self, topic: str, kind: str | None):
        """The channel for ``topic``, made on first use: a typed one, or schemaless JSON."""
        if topic not in self._channels:
            self._channels[topic] = getattr(foxglove.channels, kind)(topic) if kind else foxglove.Channel(topic, message_encoding="json")
        return self._channels[topic]

    def _transform(self, robot: str, t_s: float, x: float, y: float, yaw: float) -> None:
        transform = FrameTransform(timestamp=_timestamp(t_s), parent_frame_id=f"{robot}/odom", child_frame_id=f"{robot}/base_link",
                                   translation=Vector3(x=x, y=y, z=0.0),
                                   rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        self._channel("/tf", "FrameTransformsChannel").log(FrameTransforms(transforms=[transform]), log_time=int(t_s * 1e9))

    def _pose(self, robot: str, m: dict) -> None:
        pose = PoseInFrame(timestamp=_timestamp(m["t"]), frame_id=f"{robot}/odom", pose=_pose(m["x"], m["y"], m["heading"]))
        self._channel(f"/neurit/{robot}/pose", "PoseInFrameChannel").log(pose, log_time=int(m["t"] * 1e9))
        if f"/neurit/{robot}/odom" not in self._channels:  # without high-rate odometry, the window poses move the frame
            self._transform(robot, m["t"], m["x"], m["y"], m["heading"])

    def _odom(self, robot: str, m: dict) -> None:
        odom = Odometry(timestamp=_timestamp(m["t"]), frame_id=f"{robot}/odom", body_frame_id=f"{robot}/base_link",
                        pose=_pose(m["x"], m["y"], m["heading"]), linear_velocity=Vector3(x=m["forward"], y=m["lateral"], z=0.0),
                        angular_velocity=Vector3(x=0.0, y=0.0, z=m["yaw_rate"]))
        self._channel(f"/neurit/{robot}/odom", "OdometryChannel").log(odom, log_time=int(m["t"] * 1e9))
        self._transform(robot, m["t"], m["x"], m["y"], m["heading"])

    def _track(self, robot: str, m: dict) -> None:
        trajectory = self._trajectories.setdefault(robot, deque(maxlen=MAX_TRAJECTORY_POSES))
        for i in range(0, len(m["t"]), TRAJECTORY_EVERY):
            trajectory.append(_pose(m["x"][i], m["y"][i], m["heading"][i]))
        poses = PosesInFrame(timestamp=_timestamp(m["t"][-1]), frame_id=f"{robot}/odom", poses=list(trajectory))
        self._channel(f"/neurit/{robot}/trajectory", "PosesInFrameChannel").log(poses, log_time=int(m["t"][-1] * 1e9))
