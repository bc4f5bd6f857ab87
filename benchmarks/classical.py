"""The paper's classical baselines, NDI and EKF, behind the runtime's step/reset contract.

Both read the samples as the CH110 reports them (``FeatureSpec(frame="sensor")``: specific
force, angular rate, the field, the onboard quaternion) and return a navigation-frame
velocity per sample, so the daemon's ``Tracker`` integrates and ``edge.offline.evaluation`` scores
them exactly as it does the networks. Neither learns; both start each stream from the
device's own orientation at its first sample (the networks see that orientation too,
through their navigation-frame features), at rest.

- ``StrapdownNDI``: naive double integration (Savage 1998): the attitude integrated from
  the gyro alone, specific force rotated into the navigation frame, gravity removed,
  integrated once here and once more by the tracker.
- ``ConstrainedEKF``: an orientation EKF with the magnetometer (``ahrs.filters.EKF``,
  the well-kept Python implementation of the quaternion EKF), then a Kalman filter on
  velocity and accelerometer bias with the constraints a wheeled robot offers: no
  sideways or vertical velocity in the body frame (non-holonomic), and zero velocity
  when the IMU is still (ZUPT). Stillness is the usual test on the recent past: specific
  force steady and angular rate near zero. A wheeled robot shakes when it moves, which is
  what tells its cruising from standing; a recording without that vibration (the
  simulator's) also reads steady straight cruising as standing still. And an attitude
  filter that reads the accelerometer as gravity takes part of any sustained acceleration
  for tilt (0.5 m/s^2 for 2 s shows as 0.58 m/s, not 1 m/s); trusting it less lets the
  gyro's tilt drift leak gravity into the velocity instead, which on the bench data's
  first training sequence is worse (ATE 11.7 m at ahrs's default trust, 16 m at a
  hundredth of it, 375 m at a ten-thousandth).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ahrs.filters import EKF

from edge.tracking.features import FeatureSpec
from firmware_io.rotations import integrate_gyro, quat_rotate, quat_to_matrix
from firmware_io.schema import STANDARD_GRAVITY_MPS2


class SensorFrameFilter:
    """What both filters share: they read the samples unrotated, at a fixed rate."""

    def __init__(self, rate_hz: float, window: int, magnetometer: bool) -> None:
        self._features = FeatureSpec(rate_hz=rate_hz, window=window, magnetometer=magnetometer, magnetometer_input="raw",
                                     frame="sensor")
        self.rate_hz, self.dt = rate_hz, 1.0 / rate_hz

    @property
    def features(self) -> FeatureSpec:
        return self._features


def split_sensor_window(window: np.ndarray, magnetometer: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """(L, C) sensor-frame features -> acc (L, 3), gyro (L, 3), mag (L, 3) or None, quat (L, 4)."""
    window = np.asarray(window, dtype=np.float64)
    mag = window[:, 6:9] if magnetometer else None
    return window[:, 0:3], window[:, 3:6], mag, window[:, -4:]


class Stationary(SensorFrameFilter):
    """The robot never moves: the error every method must beat (not one of the paper's)."""

    def __init__(self, rate_hz: float = 200.0, window: int = 200) -> None:
        super().__init__(rate_hz, window, magnetometer=False)

    def reset(self) -> None:
        pass

    def step(self, window: np.ndarray) -> np.ndarray:
        return np.zeros((len(window), 2), dtype=np.float32)


class StrapdownNDI(SensorFrameFilter):
    """Naive double integration; the state is the attitude and the velocity."""

    def __init__(self, rate_hz: float = 200.0, window: int = 200) -> None:
        super().__init__(rate_hz, window, magnetometer=False)
        self.reset()

    def reset(self) -> None:
        self.quat: np.ndarray | None = None
        self.vel = np.zeros(3)

    def step(self, window: np.ndarray) -> np.ndarray:
        acc, gyro, _, device_quat = split_sensor_window(window, magnetometer=False)
        q0 = device_quat[0] if self.quat is None else self.quat
        # attitude after each sample: q_k = q_{k-1} * exp(w_k dt / 2)
        quats = integrate_gyro(q0, gyro, np.full(len(gyro), self.dt))[1:]
        acc_nav = quat_rotate(quats, acc) - np.array([0.0, 0.0, STANDARD_GRAVITY_MPS2])
        vel = self.vel + np.cumsum(acc_nav * self.dt, axis=0)
        self.quat, self.vel = quats[-1], vel[-1]
        return vel[:, :2].astype(np.float32)


@dataclass(frozen=True)
class EKFConfig:
    """Noise levels and thresholds. The orientation filter's are ahrs's defaults but for the
    magnetometer, which indoors is trusted far less: a variance of 50^2 on the unit field,
    the best ATE on the bench data's first training sequence of 0.8^2 (ahrs's default,
    171 m), 5^2 (22 m) and 50^2 (18 m)."""

    var_gyro: float = 0.3**2
    var_acc: float = 0.5**2
    var_mag: float = 50.0**2
    acc_noise_mps2: float = 0.05  # specific force white noise, per sample
    bias_walk_mps2: float = 1e-4  # accelerometer bias random walk, per sample
    nhc_mps: float = 0.05  # body-frame sideways and vertical speed allowed by the constraint
    zupt_mps: float = 0.01
    still_gyro_radps: float = 0.01  # mean |w| below this and the specific force's spread (rms
    still_acc_mps2: float = 0.05  # over its axes) below this, over the last still_s: at rest
    still_s: float = 0.25


class ConstrainedEKF(SensorFrameFilter):
    """Orientation EKF with the magnetometer, then velocity under NHC and ZUPT."""

    def __init__(self, rate_hz: float = 200.0, window: int = 200, magnetometer: bool = True, cfg: EKFConfig = EKFConfig()) -> None:
        super().__init__(rate_hz, window, magnetometer)
        self.cfg = cfg
        self.still_samples = max(1, int(round(cfg.still_s * rate_hz)))
        self.reset()

    def reset(self) -> None:
        self.quat: np.ndarray | None = None
        self.orientation_cov = np.identity(4)
        self.magnetic_ref: np.ndarray | None = None
        self.x = np.zeros(6)  # navigation-frame velocity (3), accelerometer bias (3)
        self.P = np.diag([1e-4] * 3 + [1e-2] * 3)
        self.last: np.ndarray | None = None  # the previous window's last sample
        self.history = np.zeros((0, 7))  # |w|, a and a^2 of the last still_s

    def _orientation(self, acc: np.ndarray, gyro: np.ndarray, mag: np.ndarray | None, device_quat: np.ndarray) -> np.ndarray:
        """The attitude after each sample of the window, continuing from the last window."""
        if self.quat is None:
            self.quat = device_quat[0]
            if mag is not None:
                field = quat_rotate(self.quat, mag[0])
                self.magnetic_ref = field / np.linalg.norm(field)
            previous = np.concatenate([acc[:1], gyro[:1]] + ([mag[:1]] if mag is not None else []), axis=1)
        else:
            previous = self.last
        # ahrs's EKF sets its first sample to q0 and filters the rest, so the previous sample
        # leads the window. Its ENU gravity reference points down: it reads the accelerometer
        # as gravity, the negative of the specific force.
        gyr = np.concatenate([previous[:, 3:6], gyro])
        neg_acc = -np.concatenate([previous[:, 0:3], acc])
        kwargs = {"mag": np.concatenate([previous[:, 6:9], mag]), "magnetic_ref": self.magnetic_ref} if mag is not None else {}
        ekf = EKF(gyr=gyr, acc=neg_acc, frequency=self.rate_hz, frame="ENU", q0=self.quat, P=self.orientation_cov,
                  var_gyr=self.cfg.var_gyro, var_acc=self.cfg.var_acc, var_mag=self.cfg.var_mag, **kwargs)
        self.orientation_cov = ekf.P
        self.last = np.concatenate([acc[-1:], gyro[-1:]] + ([mag[-1:]] if mag is not None else []), axis=1)
        quats = ekf.Q[1:]
        self.quat = quats[-1]
        return quats

    def _stillness(self, acc: np.ndarray, gyro: np.ndarray) -> np.ndarray:
        """Per sample: has the IMU been still over the last ``still_s``? (causal moving moments)"""
        current = np.column_stack([np.linalg.norm(gyro, axis=1), acc, acc**2])  # |w|, a, a^2
        joined = np.concatenate([self.history, current])
        sums = np.cumsum(np.concatenate([np.zeros((1, 7)), joined]), axis=0)
        end = np.arange(len(self.history) + 1, len(joined) + 1)
        start = np.maximum(end - self.still_samples, 0)
        means = (sums[end] - sums[start]) / (end - start)[:, None]
        spread = np.sqrt(np.maximum(np.sum(means[:, 4:7] - means[:, 1:4] ** 2, axis=1), 0.0))
        self.history = joined[-self.still_samples:]
        return (means[:, 0] < self.cfg.still_gyro_radps) & (spread < self.cfg.still_acc_mps2)

    def _update(self, H: np.ndarray, noise: float) -> None:
        """Measurement z = 0 = H x with independent noise of standard deviation ``noise``."""
        S = H @ self.P @ H.T + noise**2 * np.identity(len(H))
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x - K @ (H @ self.x)
        self.P = (np.identity(6) - K @ H) @ self.P

    def step(self, window: np.ndarray) -> np.ndarray:
        acc, gyro, mag, device_quat = split_sensor_window(window, self._features.magnetometer)
        rotations = quat_to_matrix(self._orientation(acc, gyro, mag, device_quat))  # (L, 3, 3), sensor -> navigation
        still = self._stillness(acc, gyro)
        cfg, dt = self.cfg, self.dt
        q = np.diag([(cfg.acc_noise_mps2 * dt) ** 2] * 3 + [cfg.bias_walk_mps2**2] * 3)
        gravity = np.array([0.0, 0.0, STANDARD_GRAVITY_MPS2])
        zupt = np.hstack([np.identity(3), np.zeros((3, 3))])
        out = np.empty((len(acc), 2), dtype=np.float32)
        for k, rot in enumerate(rotations):
            self.x[:3] += (rot @ (acc[k] - self.x[3:]) - gravity) * dt
            F = np.identity(6)
            F[:3, 3:] = -rot * dt
            self.P = F @ self.P @ F.T + q
            self._update(np.hstack([rot.T[1:3], np.zeros((2, 3))]), cfg.nhc_mps)
            if still[k]:
                self._update(zupt, cfg.zupt_mps)
            out[k] = self.x[:2]
        return out
