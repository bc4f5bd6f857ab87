"""Imported ground truth into the IMU's navigation frame: its frame, then its heading.

A reference system (LiDAR SLAM, motion capture, RTK) reports positions in its own frame:
ENU (x east, y north, z up), NED (x north, y east, z down: a mirror image of a z-up
frame, so it is converted, never rotated), or latitude, longitude and height (WGS84,
turned into ENU on the tangent plane at the first fix by ``pymap3d``). Its heading origin
is its own too, and a user cannot know in advance the navigation frame the IMU's
orientation filter will pick, so the heading offset is fitted: over the first stretch of
motion, the direction the ground truth moves in (its course) is matched with the IMU's
yaw, and the positions are turned by the mean difference. The fit assumes the sensor's x
axis points along the robot's forward motion, as the body frame convention has it; any
mounting yaw ends up in the fitted offset and shows in its residual only if the robot
also drives sideways.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pymap3d
from scipy.signal import correlate, correlation_lags

from firmware_io.rotations import interpolate_angle, wrap_angle

GT_FRAMES = ("enu", "ned", "lla")
MIN_COURSE_SPEED_MPS = 0.2  # below this, noise in the positions decides the course
HEADING_FIT_S = 30.0


class GroundTruthFrameError(ValueError):
    """The ground truth cannot be put in the navigation frame; the message says why."""


def to_enu(pos: np.ndarray, frame: str) -> np.ndarray:
    """Positions (N, 3) in metres, x east, y north, z up, from the given frame. For "lla"
    the columns are latitude and longitude in degrees and height in metres, and the
    origin is the first fix."""
    pos = np.asarray(pos, dtype=np.float64)
    if frame == "enu":
        return pos
    if frame == "ned":
        return np.column_stack([pos[:, 1], pos[:, 0], -pos[:, 2]])
    if frame == "lla":
        east, north, up = pymap3d.geodetic2enu(pos[:, 0], pos[:, 1], pos[:, 2], pos[0, 0], pos[0, 1], pos[0, 2])
        return np.column_stack([east, north, up])
    raise GroundTruthFrameError(f"unknown ground-truth frame {frame!r}; known: {', '.join(GT_FRAMES)}")


@dataclass(frozen=True)
class HeadingFit:
    """The turn about the vertical that takes the ground truth into the navigation frame."""

    offset_rad: float  # ground-truth course minus IMU yaw
    residual_rad: float  # RMS of what the offset leaves over the fitted samples
    start_s: float  # the stretch of motion it was fitted over
    span_s: float
    samples: int
    mirrored_residual_rad: float  # the same fit to the ground truth's mirror image (x negated)

    def as_dict(self) -> dict:
        return {"method": "course", "offset_deg": float(np.rad2deg(self.offset_rad)),
                "residual_deg": float(np.rad2deg(self.residual_rad)),
                "mirrored_residual_deg": float(np.rad2deg(self.mirrored_residual_rad))} | {
                    k: v for k, v in asdict(self).items() if k not in ("offset_rad", "residual_rad", "mirrored_residual_rad")}


def fit_heading(t_s: np.ndarray, pos_m: np.ndarray, imu_t_s: np.ndarray, imu_yaw_rad: np.ndarray,
                min_speed_mps: float = MIN_COURSE_SPEED_MPS, fit_s: float = HEADING_FIT_S) -> HeadingFit:
    """Fit the offset between the ground truth's course and the IMU's yaw over the first
    ``fit_s`` seconds during which the ground truth moves faster than ``min_speed_mps``."""
    velocity = np.gradient(pos_m[:, :2], t_s, axis=0)
    moving = np.linalg.norm(velocity, axis=1) > min_speed_mps
    if not moving.any():
        raise GroundTruthFrameError(f"the ground truth never moves faster than {min_speed_mps} m/s: "
                                    "no course to align its heading with")
    start = t_s[np.argmax(moving)]
    used = moving & (t_s <= start + fit_s)
    yaw = interpolate_angle(imu_t_s, imu_yaw_rad, t_s[used])

    def fit(course: np.ndarray) -> tuple[float, float]:
        difference = wrap_angle(course - yaw)
        offset = float(np.arctan2(np.mean(np.sin(difference)), np.mean(np.cos(difference))))
        return offset, float(np.sqrt(np.mean(wrap_angle(difference - offset) ** 2)))

    course = np.arctan2(velocity[used, 1], velocity[used, 0])
    offset, residual = fit(course)
    _, mirrored = fit(np.pi - course)
    return HeadingFit(offset, residual, float(start - t_s[0]), float(t_s[used][-1] - start), int(used.sum()), mirrored)


CLOCK_GRID_HZ = 50.0
MAX_CLOCK_OFFSET_S = 30.0


@dataclass(frozen=True)
class ClockOffset:
    """Seconds to add to the ground truth's times to put them on the IMU's clock."""

    offset_s: float
    correlation: float  # of the two yaw rates at that offset, -1 to 1

    def as_dict(self) -> dict:
        return {"method": "yaw-rate cross-correlation", **asdict(self)}


def vertical_rate(gyro_radps: np.ndarray, acc_mps2: np.ndarray) -> np.ndarray:
    """Turn rate about the vertical, from the gyro and the mean specific force (which is
    gravity's direction to within the floor's slope): needs no orientation."""
    up = np.mean(acc_mps2, axis=0)
    return gyro_radps @ (up / np.linalg.norm(up))


def groundtruth_yaw_rate(t_s: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """The ground truth's turn rate from its orientation. (Its course would not do: it is
    undefined while the robot turns in place, which is when the rates say the most.)"""
    return np.gradient(np.unwrap(yaw_rad), t_s)


def estimate_clock_offset(imu_t_s: np.ndarray, imu_rate_radps: np.ndarray, gt_t_s: np.ndarray, gt_rate_radps: np.ndarray,
                          max_offset_s: float = MAX_CLOCK_OFFSET_S) -> ClockOffset:
    """The offset, within ``max_offset_s`` of the one that lines up the two starts when the
    spans do not overlap (and of zero when they do), that best correlates the turn rates;
    refined below one grid step by a parabola through the peak."""
    step = 1.0 / CLOCK_GRID_HZ
    imu_grid = np.arange(imu_t_s[0], imu_t_s[-1], step)
    gt_grid = np.arange(gt_t_s[0], gt_t_s[-1], step)
    a = np.interp(imu_grid, imu_t_s, imu_rate_radps)
    b = np.interp(gt_grid, gt_t_s, gt_rate_radps)
    a, b = a - a.mean(), b - b.mean()
    overlap = min(imu_t_s[-1], gt_t_s[-1]) > max(imu_t_s[0], gt_t_s[0])
    centre = 0.0 if overlap else float(imu_t_s[0] - gt_t_s[0])
    correlation = correlate(a, b, mode="full")
    offsets = imu_grid[0] - gt_grid[0] + correlation_lags(len(a), len(b), mode="full") * step
    # normalise by the overlap each lag has, so that short overlaps at the edges do not win
    counts = correlate(np.ones_like(a), np.ones_like(b), mode="full")
    energy = np.sqrt(correlate(a * a, np.ones_like(b), mode="full") * correlate(np.ones_like(a), b * b, mode="full"))
    score = np.where((np.abs(offsets - centre) <= max_offset_s) & (counts > 10 * CLOCK_GRID_HZ),
                     correlation / np.maximum(energy, 1e-12), -np.inf)
    k = int(np.argmax(score))
    if not np.isfinite(score[k]):
        raise GroundTruthFrameError(f"the ground truth and the IMU share under 10 s within {max_offset_s:g} s of clock offset")
    refine = 0.0
    if 0 < k < len(score) - 1 and np.isfinite(score[k - 1]) and np.isfinite(score[k + 1]):
        left, mid, right = score[k - 1], score[k], score[k + 1]
        denominator = left - 2 * mid + right
        refine = 0.5 * (left - right) / denominator if denominator < 0 else 0.0
    return ClockOffset(float(offsets[k] + refine * step), float(score[k]))


def held_rows(pos: np.ndarray) -> np.ndarray:
    """Rows that repeat the previous row's position exactly: a logger writing a slower
    receiver's last fix at its own rate. Interpolating through them would make the motion
    a staircase (standing, then jumping), so they are dropped."""
    pos = np.asarray(pos)
    return np.concatenate([[False], np.all(pos[1:] == pos[:-1], axis=1)])


DRIFT_MIN_SPEED_MPS = 0.4  # the course of a slower robot is the positions' noise


@dataclass(frozen=True)
class HeadingDrift:
    """How fast a yaw drifts from the ground truth's course: the slope of their difference
    over the samples the robot moves on (the mounting yaw and the start offset fall into
    the intercept)."""

    rate_radps: float
    residual_rad: float  # RMS of the difference about the fitted line
    span_s: float
    samples: int

    def as_dict(self) -> dict:
        return {"drift_deg_per_min": float(np.rad2deg(self.rate_radps) * 60.0), "residual_deg": float(np.rad2deg(self.residual_rad)),
                "span_s": self.span_s, "samples": self.samples}


def heading_drift(t_s: np.ndarray, yaw_rad: np.ndarray, gt_t_s: np.ndarray, gt_pos_m: np.ndarray,
                  min_speed_mps: float = DRIFT_MIN_SPEED_MPS) -> HeadingDrift:
    """The drift of ``yaw_rad`` (at ``t_s``) against the course of the positions (ENU)."""
    velocity = np.gradient(np.asarray(gt_pos_m)[:, :2], gt_t_s, axis=0)
    moving = np.linalg.norm(velocity, axis=1) > min_speed_mps
    if moving.sum() < 10:
        raise GroundTruthFrameError(f"the ground truth moves faster than {min_speed_mps} m/s at {int(moving.sum())} fixes: "
                                    "no course to measure a drift against")
    course = np.arctan2(velocity[moving, 1], velocity[moving, 0])
    yaw = np.interp(gt_t_s[moving], t_s, np.unwrap(yaw_rad))
    # the difference unwrapped over the moving fixes only: across a stop the course may jump
    difference = np.unwrap(wrap_angle(yaw - course))
    slope, intercept = np.polyfit(gt_t_s[moving], difference, 1)
    residual = difference - (slope * gt_t_s[moving] + intercept)
    return HeadingDrift(float(slope), float(np.sqrt(np.mean(residual**2))), float(gt_t_s[moving][-1] - gt_t_s[moving][0]),
                        int(moving.sum()))


def vertical_gyro_bias(t_s: np.ndarray, gyro_radps: np.ndarray, acc_mps2: np.ndarray, gt_t_s: np.ndarray,
                       gt_pos_m: np.ndarray, cutoff_hz: float = 0.5) -> HeadingDrift:
    """A calibration of the gyro's bias about the vertical from a run with position ground
    truth: the drift of the gyro's turn about gravity (the accelerometer low-passed at
    ``cutoff_hz``, both ways: a calibration sees the whole run), integrated, against the
    course. For a unit whose turn-on bias repeats, one short drive calibrates every later one."""
    from scipy.signal import butter, filtfilt

    rate_hz = 1.0 / float(np.median(np.diff(t_s)))
    b, a = butter(2, cutoff_hz, fs=rate_hz)
    up = filtfilt(b, a, np.asarray(acc_mps2, dtype=np.float64), axis=0)
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    turn = np.einsum("ij,ij->i", gyro_radps, up)
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (turn[1:] + turn[:-1]) * np.diff(t_s))])
    return heading_drift(t_s, yaw, gt_t_s, gt_pos_m)
