"""Resampling onto other sample times: imports from other IMUs and rates, and ground truth
at the estimate's times in evaluation. Orientations resample with ``rotations.slerp``."""
from __future__ import annotations

import numpy as np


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


def resample_imu(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Sensor channels onto ``t_dst``: low-passed first when the source is faster."""
    src_rate = 1.0 / np.median(np.diff(t_src))
    dst_rate = 1.0 / np.median(np.diff(t_dst)) if len(t_dst) > 1 else src_rate
    if src_rate > 1.05 * dst_rate:
        values = lowpass(values, src_rate, 0.45 * dst_rate)
    return interpolate(t_src, values, t_dst)
