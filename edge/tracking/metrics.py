"""Trajectory error metrics, as the NeurIT paper defines them (Sec. "Evaluation Metrics").

Every function takes an estimate and its ground truth already associated and anchored
(``edge.offline.evaluation``): the same N sample times ``t_s`` (s), positions ``(N, 2)`` in metres
in one navigation frame, velocities ``(N, 2)`` in m/s, headings ``(N,)`` in radians. Ground truth is the measured
positions, never positions re-integrated from a smoothed velocity.

- ``ate_m``: absolute trajectory error, ``sqrt(mean_i |p_i - p^g_i|^2)``: the RMS of the
  Euclidean position error (the paper's formula; evo's APE on the translation part).
  ``ate_per_axis_m`` is the same divided by sqrt(2): the per-coordinate RMSE of RoNIN's
  code, which the paper's tables follow. Tables say which one they show.
- ``rte_m``: relative trajectory error over 60 s: for every sample i, j is the first
  sample at least 60 s later (half a sample of tolerance), and the RMS over those pairs
  of ``|(p_j - p_i) - (p^g_j - p^g_i)|``. A trajectory shorter than 60 s has a single
  pair, its first and last samples (the RoNIN code's ``delta = N - 1``). ``rte_per_axis_m``
  as for ATE.
- ``pde``: position drift error, ``|p_N - p^g_N| / D``, D the ground truth's path length.
- ``aye``: absolute yaw error, ``sqrt(mean_i |v_i/|v_i| - v^g_i/|v^g_i||^2)``: the RMS
  length of the difference of unit direction-of-motion vectors, unitless in [0, 2]
  (0.765 is 45 degrees off, 1.414 is 90, 2 is backwards). Taken over the samples where the
  ground truth moves faster than ``MIN_SPEED_MPS`` (at rest there is no direction); an
  estimate at rest there has the zero vector, an error of 1.
- ``course_rmse_deg``: the same samples' direction-of-motion error as an angle, wrapped to
  [-180, 180) degrees, then the RMS.
- ``heading_rmse_deg``: the body's yaw error over every sample, wrapped, then the RMS
  (in degrees). Unlike the course it is defined at rest and through turns in place.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_io.rotations import wrap_angle

RTE_WINDOW_S = 60.0
MIN_SPEED_MPS = 0.1
METRIC_KEYS = ("ate_m", "ate_per_axis_m", "rte_m", "rte_per_axis_m", "pde", "aye", "course_rmse_deg", "heading_rmse_deg",
               "length_m", "duration_s")


def ate_m(est_m: np.ndarray, gt_m: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est_m - gt_m) ** 2, axis=1))))


def rte_pairs(t_s: np.ndarray, window_s: float = RTE_WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) with t_j the first sample time at least ``window_s`` after t_i."""
    t_s = np.asarray(t_s, dtype=np.float64)
    if len(t_s) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if t_s[-1] - t_s[0] < window_s:
        return np.array([0]), np.array([len(t_s) - 1])
    tolerance = 0.5 * float(np.median(np.diff(t_s)))
    j = np.searchsorted(t_s, t_s + window_s - tolerance, side="left")
    i = np.flatnonzero(j < len(t_s))
    return i, j[i]


def relative_errors_m(t_s: np.ndarray, est_m: np.ndarray, gt_m: np.ndarray, window_s: float = RTE_WINDOW_S) -> np.ndarray:
    """``|(p_j - p_i) - (p^g_j - p^g_i)|`` for every RTE pair: the terms RTE is the RMS of."""
    i, j = rte_pairs(t_s, window_s)
    return np.linalg.norm((est_m[j] - est_m[i]) - (gt_m[j] - gt_m[i]), axis=1)


def rte_m(t_s: np.ndarray, est_m: np.ndarray, gt_m: np.ndarray, window_s: float = RTE_WINDOW_S) -> float:
    errors = relative_errors_m(t_s, est_m, gt_m, window_s)
    return float(np.sqrt(np.mean(errors**2))) if errors.size else float("nan")


def path_length_m(pos_m: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(pos_m, axis=0), axis=1)))


def pde(est_m: np.ndarray, gt_m: np.ndarray) -> float:
    length = path_length_m(gt_m)
    return float(np.linalg.norm(est_m[-1] - gt_m[-1]) / length) if length > 0 else float("nan")


def _unit(vel_mps: np.ndarray) -> np.ndarray:
    speed = np.linalg.norm(vel_mps, axis=1, keepdims=True)
    return np.divide(vel_mps, speed, out=np.zeros_like(vel_mps, dtype=np.float64), where=speed > 0)


def aye(est_vel_mps: np.ndarray, gt_vel_mps: np.ndarray, min_speed_mps: float = MIN_SPEED_MPS) -> float:
    moving = np.linalg.norm(gt_vel_mps, axis=1) > min_speed_mps
    if not moving.any():
        return float("nan")
    diff = _unit(est_vel_mps[moving]) - _unit(gt_vel_mps[moving])
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def course_errors_rad(est_vel_mps: np.ndarray, gt_vel_mps: np.ndarray, min_speed_mps: float = MIN_SPEED_MPS) -> np.ndarray:
    """Wrapped direction-of-motion errors over the samples where the truth moves."""
    moving = np.linalg.norm(gt_vel_mps, axis=1) > min_speed_mps
    est, gt = est_vel_mps[moving], gt_vel_mps[moving]
    return wrap_angle(np.arctan2(est[:, 1], est[:, 0]) - np.arctan2(gt[:, 1], gt[:, 0]))


def course_rmse_deg(est_vel_mps: np.ndarray, gt_vel_mps: np.ndarray, min_speed_mps: float = MIN_SPEED_MPS) -> float:
    errors = course_errors_rad(est_vel_mps, gt_vel_mps, min_speed_mps)
    return float(np.degrees(np.sqrt(np.mean(errors**2)))) if errors.size else float("nan")


def heading_rmse_deg(est_heading_rad: np.ndarray, gt_heading_rad: np.ndarray) -> float:
    errors = wrap_angle(np.asarray(est_heading_rad) - np.asarray(gt_heading_rad))
    return float(np.degrees(np.sqrt(np.mean(errors**2)))) if errors.size else float("nan")


def trajectory_metrics(t_s: np.ndarray, est_m: np.ndarray, gt_m: np.ndarray, est_vel_mps: np.ndarray,
                       gt_vel_mps: np.ndarray, est_heading_rad: np.ndarray, gt_heading_rad: np.ndarray) -> dict[str, float]:
    """Every metric above, under the keys in ``METRIC_KEYS``."""
    ate, rte = ate_m(est_m, gt_m), rte_m(t_s, est_m, gt_m)
    return {
        "ate_m": ate,
        "ate_per_axis_m": ate / math.sqrt(2.0),
        "rte_m": rte,
        "rte_per_axis_m": rte / math.sqrt(2.0),
        "pde": pde(est_m, gt_m),
        "aye": aye(est_vel_mps, gt_vel_mps),
        "course_rmse_deg": course_rmse_deg(est_vel_mps, gt_vel_mps),
        "heading_rmse_deg": heading_rmse_deg(est_heading_rad, gt_heading_rad),
        "length_m": path_length_m(gt_m),
        "duration_s": float(t_s[-1] - t_s[0]),
    }
