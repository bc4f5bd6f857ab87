"""The planar trajectory type, and from per-sample velocity to positions and heading.

Conventions: navigation frame, x and y horizontal (m), velocity in m/s, time in s (the
device clock). Position integrates each sample's velocity over the interval that ends at
that sample, ``p_k = p_{k-1} + v_k (t_k - t_{k-1})``, with the real timestamps.

Two angles about the vertical, counter-clockwise from x, and never confused:

- heading: where the body points, the yaw of the body's orientation (``body_yaw_rad``:
  the device orientation the velocities are expressed in, turned by the IMU's mounting).
  It turns with a skid-steer robot turning in place and stays put when it backs up.
- course: the direction of motion, ``atan2(v_y, v_x)``, held at its last value when the
  speed is below a threshold (a robot at rest has no direction of motion).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from firmware_io.rotations import quat_conjugate, quat_multiply, quat_multiply_one, quat_yaw, quat_yaw_one

MIN_SPEED_FOR_COURSE_MPS = 0.05


@dataclass(frozen=True)
class Trajectory:
    """Samples of a planar trajectory: an estimate, or ground truth at the same times.

    ``t_s`` (N,) device time; ``pos_m`` (N, 2) and ``vel_mps`` (N, 2) in the navigation
    frame; ``heading_rad`` (N,) the body's yaw; ``course_rad`` the direction of motion.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    heading_rad: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def from_positions(cls, t_s: np.ndarray, pos_m: np.ndarray, heading_rad: np.ndarray | None = None) -> "Trajectory":
        """Velocity by central differences of the positions; without a body orientation the
        heading is taken to be the course (a robot that only drives forwards)."""
        t_s = np.asarray(t_s, dtype=np.float64)
        pos_m = np.asarray(pos_m, dtype=np.float64)[:, :2]
        vel = velocity_from_positions(t_s, pos_m) if len(t_s) > 1 else np.zeros_like(pos_m)
        return cls(t_s, pos_m, vel, course_from_motion(vel) if heading_rad is None else np.asarray(heading_rad, dtype=np.float64))

    @property
    def course_rad(self) -> np.ndarray:
        return course_from_motion(self.vel_mps)

    def select(self, index: np.ndarray | slice) -> "Trajectory":
        return Trajectory(self.t_s[index], self.pos_m[index], self.vel_mps[index], self.heading_rad[index])

    def transformed(self, rotation_rad: float, translation_m: np.ndarray) -> "Trajectory":
        """Turned about the vertical through the origin by ``rotation_rad``, then shifted."""
        c, s = np.cos(rotation_rad), np.sin(rotation_rad)
        rot = np.array([[c, -s], [s, c]])
        return Trajectory(self.t_s, self.pos_m @ rot.T + np.asarray(translation_m), self.vel_mps @ rot.T,
                          self.heading_rad + rotation_rad)


def integrate_velocity(t_s: np.ndarray, vel_mps: np.ndarray, pos0_m: np.ndarray, t_prev_s: float | None = None) -> np.ndarray:
    """Positions (N, 2) after each sample, starting from ``pos0_m`` at ``t_prev_s``.

    Without ``t_prev_s`` (a stream's first window) the first sample's interval is the
    median sample interval of the block.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    dt = np.diff(t_s, prepend=t_s[0] - (np.median(np.diff(t_s)) if t_prev_s is None else t_s[0] - t_prev_s))
    return np.asarray(pos0_m, dtype=np.float64) + np.cumsum(vel_mps * dt[:, None], axis=0)


# Where a pose's direction of motion comes from (``pipeline.direction``): the model's
# velocity as it is, the body's heading with the model's speed (``along_heading``), or a
# filter that weighs the two by their covariances (``edge.tracking.fusion``).
DIRECTIONS = ("model", "heading", "fused")


def along_heading(vel_mps: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """The velocity's speed along the body's heading (N, 2), signed by whether it moved
    forwards or backwards: the non-holonomic constraint of a wheeled robot that does not
    slip sideways, applied to a velocity whose direction is less trustworthy than its norm."""
    vel_mps = np.asarray(vel_mps, dtype=np.float64)
    forward = np.column_stack([np.cos(heading_rad), np.sin(heading_rad)])
    speed = np.linalg.norm(vel_mps, axis=1) * np.where(np.sum(vel_mps * forward, axis=1) < 0, -1.0, 1.0)
    return speed[:, None] * forward


def course_from_motion(vel_mps: np.ndarray, previous_rad: float = 0.0, min_speed_mps: float = MIN_SPEED_FOR_COURSE_MPS) -> np.ndarray:
    """Direction of motion per sample (rad), held through slow stretches."""
    speed = np.linalg.norm(vel_mps, axis=1)
    raw = np.arctan2(vel_mps[:, 1], vel_mps[:, 0])
    moving = speed >= min_speed_mps
    # index of the last moving sample at or before each sample
    last = np.maximum.accumulate(np.where(moving, np.arange(len(speed)), -1))
    return np.where(last >= 0, raw[np.maximum(last, 0)], previous_rad)


def body_yaw_rad(quat_nav_sensor: np.ndarray, mount_quat_bs: np.ndarray) -> np.ndarray:
    """The body's yaw (N,) from the device orientation ``q_nav_sensor`` (N, 4) and the
    IMU's mounting ``q_bs`` (sensor -> body): ``q_nav_body = q_nav_sensor q_bs*``."""
    if np.array_equal(mount_quat_bs, (1.0, 0.0, 0.0, 0.0)):  # mounted as the body: skip the product (1e-15 rad apart)
        return quat_yaw(quat_nav_sensor)
    return quat_yaw(quat_multiply(quat_nav_sensor, quat_conjugate(mount_quat_bs)))


def body_yaw_rad_one(q_nav_sensor: Sequence[float], mount_quat_bs: Sequence[float] | None) -> float:
    """``body_yaw_rad`` of one orientation (w, x, y, z) in Python floats; ``mount_quat_bs``
    None where the IMU is mounted as the body."""
    if mount_quat_bs is None:
        return quat_yaw_one(*q_nav_sensor)
    w, x, y, z = mount_quat_bs
    return quat_yaw_one(*quat_multiply_one(q_nav_sensor, (w, -x, -y, -z)))


def velocity_from_positions(t_s: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    """Ground-truth velocity by central differences of measured positions (one-sided at the ends)."""
    return np.gradient(pos_m, t_s, axis=0)
