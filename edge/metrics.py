"""Trajectory error metrics, as the NeurIT paper defines them (and done right).

All functions take estimated and ground-truth positions (N, 2) in metres, sampled at the
same times, in the same frame, starting at the same point.

- ``ate_m``: absolute trajectory error, the RMS of the Euclidean position error
  ``sqrt(mean |p_i - p^g_i|^2)`` (the paper's formula). ``ate_per_axis_m`` is the same
  divided by sqrt(2), the per-coordinate convention the RoNIN code and the paper's
  tables use; report it when comparing with published numbers.
- ``rte_m``: relative trajectory error over ``delta`` samples (60 s at 200 Hz, or the
  whole sequence when shorter): RMS of ``|(p_{i+d} - p_i) - (p^g_{i+d} - p^g_i)|``.
- ``pde``: position drift error, final position error over ground-truth path length.
- ``aye_deg``: absolute yaw error: RMS of the wrapped difference between the direction of
  motion of the estimate and of the ground truth (degrees), over samples where the
  ground truth moves faster than ``min_speed_mps`` (heading is undefined at rest).
"""
from __future__ import annotations

import math

import numpy as np

RTE_WINDOW_S = 60.0


def ate_m(est_m: np.ndarray, gt_m: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est_m - gt_m) ** 2, axis=1))))


def ate_per_axis_m(est_m: np.ndarray, gt_m: np.ndarray) -> float:
    return ate_m(est_m, gt_m) / math.sqrt(2.0)


def rte_m(est_m: np.ndarray, gt_m: np.ndarray, delta: int) -> float:
    delta = min(delta, len(gt_m) - 1)
    if delta < 1:
        return float("nan")
    d_est = est_m[delta:] - est_m[:-delta]
    d_gt = gt_m[delta:] - gt_m[:-delta]
    return float(np.sqrt(np.mean(np.sum((d_est - d_gt) ** 2, axis=1))))


def pde(est_m: np.ndarray, gt_m: np.ndarray) -> float:
    length = float(np.sum(np.linalg.norm(np.diff(gt_m, axis=0), axis=1)))
    return float(np.linalg.norm(est_m[-1] - gt_m[-1]) / length) if length > 0 else float("nan")


def aye_deg(est_m: np.ndarray, gt_m: np.ndarray, t_s: np.ndarray, min_speed_mps: float = 0.1) -> float:
    v_est = np.gradient(est_m, t_s, axis=0)
    v_gt = np.gradient(gt_m, t_s, axis=0)
    moving = np.linalg.norm(v_gt, axis=1) > min_speed_mps
    if not moving.any():
        return float("nan")
    diff = np.arctan2(v_est[:, 1], v_est[:, 0]) - np.arctan2(v_gt[:, 1], v_gt[:, 0])
    wrapped = (diff + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.sqrt(np.mean(wrapped[moving] ** 2))))


def trajectory_metrics(t_s: np.ndarray, est_m: np.ndarray, gt_m: np.ndarray, rate_hz: float) -> dict[str, float]:
    """All four, with the keys the rest of the project reports."""
    return {
        "ate_m": ate_m(est_m, gt_m),
        "ate_per_axis_m": ate_per_axis_m(est_m, gt_m),
        "rte_m": rte_m(est_m, gt_m, int(round(RTE_WINDOW_S * rate_hz))),
        "pde": pde(est_m, gt_m),
        "aye_deg": aye_deg(est_m, gt_m, t_s),
        "length_m": float(np.sum(np.linalg.norm(np.diff(gt_m, axis=0), axis=1))),
        "duration_s": float(t_s[-1] - t_s[0]),
    }
