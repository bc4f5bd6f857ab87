"""Orientation of a 6-axis IMU that reports none: for imports and simulated consumer units.

The filter is ``ahrs.filters.Mahony`` (Mahony, Hamel and Pflimlin, IEEE TAC 2008): a
complementary filter on SO(3) whose proportional term pulls the tilt towards gravity and
whose integral term estimates the gyro bias on the two horizontal axes. It is the
standard choice for 6-axis MEMS units, ahrs keeps it well, and unlike ahrs's EKF it has
the bias state this data needs. Around it, what a wheeled robot's IMU needs as well:

- gravity is measured by the accelerometer low-passed below the drive's vibration
  (causal, second-order Butterworth), not sample by sample;
- the accelerometer's trust falls smoothly, never to a hard zero, with how far the
  low-passed specific force is from g, with its residual vibration, with the turn rate
  (a sensor off the turning axis feels centripetal force that is not tilt) and, while
  the robot moves, with the angle between gravity and the vertical the estimate
  predicts (a drive's acceleration tilts the one and not the other);
- the gyro bias on all three axes, the vertical one included, which gravity cannot
  observe, is taken from still periods (the robot standing: low gyro and accelerometer
  variance, and a mean rate near the bias held, which a slow steady turn in place is
  not) as they occur, starting from the first one;
- the tilt cannot run away: the estimate-dependent part of the trust never falls below a
  floor, and every still period trusts gravity fully, so a wrong tilt cannot lock itself
  out of its own correction.

Yaw comes from the bias-corrected gyro alone; with no magnetometer nothing observes it.
The start attitude and bias come from the first still window (an import sees the whole
recording); from there on every sample uses only what came before it.

What it cannot remove: the accelerometer's own tilt (its bias and cross-axis error put
its "up" a degree or more from the true vertical). Gravity pulls the estimate to that
"up" while the gyro turns it about the true vertical, so turns in place show up to twice
that offset (``benchmarks/orientation.py`` measures it).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from ahrs.filters import Mahony
from scipy.signal import butter, lfilter, lfilter_zi

from firmware_io.rotations import quat_about_z, quat_from_euler, quat_multiply, quat_yaw



@dataclass(frozen=True)
class AttitudeConfig:
    k_p: float = 1.0  # 1/s: the tilt follows gravity with a 1 s time constant when fully trusted
    k_i: float = 0.02  # 1/s^2: horizontal gyro bias from the tilt residual, over a minute or two
    # ... or from k_i_start at the first sample, decaying to k_i with k_i_start_tau_s: a bias
    # that no still period gave is learnt sooner, the tilt with it, but the heading drifts
    # more (benchmarks/tilt_gains.py measures both), so it is off unless asked for
    k_i_start: float | None = None
    k_i_start_tau_s: float = 20.0
    gravity_cutoff_hz: float = 1.5  # below wheel, motor and floor vibration, above the suspension's sway
    magnitude_tolerance: float = 0.03  # |a_lowpassed| / g_measured - 1 at which trust halves
    gravity_tau_s: float = 60.0  # g_measured: the mean |a_lowpassed| over about this long
    vibration_tolerance_mps2: float = 3.0  # rms of the accelerometer around its low-pass at which trust halves
    turn_tolerance_radps: float = 5.0  # turn rate at which trust halves (in-place turns reach 2 rad/s)
    still_window_s: float = 0.5
    still_gyro_std_radps: float = np.deg2rad(0.4)  # a standing consumer unit's noise, with margin
    still_acc_std_mps2: float = 0.2  # likewise; a driving robot's vibration is several times this
    still_max_rate_radps: float = np.deg2rad(5.0)  # above any consumer unit's bias: a steady turn in place is not still
    still_bias_gain: float = 0.2  # how far each still window moves the bias estimate towards its mean gyro
    still_bias_step_radps: float = np.deg2rad(1.0)  # a "still" mean further than this from the bias is a slow steady turn
    residual_tolerance_rad: float = np.deg2rad(3.0)  # moving: gravity this far from the estimate's halves the trust ...
    residual_floor: float = 0.3  # ... and never takes it below this share, so the tilt always comes back

    def as_dict(self) -> dict:
        return asdict(self)


def window_samples(rate_hz: float, cfg: AttitudeConfig) -> int:
    return max(2, int(round(cfg.still_window_s * rate_hz)))


def trailing_mean_std(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, over the ``n`` samples that end there: the mean (N, 3) and the largest
    per-axis standard deviation (N,); NaN where fewer than ``n`` samples came before."""
    c1 = np.cumsum(np.vstack([np.zeros((1, 3)), x]), axis=0)
    c2 = np.cumsum(np.vstack([np.zeros((1, 3)), x * x]), axis=0)
    mean = (c1[n:] - c1[:-n]) / n
    std = np.sqrt(np.maximum((c2[n:] - c2[:-n]) / n - mean**2, 0.0)).max(axis=1)
    return np.vstack([np.full((n - 1, 3), np.nan), mean]), np.concatenate([np.full(n - 1, np.nan), std])


