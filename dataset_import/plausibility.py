"""Plausibility of imported IMU data: the unit and frame mistakes that import silently.

A CSV says what its units are in its column names, and nothing checks that the numbers
agree: deg/s under a ``_radps`` column imports as a robot spinning at 100 rad/s, g under
``_mps2`` as a robot in free fall, a mirrored axis as a frame in which gravity turns the
wrong way. Each check here looks for what only the other unit or frame could explain, and
refuses with a message that names the column; ``allow`` names the checks a user overrides
(``neurit-import --allow CHECK``) for data they know to be right.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Set

import numpy as np
from scipy.signal import butter, filtfilt

from firmware_io.schema import STANDARD_GRAVITY_MPS2

log = logging.getLogger(__name__)

CHECKS = ("sample-rate", "gyro-units", "accelerometer-magnitude", "handedness", "groundtruth-heading")

MAX_PLAUSIBLE_RATE_RADPS = np.deg2rad(1000.0)  # a wheeled robot turns at a few rad/s; gyros saturate near 2000 deg/s
MIN_PEAK_RATE_RADPS = np.deg2rad(2.0)  # any run longer than a few seconds turns faster than this at some point
RATE_RANGE_HZ = (1.0, 10_000.0)
RATE_TOLERANCE = 0.02
GRAVITY_TOLERANCE = 0.1
HANDEDNESS_BAND_HZ = 2.0
HANDEDNESS_THRESHOLD = 0.15  # correlation; about 1.5 sigma of chance over the shortest run judged
HANDEDNESS_MIN_SAMPLES_AT_BAND = 120  # independent samples of the band: below this the sign is a coin toss
MAX_HEADING_RESIDUAL_RAD = np.deg2rad(20.0)  # a wheeled robot's course follows its yaw to within its sideslip
# Beyond that, the fit must leave at most this share of its mirror image's residual, and
# under MAX_SWINGING: a slithering RC car left 19-20 deg, its mirror 47 (MoRPINet j).
MIRROR_MARGIN = 0.6
MAX_SWINGING_RESIDUAL_RAD = np.deg2rad(40.0)


class ImplausibleData(ValueError):
    """The numbers contradict the units or frame the file claims; the message names the column."""

    def __init__(self, check: str, message: str) -> None:
        super().__init__(f"{message} (pass --allow {check} to import anyway)")
        self.check = check
        self.message = message

    def __reduce__(self):  # raised in a worker process, it reaches the parent whole
        return type(self), (self.check, self.message)


def sample_rate_hz(t_s: np.ndarray) -> float:
    return 1.0 / float(np.median(np.diff(t_s)))


def check_sample_rate(t_s: np.ndarray, time_column: str, declared_hz: float | None) -> None:
    rate = sample_rate_hz(t_s)
    if not RATE_RANGE_HZ[0] <= rate <= RATE_RANGE_HZ[1]:
        raise ImplausibleData("sample-rate", f"{time_column}: samples {1 / rate:.6g} s apart ({rate:.4g} Hz), outside "
                              f"{RATE_RANGE_HZ[0]:g}-{RATE_RANGE_HZ[1]:g} Hz: is the column in another unit (t_s, t_ms, t_us, t_ns)?")
    if declared_hz is not None and abs(rate / declared_hz - 1.0) > RATE_TOLERANCE:
        raise ImplausibleData("sample-rate", f"{time_column}: the time column gives {rate:.4g} Hz, the declared source rate "
                              f"is {declared_hz:g} Hz")


def check_gyro_units(t_s: np.ndarray, gyro_radps: np.ndarray, gyro_column: str) -> None:
    magnitude = np.linalg.norm(gyro_radps, axis=1)
    high = float(np.percentile(magnitude, 99.9))
    if high > MAX_PLAUSIBLE_RATE_RADPS:
        raise ImplausibleData("gyro-units", f"{gyro_column}: angular rates reach {high:.0f} rad/s ({np.rad2deg(high):.0f} deg/s) "
                              "in 0.1 % of the samples; a robot turns at a few rad/s: are these deg/s (gyro_x_dps)?")
    peak = float(magnitude.max())
    if gyro_column.endswith("_dps") and t_s[-1] - t_s[0] > 10.0 and peak < MIN_PEAK_RATE_RADPS:
        raise ImplausibleData("gyro-units", f"{gyro_column}: the fastest rate in {t_s[-1] - t_s[0]:.0f} s is "
                              f"{np.rad2deg(peak):.2f} deg/s: are these rad/s (gyro_x_radps)?")


def check_accelerometer_magnitude(acc_mps2: np.ndarray, acc_column: str) -> None:
    # a ground robot's specific force is gravity plus a fraction of g, so its median is g
    median = float(np.median(np.linalg.norm(acc_mps2, axis=1)))
    if abs(median / STANDARD_GRAVITY_MPS2 - 1.0) > GRAVITY_TOLERANCE:
        hint = " (that is 1 g read as m/s^2: acc_x_g)" if abs(median - 1.0) < GRAVITY_TOLERANCE else ""
        raise ImplausibleData("accelerometer-magnitude", f"{acc_column}: the specific force's median magnitude is "
                              f"{median:.4g} m/s^2, where gravity alone is {STANDARD_GRAVITY_MPS2} m/s^2{hint}")


def rotation_consistency(t_s: np.ndarray, gyro_radps: np.ndarray, acc_mps2: np.ndarray) -> tuple[float, float]:
    """Correlation between how gravity turns in the sensor frame and how the gyro says it
    should (d a / dt = -w x a, both low-passed), and the independent samples behind it.
    Near +1 for a right-handed frame, negative when one axis (or the gyro's sign) is flipped."""
    rate = sample_rate_hz(t_s)
    b, a = butter(2, min(HANDEDNESS_BAND_HZ, 0.4 * rate), fs=rate)
    acc, gyro = filtfilt(b, a, acc_mps2, axis=0), filtfilt(b, a, gyro_radps, axis=0)
    turning = np.gradient(acc, t_s, axis=0)
    predicted = -np.cross(gyro, acc)
    denominator = np.sqrt(np.sum(turning * turning) * np.sum(predicted * predicted))
    correlation = float(np.sum(turning * predicted) / denominator) if denominator > 0 else 0.0
    return correlation, (t_s[-1] - t_s[0]) * 2 * HANDEDNESS_BAND_HZ


def check_handedness(t_s: np.ndarray, gyro_radps: np.ndarray, acc_mps2: np.ndarray, gyro_column: str, acc_column: str) -> None:
    correlation, samples = rotation_consistency(t_s, gyro_radps, acc_mps2)
    if samples < HANDEDNESS_MIN_SAMPLES_AT_BAND:
        log.info("handedness: %.0f s is too short to judge", t_s[-1] - t_s[0])
        return
    if correlation < -HANDEDNESS_THRESHOLD:
        raise ImplausibleData("handedness", f"{acc_column} and {gyro_column}: gravity turns in the sensor frame against the "
                              f"gyro's sense of rotation (correlation {correlation:+.2f}): a left-handed frame, or one "
                              "sensor's axis flipped")
    log.info("handedness: gravity and the gyro agree (correlation %+.2f)", correlation)


def check_heading_residual(residual_rad: float, gt_frame: str, allow: Set[str] = frozenset(),
                           mirrored_residual_rad: float | None = None) -> None:
    """The ground truth's course, turned by the fitted offset, must follow the IMU's yaw:
    within MAX_HEADING_RESIDUAL_RAD, or, for a robot whose course swings about its heading
    (a car slithering), clearly better than the course of the mirror image does (a frame
    read as its mirror fits the other way round; one off the IMU's clock fits neither)."""
    clear = (mirrored_residual_rad is not None and residual_rad < MIRROR_MARGIN * mirrored_residual_rad
             and residual_rad < MAX_SWINGING_RESIDUAL_RAD)
    if "groundtruth-heading" not in allow and residual_rad > MAX_HEADING_RESIDUAL_RAD and not clear:
        raise ImplausibleData("groundtruth-heading", f"ground truth ({gt_frame}): its course does not follow the IMU's yaw "
                              f"(residual {np.rad2deg(residual_rad):.0f} deg after the best heading offset): is it in another "
                              "frame (--gt-frame ned is a mirror image of enu), or off the IMU's clock?")


def check_imu(t_s: np.ndarray, gyro_radps: np.ndarray, acc_mps2: np.ndarray, columns: Mapping[str, str],
              declared_rate_hz: float | None = None, allow: Set[str] = frozenset()) -> None:
    """Every check not in ``allow``; ``columns`` names the time, gyro and acc columns as the source spells them."""
    unknown = set(allow) - set(CHECKS)
    if unknown:
        raise ValueError(f"unknown plausibility checks {sorted(unknown)}; known: {', '.join(CHECKS)}")
    if "sample-rate" not in allow:
        check_sample_rate(t_s, columns["t"], declared_rate_hz)
    if "gyro-units" not in allow:
        check_gyro_units(t_s, gyro_radps, columns["gyro"])
    if "accelerometer-magnitude" not in allow:
        check_accelerometer_magnitude(acc_mps2, columns["acc"])
    if "handedness" not in allow:
        check_handedness(t_s, gyro_radps, acc_mps2, columns["gyro"], columns["acc"])
