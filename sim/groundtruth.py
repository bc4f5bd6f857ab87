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

    def as_dict(self) -> dict:
        return {"method": "course", "offset_deg": float(np.rad2deg(self.offset_rad)),
                "residual_deg": float(np.rad2deg(self.residual_rad))} | {
                    k: v for k, v in asdict(self).items() if k not in ("offset_rad", "residual_rad")}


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
    course = np.arctan2(velocity[used, 1], velocity[used, 0])
    difference = wrap_angle(course - interpolate_angle(imu_t_s, imu_yaw_rad, t_s[used]))
    offset = float(np.arctan2(np.mean(np.sin(difference)), np.mean(np.cos(difference))))
    residual = float(np.sqrt(np.mean(wrap_angle(difference - offset) ** 2)))
    return HeadingFit(offset, residual, float(start - t_s[0]), float(t_s[used][-1] - start), int(used.sum()))