def still_windows(gyro_radps: np.ndarray, acc_mps2: np.ndarray, rate_hz: float, cfg: AttitudeConfig) -> np.ndarray:
    """Per sample: True where the window of ``still_window_s`` that ends there is still:
    both sensors quiet, and the gyro's mean no larger than a bias can be."""
    n = window_samples(rate_hz, cfg)
    gyro_mean, gyro_std = trailing_mean_std(gyro_radps, n)
    _, acc_std = trailing_mean_std(acc_mps2, n)
    with np.errstate(invalid="ignore"):  # NaN before the first full window compares False
        return ((gyro_std < cfg.still_gyro_std_radps) & (acc_std < cfg.still_acc_std_mps2)
                & (np.linalg.norm(gyro_mean, axis=1) < cfg.still_max_rate_radps))


def measured_gravity(acc_lowpassed: np.ndarray, rate_hz: float, cfg: AttitudeConfig) -> np.ndarray:
    """g as this accelerometer reads it, per sample: the causal mean of the low-passed
    specific force's magnitude over the last ``gravity_tau_s`` (exponentially weighted),
    started from the first window's. A robot's accelerations average out over a minute;
    the accelerometer's scale error does not (a consumer unit's reads 10.4 m/s^2 standing)."""
    norm = np.linalg.norm(acc_lowpassed, axis=1)
    alpha = 1.0 / max(cfg.gravity_tau_s * rate_hz, 1.0)
    first = float(np.mean(norm[: window_samples(rate_hz, cfg)]))
    return lfilter([alpha], [1.0, alpha - 1.0], norm, zi=[first * (1.0 - alpha)])[0]


def accelerometer_trust(acc_lowpassed: np.ndarray, acc_mps2: np.ndarray, gyro_radps: np.ndarray, rate_hz: float,
                        cfg: AttitudeConfig) -> np.ndarray:
    """Weight in (0, 1] of the accelerometer's gravity, per sample, from the measurements alone.

    The magnitude is compared with g as this accelerometer reads it (``measured_gravity``,
    its scale error included), so a few percent of scale error does not pass for dynamic
    acceleration and lock the tilt out of its correction."""
    norm = np.linalg.norm(acc_lowpassed, axis=1)
    magnitude = np.abs(norm / measured_gravity(acc_lowpassed, rate_hz, cfg) - 1.0) / cfg.magnitude_tolerance
    vibration = np.linalg.norm(acc_mps2 - acc_lowpassed, axis=1) / cfg.vibration_tolerance_mps2
    turn = np.linalg.norm(gyro_radps, axis=1) / cfg.turn_tolerance_radps
    return 1.0 / ((1.0 + magnitude**2) * (1.0 + vibration**2) * (1.0 + turn**2))


