"""From per-sample velocity to positions and heading.

Conventions: navigation frame, x and y horizontal (m), velocity in m/s, time in s.
Position integrates each sample's velocity over the interval that ends at that sample,
``p_k = p_{k-1} + v_k (t_k - t_{k-1})``, with the real timestamps. Heading is the
direction of motion, ``atan2(v_y, v_x)``, held at its last value when the speed is below
a threshold (a robot at rest has no direction of motion).
"""
from __future__ import annotations

import numpy as np

MIN_SPEED_FOR_HEADING_MPS = 0.05


def integrate_velocity(t_s: np.ndarray, vel_mps: np.ndarray, pos0_m: np.ndarray, t_prev_s: float | None = None) -> np.ndarray:
    """Positions (N, 2) after each sample, starting from ``pos0_m`` at ``t_prev_s``.

    Without ``t_prev_s`` (a stream's first window) the first sample's interval is the
    median sample interval of the block.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    dt = np.diff(t_s, prepend=t_s[0] - (np.median(np.diff(t_s)) if t_prev_s is None else t_s[0] - t_prev_s))
    return np.asarray(pos0_m, dtype=np.float64) + np.cumsum(vel_mps * dt[:, None], axis=0)


def heading_from_motion(vel_mps: np.ndarray, previous_rad: float = 0.0, min_speed_mps: float = MIN_SPEED_FOR_HEADING_MPS) -> np.ndarray:
    """Direction of motion per sample (rad), held through slow stretches."""
    speed = np.linalg.norm(vel_mps, axis=1)
    raw = np.arctan2(vel_mps[:, 1], vel_mps[:, 0])
    moving = speed >= min_speed_mps
    # index of the last moving sample at or before each sample
    last = np.maximum.accumulate(np.where(moving, np.arange(len(speed)), -1))
    return np.where(last >= 0, raw[np.maximum(last, 0)], previous_rad)


def velocity_from_positions(t_s: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    """Ground-truth velocity by central differences of measured positions (one-sided at the ends)."""
    return np.gradient(pos_m, t_s, axis=0)
