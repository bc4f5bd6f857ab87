"""The pose's covariance: what it grows with, the model a bundle ships, its calibration.

The network gives no uncertainty, so a bundle carries a covariance model fitted on its
validation split (``export.covariance``) and checked on the test splits. Dead reckoning's
error grows with how far the track has come, so the model reads a track's *extent* at
each sample, accumulated since the track started (a state reset restarts the model's
memory, not the pose, so the pose's error and its extent carry on through it):

- ``elapsed_s``: device time since the track's first sample;
- ``distance_m``: the estimate's path length since then;
- ``turned_rad``: the sum of the absolute changes of its heading since then.

Variances, the coefficients all non-negative (``CovarianceModel``):

- position, per horizontal axis, isotropic:
  ``var_m2 = floor + per_m * d + per_m2 * d^2 + per_s * t``. The ``d`` term is a random walk
  of the velocity error along the path, ``d^2`` a heading error that turns the whole path,
  ``t`` an error that grows standing still (a drifting velocity);
- heading (the body's yaw): ``var_rad2 = floor + per_s * t + per_rad * turned``;
- twist in the body frame: a constant variance per linear axis and for the yaw rate.

Calibration on data (``calibration``): the share of ground-truth positions inside the
estimate's 1-sigma and 2-sigma regions. In the plane the regions are the ellipses that
hold the probabilities a 1-D Gaussian holds within 1 and 2 sigma (68.3 % and 95.4 %), at
Mahalanobis radii ``sqrt(chi2_2(p))`` = 1.515 and 2.486: a calibrated covariance scores
68 % and 95 %. (The ellipses of Mahalanobis radius 1 and 2 hold 39.3 % and 86.5 % of a
planar Gaussian; those shares are reported as well.) Heading: the share of errors within
1 and 2 sigma.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from firmware_io.rotations import wrap_angle

COVARIANCE_SCHEMA = "neurit.covariance/1"
SIGMA_PROBABILITY = {1: math.erf(1 / math.sqrt(2)), 2: math.erf(2 / math.sqrt(2))}  # 0.683, 0.954
# A planar Gaussian holds probability p within Mahalanobis radius sqrt(-2 ln(1 - p)).
SIGMA_RADIUS_2D = {k: math.sqrt(-2.0 * math.log(1.0 - p)) for k, p in SIGMA_PROBABILITY.items()}


class CovarianceError(ValueError):
    """A covariance model that cannot be used; the message names the field."""


@dataclass(frozen=True)
class Extent:
    """How far a track has come at its last sample, and that sample (to carry on from)."""

    t_s: float
    pos_m: tuple[float, float]
    heading_rad: float
    elapsed_s: float = 0.0
    distance_m: float = 0.0
    turned_rad: float = 0.0


def extent_along(t_s: np.ndarray, pos_m: np.ndarray, heading_rad: np.ndarray,
                 previous: Extent | None = None) -> tuple[np.ndarray, Extent]:
    """Per sample ``(elapsed_s, distance_m, turned_rad)`` (N, 3), carried on from ``previous``
    (None: these samples start the track), and the extent to carry on from."""
    if previous is not None and len(t_s) == 1:  # the 50 Hz odometry's one pose: no arrays to build
        extent, last = extent_of_one(float(t_s[0]), float(pos_m[0][0]), float(pos_m[0][1]), float(heading_rad[0]), previous)
        return np.array([extent]), last
    t_s = np.asarray(t_s, dtype=np.float64)
    pos_m = np.asarray(pos_m, dtype=np.float64)
    heading_rad = np.asarray(heading_rad, dtype=np.float64)
    if previous is None:
        previous = Extent(float(t_s[0]), (float(pos_m[0, 0]), float(pos_m[0, 1])), float(heading_rad[0]))
    step_m = np.linalg.norm(np.diff(pos_m, axis=0, prepend=np.asarray(previous.pos_m)[None]), axis=1)
    turn_rad = np.abs(wrap_angle(np.diff(heading_rad, prepend=previous.heading_rad)))
    extent = np.column_stack([
        previous.elapsed_s + (t_s - previous.t_s),
        previous.distance_m + np.cumsum(step_m),
        previous.turned_rad + np.cumsum(turn_rad),
    ])
    last = Extent(float(t_s[-1]), (float(pos_m[-1, 0]), float(pos_m[-1, 1])), float(heading_rad[-1]),
                  *(float(v) for v in extent[-1]))
    return extent, last


def extent_of_one(t_s: float, x_m: float, y_m: float, heading_rad: float,
                  previous: Extent) -> tuple[tuple[float, float, float], Extent]:
    """``extent_along`` of one sample in Python floats (the 50 Hz odometry's pose): the
    sample's ``(elapsed_s, distance_m, turned_rad)`` and the extent to carry on from."""
    turn_rad = abs(wrap_angle(heading_rad - previous.heading_rad))
    extent = (previous.elapsed_s + (t_s - previous.t_s),
              previous.distance_m + math.hypot(x_m - previous.pos_m[0], y_m - previous.pos_m[1]),
              previous.turned_rad + turn_rad)
    return extent, Extent(t_s, (x_m, y_m), heading_rad, *extent)


@dataclass(frozen=True)
class CovarianceModel:
    position_floor_m2: float
    position_per_m_m2: float
    position_per_m2: float
    position_per_s_m2: float
    heading_floor_rad2: float
    heading_per_s_rad2: float
    heading_per_rad_rad2: float
    velocity_forward_m2ps2: float
    velocity_lateral_m2ps2: float
    yaw_rate_rad2ps2: float

    def position_variance_m2(self, extent: np.ndarray) -> np.ndarray:
        """Variance per horizontal axis (N,) at extents (N, 3)."""
        return self.position_variance_at(extent[..., 0], extent[..., 1])

    def heading_variance_rad2(self, extent: np.ndarray) -> np.ndarray:
        return self.heading_variance_at(extent[..., 0], extent[..., 2])

    def position_variance_at(self, elapsed_s, distance_m):
        """The same for one extent's elapsed time and distance, floats or arrays: a pose's
        message takes floats, where numpy's per-call cost would be most of the work."""
        return (self.position_floor_m2 + self.position_per_m_m2 * distance_m + self.position_per_m2 * distance_m**2
                + self.position_per_s_m2 * elapsed_s)

    def heading_variance_at(self, elapsed_s, turned_rad):
        return self.heading_floor_rad2 + self.heading_per_s_rad2 * elapsed_s + self.heading_per_rad_rad2 * turned_rad

    def starting_at(self, position_m2: float, heading_rad2: float) -> "CovarianceModel":
        """The model for a track whose start is known to these variances: the model is fitted on
        tracks aligned at their start, so the start's own uncertainty adds to the floors."""
        return replace(self, position_floor_m2=self.position_floor_m2 + position_m2,
                       heading_floor_rad2=self.heading_floor_rad2 + heading_rad2)

    def to_dict(self) -> dict:
        return {"schema": COVARIANCE_SCHEMA, **asdict(self)}

    @classmethod
    def from_dict(cls, table: object) -> "CovarianceModel":
        if not isinstance(table, dict) or table.get("schema") != COVARIANCE_SCHEMA:
            raise CovarianceError(f"covariance: expected a {COVARIANCE_SCHEMA} table")
        values = {}
        for f in fields(cls):
            value = table.get(f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise CovarianceError(f"covariance.{f.name} must be a finite number >= 0, got {value!r}")
            values[f.name] = float(value)
        return cls(**values)


def _shares(distance: np.ndarray, radii: dict[int, float]) -> dict[str, float]:
    return {f"within_{k}_sigma": float(np.mean(distance <= radius)) for k, radius in radii.items()}


def calibration(model: CovarianceModel, sequences: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> dict:
    """Coverage of the model over ``(extent (N, 3), position error (N, 2) m, heading error (N,) rad)``
    per sequence, every sample counted: the 68.3 % / 95.4 % regions (goal 0.68 / 0.95), the
    Mahalanobis-radius-1 / 2 ellipses, and the heading within 1 / 2 sigma."""
    extent = np.concatenate([s[0] for s in sequences])
    pos_error = np.concatenate([s[1] for s in sequences])
    heading_error = np.concatenate([s[2] for s in sequences])
    mahalanobis = np.linalg.norm(pos_error, axis=1) / np.sqrt(model.position_variance_m2(extent))
    heading_z = np.abs(wrap_angle(heading_error)) / np.sqrt(model.heading_variance_rad2(extent))
    return {
        "samples": int(len(extent)),
        "position": _shares(mahalanobis, SIGMA_RADIUS_2D),
        "position_unit_ellipses": _shares(mahalanobis, {1: 1.0, 2: 2.0}),
        "heading": _shares(heading_z, {1: 1.0, 2: 2.0}),
        "goal": {"within_1_sigma": round(SIGMA_PROBABILITY[1], 3), "within_2_sigma": round(SIGMA_PROBABILITY[2], 3)},
    }