def residual_weight(q: np.ndarray, acc: list[float], cfg: AttitudeConfig) -> float:
    """Share of the trust a moving sample keeps, from the angle between its gravity and the
    vertical the estimate predicts: a drive's acceleration tilts the one and not the other."""
    w, x, y, z = q
    predicted = (2 * (x * z - w * y), 2 * (w * x + y * z), w * w - x * x - y * y + z * z)
    cos = sum(a * b for a, b in zip(acc, predicted)) / max(math.sqrt(sum(a * a for a in acc)), 1e-9)
    angle = math.acos(max(-1.0, min(1.0, cos)))
    return max(cfg.residual_floor, 1.0 / (1.0 + (angle / cfg.residual_tolerance_rad) ** 2))


def level_quaternion(acc_mps2: np.ndarray) -> np.ndarray:
    """Roll and pitch from the mean specific force, yaw zero."""
    ax, ay, az = np.mean(acc_mps2, axis=0)
    return quat_from_euler(np.arctan2(ay, az), np.arctan2(-ax, np.hypot(ay, az)), 0.0)


def estimate_orientation(t_s: np.ndarray, gyro_radps: np.ndarray, acc_mps2: np.ndarray,
                         cfg: AttitudeConfig = AttitudeConfig(),
                         gyro_bias_radps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Orientation (N, 4) sensor -> navigation frame (z up, yaw zero at the first sample),
    and the gyro bias (N, 3, rad/s) the filter held at each sample. ``gyro_bias_radps``
    is the unit's bias from a calibration, to start from where no still period comes first."""
    t_s, gyro, acc = (np.asarray(a, dtype=np.float64) for a in (t_s, gyro_radps, acc_mps2))
    rate_hz = 1.0 / float(np.median(np.diff(t_s)))
    dt = np.diff(t_s, prepend=t_s[0] - 1.0 / rate_hz)
    b, a = butter(2, cfg.gravity_cutoff_hz, fs=rate_hz)
    acc_lp = lfilter(b, a, acc, axis=0, zi=lfilter_zi(b, a)[:, None] * acc[:1])[0]
    still = still_windows(gyro, acc, rate_hz, cfg)
    trust = accelerometer_trust(acc_lp, acc, gyro, rate_hz, cfg)
    window = window_samples(rate_hz, cfg)
    still_mean, _ = trailing_mean_std(gyro, window)

    start = int(np.argmax(still)) if still.any() else 0
    first = slice(max(0, start - window + 1), start + 1) if still.any() else slice(0, window)
    q = level_quaternion(acc[first])
    bias = still_mean[start] if still.any() else np.zeros(3)
    if gyro_bias_radps is not None and not still[:window].any():
        bias = np.asarray(gyro_bias_radps, dtype=np.float64)

    mahony = Mahony(frequency=rate_hz, k_P=cfg.k_p, k_I=cfg.k_i, q0=q, b0=bias.copy())
    quat, biases = np.empty((len(t_s), 4)), np.empty((len(t_s), 3))
    gyro_list, acc_list = gyro.tolist(), acc_lp.tolist()
    k_i_start = cfg.k_i if cfg.k_i_start is None else cfg.k_i_start
    k_i = (cfg.k_i + (k_i_start - cfg.k_i) * np.exp(-(t_s - t_s[0]) / cfg.k_i_start_tau_s)).tolist()
    for k in range(len(t_s)):
        if still[k] and np.linalg.norm(still_mean[k] - mahony.b) < cfg.still_bias_step_radps:
            mahony.b = mahony.b + cfg.still_bias_gain * (still_mean[k] - mahony.b)
        weight = 1.0 if still[k] else trust[k] * residual_weight(q, acc_list[k], cfg)
        mahony.k_P, mahony.k_I = cfg.k_p * weight, k_i[k] * weight
        q = mahony.updateIMU(q, gyr=np.asarray(gyro_list[k]), acc=np.asarray(acc_list[k]), dt=float(dt[k]))
        quat[k], biases[k] = q, mahony.b
    # yaw origin at the first sample, as for the onboard filters
    quat = quat_multiply(quat_about_z(-quat_yaw(quat[0])), quat)
    return quat, biases
