"""What HiPNUC's CH110 datasheet says of the device class, in one place: the noise of its
rates and specific force, and the accuracy of its orientation. The simulator's CH110
profile (``sim.imu``) draws its noise from these; the ROS 2 and MCAP ``sensor_msgs/Imu``
messages (``edge.transport.ros2``) give their covariances from them.

White noise of density ``N`` (unit per root hertz), sampled at ``rate_hz`` over the
Nyquist band, has a per-sample variance of ``N**2 * rate_hz / 2``.
"""
from __future__ import annotations

import math

from firmware_io.schema import STANDARD_GRAVITY_MPS2

GYRO_NOISE_DENSITY_DPS_RTHZ = 0.008
ACC_NOISE_DENSITY_UG_RTHZ = 100.0
# Dynamic accuracy: roll and pitch 0.8 deg, heading 2 deg with the magnetometer; without one
# the heading drifts without bound (30 deg stands for "do not trust it").
ORIENTATION_STD_RAD = {"roll": math.radians(0.8), "pitch": math.radians(0.8), "yaw_9axis": math.radians(2.0),
                       "yaw_6axis": math.radians(30.0)}


def gyro_variance_rad2ps2(rate_hz: float) -> float:
    """Per-sample variance of one gyroscope axis at ``rate_hz``, (rad/s)^2."""
    return (math.radians(GYRO_NOISE_DENSITY_DPS_RTHZ)) ** 2 * rate_hz / 2


def acc_variance_m2ps4(rate_hz: float) -> float:
    """Per-sample variance of one accelerometer axis at ``rate_hz``, (m/s^2)^2."""
    return (ACC_NOISE_DENSITY_UG_RTHZ * 1e-6 * STANDARD_GRAVITY_MPS2) ** 2 * rate_hz / 2
