"""Odometry at the rate a controller wants, between the model's 1 s windows.

The model's velocities for a window exist only once the window is complete, so a pose
published per window is a 1 Hz staircase. Between windows this module propagates the pose
at every sample from what is known then: the latest window's velocity in the body frame
(the mean over its last ``VELOCITY_AVERAGE_S``), turned into the navigation frame by the
body's current yaw from the device orientation (plus what the fused filter last corrected
in it, ``WindowResult.heading_correction_rad``), so a turning robot's propagated path turns
with it. Every ``sample_rate / rate`` samples it emits a pose.

When the next window's velocities arrive, the track is re-based on the window's pose at the
window's last sample and the samples propagated since are propagated again from there. The
pose a consumer last saw and the re-based one differ by the *correction*; it is not applied
at once (a jump) but faded out linearly over ``blend_s``: the emitted pose is the re-based
propagation plus what is left of the correction. ``largest_step_m`` is the largest change
of the correction between two emitted poses.

Without windows (a stream that keeps resetting, a stalled step), propagation goes on, and
the samples kept to re-propagate are folded into the base once more than ``KEEP_S`` of
them pile up: no window can end that far back, and memory stays bounded.

Conventions as ``edge.tracking.trajectory``: navigation frame, metres, radians, device time in s;
twist in the body frame (forward, lateral).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.tracking.pipeline import IDENTITY_QUAT, WindowResult
from edge.tracking.trajectory import body_yaw_rad_one
from edge.tracking.uncertainty import Extent, extent_of_one
from firmware_io.rotations import quat_rotate_one, rotate_planar, rotate_planar_one

VELOCITY_AVERAGE_S = 0.1
KEEP_S = 5.0  # of samples since the last window; the oldest half is folded into the base beyond twice that


@dataclass(frozen=True)
class OdometryState:
    """The pose and twist one odometry message carries, in SI units: a window's last sample
    (``from_window``) or a pose between windows (``HighRatePose.state``)."""

    x_m: float
    y_m: float
    yaw_rad: float
    vel_body_mps: tuple[float, float]  # forward, lateral
    gyro_body_radps: tuple[float, float, float]
    extent: tuple[float, float, float]  # elapsed_s, distance_m, turned_rad

    @classmethod
    def from_window(cls, result: WindowResult, index: int = -1) -> "OdometryState":
        yaw = float(result.heading_rad[index])
        forward, lateral = rotate_planar(result.vel_mps[index], -yaw)
        return cls(float(result.pos_m[index, 0]), float(result.pos_m[index, 1]), yaw, (float(forward), float(lateral)),
                   tuple(float(g) for g in result.gyro_body_radps[index]), tuple(float(v) for v in result.extent[index]))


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
        self._keep = max(1, int(KEEP_S * sample_rate_hz))
        self.blend_s = blend_s
        self.mount_quat_bs = np.asarray(mount_quat_bs, dtype=np.float64)
        # None where the IMU is mounted as the body: the product is skipped (1e-15 rad apart)
        self._mount = None if np.array_equal(self.mount_quat_bs, IDENTITY_QUAT) else tuple(self.mount_quat_bs.tolist())
        self.largest_step_m = 0.0
        self._vel_body = (0.0, 0.0)  # forward, lateral
        self._base_t: float | None = None  # the last window's end: where propagation starts
        self._base_pos = (0.0, 0.0)
        self._base_extent: Extent | None = None
        # Samples since the last window's end: (t_s, yaw_rad), so that a new window re-propagates them.
        self._since_t: list[float] = []
        self._since_yaw: list[float] = []
        self._yaw_correction = 0.0
        self._pos = (0.0, 0.0)  # propagated from the base through them
        self._count = 0
        self._correction = (0.0, 0.0)
        self._correction_t = 0.0
        self._emitted = False
        self._last_correction = (0.0, 0.0)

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
        # The batch is a few samples, 50 times a second: numpy's cost is per call, and on
        # a core that slept in between each call runs ~20 x slower than warm. So one numpy
        # call per column of the batch and the rest in Python floats
        # (the path kept as it grows: re-summing every sample since the window at each
        # pose was most of the daemon's odometry CPU at 50 Hz).
        quats, gyros, arrivals = samples["quat_wxyz"].tolist(), samples["gyro_radps"].tolist(), samples["host_t_s"].tolist()
        mount = self._mount
        yaw = [body_yaw_rad_one(quats[i], mount) + self._yaw_correction for i in accepted]
        gyro = [quat_rotate_one(mount, gyros[i]) for i in accepted] if mount else [gyros[i] for i in accepted]
        arrival = [arrivals[i] for i in accepted]
        forward, lateral = self._vel_body
        x, y = self._pos
        poses = []
        for k, i in enumerate(accepted):
            x_step, y_step = rotate_planar_one(forward, lateral, yaw[k])
            x += x_step * dt[k]
            y += y_step * dt[k]
            self._since_t.append(t[i])
            self._since_yaw.append(yaw[k])
            self._count += 1
            if self._count % self.every == 0:
                poses.append(self._emit(arrival[k], gyro[k], x, y))
        self._pos = (x, y)
        if len(self._since_t) > 2 * self._keep:
            self._fold(len(self._since_t) - self._keep)
        return poses

    def _fold(self, n: int) -> None:
        """The oldest ``n`` samples since the base become the base: propagated once more, dropped."""
        dt = np.diff(np.asarray([self._base_t] + self._since_t[:n]))
        steps = np.sum(rotate_planar(self._vel_body, np.asarray(self._since_yaw[:n])) * dt[:, None], axis=0)
        self._base_t = self._since_t[n - 1]
        self._base_pos = (self._base_pos[0] + float(steps[0]), self._base_pos[1] + float(steps[1]))
        del self._since_t[:n], self._since_yaw[:n]

    def on_window(self, result: WindowResult) -> None:
        """Re-base on the window's pose at its last sample; the correction fades from here."""
        t_end = float(result.t_s[-1])
        shown = self._shown() if self._since_t else None
        keep = [i for i, t in enumerate(self._since_t) if t > t_end]
        self._since_t = [self._since_t[i] for i in keep]
        turn = result.heading_correction_rad - self._yaw_correction
        self._yaw_correction = result.heading_correction_rad
        self._since_yaw = [self._since_yaw[i] + turn for i in keep]
        recent = result.t_s >= t_end - VELOCITY_AVERAGE_S
        forward, lateral = rotate_planar(result.vel_mps[recent], -result.heading_rad[recent]).mean(axis=0).tolist()
        self._vel_body = (forward, lateral)
        self._base_t, self._base_pos = t_end, (float(result.pos_m[-1, 0]), float(result.pos_m[-1, 1]))
        self._base_extent = Extent(t_end, self._base_pos, float(result.heading_rad[-1]), *(float(v) for v in result.extent[-1]))
        self._pos = self._propagated() if self._since_t else self._base_pos
        if shown is not None:
            self._correction = (shown[0] - self._pos[0], shown[1] - self._pos[1])
            self._correction_t = self._since_t[-1] if self._since_t else t_end
            # on the new base the pose last shown sits at the whole correction: steps count from there
            self._last_correction = self._correction

    def _propagated(self) -> tuple[float, float]:
        """The position after the samples since the base, propagated afresh from it."""
        dt = np.diff(np.asarray([self._base_t] + self._since_t))
        steps = np.sum(rotate_planar(self._vel_body, np.asarray(self._since_yaw)) * dt[:, None], axis=0)
        return self._base_pos[0] + float(steps[0]), self._base_pos[1] + float(steps[1])

    def _left_correction(self) -> tuple[float, float]:
        t = self._since_t[-1] if self._since_t else self._base_t
        fade = max(0.0, 1.0 - (t - self._correction_t) / self.blend_s) if self.blend_s > 0 else 0.0
        return self._correction[0] * fade, self._correction[1] * fade

    def _shown(self) -> tuple[float, float]:
        """The pose a consumer would see now: the propagation plus what is left of the correction."""
        dx, dy = self._left_correction()
        return self._pos[0] + dx, self._pos[1] + dy

    def _emit(self, arrival_s: float, gyro_body: list[float], x_m: float, y_m: float) -> HighRatePose:
        dx, dy = self._left_correction()
        x_m, y_m = x_m + dx, y_m + dy
        if self._emitted:
            self.largest_step_m = max(self.largest_step_m, math.hypot(dx - self._last_correction[0], dy - self._last_correction[1]))
        self._emitted, self._last_correction = True, (dx, dy)
        t, yaw = self._since_t[-1], self._since_yaw[-1]
        extent = (0.0, 0.0, 0.0) if self._base_extent is None else extent_of_one(t, x_m, y_m, yaw, self._base_extent)[0]
        state = OdometryState(x_m, y_m, yaw, self._vel_body, tuple(gyro_body), extent)
        return HighRatePose(t, arrival_s, state, math.hypot(dx, dy))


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
