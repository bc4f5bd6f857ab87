"""Where the daemon's output goes: one protocol for Zenoh, ROS 2, MCAP and the records.

The daemon hands every sink the same five things, in the order they happen; a sink takes
what it carries and ignores the rest (the defaults here do nothing):

- ``window``: a window's poses, stamped with the wall-clock time of its last sample;
- ``odometry``: a pose between windows (high-rate odometry), stamped likewise;
- ``imu``: the decoded samples as they go out, one stamp each;
- ``status``: the daemon's status, stamped with the time it was taken;
- ``close``: at stop, after everything else, in the reverse of the order they were opened.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # a sink needs the result types, not the pipeline
    from edge.tracking.highrate import HighRatePose
    from edge.tracking.pipeline import WindowResult
    from edge.transport.publish import Status


class Sink:
    def window(self, result: WindowResult, stamp_ns: int) -> None:
        """A finished window."""

    def odometry(self, pose: HighRatePose, stamp_ns: int) -> None:
        """A pose between windows."""

    def imu(self, samples: np.ndarray, stamps_ns: np.ndarray) -> None:
        """Decoded samples (``firmware_io.schema``), as they go out."""

    def status(self, status: Status, stamp_ns: int) -> None:
        """The daemon's status."""

    def close(self) -> None:
        """Flush and release; nothing is handed on after it."""
