"""``neurit-edge watch --foxglove``: the robots' poses as a Foxglove WebSocket server.

``watch`` hands every valid message it receives to ``FoxgloveView.show``, which logs it on
the server (``foxglove-sdk``, the ``view`` extra) so that Foxglove, opened on
``ws://HOST:PORT``, shows the robot move. Clients offering the protocol's old name
(``foxglove.websocket.v1``) or the SDK's (``foxglove.sdk.v1``) both connect
(``edge.transport.foxglove_protocols``). Per robot id ``R``, channels appear with its first
message:

- ``/neurit/R/pose`` (``foxglove.PoseInFrame``): the pose per window;
- ``/neurit/R/odom`` (``foxglove.Odometry``): the high-rate odometry (``edge.tracking.highrate``),
  twist in the body frame, covariance zero ("unknown": it lives in the ROS 2 messages);
- ``/neurit/R/trajectory`` (``foxglove.PosesInFrame``): the trajectory so far, from the
  tracks, every ``TRAJECTORY_EVERY``-th sample, the newest ``MAX_TRAJECTORY_POSES`` kept;
- ``/tf`` (``foxglove.FrameTransforms``): ``R/odom`` -> ``R/base_link`` at every pose;
- ``/neurit/R/status`` (JSON): the daemon's status as it publishes it.

Frames are the ROS 2 bridge's (``ros2.odom_frame`` and ``ros2.base_frame``: ``odom``,
``base_link``) when the watcher follows one robot (``--robot``), and prefixed by the robot id
(``R/odom``, ``R/base_link``) when it shows them all, so that several robots share one view;
pick the odometry frame as the 3D panel's display frame. Stamps are wall-clock time, as the
daemon's ROS 2 and MCAP messages and its status are: each robot's device times plus the
least ``receipt - device time`` seen (``edge.transport.stamps``), so that one timeline holds
poses, odometry, transforms and status.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque

import foxglove
import foxglove.channels
import numpy as np
from foxglove.messages import (FrameTransform, FrameTransforms, Odometry, Pose, PoseInFrame, PosesInFrame, Quaternion, Timestamp,
                               Vector3)

from edge.transport.foxglove_protocols import SubprotocolFront
from edge.transport.stamps import SampleStamps
from edge.transport.ros_names import Ros2Config

log = logging.getLogger(__name__)

TRAJECTORY_EVERY = 10  # 20 Hz of a 200 Hz track
MAX_TRAJECTORY_POSES = 36_000  # 30 minutes at 20 Hz


def _timestamp(time_ns: int):
    return Timestamp(sec=time_ns // 1_000_000_000, nsec=time_ns % 1_000_000_000)


def _pose(x: float, y: float, yaw: float):
    return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


class FoxgloveView:
    def __init__(self, host: str = "127.0.0.1", port: int = 8765, one_robot: bool = False) -> None:
        """``one_robot``: the watcher follows one robot, whose frames are then named as in ROS 2."""
        # The SDK's server on loopback; clients come in through the front, under either protocol name.
        self.server = foxglove.start_server(name="neurit-edge", host="127.0.0.1", port=0)
        self.front = SubprotocolFront(host, port, self.server.port)
        self.port = self.front.port
        self.one_robot = one_robot
        names = Ros2Config()
        self._odom_frame, self._base_frame = names.odom_frame, names.base_frame
        self._channels: dict[str, object] = {}
        self._trajectories: dict[str, deque] = {}
        self._stamps: dict[str, SampleStamps] = {}
        log.info("Foxglove: open ws://%s:%d (display frame %s)", host, self.port,
                 self._odom_frame if one_robot else f"<robot>/{self._odom_frame}")

    def frames(self, robot: str) -> tuple[str, str]:
        """The odometry and body frames of ``robot``."""
        if self.one_robot:
            return self._odom_frame, self._base_frame
        return f"{robot}/{self._odom_frame}", f"{robot}/{self._base_frame}"

    def _stamp_ns(self, robot: str, t_s: float, received_s: float) -> int:
        """Wall-clock ns of ``robot``'s device time ``t_s``, received at ``received_s``."""
        stamps = self._stamps.setdefault(robot, SampleStamps())
        stamps.observe(np.array([t_s]), np.array([received_s]))
        return int(stamps.stamp_ns(float(t_s)))

    def show(self, message: dict, received_s: float | None = None) -> None:
        """Log one valid ``neurit.*`` message on its robot's channels; ``received_s`` is when
        it came (monotonic s; default now), which its wall-clock stamp is reckoned from."""
        robot, schema = message["robot"], message["schema"]
        received_s = time.monotonic() if received_s is None else received_s
        if schema.startswith("neurit.pose/"):
            self._pose(robot, message, received_s)
        elif schema.startswith("neurit.odom/"):
            self._odom(robot, message, received_s)
        elif schema.startswith("neurit.track/"):
            self._track(robot, message, received_s)
        elif schema.startswith("neurit.status/"):
            self._channel(f"/neurit/{robot}/status", None).log(message, log_time=time.time_ns())

    def close(self) -> None:
        self.front.close()
        self.server.stop()

    def _channel(self, topic: str, kind: str | None):
        """The channel for ``topic``, made on first use: a typed one, or schemaless JSON."""
        if topic not in self._channels:
            self._channels[topic] = getattr(foxglove.channels, kind)(topic) if kind else foxglove.Channel(topic, message_encoding="json")
        return self._channels[topic]

    def _transform(self, robot: str, stamp_ns: int, x: float, y: float, yaw: float) -> None:
        odom_frame, base_frame = self.frames(robot)
        transform = FrameTransform(timestamp=_timestamp(stamp_ns), parent_frame_id=odom_frame, child_frame_id=base_frame,
                                   translation=Vector3(x=x, y=y, z=0.0),
                                   rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        self._channel("/tf", "FrameTransformsChannel").log(FrameTransforms(transforms=[transform]), log_time=stamp_ns)

    def _pose(self, robot: str, m: dict, received_s: float) -> None:
        stamp_ns = self._stamp_ns(robot, m["t"], received_s)
        pose = PoseInFrame(timestamp=_timestamp(stamp_ns), frame_id=self.frames(robot)[0], pose=_pose(m["x"], m["y"], m["heading"]))
        self._channel(f"/neurit/{robot}/pose", "PoseInFrameChannel").log(pose, log_time=stamp_ns)
        if f"/neurit/{robot}/odom" not in self._channels:  # without high-rate odometry, the window poses move the frame
            self._transform(robot, stamp_ns, m["x"], m["y"], m["heading"])

    def _odom(self, robot: str, m: dict, received_s: float) -> None:
        stamp_ns = self._stamp_ns(robot, m["t"], received_s)
        odom_frame, base_frame = self.frames(robot)
        odom = Odometry(timestamp=_timestamp(stamp_ns), frame_id=odom_frame, body_frame_id=base_frame,
                        pose=_pose(m["x"], m["y"], m["heading"]), linear_velocity=Vector3(x=m["forward"], y=m["lateral"], z=0.0),
                        angular_velocity=Vector3(x=0.0, y=0.0, z=m["yaw_rate"]))
        self._channel(f"/neurit/{robot}/odom", "OdometryChannel").log(odom, log_time=stamp_ns)
        self._transform(robot, stamp_ns, m["x"], m["y"], m["heading"])

    def _track(self, robot: str, m: dict, received_s: float) -> None:
        trajectory = self._trajectories.setdefault(robot, deque(maxlen=MAX_TRAJECTORY_POSES))
        for i in range(0, len(m["t"]), TRAJECTORY_EVERY):
            trajectory.append(_pose(m["x"][i], m["y"][i], m["heading"][i]))
        stamp_ns = self._stamp_ns(robot, m["t"][-1], received_s)
        poses = PosesInFrame(timestamp=_timestamp(stamp_ns), frame_id=self.frames(robot)[0], poses=list(trajectory))
        self._channel(f"/neurit/{robot}/trajectory", "PosesInFrameChannel").log(poses, log_time=stamp_ns)
