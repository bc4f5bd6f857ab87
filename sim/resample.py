"""Resampling recordings onto a uniform time grid (imports from other IMUs and rates)."""
from __future__ import annotations

import numpy as np

from firmware_io.rotations import quat_normalize


def uniform_grid(t_start_s: float, t_end_s: float, rate_hz: float) -> np.ndarray:
    n = int(np.floor((t_end_s - t_start_s) * rate_hz + 1e-9)) + 1
    return t_start_s + np.arange(n) / rate_hz


def lowpass(values: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase windowed-sinc low-pass along axis 0, before decimating a faster recording.

    An import is offline, so a symmetric filter is fine here: it shapes the recording once,
    and training and the runtime then both see the resampled stream as it is.
    """
    half = int(np.ceil(2.0 * rate_hz / cutoff_hz))
    k = np.arange(-half, half + 1)
    taps = np.sinc(2 * cutoff_hz / rate_hz * k) * np.hamming(len(k))
    taps /= taps.sum()
    padded = np.pad(values, ((half, half),) + ((0, 0),) * (values.ndim - 1), mode="edge")
    out = np.empty_like(values, dtype=np.float64)
    for column in range(values.shape[1]):
        out[:, column] = np.convolve(padded[:, column], taps, mode="valid")
    return out


def interpolate(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N, C) values."""
    return np.column_stack([np.interp(t_dst, t_src, values[:, c]) for c in range(values.shape[1])])


def interpolate_quat(t_src: np.ndarray, quat: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Spherical-linear interpolation of unit quaternions (w, x, y, z)."""
    q = quat_normalize(quat).copy()
    # one hemisphere, so neighbours interpolate the short way round
    flips = np.cumsum(np.concatenate([[False], np.sum(q[1:] * q[:-1], axis=1) < 0])) % 2 == 1
    q[flips] *= -1
    i = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, len(t_src) - 2)
    span = t_src[i + 1] - t_src[i]
    f = np.clip((t_dst - t_src[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0)[:, None]
    a, b = q[i], q[i + 1]
    dot = np.clip(np.sum(a * b, axis=1, keepdims=True), -1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-6
    wa = np.where(small, 1.0 - f, np.sin((1.0 - f) * theta) / np.where(small, 1.0, sin))
    wb = np.where(small, f, np.sin(f * theta) / np.where(small, 1.0, sin))
    return quat_normalize(wa * a + wb * b)


def resample_imu(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Sensor channels onto ``t_dst``: low-passed first when the source is faster."""
    src_rate = 1.0 / np.median(np.diff(t_src))
    dst_rate = 1.0 / np.median(np.diff(t_dst)) if len(t_dst) > 1 else src_rate
    if src_rate > 1.05 * dst_rate:
        values = lowpass(values, src_rate, 0.45 * dst_rate)
    return interpolate(t_src, values, t_dst)
