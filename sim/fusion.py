"""A complementary orientation filter (Mahony), as a CH110-class unit runs on board.

6-axis: roll and pitch are held by gravity (the accelerometer's direction, trusted only
when its magnitude is near g), yaw is the integrated gyro and drifts with its bias.
9-axis: the magnetometer's horizontal direction also corrects yaw, with whatever
distortion the building puts in it. The same filter gives an orientation to imported
recordings that lack one.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_io.rotations import quat_from_euler


def _normalise(x: float, y: float, z: float) -> tuple[float, float, float]:
    n = math.sqrt(x * x + y * y + z * z)
    return (x / n, y / n, z / n) if n > 0 else (0.0, 0.0, 0.0)


def initial_quaternion(acc: np.ndarray, mag: np.ndarray | None = None) -> np.ndarray:
    """Level from the mean specific force; yaw zero, or from the field when given."""
    ax, ay, az = _normalise(*np.mean(acc, axis=0))
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.hypot(ay, az))
    yaw = 0.0
    if mag is not None:
        mx, my, mz = np.mean(mag, axis=0)
        # tilt-compensate, then heading of the horizontal field from magnetic north
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        hx = mx * cp + my * sr * sp + mz * cr * sp
        hy = my * cr - mz * sr
        yaw = math.atan2(-hy, hx)
    return quat_from_euler(roll, pitch, yaw)


def mahony(
    t_s: np.ndarray,
    gyro_radps: np.ndarray,
    acc_mps2: np.ndarray,
    mag_uT: np.ndarray | None = None,
    kp: float = 0.1,
    kp_mag: float = 0.1,
    gravity_mps2: float = 9.80665,
    accel_gate: float = 0.1,
    rate_gate_radps: float = 0.5,
    init_samples: int = 50,
) -> np.ndarray:
    """Orientation (N, 4) sensor -> navigation frame; navigation z up, yaw origin at the
    first sample (6-axis) or magnetic north (9-axis).

    Gravity corrects the tilt only when the specific force is within ``accel_gate`` of g
    and the unit is not turning faster than ``rate_gate_radps`` (a sensor off the
    turning axis feels centripetal acceleration that is not tilt)."""
    n = len(t_s)
    q = initial_quaternion(acc_mps2[:init_samples], None if mag_uT is None else mag_uT[:init_samples])
    qw, qx, qy, qz = (float(v) for v in q)
    out = np.empty((n, 4))
    gyro = gyro_radps.tolist()
    acc = acc_mps2.tolist()
    mag = mag_uT.tolist() if mag_uT is not None else None
    dts = np.diff(t_s, prepend=t_s[0]).tolist()
    for k in range(n):
        gx, gy, gz = gyro[k]
        ax, ay, az = acc[k]
        ex = ey = ez = 0.0
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        turning = gx * gx + gy * gy + gz * gz > rate_gate_radps * rate_gate_radps
        if norm > 0 and abs(norm / gravity_mps2 - 1.0) < accel_gate and not turning:
            ax, ay, az = ax / norm, ay / norm, az / norm
            # gravity's direction in the sensor frame as the current estimate has it
            vx = 2 * (qx * qz - qw * qy)
            vy = 2 * (qw * qx + qy * qz)
            vz = qw * qw - qx * qx - qy * qy + qz * qz
            ex, ey, ez = kp * (ay * vz - az * vy), kp * (az * vx - ax * vz), kp * (ax * vy - ay * vx)
        if mag is not None:
            mx, my, mz = _normalise(*mag[k])
            # field in the navigation frame, its horizontal part laid onto north
            hx = mx * (1 - 2 * (qy * qy + qz * qz)) + my * 2 * (qx * qy - qw * qz) + mz * 2 * (qx * qz + qw * qy)
            hy = mx * 2 * (qx * qy + qw * qz) + my * (1 - 2 * (qx * qx + qz * qz)) + mz * 2 * (qy * qz - qw * qx)
            hz = mx * 2 * (qx * qz - qw * qy) + my * 2 * (qy * qz + qw * qx) + mz * (1 - 2 * (qx * qx + qy * qy))
            bx, bz = math.sqrt(hx * hx + hy * hy), hz
            # that reference back in the sensor frame
            wx = bx * (1 - 2 * (qy * qy + qz * qz)) + bz * 2 * (qx * qz - qw * qy)
            wy = bx * 2 * (qx * qy - qw * qz) + bz * 2 * (qw * qx + qy * qz)
            wz = bx * 2 * (qw * qy + qx * qz) + bz * (1 - 2 * (qx * qx + qy * qy))
            ex += kp_mag * (my * wz - mz * wy)
            ey += kp_mag * (mz * wx - mx * wz)
            ez += kp_mag * (mx * wy - my * wx)
        gx, gy, gz = gx + ex, gy + ey, gz + ez
        half = 0.5 * dts[k]
        dw = (-qx * gx - qy * gy - qz * gz) * half
        dx = (qw * gx + qy * gz - qz * gy) * half
        dy = (qw * gy - qx * gz + qz * gx) * half
        dz = (qw * gz + qx * gy - qy * gx) * half
        qw, qx, qy, qz = qw + dw, qx + dx, qy + dy, qz + dz
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
        out[k] = (qw, qx, qy, qz)
    return out
