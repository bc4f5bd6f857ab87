"""Fitting a bundle's covariance model (``edge.tracking.uncertainty``) on evaluated sequences.

Maximum likelihood under a zero-mean Gaussian error, every sample counted, coefficients
kept non-negative by fitting their logarithms: the position error per horizontal axis
against its variance at the sample's extent, the heading error likewise, and the twist's
constant variances as the mean squared errors (body frame: forward, lateral; the yaw rate
of the estimated heading against the truth's). Samples of one sequence are correlated, so
the fit is of the marginal spread, which is what a consumer's gate or filter reads.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from edge.offline.evaluation import SequenceResult
from edge.tracking.uncertainty import CovarianceModel, calibration, extent_along
from firmware_io.rotations import rotate_planar, wrap_angle

# Coefficients below this are zero for any robot's purposes; the bound keeps the logarithm finite.
MIN_COEFFICIENT = 1e-12


def sequence_errors(result: SequenceResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(extent (N, 3), position error (N, 2) m, heading error (N,) rad)`` of one scored sequence."""
    est, gt = result.estimate, result.groundtruth
    extent, _ = extent_along(est.t_s, est.pos_m, est.heading_rad)
    return extent, est.pos_m - gt.pos_m, wrap_angle(est.heading_rad - gt.heading_rad)


def _twist_errors(result: SequenceResult) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame velocity errors (N, 2) and yaw-rate errors (N,)."""
    est, gt = result.estimate, result.groundtruth
    body = rotate_planar(est.vel_mps - gt.vel_mps, -est.heading_rad)
    rate = np.gradient(np.unwrap(est.heading_rad), est.t_s) - np.gradient(np.unwrap(gt.heading_rad), est.t_s)
    return body, rate


def _fit_variance(features: np.ndarray, squared_error: np.ndarray, axes: int) -> np.ndarray:
    """Non-negative ``c`` maximising the likelihood of errors with variance ``features @ c``:
    minimise ``sum(axes * log(var) + squared_error / var)``, ``squared_error`` summed over axes."""
    scale = np.maximum(features.mean(axis=0), 1e-9)  # coefficients of order one for the optimiser
    x = features / scale
    start = np.full(x.shape[1], np.log(max(squared_error.mean() / axes, 1e-9) / x.shape[1]))

    def loss(log_c: np.ndarray) -> tuple[float, np.ndarray]:
        c = np.exp(log_c)
        var = x @ c
        ratio = squared_error / var
        value = float(np.mean(axes * np.log(var) + ratio))
        grad = ((axes - ratio) / var) @ x * c / len(var)
        return value, grad

    bounds = [(np.log(MIN_COEFFICIENT / s), None) for s in scale]
    fit = minimize(loss, start, jac=True, method="L-BFGS-B", bounds=bounds)
    return np.exp(fit.x) / scale


def fit_covariance(results: list[SequenceResult]) -> CovarianceModel:
    """The covariance model that best explains these sequences' errors."""
    if not results:
        raise ValueError("no sequences to fit a covariance model on")
    errors = [sequence_errors(r) for r in results]
    extent = np.concatenate([e[0] for e in errors])
    pos_sq = np.concatenate([np.sum(e[1] ** 2, axis=1) for e in errors])
    heading_sq = np.concatenate([e[2] ** 2 for e in errors])
    elapsed, distance, turned = extent.T
    ones = np.ones_like(elapsed)
    position = _fit_variance(np.column_stack([ones, distance, distance**2, elapsed]), pos_sq, axes=2)
    heading = _fit_variance(np.column_stack([ones, elapsed, turned]), heading_sq, axes=1)
    twists = [_twist_errors(r) for r in results]
    body = np.concatenate([t[0] for t in twists])
    rate = np.concatenate([t[1] for t in twists])
    return CovarianceModel(*(float(v) for v in position), *(float(v) for v in heading),
                           float(np.mean(body[:, 0] ** 2)), float(np.mean(body[:, 1] ** 2)), float(np.mean(rate**2)))


def covariance_report(model: CovarianceModel, fitted_on: list[str], fitted: list[SequenceResult],
                      tests: dict[str, list[SequenceResult]]) -> dict:
    """What the manifest keeps: the model, where it was fitted (split names or directories),
    and its calibration there (``fitted``) and on each split of ``tests``."""
    return model.to_dict() | {
        "fitted_on": {"splits": fitted_on, "sequences": len(fitted)},
        "calibration": {"fitted": calibration(model, [sequence_errors(r) for r in fitted])}
                       | {split: calibration(model, [sequence_errors(r) for r in results]) for split, results in tests.items() if results},
    }
