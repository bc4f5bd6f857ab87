"""Odometry at the rate a controller wants, between the model's 1 s windows.

The model's velocities for a window exist only once the window is complete, so a pose
published per window is a 1 Hz staircase. Between windows this module propagates the pose
at every sample from what is known then: the latest window's velocity in the body frame
(the mean over its last ``VELOCITY_AVERAGE_S``), turned into the navigation frame by the
body's current yaw from the device orientation, so a turning robot's propagated path turns
with it. Every ``sample_rate / rate`` samples it emits a pose.

When the next window's velocities arrive, the track is re-based on the window's pose at the
window's last sample and the samples propagated since are propagated again from there. The
pose a consumer last saw and the re-based one differ by the *correction*; it is not applied
at once (a jump) but faded out linearly over ``blend_s``: the emitted pose is the re-based
propagation plus what is left of the correction. ``largest_step_m`` is the largest change
of the correction between two emitted poses.

Conventions as ``edge.trajectory``: navigation frame, metres, radians, device time in s;
twist in the body frame (forward, lateral).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.pipeline import IDENTITY_QUAT, WindowResult
from edge.trajectory import body_yaw_rad
from edge.uncertainty import Extent, extent_along
from firmware_io.rotations import quat_rotate, rotate_planar

VELOCITY_AVERAGE_S = 0.1


@dataclass(frozen=True)
class OdometryState:
    """The pose and twist one odometry message carries, in SI units: a window's last sample
    (``from_window``) or a pose between windows (``HighRatePose.state``)."""

    x_m: float
    y_m: float
    yaw_rad: float
    vel_body_mps: tuple[float, float]  # forward, lateral
    gyro_body_radps: tuple[float, float, float]
    extent: np.ndarray  # (3,) elapsed_s, distance_m, turned_rad

    @classmethod
    def from_window(cls, result: WindowResult, index: int = -1) -> "OdometryState":
        yaw = float(result.heading_rad[index])
        forward, lateral = rotate_planar(result.vel_mps[index], -yaw)
        return cls(float(result.pos_m[index, 0]), float(result.pos_m[index, 1]), yaw, (float(forward), float(lateral)),
                   tuple(float(g) for g in result.gyro_body_radps[index]), np.asarray(result.extent[index]))


@dataclass(frozen=True)
class HighRatePose:
    t_s: float
    arrival_s: float  # host monotonic arrival of the sample (NaN offline)
    state: OdometryState
    correction_m: float  # what is left of the last correction, m


class HighRateOdometry:
    def __init__(self, rate_hz: float, sample_rate_hz: float, blend_s: float = 0.5,
                 mount_quat_bs: np.ndarray = IDENTITY_QUAT) -> None:
        self.every = max(1, int(round(sample_rate_hz / rate_hz)))
        self.blend_s = blend_s
        self.mount_quat_bs = np.asarray(mount_quat_bs, dtype=np.float64)
        self._mounted = not np.array_equal(self.mount_quat_bs, IDENTITY_QUAT)
        self.largest_step_m = 0.0
        self._vel_body = np.zeros(2)
        self._base_t: float | None = None  # the last window's end: where propagation starts
        self._base_pos = np.zeros(2)
        self._base_extent: Extent | None = None
        # Samples since the last window's end: (t_s, yaw_rad), so that a new window re-propagates them.
        self._since_t: list[float] = []
        self._since_yaw: list[float] = []
        self._pos = np.zeros(2)  # propagated from the base through them
        self._count = 0
        self._correction = np.zeros(2)
        self._correction_t = 0.0
        self._last_emitted: np.ndarray | None = None
        self._last_correction = np.zeros(2)

    def samples_to_pose(self) -> int:
        """How many more samples until the next pose is due."""
        return self.every - self._count % self.every

    def push(self, samples: np.ndarray) -> list[HighRatePose]:
        """Propagate over these samples; the poses due among them."""
        if not len(samples):
            return []
        t = samples["t_s"].tolist()
        if self._base_t is None:  # before the first window: at rest at the origin
            self._base_t = t[0]
        accepted, dt = [], []
        last = self._since_t[-1] if self._since_t else self._base_t
        for i, t_i in enumerate(t):
            if t_i > last:  # else a duplicate or a sample from before the window end
                accepted.append(i)
                dt.append(t_i - last)
                last = t_i
        if not accepted:
            return []
        # One numpy pass per batch, the path kept as it grows: re-summing every sample since
        # the window at each pose was most of the daemon's odometry CPU at 50 Hz. The batch
        # is a few samples, so numpy's cost is per call: slices where every sample counts.
        rows = slice(None) if len(accepted) == len(t) else accepted
        yaw = body_yaw_rad(samples["quat_wxyz"][rows], self.mount_quat_bs)
        gyro = samples["gyro_radps"][rows]
        if self._mounted:
            gyro = quat_rotate(self.mount_quat_bs, gyro)
        path = self._pos + np.cumsum(rotate_planar(self._vel_body, yaw) * np.asarray(dt)[:, None], axis=0)
        self._pos = path[-1]
        arrival = samples["host_t_s"][rows].tolist()
        yaw_list = yaw.tolist()
        poses = []
        for k, i in enumerate(accepted):
            self._since_t.append(t[i])
            self._since_yaw.append(yaw_list[k])
            self._count += 1
            if self._count % self.every == 0:
                poses.append(self._emit(arrival[k], gyro[k], path[k]))
        return poses

    def on_window(self, result: WindowResult) -> None:
        """Re-base on the window's pose at its last sample; the correction fades from here."""
        t_end = float(result.t_s[-1])
        shown = self._pos + self._left_correction() if self._since_t else None
        keep = [i for i, t in enumerate(self._since_t) if t > t_end]
        self._since_t = [self._since_t[i] for i in keep]
        self._since_yaw = [self._since_yaw[i] for i in keep]
        recent = result.t_s >= t_end - VELOCITY_AVERAGE_S
        self._vel_body = rotate_planar(result.vel_mps[recent], -result.heading_rad[recent]).mean(axis=0)
        self._base_t, self._base_pos = t_end, result.pos_m[-1].astype(np.float64)
        self._base_extent = Extent(t_end, (float(self._base_pos[0]), float(self._base_pos[1])), float(result.heading_rad[-1]),
                                   *(float(v) for v in result.extent[-1]))
        self._pos = self._propagated() if self._since_t else self._base_pos.copy()
        if shown is not None:
            self._correction = shown - self._pos
            self._correction_t = self._since_t[-1] if self._since_t else t_end
            # on the new base the pose last shown sits at the whole correction: steps count from there
            self._last_correction = self._correction

    def _propagated(self) -> np.ndarray:
        """The position after the samples since the base, propagated afresh from it."""
        dt = np.diff(np.asarray([self._base_t] + self._since_t))
        return self._base_pos + np.sum(rotate_planar(self._vel_body, np.asarray(self._since_yaw)) * dt[:, None], axis=0)

    def _left_correction(self) -> np.ndarray:
        t = self._since_t[-1] if self._since_t else self._base_t
        fade = max(0.0, 1.0 - (t - self._correction_t) / self.blend_s) if self.blend_s > 0 else 0.0
        return self._correction * fade

    def _emit(self, arrival_s: float, gyro_body: np.ndarray, propagated: np.ndarray) -> HighRatePose:
        correction = self._left_correction()
        pos = propagated + correction
        if self._last_emitted is not None:
            step = correction - self._last_correction
            self.largest_step_m = max(self.largest_step_m, math.hypot(step[0], step[1]))
        self._last_emitted, self._last_correction = pos, correction
        yaw = self._since_yaw[-1]
        extent = self._extent_now(pos, yaw)
        forward, lateral = self._vel_body.tolist()
        state = OdometryState(float(pos[0]), float(pos[1]), yaw, (forward, lateral), tuple(gyro_body.tolist()), extent)
        return HighRatePose(self._since_t[-1], arrival_s, state, math.hypot(correction[0], correction[1]))

    def _extent_now(self, pos: np.ndarray, yaw: float) -> np.ndarray:
        extent, _ = extent_along(np.array([self._since_t[-1]]), pos[None], np.array([yaw]), self._base_extent)
        return extent[0]


def highrate_track(odometry: HighRateOdometry, samples: np.ndarray, windows: list[WindowResult],
                   block: int | None = None) -> list[HighRatePose]:
    """The poses the daemon would emit live, offline: the samples fed ``block`` at a time (the
    daemon decodes as a pose falls due) and each window applied once its last sample is in."""
    block = block or odometry.every
    poses, pending = [], list(windows)
    for start in range(0, len(samples), block):
        chunk = samples[start : start + block]
        poses += odometry.push(chunk)
        while pending and len(chunk) and pending[0].t_s[-1] <= chunk["t_s"][-1]:
            odometry.on_window(pending.pop(0))
    return poses
