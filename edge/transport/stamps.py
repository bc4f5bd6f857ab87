"""Wall-clock stamps for samples timed by the device, for ROS messages and MCAP records.

A ROS stamp is wall-clock time, but samples are timed by the device's clock and arrive in
batches (a serial read holds several frames, all received at once), so the arrival time
would give several samples, and several 50 Hz poses, one stamp. Instead each sample is
stamped ``device time + offset``, the offset tracking the least ``wall arrival - device
time`` seen over the last ``window_s``: the sample that waited least on its way in. Stamps
are then distinct and as evenly spaced as the device clock. They never go back: when a
batch that waited less lowers the estimate, the offset follows at ``SLEW`` (5 ms a second,
far less than a sample interval between two batches); when the estimate rises it follows at
once. A jump of more than ``JUMP_NS`` (the device restarted, or its clock was reset) starts
afresh. Every stream (IMU, odometry, tf) is stamped with the same offset.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np

JUMP_NS = 1_000_000_000
SLEW = 0.005  # s of offset per s


class SampleStamps:
    def __init__(self, window_s: float = 10.0) -> None:
        self.window_s = window_s
        self.wall_minus_monotonic_ns = time.time_ns() - time.monotonic_ns()
        # (host monotonic s, wall - device ns) of the batches in the window that may still be
        # its least: each later than the one before and with a larger offset, the least first
        self._offsets: deque[tuple[float, int]] = deque()
        self.offset_ns: int | None = None
        self._updated_s = 0.0

    def observe(self, t_s: np.ndarray, host_t_s: np.ndarray) -> None:
        """A batch of samples: their device times and host monotonic arrival times (s)."""
        if not len(t_s):
            return
        # a batch of a few samples, 50 times a second: in Python floats (round half to even, as numpy's)
        hosts, devices = np.asarray(host_t_s).tolist(), np.asarray(t_s).tolist()
        now = float(hosts[-1])
        newest = min(round((h - t) * 1e9) for h, t in zip(hosts, devices)) + self.wall_minus_monotonic_ns
        if self.offset_ns is None or abs(newest - self.offset_ns) > JUMP_NS:
            self._offsets = deque([(now, newest)])
            self.offset_ns = newest
            self._updated_s = now
            return
        while self._offsets and self._offsets[-1][1] >= newest:
            self._offsets.pop()  # never the least again: this batch is later and waited less
        self._offsets.append((now, newest))
        while self._offsets[0][0] < now - self.window_s:
            self._offsets.popleft()
        least = self._offsets[0][1]
        if least >= self.offset_ns:
            self.offset_ns = least
        else:
            self.offset_ns = max(least, self.offset_ns - int(SLEW * (now - self._updated_s) * 1e9))
        self._updated_s = now

    def stamp_ns(self, t_s) -> np.ndarray:
        """Wall-clock ns of device times (a scalar or an array)."""
        if isinstance(t_s, float):  # the 50 Hz odometry's one pose: no array round trip
            return round(t_s * 1e9) + self.offset_ns
        return np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64) + self.offset_ns
