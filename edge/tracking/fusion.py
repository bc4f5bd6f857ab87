"""The fused tracker (``pipeline.direction = "fused"``): a planar filter that weighs the
network's velocity against the body's heading by their covariances.

Plain integration takes the network's velocity as it is (``model``) or its speed along the
heading (``heading``). This extended Kalman filter takes both as measurements of one state
and lets their uncertainties decide, as TLIO does for headsets and AI-IMU dead reckoning
for cars (the network's output and its covariance come in through ``_update_velocity``,
nothing else of the model):

    state  x = [p_x, p_y, psi, s, b]   position (m), heading (rad), forward speed (m/s,
                                         signed: negative backing up), the orientation's
                                         residual vertical gyro bias (rad/s)
    propagate, per sample with the device orientation's yaw increment dpsi over dt:
        psi <- psi + dpsi - b dt            (the orientation's yaw, less its residual bias)
        p   <- p + s [cos psi, sin psi] dt  (a wheeled robot moves along its heading:
                                             the non-holonomic constraint, held exactly)
        s, b random walks
    measure, per sample:
        network velocity  v = s [cos psi, sin psi] + n,  n ~ R(psi) diag(var_fwd, var_lat) R(psi)^T
        at rest (ZUPT)     s = 0, and the yaw rate dpsi / dt = b (the bias, observable at rest)

While driving, the network's direction and the orientation's yaw pull the heading towards
each other by their variances; the bias is then observable only as far as the network's
direction is unbiased, which on real data it is not for an IMU it never trained on
(``docs/real-robot.md``). At rest the bias is observed directly.

The forward speed is a random walk, not integrated from the accelerometer: a tilt error of
a few degrees (what a 6-axis orientation keeps on a robot) puts g sin(tilt), of the order of
1 m/s^2, into the forward acceleration. The network's per-sample velocities within one
window share its error, so each is taken with ``window`` times its variance: a window's
samples together weigh as one measurement.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from edge.tracking.uncertainty import CovarianceModel
from firmware_io.rotations import wrap_angle

P, PSI, S, B = slice(0, 2), 2, 3, 4
STATES = 5


@dataclass(frozen=True)
class FilterNoise:
    """The filter's noise model, SI units; ``velocity_*`` stand in for a bundle without a
    covariance model (``edge.tracking.uncertainty``; a bundle's own take their place)."""

    heading_rad_per_sqrt_s: float = 2e-3  # the orientation's yaw noise beyond its bias
    bias_walk_radps_per_sqrt_s: float = 2e-4
    bias_prior_radps: float = math.radians(0.5)
    speed_walk_mps_per_sqrt_s: float = 1.0  # how fast the speed can change
    speed_prior_mps: float = 1.0
    heading_prior_rad: float = 1e-3  # the first sample's heading is the track's frame
    velocity_forward_m2ps2: float = 0.1
    velocity_lateral_m2ps2: float = 0.2
    rest_speed_mps: float = 0.01  # ZUPT: the speed at rest ...
    rest_yaw_rate_radps_per_sqrt_hz: float = 1e-3  # ... and the yaw rate's noise density then


def noise_for(covariance: CovarianceModel | None, noise: FilterNoise = FilterNoise()) -> FilterNoise:
    """The filter's noise with a bundle's velocity variances, where it has a covariance model."""
    if covariance is None:
        return noise
    return replace(noise, velocity_forward_m2ps2=covariance.velocity_forward_m2ps2,
                   velocity_lateral_m2ps2=covariance.velocity_lateral_m2ps2)


@dataclass(frozen=True)
class RestDetector:
    """A window is at rest when the IMU is quiet (accelerometer norm and gyroscope standard
    deviations below these) and the network agrees that the robot is slow. Deviations, not
    levels: a consumer gyroscope's bias is larger than its noise at rest."""

    acc_std_mps2: float = 0.05
    gyro_std_radps: float = 0.01
    speed_mps: float = 0.1

    def at_rest(self, acc_mps2: np.ndarray, gyro_radps: np.ndarray, vel_mps: np.ndarray) -> bool:
        return bool(np.std(np.linalg.norm(acc_mps2, axis=1)) < self.acc_std_mps2
                    and np.max(np.std(gyro_radps, axis=0)) < self.gyro_std_radps
                    and np.max(np.linalg.norm(vel_mps, axis=1)) < self.speed_mps)


class PlanarFilter:
    """The state and covariance of one track; ``step_window`` runs a window's samples."""

    def __init__(self, noise: FilterNoise = FilterNoise(), window: int = 1) -> None:
        self.noise = noise
        self.window = window
        self.x: np.ndarray | None = None  # (STATES,) from the first sample
        self.cov = np.diag([0.0, 0.0, noise.heading_prior_rad**2, noise.speed_prior_mps**2, noise.bias_prior_radps**2])
        self._t: float | None = None
        self._yaw: float | None = None  # the orientation's last yaw

    @property
    def bias_radps(self) -> float:
        return 0.0 if self.x is None else float(self.x[B])

    def restart_time(self) -> None:
        """After a gap: the next sample's interval is unknown, so it is not propagated over;
        position, heading, speed and bias carry on."""
        self._t = None

    def step_window(self, t_s: np.ndarray, yaw_rad: np.ndarray, vel_mps: np.ndarray,
                    at_rest: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A window's samples: times (L,), the orientation's body yaw (L,), the network's
        velocity (L, 2) in the navigation frame, whether the window is at rest. Returns the
        filtered position (L, 2), velocity (L, 2) and heading (L,)."""
        n = len(t_s)
        pos, vel, heading = np.empty((n, 2)), np.empty((n, 2)), np.empty(n)
        if self.x is None:  # the track starts at rest at the origin, heading as the orientation
            self.x = np.array([0.0, 0.0, float(yaw_rad[0]), 0.0, 0.0])
            self._yaw = float(yaw_rad[0])
            self._t = float(t_s[0]) - (float(np.median(np.diff(t_s))) if n > 1 else 0.0)
        var_fwd, var_lat = self.noise.velocity_forward_m2ps2 * self.window, self.noise.velocity_lateral_m2ps2 * self.window
        for k in range(n):
            t, yaw = float(t_s[k]), float(yaw_rad[k])
            dpsi = wrap_angle(yaw - self._yaw)
            dt = 0.0 if self._t is None else t - self._t
            self._t, self._yaw = t, yaw
            if dt > 0:
                self._propagate(dt, dpsi)
                if at_rest:
                    self._update_rest(dt, dpsi)
            else:  # after a gap: the heading follows the orientation's jump
                self.x[PSI] = wrap_angle(float(self.x[PSI]) + dpsi)
            if not at_rest:
                self._update_velocity(vel_mps[k], var_fwd, var_lat)
            c, s = math.cos(self.x[PSI]), math.sin(self.x[PSI])
            pos[k] = self.x[P]
            vel[k] = (self.x[S] * c, self.x[S] * s)
            heading[k] = self.x[PSI]
        return pos, vel, heading

    def _propagate(self, dt: float, dpsi: float) -> None:
        x, q = self.x, self.noise
        psi = wrap_angle(float(x[PSI]) + dpsi - float(x[B]) * dt)
        c, s = math.cos(psi), math.sin(psi)
        f = np.eye(STATES)
        f[0, PSI], f[1, PSI] = -x[S] * s * dt, x[S] * c * dt
        f[0, S], f[1, S] = c * dt, s * dt
        f[PSI, B] = -dt
        x[PSI] = psi
        x[0] += x[S] * c * dt
        x[1] += x[S] * s * dt
        self.cov = f @ self.cov @ f.T
        self.cov[PSI, PSI] += q.heading_rad_per_sqrt_s**2 * dt
        self.cov[S, S] += q.speed_walk_mps_per_sqrt_s**2 * dt
        self.cov[B, B] += q.bias_walk_radps_per_sqrt_s**2 * dt

    def _update_velocity(self, z: np.ndarray, var_fwd: float, var_lat: float) -> None:
        x = self.x
        c, s = math.cos(x[PSI]), math.sin(x[PSI])
        h = np.zeros((2, STATES))
        h[0, PSI], h[0, S] = -x[S] * s, c
        h[1, PSI], h[1, S] = x[S] * c, s
        rot = np.array([[c, -s], [s, c]])
        r = rot @ np.diag([var_fwd, var_lat]) @ rot.T
        self._update(np.array([z[0] - x[S] * c, z[1] - x[S] * s]), h, r)

    def _update_rest(self, dt: float, dpsi: float) -> None:
        h = np.zeros((2, STATES))
        h[0, S], h[1, B] = 1.0, 1.0
        r = np.diag([self.noise.rest_speed_mps**2, self.noise.rest_yaw_rate_radps_per_sqrt_hz**2 / dt])
        self._update(np.array([-self.x[S], dpsi / dt - self.x[B]]), h, r)

    def _update(self, innovation: np.ndarray, h: np.ndarray, r: np.ndarray) -> None:
        ph = self.cov @ h.T
        gain = ph @ np.linalg.inv(h @ ph + r)
        self.x += gain @ innovation
        self.x[PSI] = wrap_angle(float(self.x[PSI]))
        joseph = np.eye(STATES) - gain @ h  # Joseph form: the covariance stays symmetric and positive
        self.cov = joseph @ self.cov @ joseph.T + gain @ r @ gain.T
